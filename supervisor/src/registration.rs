//! Body-surface registration: depth images to skin points (back-projection, upward-facing
//! points, the arm masked out), and the skin as a smooth height field `z = f(x, y)` over the
//! scan region, fitted by least squares (faer) to the points of one or more depth views. The
//! survey (module `survey`) refines it with local fits and normal bounds; both become the safety
//! filter's height map through [`height_map`].
//!
//! Model: a bivariate polynomial of total degree [`DEGREE`] in coordinates normalised to the
//! region, `f(x, y) = sum_{i+j<=4} c_ij xn^i yn^j`. Points that do not belong to the skin (the arm
//! and probe above it, the bed at the edges) are rejected by re-fitting after dropping residuals
//! beyond three robust standard deviations (1.4826 times the median absolute residual).

use faer::prelude::*;
use nalgebra::Vector3;
use safety_qp::SurfaceSpec;

/// Depth points closer than this to an arm link are the arm's, m.
pub const ARM_MASK_MARGIN_M: f64 = 0.03;
/// Radius of the probe body masked out of the depth image, m.
pub const PROBE_MASK_RADIUS_M: f64 = 0.04;
/// Depth points are gathered and fitted over the scan region scaled by this (so that a part
/// hidden by the arm is interpolated from its surroundings).
pub const FIT_REGION_SCALE: f64 = 2.0;

/// Total degree of the fitted polynomial.
pub const DEGREE: usize = 4;
/// Robust re-fitting passes after the first fit.
const REFIT_PASSES: usize = 5;
/// Residuals below this are never rejected, m (depth noise floor).
const MIN_REJECT_M: f64 = 0.001;
/// Fewest points a fit accepts.
const MIN_POINTS: usize = 60;
/// Side of the cells that record where the fit is supported by points, m.
pub const COVERAGE_CELL_M: f64 = 0.005;
/// Largest distance between neighbouring pixels' points on one surface, m.
pub const MAX_NEIGHBOUR_GAP_M: f64 = 0.02;
/// Smallest vertical component of the normal of a point the side camera keeps as skin (60
/// degrees from vertical: the side camera sees the flank at grazing angles).
pub const MIN_UPWARD_NORMAL: f64 = 0.5;
/// Smallest vertical component of the normal of a point the wrist camera keeps as skin (78
/// degrees from vertical: it looks at the flank along the probe axis).
pub const WRIST_MIN_UPWARD_NORMAL: f64 = 0.2;

/// Why a registration failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegistrationError {
    /// The depth image is malformed.
    #[error("depth image: {0}")]
    BadImage(String),
    /// Too few depth points fall into the region.
    #[error("only {found} depth points in the scan region (need {MIN_POINTS})")]
    TooFewPoints {
        /// Points found.
        found: usize,
    },
    /// The fit is numerically unusable.
    #[error("surface fit failed: {0}")]
    Fit(String),
}

/// A pinhole depth camera: pose and intrinsics (depth is measured along the optical axis).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthCamera {
    /// Camera centre, base frame, m.
    pub eye_m: [f64; 3],
    /// Unit viewing direction.
    pub forward: [f64; 3],
    /// Unit image-right direction.
    pub right: [f64; 3],
    /// Unit image-down direction.
    pub down: [f64; 3],
    /// Horizontal field of view, rad.
    pub fov_rad: f64,
}

/// One depth frame.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthFrame {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Row-major depth along the optical axis, m (0 or non-finite: no return).
    pub depth_m: Vec<f32>,
    /// The camera.
    pub camera: DepthCamera,
}

impl DepthFrame {
    /// Base-frame point of pixel `(row, col)`, if it has a return.
    fn point(&self, row: usize, col: usize, t: f64, aspect: f64) -> Option<[f64; 3]> {
        let d = f64::from(*self.depth_m.get(row * self.width + col)?);
        if !(d.is_finite() && d > 0.0) {
            return None;
        }
        // Pixel (col, row) looks along forward + u right + v down with u, v the normalised
        // image coordinates scaled by tan(fov/2); depth d along the axis puts the point at
        // eye + d (forward + u right + v down).
        let u = ((col as f64 + 0.5) / self.width as f64 * 2.0 - 1.0) * t;
        let v = ((row as f64 + 0.5) / self.height as f64 * 2.0 - 1.0) * t * aspect;
        let c = &self.camera;
        Some(std::array::from_fn(|k| {
            c.eye_m[k] + d * (c.forward[k] + u * c.right[k] + v * c.down[k])
        }))
    }

