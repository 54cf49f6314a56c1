//! Probe-tissue contact: Winkler (bed-of-springs) pressure distributed over the probe face.
//!
//! The face is sampled as a grid of [`FACE_NODES_X`] x [`FACE_NODES_Y`] nodes in the TCP frame:
//! along TCP `x` the convex arc of radius [`ProbeGeometry::radius_m`] over the fan
//! [`ProbeGeometry::fov_rad`] (the acoustic lens; the housing beyond the fan, out to
//! `body_half_x_m`, sits behind the arc and is not a contact surface here), along TCP `y` the flat
//! width `±body_half_y_m`. Each node's indentation is its signed skin distance, negated.
//!
//! Each face element presses on the tissue with a pressure that acts along the element's own
//! inward face normal (pushing the probe back out), plus Coulomb friction against the probe's
//! sliding velocity along the skin, taken in the element's tangent plane, regularised below
//! [`FRICTION_REGULARISATION_M_S`]. Force and torque are summed about the TCP (the face centre):
//! `M = sum r_i x dF_i`.
//!
//! Consequences a user of the wrench must know:
//! - Across the flat direction (TCP `y`) the force follows the probe axis, not the skin normal:
//!   a flat face tilted by `phi` on a flat skin is pushed back along its own axis, and the tilt
//!   shows only in the moment (the centre of pressure moves toward the deeper edge, by
//!   `e = phi w^2 / (12 d)` in full contact for a linear law).
//! - Along the convex arc (TCP `x`) the pressure centres where face and skin are tangent, so the
//!   force direction there follows the skin normal.
//! - The normal force along the true skin normal, `F . n`, is less than `|F|` for a probe tilted
//!   across its flat direction.
//!
//! Integration: along `y` the indentation is taken as linear between nodes (exact for a flat
//! face on a flat skin) and each segment, clipped where the indentation crosses zero, is
//! integrated with Simpson's rule, which is exact for the quadratic pressure law; along the arc
//! the nodes carry trapezoid weights.

use crate::patient::ProbeGeometry;
use nalgebra::{Isometry3, Point3, Vector3};
use ur7e_twin::ContactSample;

/// Face nodes along the convex arc (TCP `x`), including both fan edges; odd, so one column sits
/// at the face centre.
pub const FACE_NODES_X: usize = 9;
/// Face nodes across the flat direction (TCP `y`), including both edges.
pub const FACE_NODES_Y: usize = 5;
/// Sliding speed scale below which Coulomb friction is regularised (viscous), m/s.
pub const FRICTION_REGULARISATION_M_S: f64 = 0.002;

/// What the contact model needs to know about the skin, in the robot base frame.
pub trait Skin {
    /// Signed distance from `point` to the undeformed skin (m, negative inside) and the outward
    /// unit skin normal there.
    fn signed_distance(&self, point: &Point3<f64>) -> (f64, Vector3<f64>);
    /// Rate at which the skin advances along its outward normal at the fixed point `point`
    /// (breathing, patient motion), m/s; positive deepens the indentation of a still probe.
    fn advance_rate_m_s(&self, point: &Point3<f64>) -> f64;
}

/// The subject's tissue law for a whole probe pressed straight into a flat skin:
/// `F = k (d + d^2 / (2 D0)) + c rate`, never pulling (tangent stiffness `k (1 + d / D0)`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TissueLaw {
    /// Small-indentation stiffness `k`, N/m.
    pub stiffness_n_m: f64,
    /// Characteristic indentation `D0` of the stiffening, m (no stiffening when not positive).
    pub stiffening_depth_m: f64,
    /// Damping `c`, N·s/m.
    pub damping_n_s_m: f64,
    /// Coulomb friction coefficient.
    pub friction: f64,
}

impl TissueLaw {
    /// The stiffening shape `d + d^2 / (2 D0)` of the spring law, m (0 for `d <= 0`).
    pub fn shape_m(&self, indentation_m: f64) -> f64 {
        if indentation_m.is_nan() || indentation_m <= 0.0 {
            return 0.0;
        }
        let quadratic = if self.stiffening_depth_m > 0.0 {
            indentation_m * indentation_m / (2.0 * self.stiffening_depth_m)
        } else {
            0.0
        };
        indentation_m + quadratic
    }

