//! Ours: sub-pixel edge points along all four sides of a cup, a robust rectangle fit, the
//! centre where the mid-lines cross (see ARCHITECTURE.md, "edgefit").

use crate::components::Blob;
use crate::edges::{
    long_side_peaks, peak_offset, short_rows_peaks, short_side_peaks, LnTable, PeakSample, PeakSlots, ShortRow,
    SideFrame, MAX_DRIFT, MAX_PEAK_OFFSET,
};
use crate::frame::FrameRef;
use crate::rectfit::{fit_rect, FitScratch, RectFit, SidePoints, BOTTOM, LEFT, RIGHT, TOP};
use crate::types::{DetectorConfig, PeakWidth, Rejection};

/// Largest |ln| ratio of the mean gradient steps of opposite sides of a cup (a factor 1.5).
const MAX_SIDE_STEP_LN: f32 = 0.4;

/// The slots of one side of a cup in [`EdgeSlots`]: `len` profiles from slot `start`, the
/// first at column or row `from`. Peaks are across the side, local to the cup's box centre.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct SideSpan {
    pub(crate) start: usize,
    pub(crate) len: usize,
    pub(crate) from: i32,
    /// In the slots of queued rows ([`EdgeSlots::short`]) rather than the others.
    pub(crate) queued: bool,
}

/// The four sides of a cup (TOP, BOTTOM, LEFT, RIGHT).
pub(crate) type CupSpans = [SideSpan; 4];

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

/// Where the edge measurement of a frame keeps its peaks: a slot per profile, in `short`
/// for the rows of left and right sides queued in `rows` (to be measured for all cups
/// together by [`measure_short_rows`]), in `long` for every other side.
#[derive(Debug, Clone, Default)]
pub(crate) struct EdgeSlots {
    pub(crate) long: PeakSlots,
    pub(crate) short: PeakSlots,
    pub(crate) rows: Vec<ShortRow>,
    /// Slots of `short` from which `rows` are queued.
    pub(crate) rows_from: usize,
    /// Queued slots whose curvature is sampled once measured (see [`sample_curvature`]).
    pub(crate) sampled: Vec<u32>,
}

impl EdgeSlots {
    pub(crate) fn with_capacity(n: usize) -> Self {
        Self {
            long: PeakSlots::with_capacity(n),
            short: PeakSlots::with_capacity(n),
            rows: Vec::with_capacity(n),
            rows_from: 0,
            sampled: Vec::with_capacity(n),
        }
    }

    pub(crate) fn clear(&mut self) {
        self.long.clear();
        self.short.clear();
        self.rows.clear();
        self.rows_from = 0;
        self.sampled.clear();
    }

    /// The slots of a side.
    fn of(&self, span: &SideSpan) -> &PeakSlots {
        if span.queued {
            &self.short
        } else {
            &self.long
        }
    }
}

/// Every fourth profile is plenty for the frame's median curvature: the slots of `r`
/// whose column or row (`from` for the first) is a multiple of four.
fn sampled_slots(r: std::ops::Range<usize>, from: i32) -> std::iter::StepBy<std::ops::Range<usize>> {
    let first = (from.rem_euclid(4) != 0) as usize * (4 - from.rem_euclid(4)) as usize;
    (r.start + first..r.end).step_by(4)
}

/// The valid, finite curvature of slot `i`, to `kappa`.
fn sample_curvature(out: &PeakSlots, i: usize, kappa: &mut Vec<f32>) {
    if out.valid[i] != 0 && out.curvature[i].is_finite() {
        kappa.push(out.curvature[i]);
    }
}

/// The gradient peaks of the rows that [`collect_edges`] queued, for all cups at once; then
/// the curvatures it chose to `kappa` (of horizontal profiles).
pub(crate) fn measure_short_rows(f: &FrameRef, e: &EdgeContext, slots: &mut EdgeSlots, kappa: &mut Vec<f32>) {
    let min_g = (0.25 * e.contrast) as i32;
    let base = slots.rows_from;
    short_rows_peaks(f.px, f.width, &slots.rows, min_g, e.ln, &mut slots.short, base);
    for &i in &slots.sampled {
        sample_curvature(&slots.short, i as usize, kappa);
    }
    slots.sampled.clear();
    slots.rows.clear();
    slots.rows_from = slots.short.len();
}