    fn check(&self) -> Result<(f64, f64), RegistrationError> {
        if self.width < 2 || self.height < 2 || self.depth_m.len() != self.width * self.height {
            return Err(RegistrationError::BadImage(format!(
                "{}x{} image with {} depth values",
                self.height,
                self.width,
                self.depth_m.len()
            )));
        }
        let c = &self.camera;
        let finite = |v: &[f64; 3]| v.iter().all(|x| x.is_finite());
        let usable = c.fov_rad.is_finite()
            && c.fov_rad > 0.0
            && c.fov_rad < 3.0
            && [c.eye_m, c.forward, c.right, c.down].iter().all(finite);
        if !usable {
            return Err(RegistrationError::BadImage(
                "camera parameters out of range".into(),
            ));
        }
        Ok((
            (0.5 * c.fov_rad).tan(),
            self.height as f64 / self.width as f64,
        ))
    }

    /// Base-frame points of every valid pixel.
    pub fn points(&self) -> Result<Vec<[f64; 3]>, RegistrationError> {
        let (t, aspect) = self.check()?;
        Ok((0..self.height)
            .flat_map(|row| (0..self.width).map(move |col| (row, col)))
            .filter_map(|(row, col)| self.point(row, col, t, aspect))
            .collect())
    }

    /// Points on surfaces that face up: the local normal (from the right and lower neighbour
    /// pixels, turned toward the camera) has a vertical component of at least `min_up`, and
    /// the neighbours are within [`MAX_NEIGHBOUR_GAP_M`] (no depth edge). The flanks of the
    /// torso and the sides of the arm fall away.
    pub fn upward_points(&self, min_up: f64) -> Result<Vec<[f64; 3]>, RegistrationError> {
        let (t, aspect) = self.check()?;
        let mut out = Vec::new();
        for row in 0..self.height - 1 {
            for col in 0..self.width - 1 {
                let (Some(p), Some(right), Some(below)) = (
                    self.point(row, col, t, aspect),
                    self.point(row, col + 1, t, aspect),
                    self.point(row + 1, col, t, aspect),
                ) else {
                    continue;
                };
                let p = Vector3::from(p);
                let a = Vector3::from(right) - p;
                let b = Vector3::from(below) - p;
                if a.norm() > MAX_NEIGHBOUR_GAP_M || b.norm() > MAX_NEIGHBOUR_GAP_M {
                    continue;
                }
                let n = a.cross(&b);
                let Some(n) = n.try_normalize(1e-15) else {
                    continue;
                };
                let toward_camera = Vector3::from(self.camera.eye_m) - p;
                let n = if n.dot(&toward_camera) < 0.0 { -n } else { n };
                if n.z >= min_up {
                    out.push(p.into());
                }
            }
        }
        Ok(out)
    }
}

/// The scan region: an axis-aligned rectangle in the base frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Region {
    /// Centre (x, y), m.
    pub centre_m: [f64; 2],
    /// Half extents (x, y), m.
    pub half_extent_m: [f64; 2],
}

impl Region {
    /// The same centre with both half extents multiplied by `factor`.
    pub fn scaled(&self, factor: f64) -> Region {
        Region {
            centre_m: self.centre_m,
            half_extent_m: self.half_extent_m.map(|h| h * factor),
        }
    }

    pub(crate) fn contains(&self, x: f64, y: f64) -> bool {
        (x - self.centre_m[0]).abs() <= self.half_extent_m[0]
            && (y - self.centre_m[1]).abs() <= self.half_extent_m[1]
    }

    /// Cells of [`COVERAGE_CELL_M`] along x and y.
    pub(crate) fn cells(&self) -> (usize, usize) {
        let n = |h: f64| ((2.0 * h / COVERAGE_CELL_M).ceil() as usize).max(1);
        (n(self.half_extent_m[0]), n(self.half_extent_m[1]))
    }

