//! A rectangle with one slope for all four sides, fitted robustly to sub-pixel edge points.

/// Edge points of the four sides of one cup, in coordinates local to the cup's box centre:
/// `top` and `bottom` as (x, y) with y the sub-pixel edge; `left` and `right` as (y, x).
#[derive(Debug, Clone, Default)]
pub struct SidePoints {
    pub sides: [Vec<[f32; 2]>; 4],
}

pub const TOP: usize = 0;
pub const BOTTOM: usize = 1;
pub const LEFT: usize = 2;
pub const RIGHT: usize = 3;

impl SidePoints {
    pub fn with_capacity(n: usize) -> Self {
        Self {
            sides: std::array::from_fn(|_| Vec::with_capacity(n)),
        }
    }
    pub fn clear(&mut self) {
        for s in &mut self.sides {
            s.clear();
        }
    }
}

/// A rectangle fitted to four sides: the long sides y = a + b·x (top, bottom), the short
/// sides x = c − b·y (left, right), one slope b for all four since the sides of a cup are
/// parallel and perpendicular. Coordinates are local to the cup's box centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RectFit {
    pub slope: f64,
    pub top: f64,
    pub bottom: f64,
    pub left: f64,
    pub right: f64,
    /// RMS distance of the inliers from their lines, px.
    pub rms: f64,
    /// Inlier counts and outlier counts per side.
    pub inliers: [u32; 4],
    pub outliers: [u32; 4],
}

impl RectFit {
    /// The centre (crossing of the two mid-lines), local coordinates.
    pub fn centre(&self) -> [f64; 2] {
        let y0 = 0.5 * (self.top + self.bottom);
        let x0 = 0.5 * (self.left + self.right);
        let b = self.slope;
        // y = y0 + b·x and x = x0 − b·y.
        let x = (x0 - b * y0) / (1.0 + b * b);
        [x, y0 + b * x]
    }

    /// Width and height of the fitted rectangle, px.
    pub fn size(&self) -> [f64; 2] {
        let k = 1.0 / (1.0 + self.slope * self.slope).sqrt();
        [(self.right - self.left) * k, (self.bottom - self.top) * k]
    }
}

/// Per-side sums of the kept points: n, Σu, Σv, Σu², Σuv, Σv².
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct SideSums {
    pub(crate) n: f64,
    pub(crate) u: f64,
    pub(crate) v: f64,
    pub(crate) uu: f64,
    pub(crate) uv: f64,
    pub(crate) vv: f64,
}

impl SideSums {
    #[inline]
    fn add(&mut self, q: [f32; 2]) {
        let (u, v) = (q[0] as f64, q[1] as f64);
        self.n += 1.0;
        self.u += u;
        self.v += v;
        self.uu += u * u;
        self.uv += u * v;
        self.vv += v * v;
    }

    /// Σ(v − a − b·u)² from the sums. The points are local to the cup (|u|, |v| of tens of
    /// px, residuals of hundredths), so the cancellation costs about 1e−11 of the result.
    #[inline]
    fn squared_residuals(&self, a: f64, b: f64) -> f64 {
        self.vv - 2.0 * a * self.v - 2.0 * b * self.uv + self.n * a * a + 2.0 * a * b * self.u + b * b * self.uu
    }
}

/// Least-squares rectangle from per-side sums; `None` when a side has fewer than
/// `min_points`.
#[inline]
pub(crate) fn fit_sums(sums: &[SideSums; 4], min_points: [usize; 4]) -> Option<RectFit> {
    let (mut num, mut den) = (0.0, 0.0);
    let mut mean = [[0f64; 2]; 4];
    for s in 0..4 {
        let q = &sums[s];
        if q.n < min_points[s] as f64 || q.n < 1.0 {
            return None;
        }
        mean[s] = [q.u / q.n, q.v / q.n];
        // Centred second moments.
        let suu = q.uu - q.u * mean[s][0];
        let suv = q.uv - q.u * mean[s][1];
        // Long sides: v − v̄ = b (u − ū); short sides, stored as (y, x): x − x̄ = −b (y − ȳ).
        num += if s < LEFT { suv } else { -suv };
        den += suu;
    }
    let b = if den > 1e-9 { num / den } else { 0.0 };
    let icpt = |s: usize, sign: f64| mean[s][1] - sign * b * mean[s][0];
    Some(RectFit {
        slope: b,
        top: icpt(TOP, 1.0),
        bottom: icpt(BOTTOM, 1.0),
        left: icpt(LEFT, -1.0),
        right: icpt(RIGHT, -1.0),
        rms: 0.0,
        inliers: std::array::from_fn(|s| sums[s].n as u32),
        outliers: [0; 4],
    })
}

