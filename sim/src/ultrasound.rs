//! B-mode ultrasound synthesis in the probe plane.
//!
//! Per scan line of the convex probe: the labelled phantom is sampled along the beam; each
//! sample contributes backscatter (tissue echogenicity times a speckle field hashed from
//! tissue-fixed coordinates, so the same tissue gives the same speckle when revisited) and each
//! tissue boundary a specular echo from the impedance mismatch `R = ((Z2-Z1)/(Z2+Z1))^2`; the
//! pulse is attenuated by each tissue (dB/cm/MHz, round trip) and by transmission losses, which
//! leaves shadows behind bone and gas. In-phase and quadrature fields are blurred by an axial
//! and lateral point-spread function, envelope-detected, time-gain compensated and
//! log-compressed, then scan-converted into the fan image. Lines whose face point does not touch
//! the skin get no echo (no coupling).

use crate::anatomy::Tissue;
use crate::geometry::hash_cell;
use crate::patient::{GEL_TOLERANCE_M, VirtualPatient};
use nalgebra::{Isometry3, Point3};
use policy_api::Image;

/// Ultrasound settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UltrasoundConfig {
    /// Image width, px.
    pub width: usize,
    /// Image height, px.
    pub height: usize,
    /// Scan lines across the fan.
    pub lines: usize,
    /// Samples along each line.
    pub samples: usize,
    /// Imaging depth from the face, m.
    pub depth_m: f64,
    /// Transmit centre frequency, MHz.
    pub frequency_mhz: f64,
    /// Displayed dynamic range, dB.
    pub dynamic_range_db: f64,
    /// Overall gain, dB.
    pub gain_db: f64,
    /// Time-gain compensation slope, dB/cm/MHz (round trip applied).
    pub tgc_db_cm_mhz: f64,
    /// Speckle scatterer cell size, m.
    pub speckle_cell_m: f64,
}

