//! The registered body surface in the base frame: a height map or a triangle mesh.
//!
//! Both answer one question for the filter and the verifier: the signed distance of a point
//! from the skin (positive outside the body) and the outward normal at the closest point.

use nalgebra::Vector3;
use parry3d_f64::math::Vector as ParryVector;
use parry3d_f64::query::{PointQuery, PointQueryWithLocation};
use parry3d_f64::shape::{TriMesh, TriMeshFlags};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A surface description that cannot be used.
#[derive(Debug, Error, Clone, PartialEq)]
#[error("surface: {0}")]
pub struct SurfaceError(pub String);

/// Body surface as it travels in JSON and configs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum SurfaceSpec {
    /// Skin height `z = h(x, y)` on a regular grid, bilinearly interpolated; outside the grid
    /// the edge's slope fades out over `HEIGHT_MAP_EDGE_BLEND_M` (continuous height and slope).
    HeightMap {
        /// Base-frame (x, y) of grid sample (0, 0), m.
        origin_m: [f64; 2],
        /// Grid spacing, m.
        spacing_m: f64,
        /// Samples along x.
        nx: usize,
        /// Samples along y.
        ny: usize,
        /// `nx * ny` heights, x fastest, m.
        heights_m: Vec<f64>,
    },
    /// A triangle mesh of the skin whose triangles face outward (counter-clockwise seen from
    /// outside the body).
    Mesh {
        /// Vertex positions, m.
        vertices_m: Vec<[f64; 3]>,
        /// Vertex indices of each triangle.
        triangles: Vec<[u32; 3]>,
    },
}

/// A validated surface ready for distance queries.
#[derive(Clone)]
pub enum BodySurface {
    /// See [`SurfaceSpec::HeightMap`].
    HeightMap {
        /// Grid origin, m.
        origin_m: [f64; 2],
        /// Spacing, m.
        spacing_m: f64,
        /// Samples along x.
        nx: usize,
        /// Samples along y.
        ny: usize,
        /// Heights, x fastest, m.
        heights_m: Vec<f64>,
    },
    /// See [`SurfaceSpec::Mesh`].
    Mesh(Box<TriMesh>),
}

impl std::fmt::Debug for BodySurface {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::HeightMap { nx, ny, .. } => write!(f, "HeightMap({nx}x{ny})"),
            Self::Mesh(mesh) => write!(f, "Mesh({} triangles)", mesh.indices().len()),
        }
    }
}

/// Closest-point answer of a surface query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfaceQuery {
    /// Signed distance from the skin, positive outside the body, m.
    pub distance_m: f64,
    /// Outward unit normal of the skin near the closest point.
    pub normal: Vector3<f64>,
}

impl BodySurface {
    /// Validates a specification: sizes, finiteness, non-degenerate mesh.
    pub fn from_spec(spec: &SurfaceSpec) -> Result<Self, SurfaceError> {
        match spec {
            SurfaceSpec::HeightMap {
                origin_m,
                spacing_m,
                nx,
                ny,
                heights_m,
            } => {
                if *nx < 2 || *ny < 2 {
                    return Err(SurfaceError("height map needs at least 2x2 samples".into()));
                }
                if nx.checked_mul(*ny) != Some(heights_m.len()) {
                    return Err(SurfaceError(format!(
                        "height map {nx}x{ny} needs {} heights, got {}",
                        nx.saturating_mul(*ny),
                        heights_m.len()
                    )));
                }
                if !(spacing_m.is_finite() && *spacing_m > 0.0) {
                    return Err(SurfaceError(
                        "height map spacing must be positive and finite".into(),
                    ));
                }
                if !origin_m.iter().chain(heights_m).all(|v| v.is_finite()) {
                    return Err(SurfaceError("height map values must be finite".into()));
                }
                Ok(Self::HeightMap {
                    origin_m: *origin_m,
                    spacing_m: *spacing_m,
                    nx: *nx,
                    ny: *ny,
                    heights_m: heights_m.clone(),
                })
            }
            SurfaceSpec::Mesh {
                vertices_m,
                triangles,
            } => {
                if triangles.is_empty() {
                    return Err(SurfaceError("mesh has no triangles".into()));
                }
                if !vertices_m.iter().flatten().all(|v| v.is_finite()) {
                    return Err(SurfaceError("mesh vertices must be finite".into()));
                }
                if let Some(bad) = triangles
                    .iter()
                    .flatten()
                    .find(|&&i| i as usize >= vertices_m.len())
                {
                    return Err(SurfaceError(format!(
                        "triangle index {bad} out of {} vertices",
                        vertices_m.len()
                    )));
                }
                let vertices = vertices_m
                    .iter()
                    .map(|v| ParryVector::new(v[0], v[1], v[2]))
                    .collect();
                let mesh = TriMesh::with_flags(vertices, triangles.clone(), TriMeshFlags::ORIENTED)
                    .map_err(|e| SurfaceError(format!("mesh rejected: {e}")))?;
                Ok(Self::Mesh(Box::new(mesh)))
            }
        }
    }

