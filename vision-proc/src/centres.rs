//! The paper's centre methods: the ruler (eq. 3–7) and boundary following with a
//! grey-value centre of gravity (its reference [14]). The bounding box needs no code of its
//! own ([`crate::components::Blob::box_centre`]); edgefit is in [`crate::edgefit`].

use crate::binary::BitImage;
use crate::components::{trace_boundary, Blob};
use crate::defects::sample_median;
use crate::frame::FrameRef;
use crate::types::{DetectorConfig, Rejection};

/// Longest boundary traced for `cog`.
pub(crate) const MAX_TRACE: usize = 1024;

/// The paper's ruler (eq. 3–7): at hx₁ = box.x + 0.2·w and hx₂ = box.x + 0.8·w, the
/// sub-pixel top and bottom edges (parabola through the gradient norm, averaged over the
/// columns hx − 1, hx, hx + 1); likewise, on the rows hy₁ = box.y + 0.2·h and
/// hy₂ = box.y + 0.8·h, the left and right edges (the paper's Fig. 4: "on horizontal lines
/// the points are shown where the optimal vertical edges are searched"). The lines through
/// opposite points cross at the centre: the top/bottom pair gives y, the left/right pair x.
pub(crate) fn ruler_centre(f: &FrameRef, b: &Blob) -> Option<([f64; 2], f64)> {
    // box.x is the box's left edge, half a pixel left of its first pixel centre.
    let (bx, w) = (b.x0 as f64 - 0.5, b.width() as f64);
    let (by, h) = (b.y0 as f64 - 0.5, b.height() as f64);
    // Points (along, across) on the two edges seen from the lines at `at`: the profile of
    // a line, and the box's first and one-past-last pixel across it.
    let side_points = |at: [f64; 2], vertical: bool, lo: usize, hi: usize| {
        let n = if vertical { f.width } else { f.height };
        let mut pts = [[0f64; 2]; 4]; // near₁, near₂, far₁, far₂
        for (k, &t) in at.iter().enumerate() {
            let line = t.round() as isize;
            let (mut near, mut far) = (0.0, 0.0);
            for d in [-1isize, 0, 1] {
                let i = (line + d).clamp(0, n as isize - 1) as usize;
                let p = if vertical { f.column(i) } else { f.row(i) };
                near += p.ruler_step(lo)? as f64;
                far += p.ruler_step(hi)? as f64;
            }
            pts[k] = [t, near / 3.0];
            pts[2 + k] = [t, far / 3.0];
        }
        Some(pts)
    };
    let v = side_points([bx + 0.2 * w, bx + 0.8 * w], true, b.y0 as usize, b.y1 as usize + 1)?;
    let u = side_points([by + 0.2 * h, by + 0.8 * h], false, b.x0 as usize, b.x1 as usize + 1)?;
    // Lines top₁–bottom₂ and top₂–bottom₁ in (x, y); left₁–right₂ and left₂–right₁ in (y, x).
    let cy = intersect(v[0], v[3], v[1], v[2])?;
    let cx = intersect(u[0], u[3], u[1], u[2])?;
    Some(([cx[1], cy[1]], 0.0))
}

pub(crate) fn intersect(p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]) -> Option<[f64; 2]> {
    let d1 = [p2[0] - p1[0], p2[1] - p1[1]];
    let d2 = [q2[0] - q1[0], q2[1] - q1[1]];
    let den = d1[0] * d2[1] - d1[1] * d2[0];
    if den.abs() < 1e-9 {
        return None;
    }
    let t = ((q1[0] - p1[0]) * d2[1] - (q1[1] - p1[1]) * d2[0]) / den;
    Some([p1[0] + t * d1[0], p1[1] + t * d1[1]])
}

/// Boundary following and centre of gravity: the outer boundary is traced (and must be
/// that of a compact rectangle), then the grey-value centre of gravity of the cup above the
/// bank level is taken over the boundary's box grown by the blur reach.
pub(crate) fn cog_centre(
    f: &FrameRef,
    bits: &BitImage,
    b: &Blob,
    sign: f32,
    contrast: f64,
    cfg: &DetectorConfig,
    trace: &mut Vec<(u16, u16)>,
) -> Result<([f64; 2], f64), Rejection> {
    trace.clear();
    let start = (b.first_x as usize, b.y0 as usize);
    if !trace_boundary(bits, start, trace, MAX_TRACE) {
        return Err(Rejection::Shape);
    }
    // A rectangle's 8-connected boundary has 2(w + h) − 4 pixels; a bite or a hole-free
    // ragged outline has more.
    let nominal = 2.0 * (cfg.cup_w_px + cfg.cup_h_px) - 4.0;
    if trace.len() as f64 > 1.15 * nominal + 4.0 {
        return Err(Rejection::Shape);
    }
    let (mut x0, mut y0, mut x1, mut y1) = (u16::MAX, u16::MAX, 0u16, 0u16);
    for &(x, y) in trace.iter() {
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x);
        y1 = y1.max(y);
    }
    let m = 2usize;
    let (xa, ya) = ((x0 as usize).saturating_sub(m), (y0 as usize).saturating_sub(m));
    let (xb, yb) = ((x1 as usize + m).min(f.width - 1), (y1 as usize + m).min(f.height - 1));
    // Bank level: the mean of the window's outer ring, which lies on the bank around the
    // cup; falls back to the cup level minus the contrast when the ring is cut by the frame.
    let (mut ring, mut nr) = (0.0, 0usize);
    for y in ya..=yb {
        for x in xa..=xb {
            if y == ya || y == yb || x == xa || x == xb {
                ring += f.px[y * f.width + x] as f64;
                nr += 1;
            }
        }
    }
    let cut = xa + m > x0 as usize || ya + m > y0 as usize || xb < x1 as usize + m || yb < y1 as usize + m;
    let bank = if cut || nr == 0 {
        sample_median(f, b) as f64 - sign as f64 * contrast
    } else {
        ring / nr as f64
    };
    let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for y in ya..=yb {
        let row = &f.px[y * f.width..(y + 1) * f.width];
        for (x, &p) in row.iter().enumerate().take(xb + 1).skip(xa) {
            let w = (sign as f64 * (p as f64 - bank)).max(0.0);
            sw += w;
            sx += w * x as f64;
            sy += w * y as f64;
        }
    }
    if sw <= 0.0 {
        return Err(Rejection::Shape);
    }
    Ok(([sx / sw, sy / sw], 0.0))
}