    /// Index of the coverage cell holding `(x, y)`.
    pub(crate) fn cell_of(&self, x: f64, y: f64) -> Option<usize> {
        let (nx, ny) = self.cells();
        let fx = (x - self.centre_m[0] + self.half_extent_m[0]) / COVERAGE_CELL_M;
        let fy = (y - self.centre_m[1] + self.half_extent_m[1]) / COVERAGE_CELL_M;
        (fx >= 0.0 && fy >= 0.0 && (fx as usize) < nx && (fy as usize) < ny)
            .then(|| fy as usize * nx + fx as usize)
    }

    /// Centre of coverage cell `index`.
    pub(crate) fn cell_centre(&self, index: usize) -> (f64, f64) {
        let (nx, _) = self.cells();
        (
            self.centre_m[0] - self.half_extent_m[0]
                + ((index % nx) as f64 + 0.5) * COVERAGE_CELL_M,
            self.centre_m[1] - self.half_extent_m[1]
                + ((index / nx) as f64 + 0.5) * COVERAGE_CELL_M,
        )
    }

    fn normalised(&self, x: f64, y: f64) -> (f64, f64) {
        (
            (x - self.centre_m[0]) / self.half_extent_m[0],
            (y - self.centre_m[1]) / self.half_extent_m[1],
        )
    }
}

/// The robot as seen by the depth camera: its link hulls at joints `q` and the probe between
/// the flange and the TCP. Depth points on it are not skin.
pub struct ArmMask<'a> {
    arm: hw_ur7e::geometry::PlacedArm<'a>,
    flange: Vector3<f64>,
    tcp: Vector3<f64>,
    probe_axis: Vector3<f64>,
    margin_m: f64,
    probe_radius_m: f64,
}

impl<'a> ArmMask<'a> {
    /// The mask of the arm at joints `q_rad` (when the depth frame was taken): points closer
    /// than `margin_m` to a link hull, or than `probe_radius_m` to the flange-to-TCP segment,
    /// are the robot's.
    pub fn new(
        kinematics: &hw_ur7e::Ur7e,
        geometry: &'a hw_ur7e::geometry::ArmGeometry,
        q_rad: [f64; 6],
        margin_m: f64,
        probe_radius_m: f64,
    ) -> Self {
        let tcp_pose = kinematics.fk(&q_rad);
        ArmMask {
            arm: geometry.placed(kinematics, &q_rad),
            flange: kinematics.flange(&q_rad).translation.vector,
            tcp: tcp_pose.translation.vector,
            probe_axis: tcp_pose.rotation * Vector3::z(),
            margin_m,
            probe_radius_m,
        }
    }

    /// Whether `p` lies on the arm or the probe. Registration runs with the probe hovering
    /// clear of the skin, so everything behind the plane of the probe face (on the arm's side
    /// of it) is taken to be the robot too.
    pub fn covers(&self, p: &[f64; 3]) -> bool {
        let point = Vector3::from(*p);
        if (point - self.tcp).dot(&self.probe_axis) <= 0.0 {
            return true;
        }
        // Distance from p to the segment flange..tcp: clamp the projection onto the segment.
        let axis = self.tcp - self.flange;
        let s = ((point - self.flange).dot(&axis) / axis.norm_squared().max(1e-12)).clamp(0.0, 1.0);
        if (point - (self.flange + axis * s)).norm() <= self.probe_radius_m {
            return true;
        }
        self.arm.ball_touches(&point, self.margin_m)
    }
}

/// Horizontal size of the columns in which only the top surface is kept as skin, m.
const TOP_SURFACE_BIN_M: f64 = 0.002;
/// Depth noise allowed below a column's top point on top of the skin's own rise, m.
const TOP_SURFACE_NOISE_M: f64 = 0.001;

