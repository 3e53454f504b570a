//! Difference of Gaussians: the band-pass that separates cups from their surroundings in
//! full frames (the paper's homing step, its reference [10]).
//!
//! D = G(σ_fine) ∗ I − G(σ_coarse) ∗ I. The fine Gaussian takes the sensor noise down; the
//! coarse one, about half a cup's height, is the local background, so shading and the
//! bank's level drop out: D is positive on a bright cup (its zero crossing on the cup's
//! blurred edge, the Marr–Hildreth property of a straight edge), strongly negative in the
//! gaps between cups, and only noise on bare bank. Thresholding D a little above zero
//! gives one blob per cup, also where whole tiles of the frame hold no cup (where the
//! on-line step's Otsu per tile has no two populations to split).
//!
//! Separable kernels (radius 3σ, replicated frame edges) in f32: a horizontal pass of both
//! Gaussians from the bytes, then a vertical pass that forms D row by row and packs its
//! threshold straight into bits (D itself is never stored).

use crate::binary::BitImage;

/// A DoG thresholder for frames up to a given size; owns its buffers.
///
/// The coarse Gaussian is taken at half resolution: the frame averaged over 2 × 2 blocks,
/// blurred there, and interpolated back (bilinear, rows first). Block averaging and the
/// interpolation are low-passes too (variances 1/4 px² and 3/4 px² at full
/// resolution), so the half-resolution σ is reduced to keep the total variance σ²_coarse.
/// On a frame of bright boxes (contrast 135 levels) with σ_coarse 5.5 px, D differs from
/// the direct Gaussians' by at most about a grey level where it crosses the threshold (see
/// the tests).
#[derive(Debug, Clone)]
pub struct Dog {
    fine: Vec<f32>,
    coarse: Vec<f32>,
    /// The fine horizontal pass, row-major, stride = width.
    h_fine: Vec<f32>,
    /// The 2 × 2 block means, then their horizontal pass (stride = half width).
    half: Vec<f32>,
    half_h: Vec<f32>,
    /// The coarse blur at half resolution, interpolated across to full width (one row
    /// per half-resolution row).
    wide: Vec<f32>,
    /// One row of D.
    row: Vec<f32>,
    sigma_coarse: f64,
}

/// Half of a normalised Gaussian kernel, taps 0 ..= ⌈3σ⌉.
pub(crate) fn half_kernel(sigma: f64) -> Vec<f32> {
    let r = (3.0 * sigma).ceil().max(1.0) as usize;
    let w: Vec<f64> = (0..=r).map(|i| (-0.5 * (i as f64 / sigma).powi(2)).exp()).collect();
    let sum = w[0] + 2.0 * w[1..].iter().sum::<f64>();
    w.iter().map(|&v| (v / sum) as f32).collect()
}

impl Dog {
    pub fn new(sigma_fine: f64, sigma_coarse: f64, max_width: usize, max_height: usize) -> Self {
        let sigma_coarse = sigma_coarse.max(sigma_fine + 0.3).max(2.0);
        // Variances added at full resolution by the 2 × 2 mean (1/4) and by the bilinear
        // interpolation from a grid of 2 px at the fixed phases ¼ and ¾ (¼·¾·2² = ¾ px²).
        let half_sigma = ((sigma_coarse * sigma_coarse - 0.25 - 0.75).max(0.25)).sqrt() / 2.0;
        let (hw, hh) = (max_width.div_ceil(2), max_height.div_ceil(2));
        Self {
            fine: half_kernel(sigma_fine.max(0.3)),
            coarse: half_kernel(half_sigma),
            h_fine: vec![0.0; max_width * max_height],
            half: vec![0.0; hw * hh],
            half_h: vec![0.0; hw * hh],
            wide: vec![0.0; max_width * hh],
            row: vec![0.0; max_width],
            sigma_coarse,
        }
    }

