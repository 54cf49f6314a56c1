//! A lumped-mass model of the arm for the twin's joint torques, currents and momentum.
//!
//! Each link's mass (`shared/ur7e/physical_parameters.yaml`) sits at one point: the shoulder at
//! its joint, the upper arm and forearm half-way along their lengths, each wrist link half-way to
//! the next joint (wrist 3 half-way to the flange), and the payload at its centre of gravity.
//! The joint torque is `M(q) q̈ + g(q) − Jᵀ w` with `M = Σ mₖ Jₖᵀ Jₖ` of the point masses, their
//! gravity load `g`, and the contact wrench `w` at the TCP. Link rotational inertia, Coriolis
//! terms and friction are left out: the twin reports plausible magnitudes, not a calibrated
//! model.

use nalgebra::{Isometry3, Matrix6, Vector3, Vector6};

use ur7e_model::kinematics::{JOINTS, Joints, Ur7e};

/// Standard gravity, m/s².
pub(crate) const GRAVITY_M_S2: f64 = 9.81;

/// Link masses, kg: shoulder, upper arm, forearm, wrist 1, wrist 2, wrist 3
/// (`shared/ur7e/physical_parameters.yaml`).
const LINK_MASS_KG: Joints = [3.761, 8.058, 2.846, 1.37, 1.3, 0.365];

/// A point mass moved by joints `0..=last_joint`.
struct PointMass {
    mass_kg: f64,
    position: Vector3<f64>,
    last_joint: usize,
}

/// The payload on the flange: mass and centre of gravity in the flange frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Payload {
    /// Mass, kg.
    pub(crate) mass_kg: f64,
    /// Centre of gravity in the flange frame (`tool0`), m.
    pub(crate) cog_m: Vector3<f64>,
}

/// The model: kinematics and payload.
pub(crate) struct ArmModel<'a> {
    pub(crate) kin: &'a Ur7e,
    pub(crate) payload: Payload,
}

/// The point masses at `q`, and the joint axes and origins in the base frame.
struct Configuration {
    masses: [PointMass; JOINTS + 1],
    axes: [Vector3<f64>; JOINTS],
    origins: [Vector3<f64>; JOINTS],
    tcp_jacobian: Matrix6<f64>,
}

fn midpoint(a: &Isometry3<f64>, b: &Isometry3<f64>) -> Vector3<f64> {
    (a.translation.vector + b.translation.vector) * 0.5
}

impl ArmModel<'_> {
    fn configuration(&self, q: &Joints) -> Configuration {
        let f = self.kin.link_frames(q);
        let flange = self.kin.flange(q);
        let tcp_jacobian = self.kin.jacobian(q);
        let at = |mass_kg: f64, position: Vector3<f64>, last_joint: usize| PointMass {
            mass_kg,
            position,
            last_joint,
        };
        let m = LINK_MASS_KG;
        Configuration {
            masses: [
                at(m[0], f[1].translation.vector, 0),
                at(m[1], midpoint(&f[2], &f[3]), 1),
                at(m[2], midpoint(&f[3], &f[4]), 2),
                at(m[3], midpoint(&f[4], &f[5]), 3),
                at(m[4], midpoint(&f[5], &f[6]), 4),
                at(m[5], midpoint(&f[6], &flange), 5),
                at(
                    self.payload.mass_kg,
                    flange.transform_point(&self.payload.cog_m.into()).coords,
                    5,
                ),
            ],
            axes: std::array::from_fn(|i| tcp_jacobian.fixed_view::<3, 1>(3, i).into_owned()),
            origins: std::array::from_fn(|i| f[i + 1].translation.vector),
            tcp_jacobian,
        }
    }

    /// Joint torques, N·m, that hold the arm at `q` against gravity, accelerate it by `qdd` and
    /// balance the contact wrench `wrench` (force and torque the environment exerts on the
    /// probe at the TCP, base frame).
    pub(crate) fn torques(&self, q: &Joints, qdd: &Joints, wrench: &Vector6<f64>) -> Joints {
        let c = self.configuration(q);
        let qdd = Vector6::from_row_slice(qdd);
        let lift = Vector3::new(0.0, 0.0, GRAVITY_M_S2);
        let mut tau = -c.tcp_jacobian.transpose() * wrench;
        for p in &c.masses {
            let j = point_jacobian(&c, p);
            let force = p.mass_kg * (j * qdd + lift);
            tau += j.transpose() * force;
        }
        std::array::from_fn(|i| tau[i])
    }

    /// Linear velocity of a point carried by joints `0..=last_joint` at `position`, m/s.
    pub(crate) fn point_velocity(
        &self,
        q: &Joints,
        qd: &Joints,
        position: &Vector3<f64>,
        last_joint: usize,
    ) -> Vector3<f64> {
        let c = self.configuration(q);
        let p = PointMass {
            mass_kg: 0.0,
            position: *position,
            last_joint,
        };
        point_jacobian(&c, &p) * Vector6::from_row_slice(qd)
    }

    /// Norm of the arm's linear momentum (links and payload), kg·m/s.
    pub(crate) fn momentum(&self, q: &Joints, qd: &Joints) -> f64 {
        let c = self.configuration(q);
        let qd = Vector6::from_row_slice(qd);
        c.masses
            .iter()
            .map(|p| p.mass_kg * (point_jacobian(&c, p) * qd))
            .sum::<Vector3<f64>>()
            .norm()
    }

    /// Potential energy of the point masses above the base, J (for tests of the gravity load).
    #[cfg(test)]
    fn potential_energy(&self, q: &Joints) -> f64 {
        let c = self.configuration(q);
        c.masses
            .iter()
            .map(|p| p.mass_kg * GRAVITY_M_S2 * p.position.z)
            .sum()
    }
}