/// The points of a depth frame inside `region` whose normal has a vertical component of at
/// least `min_up`, that are not on the arm (where a mask is given), and that lie on the top
/// surface of their column: the candidate skin points of one view.
///
/// Nothing but the (masked) arm is above the skin of a patient lying on a bed, so in each
/// column the skin is the highest surface. A view past the edge of the body also sees the bed
/// under an overhanging flank, in the same columns as the skin and tens of millimetres below
/// it. A point is compared with the highest point of the 3 x 3 columns (2 mm, `TOP_SURFACE_BIN_M`)
/// around its own (one column alone may hold only bed points where the skin is sampled
/// sparsely). Skin whose normal has vertical component `u` rises at most `sqrt(1 - u²) / u`
/// per metre of horizontal travel, and two points of that block lie at most `3 sqrt(2)` bins
/// apart, so a point further below the block's top than that rise plus depth noise is another
/// surface.
pub fn skin_points(
    frame: &DepthFrame,
    region: &Region,
    arm: Option<&ArmMask>,
    min_up: f64,
) -> Result<Vec<[f64; 3]>, RegistrationError> {
    let points: Vec<[f64; 3]> = frame
        .upward_points(min_up)?
        .into_iter()
        .filter(|p| region.contains(p[0], p[1]) && !arm.is_some_and(|m| m.covers(p)))
        .collect();
    let u = min_up.clamp(0.1, 1.0);
    let depth = (1.0 - u * u).sqrt() / u * 3.0 * std::f64::consts::SQRT_2 * TOP_SURFACE_BIN_M
        + TOP_SURFACE_NOISE_M;
    let column = |p: &[f64; 3]| {
        (
            (p[0] / TOP_SURFACE_BIN_M).floor() as i64,
            (p[1] / TOP_SURFACE_BIN_M).floor() as i64,
        )
    };
    let mut top = std::collections::HashMap::new();
    for p in &points {
        let z = top.entry(column(p)).or_insert(f64::NEG_INFINITY);
        *z = p[2].max(*z);
    }
    let block_top = |(cx, cy): (i64, i64)| {
        (-1..=1)
            .flat_map(|dx| (-1..=1).map(move |dy| (cx + dx, cy + dy)))
            .filter_map(|c| top.get(&c).copied())
            .fold(f64::NEG_INFINITY, f64::max)
    };
    Ok(points
        .into_iter()
        .filter(|p| p[2] >= block_top(column(p)) - depth)
        .collect())
}

/// A height function over `r` sampled at `spacing_m` as the safety filter's height map.
pub fn height_map(r: &Region, spacing_m: f64, height_m: impl Fn(f64, f64) -> f64) -> SurfaceSpec {
    let spacing_m = spacing_m.max(1e-3);
    let nx = ((2.0 * r.half_extent_m[0] / spacing_m).ceil() as usize + 1).max(2);
    let ny = ((2.0 * r.half_extent_m[1] / spacing_m).ceil() as usize + 1).max(2);
    let origin_m = [
        r.centre_m[0] - r.half_extent_m[0],
        r.centre_m[1] - r.half_extent_m[1],
    ];
    let mut heights_m = Vec::with_capacity(nx * ny);
    for iy in 0..ny {
        for ix in 0..nx {
            heights_m.push(height_m(
                origin_m[0] + ix as f64 * spacing_m,
                origin_m[1] + iy as f64 * spacing_m,
            ));
        }
    }
    SurfaceSpec::HeightMap {
        origin_m,
        spacing_m,
        nx,
        ny,
        heights_m,
    }
}

/// The fitted skin surface.
#[derive(Clone, Debug, PartialEq)]
pub struct RegisteredSurface {
    /// Where the fit holds.
    pub region: Region,
    /// Coefficients in [`monomials`] order.
    pub coefficients: Vec<f64>,
    /// Points used in the final fit.
    pub points_used: usize,
    /// 5 mm cells of the region (x fastest) that hold at least one point of the final fit:
    /// where the surface is measured rather than interpolated.
    pub covered: Vec<bool>,
    /// Points rejected as not skin.
    pub points_rejected: usize,
    /// RMS residual of the final fit, m.
    pub rms_residual_m: f64,
}

