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

/// Otsu's threshold over a histogram of up to 256 bins (threshold and means in bins).
/// `None` for an empty histogram or a single occupied bin.
///
/// Only the occupied range of grey levels is scanned, and levels with no pixels are
/// skipped (they leave the class statistics, hence the criterion, unchanged).
pub fn otsu(hist: &[u32]) -> Option<OtsuSplit> {
    if hist.len() <= 64 {
        otsu_small(hist)
    } else {
        otsu_any(hist)
    }
}

/// [`otsu`] for any number of bins.
fn otsu_any(hist: &[u32]) -> Option<OtsuSplit> {
    let lo = hist.iter().position(|&c| c > 0)?;
    let hi = hist.len() - 1 - hist.iter().rev().position(|&c| c > 0)?;
    if lo == hi {
        return None;
    }
    let occupied = &hist[lo..=hi];
    let (mut n, mut sum, mut sum_sq) = (0u64, 0u64, 0u64);
    for (i, &c) in occupied.iter().enumerate() {
        let (c, t) = (c as u64, (lo + i) as u64);
        n += c;
        sum += t * c;
        sum_sq += t * t * c;
    }
    let (nf, sumf) = (n as f64, sum as f64);
    // Between-class variance × n²: (n·s₀ − S·w₀)² / (w₀·w₁).
    // Compared as fractions (d²·w₀'w₁' > d'²·w₀w₁) so the scan has no division; the class
    // sums run in integers, so the only chain from bin to bin is an integer add.
    let (mut best_t, mut best_num, mut best_den, mut best_w0, mut best_s0) = (lo, -1.0f64, 1.0f64, 0.0f64, 0.0f64);
    let (mut w0, mut s0) = (0u64, 0u64);
    for (i, &c) in occupied[..occupied.len() - 1].iter().enumerate() {
        w0 += c as u64;
        s0 += (lo + i) as u64 * c as u64;
        if c == 0 {
            continue;
        }
        let (w0f, s0f) = (w0 as i64 as f64, s0 as i64 as f64);
        let d = nf * s0f - sumf * w0f;
        let num = d * d;
        let den = w0f * (nf - w0f);
        if num * best_den > best_num * den {
            (best_t, best_num, best_den, best_w0, best_s0) = (lo + i, num, den, w0f, s0f);
        }
    }
    Some(split(best_t, best_num, best_den, best_w0, best_s0, n, sum, sum_sq))
}

/// [`otsu`] for up to 64 bins, with the same result. The occupied levels are compacted
/// first: empty levels leave (w0, s0), hence the criterion, unchanged, and the strict
/// comparison never takes such a repeat over the best, so only the occupied levels need a
/// look. (A tile's histogram is sparse: the bank and the cups fill two narrow peaks.)
fn otsu_small(hist: &[u32]) -> Option<OtsuSplit> {
    let mut level = [0u32; 64];
    let mut count = [0u32; 64];
    let (mut n, mut sum, mut sum_sq) = (0u64, 0u64, 0u64);
    let mut m = 0usize;
    let mut occupied = occupied_bins(hist);
    while occupied != 0 {
        let t = occupied.trailing_zeros() as usize;
        occupied &= occupied - 1;
        let c = hist[t];
        level[m] = t as u32;
        count[m] = c;
        m += 1;
        let (c, t) = (c as u64, t as u64);
        n += c;
        sum += t * c;
        sum_sq += t * t * c;
    }
    if m < 2 {
        return None;
    }
    let (nf, sumf) = (n as f64, sum as f64);
    // The criterion's numerator and denominator at a split (the class sums in integers, so
    // that the only chain from level to level is an integer add), and the first best in
    // two interleaved scans (even and odd splits), each with the strict comparison of
    // fractions, so that the two chains of compares overlap; then the better of the two,
    // the earlier on a tie: the first best of the whole scan.
    #[derive(Clone, Copy)]
    struct Best {
        i: usize,
        num: f64,
        den: f64,
        w0: f64,
        s0: f64,
    }
    let crit = |w0: u64, s0: u64| {
        // Through i64 (the sums are far below 2⁶³): one conversion instruction, the same value.
        let (w, s) = (w0 as i64 as f64, s0 as i64 as f64);
        let d = nf * s - sumf * w;
        (d * d, w * (nf - w), w, s)
    };
    let take = |b: &mut Best, i: usize, (num, den, w0, s0): (f64, f64, f64, f64)| {
        if num * b.den > b.num * den {
            *b = Best { i, num, den, w0, s0 };
        }
    };
    let none = Best {
        i: usize::MAX,
        num: -1.0,
        den: 1.0,
        w0: 0.0,
        s0: 0.0,
    };
    let (mut even, mut odd) = (none, none);
    let splits = m - 1;
    let (mut w0, mut s0) = (0u64, 0u64);
    let mut i = 0;
    while i + 1 < splits {
        w0 += count[i] as u64;
        s0 += level[i] as u64 * count[i] as u64;
        take(&mut even, i, crit(w0, s0));
        w0 += count[i + 1] as u64;
        s0 += level[i + 1] as u64 * count[i + 1] as u64;
        take(&mut odd, i + 1, crit(w0, s0));
        i += 2;
    }
    if i < splits {
        w0 += count[i] as u64;
        s0 += level[i] as u64 * count[i] as u64;
        take(&mut even, i, crit(w0, s0));
    }
    let best = if odd.i == usize::MAX || even.num * odd.den > odd.num * even.den {
        even
    } else if odd.num * even.den > even.num * odd.den {
        odd
    } else if even.i < odd.i {
        even
    } else {
        odd
    };
    Some(split(
        level[best.i] as usize,
        best.num,
        best.den,
        best.w0,
        best.s0,
        n,
        sum,
        sum_sq,
    ))
}

