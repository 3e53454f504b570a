//! The grid through all measured cups of a frame, by least squares: the accurate angle.
//!
//! Each cup is given grid indices (i along a row, j across rows) from a first angle and
//! the nominal pitch, relative to the cup nearest the frame's centre. Then the affine grid
//! p(i, j) = o + i·u + j·v is fitted to all centres (two independent linear least-squares
//! problems, one per image axis); indices are re-assigned with the fitted grid and the fit
//! repeated, and cups further than `max_residual_px` from the grid are left out (a wrong
//! index, a defect that slipped through). The grid angle is that of u, the row direction:
//! atan2(u_y, u_x). With a few hundred cups over a VGA frame and centres good to 0.02 px it
//! is good to about 0.001°; the substrate's own scatter of cup positions dominates.

/// The fitted grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridFit {
    /// Image position of grid index (0, 0), which is the cup nearest the frame's centre.
    pub origin: [f64; 2],
    /// One pitch along a row (index i) and across rows (index j), px.
    pub u: [f64; 2],
    pub v: [f64; 2],
    /// The grid angle, radians: the grid's x axis is (cos a, sin a).
    pub angle_rad: f64,
    /// Its standard error from the residuals, radians.
    pub angle_sigma_rad: f64,
    /// RMS distance of the fitted cups from the grid, px.
    pub rms_px: f64,
    /// Cups in the fit.
    pub used: usize,
}

impl GridFit {
    /// The image position of grid node (i, j), px.
    pub fn at(&self, i: i32, j: i32) -> [f64; 2] {
        at(self, i as f64, j as f64)
    }

    /// The node nearest `p` and the distance from it, px.
    pub fn node_of(&self, p: [f64; 2]) -> Option<((i32, i32), f64)> {
        let inv = invert2([self.u, self.v])?;
        let d = [p[0] - self.origin[0], p[1] - self.origin[1]];
        let i = (inv[0][0] * d[0] + inv[0][1] * d[1]).round();
        let j = (inv[1][0] * d[0] + inv[1][1] * d[1]).round();
        if !(i.abs() < 1e6 && j.abs() < 1e6) {
            return None;
        }
        let q = self.at(i as i32, j as i32);
        Some(((i as i32, j as i32), (p[0] - q[0]).hypot(p[1] - q[1])))
    }
}

/// Settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridFitConfig {
    pub pitch_x_px: f64,
    pub pitch_y_px: f64,
    /// Cups further than this from the grid are left out, px.
    pub max_residual_px: f64,
}

impl Default for GridFitConfig {
    fn default() -> Self {
        Self {
            pitch_x_px: 44.0,
            pitch_y_px: 15.0,
            max_residual_px: 1.0,
        }
    }
}

/// The share of the cups a grid must fit.
const MIN_USED: f64 = 0.8;

/// Fits the grid to `centres` (image px), starting from the angle `angle0_rad`; needs 3
/// cups that span two rows and two columns, and gives `None` also when the grid leaves
/// more than a fifth of the cups out or its RMS residual is over half `max_residual_px`.
pub fn fit_grid(centres: &[[f64; 2]], angle0_rad: f64, frame_centre: [f64; 2], cfg: &GridFitConfig) -> Option<GridFit> {
    fit_grid_with(centres, angle0_rad, frame_centre, cfg, &mut Vec::new())
}

