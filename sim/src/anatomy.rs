//! Analytic anatomy in the patient frame, with a tissue label for every point.
//!
//! Patient frame: origin on the bed top under the body midline at the level of the first lumbar
//! vertebra; `x` toward the patient's left, `y` toward the head (superior), `z` anterior (up from
//! the bed). The patient lies supine. Organ positions are stored at end-expiration (breathing
//! state 0); at state `s` the organs sit `s * organ_amplitude` caudally and the anterior surface
//! `s * surface_amplitude` higher.

use crate::geometry::{jitter, rng, uniform};
use crate::subject::Subject;
use nalgebra::{Matrix3, Vector3};

/// Tissue classes of the phantom.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Tissue {
    /// Outside the body (room air, or gel-less gap).
    Air,
    /// The examination bed.
    Bed,
    /// Skin (outer 2 mm).
    Skin,
    /// Subcutaneous fat.
    Fat,
    /// Skeletal muscle (abdominal wall, psoas, intercostals, heart wall).
    Muscle,
    /// Liver parenchyma.
    Liver,
    /// Spleen parenchyma.
    Spleen,
    /// Renal cortex and medulla.
    KidneyCortex,
    /// Renal sinus fat at the hilum (echogenic).
    RenalSinus,
    /// Perirenal fat around the kidney (echogenic rim).
    PerirenalFat,
    /// Blood in vessels and heart chambers.
    Blood,
    /// Bile or other clear fluid.
    Fluid,
    /// Bone (ribs, vertebrae).
    Bone,
    /// Intervertebral disc.
    Cartilage,
    /// Bowel and other viscera.
    Bowel,
    /// Bowel gas.
    Gas,
    /// Aerated lung.
    Lung,
}

/// Acoustic properties of a tissue.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AcousticProps {
    /// Characteristic impedance, MRayl.
    pub impedance_mrayl: f64,
    /// Attenuation, dB/cm/MHz.
    pub attenuation_db_cm_mhz: f64,
    /// Relative backscatter amplitude (speckle brightness), 0-1.
    pub backscatter: f64,
}

impl Tissue {
    /// Every tissue, in declaration order.
    pub const ALL: [Tissue; 17] = [
        Tissue::Air,
        Tissue::Bed,
        Tissue::Skin,
        Tissue::Fat,
        Tissue::Muscle,
        Tissue::Liver,
        Tissue::Spleen,
        Tissue::KidneyCortex,
        Tissue::RenalSinus,
        Tissue::PerirenalFat,
        Tissue::Blood,
        Tissue::Fluid,
        Tissue::Bone,
        Tissue::Cartilage,
        Tissue::Bowel,
        Tissue::Gas,
        Tissue::Lung,
    ];

    /// Index into [`Tissue::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// Acoustic properties. Fat, liver, muscle, blood, bone and water follow DESIGN.md section 7;
    /// the others are close soft-tissue values (gas and lung: air impedance, heavy attenuation).
    pub fn acoustic(self) -> AcousticProps {
        let (impedance_mrayl, attenuation_db_cm_mhz, backscatter) = match self {
            Tissue::Air | Tissue::Bed => (0.0004, 0.0, 0.0),
            Tissue::Skin => (1.62, 1.2, 0.70),
            Tissue::Fat => (1.38, 0.63, 0.12),
            Tissue::Muscle => (1.70, 1.09, 0.24),
            Tissue::Liver => (1.65, 0.70, 0.50),
            Tissue::Spleen => (1.65, 0.65, 0.46),
            Tissue::KidneyCortex => (1.62, 0.80, 0.20),
            Tissue::RenalSinus => (1.45, 0.70, 1.00),
            Tissue::PerirenalFat => (1.40, 0.63, 0.75),
            Tissue::Blood => (1.68, 0.20, 0.004),
            Tissue::Fluid => (1.48, 0.002, 0.002),
            Tissue::Bone => (7.8, 5.0, 0.70),
            Tissue::Cartilage => (1.70, 1.0, 0.22),
            Tissue::Bowel => (1.60, 0.80, 0.42),
            Tissue::Gas | Tissue::Lung => (0.0004, 12.0, 0.30),
        };
        AcousticProps {
            impedance_mrayl,
            attenuation_db_cm_mhz,
            backscatter,
        }
    }
}

/// The torso: an elliptic cylinder along `y` whose upper half (anterior) and lower half
/// (posterior, cut flat by the bed at `z = 0`) have different half-depths.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Torso {
    /// Half width, m.
    pub half_width_m: f64,
    /// Height of the widest section above the bed, m.
    pub centre_z_m: f64,
    /// Anterior half-depth at end-expiration, m.
    pub top_half_depth_m: f64,
    /// Posterior half-depth (the part below `z = 0` is flattened by the bed), m.
    pub bottom_half_depth_m: f64,
    /// Half length along `y`, m.
    pub half_length_m: f64,
    /// Anterior rise at full inspiration, m.
    pub surface_amplitude_m: f64,
}