    /// Whole-probe normal force for indentation `indentation_m` (m) and indentation rate
    /// `rate_m_s` (m/s), N; zero without indentation and never negative.
    pub fn normal_force_n(&self, indentation_m: f64, rate_m_s: f64) -> f64 {
        if indentation_m.is_nan() || indentation_m <= 0.0 {
            return 0.0;
        }
        (self.stiffness_n_m * self.shape_m(indentation_m) + self.damping_n_s_m * rate_m_s).max(0.0)
    }
}

/// Everything the contact model computes for one probe pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactDetail {
    /// The wrench the twin's force sensor reads (base frame; torque about the TCP).
    pub sample: ContactSample,
    /// Deepest skin indentation over the face nodes, m (0 without contact).
    pub indentation_m: f64,
    /// Outward true skin normal at the contact, base frame: the normal at the contact-patch
    /// centroid (the pressure-weighted centroid of the face, [`Self::centre_of_pressure_m`]).
    /// Without contact, the normal at the face node nearest the skin.
    pub normal: Vector3<f64>,
    /// Force along the probe axis pressing the probe back, N (`-F . z_tcp`).
    pub axial_force_n: f64,
    /// Centre of pressure (pressure-weighted centroid of the contacting face) relative to the
    /// TCP, TCP frame, m. On a flat frictionless face the measured moment is
    /// `M = cop x F`. Zero without contact.
    pub centre_of_pressure_tcp_m: Vector3<f64>,
    /// The same centre of pressure, base frame, m (the TCP position without contact).
    pub centre_of_pressure_m: Point3<f64>,
    /// Face area in contact, m^2 (arc length times width over the indented part).
    pub contact_area_m2: f64,
}

impl ContactDetail {
    /// No contact: zero wrench, the centre of pressure at the TCP.
    fn free(tcp: &Isometry3<f64>, normal: Vector3<f64>) -> Self {
        ContactDetail {
            sample: ContactSample::free(),
            indentation_m: 0.0,
            normal,
            axial_force_n: 0.0,
            centre_of_pressure_tcp_m: Vector3::zeros(),
            centre_of_pressure_m: Point3::from(tcp.translation.vector),
            contact_area_m2: 0.0,
        }
    }
}

/// Integrals of one clipped segment of a face column across the flat direction.
#[derive(Clone, Copy, Default)]
struct Strip {
    /// `∫ p dy`, N/m.
    force_per_m: f64,
    /// `∫ y p dy`, N.
    moment: f64,
    /// `∫ p_elastic dy`, N/m (the pressure without damping).
    elastic_per_m: f64,
    /// `∫ y p_elastic dy`, N.
    elastic_moment: f64,
    /// Length in contact, m.
    length_m: f64,
}

/// Integrates the pressure `kappa shape(d) max(0, f)` over `[ya, yb]` with the indentation `d`
/// and the damping factor `f` linear between the ends; only the indented part counts.
fn segment(
    law: &TissueLaw,
    kappa: f64,
    (mut ya, mut yb): (f64, f64),
    (mut da, mut db): (f64, f64),
    (mut fa, mut fb): (f64, f64),
) -> Strip {
    if !(da > 0.0 || db > 0.0) {
        return Strip::default();
    }
    if da < 0.0 {
        let t = da / (da - db);
        ya += t * (yb - ya);
        fa += t * (fb - fa);
        da = 0.0;
    } else if db < 0.0 {
        let t = da / (da - db);
        yb = ya + t * (yb - ya);
        fb = fa + t * (fb - fa);
        db = 0.0;
    }
    let length = yb - ya;
    let ym = 0.5 * (ya + yb);
    let (dm, fm) = (0.5 * (da + db), 0.5 * (fa + fb));
    let elastic = |d: f64| kappa * law.shape_m(d);
    let (ea, em, eb) = (elastic(da), elastic(dm), elastic(db));
    let (pa, pm, pb) = (ea * fa.max(0.0), em * fm.max(0.0), eb * fb.max(0.0));
    let w = length / 6.0;
    Strip {
        force_per_m: w * (pa + 4.0 * pm + pb),
        moment: w * (ya * pa + 4.0 * ym * pm + yb * pb),
        elastic_per_m: w * (ea + 4.0 * em + eb),
        elastic_moment: w * (ya * ea + 4.0 * ym * em + yb * eb),
        length_m: length,
    }
}