/// [`fit_grid`] with a reused buffer for the cups' indices.
pub fn fit_grid_with(
    centres: &[[f64; 2]],
    angle0_rad: f64,
    frame_centre: [f64; 2],
    cfg: &GridFitConfig,
    idx: &mut Vec<(f64, f64)>,
) -> Option<GridFit> {
    if centres.len() < 3 {
        return None;
    }
    let origin = *centres.iter().min_by(|a, b| {
        let da = (a[0] - frame_centre[0]).hypot(a[1] - frame_centre[1]);
        let db = (b[0] - frame_centre[0]).hypot(b[1] - frame_centre[1]);
        da.total_cmp(&db)
    })?;
    let (s, c) = angle0_rad.sin_cos();
    let mut grid = GridFit {
        origin,
        u: [cfg.pitch_x_px * c, cfg.pitch_x_px * s],
        v: [-cfg.pitch_y_px * s, cfg.pitch_y_px * c],
        angle_rad: angle0_rad,
        angle_sigma_rad: f64::INFINITY,
        rms_px: f64::INFINITY,
        used: 0,
    };
    let mut limit = f64::INFINITY;
    // Indices from the cups near the origin first: the grid is refitted as the region
    // grows, so that an angle or pitch a little off does not miscount distant cups.
    let reach = centres
        .iter()
        .map(|p| (p[0] - origin[0]).hypot(p[1] - origin[1]))
        .fold(0.0, f64::max);
    // Four pitches of the smaller kind: a few columns and rows, where an angle off by a
    // few degrees or a scale off by a tenth still gives every cup its index.
    let mut radius = (4.0 * cfg.pitch_x_px.min(cfg.pitch_y_px))
        .max(1.5 * cfg.pitch_x_px.max(cfg.pitch_y_px))
        .min(reach.max(1.0));
    loop {
        let last = radius >= reach;
        idx.clear();
        let inv = invert2([grid.u, grid.v])?;
        for p in centres {
            let d = [p[0] - grid.origin[0], p[1] - grid.origin[1]];
            if (p[0] - origin[0]).hypot(p[1] - origin[1]) > radius {
                idx.push((f64::NAN, f64::NAN));
                continue;
            }
            let i = (inv[0][0] * d[0] + inv[0][1] * d[1]).round();
            let j = (inv[1][0] * d[0] + inv[1][1] * d[1]).round();
            idx.push((i, j));
        }
        let fitted = solve(centres, idx, &grid, limit)?;
        grid = fitted;
        // After a first fit, cups far off the grid are outliers.
        limit = cfg.max_residual_px;
        if last {
            // One more pass over all cups with the final grid.
            idx.clear();
            let inv = invert2([grid.u, grid.v])?;
            for p in centres {
                let d = [p[0] - grid.origin[0], p[1] - grid.origin[1]];
                idx.push((
                    (inv[0][0] * d[0] + inv[0][1] * d[1]).round(),
                    (inv[1][0] * d[0] + inv[1][1] * d[1]).round(),
                ));
            }
            let g = solve(centres, idx, &grid, limit)?;
            // A grid that explains too few of the cups is not this frame's.
            return (g.used as f64 >= MIN_USED * centres.len() as f64 && g.rms_px <= cfg.max_residual_px / 2.0)
                .then_some(g);
        }
        radius = (radius * 2.0).min(reach);
    }
}

/// The image position of (possibly fractional) grid indices.
fn at(g: &GridFit, i: f64, j: f64) -> [f64; 2] {
    [
        g.origin[0] + i * g.u[0] + j * g.v[0],
        g.origin[1] + i * g.u[1] + j * g.v[1],
    ]
}

fn invert2(m: [[f64; 2]; 2]) -> Option<[[f64; 2]; 2]> {
    // Columns u and v: [u v]⁻¹.
    let (a, b, c, d) = (m[0][0], m[1][0], m[0][1], m[1][1]);
    let det = a * d - b * c;
    if det.abs() < 1e-9 {
        return None;
    }
    Some([[d / det, -b / det], [-c / det, a / det]])
}