    /// Signed distance and outward normal at a base-frame point.
    pub fn query(&self, point: &Vector3<f64>) -> SurfaceQuery {
        match self {
            Self::HeightMap {
                origin_m,
                spacing_m,
                nx,
                ny,
                heights_m,
            } => {
                let (h, dh_dx, dh_dy) =
                    height_and_slope(origin_m, *spacing_m, *nx, *ny, heights_m, point.x, point.y);
                // The surface z = h(x, y) has upward normal (-h_x, -h_y, 1)/sqrt(1 + h_x^2 + h_y^2);
                // to first order the distance of the point from it is (z - h) times that cosine.
                let raw = Vector3::new(-dh_dx, -dh_dy, 1.0);
                let norm = raw.norm();
                SurfaceQuery {
                    distance_m: (point.z - h) / norm,
                    normal: raw / norm,
                }
            }
            Self::Mesh(mesh) => {
                let p = ParryVector::new(point.x, point.y, point.z);
                let projection = mesh.project_local_point(p, false);
                let offset = Vector3::new(
                    point.x - projection.point.x,
                    point.y - projection.point.y,
                    point.z - projection.point.z,
                );
                let distance = offset.norm();
                let sign = if projection.is_inside { -1.0 } else { 1.0 };
                let normal = if distance > 1e-9 {
                    offset * (sign / distance)
                } else {
                    nearest_face_normal(mesh, &p)
                };
                SurfaceQuery {
                    distance_m: sign * distance,
                    normal,
                }
            }
        }
    }
}

fn nearest_face_normal(mesh: &TriMesh, point: &ParryVector) -> Vector3<f64> {
    let (_, (face, _)) = mesh.project_local_point_and_get_location(*point, false);
    mesh.triangle(face)
        .normal()
        .map(|n| Vector3::new(n.x, n.y, n.z))
        .unwrap_or_else(Vector3::z)
}

/// How far past the edge of a height map its slope fades out, m (see [`height_and_slope`]).
pub const HEIGHT_MAP_EDGE_BLEND_M: f64 = 0.03;

