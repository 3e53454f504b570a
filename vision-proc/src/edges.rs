//! Sub-pixel edge location along a line of pixels, and straight-line fits to edge points.

/// How the sub-pixel maximum of the gradient is interpolated from three samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeakFit {
    /// The paper's eq. (4)–(7): the vertex of the parabola through the three gradient
    /// samples.
    Parabola,
    /// The vertex of the parabola through the logarithms of the samples, i.e. the centre
    /// of a Gaussian through them. A blurred step's derivative is the PSF, which is close
    /// to Gaussian, so this has a much smaller phase-dependent bias than the plain
    /// parabola; falls back to the parabola when a flank is not positive.
    Gaussian,
}

/// Fast natural logarithm for positive finite `x`, accurate to about 1e-5 absolute:
/// exponent from the bits, mantissa m ∈ [1, 2) through ln(m) = 2·atanh((m−1)/(m+1)).
#[inline]
pub fn fast_ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let atanh = t * (1.0 + t2 * (1.0 / 3.0 + t2 * (1.0 / 5.0 + t2 * (1.0 / 7.0))));
    e as f32 * std::f32::consts::LN_2 + 2.0 * atanh
}

/// Offset in (−0.5, 0.5) of the maximum of three equally spaced gradient samples a, b, c
/// with b the largest; `None` when they have no interior maximum.
#[inline]
pub fn peak_offset(a: f32, b: f32, c: f32, fit: PeakFit) -> Option<f32> {
    if !(b > 0.0 && b >= a && b >= c) {
        return None;
    }
    if fit == PeakFit::Gaussian && a > 0.0 && c > 0.0 {
        let la = fast_ln(a / b);
        let lc = fast_ln(c / b);
        let den = la + lc;
        if den < -1e-6 {
            return Some((0.5 * (la - lc) / den).clamp(-0.5, 0.5));
        }
    }
    let den = a - 2.0 * b + c;
    if den >= -1e-6 {
        return None;
    }
    Some((0.5 * (a - c) / den).clamp(-0.5, 0.5))
}

/// ln(g) for the integer gradients g = 1 ..= 510 a pair of 8-bit pixels can give.
#[derive(Debug, Clone)]
pub struct LnTable(Vec<f32>);

impl Default for LnTable {
    fn default() -> Self {
        Self(
            (0..=510)
                .map(|g| if g == 0 { f32::NAN } else { (g as f32).ln() })
                .collect(),
        )
    }
}

impl LnTable {
    /// ln(g), NaN for g ≤ 0.
    #[inline]
    pub fn ln(&self, g: i32) -> f32 {
        if g <= 0 {
            f32::NAN
        } else {
            self.0[g.min(510) as usize]
        }
    }
}

/// The gradient peak of one profile: index `k` of the largest symmetric difference, and
/// the logarithms of the differences at k − 2 ..= k + 2 with their weights (the squared
/// difference; 0 where the sample is outside the frame or not positive).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeakSample {
    pub k: f32,
    pub l: [f32; 5],
    pub w: [f32; 5],
}

impl PeakSample {
    /// Second difference of the log-gradient at the peak: −1/s² for a Gaussian peak of
    /// width s (px); NaN when a neighbour is missing.
    #[inline]
    pub fn curvature(&self) -> f32 {
        if self.w[1] > 0.0 && self.w[3] > 0.0 {
            self.l[1] - 2.0 * self.l[2] + self.l[3]
        } else {
            f32::NAN
        }
    }

    /// Sub-pixel peak position, given the curvature `kappa` (< 0) of the log-gradient.
    ///
    /// The derivative of a blurred step is the line-spread function, close to a Gaussian,
    /// whose logarithm is a parabola of curvature −1/s². With s known for the frame (all
    /// edges share the optics), only the parabola's slope is fitted, by least squares over
    /// the five samples weighted by their squared gradient (the inverse variance of the
    /// logarithm of a noisy sample). That is less noisy than a free three-point fit and
    /// works with samples missing at the frame's border.
    #[inline]
    pub fn position(&self, kappa: f32) -> Option<f32> {
        let (mut sw, mut si, mut sii, mut sy, mut siy) = (0f32, 0f32, 0f32, 0f32, 0f32);
        for j in 0..5 {
            let i = j as f32 - 2.0;
            let w = self.w[j];
            let y = self.l[j] - 0.5 * kappa * i * i;
            let wy = if w > 0.0 { w * y } else { 0.0 };
            sw += w;
            si += w * i;
            sii += w * i * i;
            sy += wy;
            siy += wy * i;
        }
        let den = sw * sii - si * si;
        if den <= 1e-6 * sw * sw {
            return None;
        }
        let beta = (sw * siy - si * sy) / den;
        let d = -beta / kappa;
        (d.abs() <= 0.75).then_some(self.k + d)
    }
}