impl RectFit {
    /// The side's line as v = a + b·u in its stored coordinates.
    #[inline]
    pub(crate) fn line(&self, side: usize) -> (f64, f64) {
        match side {
            TOP => (self.top, self.slope),
            BOTTOM => (self.bottom, self.slope),
            LEFT => (self.left, -self.slope),
            _ => (self.right, -self.slope),
        }
    }
}

/// Scratch for the robust fit.
#[derive(Debug, Clone, Default)]
pub struct FitScratch {
    /// |residual| per point, and the same as the bits of the f32 (for the median: the
    /// order of non-negative floats is the order of their bits as integers, and integer
    /// compares are cheaper than `total_cmp`).
    abs_res: Vec<u32>,
    residual_of: Vec<f32>,
}

impl FitScratch {
    /// Scratch for up to `n` points in all.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            abs_res: Vec::with_capacity(n),
            residual_of: Vec::with_capacity(n),
        }
    }
}

/// Σ of the squared residuals of all points against `fit`, from the per-side sums.
pub(crate) fn squared_residuals(fit: &RectFit, all: &[SideSums; 4]) -> f64 {
    (0..4)
        .map(|s| {
            let (a, b) = fit.line(s);
            all[s].squared_residuals(a, b)
        })
        .sum()
}

/// The least-squares fit `first` as the final one when the squared residuals of its
/// `total` points sum to `ss` < min_tol²: then no single one exceeds min_tol, nothing is
/// dropped, and the RMS follows from the sum.
pub(crate) fn settled(first: RectFit, ss: f64, total: f64, min_tol: f64) -> Option<RectFit> {
    (ss < min_tol * min_tol).then(|| RectFit {
        rms: (ss.max(0.0) / total.max(1.0)).sqrt(),
        ..first
    })
}