impl Torso {
    /// Anterior half-depth at breathing state `s`.
    pub fn top_at(&self, s: f64) -> f64 {
        self.top_half_depth_m + self.surface_amplitude_m * s
    }

    /// Approximate signed distance to the skin (negative inside) and outward unit normal, in the
    /// cross-section (exact on the axes, first order elsewhere).
    pub fn signed_distance(&self, p: &Vector3<f64>, s: f64) -> (f64, Vector3<f64>) {
        let a = self.half_width_m;
        let dz = p.z - self.centre_z_m;
        let b = if dz >= 0.0 {
            self.top_at(s)
        } else {
            self.bottom_half_depth_m
        };
        let rho = ((p.x / a).powi(2) + (dz / b).powi(2)).sqrt().max(1e-9);
        let grad = Vector3::new(p.x / (a * a * rho), 0.0, dz / (b * b * rho));
        let g = grad.norm().max(1e-9);
        ((rho - 1.0) / g, grad / g)
    }

    /// Height of the anterior surface above the bed at lateral position `x`, where the body is.
    pub fn surface_z(&self, x: f64, y: f64, s: f64) -> Option<f64> {
        let u = x / self.half_width_m;
        if u.abs() >= 1.0 || y.abs() > self.half_length_m {
            return None;
        }
        Some(self.centre_z_m + self.top_at(s) * (1.0 - u * u).sqrt())
    }

    /// First intersection of the ray `o + t d` (t > 0) with the body surface: `(t, outward normal)`.
    pub fn ray_hit(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        s: f64,
    ) -> Option<(f64, Vector3<f64>)> {
        let a = self.half_width_m;
        let zc = self.centre_z_m;
        let ia = 1.0 / (a * a);
        let oz = o.z - zc;
        let top = self.top_at(s);
        // (t, surface: 0 upper half, 1 lower half, 2 cap at -L, 3 cap at +L, 4 none)
        let mut best = (f64::MAX, 4u8);
        for (half, b) in [(0u8, top), (1u8, self.bottom_half_depth_m)] {
            let ib = 1.0 / (b * b);
            let qa = d.x * d.x * ia + d.z * d.z * ib;
            let qb = 2.0 * (o.x * d.x * ia + oz * d.z * ib);
            let qc = o.x * o.x * ia + oz * oz * ib - 1.0;
            let disc = qb * qb - 4.0 * qa * qc;
            if qa <= 1e-12 || disc < 0.0 {
                continue;
            }
            let sq = disc.sqrt();
            for t in [(-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)] {
                if t <= 1e-9 || t >= best.0 {
                    continue;
                }
                let (hy, hz) = (o.y + d.y * t, o.z + d.z * t);
                let ok_half = if half == 0 {
                    hz >= zc
                } else {
                    hz < zc && hz >= 0.0
                };
                if ok_half && hy.abs() <= self.half_length_m {
                    best = (t, half);
                }
            }
        }
        if d.y.abs() > 1e-12 {
            for (cap, sign) in [(2u8, -1.0), (3u8, 1.0)] {
                let t = (sign * self.half_length_m - o.y) / d.y;
                if t <= 1e-9 || t >= best.0 {
                    continue;
                }
                let (hx, hz) = (o.x + d.x * t, o.z + d.z * t);
                let dz = hz - zc;
                let b = if dz >= 0.0 {
                    top
                } else {
                    self.bottom_half_depth_m
                };
                if hz >= 0.0 && (hx / a).powi(2) + (dz / b).powi(2) <= 1.0 {
                    best = (t, cap);
                }
            }
        }
        let (t, surface) = best;
        let h = o + d * t;
        let normal = match surface {
            0 => Vector3::new(h.x * ia, 0.0, (h.z - zc) / (top * top)).normalize(),
            1 => Vector3::new(h.x * ia, 0.0, (h.z - zc) / self.bottom_half_depth_m.powi(2))
                .normalize(),
            2 => -Vector3::y(),
            3 => Vector3::y(),
            _ => return None,
        };
        Some((t, normal))
    }
}

/// How a structure moves with breathing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Motion {
    /// Spine, great vessels, psoas: do not move.
    Static,
    /// Liver, kidneys, spleen, lungs, heart: full craniocaudal excursion.
    Organ,
    /// Bowel gas: half the excursion.
    Viscera,
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    /// Inside when `|m (p - centre)| < 1`.
    Ellipsoid {
        centre: Vector3<f64>,
        m: Matrix3<f64>,
    },
    /// Inside when closer than `r` to the segment `a + u ab`, `u in [0, 1]`.
    Capsule {
        a: Vector3<f64>,
        ab: Vector3<f64>,
        inv_len2: f64,
        r2: f64,
    },
    /// Elliptic column along `y` of vertebral bodies separated by discs.
    Vertebrae {
        cx: f64,
        cz: f64,
        inv_rx: f64,
        inv_rz: f64,
        y0: f64,
        y1: f64,
        pitch: f64,
        disc: f64,
    },
}