/// Gradient peaks along the four sides of a blob (away from the rounded corners): columns
/// for the top and bottom, rows for the left and right, one slot per profile.
/// Every fourth profile's curvature goes to `kappa` (vertical, horizontal profiles); the
/// rows of the left and right sides are only queued when they can be measured with the
/// other cups' (see [`EdgeSlots`]).
pub(crate) fn collect_edges(
    f: &FrameRef,
    b: &Blob,
    e: &EdgeContext,
    slots: &mut EdgeSlots,
    kappa: &mut [Vec<f32>; 2],
) -> CupSpans {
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
    let mut spans = CupSpans::default();
    for (side, start, s, vertical) in sides {
        // Every profile searches ±2 px around the box edge (enough for the drift of a side
        // rotated by a few degrees), so profiles do not depend on each other.
        let near = start;
        let (from, to) = if vertical {
            (x0 + mx, x1 - mx)
        } else {
            (y0 + my, y1 - my)
        };
        let across0 = if vertical { c[1] } else { c[0] } as f32;
        let r = reach[usize::from(!vertical)] as usize;
        let n = (to - from + 1).max(0) as usize;
        // Rows of a short side whose nine columns lie inside the frame are queued, to be
        // measured with those of the other cups (the kernels need 16 bytes from c − 4);
        // every other side is measured here, into the long sides' slots.
        let c0 = (near + 0.5).max(0.0) as usize;
        let queue = !vertical
            && r == 2
            && n > 0
            && c0 >= 4
            && c0 + 4 < f.width
            && (from as usize + n - 1) * f.width + c0 + 12 <= f.px.len();
        let out = if queue { &mut slots.short } else { &mut slots.long };
        let base = out.extend(n);
        let frame = SideFrame {
            edge: start,
            origin: across0,
        };
        // Peaks too far from the box edge are not this side's; the rest are stored local
        // to the box centre (the kernels do both; so does `keep` for the scalar paths).
        let keep = |out: &mut PeakSlots, i: usize, mut p: PeakSample| {
            if (p.k - start).abs() <= MAX_DRIFT {
                p.k -= across0;
                out.set(i, &p);
            }
        };
        spans[side] = SideSpan {
            start: base,
            len: n,
            from,
            queued: queue,
        };
        if vertical && r == 1 && from >= 0 && n > 0 {
            // Whole row segments at a time.
            let c0 = (near + 0.5).max(0.0) as isize;
            long_side_peaks(
                f.px,
                f.width,
                f.height,
                from as usize,
                n,
                c0,
                s,
                min_g,
                ln,
                out,
                base,
                frame,
            );
        } else if queue {
            if slots.rows.is_empty() {
                slots.rows_from = base;
            }
            debug_assert_eq!(base, slots.rows_from + slots.rows.len(), "rows queued in slot order");
            slots
                .sampled
                .extend(sampled_slots(base..base + n, from).map(|i| i as u32));
            slots.rows.extend((0..n).map(|i| ShortRow {
                y: (from as usize + i) as u32,
                c: c0 as u32,
                falling: s < 0,
                frame,
            }));
            continue;
        } else if !vertical && r == 2 && n > 0 {
            // Row segments, eight rows at a time, where columns leave the frame.
            short_side_peaks(f.px, f.width, from as usize, n, c0, s, min_g, ln, out, base, frame);
        } else {
            for i in 0..n {
                let t = (from + i as i32) as usize;
                let profile = if vertical { f.column(t) } else { f.row(t) };
                if let Some(p) = profile.peak_sample(near, s, min_g, r, ln) {
                    keep(out, base + i, p);
                }
            }
        }
        for i in sampled_slots(base..base + n, from) {
            sample_curvature(out, i, &mut kappa[usize::from(!vertical)]);
        }
    }
    spans
}