/// Exponents `(i, j)` of the monomials `xn^i yn^j`, total degree at most [`DEGREE`].
pub fn monomials() -> Vec<(i32, i32)> {
    let mut out = Vec::new();
    for total in 0..=DEGREE as i32 {
        for i in (0..=total).rev() {
            out.push((i, total - i));
        }
    }
    out
}

impl RegisteredSurface {
    /// Fits the surface to the upward-facing depth points inside `region` that are not on the
    /// arm (where a mask is given).
    pub fn fit(
        frame: &DepthFrame,
        region: Region,
        arm: Option<&ArmMask>,
    ) -> Result<Self, RegistrationError> {
        Self::fit_points(
            &skin_points(frame, &region, arm, MIN_UPWARD_NORMAL)?,
            region,
        )
    }

    /// Fits the surface to base-frame points (those outside `region` are ignored).
    pub fn fit_points(points: &[[f64; 3]], region: Region) -> Result<Self, RegistrationError> {
        let inside: Vec<[f64; 3]> = points
            .iter()
            .copied()
            .filter(|p| p.iter().all(|v| v.is_finite()) && region.contains(p[0], p[1]))
            .collect();
        let terms = monomials();
        // Start from the upper half of the points: after masking the arm, the skin is the
        // highest surface in view and the bed or floor lies below it; later passes take back
        // every point the fit explains.
        let mut heights: Vec<f64> = inside.iter().map(|p| p[2]).collect();
        heights.sort_by(f64::total_cmp);
        let median = heights.get(heights.len() / 2).copied().unwrap_or(0.0);
        let mut keep: Vec<bool> = inside.iter().map(|p| p[2] >= median).collect();
        let mut fit = None;
        for _ in 0..=REFIT_PASSES {
            let used: Vec<&[f64; 3]> = inside
                .iter()
                .zip(&keep)
                .filter_map(|(p, k)| k.then_some(p))
                .collect();
            if used.len() < MIN_POINTS.max(terms.len() * 4) / 2 {
                return Err(RegistrationError::TooFewPoints { found: used.len() });
            }
            let a = Mat::<f64>::from_fn(used.len(), terms.len(), |r, c| {
                let (xn, yn) = region.normalised(used[r][0], used[r][1]);
                xn.powi(terms[c].0) * yn.powi(terms[c].1)
            });
            let b = Mat::<f64>::from_fn(used.len(), 1, |r, _| used[r][2]);
            let x = a.col_piv_qr().solve_lstsq(&b);
            let coefficients: Vec<f64> = (0..terms.len()).map(|i| x[(i, 0)]).collect();
            if coefficients.iter().any(|c| !c.is_finite()) {
                return Err(RegistrationError::Fit("non-finite coefficients".into()));
            }
            let (nx, ny) = region.cells();
            let mut covered = vec![false; nx * ny];
            for p in &used {
                if let Some(i) = region.cell_of(p[0], p[1]) {
                    covered[i] = true;
                }
            }
            let surface = RegisteredSurface {
                region,
                coefficients,
                covered,
                points_used: used.len(),
                points_rejected: inside.len() - used.len(),
                rms_residual_m: 0.0,
            };
            let residuals: Vec<f64> = inside
                .iter()
                .map(|p| p[2] - surface.height_at(p[0], p[1]))
                .collect();
            let mut used_abs: Vec<f64> = residuals
                .iter()
                .zip(&keep)
                .filter_map(|(r, k)| k.then_some(r.abs()))
                .collect();
            let rms = (used_abs.iter().map(|r| r * r).sum::<f64>() / used_abs.len() as f64).sqrt();
            used_abs.sort_by(f64::total_cmp);
            let mad = used_abs[used_abs.len() / 2];
            let threshold = (3.0 * 1.4826 * mad).max(MIN_REJECT_M);
            let next: Vec<bool> = residuals.iter().map(|r| r.abs() <= threshold).collect();
            let converged = next == keep;
            keep = next;
            fit = Some(RegisteredSurface {
                rms_residual_m: rms,
                ..surface
            });
            if converged {
                break;
            }
        }
        fit.ok_or_else(|| RegistrationError::Fit("no fit".into()))
    }