/// The face grid in the TCP frame for one probe.
struct FaceGrid {
    sin: [f64; FACE_NODES_X],
    cos: [f64; FACE_NODES_X],
    /// Arc-length weight of each column (trapezoid), m.
    arc_weight_m: [f64; FACE_NODES_X],
    /// Node positions across the flat direction, m.
    y_m: [f64; FACE_NODES_Y],
}

impl FaceGrid {
    /// `None` for a face of no area (or non-finite geometry).
    fn new(probe: &ProbeGeometry) -> Option<FaceGrid> {
        let (r, fov, hy) = (probe.radius_m, probe.fov_rad, probe.body_half_y_m);
        if !(r > 0.0 && fov > 0.0 && hy > 0.0 && r.is_finite() && fov.is_finite() && hy.is_finite())
        {
            return None;
        }
        let step = fov / (FACE_NODES_X - 1) as f64;
        let mut grid = FaceGrid {
            sin: [0.0; FACE_NODES_X],
            cos: [0.0; FACE_NODES_X],
            arc_weight_m: [r * step; FACE_NODES_X],
            y_m: [0.0; FACE_NODES_Y],
        };
        for i in 0..FACE_NODES_X {
            let theta = -0.5 * fov + step * i as f64;
            grid.sin[i] = theta.sin();
            grid.cos[i] = theta.cos();
        }
        grid.arc_weight_m[0] *= 0.5;
        grid.arc_weight_m[FACE_NODES_X - 1] *= 0.5;
        for (j, y) in grid.y_m.iter_mut().enumerate() {
            *y = -hy + 2.0 * hy * j as f64 / (FACE_NODES_Y - 1) as f64;
        }
        Some(grid)
    }

    /// The axial force per unit Winkler modulus (m^3, i.e. `F / kappa`) of this face pressed
    /// straight into a flat skin with its centre at indentation `d`: each column at gap
    /// `g_i = R (1 - cos theta_i)` behind the centre is indented by `d - g_i` across its whole
    /// width `w` and pushes along its normal, whose axial component is `cos theta_i`.
    fn straight_press_m3(&self, law: &TissueLaw, radius_m: f64, indentation_m: f64) -> f64 {
        let width = self.y_m[FACE_NODES_Y - 1] - self.y_m[0];
        (0..FACE_NODES_X)
            .map(|i| {
                let gap = radius_m * (1.0 - self.cos[i]);
                self.arc_weight_m[i] * self.cos[i] * width * law.shape_m(indentation_m - gap)
            })
            .sum()
    }
}