#[derive(Clone, Copy, Debug)]
struct Prim {
    shape: Shape,
    tissue: Tissue,
    motion: Motion,
}

impl Prim {
    fn ellipsoid(
        tissue: Tissue,
        motion: Motion,
        centre: Vector3<f64>,
        axes: [Vector3<f64>; 3],
        half: [f64; 3],
    ) -> Prim {
        let rows: Vec<_> = (0..3)
            .map(|i| (axes[i].normalize() / half[i]).transpose())
            .collect();
        let m = Matrix3::from_rows(&[rows[0], rows[1], rows[2]]);
        Prim {
            shape: Shape::Ellipsoid { centre, m },
            tissue,
            motion,
        }
    }

    fn aligned(tissue: Tissue, motion: Motion, centre: Vector3<f64>, half: [f64; 3]) -> Prim {
        Self::ellipsoid(
            tissue,
            motion,
            centre,
            [Vector3::x(), Vector3::y(), Vector3::z()],
            half,
        )
    }

    fn capsule(tissue: Tissue, motion: Motion, a: Vector3<f64>, b: Vector3<f64>, r: f64) -> Prim {
        let ab = b - a;
        Prim {
            shape: Shape::Capsule {
                a,
                ab,
                inv_len2: 1.0 / ab.norm_squared().max(1e-12),
                r2: r * r,
            },
            tissue,
            motion,
        }
    }

    /// Parameter interval `[t0, t1]` of the ray `o + t d` (|d| = 1) that can lie inside the
    /// primitive (exact for ellipsoids, the enclosing infinite cylinder for capsules and the
    /// vertebral column).
    fn ray_interval(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, f64)> {
        let solve = |qa: f64, qb: f64, qc: f64| {
            if qa.abs() < 1e-14 {
                return if qc <= 0.0 {
                    Some((f64::MIN, f64::MAX))
                } else {
                    None
                };
            }
            let disc = qb * qb - 4.0 * qa * qc;
            if disc < 0.0 {
                return None;
            }
            let sq = disc.sqrt();
            Some(((-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)))
        };
        match &self.shape {
            Shape::Ellipsoid { centre, m } => {
                let lo = m * (o - centre);
                let ld = m * d;
                solve(
                    ld.norm_squared(),
                    2.0 * lo.dot(&ld),
                    lo.norm_squared() - 1.0,
                )
            }
            Shape::Capsule {
                a,
                ab,
                inv_len2,
                r2,
            } => {
                // Distance to the axis line: |w - ab (w.ab)/|ab|^2| with w = o + t d - a.
                let w = o - a;
                let (wab, dab) = (w.dot(ab), d.dot(ab));
                let pw = w - ab * (wab * inv_len2);
                let pd = d - ab * (dab * inv_len2);
                solve(pd.norm_squared(), 2.0 * pw.dot(&pd), pw.norm_squared() - r2)
            }
            Shape::Vertebrae {
                cx,
                cz,
                inv_rx,
                inv_rz,
                ..
            } => {
                let (ox, oz) = ((o.x - cx) * inv_rx, (o.z - cz) * inv_rz);
                let (dx, dz) = (d.x * inv_rx, d.z * inv_rz);
                solve(
                    dx * dx + dz * dz,
                    2.0 * (ox * dx + oz * dz),
                    ox * ox + oz * oz - 1.0,
                )
            }
        }
    }

    #[inline]
    fn test(&self, q: &Vector3<f64>) -> Option<Tissue> {
        match &self.shape {
            Shape::Ellipsoid { centre, m } => {
                ((m * (q - centre)).norm_squared() < 1.0).then_some(self.tissue)
            }
            Shape::Capsule {
                a,
                ab,
                inv_len2,
                r2,
            } => {
                let ap = q - a;
                let u = (ap.dot(ab) * inv_len2).clamp(0.0, 1.0);
                ((ap - ab * u).norm_squared() < *r2).then_some(self.tissue)
            }
            Shape::Vertebrae {
                cx,
                cz,
                inv_rx,
                inv_rz,
                y0,
                y1,
                pitch,
                disc,
            } => {
                if q.y < *y0 || q.y > *y1 {
                    return None;
                }
                let (u, v) = ((q.x - cx) * inv_rx, (q.z - cz) * inv_rz);
                if u * u + v * v >= 1.0 {
                    return None;
                }
                let phase = (q.y - y0).rem_euclid(*pitch);
                Some(if phase < *disc {
                    Tissue::Cartilage
                } else {
                    Tissue::Bone
                })
            }
        }
    }
}

/// Geometry of one kidney (patient frame, end-expiration).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KidneyFrame {
    /// Centre, m.
    pub centre: Vector3<f64>,
    /// Unit long axis toward the upper pole.
    pub long_axis: Vector3<f64>,
    /// Unit direction from the centre to the hilum (anteromedial).
    pub hilum_dir: Vector3<f64>,
    /// Half length, half width (toward the hilum) and half thickness, m.
    pub half_axes_m: Vector3<f64>,
    /// Hilum point on the medial surface, m.
    pub hilum: Vector3<f64>,
}