/// Least squares of x = ox + i·ux + j·vx and y = oy + i·uy + j·vy over the cups with
/// indices whose residual from `grid` is within `limit`.
fn solve(centres: &[[f64; 2]], idx: &[(f64, f64)], grid: &GridFit, limit: f64) -> Option<GridFit> {
    // Normal equations in (1, i, j), shared by both axes.
    let mut ata = [[0f64; 3]; 3];
    let mut atx = [0f64; 3];
    let mut aty = [0f64; 3];
    let mut used = 0usize;
    let (mut imin, mut imax, mut jmin, mut jmax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    // The cups in the fit: with indices, and within `limit` of the previous grid.
    let fitted = || {
        centres.iter().zip(idx).filter(|(p, &(i, j))| {
            i.is_finite() && {
                let q = at(grid, i, j);
                (p[0] - q[0]).hypot(p[1] - q[1]) <= limit
            }
        })
    };
    for (p, &(i, j)) in fitted() {
        let a = [1.0, i, j];
        for r in 0..3 {
            for k in 0..3 {
                ata[r][k] += a[r] * a[k];
            }
            atx[r] += a[r] * p[0];
            aty[r] += a[r] * p[1];
        }
        used += 1;
        (imin, imax, jmin, jmax) = (imin.min(i), imax.max(i), jmin.min(j), jmax.max(j));
    }
    if used < 3 || imax <= imin || jmax <= jmin {
        return None;
    }
    let inv = invert3(ata)?;
    let mul = |b: &[f64; 3]| -> [f64; 3] {
        [
            inv[0][0] * b[0] + inv[0][1] * b[1] + inv[0][2] * b[2],
            inv[1][0] * b[0] + inv[1][1] * b[1] + inv[1][2] * b[2],
            inv[2][0] * b[0] + inv[2][1] * b[1] + inv[2][2] * b[2],
        ]
    };
    let (px, py) = (mul(&atx), mul(&aty));
    let mut out = GridFit {
        origin: [px[0], py[0]],
        u: [px[1], py[1]],
        v: [px[2], py[2]],
        angle_rad: py[1].atan2(px[1]),
        angle_sigma_rad: 0.0,
        rms_px: 0.0,
        used,
    };
    let mut ss = 0.0;
    for (p, &(i, j)) in fitted() {
        let q = at(&out, i, j);
        ss += (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
    }
    // Per-axis residual variance (3 parameters per axis).
    let dof = (2 * used).saturating_sub(6).max(1) as f64;
    let var = ss / dof;
    out.rms_px = (ss / used as f64).sqrt();
    // The angle is u's direction: its error across u is that of u_⊥ (variance var·inv[1][1]).
    let u_len = out.u[0].hypot(out.u[1]);
    out.angle_sigma_rad = (var * inv[1][1]).sqrt() / u_len;
    Some(out)
}

fn invert3(m: [[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    if det.abs() < 1e-12 {
        return None;
    }
    let c = |r0: usize, c0: usize, r1: usize, c1: usize| m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0];
    Some([
        [c(1, 1, 2, 2) / det, -c(0, 1, 2, 2) / det, c(0, 1, 1, 2) / det],
        [-c(1, 0, 2, 2) / det, c(0, 0, 2, 2) / det, -c(0, 0, 1, 2) / det],
        [c(1, 0, 2, 1) / det, -c(0, 0, 2, 1) / det, c(0, 0, 1, 1) / det],
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_points(a: f64, origin: [f64; 2], cols: i32, rows: i32, pitch: [f64; 2]) -> Vec<[f64; 2]> {
        let (s, c) = a.sin_cos();
        let mut v = Vec::new();
        for j in 0..rows {
            for i in 0..cols {
                let (x, y) = (i as f64 * pitch[0], j as f64 * pitch[1]);
                v.push([origin[0] + c * x - s * y, origin[1] + s * x + c * y]);
            }
        }
        v
    }

    #[test]
    fn exact_grid_any_angle_within_range() {
        for deg in [-3.0f64, -1.0, 0.0, 0.37, 2.9] {
            let a = deg.to_radians();
            let pts = grid_points(a, [20.0, 30.0], 14, 30, [44.0, 15.0]);
            let g = fit_grid(&pts, 0.0, [329.0, 246.0], &GridFitConfig::default()).expect("a fit");
            assert!((g.angle_rad - a).abs() < 1e-9, "{deg}°: {}", g.angle_rad.to_degrees());
            assert_eq!(g.used, pts.len());
            assert!(g.rms_px < 1e-6);
        }
    }

    #[test]
    fn magnification_and_outliers() {
        let a = 1.5f64.to_radians();
        // 2 % more magnification than nominal, one cup badly off, noise of 0.05 px.
        let mut pts = grid_points(a, [10.0, 12.0], 14, 30, [44.88, 15.3]);
        let mut state = 7u64;
        for p in &mut pts {
            for v in p.iter_mut() {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                *v += ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.17;
            }
        }
        pts[100][0] += 3.0;
        let g = fit_grid(&pts, 0.5f64.to_radians(), [329.0, 246.0], &GridFitConfig::default()).expect("a fit");
        assert_eq!(g.used, pts.len() - 1, "the displaced cup is left out");
        assert!(
            (g.angle_rad - a).abs().to_degrees() < 0.005,
            "{}",
            g.angle_rad.to_degrees()
        );
        assert!(g.angle_sigma_rad.to_degrees() < 0.005 && g.angle_sigma_rad > 0.0);
        assert!((g.u[0].hypot(g.u[1]) - 44.88).abs() < 0.01);
    }

    #[test]
    fn scale_and_first_angle_off() {
        // A lens 7 % off nominal and a first angle 2° off: every cup still gets its index.
        for (mag, a0) in [(1.07f64, -1.0f64), (0.93, 3.0), (1.05, 3.0)] {
            let a = 1f64.to_radians();
            let pts = grid_points(a, [15.0, 20.0], 14, 32, [44.0 * mag, 15.0 * mag]);
            let g = fit_grid(&pts, a0.to_radians(), [329.0, 246.0], &GridFitConfig::default())
                .unwrap_or_else(|| panic!("magnification {mag}, first angle {a0}°: no grid"));
            assert_eq!(g.used, pts.len(), "magnification {mag}, first angle {a0}°");
            assert!((g.angle_rad - a).abs() < 1e-9);
        }
        // A grid that leaves most cups out is refused rather than returned: two
        // interleaved grids half a pitch apart.
        let mut pts = grid_points(0.0, [15.0, 20.0], 14, 30, [44.0, 15.0]);
        pts.extend(grid_points(0.0, [37.0, 27.5], 14, 30, [44.0, 15.0]));
        assert!(fit_grid(&pts, 0.0, [329.0, 246.0], &GridFitConfig::default()).is_none());
    }

    #[test]
    fn too_few_cups() {
        assert!(fit_grid(&[[0.0, 0.0], [44.0, 0.0]], 0.0, [0.0, 0.0], &GridFitConfig::default()).is_none());
        // One row only: the rows' direction is unknown.
        let row: Vec<[f64; 2]> = (0..10).map(|i| [i as f64 * 44.0, 5.0]).collect();
        assert!(fit_grid(&row, 0.0, [0.0, 0.0], &GridFitConfig::default()).is_none());
    }
}