/// The 3×6 linear Jacobian of a point mass: column i is `zᵢ × (p − oᵢ)` for the joints that
/// carry it, zero for the others.
fn point_jacobian(c: &Configuration, p: &PointMass) -> nalgebra::Matrix3x6<f64> {
    let mut j = nalgebra::Matrix3x6::zeros();
    for i in 0..=p.last_joint {
        let v = c.axes[i].cross(&(p.position - c.origins[i]));
        j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
    }
    j
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: f64 = std::f64::consts::FRAC_PI_2;
    /// The twin's home pose: upper arm up, forearm horizontal.
    const HOME: Joints = [0.0, -H, H, -H, -H, 0.0];

    fn model(kin: &Ur7e) -> ArmModel<'_> {
        ArmModel {
            kin,
            payload: Payload {
                mass_kg: 0.4,
                cog_m: Vector3::new(0.0, 0.0, 0.08),
            },
        }
    }

    #[test]
    fn gravity_load_is_the_gradient_of_potential_energy() {
        let kin = Ur7e::shipped();
        let m = model(&kin);
        for q in [
            HOME,
            [0.3, -1.1, 1.9, -2.2, -1.4, 0.7],
            [-1.0, -0.3, 0.4, 0.5, 1.2, -2.0],
        ] {
            let tau = m.torques(&q, &[0.0; 6], &Vector6::zeros());
            for i in 0..6 {
                let h = 1e-6;
                let (mut a, mut b) = (q, q);
                a[i] += h;
                b[i] -= h;
                let grad = (m.potential_energy(&a) - m.potential_energy(&b)) / (2.0 * h);
                assert!(
                    (tau[i] - grad).abs() < 1e-5,
                    "joint {i}: {} vs {grad}",
                    tau[i]
                );
            }
        }
        // Shoulder and elbow carry a load of tens of N·m with the forearm horizontal; the base
        // joint (vertical axis) carries none.
        let tau = m.torques(&HOME, &[0.0; 6], &Vector6::zeros());
        assert!(tau[0].abs() < 1e-9);
        assert!(tau[1].abs() > 10.0 && tau[1].abs() < 60.0, "{tau:?}");
        assert!(tau[2].abs() > 10.0 && tau[2].abs() < 60.0, "{tau:?}");
    }

    #[test]
    fn inertia_is_positive_and_a_contact_force_loads_the_joints_as_jacobian_transpose() {
        let kin = Ur7e::shipped();
        let m = model(&kin);
        let q = [0.3, -1.1, 1.9, -2.2, -1.4, 0.7];
        let still = m.torques(&q, &[0.0; 6], &Vector6::zeros());
        // Accelerating any joint (except the last, whose masses lie on its axis) costs power.
        for i in 0..5 {
            let mut qdd = [0.0; 6];
            qdd[i] = 1.0;
            let tau = m.torques(&q, &qdd, &Vector6::zeros());
            assert!(tau[i] - still[i] > 1e-4, "joint {i}");
        }
        let w = Vector6::new(0.0, 0.0, 10.0, 0.0, 0.0, 0.0);
        let pushed = m.torques(&q, &[0.0; 6], &w);
        let expect = -kin.jacobian(&q).transpose() * w;
        for i in 0..6 {
            assert!((pushed[i] - still[i] - expect[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn momentum_is_zero_at_rest_and_mass_times_speed_in_pure_base_rotation() {
        let kin = Ur7e::shipped();
        let m = model(&kin);
        let q = HOME;
        assert_eq!(m.momentum(&q, &[0.0; 6]), 0.0);
        let p = m.momentum(&q, &[0.5, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(p > 0.5 && p < 10.0, "{p}");
        // Linear in the speed.
        let p2 = m.momentum(&q, &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!((p2 - 2.0 * p).abs() < 1e-12);
    }
}
