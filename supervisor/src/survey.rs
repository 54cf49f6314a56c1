//! The pre-scan survey and the skin-normal confidence map.
//!
//! Before the approach the supervisor sweeps the wrist depth camera over the scan region at a
//! safe height ([`waypoints`]), fuses those views with the side camera's, and builds a
//! [`NormalMap`]: for each 5 mm cell of the region, the skin normal estimated from one view's
//! points around the cell and a bound on its error, or nothing where no view supports one.
//!
//! The bound of an estimate (DESIGN.md section 4; `shared/notes/normal-estimation.md` 5a, 5c):
//! - **fit**: a local quadratic `w = a + b u + c v + d u² + e uv + f v²` fitted to the points
//!   of one view within [`LOCAL_RADIUS_M`] (horizontally) of the cell centre, in the frame of
//!   their best plane (`w` along its normal, so a steep flank is a gentle patch), and evaluated
//!   at the skin point over the query point; the slope there is linear in the coefficients,
//!   whose covariance is `σ² (AᵀA)⁻¹` with `σ` the residual (floored at the depth noise), and
//!   the normal's angle error is at most the slope error (`d atan(s) / ds <= 1`), so
//!   `k σ_slope` bounds it at `k` standard deviations;
//! - **calibration**: the camera's extrinsic rotation tolerance;
//! - **breathing**: how far the normal turns between the view's instant and any other.
//!
//! A cell needs support on all four sides of its centre (the fit interpolates, never
//! extrapolates), a residual and a curvature a patch of skin can have; where several views
//! support it their caps must intersect (`∠(n_i, n_j) <= δ_i + δ_j`), or the cell is unknown:
//! some bound is wrong. An unknown cell never lends the global fit's slope as a normal.
//!
//! Each estimate also carries how fast the normal turns with travel (the local fits' largest
//! turn rate around it, with a margin), for the bound's growth along a step or a chunk.

use crate::registration::{
    COVERAGE_CELL_M, Region, RegisteredSurface, RegistrationError, height_map,
};
use nalgebra::{Isometry3, Matrix3, Matrix6, Rotation3, Translation3, Vector3, Vector6};
use safety_qp::{NormalBound, SurfaceSpec, probe_axis};

/// Radius of the neighbourhood of a cell centre that a local fit uses, m.
pub const LOCAL_RADIUS_M: f64 = 0.010;
/// Fewest points of one view a local fit accepts.
const MIN_LOCAL_POINTS: usize = 24;
/// Fewest points in each quadrant around the cell centre (support on every side).
const MIN_QUADRANT_POINTS: usize = 4;
/// Standard deviations of the slope error the bound covers.
const SLOPE_SIGMAS: f64 = 3.0;
/// Largest residual of a local fit, m: skin is smooth at the 10 mm scale, so more means the
/// neighbourhood mixes surfaces (skin and bed, or a masked arm's edge).
const MAX_LOCAL_RESIDUAL_M: f64 = 0.001;
/// Smallest vertical component of a neighbourhood's best-plane normal: skin the wrist camera
/// keeps faces up at least this much ([`crate::sensors::DepthView::min_upward_normal`]), so a
/// plane turned further is a wall or an edge, not a patch of skin.
const MIN_PLANE_UP: f64 = 0.2;
/// Largest turn rate of the normal per metre of horizontal travel a local fit may have,
/// rad/m: skin of 60 mm radius turns its normal by 17 rad per metre along it, about 83 per
/// horizontal metre where its normal is as steep as the wrist camera keeps (vertical component
/// 0.2); more means the fit straddles an edge, not a patch of skin.
const MAX_TURN_RATE_RAD_PER_M: f64 = 150.0;
/// Margin on the turn rates seen (the local fits measure them at a 10 mm scale, against 4 mm
/// finite differences of the true normal: within 10% on the flank in the registration tests).
const TURN_RATE_MARGIN: f64 = 1.25;
/// Turn rate assumed at least, rad/m (a 0.2 m radius).
const MIN_TURN_RATE_RAD_PER_M: f64 = 5.0;
/// Cells on each side whose turn rates an estimate's growth covers (5 mm: more than a tick at
/// the free-space speed, 3.3 mm; the tick QP and the verifier use the growth over one step,
/// and the chunk QP's later steps are filtered again by the tick QP when they come).
const TURN_RATE_REACH_CELLS: i64 = 1;

