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
/// columns hx − 1, hx, hx + 1); the centre is where the lines through opposite points cross.
pub(crate) fn ruler_centre(f: &FrameRef, b: &Blob) -> Option<([f64; 2], f64)> {
    // box.x is the box's left edge, half a pixel left of its first pixel centre.
    let (bx, w) = (b.x0 as f64 - 0.5, b.width() as f64);
    let hx = [bx + 0.2 * w, bx + 0.8 * w];
    let mut pts = [[0f64; 2]; 4]; // top₁, top₂, bottom₁, bottom₂
    for (k, &x) in hx.iter().enumerate() {
        let col = x.round() as isize;
        let (mut top, mut bottom) = (0.0, 0.0);
        for dx in [-1isize, 0, 1] {
            let column = f.column((col + dx).clamp(0, f.width as isize - 1) as usize);
            top += column.ruler_step(b.y0 as usize)? as f64;
            bottom += column.ruler_step(b.y1 as usize + 1)? as f64;
        }
        pts[k] = [x, top / 3.0];
        pts[2 + k] = [x, bottom / 3.0];
    }
    // Lines top₁–bottom₂ and top₂–bottom₁.
    let c = intersect(pts[0], pts[3], pts[1], pts[2])?;
    Some((c, 0.0))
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