/// Named anatomical landmarks the tasks derive their target planes from (end-expiration).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Landmarks {
    /// Aorta centreline, caudal end, m.
    pub aorta_caudal: Vector3<f64>,
    /// Aorta centreline, cranial end, m.
    pub aorta_cranial: Vector3<f64>,
    /// Aorta radius, m.
    pub aorta_radius_m: f64,
    /// Origin of the coeliac trunk on the aorta centreline, m.
    pub coeliac_origin: Vector3<f64>,
    /// Craniocaudal level of the xiphoid tip (`y`), m.
    pub xiphoid_y_m: f64,
    /// Slope of the costal margin: margin `y = xiphoid_y - slope * |x|`.
    pub costal_slope: f64,
    /// Top of the right liver lobe (hepatic dome), m.
    pub liver_dome: Vector3<f64>,
    /// Left kidney.
    pub left_kidney: KidneyFrame,
    /// Right kidney.
    pub right_kidney: KidneyFrame,
}

/// Breathing-dependent quantities precomputed once per image or contact query.
#[derive(Clone, Copy, Debug)]
pub struct BreathFrame {
    /// Breathing state in `[0, 1]`.
    pub state: f64,
    organ_shift_m: f64,
    top_m: f64,
    /// `[1/(a-d), 1/(b_top-d), 1/(b_bottom-d)]` for the layer boundaries.
    layers: [[f64; 3]; 5],
}

/// Layer boundaries, as offsets inward from the skin.
const SKIN_M: f64 = 0.002;
const RIB_DEPTH_EXTRA_M: f64 = 0.002;
const RIB_PITCH_M: f64 = 0.027;
const RIB_THICKNESS_M: f64 = 0.012;

/// The labelled phantom of one subject.
#[derive(Clone, Debug)]
pub struct Anatomy {
    /// Body surface.
    pub torso: Torso,
    /// Landmarks for the tasks.
    pub landmarks: Landmarks,
    /// Subcutaneous fat thickness, m.
    pub fat_m: f64,
    /// Abdominal wall muscle thickness, m.
    pub muscle_m: f64,
    /// Organ craniocaudal excursion at full inspiration, m.
    pub organ_amplitude_m: f64,
    prims: Vec<Prim>,
}

/// The result of a label query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Label {
    /// Tissue at the point.
    pub tissue: Tissue,
    /// The point in tissue-fixed coordinates (breathing motion removed), m: the same piece of
    /// tissue has the same coordinates at any breathing state, which keeps speckle consistent.
    pub tissue_point: Vector3<f64>,
}