/// The terms of a cell's error bound that do not come from its own fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormalErrorBudget {
    /// Rotation tolerance of the depth cameras' extrinsic calibration, rad.
    pub calibration_rad: f64,
    /// Largest turn of the skin normal with breathing, rad.
    pub breathing_rad: f64,
    /// Depth noise floor of the residual, m (an exact-looking fit never claims less).
    pub depth_noise_m: f64,
}

/// The normal estimate at one point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellNormal {
    /// Outward unit skin normal, base frame.
    pub normal: Vector3<f64>,
    /// Bound on the angle between `normal` and the true normal there, rad.
    pub error_rad: f64,
    /// How fast the true normal may turn per metre of travel from there, rad/m.
    pub turn_rate_rad_per_m: f64,
    /// Points of the view the estimate came from.
    pub points: usize,
}

/// The skin-normal confidence map over a region.
#[derive(Clone, Debug, PartialEq)]
pub struct NormalMap {
    region: Region,
    cells: Vec<Option<LocalFit>>,
    turn_rates: Vec<f64>,
    fixed_rad: f64,
    /// Cells whose views disagreed beyond their bounds.
    pub inconsistent_cells: usize,
}

/// A local quadratic fit of one view around one cell centre, in a frame tilted to the
/// neighbourhood's best plane: `w = f(u, v)` with `w` along the plane's normal. On a steep flank
/// a height field `z(x, y)` needs terms a quadratic lacks (its slope runs towards infinity
/// where the side of the body turns vertical); in the plane's frame the same skin is a gentle
/// patch, and on flat skin the frame is the base frame.
#[derive(Clone, Copy, Debug, PartialEq)]
struct LocalFit {
    /// Origin of the local frame: the plane's point above or below the cell centre, base frame.
    origin: Vector3<f64>,
    /// The local frame (u, v in the plane, w its upward normal) in the base frame.
    frame: Rotation3<f64>,
    coefficients: Vector6<f64>,
    /// `σ² (AᵀA)⁻¹` of the coefficients.
    covariance: Matrix6<f64>,
    turn_rate_rad_per_m: f64,
    points: usize,
}

/// The row `[1, u, v, u², uv, v²]` of the local quadratic at local `(u, v)` (m), in units of
/// [`LOCAL_RADIUS_M`] (which keeps `AᵀA` well conditioned).
fn quadratic_row(u: f64, v: f64) -> Vector6<f64> {
    let (u, v) = (u / LOCAL_RADIUS_M, v / LOCAL_RADIUS_M);
    Vector6::new(1.0, u, v, u * u, u * v, v * v)
}

/// Derivatives of [`quadratic_row`] with respect to `u` and `v` (m): the fit's slopes there are
/// these dotted with the coefficients.
fn slope_rows(u: f64, v: f64) -> (Vector6<f64>, Vector6<f64>) {
    let s = LOCAL_RADIUS_M;
    let (u, v) = (u / s, v / s);
    (
        Vector6::new(0.0, 1.0, 0.0, 2.0 * u, v, 0.0) / s,
        Vector6::new(0.0, 0.0, 1.0, 0.0, u, 2.0 * v) / s,
    )
}

/// The cells within `reach` cells of cell `index` (along x and y, clipped to the grid) of an
/// `nx` by `ny` grid, x fastest.
fn cells_around(index: usize, reach: i64, nx: usize, ny: usize) -> impl Iterator<Item = usize> {
    let (cx, cy) = ((index % nx) as i64, (index / nx) as i64);
    let xs = (cx - reach).max(0)..=(cx + reach).min(nx as i64 - 1);
    ((cy - reach).max(0)..=(cy + reach).min(ny as i64 - 1))
        .flat_map(move |iy| xs.clone().map(move |ix| iy as usize * nx + ix as usize))
}

