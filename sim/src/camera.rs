//! Side and wrist cameras: ray casting of the analytic scene (torso with head and legs, bed,
//! floor, probe, holder and a simplified arm), Lambert shading, and a side depth image.
//!
//! The side camera stands across the bed from the robot, looking at the abdomen; the wrist
//! camera rides on the probe holder, looking along the beam past the probe. The arm is drawn as
//! capsules from the base through an elbow found by two-link inverse kinematics (UR7e upper arm
//! 0.425 m, forearm 0.392 m) to the flange; it is a picture, not the robot's kinematics.

use crate::patient::VirtualPatient;
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use policy_api::Image;

/// A pinhole camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PinholeCamera {
    /// Camera centre, base frame, m.
    pub eye: Vector3<f64>,
    /// Unit viewing direction.
    pub forward: Vector3<f64>,
    /// Unit image-right direction.
    pub right: Vector3<f64>,
    /// Unit image-down direction.
    pub down: Vector3<f64>,
    /// Horizontal field of view, rad.
    pub fov_rad: f64,
    /// Image width, px.
    pub width: usize,
    /// Image height, px.
    pub height: usize,
}

impl PinholeCamera {
    /// A camera at `eye` looking at `target`, with `up` roughly up in the image.
    pub fn look_at(
        eye: Vector3<f64>,
        target: Vector3<f64>,
        up: Vector3<f64>,
        fov_rad: f64,
        width: usize,
        height: usize,
    ) -> Self {
        let forward = (target - eye).normalize();
        let right = forward.cross(&up).normalize();
        let down = forward.cross(&right);
        Self {
            eye,
            forward,
            right,
            down,
            fov_rad,
            width,
            height,
        }
    }

    /// The fixed side camera (base frame), `size x size` px.
    pub fn side(size: usize) -> Self {
        Self::look_at(
            Vector3::new(1.35, 0.55, 0.65),
            Vector3::new(0.52, -0.02, 0.08),
            Vector3::z(),
            55f64.to_radians(),
            size,
            size,
        )
    }

    /// The wrist camera for a probe at `tcp` (base frame), `size x size` px.
    pub fn wrist(tcp: &Isometry3<f64>, size: usize) -> Self {
        let eye = tcp * Point3::new(0.0, -0.09, -0.11);
        let target = tcp * Point3::new(0.0, 0.01, 0.025);
        let up = tcp.rotation * Vector3::x();
        Self::look_at(
            eye.coords,
            target.coords,
            up,
            70f64.to_radians(),
            size,
            size,
        )
    }

    /// Unit ray directions of every pixel, row-major.
    fn rays(&self) -> Vec<Vector3<f64>> {
        let t = (0.5 * self.fov_rad).tan();
        let aspect = self.height as f64 / self.width as f64;
        let mut out = Vec::with_capacity(self.width * self.height);
        for row in 0..self.height {
            let v = ((row as f64 + 0.5) / self.height as f64 * 2.0 - 1.0) * t * aspect;
            for col in 0..self.width {
                let u = ((col as f64 + 0.5) / self.width as f64 * 2.0 - 1.0) * t;
                out.push((self.forward + self.right * u + self.down * v).normalize());
            }
        }
        out
    }

    #[cfg(test)]
    fn ray(&self, col: usize, row: usize) -> Vector3<f64> {
        let t = (0.5 * self.fov_rad).tan();
        let u = ((col as f64 + 0.5) / self.width as f64 * 2.0 - 1.0) * t;
        let v = ((row as f64 + 0.5) / self.height as f64 * 2.0 - 1.0) * t * self.height as f64
            / self.width as f64;
        (self.forward + self.right * u + self.down * v).normalize()
    }
}

/// A depth image: distance along the optical axis per pixel, m (0 where nothing is hit).
#[derive(Clone, Debug, PartialEq)]
pub struct DepthImage {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Row-major depths, m.
    pub depth_m: Vec<f32>,
    /// The camera that took it (for back-projection).
    pub camera: PinholeCamera,
}

#[derive(Clone, Copy, Debug)]
enum Solid {
    Capsule {
        a: Vector3<f64>,
        b: Vector3<f64>,
        r: f64,
    },
    Sphere {
        c: Vector3<f64>,
        r: f64,
    },
    /// Box in its own frame: `frame` maps box coordinates to base (`inv` is its inverse
    /// rotation as a matrix, `rot` the rotation).
    Cuboid {
        frame: Isometry3<f64>,
        inv: Matrix3<f64>,
        rot: Matrix3<f64>,
        lo: Vector3<f64>,
        hi: Vector3<f64>,
    },
}

