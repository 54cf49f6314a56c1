//! Link collision geometry of the UR7e for distances from the arm to the patient and the bed.
//!
//! Each link is the convex hull of Universal Robots' collision mesh for the UR5e (shipped in
//! `meshes/collision/`, BSD licence beside them), placed in its link frame with the mesh origin of
//! UR's description. Convex hulls enclose the meshes, so distances are conservative (never larger
//! than the true distance). parry3d-f64 uses glam types: the conversion happens here and only here.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use parry3d_f64::math::{Pose, Vector};
use parry3d_f64::query;
use parry3d_f64::shape::{ConvexPolyhedron, HalfSpace, Shape};

use crate::kinematics::{Joints, Ur7e};

/// Largest STL accepted, triangles.
const MAX_TRIANGLES: u32 = 1_000_000;

/// Errors loading geometry.
#[derive(Clone, Debug, thiserror::Error)]
pub enum GeometryError {
    /// The STL bytes are malformed.
    #[error("STL {name}: {why}")]
    Stl {
        /// Mesh name.
        name: String,
        /// Reason.
        why: String,
    },
    /// The hull could not be built (degenerate mesh).
    #[error("mesh {0}: degenerate, no convex hull")]
    Degenerate(String),
    /// A distance query is not supported for this shape pair.
    #[error("distance query unsupported for this shape")]
    Unsupported,
}

/// Vertices of a binary STL (80-byte header, `u32` triangle count, 50 bytes per triangle), with
/// strict size checks and finiteness.
pub fn parse_binary_stl(name: &str, bytes: &[u8]) -> Result<Vec<[f64; 3]>, GeometryError> {
    let err = |why: String| GeometryError::Stl {
        name: name.into(),
        why,
    };
    if bytes.len() < 84 {
        return Err(err(format!(
            "{} bytes, shorter than the 84-byte header",
            bytes.len()
        )));
    }
    let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]);
    if n > MAX_TRIANGLES {
        return Err(err(format!(
            "{n} triangles exceed the limit of {MAX_TRIANGLES}"
        )));
    }
    let need = 84 + 50 * n as usize;
    if bytes.len() != need {
        return Err(err(format!(
            "{n} triangles need {need} bytes, file has {}",
            bytes.len()
        )));
    }
    let mut out = Vec::with_capacity(3 * n as usize);
    for t in 0..n as usize {
        let base = 84 + 50 * t + 12;
        for v in 0..3 {
            let mut p = [0.0; 3];
            for (k, c) in p.iter_mut().enumerate() {
                let o = base + 12 * v + 4 * k;
                *c = f64::from(f32::from_le_bytes([
                    bytes[o],
                    bytes[o + 1],
                    bytes[o + 2],
                    bytes[o + 3],
                ]));
            }
            if p.iter().any(|c| !c.is_finite()) {
                return Err(err(format!("non-finite vertex in triangle {t}")));
            }
            out.push(p);
        }
    }
    Ok(out)
}

fn to_pose(iso: &Isometry3<f64>) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.coords;
    Pose::from_parts(
        Vector::new(t.x, t.y, t.z),
        parry3d_f64::math::Rotation::from_xyzw(q.x, q.y, q.z, q.w),
    )
}

/// One link's collision hull.
pub struct LinkHull {
    /// Link name.
    pub name: &'static str,
    /// Index into the link frames of [`Ur7e::link_frames`] (0 base, 1..=6 after each joint).
    pub frame: usize,
    mesh_in_link: Isometry3<f64>,
    hull: ConvexPolyhedron,
    /// Centre of a sphere enclosing the hull, in the mesh frame.
    bound_centre: Vector3<f64>,
    /// Radius of that sphere, m.
    bound_radius_m: f64,
}

/// The arm's collision geometry.
pub struct ArmGeometry {
    links: Vec<LinkHull>,
}

/// The nearest link to something.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkDistance {
    /// Link name.
    pub link: &'static str,
    /// Distance, m (0 when touching or overlapping).
    pub distance_m: f64,
}