impl LocalFit {
    /// Local `(u, v)` of the fitted surface's point whose base-frame `(x, y)` is given: Newton
    /// steps from the plane's point there (the patch is a graph over x and y wherever its
    /// normal points up, and the queries lie within a cell of the centre).
    fn local_at(&self, x: f64, y: f64) -> (f64, f64) {
        let to_local = self.frame.inverse();
        let a = to_local * (Vector3::new(x, y, 0.0) - self.origin);
        let b = to_local * Vector3::z();
        let on_plane = a - b * (a.z / b.z);
        let (mut u, mut v) = (on_plane.x, on_plane.y);
        for _ in 0..8 {
            let (gu, gv) = slope_rows(u, v);
            let (fu, fv) = (gu.dot(&self.coefficients), gv.dot(&self.coefficients));
            let w = quadratic_row(u, v).dot(&self.coefficients);
            let p = self.origin + self.frame * Vector3::new(u, v, w);
            let du = self.frame * Vector3::new(1.0, 0.0, fu);
            let dv = self.frame * Vector3::new(0.0, 1.0, fv);
            let jacobian = nalgebra::Matrix2::new(du.x, dv.x, du.y, dv.y);
            let Some(step) = jacobian
                .try_inverse()
                .map(|inverse| inverse * nalgebra::Vector2::new(x - p.x, y - p.y))
            else {
                break;
            };
            u += step.x;
            v += step.y;
            if step.norm() < 1e-10 {
                break;
            }
        }
        (u, v)
    }

    fn height_at(&self, x: f64, y: f64) -> f64 {
        let (u, v) = self.local_at(x, y);
        let w = quadratic_row(u, v).dot(&self.coefficients);
        (self.origin + self.frame * Vector3::new(u, v, w)).z
    }

    /// The unit normal (base frame) at the surface point over `(x, y)`, and
    /// [`SLOPE_SIGMAS`] standard deviations of the local slope there: one point found, both
    /// read from it.
    fn normal_and_error_at(&self, x: f64, y: f64) -> (Vector3<f64>, f64) {
        let (u, v) = self.local_at(x, y);
        let (gu, gv) = slope_rows(u, v);
        let normal = self.frame
            * Vector3::new(
                -gu.dot(&self.coefficients),
                -gv.dot(&self.coefficients),
                1.0,
            )
            .normalize();
        let variance =
            (gu.transpose() * self.covariance * gu)[0] + (gv.transpose() * self.covariance * gv)[0];
        (normal, SLOPE_SIGMAS * variance.max(0.0).sqrt())
    }
}

/// Points of one view binned into the region's cells for neighbourhood queries.
struct Binned<'a> {
    points: &'a [[f64; 3]],
    bins: Vec<Vec<u32>>,
}

impl<'a> Binned<'a> {
    fn new(points: &'a [[f64; 3]], region: &Region) -> Self {
        let (nx, ny) = region.cells();
        let mut bins = vec![Vec::new(); nx * ny];
        for (i, p) in points.iter().enumerate() {
            if let Some(c) = region.cell_of(p[0], p[1]) {
                bins[c].push(i as u32);
            }
        }
        Self { points, bins }
    }

    /// Points within `radius` (horizontal) of `(x, y)`.
    fn near(&self, region: &Region, x: f64, y: f64, radius: f64) -> Vec<[f64; 3]> {
        let (nx, ny) = region.cells();
        let reach = (radius / COVERAGE_CELL_M).ceil() as i64 + 1;
        let Some(centre) = region.cell_of(x, y) else {
            return Vec::new();
        };
        cells_around(centre, reach, nx, ny)
            .flat_map(|cell| &self.bins[cell])
            .map(|&i| self.points[i as usize])
            .filter(|p| (p[0] - x).powi(2) + (p[1] - y).powi(2) <= radius * radius)
            .collect()
    }
}

/// How fast the normal of the quadratic with coefficients `c` (in units of [`LOCAL_RADIUS_M`])
/// turns per metre of travel in its own `(u, v)` plane at its centre, in the worst of 32
/// directions, rad/m.
///
/// With slope `g`, Hessian `H` (in metres) and normal `n = (-g, 1) / s`, `s = sqrt(1 + |g|²)`,
/// a horizontal step `d` turns the normal by `|P (H d, 0)| / s` with `P = I - n nᵀ` (the part
/// of the change in the tangent plane): in the slope's own direction that is `f'' / s²`, across
/// it `f'' / s`.
fn turn_rate_rad_per_m(c: &Vector6<f64>) -> f64 {
    let scale = LOCAL_RADIUS_M;
    let g = Vector3::new(c[1] / scale, c[2] / scale, 0.0);
    let s = (1.0 + g.norm_squared()).sqrt();
    let n = Vector3::new(-g.x, -g.y, 1.0) / s;
    let (hxx, hxy, hyy) = (
        2.0 * c[3] / (scale * scale),
        c[4] / (scale * scale),
        2.0 * c[5] / (scale * scale),
    );
    (0..32)
        .map(|i| {
            let a = std::f64::consts::PI * f64::from(i) / 32.0;
            let (dx, dy) = (a.cos(), a.sin());
            let v = Vector3::new(hxx * dx + hxy * dy, hxy * dx + hyy * dy, 0.0);
            (v - n * n.dot(&v)).norm() / s
        })
        .fold(0.0, f64::max)
}