#[derive(Clone, Copy, Debug)]
struct Object {
    solid: Solid,
    colour: [f64; 3],
}

impl Object {
    fn bounding_sphere(&self) -> (Vector3<f64>, f64) {
        match &self.solid {
            Solid::Capsule { a, b, r } => ((a + b) * 0.5, (b - a).norm() * 0.5 + r),
            Solid::Sphere { c, r } => (*c, *r),
            Solid::Cuboid { frame, lo, hi, .. } => (
                (frame * Point3::from((lo + hi) * 0.5)).coords,
                (hi - lo).norm() * 0.5,
            ),
        }
    }
}

/// An object prepared for rays from one eye: bounding-sphere terms precomputed.
#[derive(Clone, Copy, Debug)]
struct Prepared {
    object: Object,
    /// `eye - centre` of the bounding sphere.
    oc: Vector3<f64>,
    /// `|eye - centre|^2 - r^2`.
    c: f64,
}

const SKIN: [f64; 3] = [0.86, 0.66, 0.55];
const BED: [f64; 3] = [0.30, 0.47, 0.62];
const FLOOR: [f64; 3] = [0.45, 0.45, 0.47];
const WALL: [f64; 3] = [0.78, 0.78, 0.74];
const PROBE: [f64; 3] = [0.92, 0.92, 0.94];
const HOLDER: [f64; 3] = [0.25, 0.25, 0.28];
const ARM: [f64; 3] = [0.62, 0.72, 0.82];
const FLOOR_Z_M: f64 = -0.80;

/// The scene at one instant.
struct Scene<'a> {
    patient: &'a VirtualPatient,
    patient_pose: Isometry3<f64>,
    breath: f64,
    /// Bed, head and legs first (static while the patient does not move), then the rest.
    objects: Vec<Object>,
    static_count: usize,
    light: Vector3<f64>,
}

impl<'a> Scene<'a> {
    fn new(patient: &'a VirtualPatient, tcp: &Isometry3<f64>, time_s: f64) -> Self {
        let pp = patient.patient_pose_at(time_s);
        let probe = patient.probe;
        let mut objects = Vec::new();
        let bed_frame = pp;
        objects.push(Object {
            solid: Solid::Cuboid {
                frame: bed_frame,
                inv: bed_frame
                    .rotation
                    .inverse()
                    .to_rotation_matrix()
                    .into_inner(),
                rot: bed_frame.rotation.to_rotation_matrix().into_inner(),
                lo: Vector3::new(-0.35, -1.0, -0.25),
                hi: Vector3::new(0.35, 1.0, 0.0),
            },
            colour: BED,
        });
        let head = pp * Point3::new(0.0, 0.44, 0.11);
        objects.push(Object {
            solid: Solid::Sphere {
                c: head.coords,
                r: 0.10,
            },
            colour: SKIN,
        });
        for side in [-1.0, 1.0] {
            let a = pp * Point3::new(side * 0.085, -0.30, 0.09);
            let b = pp * Point3::new(side * 0.10, -0.95, 0.07);
            objects.push(Object {
                solid: Solid::Capsule {
                    a: a.coords,
                    b: b.coords,
                    r: 0.075,
                },
                colour: SKIN,
            });
        }
        objects.push(Object {
            solid: Solid::Cuboid {
                frame: *tcp,
                inv: tcp.rotation.inverse().to_rotation_matrix().into_inner(),
                rot: tcp.rotation.to_rotation_matrix().into_inner(),
                lo: Vector3::new(
                    -probe.body_half_x_m,
                    -probe.body_half_y_m,
                    -probe.body_length_m,
                ),
                hi: Vector3::new(probe.body_half_x_m, probe.body_half_y_m, -0.004),
            },
            colour: PROBE,
        });
        let holder_a = tcp * Point3::new(0.0, 0.0, -probe.body_length_m);
        let flange = tcp * Point3::new(0.0, 0.0, -probe.body_length_m - probe.holder_length_m);
        objects.push(Object {
            solid: Solid::Capsule {
                a: holder_a.coords,
                b: flange.coords,
                r: 0.028,
            },
            colour: HOLDER,
        });
        // Arm: base column, shoulder, elbow by two-link IK in the vertical plane, wrist, flange.
        let shoulder = Vector3::new(0.0, 0.0, 0.163);
        let wrist = flange.coords - Vector3::new(0.0, 0.0, -0.1);
        let (l1, l2) = (0.425, 0.392);
        let to_wrist = wrist - shoulder;
        let dist = to_wrist.norm().clamp(0.05, l1 + l2 - 1e-6);
        let dir = to_wrist / to_wrist.norm().max(1e-9);
        let along = (l1 * l1 - l2 * l2 + dist * dist) / (2.0 * dist);
        let up_perp = {
            let z = Vector3::z();
            let p = z - dir * z.dot(&dir);
            if p.norm() > 1e-6 {
                p.normalize()
            } else {
                Vector3::x()
            }
        };
        let elbow = shoulder + dir * along + up_perp * (l1 * l1 - along * along).max(0.0).sqrt();
        objects.push(Object {
            solid: Solid::Capsule {
                a: Vector3::new(0.0, 0.0, -0.05),
                b: shoulder,
                r: 0.065,
            },
            colour: ARM,
        });
        objects.push(Object {
            solid: Solid::Capsule {
                a: shoulder,
                b: elbow,
                r: 0.055,
            },
            colour: ARM,
        });
        objects.push(Object {
            solid: Solid::Capsule {
                a: elbow,
                b: wrist,
                r: 0.045,
            },
            colour: ARM,
        });
        objects.push(Object {
            solid: Solid::Capsule {
                a: wrist,
                b: flange.coords,
                r: 0.038,
            },
            colour: ARM,
        });
        Scene {
            patient,
            patient_pose: pp,
            breath: patient.breathing_state(time_s),
            objects,
            static_count: 4,
            light: Vector3::new(0.3, 0.4, 1.0).normalize(),
        }
    }

