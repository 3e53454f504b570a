//! Shading correction: the paper's background subtraction, and a flat field.
//!
//! - [`subtract_background`] (§III.A): the background is the frame smoothed by a 9 × 9
//!   Gaussian whose σ comes from the frame's standard deviation, and is subtracted (the
//!   frame's mean added back, so levels stay in range). A 9 px window is smaller than a
//!   cup (36 × 11 px), so this also flattens the cups' interiors: it removes shading and
//!   keeps edges, for thresholding and display. Our centre measurement never uses it (the
//!   edge fit works on raw grey values; its thresholds follow the shading per tile or by
//!   the DoG).
//! - [`FlatField`]: the gain per pixel from reference frames of bare bank (or of a
//!   uniform target) under the same light, divided out. This is the correction to use
//!   when a reference exists: it restores the radiance ratios the edge fit reads.

use crate::dog::{accumulate_column, half_kernel, horizontal};

/// Reusable buffers for the Gaussian passes.
#[derive(Debug, Clone, Default)]
pub struct ShadingScratch {
    h: Vec<f32>,
    row: Vec<f32>,
}

/// The mean and standard deviation of a frame's grey levels.
pub fn mean_std(pixels: &[u8]) -> (f64, f64) {
    if pixels.is_empty() {
        return (0.0, 0.0);
    }
    let mut hist = [0u32; 256];
    crate::otsu::histogram(pixels, &mut hist);
    let n = pixels.len() as f64;
    let mean = hist.iter().enumerate().map(|(v, &c)| v as f64 * c as f64).sum::<f64>() / n;
    let var = hist
        .iter()
        .enumerate()
        .map(|(v, &c)| (v as f64 - mean).powi(2) * c as f64)
        .sum::<f64>()
        / n;
    (mean, var.sqrt())
}

/// The σ of the paper's 9 × 9 background kernel for a frame: its standard deviation in
/// grey levels, read as pixels (the recipe of OpenCV's `GaussianBlur(src, Size(9, 9),
/// stddev)`), at least 0.5 px. A frame with cups has a standard deviation of tens of
/// levels, which makes the kernel nearly a 9 × 9 mean; a flat frame gets little smoothing.
pub fn background_sigma(pixels: &[u8]) -> f64 {
    mean_std(pixels).1.max(0.5)
}

/// A 9 × 9 Gaussian of width `sigma`: half of it, taps 0 ..= 4, normalised.
fn kernel9(sigma: f64) -> Vec<f32> {
    let w: Vec<f64> = (0..=4).map(|i| (-0.5 * (i as f64 / sigma).powi(2)).exp()).collect();
    let sum = w[0] + 2.0 * w[1..].iter().sum::<f64>();
    w.iter().map(|&v| (v / sum) as f32).collect()
}

/// `out` = the frame smoothed by the symmetric separable kernel `half` (edges replicated).
fn smooth(pixels: &[u8], width: usize, height: usize, half: &[f32], s: &mut ShadingScratch, out: &mut Vec<f32>) {
    let n = width * height;
    s.h.resize(n, 0.0);
    s.row.resize(width, 0.0);
    out.resize(n, 0.0);
    for y in 0..height {
        horizontal(
            &pixels[y * width..(y + 1) * width],
            half,
            &mut s.h[y * width..(y + 1) * width],
        );
    }
    for y in 0..height {
        let row = &mut out[y * width..(y + 1) * width];
        row.fill(0.0);
        accumulate_column(&s.h, width, height, y, half, 1.0, row);
    }
}

/// The paper's shading correction: `out` = frame − background + mean(background), with
/// the background the frame under a 9 × 9 Gaussian of σ = [`background_sigma`]. Returns
/// that σ.
pub fn subtract_background(
    pixels: &[u8],
    width: usize,
    height: usize,
    scratch: &mut ShadingScratch,
    background: &mut Vec<f32>,
    out: &mut [u8],
) -> f64 {
    assert!(pixels.len() >= width * height && out.len() >= width * height);
    let sigma = background_sigma(&pixels[..width * height]);
    smooth(pixels, width, height, &kernel9(sigma), scratch, background);
    let mean = background.iter().map(|&v| v as f64).sum::<f64>() / background.len().max(1) as f64;
    for ((o, &p), &b) in out.iter_mut().zip(pixels).zip(background.iter()) {
        *o = (p as f32 - b + mean as f32 + 0.5).clamp(0.0, 255.0) as u8;
    }
    sigma
}

/// A flat-field correction: per pixel, the gain that makes the reference uniform.
#[derive(Debug, Clone)]
pub struct FlatField {
    pub width: usize,
    pub height: usize,
    gain: Vec<f32>,
    dark: f32,
}

/// Why a flat field cannot be made.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FlatFieldError {
    #[error("no reference frame")]
    NoReference,
    #[error("reference frame {index} has {got} bytes, expected {width} × {height}")]
    Size {
        index: usize,
        got: usize,
        width: usize,
        height: usize,
    },
    #[error("the reference is too dark to divide by (mean {mean:.1} levels above the dark level)")]
    TooDark { mean: u32 },
}

/// σ of the smoothing applied to the averaged reference, px: shading varies over hundreds
/// of pixels, the reference's noise from pixel to pixel.
const FLAT_SMOOTHING_PX: f64 = 2.0;