/// Least-squares quadratic around the cell centre `(x, y)` in the frame of the points' best
/// plane, if the points support one on every side.
fn local_fit(points: &[[f64; 3]], x: f64, y: f64, depth_noise_m: f64) -> Option<LocalFit> {
    if points.len() < MIN_LOCAL_POINTS {
        return None;
    }
    let count = points.len() as f64;
    let mean = points
        .iter()
        .map(|p| Vector3::from(*p))
        .sum::<Vector3<f64>>()
        / count;
    let scatter = points
        .iter()
        .map(|p| {
            let d = Vector3::from(*p) - mean;
            d * d.transpose()
        })
        .sum::<Matrix3<f64>>();
    let eigen = scatter.symmetric_eigen();
    let (smallest, _) = eigen
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let plane_normal = eigen.eigenvectors.column(smallest).into_owned();
    let plane_normal = plane_normal * plane_normal.z.signum();
    // A NaN normal (degenerate points) fails this too.
    if plane_normal.z.is_nan() || plane_normal.z < MIN_PLANE_UP {
        return None;
    }
    let frame = Rotation3::rotation_between(&Vector3::z(), &plane_normal)?;
    let origin = Vector3::new(
        x,
        y,
        mean.z - (plane_normal.x * (x - mean.x) + plane_normal.y * (y - mean.y)) / plane_normal.z,
    );
    let to_local = frame.inverse();
    let local: Vec<Vector3<f64>> = points
        .iter()
        .map(|p| to_local * (Vector3::from(*p) - origin))
        .collect();
    let mut quadrants = [0usize; 4];
    for l in &local {
        quadrants[usize::from(l.x >= 0.0) + 2 * usize::from(l.y >= 0.0)] += 1;
    }
    if quadrants.iter().any(|&n| n < MIN_QUADRANT_POINTS) {
        return None;
    }
    let mut ata = Matrix6::<f64>::zeros();
    let mut atb = Vector6::<f64>::zeros();
    for l in &local {
        let a = quadratic_row(l.x, l.y);
        ata += a * a.transpose();
        atb += a * l.z;
    }
    let inverse = ata.try_inverse()?;
    let c = inverse * atb;
    let residual_sq: f64 = local
        .iter()
        .map(|l| (l.z - quadratic_row(l.x, l.y).dot(&c)).powi(2))
        .sum();
    let dof = (local.len() - 6) as f64;
    let residual = (residual_sq / dof).sqrt();
    if !residual.is_finite() || residual > MAX_LOCAL_RESIDUAL_M {
        return None;
    }
    let sigma = residual.max(depth_noise_m);
    let mut fit = LocalFit {
        origin,
        frame,
        coefficients: c,
        covariance: inverse * (sigma * sigma),
        turn_rate_rad_per_m: 0.0,
        points: points.len(),
    };
    // A horizontal step of length d moves the point on the skin by at most d / n_z (n_z the
    // normal's vertical component there), and a step along the skin is no shorter in the
    // fit's plane, so the turn per metre of horizontal travel is at most the fit's own over n_z.
    let (normal, slope_error) = fit.normal_and_error_at(x, y);
    let up = normal.z;
    let turn_rate = turn_rate_rad_per_m(&c) / up;
    if !turn_rate.is_finite() || turn_rate > MAX_TURN_RATE_RAD_PER_M {
        return None;
    }
    fit.turn_rate_rad_per_m = turn_rate;
    let usable = up > 0.0 && slope_error.is_finite();
    usable.then_some(fit)
}