    fn prepare(&self, eye: &Vector3<f64>) -> Vec<Prepared> {
        self.objects
            .iter()
            .map(|object| {
                let (centre, r) = object.bounding_sphere();
                let oc = eye - centre;
                Prepared {
                    object: *object,
                    oc,
                    c: oc.norm_squared() - r * r,
                }
            })
            .collect()
    }

    /// Nearest hit of the static layer (floor, bed, head, legs).
    fn trace_static(
        &self,
        eye: &Vector3<f64>,
        prepared: &[Prepared],
        d: &Vector3<f64>,
    ) -> Option<Hit> {
        let mut best = None;
        if d.z < -1e-9 {
            best = Some(((FLOOR_Z_M - eye.z) / d.z, Vector3::z(), FLOOR));
        }
        closest(&prepared[..self.static_count], eye, d, best)
    }

    /// Nearest hit of the moving layer (torso, probe, arm), given the static hit.
    fn trace_dynamic(
        &self,
        eye: &Vector3<f64>,
        eye_patient: &Vector3<f64>,
        prepared: &[Prepared],
        d: &Vector3<f64>,
        static_hit: Option<Hit>,
    ) -> Option<Hit> {
        let mut best = static_hit;
        let pd = self.patient_pose.inverse_transform_vector(d);
        if let Some((t, n)) = self
            .patient
            .anatomy
            .torso
            .ray_hit(eye_patient, &pd, self.breath)
            && best.is_none_or(|(bt, _, _)| t < bt)
        {
            best = Some((t, self.patient_pose.rotation * n, SKIN));
        }
        closest(&prepared[self.static_count..], eye, d, best)
    }

    fn shade(&self, n: &Vector3<f64>, d: &Vector3<f64>, colour: [f64; 3]) -> [u8; 3] {
        let n = if n.dot(d) > 0.0 { -n } else { *n };
        let lambert = 0.35 + 0.65 * n.dot(&self.light).max(0.0);
        colour.map(|c| (c * lambert * 255.0).clamp(0.0, 255.0) as u8)
    }
}

/// Distance along the ray, normal, colour.
type Hit = (f64, Vector3<f64>, [f64; 3]);

fn closest(
    prepared: &[Prepared],
    eye: &Vector3<f64>,
    d: &Vector3<f64>,
    mut best: Option<Hit>,
) -> Option<Hit> {
    for p in prepared {
        // Bounding-sphere rejection: missed, or entirely farther than the best hit.
        let b = p.oc.dot(d);
        let h = b * b - p.c;
        if h < 0.0 || best.is_some_and(|(bt, _, _)| -b - h.sqrt() > bt) {
            continue;
        }
        if let Some((t, n)) = intersect(&p.object.solid, eye, d)
            && t > 1e-6
            && best.is_none_or(|(bt, _, _)| t < bt)
        {
            best = Some((t, n, p.object.colour));
        }
    }
    best
}