/// Ours: sub-pixel edge points along the whole length of each side, a robust rectangle fit
/// with one slope, the centre where the mid-lines cross.
pub(crate) fn edgefit_centre(
    b: &Blob,
    slots: &EdgeSlots,
    spans: &CupSpans,
    e: &EdgeContext,
    pts: &mut SidePoints,
    scratch: &mut FitScratch,
) -> Result<([f64; 2], RectFit), Rejection> {
    let (kappa, width, noise, cfg) = (e.kappa, e.cfg.peak_width, e.noise, e.cfg);
    let c = b.box_centre();
    pts.clear();
    let mut step = [0f32; 4];
    // Position along the side of the side's i-th profile.
    // (Both terms are exact in f32: integers and a half-integer below 2²⁴, so the f32
    // difference is the exact one, rounded once, as from f64.)
    let along = |side: usize, span: &SideSpan, i: usize| -> f32 {
        let along0 = if side < LEFT { c[0] } else { c[1] } as f32;
        (span.from + i as i32) as f32 - along0
    };
    let per_profile = width == PeakWidth::PerProfile;
    for (side, span) in spans.iter().enumerate() {
        let kappa = kappa[usize::from(side >= LEFT)];
        let slots = slots.of(span);
        let (pts, mut sum) = (&mut pts.sides[side], 0f32);
        // Positions of a chunk of profiles without branches (so that the divisions go four
        // at a time), then the valid ones in order.
        const CHUNK: usize = 64;
        for c0 in (0..span.len).step_by(CHUNK) {
            let r = span.start + c0..span.start + (c0 + CHUNK).min(span.len);
            let (k, p, q, curv) = (
                &slots.k[r.clone()],
                &slots.p[r.clone()],
                &slots.q[r.clone()],
                &slots.curvature[r.clone()],
            );
            let (valid, lb) = (&slots.valid[r.clone()], &slots.lb[r.clone()]);
            let n = r.len();
            let mut e = [0f32; CHUNK];
            let mut ok = [false; CHUNK];
            // One length for all (so that the loop has no bounds checks and vectorises).
            let (k, p, q, curv, valid, e_, ok_) = (
                &k[..n],
                &p[..n],
                &q[..n],
                &curv[..n],
                &valid[..n],
                &mut e[..n],
                &mut ok[..n],
            );
            for i in 0..n {
                let own = curv[i];
                let kk = if per_profile && own < -1e-3 { own } else { kappa };
                let d = peak_offset(p[i], q[i], kk);
                e_[i] = k[i] + d;
                ok_[i] = (valid[i] != 0) & (d.abs() <= MAX_PEAK_OFFSET);
            }
            // The valid ones in order, without branches: every slot is written, the count
            // only moves past the valid ones. (Adding +0 leaves the non-negative sum of
            // ln g exactly as it was.)
            let mut kept = [[0f32; 2]; CHUNK];
            let mut m = 0;
            let lb = &lb[..n];
            for i in 0..n {
                kept[m] = [along(side, span, c0 + i), e[i]];
                sum += if ok[i] { lb[i] } else { 0.0 };
                m += ok[i] as usize;
            }
            pts.extend_from_slice(&kept[..m]);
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
    for (side, span) in spans.iter().enumerate() {
        let slots = slots.of(span);
        let mut last_dip = f32::NAN;
        const CHUNK: usize = 64;
        for c0 in (0..span.len).step_by(CHUNK) {
            let r = span.start + c0..span.start + (c0 + CHUNK).min(span.len);
            let (valid, g, lb) = (&slots.valid[r.clone()], &slots.g[r.clone()], &slots.lb[r.clone()]);
            // The dip test without branches (the divisions four at a time), then the dips
            // in order.
            let n = r.len();
            let mut dip = [false; CHUNK];
            let (valid, g, lb, dip_) = (&valid[..n], &g[..n], &lb[..n], &mut dip[..n]);
            let level = step[side];
            for i in 0..n {
                let tol = (4.0 * sigma_g / g[i]).max(0.3);
                dip_[i] = (valid[i] != 0) & (lb[i] < level - tol);
            }
            for i in 0..n {
                if dip[i] {
                    let a = along(side, span, c0 + i);
                    if (a - last_dip).abs() < 1.5 {
                        return Err(Rejection::EdgeContrast);
                    }
                    last_dip = a;
                }
            }
        }
    }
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