    /// Fitted skin height at a base-frame `(x, y)`, m (the polynomial is evaluated at the
    /// nearest point of the region outside it, so it never extrapolates wildly).
    pub fn height_at(&self, x: f64, y: f64) -> f64 {
        let (xn, yn) = self.region.normalised(x, y);
        let (xn, yn) = (xn.clamp(-1.0, 1.0), yn.clamp(-1.0, 1.0));
        monomials()
            .iter()
            .zip(&self.coefficients)
            .map(|((i, j), c)| c * xn.powi(*i) * yn.powi(*j))
            .sum()
    }

    /// Outward unit normal of the fitted skin at `(x, y)` (from central differences of 1 mm).
    pub fn normal_at(&self, x: f64, y: f64) -> [f64; 3] {
        let h = 0.001;
        let dzdx = (self.height_at(x + h, y) - self.height_at(x - h, y)) / (2.0 * h);
        let dzdy = (self.height_at(x, y + h) - self.height_at(x, y - h)) / (2.0 * h);
        let n = (dzdx * dzdx + dzdy * dzdy + 1.0).sqrt();
        [-dzdx / n, -dzdy / n, 1.0 / n]
    }

    /// The surface over `r` as a height map at `spacing_m` for the safety filter.
    pub fn height_map(&self, r: &Region, spacing_m: f64) -> SurfaceSpec {
        height_map(r, spacing_m, |x, y| self.height_at(x, y))
    }

    /// Whether the fit has a point in the cell holding `(x, y)`.
    pub fn is_covered(&self, x: f64, y: f64) -> bool {
        self.region.cell_of(x, y).is_some_and(|i| self.covered[i])
    }

    /// Fraction of the fit region's cells that hold a point of the fit.
    pub fn coverage(&self) -> f64 {
        self.covered.iter().filter(|c| **c).count() as f64 / self.covered.len().max(1) as f64
    }

    /// RMS and largest absolute difference from a reference height function over `over` on a
    /// [`COVERAGE_CELL_M`] grid, where the reference has a surface, m.
    pub fn error_against(
        &self,
        over: &Region,
        reference: impl Fn(f64, f64) -> Option<f64>,
    ) -> (f64, f64) {
        height_error(over, |x, y| Some(self.height_at(x, y) - reference(x, y)?))
    }
}