/// Bilinear height and its slopes at (x, y).
///
/// Outside the grid the surface continues from the nearest edge point `c` with the edge's
/// slope `s` fading linearly to zero over [`HEIGHT_MAP_EDGE_BLEND_M`] = L, per axis:
/// `h = B(c) + s_x φ(u_x) + s_y φ(u_y)` with `u = p - c` and `φ(u) = u - u|u|/(2L)` for
/// `|u| <= L`, `sign(u) L/2` beyond, so `φ' = max(0, 1 - |u|/L)`. Height and slope are
/// continuous at the edge and the height stays within `|s| L/2` of the edge value. The slopes
/// returned are the exact derivatives of that height, so the filter's first-order prediction
/// from them and the verifier's exact query agree to second order everywhere, also off the map
/// (a clamped height with the edge cell's slope disagreed to first order there). Where only one
/// axis is off the map the slope along the other carries the bilinear twist term `t φ(u)`,
/// `t = ∂²B/∂x∂y`.
fn height_and_slope(
    origin: &[f64; 2],
    spacing: f64,
    nx: usize,
    ny: usize,
    heights: &[f64],
    x: f64,
    y: f64,
) -> (f64, f64, f64) {
    let gx_raw = (x - origin[0]) / spacing;
    let gy_raw = (y - origin[1]) / spacing;
    let gx = gx_raw.clamp(0.0, (nx - 1) as f64);
    let gy = gy_raw.clamp(0.0, (ny - 1) as f64);
    let ix = (gx.floor() as usize).min(nx - 2);
    let iy = (gy.floor() as usize).min(ny - 2);
    let (fx, fy) = (gx - ix as f64, gy - iy as f64);
    let at = |i: usize, j: usize| heights[j * nx + i];
    let (h00, h10, h01, h11) = (
        at(ix, iy),
        at(ix + 1, iy),
        at(ix, iy + 1),
        at(ix + 1, iy + 1),
    );
    let h = h00 * (1.0 - fx) * (1.0 - fy)
        + h10 * fx * (1.0 - fy)
        + h01 * (1.0 - fx) * fy
        + h11 * fx * fy;
    let slope_x = ((h10 - h00) * (1.0 - fy) + (h11 - h01) * fy) / spacing;
    let slope_y = ((h01 - h00) * (1.0 - fx) + (h11 - h10) * fx) / spacing;
    let twist = (h11 - h10 - h01 + h00) / (spacing * spacing);
    // Distances past the edge, m (zero on the map).
    let ux = (gx_raw - gx) * spacing;
    let uy = (gy_raw - gy) * spacing;
    let (phi_x, dphi_x) = edge_fade(ux);
    let (phi_y, dphi_y) = edge_fade(uy);
    let height = h + slope_x * phi_x + slope_y * phi_y;
    // On the map along x (u_x = 0), moving in x also moves the edge point along the y edge,
    // whose slope s_y changes at the rate t; off the map along x, c_x stays put.
    let dh_dx = slope_x * dphi_x + if ux == 0.0 { twist * phi_y } else { 0.0 };
    let dh_dy = slope_y * dphi_y + if uy == 0.0 { twist * phi_x } else { 0.0 };
    (height, dh_dx, dh_dy)
}

