//! Ours: sub-pixel edge points along all four sides of a cup, a robust rectangle fit, the
//! centre where the mid-lines cross (see ARCHITECTURE.md, "edgefit").

use crate::components::Blob;
use crate::edges::{long_side_peaks, LnTable, PeakSample};
use crate::frame::FrameRef;
use crate::rectfit::{fit_rect, FitScratch, RectFit, SidePoints, BOTTOM, LEFT, RIGHT, TOP};
use crate::types::{DetectorConfig, PeakWidth, Rejection};

/// Largest |ln| ratio of the mean gradient steps of opposite sides of a cup (a factor 1.5).
const MAX_SIDE_STEP_LN: f32 = 0.4;

/// A gradient peak on one side of a cup, in coordinates local to the cup's box centre:
/// `along` is the position along the side, `peak.k` across it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct EdgeObs {
    pub(crate) side: u8,
    pub(crate) along: f32,
    pub(crate) peak: PeakSample,
}

/// What the edge measurement of one frame shares.
pub(crate) struct EdgeContext<'a> {
    /// +1 for bright cups, −1 for dark ones.
    pub(crate) sign: i32,
    pub(crate) contrast: f64,
    /// Robust noise scale, grey levels.
    pub(crate) noise: f64,
    /// Log-gradient curvature of vertical and horizontal profiles.
    pub(crate) kappa: [f32; 2],
    pub(crate) cfg: &'a DetectorConfig,
    pub(crate) ln: &'a LnTable,
}

/// Gradient peaks along the four sides of a blob (away from the rounded corners): columns
/// for the top and bottom, rows for the left and right.
pub(crate) fn collect_edges(
    f: &FrameRef,
    b: &Blob,
    e: &EdgeContext,
    out: &mut Vec<EdgeObs>,
    kappa: &mut [Vec<f32>; 2],
) {
    let EdgeContext {
        sign,
        contrast,
        cfg,
        ln,
        ..
    } = *e;
    let c = b.box_centre();
    let min_g = (0.25 * contrast) as i32;
    let (x0, x1, y0, y1) = (b.x0 as i32, b.x1 as i32, b.y0 as i32, b.y1 as i32);
    let (mx, my) = (3, 1);
    let max_drift = 2.0f32;
    // Differences two samples from the peak reach 3 px out: only where the gap to the
    // neighbouring cup leaves 3 px on each side.
    let reach = [
        if cfg.pitch_y_px - cfg.cup_h_px >= 6.0 { 2 } else { 1 },
        if cfg.pitch_x_px - cfg.cup_w_px >= 6.0 { 2 } else { 1 },
    ];
    let sides = [
        (TOP, y0 as f32 - 0.5, sign, true),
        (BOTTOM, y1 as f32 + 0.5, -sign, true),
        (LEFT, x0 as f32 - 0.5, sign, false),
        (RIGHT, x1 as f32 + 0.5, -sign, false),
    ];
    for (side, start, s, vertical) in sides {
        // Every profile searches ±2 px around the box edge (enough for the drift of a side
        // rotated by a few degrees), so profiles do not depend on each other.
        let near = start;
        let (from, to) = if vertical {
            (x0 + mx, x1 - mx)
        } else {
            (y0 + my, y1 - my)
        };
        let (along0, across0) = if vertical { (c[0], c[1]) } else { (c[1], c[0]) };
        let r = reach[usize::from(!vertical)] as usize;
        let mut push = |t: i32, mut p: PeakSample, out: &mut Vec<EdgeObs>| {
            if (p.k - start).abs() > max_drift {
                return;
            }
            // Every fourth profile is plenty for the frame's median curvature.
            if t % 4 == 0 && p.curvature.is_finite() {
                kappa[usize::from(!vertical)].push(p.curvature);
            }
            p.k -= across0 as f32;
            out.push(EdgeObs {
                side: side as u8,
                along: (t as f64 - along0) as f32,
                peak: p,
            });
        };
        if vertical && r == 1 && from >= 0 && to >= from {
            // Whole row segments at a time.
            let c0 = (near + 0.5).max(0.0) as isize;
            let n = (to - from + 1) as usize;
            long_side_peaks(f.px, f.width, f.height, from as usize, n, c0, s, min_g, ln, |i, p| {
                push(from + i as i32, p, out)
            });
            continue;
        }
        if !vertical && r == 2 {
            // Rows: the peak search one row at a time, the samples four at a time.
            let mut pend = [(0i32, 0f32, [0u16; 5]); 4];
            let mut np = 0;
            let mut t = from;
            while t <= to || np > 0 {
                if t <= to {
                    if let Some((k, g)) = f.row(t as usize).peak_candidate2(near, s, min_g) {
                        pend[np] = (t, k, g);
                        np += 1;
                    }
                    t += 1;
                    if np < 4 && t <= to {
                        continue;
                    }
                }
                if np > 0 {
                    let ps = PeakSample::batch4_reach2(pend.map(|q| q.1), pend.map(|q| q.2), ln);
                    for (q, p) in pend[..np].iter().zip(ps) {
                        push(q.0, p, out);
                    }
                    np = 0;
                }
            }
            continue;
        }
        for t in from..=to {
            let profile = if vertical {
                f.column(t as usize)
            } else {
                f.row(t as usize)
            };
            if let Some(p) = profile.peak_sample(near, s, min_g, r, ln) {
                push(t, p, out);
            }
        }
    }
}