impl Anatomy {
    /// Builds the anatomy of a subject (deterministic in the subject's seed).
    pub fn new(subject: &Subject) -> Anatomy {
        let mut r = rng(subject.seed ^ 0xA4A7_0111);
        let a = subject.half_width_m;
        let depth = subject.depth_m;
        let f = subject.fat_m;
        let m = subject.muscle_m;
        let zc = 0.45 * depth;
        let torso = Torso {
            half_width_m: a,
            centre_z_m: zc,
            top_half_depth_m: depth - zc,
            bottom_half_depth_m: 1.15 * zc,
            half_length_m: 0.32,
            surface_amplitude_m: subject.breathing.surface_amplitude_m,
        };
        let z_in = depth - f - m;
        let z_back = 0.6 * f + 0.035;
        let z_sp = z_back + 0.030 + jitter(&mut r, 0.003);
        let mut prims = Vec::new();

        // Great vessels (static).
        let aorta_r = 0.0105 + jitter(&mut r, 0.0015);
        let x_a = 0.008 + jitter(&mut r, 0.004);
        let za0 = z_sp + 0.016 + 0.003 + aorta_r;
        let aorta_caudal = Vector3::new(x_a, -0.12, za0);
        let aorta_cranial = Vector3::new(x_a, 0.17, za0 - 0.004);
        let on_aorta = |y: f64| {
            aorta_caudal
                + (aorta_cranial - aorta_caudal)
                    * ((y - aorta_caudal.y) / (aorta_cranial.y - aorta_caudal.y))
        };
        prims.push(Prim::capsule(
            Tissue::Blood,
            Motion::Static,
            aorta_caudal,
            aorta_cranial,
            aorta_r,
        ));
        let y_coeliac = 0.035 + jitter(&mut r, 0.006);
        let coeliac_origin = on_aorta(y_coeliac);
        let coeliac_dir = Vector3::new(0.0, 0.5, 0.866);
        prims.push(Prim::capsule(
            Tissue::Blood,
            Motion::Static,
            coeliac_origin,
            coeliac_origin + coeliac_dir * (aorta_r + 0.018),
            0.0035,
        ));
        let sma_origin = on_aorta(y_coeliac - 0.012);
        let sma_dir = Vector3::new(0.0, -0.6, 0.8);
        prims.push(Prim::capsule(
            Tissue::Blood,
            Motion::Static,
            sma_origin,
            sma_origin + sma_dir * (aorta_r + 0.05),
            0.003,
        ));
        let ivc_r = 0.0095 + jitter(&mut r, 0.001);
        let x_ivc = -0.022 + jitter(&mut r, 0.003);
        let z_ivc = z_sp + 0.016 + 0.002 + ivc_r;
        let ivc_caudal = Vector3::new(x_ivc, -0.12, z_ivc);
        let ivc_cranial = Vector3::new(x_ivc - 0.004, 0.19, z_ivc + 0.01);
        prims.push(Prim::capsule(
            Tissue::Blood,
            Motion::Static,
            ivc_caudal,
            ivc_cranial,
            ivc_r,
        ));

        // Kidneys.
        let kidney = |r: &mut rand_chacha::ChaCha8Rng, side: f64, y: f64| {
            let centre = Vector3::new(
                side * (0.46 * a + jitter(r, 0.005)),
                y + jitter(r, 0.008),
                z_sp - 0.002 + jitter(r, 0.003),
            );
            let tilt = (14.0f64 + jitter(r, 4.0)).to_radians();
            let long_axis = Vector3::new(-side * tilt.sin(), tilt.cos(), -0.17).normalize();
            let lateral0 = Vector3::new(side, 0.0, 0.0);
            let lateral = (lateral0 - long_axis * long_axis.dot(&lateral0)).normalize();
            let mut anterior = long_axis.cross(&lateral);
            if anterior.z < 0.0 {
                anterior = -anterior;
            }
            let turn = (35.0f64 + jitter(r, 6.0)).to_radians();
            let hilum_dir = (-lateral * turn.cos() + anterior * turn.sin()).normalize();
            let half_axes_m = Vector3::new(
                0.052 + jitter(r, 0.004),
                0.027 + jitter(r, 0.002),
                0.021 + jitter(r, 0.002),
            );
            KidneyFrame {
                centre,
                long_axis,
                hilum_dir,
                half_axes_m,
                hilum: centre + hilum_dir * half_axes_m.y,
            }
        };
        let left_kidney = kidney(&mut r, 1.0, -0.005);
        let right_kidney = kidney(&mut r, -1.0, -0.022);
        for (k, side) in [(left_kidney, 1.0), (right_kidney, -1.0)] {
            let third = k.long_axis.cross(&k.hilum_dir);
            let axes = [k.long_axis, k.hilum_dir, third];
            let vessel_root = k.centre + k.hilum_dir * (0.55 * k.half_axes_m.y);
            let aorta_at = on_aorta(k.hilum.y);
            prims.push(Prim::capsule(
                Tissue::Blood,
                Motion::Organ,
                vessel_root,
                aorta_at,
                0.0028,
            ));
            let ivc_at = Vector3::new(x_ivc, k.hilum.y + 0.004, z_ivc);
            if side > 0.0 {
                let bridge = Vector3::new(x_a, k.hilum.y + 0.004, aorta_at.z + aorta_r + 0.006);
                prims.push(Prim::capsule(
                    Tissue::Blood,
                    Motion::Organ,
                    vessel_root + third * 0.006,
                    bridge,
                    0.004,
                ));
                prims.push(Prim::capsule(
                    Tissue::Blood,
                    Motion::Static,
                    bridge,
                    ivc_at,
                    0.004,
                ));
            } else {
                prims.push(Prim::capsule(
                    Tissue::Blood,
                    Motion::Organ,
                    vessel_root + third * 0.006,
                    ivc_at,
                    0.0045,
                ));
            }
            let h = k.half_axes_m;
            prims.push(Prim::ellipsoid(
                Tissue::RenalSinus,
                Motion::Organ,
                k.centre + k.hilum_dir * 0.010,
                axes,
                [0.62 * h.x, 0.45 * h.y, 0.45 * h.z],
            ));
            prims.push(Prim::ellipsoid(
                Tissue::KidneyCortex,
                Motion::Organ,
                k.centre,
                axes,
                [h.x, h.y, h.z],
            ));
        }

        // Spine (static): vertebral bodies with discs, posterior elements.
        prims.push(Prim {
            shape: Shape::Vertebrae {
                cx: 0.0,
                cz: z_sp,
                inv_rx: 1.0 / 0.022,
                inv_rz: 1.0 / 0.016,
                y0: -0.30,
                y1: 0.30,
                pitch: 0.034,
                disc: 0.007,
            },
            tissue: Tissue::Bone,
            motion: Motion::Static,
        });
        prims.push(Prim::capsule(
            Tissue::Bone,
            Motion::Static,
            Vector3::new(0.0, -0.3, z_sp - 0.032),
            Vector3::new(0.0, 0.3, z_sp - 0.032),
            0.014,
        ));
        for side in [-1.0, 1.0] {
            prims.push(Prim::capsule(
                Tissue::Muscle,
                Motion::Static,
                Vector3::new(side * 0.047, -0.28, z_sp - 0.004),
                Vector3::new(side * 0.032, 0.0, z_sp),
                0.016,
            ));
        }

        // Liver, gallbladder, heart, spleen, lungs (move with breathing).
        let dome_y = 0.145 + jitter(&mut r, 0.008);
        let xiphoid_y = 0.13 + jitter(&mut r, 0.006);
        let liver_ry = 0.075;
        let z_liver = z_back + 0.5 * (z_in - z_back) - 0.005;
        let liver_rz = 0.40 * (z_in - z_back);
        let liver_centre = Vector3::new(
            -0.42 * a + jitter(&mut r, 0.004),
            dome_y - liver_ry,
            z_liver,
        );
        let liver_dome = liver_centre + Vector3::new(0.0, liver_ry, 0.0);
        let ivc_top = Vector3::new(x_ivc - 0.003, dome_y - 0.02, z_ivc + 0.012);
        prims.push(Prim::capsule(
            Tissue::Blood,
            Motion::Organ,
            ivc_top,
            Vector3::new(-0.09, dome_y - 0.065, z_liver + 0.015),
            0.0042,
        ));
        prims.push(Prim::capsule(
            Tissue::Blood,
            Motion::Organ,
            ivc_top,
            Vector3::new(-0.035, dome_y - 0.08, z_liver + 0.04),
            0.0038,
        ));
        prims.push(Prim::capsule(
            Tissue::Blood,
            Motion::Organ,
            ivc_top,
            Vector3::new(0.03, dome_y - 0.06, z_in - 0.03),
            0.0032,
        ));
        prims.push(Prim::aligned(
            Tissue::Fluid,
            Motion::Organ,
            Vector3::new(-0.05, dome_y - 0.125, z_in - 0.03),
            [0.012, 0.03, 0.012],
        ));
        let heart_centre = Vector3::new(0.015, dome_y + 0.075, z_in - 0.05);
        prims.push(Prim::aligned(
            Tissue::Blood,
            Motion::Organ,
            heart_centre,
            [0.04, 0.036, 0.03],
        ));
        prims.push(Prim::aligned(
            Tissue::Muscle,
            Motion::Organ,
            heart_centre,
            [0.06, 0.055, 0.045],
        ));
        prims.push(Prim::aligned(
            Tissue::Liver,
            Motion::Organ,
            liver_centre,
            [0.60 * a, liver_ry, liver_rz],
        ));
        prims.push(Prim::aligned(
            Tissue::Liver,
            Motion::Organ,
            Vector3::new(0.035, xiphoid_y - 0.005, z_in - 0.028),
            [0.42 * a, 0.05, 0.03],
        ));
        prims.push(Prim::aligned(
            Tissue::Spleen,
            Motion::Organ,
            Vector3::new(0.62 * a, dome_y - 0.07, z_back + 0.04),
            [0.035, 0.06, 0.028],
        ));
        prims.push(Prim::aligned(
            Tissue::Lung,
            Motion::Organ,
            Vector3::new(-0.5 * a, dome_y + 0.11, z_liver),
            [0.55 * a, 0.115, liver_rz + 0.01],
        ));
        prims.push(Prim::aligned(
            Tissue::Lung,
            Motion::Organ,
            Vector3::new(0.5 * a, dome_y + 0.10, z_liver),
            [0.55 * a, 0.11, liver_rz + 0.01],
        ));

        // Bowel gas pockets in the lower abdomen, away from the five target regions.
        for _ in 0..5 {
            let c = Vector3::new(
                jitter(&mut r, 0.07),
                -0.09 - uniform(&mut r, 0.0, 0.12),
                z_in - 0.02 - uniform(&mut r, 0.0, 0.03),
            );
            let rad = uniform(&mut r, 0.008, 0.015);
            prims.push(Prim::aligned(
                Tissue::Gas,
                Motion::Viscera,
                c,
                [rad, rad * 1.3, rad * 0.8],
            ));
        }
        assert!(prims.len() <= 64, "primitive masks are 64 bits wide");

        let landmarks = Landmarks {
            aorta_caudal,
            aorta_cranial,
            aorta_radius_m: aorta_r,
            coeliac_origin,
            xiphoid_y_m: xiphoid_y,
            costal_slope: 0.45,
            liver_dome,
            left_kidney,
            right_kidney,
        };
        Anatomy {
            torso,
            landmarks,
            fat_m: f,
            muscle_m: m,
            organ_amplitude_m: subject.breathing.organ_amplitude_m,
            prims,
        }
    }

