//! Grey-level histogram and Otsu's threshold.
//!
//! Otsu, "A threshold selection method from gray-level histograms", IEEE SMC 9 (1979): the
//! threshold that maximises the between-class variance ω₀ω₁(μ₀ − μ₁)², computed from the
//! histogram alone (the paper's §III.B).

/// Histogram of 8-bit pixels. Four interleaved sub-histograms break the store-to-load
/// dependency on runs of equal pixels (flat banks), which otherwise serialise the loop.
pub fn histogram(pixels: &[u8], hist: &mut [u32; 256]) {
    let mut h = [[0u32; 256]; 4];
    let mut chunks = pixels.chunks_exact(4);
    for c in &mut chunks {
        h[0][c[0] as usize] += 1;
        h[1][c[1] as usize] += 1;
        h[2][c[2] as usize] += 1;
        h[3][c[3] as usize] += 1;
    }
    for &p in chunks.remainder() {
        h[0][p as usize] += 1;
    }
    for (i, out) in hist.iter_mut().enumerate() {
        *out = h[0][i] + h[1][i] + h[2][i] + h[3][i];
    }
}

/// Otsu's split of a histogram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OtsuSplit {
    /// Pixels `> threshold` form the upper class.
    pub threshold: u8,
    /// Mean grey level of the lower and the upper class.
    pub mean_low: f64,
    pub mean_high: f64,
    /// Fraction of pixels in the upper class.
    pub fraction_high: f64,
    /// Between-class variance over total variance, in [0, 1]: near 0 for a frame without
    /// two populations (blank, saturated, pure noise).
    pub separability: f64,
}

/// Otsu's threshold. `None` for an empty histogram or a single grey level.
pub fn otsu(hist: &[u32; 256]) -> Option<OtsuSplit> {
    let total: u64 = hist.iter().map(|&c| c as u64).sum();
    if total == 0 {
        return None;
    }
    let sum: f64 = hist.iter().enumerate().map(|(i, &c)| i as f64 * c as f64).sum();
    let sum_sq: f64 = hist.iter().enumerate().map(|(i, &c)| (i * i) as f64 * c as f64).sum();
    let n = total as f64;
    let mean = sum / n;
    let var_total = sum_sq / n - mean * mean;
    if var_total <= 1e-12 {
        return None;
    }
    let (mut best_t, mut best_v) = (0usize, -1.0f64);
    let (mut w0, mut s0) = (0.0f64, 0.0f64);
    for (t, &c) in hist.iter().enumerate().take(255) {
        w0 += c as f64;
        s0 += t as f64 * c as f64;
        let w1 = n - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let m0 = s0 / w0;
        let m1 = (sum - s0) / w1;
        let v = w0 * w1 * (m0 - m1) * (m0 - m1);
        if v > best_v {
            best_v = v;
            best_t = t;
        }
    }
    let (w0, s0) = hist[..=best_t]
        .iter()
        .enumerate()
        .fold((0.0, 0.0), |(w, s), (i, &c)| (w + c as f64, s + i as f64 * c as f64));
    let w1 = n - w0;
    Some(OtsuSplit {
        threshold: best_t as u8,
        mean_low: s0 / w0,
        mean_high: (sum - s0) / w1,
        fraction_high: w1 / n,
        separability: (best_v / (n * n)) / var_total,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_levels_split_between_them() {
        let mut px = vec![40u8; 600];
        px.extend(std::iter::repeat_n(200u8, 400));
        let mut h = [0; 256];
        histogram(&px, &mut h);
        assert_eq!(h[40], 600);
        assert_eq!(h[200], 400);
        let s = otsu(&h).expect("split");
        assert!((40..200).contains(&s.threshold));
        assert_eq!(s.mean_low, 40.0);
        assert_eq!(s.mean_high, 200.0);
        assert!((s.fraction_high - 0.4).abs() < 1e-12);
        assert!(s.separability > 0.999);
    }

    #[test]
    fn flat_or_empty_has_no_split() {
        let mut h = [0; 256];
        assert!(otsu(&h).is_none());
        histogram(&[7u8; 100], &mut h);
        assert!(otsu(&h).is_none());
    }
}