fn origin(xyz: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

impl ArmGeometry {
    /// The shipped meshes, placed as in Universal Robots' description (mesh origin per link).
    pub fn shipped() -> Result<Self, GeometryError> {
        use std::f64::consts::{FRAC_PI_2, PI};
        let meshes: [(&'static str, usize, &[u8], Isometry3<f64>); 7] = [
            (
                "base",
                0,
                include_bytes!("../meshes/collision/base.stl"),
                origin([0.0; 3], [0.0, 0.0, PI]),
            ),
            (
                "shoulder",
                1,
                include_bytes!("../meshes/collision/shoulder.stl"),
                origin([0.0; 3], [0.0, 0.0, PI]),
            ),
            (
                "upper_arm",
                2,
                include_bytes!("../meshes/collision/upperarm.stl"),
                origin([0.0, 0.0, 0.138], [FRAC_PI_2, 0.0, -FRAC_PI_2]),
            ),
            (
                "forearm",
                3,
                include_bytes!("../meshes/collision/forearm.stl"),
                origin([0.0, 0.0, 0.007], [FRAC_PI_2, 0.0, -FRAC_PI_2]),
            ),
            (
                "wrist_1",
                4,
                include_bytes!("../meshes/collision/wrist1.stl"),
                origin([0.0, 0.0, -0.127], [FRAC_PI_2, 0.0, 0.0]),
            ),
            (
                "wrist_2",
                5,
                include_bytes!("../meshes/collision/wrist2.stl"),
                origin([0.0, 0.0, -0.0997], [0.0; 3]),
            ),
            (
                "wrist_3",
                6,
                include_bytes!("../meshes/collision/wrist3.stl"),
                origin([0.0, 0.0, -0.0989], [FRAC_PI_2, 0.0, 0.0]),
            ),
        ];
        let mut links = Vec::with_capacity(meshes.len());
        for (name, frame, bytes, mesh_in_link) in meshes {
            let pts: Vec<Vector> = parse_binary_stl(name, bytes)?
                .iter()
                .map(|p| Vector::new(p[0], p[1], p[2]))
                .collect();
            let hull = ConvexPolyhedron::from_convex_hull(&pts)
                .ok_or_else(|| GeometryError::Degenerate(name.into()))?;
            let vertices: Vec<Vector3<f64>> = hull
                .points()
                .iter()
                .map(|p| Vector3::new(p.x, p.y, p.z))
                .collect();
            let bound_centre = vertices.iter().sum::<Vector3<f64>>() / vertices.len() as f64;
            let bound_radius_m = vertices
                .iter()
                .map(|v| (v - bound_centre).norm())
                .fold(0.0, f64::max);
            links.push(LinkHull {
                name,
                frame,
                mesh_in_link,
                hull,
                bound_centre,
                bound_radius_m,
            });
        }
        Ok(Self { links })
    }

    /// The shipped geometry, built once per process (the meshes are part of the binary).
    pub fn shared() -> Result<&'static Self, GeometryError> {
        static SHIPPED: std::sync::OnceLock<Result<ArmGeometry, GeometryError>> =
            std::sync::OnceLock::new();
        SHIPPED
            .get_or_init(Self::shipped)
            .as_ref()
            .map_err(Clone::clone)
    }

    /// The hulls placed at joints `q`, for many queries at one configuration.
    pub fn placed(&self, kin: &Ur7e, q: &Joints) -> PlacedArm<'_> {
        PlacedArm {
            links: &self.links,
            poses: self.hull_poses(kin, q),
        }
    }

    /// The links.
    pub fn links(&self) -> &[LinkHull] {
        &self.links
    }

    /// Pose of each link hull in the base frame.
    pub fn hull_poses(&self, kin: &Ur7e, q: &Joints) -> Vec<Isometry3<f64>> {
        let frames = kin.link_frames(q);
        self.links
            .iter()
            .map(|l| frames[l.frame] * l.mesh_in_link)
            .collect()
    }

    /// Distance from each link to a parry shape at `pose` (base frame); the nearest link.
    /// `skip_base` leaves the base and shoulder out (they are fixed to the mounting).
    pub fn distance_to(
        &self,
        kin: &Ur7e,
        q: &Joints,
        shape: &dyn Shape,
        pose: &Isometry3<f64>,
        skip_base: bool,
    ) -> Result<LinkDistance, GeometryError> {
        let other = to_pose(pose);
        let mut best = LinkDistance {
            link: "",
            distance_m: f64::INFINITY,
        };
        for (l, p) in self.links.iter().zip(self.hull_poses(kin, q)) {
            if skip_base && l.frame <= 1 {
                continue;
            }
            let d = query::distance(&to_pose(&p), &l.hull, &other, shape)
                .map_err(|_| GeometryError::Unsupported)?;
            if d.distance < best.distance_m {
                best = LinkDistance {
                    link: l.name,
                    distance_m: d.distance,
                };
            }
        }
        Ok(best)
    }

    /// Distance from the moving links (upper arm onward) to a plane through `point` with
    /// outward `normal` (for example the bed top, normal up).
    pub fn distance_to_plane(
        &self,
        kin: &Ur7e,
        q: &Joints,
        point: &Vector3<f64>,
        normal: &Vector3<f64>,
    ) -> Result<LinkDistance, GeometryError> {
        let n = normal
            .try_normalize(1e-12)
            .ok_or(GeometryError::Unsupported)?;
        let plane = HalfSpace::new(Vector::new(n.x, n.y, n.z));
        self.distance_to(
            kin,
            q,
            &plane,
            &Isometry3::translation(point.x, point.y, point.z),
            true,
        )
    }

    /// Distance between two links' hulls (for self-checks).
    pub fn link_to_link(
        &self,
        kin: &Ur7e,
        q: &Joints,
        a: usize,
        b: usize,
    ) -> Result<f64, GeometryError> {
        let poses = self.hull_poses(kin, q);
        let (la, lb) = (&self.links[a], &self.links[b]);
        query::distance(&to_pose(&poses[a]), &la.hull, &to_pose(&poses[b]), &lb.hull)
            .map(|d| d.distance)
            .map_err(|_| GeometryError::Unsupported)
    }
}