    /// Bit = (sign·D > t) for every pixel, into `out` (reshaped to the frame).
    pub fn threshold(&mut self, pixels: &[u8], width: usize, height: usize, sign: f32, t: f32, out: &mut BitImage) {
        assert!(pixels.len() >= width * height && width > 0 && height > 0);
        let (hw, hh) = (width.div_ceil(2), height.div_ceil(2));
        grow(&mut self.h_fine, width * height);
        grow(&mut self.half, hw * hh);
        grow(&mut self.half_h, hw * hh);
        grow(&mut self.wide, width * hh);
        grow(&mut self.row, width);
        for y in 0..height {
            let src = &pixels[y * width..(y + 1) * width];
            horizontal(src, &self.fine, &mut self.h_fine[y * width..(y + 1) * width]);
        }
        // 2 × 2 block means (a last odd row or column repeats itself).
        for j in 0..hh {
            let (r0, r1) = (2 * j, (2 * j + 1).min(height - 1));
            let (a, b) = (
                &pixels[r0 * width..(r0 + 1) * width],
                &pixels[r1 * width..(r1 + 1) * width],
            );
            let dst = &mut self.half[j * hw..(j + 1) * hw];
            for (i, d) in dst.iter_mut().enumerate() {
                let (c0, c1) = (2 * i, (2 * i + 1).min(width - 1));
                *d = 0.25 * (a[c0] as f32 + a[c1] as f32 + b[c0] as f32 + b[c1] as f32);
            }
        }
        for j in 0..hh {
            horizontal_f32(
                &self.half[j * hw..(j + 1) * hw],
                &self.coarse,
                &mut self.half_h[j * hw..(j + 1) * hw],
            );
        }
        let row = &mut self.row[..width];
        for j in 0..hh {
            // The vertical coarse pass of half-resolution row j, then across to full width.
            let half_row = &mut row[..hw];
            half_row.fill(0.0);
            accumulate_column(&self.half_h, hw, hh, j, &self.coarse, 1.0, half_row);
            let dst = &mut self.wide[j * width..(j + 1) * width];
            for (i, pair) in dst.chunks_mut(2).enumerate() {
                let (a, b) = upsample_pair(
                    half_row[i.saturating_sub(1)],
                    half_row[i],
                    half_row[(i + 1).min(hw - 1)],
                );
                pair[0] = a;
                if let Some(p) = pair.get_mut(1) {
                    *p = b;
                }
            }
        }
        out.reshape(width, height);
        let wpr = out.words_per_row;
        for y in 0..height {
            row.fill(0.0);
            accumulate_column(&self.h_fine, width, height, y, &self.fine, 1.0, row);
            // Rows j − 1, j (y = 2j) or j, j + 1 (y = 2j + 1), weights ¼ and ¾.
            let j = y / 2;
            let (j_far, w_far) = if y % 2 == 0 {
                (j.saturating_sub(1), 0.25f32)
            } else {
                ((j + 1).min(hh - 1), 0.25)
            };
            let (near, far) = (
                &self.wide[j * width..(j + 1) * width],
                &self.wide[j_far * width..(j_far + 1) * width],
            );
            for ((d, &a), &b) in row.iter_mut().zip(near).zip(far) {
                // sign·D − t, whose sign bit is the background.
                *d = sign * (*d - ((1.0 - w_far) * a + w_far * b)) - t;
            }
            let dst = &mut out.bits[y * wpr..(y + 1) * wpr];
            for (w, chunk) in row.chunks(64).enumerate() {
                dst[w] = pack_positive(chunk);
            }
        }
    }