/// `(φ(u), φ'(u))` of the edge fade in [`height_and_slope`].
fn edge_fade(u: f64) -> (f64, f64) {
    let l = HEIGHT_MAP_EDGE_BLEND_M;
    if u.abs() <= l {
        (u - u * u.abs() / (2.0 * l), 1.0 - u.abs() / l)
    } else {
        (u.signum() * l / 2.0, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat_height_map(z: f64) -> SurfaceSpec {
        SurfaceSpec::HeightMap {
            origin_m: [-1.0, -1.0],
            spacing_m: 0.5,
            nx: 5,
            ny: 5,
            heights_m: vec![z; 25],
        }
    }

    fn flat_mesh(z: f64) -> SurfaceSpec {
        SurfaceSpec::Mesh {
            vertices_m: vec![
                [-1.0, -1.0, z],
                [1.0, -1.0, z],
                [1.0, 1.0, z],
                [-1.0, 1.0, z],
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn both_representations_agree_on_a_flat_skin() {
        for spec in [flat_height_map(0.2), flat_mesh(0.2)] {
            let surface = BodySurface::from_spec(&spec).unwrap();
            for z in [0.25, 0.2001, 0.19, 0.1] {
                let q = surface.query(&Vector3::new(0.1, -0.2, z));
                assert!(
                    (q.distance_m - (z - 0.2)).abs() < 1e-9,
                    "{spec:?} z={z} got {}",
                    q.distance_m
                );
                assert!((q.normal - Vector3::z()).norm() < 1e-9);
            }
        }
    }

    #[test]
    fn sloped_height_map_tilts_its_normal() {
        let heights = (0..25).map(|k| 0.1 * (k % 5) as f64 * 0.5).collect();
        let spec = SurfaceSpec::HeightMap {
            origin_m: [0.0, 0.0],
            spacing_m: 0.5,
            nx: 5,
            ny: 5,
            heights_m: heights,
        };
        let q = BodySurface::from_spec(&spec)
            .unwrap()
            .query(&Vector3::new(1.0, 1.0, 1.0));
        assert!(q.normal.x < 0.0 && q.normal.z > 0.0);
    }

    /// A curved, twisted 5x4 map: `h = 0.1 + 0.3 x - 0.8 x^2 + 0.2 x y + 0.1 y^2` sampled at
    /// 20 mm.
    fn curved_map() -> (BodySurface, [f64; 2], [f64; 2]) {
        let (nx, ny, spacing) = (5, 4, 0.02);
        let origin = [-0.04, -0.03];
        let heights = (0..nx * ny)
            .map(|k| {
                let x = origin[0] + (k % nx) as f64 * spacing;
                let y = origin[1] + (k / nx) as f64 * spacing;
                0.1 + 0.3 * x - 0.8 * x * x + 0.2 * x * y + 0.1 * y * y
            })
            .collect();
        let spec = SurfaceSpec::HeightMap {
            origin_m: origin,
            spacing_m: spacing,
            nx,
            ny,
            heights_m: heights,
        };
        let upper = [
            origin[0] + (nx - 1) as f64 * spacing,
            origin[1] + (ny - 1) as f64 * spacing,
        ];
        (BodySurface::from_spec(&spec).unwrap(), origin, upper)
    }

    fn height_and_slopes(surface: &BodySurface, x: f64, y: f64) -> (f64, f64, f64) {
        match surface {
            BodySurface::HeightMap {
                origin_m,
                spacing_m,
                nx,
                ny,
                heights_m,
            } => height_and_slope(origin_m, *spacing_m, *nx, *ny, heights_m, x, y),
            BodySurface::Mesh(_) => unreachable!("a height map"),
        }
    }

    #[test]
    fn height_map_slopes_are_the_derivatives_of_its_height_on_and_off_the_map() {
        let (surface, lo, hi) = curved_map();
        let e = 1e-7;
        // Inside cells, across the edges, in the fade, beyond it, and at the corners.
        for x in [
            -0.09, -0.06, -0.05, -0.031, -0.015, 0.005, 0.03, 0.05, 0.061, 0.1,
        ] {
            for y in [-0.08, -0.045, -0.02, 0.0, 0.015, 0.029, 0.04, 0.07, 0.09] {
                let (_, sx, sy) = height_and_slopes(&surface, x, y);
                let fd_x = (height_and_slopes(&surface, x + e, y).0
                    - height_and_slopes(&surface, x - e, y).0)
                    / (2.0 * e);
                let fd_y = (height_and_slopes(&surface, x, y + e).0
                    - height_and_slopes(&surface, x, y - e).0)
                    / (2.0 * e);
                assert!(
                    (sx - fd_x).abs() < 1e-6,
                    "x slope at ({x}, {y}): {sx} vs {fd_x}"
                );
                assert!(
                    (sy - fd_y).abs() < 1e-6,
                    "y slope at ({x}, {y}): {sy} vs {fd_y}"
                );
            }
        }
        // Continuous at the edge, and bounded far off it.
        for y in [-0.02, 0.01] {
            let inside = height_and_slopes(&surface, hi[0] - 1e-9, y);
            let outside = height_and_slopes(&surface, hi[0] + 1e-9, y);
            assert!((inside.0 - outside.0).abs() < 1e-8 && (inside.1 - outside.1).abs() < 1e-6);
            let edge = height_and_slopes(&surface, lo[0], y);
            let far = height_and_slopes(&surface, lo[0] - 1.0, y);
            assert!((far.0 - edge.0).abs() <= edge.1.abs() * HEIGHT_MAP_EDGE_BLEND_M / 2.0 + 1e-12);
            assert_eq!(far.1, 0.0);
        }
    }

    #[test]
    fn bad_specs_are_refused() {
        let short = SurfaceSpec::HeightMap {
            origin_m: [0.0, 0.0],
            spacing_m: 0.1,
            nx: 3,
            ny: 3,
            heights_m: vec![0.0; 8],
        };
        assert!(BodySurface::from_spec(&short).is_err());
        let nan = SurfaceSpec::HeightMap {
            origin_m: [0.0, f64::NAN],
            spacing_m: 0.1,
            nx: 2,
            ny: 2,
            heights_m: vec![0.0; 4],
        };
        assert!(BodySurface::from_spec(&nan).is_err());
        let bad_index = SurfaceSpec::Mesh {
            vertices_m: vec![[0.0; 3]; 3],
            triangles: vec![[0, 1, 7]],
        };
        assert!(BodySurface::from_spec(&bad_index).is_err());
        let empty = SurfaceSpec::Mesh {
            vertices_m: vec![],
            triangles: vec![],
        };
        assert!(BodySurface::from_spec(&empty).is_err());
    }
}