impl NormalMap {
    /// Builds the map over `region` from skin points of several views (each already masked:
    /// upward-facing, off the arm, inside the region).
    pub fn build(views: &[Vec<[f64; 3]>], region: Region, budget: &NormalErrorBudget) -> Self {
        let binned: Vec<Binned> = views.iter().map(|v| Binned::new(v, &region)).collect();
        let (nx, ny) = region.cells();
        let fixed_rad = budget.calibration_rad + budget.breathing_rad;
        let mut inconsistent_cells = 0;
        let mut cells = Vec::with_capacity(nx * ny);
        for index in 0..nx * ny {
            let (x, y) = region.cell_centre(index);
            let here: Vec<LocalFit> = binned
                .iter()
                .filter_map(|b| {
                    let near = b.near(&region, x, y, LOCAL_RADIUS_M);
                    local_fit(&near, x, y, budget.depth_noise_m)
                })
                .collect();
            let estimates: Vec<(Vector3<f64>, f64)> =
                here.iter().map(|f| f.normal_and_error_at(x, y)).collect();
            let best = (0..here.len()).min_by(|&a, &b| estimates[a].1.total_cmp(&estimates[b].1));
            // Two views of one cell, taken at different instants and from different cameras:
            // each cap carries its own calibration and breathing terms.
            let consistent = best.is_none_or(|best| {
                let (normal, error) = estimates[best];
                estimates.iter().all(|(other, other_error)| {
                    normal.angle(other) <= error + other_error + 2.0 * fixed_rad
                })
            });
            if !consistent {
                inconsistent_cells += 1;
            }
            cells.push(best.filter(|_| consistent).map(|best| here[best]));
        }
        let turn_rates = (0..nx * ny)
            .map(|index| {
                cells_around(index, TURN_RATE_REACH_CELLS, nx, ny)
                    .filter_map(|cell| cells[cell].as_ref())
                    .map(|f| TURN_RATE_MARGIN * f.turn_rate_rad_per_m)
                    .fold(MIN_TURN_RATE_RAD_PER_M, f64::max)
            })
            .collect();
        Self {
            region,
            cells,
            turn_rates,
            fixed_rad,
            inconsistent_cells,
        }
    }

    /// The skin height at `(x, y)` from the local fit of its cell, if the cell has one, m.
    pub fn height_at(&self, x: f64, y: f64) -> Option<f64> {
        let index = self.region.cell_of(x, y)?;
        self.cells[index].as_ref().map(|fit| fit.height_at(x, y))
    }

    /// The estimate of the cell holding `(x, y)`, if that cell has one.
    pub fn at(&self, x: f64, y: f64) -> Option<CellNormal> {
        let index = self.region.cell_of(x, y)?;
        let fit = self.cells[index].as_ref()?;
        let (normal, slope_error) = fit.normal_and_error_at(x, y);
        Some(CellNormal {
            normal,
            error_rad: slope_error + self.fixed_rad,
            turn_rate_rad_per_m: self.turn_rates[index],
            points: fit.points,
        })
    }

    /// Fraction of the cells whose centres lie within `radius_m` of `(x, y)` that have an
    /// estimate (1 where the disc holds no cell centre of the region: never).
    pub fn coverage_within(&self, x: f64, y: f64, radius_m: f64) -> f64 {
        let (mut inside, mut known) = (0usize, 0usize);
        for (index, cell) in self.cells.iter().enumerate() {
            let (cx, cy) = self.region.cell_centre(index);
            if (cx - x).powi(2) + (cy - y).powi(2) <= radius_m * radius_m {
                inside += 1;
                known += usize::from(cell.is_some());
            }
        }
        if inside == 0 {
            0.0
        } else {
            known as f64 / inside as f64
        }
    }

    /// Fraction of all cells of the region with an estimate.
    pub fn coverage(&self) -> f64 {
        self.cells.iter().filter(|c| c.is_some()).count() as f64 / self.cells.len().max(1) as f64
    }

    /// Every cell centre with its estimate, for reports against a ground truth.
    pub fn cells(&self) -> impl Iterator<Item = ((f64, f64), Option<CellNormal>)> + '_ {
        (0..self.cells.len()).map(|i| {
            let (x, y) = self.region.cell_centre(i);
            ((x, y), self.at(x, y))
        })
    }
}

/// A point this far below the global skin fit is not skin but the bed beside the body, m (the
/// local fits never see it): the global fit is within about 15 mm of the skin where the views
/// see it (the registration tests), and the bed lies 50 mm and more below the skin next to it.
const NOT_SKIN_BELOW_M: f64 = 0.025;

/// Lateral offset allowed between the registered skin point on the probe axis and the true
/// one, m: a skin displaced by `Δ` along its normal moves the axis's hit point by `Δ tan θ`,
/// with `θ < 45°` the tilt from the normal; `Δ` is at most the breathing surface amplitude
/// (the design's few millimetres: up to 4 mm in the twin's subjects) plus the local fit's
/// height error (below its 1 mm residual limit).
const AXIS_HIT_OFFSET_M: f64 = 0.005;