/// Bit i set where bin i (< 64) of `hist` is not empty.
fn occupied_bins(hist: &[u32]) -> u64 {
    let hist = &hist[..hist.len().min(64)];
    #[cfg(target_arch = "x86_64")]
    if hist.len() == 64 {
        // SAFETY: SSE2 is part of the x86_64 baseline; 64 counts.
        return unsafe { occupied_bins_sse2(hist.try_into().expect("64 bins")) };
    }
    hist.iter()
        .enumerate()
        .fold(0u64, |b, (i, &c)| b | ((c != 0) as u64) << i)
}

/// [`occupied_bins`] four bins per compare.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
fn occupied_bins_sse2(hist: &[u32; 64]) -> u64 {
    use std::arch::x86_64::*;
    let mut empty = 0u64;
    for (g, four) in hist.chunks_exact(4).enumerate() {
        // SAFETY: four u32 from a chunk of four.
        let v = unsafe { _mm_loadu_si128(four.as_ptr() as *const __m128i) };
        let zero = _mm_movemask_ps(_mm_castsi128_ps(_mm_cmpeq_epi32(v, _mm_setzero_si128()))) as u64;
        empty |= zero << (4 * g);
    }
    !empty
}

/// The split at the best level, from the totals and that level's class sums.
#[allow(clippy::too_many_arguments)]
fn split(
    best_t: usize,
    best_num: f64,
    best_den: f64,
    best_w0: f64,
    best_s0: f64,
    n: u64,
    sum: u64,
    sum_sq: u64,
) -> OtsuSplit {
    let (nf, sumf) = (n as f64, sum as f64);
    let mean = sumf / nf;
    let var_total = sum_sq as f64 / nf - mean * mean;
    let best_v = best_num / best_den;
    let (best_w0, best_s0) = (best_w0 as u64, best_s0 as u64);
    let w1 = n - best_w0;
    OtsuSplit {
        threshold: best_t as u8,
        mean_low: best_s0 as f64 / best_w0 as f64,
        mean_high: (sum - best_s0) as f64 / w1 as f64,
        fraction_high: w1 as f64 / nf,
        separability: (best_v / (nf * nf)) / var_total,
    }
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
    fn small_histograms_match_the_general_scan() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for _ in 0..20_000 {
            let len = 1 + (next() % 64) as usize;
            let sparsity = next() % 4;
            let scale = [3u64, 50, 1000, 1 << 31][(next() % 4) as usize];
            let h: Vec<u32> = (0..len)
                .map(|_| {
                    if next() % 4 < sparsity {
                        0
                    } else {
                        (next() % scale) as u32
                    }
                })
                .collect();
            assert_eq!(otsu_small(&h), otsu_any(&h), "{h:?}");
        }
    }

    #[test]
    fn flat_or_empty_has_no_split() {
        let mut h = [0; 256];
        assert!(otsu(&h).is_none());
        histogram(&[7u8; 100], &mut h);
        assert!(otsu(&h).is_none());
    }
}