/// The arm's hulls at one joint configuration ([`ArmGeometry::placed`]).
pub struct PlacedArm<'a> {
    links: &'a [LinkHull],
    poses: Vec<Isometry3<f64>>,
}

impl PlacedArm<'_> {
    /// Whether a ball of `radius_m` about `centre` (base frame) touches or overlaps any hull.
    /// A hull whose enclosing sphere lies farther than `radius_m` from the ball is skipped
    /// without the exact query: every point of the hull is inside that sphere, so it cannot
    /// touch the ball.
    pub fn ball_touches(&self, centre: &Vector3<f64>, radius_m: f64) -> bool {
        let ball = parry3d_f64::shape::Ball::new(radius_m);
        let at = to_pose(&Isometry3::translation(centre.x, centre.y, centre.z));
        self.links.iter().zip(&self.poses).any(|(l, pose)| {
            let bound = pose * nalgebra::Point3::from(l.bound_centre);
            if (bound.coords - centre).norm() > l.bound_radius_m + radius_m {
                return false;
            }
            query::distance(&to_pose(pose), &l.hull, &at, &ball).is_ok_and(|d| d.distance <= 0.0)
        })
    }

    /// The hulls' vertices in the base frame, per link name.
    pub fn vertices(&self) -> impl Iterator<Item = (&'static str, Vec<Vector3<f64>>)> + '_ {
        self.links.iter().zip(&self.poses).map(|(l, pose)| {
            let vertices = l
                .hull
                .points()
                .iter()
                .map(|p| (pose * nalgebra::Point3::new(p.x, p.y, p.z)).coords)
                .collect();
            (l.name, vertices)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parry3d_f64::shape::Ball;
    use proptest::prelude::*;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn adjacent_links_stay_attached_in_any_configuration() {
        let kin = Ur7e::shipped();
        let g = ArmGeometry::shipped().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..200 {
            let q: Joints = std::array::from_fn(|_| rng.random_range(-3.0..3.0));
            for i in 0..6 {
                let d = g.link_to_link(&kin, &q, i, i + 1).unwrap();
                assert!(d < 0.005, "links {i} and {} apart by {d} m at {q:?}", i + 1);
            }
        }
    }

    #[test]
    fn distances_to_a_plane_and_a_ball_make_sense() {
        let kin = Ur7e::shipped();
        let g = ArmGeometry::shipped().unwrap();
        let h = std::f64::consts::FRAC_PI_2;
        let q = [0.0, -h, h, -h, -h, 0.0];
        // In this pose the upper arm stands vertical from the shoulder: for a plane 5 cm below
        // the base it is the nearest moving link, about 5 cm + shoulder height - its radius away.
        let bed = Vector3::new(0.0, 0.0, -0.05);
        let d = g.distance_to_plane(&kin, &q, &bed, &Vector3::z()).unwrap();
        assert_eq!(d.link, "upper_arm", "{d:?}");
        assert!(d.distance_m > 0.1 && d.distance_m < 0.2, "{d:?}");
        // A 1 cm ball at the probe face: the flange (wrist 3) is nearest, one tool length away.
        let tcp = kin.fk(&q).translation.vector;
        let small = Ball::new(0.01);
        let d = g
            .distance_to(
                &kin,
                &q,
                &small,
                &Isometry3::translation(tcp.x, tcp.y, tcp.z),
                false,
            )
            .unwrap();
        assert_eq!(d.link, "wrist_3", "{d:?}");
        assert!(d.distance_m > 0.13 && d.distance_m < 0.16, "{d:?}");
        // A ball at the elbow touches the arm; one 1 m away does not.
        let elbow = kin.link_frames(&q)[3].translation.vector;
        let ball = Ball::new(0.02);
        let near = g
            .distance_to(
                &kin,
                &q,
                &ball,
                &Isometry3::translation(elbow.x, elbow.y, elbow.z),
                false,
            )
            .unwrap();
        assert_eq!(near.distance_m, 0.0);
        let far = g
            .distance_to(
                &kin,
                &q,
                &ball,
                &Isometry3::translation(elbow.x, elbow.y, elbow.z + 1.0),
                false,
            )
            .unwrap();
        assert!(far.distance_m > 0.5);
    }

    #[test]
    fn the_placed_arm_agrees_with_the_exact_distance_for_balls_anywhere_near_it() {
        // The bounding-sphere shortcut must never change the answer of the exact query.
        let kin = Ur7e::shipped();
        let g = ArmGeometry::shared().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut touching, mut clear) = (0, 0);
        for _ in 0..40 {
            let q: Joints = std::array::from_fn(|_| rng.random_range(-3.0..3.0));
            let placed = g.placed(&kin, &q);
            let near: Vec<Vector3<f64>> = placed.vertices().flat_map(|(_, v)| v).collect();
            for _ in 0..100 {
                // About a random hull vertex: inside, on and outside the hulls.
                let c = near[rng.random_range(0..near.len())]
                    + Vector3::from_fn(|_, _| rng.random_range(-0.1..0.1));
                let r = rng.random_range(0.005..0.08);
                let exact = g
                    .distance_to(
                        &kin,
                        &q,
                        &Ball::new(r),
                        &Isometry3::translation(c.x, c.y, c.z),
                        false,
                    )
                    .unwrap()
                    .distance_m
                    <= 0.0;
                assert_eq!(
                    placed.ball_touches(&c, r),
                    exact,
                    "q {q:?} centre {c:?} r {r}"
                );
                if exact { touching += 1 } else { clear += 1 }
            }
        }
        assert!(
            touching > 50 && clear > 50,
            "{touching} touching, {clear} clear"
        );
        let vertices: usize = placed_vertices(g, &kin);
        assert!(vertices > 7 * 4, "{vertices}");
    }

    fn placed_vertices(g: &ArmGeometry, kin: &Ur7e) -> usize {
        g.placed(kin, &[0.0; 6])
            .vertices()
            .map(|(_, v)| v.len())
            .sum()
    }

    #[test]
    fn stl_parser_is_strict() {
        assert!(parse_binary_stl("x", &[0; 10]).is_err());
        let mut b = vec![0u8; 84];
        b[80] = 1;
        assert!(parse_binary_stl("x", &b).is_err());
        b.extend([0u8; 50]);
        assert_eq!(parse_binary_stl("x", &b).unwrap().len(), 3);
        b[84 + 12..84 + 16].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(parse_binary_stl("x", &b).is_err());
    }

    proptest! {
        #[test]
        fn stl_parser_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = parse_binary_stl("fuzz", &bytes);
        }
    }
}