impl Default for UltrasoundConfig {
    fn default() -> Self {
        Self {
            width: 640,
            height: 480,
            lines: 160,
            samples: 448,
            depth_m: 0.16,
            frequency_mhz: 3.5,
            dynamic_range_db: 50.0,
            gain_db: 0.0,
            tgc_db_cm_mhz: 0.62,
            speckle_cell_m: 0.0003,
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Pixel {
    /// Index of the top-left polar sample, or `u32::MAX` outside the fan.
    index: u32,
    line_weight: f32,
    sample_weight: f32,
}

/// Renders ultrasound frames; holds the scan-conversion table and scratch buffers.
#[derive(Clone, Debug)]
pub struct UltrasoundRenderer {
    config: UltrasoundConfig,
    thetas: Vec<f64>,
    lut: Vec<Pixel>,
    tgc: Vec<f32>,
    axial_kernel: Vec<f32>,
    i_buf: Vec<f32>,
    q_buf: Vec<f32>,
    tmp: Vec<f32>,
    polar: Vec<f32>,
    spans: Vec<(u64, usize, usize)>,
    /// Per tissue: amplitude factor per sample step (round trip), backscatter, impedance.
    step_loss: [f32; 17],
    backscatter: [f32; 17],
    /// Boundary table `[from][to]`: (echo amplitude, amplitude transmission).
    boundary: [[(f32, f32); 17]; 17],
    /// Millimetres per pixel of the output image.
    pixel_size_m: f64,
}

impl UltrasoundRenderer {
    /// Builds the renderer for a probe geometry and settings.
    pub fn new(config: UltrasoundConfig, patient: &VirtualPatient) -> UltrasoundRenderer {
        let lines = config.lines.max(2);
        let samples = config.samples.max(8);
        let probe = patient.probe;
        let half = 0.5 * probe.fov_rad;
        // Line 0 is on the marker side (+x), shown on the left of the image.
        let thetas: Vec<f64> = (0..lines)
            .map(|i| half - 2.0 * half * i as f64 / (lines - 1) as f64)
            .collect();
        let radius = probe.radius_m;
        let outer = radius + config.depth_m;
        let fan_w = 2.0 * outer * half.sin();
        let fan_h = outer - radius * half.cos();
        let px = (fan_w / config.width as f64).max(fan_h / config.height as f64);
        let z_top = -radius * (1.0 - half.cos());
        let dr = config.depth_m / samples as f64;
        let mut lut = Vec::with_capacity(config.width * config.height);
        for row in 0..config.height {
            for col in 0..config.width {
                let x = ((config.width as f64 - 1.0) * 0.5 - col as f64) * px;
                let z = z_top + (row as f64 + 0.5) * px + radius;
                let r = (x * x + z * z).sqrt();
                let theta = x.atan2(z);
                let li = (half - theta) / (2.0 * half) * (lines - 1) as f64;
                let si = (r - radius) / dr - 0.5;
                let inside = li >= 0.0
                    && li <= (lines - 1) as f64
                    && si >= 0.0
                    && si <= (samples - 1) as f64;
                lut.push(if inside {
                    let (l0, s0) = ((li as usize).min(lines - 2), (si as usize).min(samples - 2));
                    Pixel {
                        index: (l0 * samples + s0) as u32,
                        line_weight: (li - l0 as f64) as f32,
                        sample_weight: (si - s0 as f64) as f32,
                    }
                } else {
                    Pixel {
                        index: u32::MAX,
                        line_weight: 0.0,
                        sample_weight: 0.0,
                    }
                });
            }
        }
        let dr_cm = dr * 100.0;
        let tgc = (0..samples)
            .map(|k| {
                let depth_cm = (k as f64 + 0.5) * dr_cm;
                10f64.powf(
                    (2.0 * config.tgc_db_cm_mhz * config.frequency_mhz * depth_cm + config.gain_db)
                        / 20.0,
                ) as f32
            })
            .collect();
        let sigma = 0.45e-3 / dr; // axial PSF, samples
        let taps = (3.0 * sigma).ceil() as i32;
        let mut axial_kernel: Vec<f32> = (-taps..=taps)
            .map(|i| (-(i as f64).powi(2) / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let norm: f32 = axial_kernel.iter().map(|w| w * w).sum::<f32>().sqrt();
        axial_kernel.iter_mut().for_each(|w| *w /= norm);
        let mut step_loss = [0f32; 17];
        let mut backscatter = [0f32; 17];
        let mut boundary = [[(0f32, 1f32); 17]; 17];
        for t in Tissue::ALL {
            let a = t.acoustic();
            step_loss[t.index()] = 10f64
                .powf(-2.0 * a.attenuation_db_cm_mhz * config.frequency_mhz * dr_cm / 20.0)
                as f32;
            backscatter[t.index()] = a.backscatter as f32;
            for u in Tissue::ALL {
                let b = u.acoustic();
                let r = ((b.impedance_mrayl - a.impedance_mrayl)
                    / (b.impedance_mrayl + a.impedance_mrayl))
                    .powi(2);
                // Specular echoes are a few times stronger than diffuse backscatter; organ
                // capsules and vessel walls add a weak echo at every tissue change.
                let echo = if t == u {
                    0.0
                } else {
                    (6.0 * r.sqrt()).max(0.35)
                };
                boundary[t.index()][u.index()] = (echo as f32, (1.0 - r) as f32);
            }
        }
        let n = lines * samples;
        UltrasoundRenderer {
            config: UltrasoundConfig {
                lines,
                samples,
                ..config
            },
            thetas,
            lut,
            tgc,
            axial_kernel,
            i_buf: vec![0.0; n],
            q_buf: vec![0.0; n],
            tmp: vec![0.0; n],
            polar: vec![0.0; n],
            spans: Vec::with_capacity(64),
            step_loss,
            backscatter,
            boundary,
            pixel_size_m: px,
        }
    }

    /// Settings in use.
    pub fn config(&self) -> &UltrasoundConfig {
        &self.config
    }

    /// Size of one output pixel, m.
    pub fn pixel_size_m(&self) -> f64 {
        self.pixel_size_m
    }

    /// Image row and column of a point given in the TCP frame (x lateral, z depth), if inside
    /// the image.
    pub fn pixel_of(&self, x_m: f64, z_m: f64, patient: &VirtualPatient) -> Option<(usize, usize)> {
        let half = 0.5 * patient.probe.fov_rad;
        let z_top = -patient.probe.radius_m * (1.0 - half.cos());
        let col = (self.config.width as f64 - 1.0) * 0.5 - x_m / self.pixel_size_m;
        let row = (z_m - z_top) / self.pixel_size_m - 0.5;
        (col >= 0.0
            && row >= 0.0
            && col < self.config.width as f64
            && row < self.config.height as f64)
            .then_some((row as usize, col as usize))
    }

    /// Renders the frame for the probe at `tcp` (base frame) at robot time `time_s`:
    /// `height x width` grey, one channel.
    pub fn render(&mut self, patient: &VirtualPatient, tcp: &Isometry3<f64>, time_s: f64) -> Image {
        let cfg = self.config;
        let (lines, samples) = (cfg.lines, cfg.samples);
        let an = &patient.anatomy;
        let s = patient.breathing_state(time_s);
        let breath = an.breath_frame(s);
        let to_patient = patient.patient_pose_at(time_s).inverse() * tcp;
        let dr = cfg.depth_m / samples as f64;
        let inv_cell = 1.0 / cfg.speckle_cell_m;
        // Acoustic coupling needs the probe pressed onto the skin somewhere.
        let faces = patient.face_distances(tcp, time_s, &self.thetas);
        let any_contact = faces.iter().any(|(_, sd, _)| *sd < 0.0);
        for (line, &theta) in self.thetas.iter().enumerate() {
            let row_i = &mut self.i_buf[line * samples..(line + 1) * samples];
            let row_q = &mut self.q_buf[line * samples..(line + 1) * samples];
            if !any_contact || faces[line].1 > GEL_TOLERANCE_M {
                row_i.fill(0.0);
                row_q.fill(0.0);
                continue;
            }
            let origin = to_patient * Point3::from(patient.probe.face_point(theta));
            let dir = to_patient.rotation * patient.probe.beam_dir(theta);
            an.ray_spans(&origin.coords, &dir, dr, samples, &breath, &mut self.spans);
            let mut amplitude = 1.0f32;
            let mut prev = Tissue::Skin;
            for k in 0..samples {
                let p = origin.coords + dir * ((k as f64 + 0.5) * dr);
                let mut mask = 0u64;
                for (bit, k0, k1) in &self.spans {
                    if *k0 <= k && k <= *k1 {
                        mask |= bit;
                    }
                }
                let label = an.label_masked(&p, &breath, mask);
                let t = label.tissue;
                let mut echo = 0.0f32;
                if t != prev {
                    let (e, trans) = self.boundary[prev.index()][t.index()];
                    echo = e * amplitude;
                    amplitude *= trans;
                    prev = t;
                }
                let q = label.tissue_point * inv_cell;
                let h = hash_cell(
                    fast_floor(q.x),
                    fast_floor(q.y),
                    fast_floor(q.z),
                    t.index() as u64,
                );
                let u = |shift: u32| ((h >> shift) & 0xFFFF) as f32 * (1.0 / 65536.0);
                let gi = u(0) + u(16) - 1.0;
                let gq = u(32) + u(48) - 1.0;
                let bs = self.backscatter[t.index()] * amplitude * 2.4;
                row_i[k] = bs * gi + echo;
                row_q[k] = bs * gq;
                amplitude *= self.step_loss[t.index()];
                if amplitude < 1e-7 {
                    row_i[k + 1..].fill(0.0);
                    row_q[k + 1..].fill(0.0);
                    break;
                }
            }
        }
        // Point-spread function: axial Gaussian then lateral binomial [1 4 6 4 1] / 16, on I and Q.
        for buf in [&mut self.i_buf, &mut self.q_buf] {
            blur_axial(buf, &mut self.tmp, samples, &self.axial_kernel);
            blur_lateral(&self.tmp, buf, lines, samples);
        }
        // Envelope, TGC, log compression to 0-255.
        let floor_db = -cfg.dynamic_range_db;
        let scale = 255.0 / cfg.dynamic_range_db as f32;
        for line in 0..lines {
            for k in 0..samples {
                let idx = line * samples + k;
                let (i, q) = (self.i_buf[idx], self.q_buf[idx]);
                let env = (i * i + q * q).sqrt() * self.tgc[k];
                let db = DB_PER_NEPER * (env + 1e-9).ln();
                self.polar[idx] = ((db - floor_db as f32) * scale).clamp(0.0, 255.0);
            }
        }
        let mut data = vec![0u8; cfg.width * cfg.height];
        for (out, px) in data.iter_mut().zip(&self.lut) {
            if px.index == u32::MAX {
                continue;
            }
            let i = px.index as usize;
            let (a, b) = (self.polar[i], self.polar[i + 1]);
            let (c, d) = (self.polar[i + samples], self.polar[i + samples + 1]);
            let (wl, ws) = (px.line_weight, px.sample_weight);
            let top = a + (b - a) * ws;
            let bottom = c + (d - c) * ws;
            *out = (top + (bottom - top) * wl + 0.5) as u8;
        }
        Image {
            height: cfg.height,
            width: cfg.width,
            channels: 1,
            data,
        }
    }
}

/// `20 log10(x) = (20 / ln 10) ln(x)`.
const DB_PER_NEPER: f32 = 8.685_889;

/// `floor` without a libm call (the baseline x86-64 target has no rounding instruction).
#[inline]
fn fast_floor(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

fn blur_axial(src: &[f32], dst: &mut [f32], samples: usize, kernel: &[f32]) {
    let half = (kernel.len() / 2) as isize;
    for (line_src, line_dst) in src.chunks_exact(samples).zip(dst.chunks_exact_mut(samples)) {
        for (k, out) in line_dst.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (j, w) in kernel.iter().enumerate() {
                let idx = k as isize + j as isize - half;
                if idx >= 0 && (idx as usize) < samples {
                    acc += w * line_src[idx as usize];
                }
            }
            *out = acc;
        }
    }
}

fn blur_lateral(src: &[f32], dst: &mut [f32], lines: usize, samples: usize) {
    const WEIGHTS: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
    for line in 0..lines {
        let out = &mut dst[line * samples..(line + 1) * samples];
        out.fill(0.0);
        for (j, w) in WEIGHTS.iter().enumerate() {
            let l = (line + j).saturating_sub(2).min(lines - 1);
            let row = &src[l * samples..(l + 1) * samples];
            for (o, v) in out.iter_mut().zip(row) {
                *o += w * v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::fast_floor;

    #[test]
    fn fast_floor_matches_floor() {
        for x in [
            -2.5,
            -2.0,
            -1e-9,
            0.0,
            1e-9,
            0.999,
            1.0,
            7.3,
            -7.3,
            1e6 + 0.5,
        ] {
            assert_eq!(fast_floor(x), x.floor() as i64, "{x}");
        }
    }
}