/// The registered skin: the global fit (distances, for the filter's height map) and the
/// confidence map (normals and their bounds, for the tilt limit).
#[derive(Clone, Debug)]
pub struct SkinModel {
    /// The fused least-squares fit.
    pub surface: RegisteredSurface,
    /// The fit as the filter's height map.
    pub spec: SurfaceSpec,
    /// Normals with error bounds.
    pub normals: NormalMap,
}

/// The skin normal the filter is given for one pose, and the bound on its error.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormalEstimate {
    /// Outward unit normal estimate, base frame.
    pub normal: Vector3<f64>,
    /// Its error bound, as the filter takes it.
    pub bound: NormalBound,
    /// Registered skin point on the probe axis (or below the probe), base frame.
    pub point: Vector3<f64>,
}

impl SkinModel {
    /// Fits the skin to every view's points and builds the confidence map over `region`; the
    /// height map for the filter covers `map_region` at `spacing_m`.
    pub fn register(
        views: &[Vec<[f64; 3]>],
        region: Region,
        map_region: &Region,
        spacing_m: f64,
        budget: &NormalErrorBudget,
    ) -> Result<Self, RegistrationError> {
        let all: Vec<[f64; 3]> = views.iter().flatten().copied().collect();
        let surface = RegisteredSurface::fit_points(&all, region)?;
        let skin_views: Vec<Vec<[f64; 3]>> = views
            .iter()
            .map(|view| {
                view.iter()
                    .filter(|p| p[2] >= surface.height_at(p[0], p[1]) - NOT_SKIN_BELOW_M)
                    .copied()
                    .collect()
            })
            .collect();
        let normals = NormalMap::build(&skin_views, region, budget);
        let mut skin = Self {
            surface,
            spec: SurfaceSpec::HeightMap {
                origin_m: [0.0; 2],
                spacing_m,
                nx: 0,
                ny: 0,
                heights_m: Vec::new(),
            },
            normals,
        };
        skin.spec = height_map(map_region, spacing_m, |x, y| skin.height_at(x, y));
        Ok(skin)
    }

    /// The skin height at `(x, y)`, m: the local fit's where the confidence map has one (it
    /// follows the skin to a fraction of a millimetre), the global fit's elsewhere.
    pub fn height_at(&self, x: f64, y: f64) -> f64 {
        self.normals
            .height_at(x, y)
            .unwrap_or_else(|| self.surface.height_at(x, y))
    }

    /// The normal estimate where the probe axis of `pose` meets the registered skin (below
    /// the probe where it does not): the confidence map's normal with its bound, grown by
    /// the normal's turn rate over `AXIS_HIT_OFFSET_M` (5 mm); where the cell has no estimate, the fit's own
    /// normal with an unknown bound (the tilt limit then allows no tilting there).
    pub fn estimate(&self, pose: &Isometry3<f64>) -> NormalEstimate {
        let point = self.axis_hit(pose);
        match self.normals.at(point.x, point.y) {
            Some(cell) => NormalEstimate {
                normal: cell.normal,
                bound: NormalBound::Within {
                    error_rad: cell.error_rad + cell.turn_rate_rad_per_m * AXIS_HIT_OFFSET_M,
                    growth_rad_per_m: cell.turn_rate_rad_per_m,
                },
                point,
            },
            None => NormalEstimate {
                normal: Vector3::from(self.surface.normal_at(point.x, point.y)),
                bound: NormalBound::Unknown,
                point,
            },
        }
    }

    /// The normal the filter is given at `(x, y)`: the confidence map's where it has one, the
    /// fit's own elsewhere.
    pub fn normal_at(&self, x: f64, y: f64) -> Vector3<f64> {
        self.normals
            .at(x, y)
            .map_or_else(|| Vector3::from(self.surface.normal_at(x, y)), |c| c.normal)
    }

    /// Where the probe axis of `pose` meets the fitted skin, from 5 cm behind the face to
    /// 30 cm ahead of it; below the probe where it does not.
    fn axis_hit(&self, pose: &Isometry3<f64>) -> Vector3<f64> {
        let p = pose.translation.vector;
        let d = probe_axis(pose);
        let above = |t: f64| {
            let q = p + d * t;
            q.z - self.height_at(q.x, q.y)
        };
        let (mut lo, step) = (-0.05, 0.005);
        while lo < 0.3 {
            let hi = lo + step;
            if above(lo) > 0.0 && above(hi) <= 0.0 {
                let (mut a, mut b) = (lo, hi);
                for _ in 0..40 {
                    let m = 0.5 * (a + b);
                    if above(m) > 0.0 { a = m } else { b = m }
                }
                return p + d * b;
            }
            lo = hi;
        }
        Vector3::new(p.x, p.y, self.height_at(p.x, p.y))
    }
}