/// Ours: sub-pixel edge points along the whole length of each side, a robust rectangle fit
/// with one slope, the centre where the mid-lines cross.
pub(crate) fn edgefit_centre(
    b: &Blob,
    obs: &[EdgeObs],
    e: &EdgeContext,
    pts: &mut SidePoints,
    scratch: &mut FitScratch,
) -> Result<([f64; 2], RectFit), Rejection> {
    let (kappa, width, noise, cfg) = (e.kappa, e.cfg.peak_width, e.noise, e.cfg);
    pts.clear();
    let mut step = [0f32; 4];
    // Observations come in runs of one side: the sum of each run is kept in a register.
    for run in obs.chunk_by(|a, b| a.side == b.side) {
        let side = run[0].side as usize;
        let k = kappa[usize::from(side >= LEFT)];
        let (pts, mut sum) = (&mut pts.sides[side], step[side]);
        for o in run {
            let own = o.peak.curvature;
            let k = if width == PeakWidth::PerProfile && own < -1e-3 {
                own
            } else {
                k
            };
            if let Some(e) = o.peak.position(k) {
                pts.push([o.along, e]);
                sum += o.peak.lb;
            }
        }
        step[side] = sum;
    }
    // Opposite sides of a cup see the same step (shading and reflectance change little
    // across one cup); a side whose step is much fainter has something lying along it.
    for s in 0..4 {
        step[s] /= pts.sides[s].len().max(1) as f32;
    }
    if (step[TOP] - step[BOTTOM]).abs() > MAX_SIDE_STEP_LN || (step[LEFT] - step[RIGHT]).abs() > MAX_SIDE_STEP_LN {
        return Err(Rejection::EdgeContrast);
    }
    // A scratch or a particle crossing a side dims the step over a few adjacent profiles:
    // two neighbouring profiles fainter than the side's mean by 26 % (ln 0.3) and four
    // noise widths. (Isolated faint profiles, such as the last ones before a rounded
    // corner at each end, do not count.)
    let sigma_g = (noise * std::f64::consts::SQRT_2) as f32;
    let mut last_dip = [f32::NAN; 4];
    for o in obs {
        let s = o.side as usize;
        let tol = (4.0 * sigma_g / o.peak.g).max(0.3);
        if o.peak.lb < step[s] - tol {
            if (o.along - last_dip[s]).abs() < 1.5 {
                return Err(Rejection::EdgeContrast);
            }
            last_dip[s] = o.along;
        }
    }
    let c = b.box_centre();
    let (mx, my) = (3i32, 1i32);
    // Every side must be seen along most of its length.
    let long = ((b.width() as i32 - 2 * mx).max(1)) as usize;
    let short = ((b.height() as i32 - 2 * my).max(1)) as usize;
    let need = [
        long * 3 / 5,
        long * 3 / 5,
        (short * 3 / 5).max(2),
        (short * 3 / 5).max(2),
    ];
    for s in 0..4 {
        if pts.sides[s].len() < need[s] {
            return Err(Rejection::FewEdgePoints);
        }
    }
    let rect = fit_rect(pts, [need[0].max(2), need[1].max(2), 2, 2], 0.5, scratch).ok_or(Rejection::FewEdgePoints)?;
    // Outliers mean a bite, dust or a scratch on that side.
    for s in 0..4 {
        let n = pts.sides[s].len() as u32;
        if rect.outliers[s] >= 2 && rect.outliers[s] * 12 > n {
            return Err(Rejection::EdgeOutliers);
        }
    }
    let size = rect.size();
    if (size[0] - cfg.cup_w_px).abs() > (0.08 * cfg.cup_w_px).max(2.0)
        || (size[1] - cfg.cup_h_px).abs() > (0.12 * cfg.cup_h_px).max(1.2)
    {
        return Err(Rejection::Size);
    }
    let lc = rect.centre();
    Ok(([c[0] + lc[0], c[1] + lc[1]], rect))
}