    /// D at one pixel with the direct 2-D Gaussians (for tests and diagnostics; slow).
    pub fn direct_value_at(&self, pixels: &[u8], width: usize, height: usize, x: usize, y: usize) -> f32 {
        let at = |k: &[f32]| -> f32 {
            let r = k.len() as isize - 1;
            let mut s = 0.0;
            for j in -r..=r {
                for i in -r..=r {
                    let xx = (x as isize + i).clamp(0, width as isize - 1) as usize;
                    let yy = (y as isize + j).clamp(0, height as isize - 1) as usize;
                    s += k[i.unsigned_abs()] * k[j.unsigned_abs()] * pixels[yy * width + xx] as f32;
                }
            }
            s
        };
        at(&self.fine) - at(&half_kernel(self.sigma_coarse))
    }
}

/// Bit i = (v[i] > 0) for up to 64 values.
#[inline]
fn pack_positive(v: &[f32]) -> u64 {
    let mut word = 0u64;
    for (i, &d) in v.iter().enumerate() {
        word |= ((d > 0.0) as u64) << i;
    }
    word
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// [`horizontal`] for a row of floats.
pub(crate) fn horizontal_f32(src: &[f32], half: &[f32], dst: &mut [f32]) {
    let w = src.len();
    let r = half.len() - 1;
    let at = |i: isize| src[i.clamp(0, w as isize - 1) as usize];
    let edge = |x: usize| {
        let mut s = half[0] * at(x as isize);
        for (j, &k) in half.iter().enumerate().skip(1) {
            s += k * (at(x as isize - j as isize) + at(x as isize + j as isize));
        }
        s
    };
    if w <= 2 * r {
        for (x, d) in dst.iter_mut().enumerate().take(w) {
            *d = edge(x);
        }
        return;
    }
    for x in (0..r).chain(w - r..w) {
        dst[x] = edge(x);
    }
    let m = w - 2 * r;
    let inner = &mut dst[r..w - r];
    for (d, &p) in inner.iter_mut().zip(&src[r..r + m]) {
        *d = half[0] * p;
    }
    for (j, &k) in half.iter().enumerate().skip(1) {
        let (lo, hi) = (&src[r - j..r - j + m], &src[r + j..r + j + m]);
        for ((d, &a), &b) in inner.iter_mut().zip(lo).zip(hi) {
            *d += k * (a + b);
        }
    }
}

/// Bilinear interpolation from a grid of 2 px to full resolution: full-resolution index 2i
/// sits at half-resolution i − 1/4, index 2i + 1 at i + 1/4 (clamped at the ends).
fn upsample_pair(lo: f32, mid: f32, hi: f32) -> (f32, f32) {
    (0.25 * lo + 0.75 * mid, 0.75 * mid + 0.25 * hi)
}

/// One row convolved with a symmetric kernel given by its half, edges replicated.
pub(crate) fn horizontal(src: &[u8], half: &[f32], dst: &mut [f32]) {
    let w = src.len();
    let r = half.len() - 1;
    let px = |i: isize| src[i.clamp(0, w as isize - 1) as usize] as f32;
    if w <= 2 * r {
        for (x, d) in dst.iter_mut().enumerate() {
            let mut s = half[0] * px(x as isize);
            for (j, &k) in half.iter().enumerate().skip(1) {
                s += k * (px(x as isize - j as isize) + px(x as isize + j as isize));
            }
            *d = s;
        }
        return;
    }
    for x in (0..r).chain(w - r..w) {
        let mut s = half[0] * px(x as isize);
        for (j, &k) in half.iter().enumerate().skip(1) {
            s += k * (px(x as isize - j as isize) + px(x as isize + j as isize));
        }
        dst[x] = s;
    }
    // The interior: every tap in range, tap-major so that each pass is one vector loop.
    let inner = &mut dst[r..w - r];
    let m = inner.len();
    for (d, &p) in inner.iter_mut().zip(&src[r..r + m]) {
        *d = half[0] * p as f32;
    }
    for (j, &k) in half.iter().enumerate().skip(1) {
        let (lo, hi) = (&src[r - j..r - j + m], &src[r + j..r + j + m]);
        for ((d, &a), &b) in inner.iter_mut().zip(lo).zip(hi) {
            *d += k * (a as f32 + b as f32);
        }
    }
}

/// row += scale · (column convolution of `img` at row y), rows replicated at the edges.
pub(crate) fn accumulate_column(
    img: &[f32],
    width: usize,
    height: usize,
    y: usize,
    half: &[f32],
    scale: f32,
    row: &mut [f32],
) {
    let at = |j: isize| -> &[f32] {
        let yy = (y as isize + j).clamp(0, height as isize - 1) as usize;
        &img[yy * width..(yy + 1) * width]
    };
    let k0 = scale * half[0];
    for (d, &a) in row.iter_mut().zip(at(0)) {
        *d += k0 * a;
    }
    for (j, &k) in half.iter().enumerate().skip(1) {
        let k = scale * k;
        let (lo, hi) = (at(-(j as isize)), at(j as isize));
        for ((d, &a), &b) in row.iter_mut().zip(lo).zip(hi) {
            *d += k * (a + b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_is_normalised() {
        for s in [0.5, 1.0, 5.5] {
            let k = half_kernel(s);
            let sum = k[0] + 2.0 * k[1..].iter().sum::<f32>();
            assert!((sum - 1.0).abs() < 1e-5, "σ {s}: {sum}");
        }
    }

    #[test]
    fn flat_frame_has_no_foreground_and_a_box_is_found() {
        let (w, h) = (90, 40);
        let mut px = vec![60u8; w * h];
        let mut dog = Dog::new(1.0, 5.5, w, h);
        let mut bits = BitImage::with_capacity(w, h);
        dog.threshold(&px, w, h, 1.0, 2.0, &mut bits);
        assert_eq!(bits.count_ones(), 0, "a flat frame has D = 0");
        // A bright 36 × 11 box: foreground inside, background a pixel outside it.
        for y in 15..26 {
            for x in 27..63 {
                px[y * w + x] = 200;
            }
        }
        dog.threshold(&px, w, h, 1.0, 2.0, &mut bits);
        assert!(bits.get(45, 20) && bits.get(28, 16) && bits.get(62, 25));
        assert!(!bits.get(25, 20) && !bits.get(45, 13) && !bits.get(45, 27));
        // Against the direct 2-D sum.
        let d = dog.direct_value_at(&px, w, h, 45, 20);
        assert!(d > 2.0, "inside: {d}");
        // Dark polarity sees the same box as background.
        dog.threshold(&px, w, h, -1.0, 2.0, &mut bits);
        assert!(!bits.get(45, 20));
    }

    #[test]
    fn fast_passes_match_the_direct_gaussians() {
        // A rendered-like frame: bright boxes on a pitch with noise, and bare bank.
        let (w, h) = (131, 61);
        let mut state = 12345u32;
        let px: Vec<u8> = (0..w * h)
            .map(|i| {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let (x, y) = (i % w, i / w);
                let cup = x < 100 && (x % 44) >= 4 && (x % 44) < 40 && (y % 15) >= 2 && (y % 15) < 13;
                (if cup { 190 } else { 55 }) + (state >> 29) as u8
            })
            .collect();
        let mut dog = Dog::new(1.0, 5.5, w, h);
        let mut bits = BitImage::with_capacity(w, h);
        let mut worst = 0f32;
        for t in [-20.0f32, 0.0, 7.0] {
            dog.threshold(&px, w, h, 1.0, t, &mut bits);
            for y in (0..h).step_by(3) {
                for x in (0..w).step_by(5) {
                    let d = dog.direct_value_at(&px, w, h, x, y);
                    // Where the fast D is on the other side of t, it is within a few
                    // levels of it (contrast 135 here).
                    if bits.get(x, y) != (d > t) {
                        worst = worst.max((d - t).abs());
                    }
                }
            }
        }
        assert!(
            worst < 2.0,
            "fast and direct D differ by up to {worst} levels at the threshold"
        );
    }
}
