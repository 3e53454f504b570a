//! Focus: the Laplacian sharpness measure (the paper's §III.A, its reference [16]) and a
//! search over camera heights.
//!
//! Sharpness is the mean magnitude of the 4-neighbour Laplacian, |4·I(x, y) − I(x−1, y) −
//! I(x+1, y) − I(x, y−1) − I(x, y+1)|, over the frame's interior pixels, in grey levels:
//! the sum of the Laplacian per pixel, so that frames of any size compare. A sharper image
//! has steeper edges and so a larger Laplacian; defocus widens the PSF and lowers it.

/// The mean |Laplacian| of an 8-bit frame (row-major, stride = width), grey levels; 0 for
/// frames under 3 × 3.
pub fn sharpness(pixels: &[u8], width: usize, height: usize) -> f64 {
    if width < 3 || height < 3 || pixels.len() < width * height {
        return 0.0;
    }
    let mut total = 0u64;
    for y in 1..height - 1 {
        let up = &pixels[(y - 1) * width..y * width];
        let row = &pixels[y * width..(y + 1) * width];
        let down = &pixels[(y + 1) * width..(y + 2) * width];
        // A row's sum fits in u32 (|L| ≤ 1020 per pixel: 4 million pixels a row).
        let mut s = 0u32;
        for x in 1..width - 1 {
            let l = 4 * row[x] as i32 - row[x - 1] as i32 - row[x + 1] as i32 - up[x] as i32 - down[x] as i32;
            s += l.unsigned_abs();
        }
        total += s as u64;
    }
    total as f64 / ((width - 2) * (height - 2)) as f64
}

/// Whether a frame's sharpness is close enough to the reference of the sharpest plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocusCheck {
    /// Sharpness at best focus (from a focus search on this substrate and lighting).
    pub reference: f64,
    /// Largest accepted relative drop below the reference (0.1 = 10 %).
    pub tolerance: f64,
}

/// The decision of a [`FocusCheck`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FocusDecision {
    InFocus,
    /// The camera height should be adjusted: the sharpness is this fraction of the
    /// reference.
    Adjust {
        ratio: f64,
    },
}

impl FocusCheck {
    pub fn decide(&self, sharpness: f64) -> FocusDecision {
        let ratio = if self.reference > 0.0 {
            sharpness / self.reference
        } else {
            0.0
        };
        if ratio >= 1.0 - self.tolerance {
            FocusDecision::InFocus
        } else {
            FocusDecision::Adjust { ratio }
        }
    }
}

/// The answer of a focus search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocusPeak {
    /// Index and height of the sharpest frame of the sweep.
    pub index: usize,
    pub z_um: f64,
    /// Its sharpness.
    pub sharpness: f64,
    /// The peak's height from a parabola through the sharpest frame and its two
    /// neighbours (equal to `z_um` at the sweep's ends).
    pub z_refined_um: f64,
}

/// The sharpest of a sweep of (camera height, sharpness) pairs, in any order; `None` for
/// an empty sweep or one with non-finite values.
pub fn focus_peak(sweep: &[(f64, f64)]) -> Option<FocusPeak> {
    if sweep.is_empty() || sweep.iter().any(|&(z, s)| !z.is_finite() || !s.is_finite()) {
        return None;
    }
    let mut order: Vec<usize> = (0..sweep.len()).collect();
    order.sort_by(|&a, &b| sweep[a].0.total_cmp(&sweep[b].0));
    let best = (0..order.len()).max_by(|&a, &b| sweep[order[a]].1.total_cmp(&sweep[order[b]].1))?;
    let (z, s) = sweep[order[best]];
    let mut refined = z;
    if best > 0 && best + 1 < order.len() {
        let (z0, s0) = sweep[order[best - 1]];
        let (z2, s2) = sweep[order[best + 1]];
        // The vertex of the parabola through the three points (unequal spacing allowed).
        let d0 = (s - s0) / (z - z0);
        let d1 = (s2 - s) / (z2 - z);
        let curv = (d1 - d0) / (z2 - z0);
        if curv < 0.0 {
            // s0 + d0·(ζ − z0) + curv·(ζ − z0)(ζ − z) has its vertex at (z0 + z)/2 − d0/(2·curv).
            refined = (0.5 * (z0 + z) - d0 / (2.0 * curv)).clamp(z0, z2);
        }
    }
    Some(FocusPeak {
        index: order[best],
        z_um: z,
        sharpness: s,
        z_refined_um: refined,
    })
}

/// The focus search over a sweep of (camera height, frame) pairs, frames `width × height`:
/// each frame's [`sharpness`], then [`focus_peak`].
pub fn focus_search(sweep: &[(f64, &[u8])], width: usize, height: usize) -> Option<FocusPeak> {
    let values: Vec<(f64, f64)> = sweep.iter().map(|&(z, f)| (z, sharpness(f, width, height))).collect();
    focus_peak(&values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_frame_is_zero_and_an_edge_is_not() {
        let (w, h) = (20, 10);
        let flat = vec![77u8; w * h];
        assert_eq!(sharpness(&flat, w, h), 0.0);
        let step: Vec<u8> = (0..w * h).map(|i| if i % w < 10 { 50 } else { 200 }).collect();
        // Two columns next to the step have |L| = 150 each: 2·150·8 rows / (18·8).
        assert!((sharpness(&step, w, h) - 300.0 / 18.0).abs() < 1e-9);
        assert_eq!(sharpness(&step, 2, 100), 0.0);
    }

    #[test]
    fn peak_and_refinement() {
        // A parabola peaking at z = 3 sampled every 10.
        let sweep: Vec<(f64, f64)> = (-4..=4)
            .map(|k| {
                let z = 10.0 * k as f64;
                (z, 100.0 - (z - 3.0) * (z - 3.0) / 10.0)
            })
            .rev()
            .collect();
        let p = focus_peak(&sweep).expect("a peak");
        assert_eq!(p.z_um, 0.0);
        assert!((p.z_refined_um - 3.0).abs() < 1e-9, "{p:?}");
        assert_eq!(sweep[p.index].0, 0.0);
        assert!(focus_peak(&[]).is_none());
        assert!(focus_peak(&[(0.0, f64::NAN)]).is_none());
        // At the sweep's end there is no refinement.
        let p = focus_peak(&[(0.0, 5.0), (10.0, 4.0)]).expect("a peak");
        assert_eq!((p.z_um, p.z_refined_um), (0.0, 0.0));
    }

    #[test]
    fn check_decides() {
        let c = FocusCheck {
            reference: 20.0,
            tolerance: 0.1,
        };
        assert_eq!(c.decide(19.0), FocusDecision::InFocus);
        assert_eq!(c.decide(25.0), FocusDecision::InFocus);
        assert!(matches!(c.decide(15.0), FocusDecision::Adjust { ratio } if (ratio - 0.75).abs() < 1e-12));
    }
}