/// RMS and largest absolute value of a height error over `over` on a [`COVERAGE_CELL_M`]
/// grid, where it is known, m.
pub fn height_error(over: &Region, error_m: impl Fn(f64, f64) -> Option<f64>) -> (f64, f64) {
    let (nx, ny) = over.cells();
    let (mut sum, mut max, mut n) = (0.0, 0.0f64, 0usize);
    for index in 0..nx * ny {
        let (x, y) = over.cell_centre(index);
        if let Some(e) = error_m(x, y) {
            sum += e * e;
            max = max.max(e.abs());
            n += 1;
        }
    }
    if n == 0 {
        (f64::NAN, f64::NAN)
    } else {
        ((sum / n as f64).sqrt(), max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn region() -> Region {
        Region {
            centre_m: [0.4, 0.1],
            half_extent_m: [0.1, 0.1],
        }
    }

    fn dome(x: f64, y: f64) -> f64 {
        0.2 - 2.0 * (x - 0.42).powi(2) - 1.5 * (y - 0.08).powi(2)
    }

    fn grid_points(f: impl Fn(f64, f64) -> f64) -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        for i in 0..41 {
            for j in 0..41 {
                let x = 0.3 + i as f64 * 0.005;
                let y = 0.0 + j as f64 * 0.005;
                pts.push([x, y, f(x, y)]);
            }
        }
        pts
    }

    #[test]
    fn a_quadratic_dome_is_recovered_exactly() {
        let s = RegisteredSurface::fit_points(&grid_points(dome), region()).unwrap();
        let (rms, max) = s.error_against(&region(), |x, y| Some(dome(x, y)));
        assert!(rms < 1e-9 && max < 1e-9, "{rms} {max}");
        let n = s.normal_at(0.42, 0.08);
        assert!((n[2] - 1.0).abs() < 1e-6, "{n:?}");
    }

    #[test]
    fn points_off_the_skin_are_rejected() {
        // The skin covers x < 0.45; beyond it the camera sees the bed 0.2 m lower (a step a
        // smooth surface cannot follow), and a few stray returns float above the skin (the arm
        // itself is masked out before the fit, see `ArmMask`).
        let skin = |x: f64, y: f64| dome(x, y);
        let mut pts: Vec<[f64; 3]> = grid_points(skin)
            .into_iter()
            .map(|p| if p[0] > 0.45 { [p[0], p[1], 0.0] } else { p })
            .collect();
        let bed = pts.iter().filter(|p| p[2] == 0.0).count();
        for i in 0..30 {
            let x = 0.32 + (i % 10) as f64 * 0.01;
            let y = 0.02 + (i / 10) as f64 * 0.03;
            pts.push([x, y, skin(x, y) + 0.03]);
        }
        let s = RegisteredSurface::fit_points(&pts, region()).unwrap();
        assert!(
            s.points_rejected >= bed + 30,
            "{} of {}",
            s.points_rejected,
            bed + 30
        );
        let on_skin = Region {
            centre_m: [0.375, 0.1],
            half_extent_m: [0.07, 0.1],
        };
        let (_, max) = s.error_against(&on_skin, |x, y| Some(dome(x, y)));
        assert!(max < 1e-6, "{max}");
    }

    #[test]
    fn too_few_points_is_an_error() {
        let pts = vec![[0.4, 0.1, 0.2]; 10];
        assert!(matches!(
            RegisteredSurface::fit_points(&pts, region()),
            Err(RegistrationError::TooFewPoints { .. })
        ));
    }

    #[test]
    fn back_projection_inverts_a_hand_made_pixel() {
        // A camera 1 m above the origin looking straight down; the centre pixel of a 2x2 image
        // does not exist, so check pixel (0, 0): u = v = -tan(fov/2)/2.
        let camera = DepthCamera {
            eye_m: [0.0, 0.0, 1.0],
            forward: [0.0, 0.0, -1.0],
            right: [1.0, 0.0, 0.0],
            down: [0.0, -1.0, 0.0],
            fov_rad: std::f64::consts::FRAC_PI_2,
        };
        let frame = DepthFrame {
            height: 2,
            width: 2,
            depth_m: vec![0.5, 0.0, f32::NAN, 0.5],
            camera,
        };
        let p = frame.points().unwrap();
        assert_eq!(p.len(), 2);
        // A flat floor seen from above faces up everywhere (64 px: neighbours 16 mm apart);
        // with a 10 cm step in the middle, the pixels at the edge are not used.
        let floor = DepthFrame {
            height: 64,
            width: 64,
            depth_m: vec![0.5; 64 * 64],
            camera,
        };
        assert_eq!(floor.upward_points(0.99).unwrap().len(), 63 * 63);
        let mut step = floor.clone();
        for row in 0..64 {
            for col in 32..64 {
                step.depth_m[row * 64 + col] = 0.6;
            }
        }
        assert_eq!(step.upward_points(0.99).unwrap().len(), 63 * 62);
        assert!((p[0][0] + 0.25).abs() < 1e-12 && (p[0][1] - 0.25).abs() < 1e-12);
        assert!((p[0][2] - 0.5).abs() < 1e-12);
        let bad = DepthFrame {
            depth_m: vec![1.0],
            ..frame
        };
        assert!(bad.points().is_err());
    }

    #[test]
    fn the_height_map_matches_the_fit() {
        let s = RegisteredSurface::fit_points(&grid_points(dome), region()).unwrap();
        let SurfaceSpec::HeightMap {
            origin_m,
            spacing_m,
            nx,
            heights_m,
            ..
        } = s.height_map(&region(), 0.01)
        else {
            panic!("not a height map")
        };
        let (ix, iy) = (3, 5);
        let x = origin_m[0] + ix as f64 * spacing_m;
        let y = origin_m[1] + iy as f64 * spacing_m;
        assert!((heights_m[iy * nx + ix] - dome(x, y)).abs() < 1e-9);
    }
}