fn intersect(solid: &Solid, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<(f64, Vector3<f64>)> {
    match solid {
        Solid::Sphere { c, r } => {
            let oc = o - c;
            let b = oc.dot(d);
            let h = b * b - (oc.norm_squared() - r * r);
            if h < 0.0 {
                return None;
            }
            let t = -b - h.sqrt();
            (t > 0.0).then(|| (t, (o + d * t - c) / *r))
        }
        Solid::Capsule { a, b, r } => {
            let ba = b - a;
            let oa = o - a;
            let baba = ba.norm_squared();
            let bard = ba.dot(d);
            let baoa = ba.dot(&oa);
            let rdoa = d.dot(&oa);
            let oaoa = oa.norm_squared();
            let qa = baba - bard * bard;
            let qb = baba * rdoa - baoa * bard;
            let qc = baba * oaoa - baoa * baoa - r * r * baba;
            let h = qb * qb - qa * qc;
            if h < 0.0 {
                return None;
            }
            let t = (-qb - h.sqrt()) / qa;
            let y = baoa + t * bard;
            if t > 0.0 && y > 0.0 && y < baba {
                let p = oa + d * t;
                return Some((t, (p - ba * (y / baba)) / *r));
            }
            let cap = if y <= 0.0 { *a } else { *b };
            intersect(&Solid::Sphere { c: cap, r: *r }, o, d)
        }
        Solid::Cuboid {
            frame,
            inv,
            rot,
            lo,
            hi,
        } => {
            let lo_ = inv * (o - frame.translation.vector);
            let ld = inv * d;
            let (mut t0, mut t1) = (f64::MIN, f64::MAX);
            let mut axis = 0;
            for i in 0..3 {
                if ld[i].abs() < 1e-12 {
                    if lo_[i] < lo[i] || lo_[i] > hi[i] {
                        return None;
                    }
                    continue;
                }
                let (mut a, mut b) = ((lo[i] - lo_[i]) / ld[i], (hi[i] - lo_[i]) / ld[i]);
                if a > b {
                    std::mem::swap(&mut a, &mut b);
                }
                if a > t0 {
                    t0 = a;
                    axis = i;
                }
                t1 = t1.min(b);
            }
            if t0 > t1 || t0 <= 0.0 {
                return None;
            }
            let mut n = Vector3::zeros();
            n[axis] = -ld[axis].signum();
            Some((t0, rot * n))
        }
    }
}

/// Static-layer hits of one camera, reused while the camera and the patient pose stay put.
#[derive(Clone, Debug, Default)]
pub struct StaticLayerCache {
    key: Option<(PinholeCamera, Isometry3<f64>)>,
    hits: Vec<Option<Hit>>,
}

fn render_pass(
    camera: &PinholeCamera,
    patient: &VirtualPatient,
    tcp: &Isometry3<f64>,
    time_s: f64,
    want_depth: bool,
    cache: Option<&mut StaticLayerCache>,
) -> (Image, Option<DepthImage>) {
    let scene = Scene::new(patient, tcp, time_s);
    let prepared = scene.prepare(&camera.eye);
    let eye_patient = scene
        .patient_pose
        .inverse_transform_point(&Point3::from(camera.eye))
        .coords;
    let (w, h) = (camera.width, camera.height);
    let n = w * h;
    let rays = camera.rays();
    let cached: Option<&[Option<Hit>]> = match cache {
        Some(cache) => {
            let key = (*camera, scene.patient_pose);
            if cache.key != Some(key) || cache.hits.len() != n {
                cache.hits = rays
                    .iter()
                    .map(|d| scene.trace_static(&camera.eye, &prepared, d))
                    .collect();
                cache.key = Some(key);
            }
            Some(&cache.hits)
        }
        None => None,
    };
    let trace = |idx: usize| {
        let d = &rays[idx];
        let static_hit = match cached {
            Some(hits) => hits[idx],
            None => scene.trace_static(&camera.eye, &prepared, d),
        };
        scene.trace_dynamic(&camera.eye, &eye_patient, &prepared, d, static_hit)
    };
    let wall = WALL.map(|c| (c * 255.0) as u8);
    let finish = |idx: usize, hit: &Option<Hit>| match hit {
        Some((t, nrm, c)) => (
            scene.shade(nrm, &rays[idx], *c),
            (t * rays[idx].dot(&camera.forward)) as f32,
        ),
        None => (wall, 0.0),
    };
    // Adaptive sampling: trace every other pixel (and the last row and column), then fill each
    // remaining pixel by interpolation where its traced neighbours see the same smooth surface
    // (same material, depth within 3 %, normals within about 14 degrees), else trace it.
    let mut hits: Vec<Option<Hit>> = vec![None; n];
    let mut rgb = vec![[0u8; 3]; n];
    let mut depth = vec![0f32; n];
    let coarse = |i: usize, len: usize| i.is_multiple_of(2) || i == len - 1;
    for r in (0..h).filter(|&r| coarse(r, h)) {
        for c in (0..w).filter(|&c| coarse(c, w)) {
            let idx = r * w + c;
            hits[idx] = trace(idx);
            (rgb[idx], depth[idx]) = finish(idx, &hits[idx]);
        }
    }
    for r in 0..h {
        for c in 0..w {
            if coarse(r, h) && coarse(c, w) {
                continue;
            }
            let idx = r * w + c;
            let (r0, c0) = (r & !1, c & !1);
            let (r1, c1) = ((r0 + 2).min(h - 1), (c0 + 2).min(w - 1));
            let corners = [r0 * w + c0, r0 * w + c1, r1 * w + c0, r1 * w + c1];
            let first = hits[corners[0]];
            let smooth = corners.iter().all(|&k| match (&hits[k], &first) {
                (None, None) => true,
                (Some((t, nk, ck)), Some((t0, n0, c0))) => {
                    ck == c0 && (t - t0).abs() < 0.03 * t0 && nk.dot(n0) > 0.97
                }
                _ => false,
            });
            if smooth {
                let fr = if r1 > r0 {
                    (r - r0) as f32 / (r1 - r0) as f32
                } else {
                    0.0
                };
                let fc = if c1 > c0 {
                    (c - c0) as f32 / (c1 - c0) as f32
                } else {
                    0.0
                };
                let wts = [
                    (1.0 - fr) * (1.0 - fc),
                    (1.0 - fr) * fc,
                    fr * (1.0 - fc),
                    fr * fc,
                ];
                let mut acc = [0f32; 4];
                for (&k, wt) in corners.iter().zip(wts) {
                    for ch in 0..3 {
                        acc[ch] += wt * rgb[k][ch] as f32;
                    }
                    acc[3] += wt * depth[k];
                }
                rgb[idx] = [acc[0], acc[1], acc[2]].map(|v| (v + 0.5) as u8);
                depth[idx] = acc[3];
            } else {
                (rgb[idx], depth[idx]) = finish(idx, &trace(idx));
            }
        }
    }
    let data: Vec<u8> = rgb.into_iter().flatten().collect();
    let depth_m = if want_depth { depth } else { Vec::new() };
    let image = Image {
        height: camera.height,
        width: camera.width,
        channels: 3,
        data,
    };
    let depth = want_depth.then_some(DepthImage {
        height: camera.height,
        width: camera.width,
        depth_m,
        camera: *camera,
    });
    (image, depth)
}

/// RGB image of `camera` (base frame) of the scene with the probe at `tcp`.
pub fn render_rgb(
    camera: &PinholeCamera,
    patient: &VirtualPatient,
    tcp: &Isometry3<f64>,
    time_s: f64,
) -> Image {
    render_pass(camera, patient, tcp, time_s, false, None).0
}

/// RGB and depth of the same camera in one pass.
pub fn render_rgb_depth(
    camera: &PinholeCamera,
    patient: &VirtualPatient,
    tcp: &Isometry3<f64>,
    time_s: f64,
) -> (Image, DepthImage) {
    render_rgb_depth_cached(
        camera,
        patient,
        tcp,
        time_s,
        &mut StaticLayerCache::default(),
    )
}

/// [`render_rgb_depth`] reusing the static layer (floor, bed, head, legs) between calls while
/// the camera and the patient pose are unchanged. The output is identical to the uncached one.
pub fn render_rgb_depth_cached(
    camera: &PinholeCamera,
    patient: &VirtualPatient,
    tcp: &Isometry3<f64>,
    time_s: f64,
    cache: &mut StaticLayerCache,
) -> (Image, DepthImage) {
    let (image, depth) = render_pass(camera, patient, tcp, time_s, true, Some(cache));
    (image, depth.expect("depth was asked for"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::subject::Subject;

    #[test]
    fn cached_static_layer_gives_the_same_image() {
        let p = VirtualPatient::new(Subject::held_out()[0].clone());
        let cam = PinholeCamera::side(64);
        let tcp = Isometry3::translation(0.55, 0.0, 0.3);
        let mut cache = StaticLayerCache::default();
        let first = render_rgb_depth_cached(&cam, &p, &tcp, 0.0, &mut cache);
        let moved = Isometry3::translation(0.40, 0.05, 0.28);
        let cached = render_rgb_depth_cached(&cam, &p, &moved, 1.3, &mut cache);
        assert_eq!(cached, render_rgb_depth(&cam, &p, &moved, 1.3));
        assert_ne!(first.0, cached.0);
        let rays = cam.rays();
        assert!((rays[5 * 64 + 7] - cam.ray(7, 5)).norm() < 1e-12);
    }
}