    /// Precomputes breathing-dependent quantities for state `s` in `[0, 1]`.
    pub fn breath_frame(&self, s: f64) -> BreathFrame {
        let t = &self.torso;
        let top_m = t.top_at(s);
        let offsets = [
            0.0,
            SKIN_M,
            self.fat_m,
            self.fat_m + self.muscle_m,
            self.fat_m + self.muscle_m + RIB_DEPTH_EXTRA_M,
        ];
        let layers = offsets.map(|d| {
            [
                1.0 / (t.half_width_m - d),
                1.0 / (top_m - d),
                1.0 / (t.bottom_half_depth_m - d),
            ]
        });
        BreathFrame {
            state: s,
            organ_shift_m: self.organ_amplitude_m * s,
            top_m,
            layers,
        }
    }

    /// Mask of every primitive.
    pub(crate) fn all_mask(&self) -> u64 {
        if self.prims.len() >= 64 {
            u64::MAX
        } else {
            (1u64 << self.prims.len()) - 1
        }
    }

    /// For the ray `o + t d` (|d| = 1, patient frame) sampled at `t_k = (k + 0.5) dt`, the sample
    /// ranges `[k0, k1]` in which each primitive can be hit, as `(bit, k0, k1)`, at this breath.
    pub(crate) fn ray_spans(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        dt: f64,
        samples: usize,
        breath: &BreathFrame,
        out: &mut Vec<(u64, usize, usize)>,
    ) {
        out.clear();
        let last = samples as f64 - 1.0;
        for (i, prim) in self.prims.iter().enumerate() {
            let shift = self.motion_shift(prim.motion, breath);
            let q = Vector3::new(o.x, o.y + shift, o.z);
            if let Some((t0, t1)) = prim.ray_interval(&q, d) {
                let k0 = (t0 / dt - 0.5 - 1.0).floor().max(0.0);
                let k1 = (t1 / dt - 0.5 + 1.0).ceil().min(last);
                if k1 >= 0.0 && k0 <= last && k0 <= k1 {
                    out.push((1u64 << i, k0 as usize, k1 as usize));
                }
            }
        }
    }