/// A line of pixels: `px[base + i·step]` for integer i in [0, len).
#[derive(Debug, Clone, Copy)]
pub struct Profile<'a> {
    pub px: &'a [u8],
    pub base: usize,
    pub step: usize,
    pub len: usize,
}

impl Profile<'_> {
    #[inline]
    fn at(&self, i: usize) -> f32 {
        self.px[self.base + i * self.step] as f32
    }

    #[inline]
    fn at_i(&self, i: isize) -> i32 {
        self.px[self.base + i as usize * self.step] as i32
    }

    /// The gradient peak of a step of sign `sign` (+1 rising, −1 falling) near `near`:
    /// the largest symmetric difference g(i) = sign·(l(i+1) − l(i−1)) for i within ±1 of
    /// `near`, at least `min_gradient`, and a local maximum.
    #[inline]
    /// `reach` (1 or 2) is how many differences on each side of the peak are kept: the
    /// samples used stay within `reach + 1` px of the peak, so that they do not see the
    /// neighbouring cup.
    pub fn peak_sample(
        &self,
        near: f32,
        sign: i32,
        min_gradient: i32,
        reach: isize,
        ln: &LnTable,
    ) -> Option<PeakSample> {
        let c = near.round() as isize;
        let len = self.len as isize;
        let lo = (c - 1).max(1);
        let hi = (c + 1).min(len - 2);
        if lo > hi {
            return None;
        }
        let g = |i: isize| sign * (self.at_i(i + 1) - self.at_i(i - 1));
        let (mut k, mut gk) = (lo, g(lo));
        for j in lo + 1..=hi {
            let gj = g(j);
            if gj > gk {
                k = j;
                gk = gj;
            }
        }
        if gk < min_gradient.max(1) {
            return None;
        }
        if (k >= 2 && g(k - 1) > gk) || (k + 2 < len && g(k + 1) > gk) {
            return None;
        }
        let mut p = PeakSample {
            k: k as f32,
            l: [0.0; 5],
            w: [0.0; 5],
        };
        for j in (2 - reach)..=(2 + reach) {
            let i = k + j - 2;
            if i >= 1 && i + 1 < len {
                let gi = g(i);
                if gi > 0 {
                    p.l[j as usize] = ln.ln(gi);
                    p.w[j as usize] = (gi * gi) as f32;
                }
            }
        }
        Some(p)
    }

    /// The paper's ruler step: the gradient norm |l(i+1) − l(i−1)| (samples beyond the
    /// frame repeat the border pixel) at the two samples `start − 1` and `start` (the
    /// bounding box's edge and the pixel before it), the larger refined by the parabola.
    pub fn ruler_step(&self, start: usize) -> Option<f32> {
        let len = self.len as isize;
        let at = |i: isize| self.at(i.clamp(0, len - 1) as usize);
        let g = |i: isize| (at(i + 1) - at(i - 1)).abs();
        let s = start as isize;
        if s < 1 || s > len - 1 {
            return None;
        }
        let j = if g(s - 1) > g(s) { s - 1 } else { s };
        let d = peak_offset(g(j - 1), g(j), g(j + 1), PeakFit::Parabola)?;
        Some(j as f32 + d)
    }
}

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