impl FlatField {
    /// From reference frames of a uniform scene (bare bank, a blank target) under the same
    /// light: averaged, smoothed (σ 2 px, so that the reference's noise is not copied into
    /// every corrected frame), and inverted around its mean. `dark` is the sensor's level
    /// with no light (0 for a sensor without offset).
    pub fn from_references(
        references: &[&[u8]],
        width: usize,
        height: usize,
        dark: f32,
    ) -> Result<Self, FlatFieldError> {
        if references.is_empty() {
            return Err(FlatFieldError::NoReference);
        }
        let n = width * height;
        let mut sum = vec![0u32; n];
        for (index, r) in references.iter().enumerate() {
            if r.len() != n {
                return Err(FlatFieldError::Size {
                    index,
                    got: r.len(),
                    width,
                    height,
                });
            }
            for (s, &p) in sum.iter_mut().zip(r.iter()) {
                *s += p as u32;
            }
        }
        let k = references.len() as u32;
        let avg: Vec<u8> = sum.iter().map(|&s| ((s + k / 2) / k) as u8).collect();
        let mut scratch = ShadingScratch::default();
        let mut smooth_ref = Vec::new();
        smooth(
            &avg,
            width,
            height,
            &half_kernel(FLAT_SMOOTHING_PX),
            &mut scratch,
            &mut smooth_ref,
        );
        let mean = smooth_ref.iter().map(|&v| (v - dark) as f64).sum::<f64>() / n.max(1) as f64;
        if mean < 4.0 {
            return Err(FlatFieldError::TooDark {
                mean: mean.max(0.0) as u32,
            });
        }
        let gain = smooth_ref
            .iter()
            .map(|&v| (mean as f32 / (v - dark).max(1.0)).min(16.0))
            .collect();
        Ok(Self {
            width,
            height,
            gain,
            dark,
        })
    }

    /// `out` = (frame − dark)·gain + dark, rounded and clamped to 8 bits.
    pub fn apply(&self, pixels: &[u8], out: &mut [u8]) {
        let n = self.width * self.height;
        assert!(pixels.len() >= n && out.len() >= n, "frame of the flat field's size");
        for ((o, &p), &g) in out.iter_mut().zip(pixels).zip(&self.gain) {
            *o = ((p as f32 - self.dark) * g + self.dark + 0.5).clamp(0.0, 255.0) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame with a linear shading from 0.8 to 1.2 across and bright bars on it.
    fn shaded(width: usize, height: usize, bars: bool) -> Vec<u8> {
        (0..width * height)
            .map(|i| {
                let (x, y) = (i % width, i / width);
                let shade = 0.8 + 0.4 * x as f64 / (width - 1) as f64;
                let level = if bars && (x % 44) < 36 && (y % 15) < 11 {
                    180.0
                } else {
                    60.0
                };
                (level * shade).round() as u8
            })
            .collect()
    }

    #[test]
    fn flat_field_makes_the_reference_uniform_and_keeps_ratios() {
        let (w, h) = (176, 60);
        let flat = shaded(w, h, false);
        let ff = FlatField::from_references(&[&flat], w, h, 0.0).expect("flat field");
        let mut out = vec![0u8; w * h];
        ff.apply(&flat, &mut out);
        let (min, max) = out.iter().fold((255u8, 0u8), |(a, b), &p| (a.min(p), b.max(p)));
        assert!(max - min <= 2, "corrected reference spans {min}..{max}");
        // Bars and bank at both ends of the shading now read the same levels.
        let frame = shaded(w, h, true);
        ff.apply(&frame, &mut out);
        let at = |x: usize, y: usize| out[y * w + x] as i32;
        assert!(
            (at(10, 5) - at(10 + 44 * 3, 5)).abs() <= 2,
            "bars: {} vs {}",
            at(10, 5),
            at(142, 5)
        );
        assert!(
            (at(40, 13) - at(40 + 44 * 3, 13)).abs() <= 2,
            "bank: {} vs {}",
            at(40, 13),
            at(172, 13)
        );
        assert!(matches!(
            FlatField::from_references(&[], w, h, 0.0),
            Err(FlatFieldError::NoReference)
        ));
        assert!(matches!(
            FlatField::from_references(&[&flat[1..]], w, h, 0.0),
            Err(FlatFieldError::Size { index: 0, .. })
        ));
        assert!(matches!(
            FlatField::from_references(&[&vec![1u8; w * h]], w, h, 0.0),
            Err(FlatFieldError::TooDark { .. })
        ));
    }

    #[test]
    fn background_subtraction_takes_the_shading_out() {
        let (w, h) = (176, 60);
        let frame = shaded(w, h, true);
        let mut out = vec![0u8; w * h];
        let mut scratch = ShadingScratch::default();
        let mut bg = Vec::new();
        let sigma = subtract_background(&frame, w, h, &mut scratch, &mut bg, &mut out);
        assert!(
            sigma > 20.0,
            "a frame with cups has a large standard deviation: {sigma}"
        );
        // The bank between bars: 20 % shading either side before, much less after.
        let bank = |img: &[u8], x: usize| img[13 * w + x] as f64;
        let before = bank(&frame, 172) - bank(&frame, 40);
        let after = bank(&out, 172) - bank(&out, 40);
        assert!(
            before > 15.0 && after.abs() < 0.5 * before,
            "bank step {before} → {after}"
        );
        let (m, s) = mean_std(&[10, 20]);
        assert_eq!((m, s), (15.0, 5.0));
    }
}