/// The distributed-pressure contact of `probe` at `tcp` moving at `velocity_m_s` (base frame,
/// linear) against `skin`, with the tissue law `law`.
///
/// Calibration. Each face element of area `dA` at indentation `d_i` carries the elastic
/// pressure `kappa shape(d_i)`, `shape(d) = d + d^2 / (2 D0)`. Pressed straight into a flat
/// skin with the face centre at indentation `d`, the face's axial force is
/// `kappa G(d)`, `G(d) = w sum_i a_i cos(theta_i) shape(d - g_i)` (column arc weights `a_i`, gaps
/// `g_i = R (1 - cos theta_i)`, width `w`; see `FaceGrid::straight_press_m3`). Requiring it to
/// equal the whole-probe law `k shape(d)` gives the Winkler modulus
/// `kappa(d) = k shape(d) / G(d)` (N/m^3). For a flat face `G(d) = A shape(d)` and `kappa = k / A`
/// is constant, the classic bed of springs; for the convex face only the part near the centre
/// touches at shallow indentation, so `kappa` is larger there (in elastic contact the effective
/// foundation modulus does grow as the contact narrows) and falls as the whole arc engages. `d`
/// is the deepest node indentation for any pose, which for the straight press is the centre's.
///
/// Damping is distributed like the elastic pressure: each element's pressure is multiplied by
/// `max(0, 1 + c rate_i / (k shape(d)))`, `rate_i = -v . n_i + skin advance` the indentation
/// rate along its skin normal `n_i`. For the straight press on a flat skin every `rate_i` is the
/// same, so the axial force is exactly `max(0, k shape(d) + c rate)`, the whole-probe law with
/// its damping and its no-pull clamp. The skin advance rate is taken once, at the deepest node.
///
/// Friction on each element is `mu p dA` against the slip `v_t`, scaled by
/// `|v_t| / (|v_t| + FRICTION_REGULARISATION_M_S)`: the tissue under a Winkler element moves
/// with the probe along the skin normal `n`, so the slip is the probe velocity's part along the
/// skin, `v - n (n . v)`, projected onto the element's tangent plane (one skin normal per arc
/// column, at its middle node). Pressing straight in does not slide.
///
/// A face of no area, a non-positive stiffness or a non-finite pose gives no contact.
pub fn face_contact(
    probe: &ProbeGeometry,
    law: &TissueLaw,
    skin: &impl Skin,
    tcp: &Isometry3<f64>,
    velocity_m_s: &Vector3<f64>,
) -> ContactDetail {
    let ex = tcp.rotation * Vector3::x();
    let ey = tcp.rotation * Vector3::y();
    let ez = tcp.rotation * Vector3::z();
    let origin = tcp.translation.vector;
    let Some(grid) = FaceGrid::new(probe) else {
        return ContactDetail::free(tcp, ez);
    };
    let r = probe.radius_m;
    // Column centres (relative to the TCP) and outward face normals, base frame.
    let mut centre = [Vector3::zeros(); FACE_NODES_X];
    let mut face_normal = [Vector3::zeros(); FACE_NODES_X];
    for i in 0..FACE_NODES_X {
        centre[i] = ex * (r * grid.sin[i]) + ez * (r * (grid.cos[i] - 1.0));
        face_normal[i] = ex * grid.sin[i] + ez * grid.cos[i];
    }
    let mut depth = [[0.0; FACE_NODES_Y]; FACE_NODES_X];
    let mut skin_normal = [[Vector3::zeros(); FACE_NODES_Y]; FACE_NODES_X];
    let (mut deepest, mut deepest_at) = (f64::NEG_INFINITY, (0, 0));
    for i in 0..FACE_NODES_X {
        for (j, &y) in grid.y_m.iter().enumerate() {
            let point = Point3::from(origin + centre[i] + ey * y);
            let (sd, n) = skin.signed_distance(&point);
            depth[i][j] = -sd;
            skin_normal[i][j] = n;
            if -sd > deepest {
                deepest = -sd;
                deepest_at = (i, j);
            }
        }
    }
    let nearest_normal = skin_normal[deepest_at.0][deepest_at.1];
    // `deepest` starts at -inf and only ever takes a larger, hence non-NaN, value.
    if deepest <= 0.0 {
        return ContactDetail::free(tcp, nearest_normal);
    }
    let reference_n = law.stiffness_n_m * law.shape_m(deepest);
    let g = grid.straight_press_m3(law, r, deepest);
    let kappa = reference_n / g;
    if !(reference_n > 0.0 && g > 0.0 && kappa.is_finite()) {
        return ContactDetail::free(tcp, nearest_normal);
    }
    let deepest_point = origin + centre[deepest_at.0] + ey * grid.y_m[deepest_at.1];
    let skin_rate = skin.advance_rate_m_s(&Point3::from(deepest_point));
    let damping = law.damping_n_s_m / reference_n;
    let mu = law.friction.max(0.0);

    let (mut force, mut torque) = (Vector3::zeros(), Vector3::zeros());
    let (mut total, mut first) = (0.0, Vector3::zeros());
    let (mut elastic_total, mut elastic_first) = (0.0, Vector3::zeros());
    let mut area = 0.0;
    for i in 0..FACE_NODES_X {
        let factor = |j: usize| 1.0 + damping * (skin_rate - velocity_m_s.dot(&skin_normal[i][j]));
        let mut column = Strip::default();
        for j in 0..FACE_NODES_Y - 1 {
            let s = segment(
                law,
                kappa,
                (grid.y_m[j], grid.y_m[j + 1]),
                (depth[i][j], depth[i][j + 1]),
                (factor(j), factor(j + 1)),
            );
            column.force_per_m += s.force_per_m;
            column.moment += s.moment;
            column.elastic_per_m += s.elastic_per_m;
            column.elastic_moment += s.elastic_moment;
            column.length_m += s.length_m;
        }
        if column.length_m <= 0.0 {
            continue;
        }
        let a = grid.arc_weight_m[i];
        let (normal_n, moment_n_m) = (column.force_per_m * a, column.moment * a);
        // The tissue follows the face along its own normal (the springs' direction), so the
        // face slides on it with the velocity's part along the skin, here taken in the
        // element's tangent plane.
        let n = skin_normal[i][FACE_NODES_Y / 2];
        let m = face_normal[i];
        let v_skin = velocity_m_s - n * n.dot(velocity_m_s);
        let v_t = v_skin - m * m.dot(&v_skin);
        let slip = v_t / (v_t.norm() + FRICTION_REGULARISATION_M_S);
        // Per newton of element pressure: push back along -m, friction against the slip.
        let per_n = -m - slip * mu;
        force += per_n * normal_n;
        torque += centre[i].cross(&per_n) * normal_n + ey.cross(&per_n) * moment_n_m;
        total += normal_n;
        first += centre[i] * normal_n + ey * moment_n_m;
        elastic_total += column.elastic_per_m * a;
        elastic_first += centre[i] * (column.elastic_per_m * a) + ey * (column.elastic_moment * a);
        area += column.length_m * a;
    }
    // Where damping cancels all pressure (fast retraction) the patch is still the elastic one.
    let cop = if total > 0.0 {
        first / total
    } else if elastic_total > 0.0 {
        elastic_first / elastic_total
    } else {
        centre[deepest_at.0] + ey * grid.y_m[deepest_at.1]
    };
    let cop_base = Point3::from(origin + cop);
    let (_, normal) = skin.signed_distance(&cop_base);
    ContactDetail {
        sample: ContactSample {
            force_n: force,
            torque_n_m: torque,
            in_contact: true,
        },
        indentation_m: deepest,
        normal,
        axial_force_n: -force.dot(&ez),
        centre_of_pressure_tcp_m: tcp.rotation.inverse() * cop,
        centre_of_pressure_m: cop_base,
        contact_area_m2: area,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use std::f64::consts::PI;

    /// The plane `z = 0` (base), tissue below, advancing at `advance_m_s`.
    struct FlatSkin {
        advance_m_s: f64,
    }

    impl Skin for FlatSkin {
        fn signed_distance(&self, point: &Point3<f64>) -> (f64, Vector3<f64>) {
            (point.z, Vector3::z())
        }
        fn advance_rate_m_s(&self, _point: &Point3<f64>) -> f64 {
            self.advance_m_s
        }
    }

    const STILL: FlatSkin = FlatSkin { advance_m_s: 0.0 };

    fn law(friction: f64) -> TissueLaw {
        TissueLaw {
            stiffness_n_m: 1000.0,
            stiffening_depth_m: 0.02,
            damping_n_s_m: 40.0,
            friction,
        }
    }

    /// A practically flat face of the default probe's size: radius 1 km, so the arc's sag over
    /// its +-25 mm is `0.025^2 / 2000 = 0.3 um`.
    fn flat_probe() -> ProbeGeometry {
        ProbeGeometry {
            radius_m: 1000.0,
            fov_rad: 2.0 * (0.025f64 / 1000.0).asin(),
            ..ProbeGeometry::default()
        }
    }

    /// Beam down (TCP x = base x, TCP y = base -y, TCP z = base -z), turned by `about_x` about
    /// TCP x and then `about_y` about TCP y, TCP at base `z = z_m`.
    fn pose(z_m: f64, about_x: f64, about_y: f64) -> Isometry3<f64> {
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI);
        Isometry3::from_parts(
            Translation3::new(0.0, 0.0, z_m),
            down * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), about_x)
                * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), about_y),
        )
    }

    /// Winkler centre-of-pressure offset of a flat face of width `w` whose indentation across
    /// it is `d + s y` (`s = sin(tilt)`), pressure `shape(d)`, over the part in contact
    /// (`y` in `[y0, w/2]`, `y0 = max(-w/2, -d/s)`). With `u = d + s y` the pressure is
    /// `u + u^2 / (2 D0)`, `F ~ (1/s) int shape du`, `M ~ (1/s^2) int (u - d) shape du`, so
    /// `e = (int u shape - d int shape) / (s int shape)` over `u` in `[u0, U]`.
    fn winkler_offset_m(d: f64, s: f64, w: f64, d0: f64) -> f64 {
        let u_hi = d + s * 0.5 * w;
        let u_lo = (d - s * 0.5 * w).max(0.0);
        let i0 = |u: f64| u * u / 2.0 + u * u * u / (6.0 * d0);
        let i1 = |u: f64| u * u * u / 3.0 + u.powi(4) / (8.0 * d0);
        let (f, m1) = (i0(u_hi) - i0(u_lo), i1(u_hi) - i1(u_lo));
        (m1 - d * f) / (s * f)
    }

    #[test]
    fn straight_press_reproduces_the_whole_probe_law() {
        let law = law(0.3);
        for probe in [ProbeGeometry::default(), flat_probe()] {
            for advance in [0.0, 0.004] {
                let skin = FlatSkin {
                    advance_m_s: advance,
                };
                for i in 1..=40 {
                    let d = i as f64 * 0.0005;
                    for vz in [-0.02, -0.003, 0.0, 0.004, 0.05] {
                        let v = Vector3::new(0.0, 0.0, vz);
                        let c = face_contact(&probe, &law, &skin, &pose(-d, 0.0, 0.0), &v);
                        let expected = law.normal_force_n(d, -vz + advance);
                        let f = c.sample.force_n;
                        assert!(c.sample.in_contact);
                        // Sums of a few dozen terms of size F: rounding ~1e-15 F.
                        assert!(
                            (c.axial_force_n - expected).abs() <= 1e-9 * expected + 1e-12,
                            "d {d} vz {vz}: {} N against {expected} N",
                            c.axial_force_n
                        );
                        assert!((f.z - expected).abs() <= 1e-9 * expected + 1e-12);
                        assert!(f.xy().norm() <= 1e-9 * expected + 1e-12);
                        // Symmetric about the centre: no moment, the CoP on the axis.
                        assert!(c.sample.torque_n_m.norm() <= 1e-9 * (expected + 1.0));
                        assert!(c.centre_of_pressure_tcp_m.xy().norm() < 1e-9);
                        assert!((c.indentation_m - d).abs() < 1e-12);
                        assert!((c.normal - Vector3::z()).norm() < 1e-12);
                    }
                }
            }
        }
    }

    #[test]
    fn a_flat_face_starts_touching_with_its_whole_area() {
        let c = face_contact(
            &flat_probe(),
            &law(0.0),
            &STILL,
            &pose(-0.002, 0.0, 0.0),
            &Vector3::zeros(),
        );
        let area = 0.05 * 2.0 * ProbeGeometry::default().body_half_y_m;
        assert!((c.contact_area_m2 - area).abs() < 1e-6 * area);
        // The default convex face at 1 mm touches only where the arc is within 1 mm of its
        // centre: half-angle acos(1 - d / R) = 11.5 deg of the 30 deg half fan.
        let c = face_contact(
            &ProbeGeometry::default(),
            &law(0.0),
            &STILL,
            &pose(-0.001, 0.0, 0.0),
            &Vector3::zeros(),
        );
        assert!(c.contact_area_m2 < 0.5 * area, "{}", c.contact_area_m2);
    }

    #[test]
    fn a_tilted_flat_face_pushes_along_its_axis_and_shifts_the_centre_of_pressure() {
        let probe = flat_probe();
        let w = 2.0 * probe.body_half_y_m;
        let d = 0.003;
        for stiffening_depth_m in [0.02, 0.0] {
            let law = TissueLaw {
                stiffening_depth_m,
                ..law(0.0)
            };
            // Full contact while tilt < 2 d / w = 15.6 deg.
            for tilt_deg in [1.0f64, 3.0, 6.0, 12.0] {
                let tilt = tilt_deg.to_radians();
                let tcp = pose(-d, tilt, 0.0);
                let c = face_contact(&probe, &law, &STILL, &tcp, &Vector3::zeros());
                let f = c.sample.force_n;
                let axis = tcp.rotation * Vector3::z();
                // Every element pushes along -axis (the arc's normals are within 25 urad).
                assert!(f.angle(&-axis) < 1e-6, "{tilt_deg} deg: F {f:?}");
                assert!((f.angle(&c.normal) - tilt).abs() < 1e-6);
                // The deeper edge is TCP +y (indentation d + y sin(tilt)).
                let s = tilt.sin();
                let expected = if stiffening_depth_m > 0.0 {
                    winkler_offset_m(d, s, w, stiffening_depth_m)
                } else {
                    s * w * w / (12.0 * d)
                };
                let e = c.centre_of_pressure_tcp_m;
                // The arc's sag (0.3 um) changes the mean indentation by at most 1e-4 of d.
                assert!(
                    (e.y - expected).abs() < 2e-4 * expected,
                    "{tilt_deg} deg: CoP {} mm, Winkler {} mm",
                    e.y * 1e3,
                    expected * 1e3
                );
                assert!(e.x.abs() < 1e-9);
                if stiffening_depth_m == 0.0 {
                    // The note's small-angle form phi w^2 / (12 d): sin(phi) / phi = 1 - phi^2/6.
                    let note = tilt * w * w / (12.0 * d);
                    assert!((e.y - note).abs() < (tilt * tilt / 6.0 + 2e-4) * note);
                }
                // The moment is the centre of pressure crossed with the force.
                let cop = c.centre_of_pressure_m - tcp.translation.vector;
                let m = cop.coords.cross(&f);
                assert!((c.sample.torque_n_m - m).norm() < 1e-9 * f.norm());
                assert!(c.sample.torque_n_m.norm() > 0.5 * expected * f.norm());
            }
        }
    }

    #[test]
    fn partial_contact_at_large_tilt_moves_the_centre_of_pressure_to_the_edge() {
        let probe = flat_probe();
        let h = probe.body_half_y_m;
        let law = law(0.0);
        // Partial contact (tilt > 2 d / w): centre 1 mm deep at 20 deg; centre 4 mm above the
        // skin at 30 deg, so only the outer 3 mm of the deeper edge touches.
        for (z, tilt_deg) in [(-0.001, 20.0f64), (0.004, 30.0)] {
            let tilt = tilt_deg.to_radians();
            let tcp = pose(z, tilt, 0.0);
            let c = face_contact(&probe, &law, &STILL, &tcp, &Vector3::zeros());
            assert!(c.sample.in_contact);
            let s = tilt.sin();
            let expected = winkler_offset_m(-z, s, 2.0 * h, law.stiffening_depth_m);
            let e = c.centre_of_pressure_tcp_m.y;
            assert!(
                (e - expected).abs() < 2e-4 * expected,
                "{tilt_deg} deg: CoP {} mm, Winkler {} mm",
                e * 1e3,
                expected * 1e3
            );
            let touching = h - (z / s).max(-h);
            assert!((c.contact_area_m2 - touching * 0.05).abs() < 1e-4 * touching * 0.05);
            let f = c.sample.force_n;
            assert!(f.angle(&-(tcp.rotation * Vector3::z())) < 1e-6);
        }
        // Edge loading: only the outer 3 mm touch; the linear-law CoP would be h - 1 mm.
        let c = face_contact(
            &probe,
            &law,
            &STILL,
            &pose(0.004, 30f64.to_radians(), 0.0),
            &Vector3::zeros(),
        );
        assert!(c.centre_of_pressure_tcp_m.y > 0.9 * h);
    }

    #[test]
    fn a_rolled_convex_face_centres_its_pressure_on_the_tangent_point() {
        let probe = ProbeGeometry::default();
        let r = probe.radius_m;
        let (roll, d) = (10f64.to_radians(), 0.003);
        // The arc's centre of curvature sits R - d above the skin, the TCP R along the axis
        // below it.
        let axis = pose(0.0, 0.0, roll).rotation * Vector3::z();
        let tcp = pose(r - d + r * axis.z, 0.0, roll);
        let c = face_contact(&probe, &law(0.0), &STILL, &tcp, &Vector3::zeros());
        let f = c.sample.force_n;
        let half_spacing = 0.5 * probe.fov_rad / (FACE_NODES_X - 1) as f64;
        // The deepest node is within half a node spacing of the tangent point.
        assert!(c.indentation_m <= d && c.indentation_m >= d - r * (1.0 - half_spacing.cos()));
        // The force is the pressure-weighted mean of the column normals: symmetric about the
        // tangent point in the continuum, within half a node spacing of it when sampled.
        assert!(
            f.angle(&Vector3::z()) < half_spacing,
            "force {:.2} deg off the skin normal",
            f.angle(&Vector3::z()).to_degrees()
        );
        assert!(f.angle(&-axis) > roll - half_spacing);
        // The tangent point is at fan angle -roll: TCP x = -R sin(roll).
        let cop = c.centre_of_pressure_tcp_m;
        assert!(
            (cop.x + r * roll.sin()).abs() < r * half_spacing,
            "CoP x {} mm",
            cop.x * 1e3
        );
        assert!(cop.y.abs() < 1e-9);
    }

    #[test]
    fn friction_opposes_sliding() {
        let law = law(0.3);
        let speed_ratio = |v: &Vector3<f64>| v.norm() / (v.norm() + FRICTION_REGULARISATION_M_S);
        // Flat face: every element slides with the probe.
        let v = Vector3::new(0.01, -0.006, 0.0);
        let c = face_contact(&flat_probe(), &law, &STILL, &pose(-0.004, 0.0, 0.0), &v);
        let f = c.sample.force_n;
        let expected = -v.normalize() * (law.friction * f.z * speed_ratio(&v));
        assert!((f.xy() - expected.xy()).norm() < 1e-6 * f.z, "{f:?}");
        // Convex face sliding across its flat direction (TCP y): each element's tangent plane
        // holds the velocity, friction is mu times the sum of the element pressures, which
        // exceeds the axial force by at most 1 / cos(fov / 2).
        let probe = ProbeGeometry::default();
        let v = Vector3::new(0.0, 0.008, 0.0);
        let c = face_contact(&probe, &law, &STILL, &pose(-0.004, 0.0, 0.0), &v);
        let f = c.sample.force_n;
        assert!(f.xy().angle(&-v.xy()) < 1e-9);
        let lo = law.friction * c.axial_force_n * speed_ratio(&v);
        let t = f.xy().norm();
        assert!(t >= lo && t <= lo / (0.5 * probe.fov_rad).cos(), "{t} N");
        // Along the arc (TCP x = base x) it still opposes the motion, without a sideways part.
        let v = Vector3::new(-0.01, 0.0, 0.0);
        let c = face_contact(&probe, &law, &STILL, &pose(-0.004, 0.0, 0.0), &v);
        let f = c.sample.force_n;
        assert!(f.x > 0.0 && f.y.abs() < 1e-9 * f.x);
        assert!((c.axial_force_n - law.normal_force_n(0.004, 0.0)).abs() < 1e-9 * f.z);
        // Slow sliding is regularised toward zero friction.
        let slow = Vector3::new(0.0, 0.0002, 0.0);
        let c = face_contact(&probe, &law, &STILL, &pose(-0.004, 0.0, 0.0), &slow);
        assert!(c.sample.force_n.y.abs() < 0.1 * law.friction * c.axial_force_n);
    }

    #[test]
    fn no_contact_and_degenerate_input_give_a_free_sample() {
        let law = law(0.3);
        let v = Vector3::new(0.01, 0.0, -0.01);
        let above = face_contact(
            &ProbeGeometry::default(),
            &law,
            &STILL,
            &pose(0.001, 0.0, 0.0),
            &v,
        );
        assert_eq!(above.sample, ContactSample::free());
        assert_eq!(above.indentation_m, 0.0);
        let pressed = pose(-0.003, 0.0, 0.0);
        let degenerate = [
            ProbeGeometry {
                radius_m: 0.0,
                ..ProbeGeometry::default()
            },
            ProbeGeometry {
                fov_rad: f64::NAN,
                ..ProbeGeometry::default()
            },
            ProbeGeometry {
                body_half_y_m: -1.0,
                ..ProbeGeometry::default()
            },
        ];
        for probe in degenerate {
            let c = face_contact(&probe, &law, &STILL, &pressed, &v);
            assert!(!c.sample.in_contact);
        }
        let soft = TissueLaw {
            stiffness_n_m: 0.0,
            ..law
        };
        let c = face_contact(&ProbeGeometry::default(), &soft, &STILL, &pressed, &v);
        assert!(!c.sample.in_contact);
        let mut nan = pressed;
        nan.translation.vector.z = f64::NAN;
        let c = face_contact(&ProbeGeometry::default(), &law, &STILL, &nan, &v);
        assert!(!c.sample.in_contact);
        let c = face_contact(
            &ProbeGeometry::default(),
            &law,
            &STILL,
            &pressed,
            &Vector3::new(f64::NAN, 0.0, 0.0),
        );
        assert!(c.sample.force_n.iter().all(|x| !x.is_infinite()));
    }
}
