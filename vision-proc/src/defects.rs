//! Defects inside a cup: dips, ridges and dark patches, judged against the frame's noise.

use crate::components::Blob;
use crate::frame::FrameRef;

/// Median grey level of the cup's interior from a 4 × 4 grid of samples at least 3 px
/// inside the box (robust to a particle covering fewer than half of them).
pub(crate) fn sample_median(f: &FrameRef, b: &Blob) -> u8 {
    let (ya, yb) = (
        b.y0 as usize + 3,
        (b.y1 as usize).saturating_sub(3).max(b.y0 as usize + 3),
    );
    let (xa, xb) = (
        b.x0 as usize + 3,
        (b.x1 as usize).saturating_sub(3).max(b.x0 as usize + 3),
    );
    let (ya, yb) = (ya.min(f.height - 1), yb.min(f.height - 1));
    let (xa, xb) = (xa.min(f.width - 1), xb.min(f.width - 1));
    let mut v = [0u8; 16];
    for (i, s) in v.iter_mut().enumerate() {
        let y = ya + (yb - ya) * (i / 4) / 3;
        let x = xa + (xb - xa) * (i % 4) / 3;
        *s = f.px[y * f.width + x];
    }
    *v.select_nth_unstable(8).1
}

/// Robust noise scale of the frame, grey levels: the median absolute second difference
/// 2·l(x) − l(x−2) − l(x+2) along the middle row of each candidate cup, over 0.6745·√6.
/// Smooth reflectance changes contribute little to it; noise does.
pub(crate) fn noise_scale(f: &FrameRef, blobs: &[Blob]) -> f64 {
    let mut hist = [0u16; 256];
    let mut n = 0usize;
    for b in blobs {
        let y = (b.y0 as usize + b.y1 as usize) / 2;
        let row = &f.px[y * f.width..(y + 1) * f.width];
        let (xa, xb) = (b.x0 as usize + 3, (b.x1 as usize).saturating_sub(3));
        for x in xa..=xb {
            let d = 2 * row[x] as i32 - row[x - 2] as i32 - row[x + 2] as i32;
            hist[d.unsigned_abs().min(255) as usize] += 1;
            n += 1;
        }
    }
    if n == 0 {
        return 0.0;
    }
    let half = n.div_ceil(2);
    let mut acc = 0usize;
    for (v, &c) in hist.iter().enumerate() {
        acc += c as usize;
        if acc >= half {
            return v as f64 / (0.6745 * 6f64.sqrt());
        }
    }
    255.0 / (0.6745 * 6f64.sqrt())
}

/// Dust or a scratch inside the cup: at least three interior pixels that are either a
/// local dip or peak (second difference over ±2 px, across or along the cup, beyond 20 %
/// of the contrast and five noise widths), or further than 35 % of the contrast plus three
/// noise widths from the interior's median toward the bank (a large dark patch).
pub(crate) fn interior_anomaly(f: &FrameRef, b: &Blob, sign: f32, contrast: f64, noise: f64) -> bool {
    // The ±2 px support 5 px inside both short sides needs at least 11 columns.
    if b.height() < 7 || b.width() < 11 {
        return false;
    }
    let med = sample_median(f, b) as i32;
    let patch = (0.35 * contrast + 3.0 * noise) as i32;
    let dip = (0.2 * contrast).max(5.0 * noise * 6f64.sqrt()) as i32;
    let s = sign as i32;
    // Second differences over ±2 px keep their support 3 px inside the edges, where the
    // blurred edge no longer curves the profile (vertical ones only on the middle rows);
    // the ends of each row, 3 to 5 px from the short sides, use ±1 px.
    let (ya, yb) = (b.y0 as usize + 1, b.y1 as usize - 1);
    let (xa, xb) = (b.x0 as usize + 5, b.x1 as usize - 5);
    let mid = (b.y0 as usize + b.y1 as usize) / 2;
    let w = f.width;
    let n = xb + 1 - xa;
    let mut bad = 0u32;
    for y in ya..=yb {
        let row = |yy: usize| &f.px[yy * w + xa - 2..yy * w + xb + 3];
        let r = row(y);
        let vertical = y + 1 >= mid && y <= mid + 1 && y >= b.y0 as usize + 5 && y + 5 <= b.y1 as usize;
        let (up, down) = if vertical { (row(y - 2), row(y + 2)) } else { (r, r) };
        // The rows next to the long sides are dimmed by their blur: no level test there.
        let patch_here = if y > ya && y < yb { patch } else { i32::MAX };
        // Branch-free over equal-length slices, in i16, so that it vectorises.
        let (dip16, patch16) = (dip.min(i16::MAX as i32) as i16, patch_here.min(i16::MAX as i32) as i16);
        let (s16, med16) = (s as i16, med as i16);
        let row_bad: u16 = r[..n]
            .iter()
            .zip(&r[2..n + 2])
            .zip(&r[4..n + 4])
            .zip(&up[2..n + 2])
            .zip(&down[2..n + 2])
            .map(|((((&a, &p), &e), &u), &dn)| {
                let p = p as i16;
                let dh = 2 * p - a as i16 - e as i16;
                let dv = 2 * p - u as i16 - dn as i16;
                ((dh.abs() > dip16) | (dv.abs() > dip16) | (s16 * (med16 - p) > patch16)) as u16
            })
            .sum();
        bad += row_bad as u32;
        if y == ya || y == yb {
            continue; // the ends of these rows are in the rounded corners
        }
        let full = &f.px[y * w..(y + 1) * w];
        for x in (b.x0 as usize + 3..xa).chain(xb + 1..=b.x1 as usize - 3) {
            let p = full[x] as i32;
            let d1 = 2 * p - full[x - 1] as i32 - full[x + 1] as i32;
            bad += ((d1.abs() > dip) | (s * (med - p) > patch_here)) as u32;
        }
    }
    bad >= 3
}