    #[inline]
    fn motion_shift(&self, motion: Motion, breath: &BreathFrame) -> f64 {
        match motion {
            Motion::Static => 0.0,
            Motion::Organ => breath.organ_shift_m,
            Motion::Viscera => 0.5 * breath.organ_shift_m,
        }
    }

    /// Tissue at a patient-frame point.
    pub fn label(&self, p: &Vector3<f64>, breath: &BreathFrame) -> Label {
        self.label_masked(p, breath, self.all_mask())
    }

    /// [`Anatomy::label`] restricted to the primitives in `mask` (see `Anatomy::ray_spans`).
    #[inline]
    pub(crate) fn label_masked(&self, p: &Vector3<f64>, breath: &BreathFrame, mask: u64) -> Label {
        let t = &self.torso;
        let fixed = |tissue| Label {
            tissue,
            tissue_point: *p,
        };
        if p.z < 0.0 {
            return fixed(if p.z > -0.06 {
                Tissue::Bed
            } else {
                Tissue::Air
            });
        }
        if p.y.abs() > t.half_length_m {
            return fixed(Tissue::Air);
        }
        let dz = p.z - t.centre_z_m;
        let upper = dz >= 0.0;
        let rho2 = |level: usize| {
            let l = &breath.layers[level];
            let v = dz * if upper { l[1] } else { l[2] };
            let u = p.x * l[0];
            u * u + v * v
        };
        if rho2(0) >= 1.0 {
            return fixed(Tissue::Air);
        }
        if rho2(2) >= 1.0 {
            // Skin and fat move with the surface: stretch back to end-expiration.
            let z = if upper {
                t.centre_z_m + dz * t.top_half_depth_m / breath.top_m
            } else {
                p.z
            };
            let tissue = if rho2(1) >= 1.0 {
                Tissue::Skin
            } else {
                Tissue::Fat
            };
            return Label {
                tissue,
                tissue_point: Vector3::new(p.x, p.y, z),
            };
        }
        if rho2(4) >= 1.0 {
            let costal = self.landmarks.xiphoid_y_m - self.landmarks.costal_slope * p.x.abs();
            if p.y > costal && (p.y - costal).rem_euclid(RIB_PITCH_M) < RIB_THICKNESS_M {
                return fixed(Tissue::Bone);
            }
            if rho2(3) >= 1.0 {
                return fixed(Tissue::Muscle);
            }
        }
        let mut bits = mask;
        while bits != 0 {
            let i = bits.trailing_zeros() as usize;
            bits &= bits - 1;
            let prim = &self.prims[i];
            let shift = self.motion_shift(prim.motion, breath);
            let q = Vector3::new(p.x, p.y + shift, p.z);
            if let Some(tissue) = prim.test(&q) {
                return Label {
                    tissue,
                    tissue_point: q,
                };
            }
        }
        Label {
            tissue: Tissue::Bowel,
            tissue_point: Vector3::new(p.x, p.y + 0.5 * breath.organ_shift_m, p.z),
        }
    }