/// Least-squares rectangle through the side points, ignoring points whose weight is 0.
/// Returns `None` when a side has fewer than `min_points`.
fn fit_once(p: &SidePoints, keep: &[Vec<bool>; 4], min_points: [usize; 4]) -> Option<RectFit> {
    let mut mean = [[0f64; 2]; 4];
    let mut n = [0usize; 4];
    for s in 0..4 {
        for (q, &k) in p.sides[s].iter().zip(&keep[s]) {
            if k {
                mean[s][0] += q[0] as f64;
                mean[s][1] += q[1] as f64;
                n[s] += 1;
            }
        }
        if n[s] < min_points[s] {
            return None;
        }
        mean[s][0] /= n[s] as f64;
        mean[s][1] /= n[s] as f64;
    }
    // Long sides: y − ȳ = b (x − x̄). Short sides, stored as (y, x): x − x̄ = −b (y − ȳ).
    let (mut num, mut den) = (0.0, 0.0);
    for s in 0..4 {
        let sign = if s < 2 { 1.0 } else { -1.0 };
        for (q, &k) in p.sides[s].iter().zip(&keep[s]) {
            if k {
                let du = q[0] as f64 - mean[s][0];
                let dv = q[1] as f64 - mean[s][1];
                num += sign * du * dv;
                den += du * du;
            }
        }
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
        inliers: [n[0] as u32, n[1] as u32, n[2] as u32, n[3] as u32],
        outliers: [0; 4],
    })
}

impl RectFit {
    fn residual(&self, side: usize, q: [f32; 2]) -> f64 {
        let (u, v) = (q[0] as f64, q[1] as f64);
        match side {
            TOP => v - self.top - self.slope * u,
            BOTTOM => v - self.bottom - self.slope * u,
            LEFT => v - self.left + self.slope * u,
            _ => v - self.right + self.slope * u,
        }
    }
}

/// Scratch for the robust fit.
#[derive(Debug, Clone, Default)]
pub struct FitScratch {
    keep: [Vec<bool>; 4],
    abs_res: Vec<f32>,
}

/// Robust rectangle fit: least squares, then points farther than
/// max(`min_tol`, 3.5 × the robust residual spread) from their line are dropped and the fit
/// repeated. Outliers are counted per side against the final fit.
pub fn fit_rect(p: &SidePoints, min_points: [usize; 4], min_tol: f64, scratch: &mut FitScratch) -> Option<RectFit> {
    for s in 0..4 {
        scratch.keep[s].clear();
        scratch.keep[s].resize(p.sides[s].len(), true);
    }
    let mut fit = fit_once(p, &scratch.keep, min_points)?;
    for _round in 0..2 {
        scratch.abs_res.clear();
        for s in 0..4 {
            for &q in &p.sides[s] {
                scratch.abs_res.push(fit.residual(s, q).abs() as f32);
            }
        }
        let mid = scratch.abs_res.len() / 2;
        let (_, med, _) = scratch.abs_res.select_nth_unstable_by(mid, f32::total_cmp);
        let tol = (3.5 * 1.4826 * *med as f64).max(min_tol);
        for s in 0..4 {
            for (i, &q) in p.sides[s].iter().enumerate() {
                scratch.keep[s][i] = fit.residual(s, q).abs() <= tol;
            }
        }
        fit = fit_once(p, &scratch.keep, min_points)?;
        let (mut ss, mut n) = (0.0, 0usize);
        for s in 0..4 {
            let mut out = 0;
            for &q in &p.sides[s] {
                let r = fit.residual(s, q);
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
    }
    Some(fit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_ln_is_accurate() {
        for &x in &[1e-3f32, 0.1, 0.5, 0.9, 1.0, 1.5, 2.0, 7.3, 250.0, 1e4] {
            assert!((fast_ln(x) - x.ln()).abs() < 2e-5, "{x}");
        }
    }

    #[test]
    fn peaks_of_symmetric_and_shifted_samples() {
        assert_eq!(peak_offset(1.0, 2.0, 1.0, PeakFit::Parabola), Some(0.0));
        // A Gaussian centred at +0.3 is recovered exactly by the Gaussian fit.
        let g = |x: f32| (-(x - 0.3) * (x - 0.3) / 2.0).exp();
        let d = peak_offset(g(-1.0), g(0.0), g(1.0), PeakFit::Gaussian).expect("peak");
        assert!((d - 0.3).abs() < 1e-4, "{d}");
        let d = peak_offset(g(-1.0), g(0.0), g(1.0), PeakFit::Parabola).expect("peak");
        assert!((d - 0.3).abs() > 0.01, "the parabola is biased: {d}");
        assert_eq!(peak_offset(3.0, 2.0, 1.0, PeakFit::Parabola), None);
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