/// Robust rectangle fit: least squares, then points farther than
/// max(`min_tol`, 3.5 × the robust residual spread) from their line are dropped and the fit
/// repeated. Outliers are counted per side against the final fit.
pub fn fit_rect(p: &SidePoints, min_points: [usize; 4], min_tol: f64, scratch: &mut FitScratch) -> Option<RectFit> {
    let mut all = [SideSums::default(); 4];
    for s in 0..4 {
        for &q in &p.sides[s] {
            all[s].add(q);
        }
    }
    let first = fit_sums(&all, min_points)?;
    let total: usize = p.sides.iter().map(Vec::len).sum();
    if let Some(fit) = settled(first, squared_residuals(&first, &all), total as f64, min_tol) {
        return Some(fit);
    }
    // Residuals of the first fit; when none exceeds `min_tol` there is nothing to drop.
    scratch.residual_of.clear();
    // Whether some residual exceeds `min_tol` (a flag rather than the largest residual: no
    // NaN-aware maximum in the loop; NaNs exceed nothing either way).
    let (mut ss, mut big) = (0.0f64, false);
    for s in 0..4 {
        let (a, b) = first.line(s);
        for &q in &p.sides[s] {
            let r = q[1] as f64 - a - b * q[0] as f64;
            ss += r * r;
            big |= r.abs() > min_tol;
            scratch.residual_of.push(r.abs() as f32);
        }
    }
    if !big {
        let mut fit = first;
        fit.rms = (ss / total.max(1) as f64).sqrt();
        return Some(fit);
    }
    // Robust spread: the median absolute residual.
    let mid = total / 2;
    scratch.abs_res.clear();
    scratch.abs_res.extend(scratch.residual_of.iter().map(|r| r.to_bits()));
    // (Non-negative, so the bits' order is total_cmp's: the same median.)
    let (_, med, _) = scratch.abs_res.select_nth_unstable(mid);
    let med = f32::from_bits(*med);
    let tol = (3.5 * 1.4826 * med as f64).max(min_tol);
    let mut kept = [SideSums::default(); 4];
    let mut i = 0;
    for s in 0..4 {
        for &q in &p.sides[s] {
            if scratch.residual_of[i] as f64 <= tol {
                kept[s].add(q);
            }
            i += 1;
        }
    }
    let mut fit = fit_sums(&kept, min_points)?;
    let (mut ss, mut n) = (0.0, 0usize);
    for s in 0..4 {
        let mut out = 0;
        let (a, b) = fit.line(s);
        for &q in &p.sides[s] {
            let r = q[1] as f64 - a - b * q[0] as f64;
            if r.abs() <= tol {
                ss += r * r;
                n += 1;
            } else {
                out += 1;
            }
        }
        fit.outliers[s] = out;
    }
    fit.rms = (ss / n.max(1) as f64).sqrt();
    Some(fit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rms_from_the_sums_equals_the_residuals() {
        let mut state = 0x1234_5678_9abc_def0u64;
        let mut noise = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % 1000) as f64 / 1000.0 - 0.5
        };
        let b = -0.012f64;
        let mut p = SidePoints::with_capacity(64);
        for i in -14..=14 {
            let x = i as f64;
            p.sides[TOP].push([x as f32, (-5.5 + b * x + 0.05 * noise()) as f32]);
            p.sides[BOTTOM].push([x as f32, (5.5 + b * x + 0.05 * noise()) as f32]);
        }
        for i in -4..=4 {
            let y = i as f64;
            p.sides[LEFT].push([y as f32, (-18.0 - b * y + 0.05 * noise()) as f32]);
            p.sides[RIGHT].push([y as f32, (18.0 - b * y + 0.05 * noise()) as f32]);
        }
        let f = fit_rect(&p, [5, 5, 3, 3], 0.5, &mut FitScratch::default()).expect("fit");
        let (mut ss, mut n) = (0.0, 0);
        for s in 0..4 {
            let (a, b) = f.line(s);
            for q in &p.sides[s] {
                ss += (q[1] as f64 - a - b * q[0] as f64).powi(2);
                n += 1;
            }
        }
        let rms = (ss / n as f64).sqrt();
        assert!(rms > 0.005 && (f.rms - rms).abs() < 1e-9, "{} vs {rms}", f.rms);
        assert_eq!(f.outliers, [0; 4]);
    }

    #[test]
    fn rect_fit_recovers_a_tilted_rectangle_and_drops_outliers() {
        let b = 0.01f64;
        let (t, bo, l, r) = (-5.5, 5.5, -18.0, 18.0);
        let mut p = SidePoints::with_capacity(64);
        for i in -14..=14 {
            let x = i as f64;
            p.sides[TOP].push([x as f32, (t + b * x) as f32]);
            p.sides[BOTTOM].push([x as f32, (bo + b * x) as f32]);
        }
        for i in -3..=3 {
            let y = i as f64;
            p.sides[LEFT].push([y as f32, (l - b * y) as f32]);
            p.sides[RIGHT].push([y as f32, (r - b * y) as f32]);
        }
        p.sides[TOP][3][1] += 3.0; // a notch
        let mut s = FitScratch::default();
        let f = fit_rect(&p, [5, 5, 3, 3], 0.3, &mut s).expect("fit");
        assert!((f.slope - b).abs() < 1e-5);
        assert!((f.top - t).abs() < 1e-5 && (f.right - r).abs() < 1e-5);
        assert_eq!(f.outliers, [1, 0, 0, 0]);
        let c = f.centre();
        assert!(c[0].abs() < 1e-5 && c[1].abs() < 1e-5, "{c:?}");
    }
}