    /// Costal margin level (`y`) at lateral position `x`.
    pub fn costal_margin_y(&self, x: f64) -> f64 {
        self.landmarks.xiphoid_y_m - self.landmarks.costal_slope * x.abs()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn anatomy() -> Anatomy {
        Anatomy::new(&Subject::held_out()[1])
    }

    #[test]
    fn labels_at_known_points() {
        let an = anatomy();
        let b = an.breath_frame(0.0);
        let l = an.landmarks;
        let top = an.torso.surface_z(0.0, 0.0, 0.0).unwrap();
        assert_eq!(
            an.label(&Vector3::new(0.0, 0.0, top + 0.01), &b).tissue,
            Tissue::Air
        );
        assert_eq!(
            an.label(&Vector3::new(0.0, 0.0, top - 0.001), &b).tissue,
            Tissue::Skin
        );
        assert_eq!(
            an.label(&Vector3::new(0.0, -0.1, top - an.fat_m * 0.5 - 0.001), &b)
                .tissue,
            Tissue::Fat
        );
        assert_eq!(
            an.label(&Vector3::new(0.0, 0.0, -0.01), &b).tissue,
            Tissue::Bed
        );
        assert_eq!(
            an.label(&((l.aorta_caudal + l.aorta_cranial) * 0.5), &b)
                .tissue,
            Tissue::Blood
        );
        assert_eq!(
            an.label(&l.left_kidney.centre, &b).tissue,
            Tissue::RenalSinus
        );
        let cortex =
            l.left_kidney.centre + l.left_kidney.long_axis * (0.85 * l.left_kidney.half_axes_m.x);
        assert_eq!(an.label(&cortex, &b).tissue, Tissue::KidneyCortex);
        assert_eq!(
            an.label(&(l.liver_dome - Vector3::new(0.0, 0.02, 0.0)), &b)
                .tissue,
            Tissue::Liver
        );
        let vertebra = Vector3::new(0.0, 0.02, l.aorta_caudal.z - l.aorta_radius_m - 0.014);
        assert!(matches!(
            an.label(&vertebra, &b).tissue,
            Tissue::Bone | Tissue::Cartilage
        ));
        // A rib above the costal margin, just under the muscle layer at the midclavicular line.
        let x = -0.5 * an.torso.half_width_m;
        let y = an.costal_margin_y(x) + 0.005;
        let z = an.torso.surface_z(x, y, 0.0).unwrap() - an.fat_m - an.muscle_m - 0.002;
        assert_eq!(an.label(&Vector3::new(x, y, z), &b).tissue, Tissue::Bone);
    }

    #[test]
    fn breathing_moves_organs_but_keeps_tissue_coordinates() {
        let an = anatomy();
        let k = an.landmarks.left_kidney;
        let pole = k.centre + k.long_axis * (k.half_axes_m.x * 0.95);
        let exp = an.breath_frame(0.0);
        let insp = an.breath_frame(1.0);
        assert_eq!(an.label(&pole, &exp).tissue, Tissue::KidneyCortex);
        assert_ne!(an.label(&pole, &insp).tissue, Tissue::KidneyCortex);
        let moved = pole - Vector3::new(0.0, an.organ_amplitude_m, 0.0);
        let l = an.label(&moved, &insp);
        assert_eq!(l.tissue, Tissue::KidneyCortex);
        assert!((l.tissue_point - pole).norm() < 1e-12);
        let top0 = an.torso.surface_z(0.0, 0.0, 0.0).unwrap();
        let top1 = an.torso.surface_z(0.0, 0.0, 1.0).unwrap();
        assert!(top1 - top0 > 0.0015 && top1 - top0 < 0.005);
    }

    #[test]
    fn ray_spans_do_not_change_labels() {
        let an = anatomy();
        let b = an.breath_frame(0.7);
        let mut spans = Vec::new();
        for (o, d) in [
            (
                Vector3::new(0.12, 0.0, 0.16),
                Vector3::new(-0.6, 0.05, -0.8),
            ),
            (Vector3::new(0.0, 0.03, 0.2), Vector3::new(0.0, 0.0, -1.0)),
            (
                Vector3::new(-0.07, 0.07, 0.19),
                Vector3::new(0.0, 0.57, -0.82),
            ),
        ] {
            let d = d.normalize();
            let dt = 0.16 / 400.0;
            an.ray_spans(&o, &d, dt, 400, &b, &mut spans);
            for k in 0..400 {
                let p = o + d * ((k as f64 + 0.5) * dt);
                let mask = spans
                    .iter()
                    .filter(|(_, k0, k1)| *k0 <= k && k <= *k1)
                    .fold(0, |m, (bit, _, _)| m | bit);
                assert_eq!(
                    an.label(&p, &b),
                    an.label_masked(&p, &b, mask),
                    "sample {k}"
                );
            }
        }
    }

    #[test]
    fn torso_ray_and_distance_agree() {
        let an = anatomy();
        let o = Vector3::new(0.05, 0.0, 0.6);
        let d = Vector3::new(0.0, 0.0, -1.0);
        let (t, n) = an.torso.ray_hit(&o, &d, 0.3).unwrap();
        let hit = o + d * t;
        assert!((hit.z - an.torso.surface_z(0.05, 0.0, 0.3).unwrap()).abs() < 1e-9);
        assert!(an.torso.signed_distance(&hit, 0.3).0.abs() < 1e-9);
        assert!(n.z > 0.9);
        let inside = hit - n * 0.01;
        let (sd, _) = an.torso.signed_distance(&inside, 0.3);
        assert!((sd + 0.01).abs() < 1e-3);
    }
}