/// The largest angle between a cell's normal estimate and the true normal at its centre, rad,
/// and the number of cells whose true normal lies outside their bound, over the cells of the
/// map whose centres lie in `over` and where `truth` knows the skin.
pub fn error_against_truth(
    map: &NormalMap,
    over: &Region,
    truth: impl Fn(f64, f64) -> Option<Vector3<f64>>,
) -> (f64, usize) {
    let (mut worst, mut misses) = (0.0f64, 0usize);
    for ((x, y), cell) in map.cells() {
        let (Some(cell), true) = (cell, over.contains(x, y)) else {
            continue;
        };
        if let Some(n) = truth(x, y) {
            let error = cell.normal.angle(&n);
            worst = worst.max(error);
            misses += usize::from(error > cell.error_rad);
        }
    }
    (worst, misses)
}

/// The survey's viewpoints: for each horizontal offset from `ready`, the skin point below
/// it, with the probe axis (and so the wrist camera) turned by the least rotation to within
/// `tilt_max_rad` of the inward skin normal there, and the probe `clearance_m` back from the
/// point along its axis. The tilt limit holds the axis within a cone about the skin normal
/// where the axis meets the skin, so such a viewpoint is one the filter lets the probe reach,
/// and the camera sees the skin near normal incidence.
pub fn waypoints(
    ready: &Isometry3<f64>,
    offsets_m: &[[f64; 2]],
    clearance_m: f64,
    tilt_max_rad: f64,
    skin: &SkinModel,
) -> Vec<Isometry3<f64>> {
    offsets_m
        .iter()
        .map(|[dx, dy]| {
            let (x, y) = (
                ready.translation.vector.x + dx,
                ready.translation.vector.y + dy,
            );
            let point = Vector3::new(x, y, skin.height_at(x, y));
            let inward = -skin.normal_at(x, y);
            let rotation = crate::motion::within_tilt(ready, &inward, tilt_max_rad)
                .map_or(ready.rotation, |turned| turned.rotation);
            let axis = rotation * Vector3::z();
            Isometry3::from_parts(Translation3::from(point - axis * clearance_m), rotation)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn region() -> Region {
        Region {
            centre_m: [0.5, 0.0],
            half_extent_m: [0.04, 0.04],
        }
    }

    fn budget() -> NormalErrorBudget {
        NormalErrorBudget {
            calibration_rad: 0.0,
            breathing_rad: 0.0,
            depth_noise_m: 1e-4,
        }
    }

    /// A cylinder of radius 0.15 m along y, axis at x = 0.5, z = 0: a curved flank.
    fn cylinder(x: f64) -> f64 {
        (0.15f64.powi(2) - (x - 0.5).powi(2)).sqrt()
    }

    fn grid(f: impl Fn(f64, f64) -> f64, x: (f64, f64), step: f64) -> Vec<[f64; 3]> {
        let mut out = Vec::new();
        let mut px = x.0;
        while px <= x.1 {
            let mut py = -0.04;
            while py <= 0.04 {
                out.push([px, py, f(px, py)]);
                py += step;
            }
            px += step;
        }
        out
    }

    #[test]
    fn the_side_of_a_narrow_body_is_bounded_where_its_normal_still_faces_up() {
        // A body of 70 mm radius along y, axis at x = 0.5, z = 0, seen down to 5 mm above its
        // axis (normal up to 85 deg from vertical): as a height field over x its slope runs to
        // 14 there, which no quadratic over a 10 mm disc follows; in the local plane's frame it
        // is a patch of constant curvature.
        let radius = 0.07;
        let body = |x: f64| (radius * radius - (x - 0.5).powi(2)).max(0.0).sqrt();
        let x_low = 0.5 - (radius * radius - 0.005f64.powi(2)).sqrt();
        let view = grid(|x, _| body(x), (x_low, 0.5), 0.0005);
        let side = Region {
            centre_m: [0.45, 0.0],
            half_extent_m: [0.04, 0.04],
        };
        let map = NormalMap::build(&[view], side, &budget());
        let mut steepest: f64 = 1.0;
        for ((x, y), cell) in map.cells() {
            let Some(cell) = cell else { continue };
            let truth = Vector3::new(x - 0.5, 0.0, body(x)).normalize();
            assert!(
                cell.normal.angle(&truth) <= cell.error_rad,
                "({x}, {y}): {} > {}",
                cell.normal.angle(&truth),
                cell.error_rad
            );
            // The turn rate per horizontal metre, 1 / (radius n_z), must be covered.
            assert!(
                cell.turn_rate_rad_per_m >= 1.0 / (radius * truth.z),
                "({x}, {y}): turn rate {} below {}",
                cell.turn_rate_rad_per_m,
                1.0 / (radius * truth.z)
            );
            steepest = steepest.min(truth.z);
        }
        // Cells reach down the side to where the normal is 60 deg from vertical at least.
        assert!(steepest < 0.5, "steepest bounded cell has n_z {steepest}");
    }

    #[test]
    fn the_bound_holds_on_a_curved_skin_and_unseen_cells_are_unknown() {
        // The view covers x up to 0.52 only: cells beyond have no support on their +x side.
        let view = grid(|x, _| cylinder(x), (0.46, 0.52), 0.001);
        let map = NormalMap::build(&[view], region(), &budget());
        let mut checked = 0;
        for ((x, y), cell) in map.cells() {
            let Some(cell) = cell else { continue };
            assert!(x < 0.52, "cell at x {x} has no support on its right");
            // The true normal anywhere in the cell: the cylinder's radial direction, which
            // depends on x only.
            for ox in [-0.0024, 0.0, 0.0024] {
                let px = x + ox;
                let truth = Vector3::new(px - 0.5, 0.0, cylinder(px)).normalize();
                let here = map.at(px, y).unwrap_or(cell);
                assert!(
                    here.normal.angle(&truth) <= here.error_rad,
                    "({px}, {y}): {} > {}",
                    here.normal.angle(&truth),
                    here.error_rad
                );
            }
            checked += 1;
        }
        assert!(checked > 20, "{checked}");
        assert!(map.at(0.535, 0.0).is_none());
        assert!(map.coverage_within(0.49, 0.0, 0.01) > 0.9);
        assert!(map.coverage_within(0.535, 0.0, 0.004) < 0.1);
        // Curvature 1/0.15 m: the turn rate the map allows must not be below it.
        let cell = map.at(0.49, 0.0).unwrap();
        assert!(
            cell.turn_rate_rad_per_m >= 1.0 / 0.15,
            "{}",
            cell.turn_rate_rad_per_m
        );
    }

    #[test]
    fn views_that_disagree_make_the_cell_unknown() {
        let flat = grid(|_, _| 0.1, (0.46, 0.54), 0.001);
        // A second view of the same cells tilted by 10 degrees: one of them is wrong.
        let tilted = grid(
            |x, _| 0.1 + (x - 0.5) * 10f64.to_radians().tan(),
            (0.46, 0.54),
            0.001,
        );
        let map = NormalMap::build(&[flat.clone(), tilted], region(), &budget());
        assert!(map.at(0.5, 0.0).is_none());
        assert!(map.inconsistent_cells > 0);
        let alone = NormalMap::build(&[flat], region(), &budget());
        let cell = alone.at(0.5, 0.0).unwrap();
        assert!(cell.normal.angle(&Vector3::z()) < 1e-9);
    }

    #[test]
    fn waypoints_look_along_the_skin_normal_from_their_clearance() {
        let points = grid(|x, _| cylinder(x), (0.46, 0.54), 0.002);
        let skin = SkinModel::register(&[points], region(), &region(), 0.01, &budget()).unwrap();
        let ready = Isometry3::from_parts(
            Translation3::new(0.5, 0.0, 0.25),
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        );
        let max = 10f64.to_radians();
        for w in waypoints(&ready, &[[0.0, 0.0], [0.035, 0.0]], 0.07, max, &skin) {
            let p = w.translation.vector;
            let estimate = skin.estimate(&w);
            // The axis meets the skin 70 mm ahead, within the cone about the inward normal.
            assert!(((estimate.point - p).norm() - 0.07).abs() < 1e-3);
            assert!(probe_axis(&w).angle(&-estimate.normal) <= max + 0.01);
        }
    }
}
