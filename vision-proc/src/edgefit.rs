//! Ours: sub-pixel edge points along all four sides of a cup, a robust rectangle fit, the
//! centre where the mid-lines cross (see ARCHITECTURE.md, "edgefit").

use crate::components::Blob;
use crate::edges::{
    long_side_peaks, peak_offset, short_rows_peaks, short_side_peaks, LnTable, PeakSample, PeakSlots, ShortRow,
    SideFrame, MAX_DRIFT, MAX_PEAK_OFFSET,
};
use crate::frame::FrameRef;
use crate::rectfit::{
    fit_rect, fit_sums, settled, squared_residuals, FitScratch, RectFit, SidePoints, SideSums, BOTTOM, LEFT, RIGHT, TOP,
};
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
    /// Profiles left out at the (start, end) of each side's run (TOP, BOTTOM, LEFT, RIGHT)
    /// for the hint's tilted outline ([`side_trims`]).
    pub(crate) trims: [(i32, i32); 4],
}

/// Where the edge measurement of a frame keeps its peaks: a slot per profile, in `short`
/// for the rows of left and right sides queued in `rows` (to be measured for all cups
/// together by [`measure_short_rows`]), in `long` for every other side.
#[derive(Debug, Clone, Default)]
pub(crate) struct EdgeSlots {
    pub(crate) long: PeakSlots,
    pub(crate) short: PeakSlots,
    /// The rows queued, row i for slot i of `short`.
    pub(crate) rows: Vec<ShortRow>,
    /// Queued slots whose curvature is sampled once measured (see [`sample_curvature`]).
    pub(crate) sampled: Vec<u32>,
}

impl EdgeSlots {
    pub(crate) fn with_capacity(n: usize) -> Self {
        Self {
            long: PeakSlots::with_capacity(n),
            short: PeakSlots::with_capacity(n),
            rows: Vec::with_capacity(n),
            sampled: Vec::with_capacity(n),
        }
    }

    pub(crate) fn clear(&mut self) {
        self.long.clear();
        self.short.clear();
        self.rows.clear();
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
    debug_assert_eq!(slots.short.len(), slots.rows.len(), "one slot per queued row");
    short_rows_peaks(f.px, f.width, &slots.rows, min_g, e.ln, &mut slots.short, 0);
    for &i in &slots.sampled {
        sample_curvature(&slots.short, i as usize, kappa);
    }
}

/// The rows and columns a cup turned by the configured hint leaves empty at one end of its
/// box: ⌈w·|sin a|⌉ rows beside each short side, ⌈h·|sin a|⌉ columns beside each long one
/// (none for an axis-aligned hint).
#[inline]
pub(crate) fn rotation_trim(cfg: &DetectorConfig) -> (i32, i32) {
    if cfg.angle_hint_rad == 0.0 {
        return (0, 0);
    }
    let s = cfg.angle_hint_rad.sin().abs();
    // (A hair below whole pixels rounds down: the blurred outline's box is whole pixels.)
    (
        (cfg.cup_w_px * s - 0.05).ceil().max(0.0) as i32,
        (cfg.cup_h_px * s - 0.05).ceil().max(0.0) as i32,
    )
}

/// The profiles each side leaves out at the start and end of its run for a cup turned by
/// the configured hint (TOP, BOTTOM, LEFT, RIGHT).
///
/// A cup turned by a does not fill its box: each side covers only part of the box's
/// extent along it, missing the other dimension × |sin a| at one end, where its profiles
/// would cross bank. For a > 0 (clockwise) the left side sits in the box's upper part, so
/// its rows are trimmed at the bottom (the right side's at the top), and the top side in
/// the box's right part, so its columns are trimmed at the left (the bottom side's at the
/// right); for a < 0 the other way round.
pub(crate) fn side_trims(cfg: &DetectorConfig) -> [(i32, i32); 4] {
    let (rows, cols) = rotation_trim(cfg);
    let mut t = [(0, 0); 4];
    if cfg.angle_hint_rad > 0.0 {
        (t[TOP], t[BOTTOM], t[LEFT], t[RIGHT]) = ((cols, 0), (0, cols), (0, rows), (rows, 0));
    } else if cfg.angle_hint_rad < 0.0 {
        (t[TOP], t[BOTTOM], t[LEFT], t[RIGHT]) = ((0, cols), (cols, 0), (rows, 0), (0, rows));
    }
    t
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
    // (Shortened for a cup turned by the hint: see `side_trims`.)
    let trims = e.trims;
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
            (x0 + mx + trims[side].0, x1 - mx - trims[side].1)
        } else {
            (y0 + my + trims[side].0, y1 - my - trims[side].1)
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
            debug_assert_eq!(base, slots.rows.len(), "rows queued in slot order");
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

/// The columns of a side's slots, each cut to the side's length (so that the loops over
/// them have no bounds checks).
struct SideColumns<'a> {
    k: &'a [f32],
    g: &'a [f32],
    p: &'a [f32],
    q: &'a [f32],
    curvature: &'a [f32],
    lb: &'a [f32],
    valid: &'a [u8],
}

impl<'a> SideColumns<'a> {
    #[inline(always)]
    fn new(slots: &'a PeakSlots, span: &SideSpan) -> Self {
        let r = span.start..span.start + span.len;
        Self {
            k: &slots.k[r.clone()],
            g: &slots.g[r.clone()],
            p: &slots.p[r.clone()],
            q: &slots.q[r.clone()],
            curvature: &slots.curvature[r.clone()],
            lb: &slots.lb[r.clone()],
            valid: &slots.valid[r],
        }
    }

    /// The edge point of profile `i`: across the side, from the peak sample's offset with
    /// the frame's squared peak width `width2` (or, with `per_profile`, the profile's own
    /// when it has a curvature); and whether it counts (a peak, and a vertex near its
    /// sample).
    #[inline(always)]
    fn point(&self, i: usize, width2: f32, per_profile: bool) -> (f32, bool) {
        let own = self.curvature[i];
        let w2 = if per_profile && own < -1e-3 { -1.0 / own } else { width2 };
        let d = peak_offset(self.p[i], self.q[i], w2);
        (self.k[i] + d, (self.valid[i] != 0) & (d.abs() <= MAX_PEAK_OFFSET))
    }
}

/// One pass over a side's slots: the sums of its edge points (u along the side from
/// `along0`, v across it) for the rectangle fit, and the sum of their ln g.
fn side_sums(slots: &PeakSlots, span: &SideSpan, width2: f32, per_profile: bool, along0: f32) -> (SideSums, f32) {
    let cols = SideColumns::new(slots, span);
    #[cfg(target_arch = "x86_64")]
    {
        if crate::edges::wide_lanes() {
            // SAFETY: AVX2 is present (checked just now).
            return unsafe { side_sums_avx2(&cols, span.from, along0, width2, per_profile) };
        }
        // SAFETY: SSE2 is part of the x86_64 baseline.
        unsafe { side_sums_sse2(&cols, span.from, along0, width2, per_profile) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        side_sums_scalar(&cols, span.from, along0, width2, per_profile)
    }
}

/// [`side_sums`] one profile at a time, in order.
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn side_sums_scalar(cols: &SideColumns, from: i32, along0: f32, width2: f32, per_profile: bool) -> (SideSums, f32) {
    let (mut s, mut lb) = (SideSums::default(), 0f32);
    for i in 0..cols.k.len() {
        let (e, ok) = cols.point(i, width2, per_profile);
        if ok {
            // Integers and a half-integer below 2²⁴: the f32 difference is the exact one,
            // rounded once.
            let (u, v) = (((from + i as i32) as f32 - along0) as f64, e as f64);
            s.n += 1.0;
            s.u += u;
            s.v += v;
            s.uu += u * u;
            s.uv += u * v;
            s.vv += v * v;
            lb += cols.lb[i];
        }
    }
    (s, lb)
}

/// A side's slots j .. j + 4 in SSE2 lanes (k, p, q, curvature, ln g, and the valid bytes).
#[cfg(target_arch = "x86_64")]
struct Slots4 {
    k: std::arch::x86_64::__m128,
    p: std::arch::x86_64::__m128,
    q: std::arch::x86_64::__m128,
    curvature: std::arch::x86_64::__m128,
    lb: std::arch::x86_64::__m128,
    valid: u32,
}

#[cfg(target_arch = "x86_64")]
impl Slots4 {
    /// Slots j .. j + 4 (all inside the side).
    #[inline(always)]
    fn load(cols: &SideColumns, j: usize) -> Self {
        use std::arch::x86_64::*;
        let load = |v: &[f32]| {
            let v: &[f32; 4] = v[j..j + 4].try_into().expect("four lanes");
            // SAFETY: four f32 from an array of four.
            unsafe { _mm_loadu_ps(v.as_ptr()) }
        };
        Self {
            k: load(cols.k),
            p: load(cols.p),
            q: load(cols.q),
            curvature: load(cols.curvature),
            lb: load(cols.lb),
            valid: u32::from_le_bytes(cols.valid[j..j + 4].try_into().expect("four bytes")),
        }
    }

    /// The fewer than four slots from j to the side's end, the other lanes +0 and not
    /// valid (points that do not count, and add +0 to every sum).
    #[inline(always)]
    fn tail(cols: &SideColumns, j: usize) -> Self {
        use std::arch::x86_64::*;
        let r = cols.k.len() - j;
        debug_assert!(r < 4);
        let load = |v: &[f32]| {
            let mut t = [0f32; 4];
            t[..r].copy_from_slice(&v[j..]);
            // SAFETY: four f32 from an array of four.
            unsafe { _mm_loadu_ps(t.as_ptr()) }
        };
        let mut valid = [0u8; 4];
        valid[..r].copy_from_slice(&cols.valid[j..]);
        Self {
            k: load(cols.k),
            p: load(cols.p),
            q: load(cols.q),
            curvature: load(cols.curvature),
            lb: load(cols.lb),
            valid: u32::from_le_bytes(valid),
        }
    }

    /// The four edge points, with the operations of [`SideColumns::point`] (so the same
    /// points): the position across the side, whether it counts (all ones), and the
    /// position along it, u = from + j + lane − along0.
    #[inline(always)]
    fn points(
        &self,
        j: usize,
        from: i32,
        along0: f32,
        width2: f32,
        per_profile: bool,
    ) -> [std::arch::x86_64::__m128; 3] {
        use std::arch::x86_64::*;
        // SAFETY (all the intrinsics): SSE2 is part of the x86_64 baseline.
        unsafe {
            let w2 = if per_profile {
                let m = _mm_cmplt_ps(self.curvature, _mm_set1_ps(-1e-3));
                let own = _mm_div_ps(_mm_set1_ps(-1.0), self.curvature);
                _mm_or_ps(_mm_and_ps(m, own), _mm_andnot_ps(m, _mm_set1_ps(width2)))
            } else {
                _mm_set1_ps(width2)
            };
            // d = p·s² + q, e = k + d (as peak_offset and SideColumns::point).
            let d = _mm_add_ps(_mm_mul_ps(self.p, w2), self.q);
            let e = _mm_add_ps(self.k, d);
            let vz = _mm_setzero_si128();
            let v32 = _mm_unpacklo_epi16(_mm_unpacklo_epi8(_mm_cvtsi32_si128(self.valid as i32), vz), vz);
            let ok = _mm_and_ps(
                _mm_castsi128_ps(_mm_cmpgt_epi32(v32, vz)),
                _mm_cmple_ps(_mm_andnot_ps(_mm_set1_ps(-0.0), d), _mm_set1_ps(MAX_PEAK_OFFSET)),
            );
            // Integers and a half-integer below 2²⁴: the f32 difference is the exact one.
            let jj = from + j as i32;
            let u = _mm_sub_ps(
                _mm_cvtepi32_ps(_mm_setr_epi32(jj, jj + 1, jj + 2, jj + 3)),
                _mm_set1_ps(along0),
            );
            [e, ok, u]
        }
    }
}

/// Eight edge points from their slots' k, p, q, valid bytes and (only with `per_profile`)
/// curvature, with the operations of [`SideColumns::point`] (so the same points): the
/// position across the side, whether it counts (all ones), and the position along it,
/// u = from + j + lane − along0. (Inlined always, so that the intrinsics are compiled in
/// the AVX2 function that calls it.)
///
/// # Safety
/// AVX2 must be present.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn points8(
    [k, p, q]: [std::arch::x86_64::__m256; 3],
    curvature: impl FnOnce() -> std::arch::x86_64::__m256,
    valid: u64,
    j: usize,
    from: i32,
    along0: f32,
    width2: f32,
    per_profile: bool,
) -> [std::arch::x86_64::__m256; 3] {
    use std::arch::x86_64::*;
    // SAFETY: AVX2 is present (the caller's contract).
    unsafe {
        let w2 = if per_profile {
            let cv = curvature();
            let m = _mm256_cmp_ps::<_CMP_LT_OQ>(cv, _mm256_set1_ps(-1e-3));
            let own = _mm256_div_ps(_mm256_set1_ps(-1.0), cv);
            _mm256_blendv_ps(_mm256_set1_ps(width2), own, m)
        } else {
            _mm256_set1_ps(width2)
        };
        // d = p·s² + q (a multiply and an add, not fused), e = k + d.
        let d = _mm256_add_ps(_mm256_mul_ps(p, w2), q);
        let e = _mm256_add_ps(k, d);
        let v32 = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(valid as i64));
        let ok = _mm256_and_ps(
            _mm256_castsi256_ps(_mm256_cmpgt_epi32(v32, _mm256_setzero_si256())),
            _mm256_cmp_ps::<_CMP_LE_OQ>(
                _mm256_andnot_ps(_mm256_set1_ps(-0.0), d),
                _mm256_set1_ps(MAX_PEAK_OFFSET),
            ),
        );
        let jj = _mm256_add_epi32(
            _mm256_set1_epi32(from + j as i32),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        );
        let u = _mm256_sub_ps(_mm256_cvtepi32_ps(jj), _mm256_set1_ps(along0));
        [e, ok, u]
    }
}

/// [`side_sums`] four profiles at a time (the last, shorter group with its missing lanes
/// as points that do not count): the points in f32 lanes with the operations of
/// [`SideColumns::point`] (so the same points), the sums in f64 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
fn side_sums_sse2(cols: &SideColumns, from: i32, along0: f32, width2: f32, per_profile: bool) -> (SideSums, f32) {
    use std::arch::x86_64::*;
    let n = cols.k.len();
    let z = _mm_setzero_pd();
    // [n, Σu, Σv, Σu², Σuv, Σv²], low and high lane pairs.
    let mut acc = [[z; 2]; 6];
    let mut lbs = _mm_setzero_ps();
    let one = _mm_set1_ps(1.0);
    for j in (0..n).step_by(4) {
        let slots = if j + 4 <= n {
            Slots4::load(cols, j)
        } else {
            Slots4::tail(cols, j)
        };
        let [e, ok, u] = slots.points(j, from, along0, width2, per_profile);
        let (w, u, v) = (_mm_and_ps(ok, one), _mm_and_ps(ok, u), _mm_and_ps(ok, e));
        lbs = _mm_add_ps(lbs, _mm_and_ps(ok, slots.lb));
        for h in 0..2 {
            let half = |x: __m128| {
                if h == 0 {
                    _mm_cvtps_pd(x)
                } else {
                    _mm_cvtps_pd(_mm_movehl_ps(x, x))
                }
            };
            let (w, u, v) = (half(w), half(u), half(v));
            acc[0][h] = _mm_add_pd(acc[0][h], w);
            acc[1][h] = _mm_add_pd(acc[1][h], u);
            acc[2][h] = _mm_add_pd(acc[2][h], v);
            acc[3][h] = _mm_add_pd(acc[3][h], _mm_mul_pd(u, u));
            acc[4][h] = _mm_add_pd(acc[4][h], _mm_mul_pd(u, v));
            acc[5][h] = _mm_add_pd(acc[5][h], _mm_mul_pd(v, v));
        }
    }
    let total = |a: [__m128d; 2]| {
        let s = _mm_add_pd(a[0], a[1]);
        _mm_cvtsd_f64(_mm_add_sd(s, _mm_unpackhi_pd(s, s)))
    };
    let mut lb4 = [0f32; 4];
    // SAFETY: four f32 into an array of four.
    unsafe { _mm_storeu_ps(lb4.as_mut_ptr(), lbs) };
    let sums = SideSums {
        n: total(acc[0]),
        u: total(acc[1]),
        v: total(acc[2]),
        uu: total(acc[3]),
        uv: total(acc[4]),
        vv: total(acc[5]),
    };
    (sums, (lb4[0] + lb4[1]) + (lb4[2] + lb4[3]))
}

/// [`side_sums_sse2`] eight profiles at a time in AVX2 (the last, shorter group by masked
/// loads), with the same results bit for bit: lane i of the f64 accumulators takes the
/// same points in the same order as lane i of the SSE2 pairs (lanes 0, 1 of the low pair,
/// 2, 3 of the high one), the lanes are added up the same way, and ln g goes into the same
/// four f32 lanes in the same order. (Where the SSE2 pairs have no group, these add
/// lanes of +0, which leave every sum as it is: the sums start at +0, and never become −0.)
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
fn side_sums_avx2(cols: &SideColumns, from: i32, along0: f32, width2: f32, per_profile: bool) -> (SideSums, f32) {
    use std::arch::x86_64::*;
    let n = cols.k.len();
    // [n, Σu, Σv, Σu², Σuv, Σv²], four lanes each.
    let mut acc = [_mm256_setzero_pd(); 6];
    let mut lbs = _mm_setzero_ps();
    let add4 = |acc: &mut [__m256d; 6], w: __m128, u: __m128, v: __m128| {
        let (w, u, v) = (_mm256_cvtps_pd(w), _mm256_cvtps_pd(u), _mm256_cvtps_pd(v));
        acc[0] = _mm256_add_pd(acc[0], w);
        acc[1] = _mm256_add_pd(acc[1], u);
        acc[2] = _mm256_add_pd(acc[2], v);
        acc[3] = _mm256_add_pd(acc[3], _mm256_mul_pd(u, u));
        acc[4] = _mm256_add_pd(acc[4], _mm256_mul_pd(u, v));
        acc[5] = _mm256_add_pd(acc[5], _mm256_mul_pd(v, v));
    };
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    // One group of eight points: the slots' k, p, q, ln g, curvature, valid bytes.
    let mut group = |j: usize, [k, p, q, lb, cv]: [__m256; 5], valid: u64| {
        // SAFETY: AVX2 is present (this function's feature).
        let [e, ok, u] = unsafe { points8([k, p, q], || cv, valid, j, from, along0, width2, per_profile) };
        let (w, u, v) = (
            _mm256_and_ps(ok, _mm256_set1_ps(1.0)),
            _mm256_and_ps(ok, u),
            _mm256_and_ps(ok, e),
        );
        let lb = _mm256_and_ps(ok, lb);
        let (lo, hi) = (
            |x: __m256| _mm256_castps256_ps128(x),
            |x: __m256| _mm256_extractf128_ps::<1>(x),
        );
        lbs = _mm_add_ps(_mm_add_ps(lbs, lo(lb)), hi(lb));
        add4(&mut acc, lo(w), lo(u), lo(v));
        add4(&mut acc, hi(w), hi(u), hi(v));
    };
    let full = n / 8 * 8;
    for j in (0..full).step_by(8) {
        let load = |v: &[f32]| {
            let v: &[f32; 8] = v[j..j + 8].try_into().expect("eight lanes");
            // SAFETY: eight f32 from an array of eight.
            unsafe { _mm256_loadu_ps(v.as_ptr()) }
        };
        let cols_j = [cols.k, cols.p, cols.q, cols.lb, cols.curvature].map(load);
        let valid = u64::from_le_bytes(cols.valid[j..j + 8].try_into().expect("eight bytes"));
        group(j, cols_j, valid);
    }
    if full < n {
        // The last r < 8 slots by masked loads (the other lanes +0, and not valid).
        let r = n - full;
        let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(r as i32), lane);
        let load = |v: &[f32]| {
            let v = &v[full..n];
            // SAFETY: the mask loads lanes 0 .. r only, all inside `v`.
            unsafe { _mm256_maskload_ps(v.as_ptr(), mask) }
        };
        let cols_j = [cols.k, cols.p, cols.q, cols.lb, cols.curvature].map(load);
        let valid = cols.valid[full..]
            .iter()
            .enumerate()
            .fold(0u64, |b, (i, &x)| b | (x as u64) << (8 * i));
        group(full, cols_j, valid);
    }
    // (l0 + l2) + (l1 + l3), as the SSE2 pairs.
    let total = |a: __m256d| {
        let s = _mm_add_pd(_mm256_castpd256_pd128(a), _mm256_extractf128_pd::<1>(a));
        _mm_cvtsd_f64(_mm_add_sd(s, _mm_unpackhi_pd(s, s)))
    };
    let mut lb4 = [0f32; 4];
    // SAFETY: four f32 into an array of four.
    unsafe { _mm_storeu_ps(lb4.as_mut_ptr(), lbs) };
    let sums = SideSums {
        n: total(acc[0]),
        u: total(acc[1]),
        v: total(acc[2]),
        uu: total(acc[3]),
        uv: total(acc[4]),
        vv: total(acc[5]),
    };
    (sums, (lb4[0] + lb4[1]) + (lb4[2] + lb4[3]))
}

/// Over a side's edge points, against the line v = a + b·u: the sum of the squared
/// residuals, and whether one exceeds `tol` (as the residual pass of [`fit_rect`]).
fn side_residuals(
    slots: &PeakSlots,
    span: &SideSpan,
    width2: f32,
    per_profile: bool,
    along0: f32,
    line: (f64, f64),
    tol: f64,
) -> (f64, bool) {
    let cols = SideColumns::new(slots, span);
    #[cfg(target_arch = "x86_64")]
    {
        if crate::edges::wide_lanes() {
            // SAFETY: AVX2 is present (checked just now).
            return unsafe { side_residuals_avx2(&cols, span.from, along0, width2, per_profile, line, tol) };
        }
        // SAFETY: SSE2 is part of the x86_64 baseline.
        unsafe { side_residuals_sse2(&cols, span.from, along0, width2, per_profile, line, tol) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        side_residuals_scalar(&cols, span.from, along0, width2, per_profile, line, tol)
    }
}

/// [`side_residuals`] one profile at a time.
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
fn side_residuals_scalar(
    cols: &SideColumns,
    from: i32,
    along0: f32,
    width2: f32,
    per_profile: bool,
    (a, b): (f64, f64),
    tol: f64,
) -> (f64, bool) {
    let (mut ss, mut big) = (0f64, false);
    for i in 0..cols.k.len() {
        let (e, ok) = cols.point(i, width2, per_profile);
        let u = (from + i as i32) as f32 - along0;
        let r = if ok { e as f64 - a - b * u as f64 } else { 0.0 };
        ss += r * r;
        big |= r.abs() > tol;
    }
    (ss, big)
}

/// [`side_residuals`] four profiles at a time (the points as [`side_sums_sse2`] makes them,
/// the last group's missing lanes as points that do not count; the residuals in f64
/// lanes).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
fn side_residuals_sse2(
    cols: &SideColumns,
    from: i32,
    along0: f32,
    width2: f32,
    per_profile: bool,
    (a, b): (f64, f64),
    tol: f64,
) -> (f64, bool) {
    use std::arch::x86_64::*;
    let n = cols.k.len();
    let (av, bv, tolv, abs_mask) = (_mm_set1_pd(a), _mm_set1_pd(b), _mm_set1_pd(tol), _mm_set1_pd(-0.0));
    let mut ss = [_mm_setzero_pd(); 2];
    let mut big = _mm_setzero_pd();
    for j in (0..n).step_by(4) {
        let slots = if j + 4 <= n {
            Slots4::load(cols, j)
        } else {
            Slots4::tail(cols, j)
        };
        let [e, ok, u] = slots.points(j, from, along0, width2, per_profile);
        // Zero in both where the point does not count: a residual of +0.
        let (u, e) = (_mm_and_ps(ok, u), _mm_and_ps(ok, e));
        for h in 0..2 {
            let half = |x: __m128| {
                if h == 0 {
                    _mm_cvtps_pd(x)
                } else {
                    _mm_cvtps_pd(_mm_movehl_ps(x, x))
                }
            };
            let okd = half(_mm_and_ps(ok, _mm_set1_ps(1.0)));
            let r = _mm_sub_pd(_mm_sub_pd(half(e), av), _mm_mul_pd(bv, half(u)));
            // Lanes that do not count: 0 − a − b·0 = −a, masked to +0.
            let r = _mm_and_pd(_mm_cmpneq_pd(okd, _mm_setzero_pd()), r);
            ss[h] = _mm_add_pd(ss[h], _mm_mul_pd(r, r));
            big = _mm_or_pd(big, _mm_cmpgt_pd(_mm_andnot_pd(abs_mask, r), tolv));
        }
    }
    let s = _mm_add_pd(ss[0], ss[1]);
    let total = _mm_cvtsd_f64(_mm_add_sd(s, _mm_unpackhi_pd(s, s)));
    (total, _mm_movemask_pd(big) != 0)
}

/// [`side_residuals_sse2`] eight profiles at a time in AVX2 (the points as
/// [`side_sums_avx2`] makes them), with the same results bit for bit: lane i of the f64
/// accumulator takes the residuals lane i of the SSE2 pairs takes, in the same order, and
/// the lanes are added up the same way.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
fn side_residuals_avx2(
    cols: &SideColumns,
    from: i32,
    along0: f32,
    width2: f32,
    per_profile: bool,
    (a, b): (f64, f64),
    tol: f64,
) -> (f64, bool) {
    use std::arch::x86_64::*;
    let n = cols.k.len();
    let (av, bv, tolv, abs_mask) = (
        _mm256_set1_pd(a),
        _mm256_set1_pd(b),
        _mm256_set1_pd(tol),
        _mm256_set1_pd(-0.0),
    );
    let mut ss = _mm256_setzero_pd();
    let mut big = _mm256_setzero_pd();
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    // Four points' residuals into the accumulator (zero where a point does not count).
    let mut add4 = |e: __m128, ok: __m128, u: __m128| {
        let okd = _mm256_cvtps_pd(_mm_and_ps(ok, _mm_set1_ps(1.0)));
        let (e, u) = (_mm256_cvtps_pd(_mm_and_ps(ok, e)), _mm256_cvtps_pd(_mm_and_ps(ok, u)));
        let r = _mm256_sub_pd(_mm256_sub_pd(e, av), _mm256_mul_pd(bv, u));
        // Lanes that do not count: 0 − a − b·0 = −a, masked to +0.
        let r = _mm256_and_pd(_mm256_cmp_pd::<_CMP_NEQ_UQ>(okd, _mm256_setzero_pd()), r);
        ss = _mm256_add_pd(ss, _mm256_mul_pd(r, r));
        big = _mm256_or_pd(big, _mm256_cmp_pd::<_CMP_GT_OQ>(_mm256_andnot_pd(abs_mask, r), tolv));
    };
    for j in (0..n).step_by(8) {
        // Lanes inside the side: all of them but in the last group (by masked loads there:
        // the other lanes +0, and not valid).
        let r = (n - j).min(8);
        let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(r as i32), lane);
        let load = |v: &[f32]| {
            let v = &v[j..j + r];
            if r == 8 {
                // SAFETY: eight f32 from a slice of eight.
                unsafe { _mm256_loadu_ps(v.as_ptr()) }
            } else {
                // SAFETY: the mask loads lanes 0 .. r only, all inside `v`.
                unsafe { _mm256_maskload_ps(v.as_ptr(), mask) }
            }
        };
        let (k, p, q) = (load(cols.k), load(cols.p), load(cols.q));
        let valid = cols.valid[j..j + r]
            .iter()
            .enumerate()
            .fold(0u64, |b, (i, &x)| b | (x as u64) << (8 * i));
        let curvature = || load(cols.curvature);
        // SAFETY: AVX2 is present (this function's feature).
        let [e, ok, u] = unsafe { points8([k, p, q], curvature, valid, j, from, along0, width2, per_profile) };
        let (lo, hi) = (
            |x: __m256| _mm256_castps256_ps128(x),
            |x: __m256| _mm256_extractf128_ps::<1>(x),
        );
        add4(lo(e), lo(ok), lo(u));
        add4(hi(e), hi(ok), hi(u));
    }
    // (l0 + l2) + (l1 + l3), as the SSE2 pairs.
    let s = _mm_add_pd(_mm256_castpd256_pd128(ss), _mm256_extractf128_pd::<1>(ss));
    let total = _mm_cvtsd_f64(_mm_add_sd(s, _mm_unpackhi_pd(s, s)));
    (total, _mm256_movemask_pd(big) != 0)
}

/// How far below its side's mean ln g a profile's must lie to count as a dip: ln(1/0.8),
/// a step 20 % fainter (well past the few per cent that shading and the cup's own
/// reflectance gradients change a step along one side).
const DIP_DEFICIT: f32 = 0.22;

/// Whether two neighbouring profiles of a side are dips: a peak whose ln g lies below the
/// side's `level` by more than max(4·σ_g/g, [`DIP_DEFICIT`]), σ_g the noise of a difference
/// (4·σ_g/g being the noise of ln g in four widths).
fn adjacent_dips(cols: &SideColumns, level: f32, sigma_g: f32) -> bool {
    // lb < level − max(4σ/g, DIP_DEFICIT), without the division: the deficit beyond
    // DIP_DEFICIT and, times g (> 0 for a peak), beyond 4σ.
    let four_sigma = 4.0 * sigma_g;
    let dip = |i: usize| {
        let deficit = level - cols.lb[i];
        (cols.valid[i] != 0) & (deficit > DIP_DEFICIT) & (deficit * cols.g[i] > four_sigma)
    };
    let n = cols.lb.len();
    #[cfg(target_arch = "x86_64")]
    {
        if crate::edges::wide_lanes() {
            // SAFETY: AVX2 is present (checked just now).
            return unsafe { adjacent_dips_avx2(cols, level, sigma_g) };
        }
    }
    // SAFETY: SSE2 is part of the x86_64 baseline.
    #[cfg(target_arch = "x86_64")]
    let (found, mut i, mut prev) = unsafe { adjacent_dips_sse2(cols, level, sigma_g) };
    #[cfg(not(target_arch = "x86_64"))]
    let (found, mut i, mut prev) = (false, 0, false);
    if found {
        return true;
    }
    while i < n {
        let d = dip(i);
        if d & prev {
            return true;
        }
        prev = d;
        i += 1;
    }
    false
}

/// [`adjacent_dips`] eight profiles at a time, the last group by masked loads (the same
/// f32 operations, so the same answer).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
fn adjacent_dips_avx2(cols: &SideColumns, level: f32, sigma_g: f32) -> bool {
    use std::arch::x86_64::*;
    let n = cols.lb.len();
    let (four_sigma, floor, levelv) = (
        _mm256_set1_ps(4.0 * sigma_g),
        _mm256_set1_ps(DIP_DEFICIT),
        _mm256_set1_ps(level),
    );
    // Lane bits of the dips among eight profiles (ln g, g and the valid bytes given).
    let dips = |lb: __m256, g: __m256, valid: u64| -> u32 {
        let deficit = _mm256_sub_ps(levelv, lb);
        let faint = _mm256_and_ps(
            _mm256_cmp_ps::<_CMP_GT_OQ>(deficit, floor),
            _mm256_cmp_ps::<_CMP_GT_OQ>(_mm256_mul_ps(deficit, g), four_sigma),
        );
        // One bit per lane: the valid bytes are 0 or 1.
        let valid = _mm_movemask_epi8(_mm_cmpgt_epi8(_mm_cvtsi64_si128(valid as i64), _mm_setzero_si128())) as u32;
        _mm256_movemask_ps(faint) as u32 & valid
    };
    // With the previous group's last lane as bit 0: two neighbours are dips.
    let mut prev = 0u32;
    let full = n / 8 * 8;
    for j in (0..full).step_by(8) {
        let load = |v: &[f32]| {
            let v: &[f32; 8] = v[j..j + 8].try_into().expect("eight lanes");
            // SAFETY: eight f32 from an array of eight.
            unsafe { _mm256_loadu_ps(v.as_ptr()) }
        };
        let valid = u64::from_le_bytes(cols.valid[j..j + 8].try_into().expect("eight bytes"));
        let d = dips(load(cols.lb), load(cols.g), valid);
        let run = d << 1 | prev;
        if run & (run >> 1) != 0 {
            return true;
        }
        prev = d >> 7 & 1;
    }
    if full < n {
        let r = n - full;
        let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(r as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
        let load = |v: &[f32]| {
            let v = &v[full..n];
            // SAFETY: the mask loads lanes 0 .. r only, all inside `v` (the others +0).
            unsafe { _mm256_maskload_ps(v.as_ptr(), mask) }
        };
        let valid = cols.valid[full..]
            .iter()
            .enumerate()
            .fold(0u64, |b, (i, &x)| b | (x as u64) << (8 * i));
        let run = dips(load(cols.lb), load(cols.g), valid) << 1 | prev;
        if run & (run >> 1) != 0 {
            return true;
        }
    }
    false
}

/// [`adjacent_dips`] four profiles at a time over the first ⌊n/4⌋·4: whether it found a pair,
/// how many profiles it looked at, and whether the last of them is a dip (the same f32
/// operations).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
fn adjacent_dips_sse2(cols: &SideColumns, level: f32, sigma_g: f32) -> (bool, usize, bool) {
    use std::arch::x86_64::*;
    let full = cols.lb.len() / 4 * 4;
    let (four_sigma, floor, levelv) = (_mm_set1_ps(4.0 * sigma_g), _mm_set1_ps(DIP_DEFICIT), _mm_set1_ps(level));
    let load = |v: &[f32], j: usize| {
        let v: &[f32; 4] = v[j..j + 4].try_into().expect("four lanes");
        // SAFETY: four f32 from an array of four.
        unsafe { _mm_loadu_ps(v.as_ptr()) }
    };
    let mut prev = 0u32;
    for j in (0..full).step_by(4) {
        let deficit = _mm_sub_ps(levelv, load(cols.lb, j));
        let faint = _mm_and_ps(
            _mm_cmpgt_ps(deficit, floor),
            _mm_cmpgt_ps(_mm_mul_ps(deficit, load(cols.g, j)), four_sigma),
        );
        let faint = _mm_movemask_ps(faint) as u32;
        let valid = u32::from_le_bytes(cols.valid[j..j + 4].try_into().expect("four bytes"));
        // One bit per lane: the valid bytes are 0 or 1.
        let valid =
            _mm_movemask_epi8(_mm_cmpgt_epi8(_mm_cvtsi32_si128(valid as i32), _mm_setzero_si128())) as u32 & 0xf;
        let dips = faint & valid;
        // With the previous group's last lane as bit 0.
        let run = dips << 1 | prev;
        if run & (run >> 1) != 0 {
            return (true, j + 4, false);
        }
        prev = dips >> 3 & 1;
    }
    (false, full, prev != 0)
}

/// The edge points of a side's slots that count, in order, to `pts` (for the robust fit).
fn side_points(
    slots: &PeakSlots,
    span: &SideSpan,
    width2: f32,
    per_profile: bool,
    along0: f32,
    pts: &mut Vec<[f32; 2]>,
) {
    let cols = SideColumns::new(slots, span);
    #[cfg(target_arch = "x86_64")]
    {
        if crate::edges::wide_lanes() {
            // SAFETY: AVX2 is present (checked just now).
            unsafe { side_points_avx2(&cols, span.from, along0, width2, per_profile, pts) };
            return;
        }
    }
    // The points that count in order, without branches: every slot up to the count is
    // written, the count only moves past those that count. (The vector keeps the capacity
    // the detector gave it, so `resize` does not allocate.)
    let (start, n) = (pts.len(), span.len);
    pts.resize(start + n, [0.0; 2]);
    let out = &mut pts[start..];
    let mut m = 0;
    for i in 0..n {
        let (e, ok) = cols.point(i, width2, per_profile);
        out[m.min(n - 1)] = [(span.from + i as i32) as f32 - along0, e];
        m += ok as usize;
    }
    pts.truncate(start + m);
}

/// For each 8-bit lane mask, the lanes that are set, in order (then lane 0 again): the
/// permutation that packs the points that count to the front of a group.
#[cfg(target_arch = "x86_64")]
static PACK_LANES: [[u32; 8]; 256] = {
    let mut t = [[0u32; 8]; 256];
    let mut bits = 0;
    while bits < 256 {
        let (mut lane, mut k) = (0, 0);
        while lane < 8 {
            if (bits >> lane) & 1 == 1 {
                t[bits][k] = lane as u32;
                k += 1;
            }
            lane += 1;
        }
        bits += 1;
    }
    t
};

/// [`side_points`] eight profiles at a time in AVX2: the points as [`side_sums_avx2`] makes
/// them (the same as [`SideColumns::point`]), those that count packed to the front of each
/// group by a permutation and stored as eight (u, v) pairs, the count moved past them.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
fn side_points_avx2(
    cols: &SideColumns,
    from: i32,
    along0: f32,
    width2: f32,
    per_profile: bool,
    pts: &mut Vec<[f32; 2]>,
) {
    use std::arch::x86_64::*;
    let n = cols.k.len();
    // Eight pairs past the last point that can count: each group stores eight.
    let start = pts.len();
    pts.resize(start + n + 8, [0.0; 2]);
    let out = &mut pts[start..];
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let mut m = 0usize;
    for j in (0..n).step_by(8) {
        let r = (n - j).min(8);
        let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(r as i32), lane);
        let load = |v: &[f32]| {
            let v = &v[j..j + r];
            // SAFETY: the mask loads lanes 0 .. r only, all inside `v` (the others +0).
            unsafe { _mm256_maskload_ps(v.as_ptr(), mask) }
        };
        let (k, p, q) = (load(cols.k), load(cols.p), load(cols.q));
        let valid = cols.valid[j..j + r]
            .iter()
            .enumerate()
            .fold(0u64, |b, (i, &x)| b | (x as u64) << (8 * i));
        let curvature = || load(cols.curvature);
        // SAFETY: AVX2 is present (this function's feature).
        let [e, ok, u] = unsafe { points8([k, p, q], curvature, valid, j, from, along0, width2, per_profile) };
        let bits = _mm256_movemask_ps(ok) as usize;
        // SAFETY: eight u32 from an entry of eight.
        let perm = unsafe { _mm256_loadu_si256(PACK_LANES[bits].as_ptr() as *const __m256i) };
        let (pu, pe) = (_mm256_permutevar8x32_ps(u, perm), _mm256_permutevar8x32_ps(e, perm));
        // (u, e) pairs: lanes 0–3 and 4–5 of each half interleaved, the halves in order.
        let (lo, hi) = (_mm256_unpacklo_ps(pu, pe), _mm256_unpackhi_ps(pu, pe));
        let first = _mm256_permute2f128_ps::<0x20>(lo, hi);
        let second = _mm256_permute2f128_ps::<0x31>(lo, hi);
        let dst: &mut [[f32; 2]; 8] = (&mut out[m..m + 8]).try_into().expect("eight pairs");
        // SAFETY: sixteen f32 into eight pairs.
        unsafe {
            _mm256_storeu_ps(dst.as_mut_ptr() as *mut f32, first);
            _mm256_storeu_ps((dst.as_mut_ptr() as *mut f32).add(8), second);
        }
        m += bits.count_ones() as usize;
    }
    pts.truncate(start + m);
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
    let per_profile = width == PeakWidth::PerProfile;
    // Per side: the curvature of its profiles, and the box centre along it.
    // The squared peak widths −1/κ of vertical and horizontal profiles.
    let width2 = kappa.map(|k| -1.0 / k);
    let side_width2 = |side: usize| width2[usize::from(side >= LEFT)];
    let along0 = |side: usize| if side < LEFT { c[0] } else { c[1] } as f32;
    let mut sums = [SideSums::default(); 4];
    let mut step = [0f32; 4];
    for (side, span) in spans.iter().enumerate() {
        let (s, lb) = side_sums(slots.of(span), span, side_width2(side), per_profile, along0(side));
        sums[side] = s;
        step[side] = lb / (s.n as usize).max(1) as f32;
    }
    // Opposite sides of a cup see the same step (shading and reflectance change little
    // across one cup); a side whose step is much fainter has something lying along it.
    if (step[TOP] - step[BOTTOM]).abs() > MAX_SIDE_STEP_LN || (step[LEFT] - step[RIGHT]).abs() > MAX_SIDE_STEP_LN {
        return Err(Rejection::EdgeContrast);
    }
    // A scratch or a particle crossing a side dims the step over a few adjacent profiles:
    // two neighbouring profiles fainter than the side's mean by 20 % (DIP_DEFICIT) and four
    // noise widths. (Isolated faint profiles, such as the last ones before a rounded
    // corner at each end, do not count.)
    let sigma_g = (noise * std::f64::consts::SQRT_2) as f32;
    for (side, span) in spans.iter().enumerate() {
        if adjacent_dips(&SideColumns::new(slots.of(span), span), step[side], sigma_g) {
            return Err(Rejection::EdgeContrast);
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
        if (sums[s].n as usize) < need[s] {
            return Err(Rejection::FewEdgePoints);
        }
    }
    let min_points = [need[0].max(2), need[1].max(2), 2, 2];
    const MIN_TOL: f64 = 0.5;
    // Mostly the sums settle the fit; or else one pass over the residuals; the robust pass
    // needs the points themselves.
    let first = fit_sums(&sums, min_points).ok_or(Rejection::FewEdgePoints)?;
    let (ss_sums, total) = (squared_residuals(&first, &sums), sums.iter().map(|s| s.n).sum::<f64>());
    let rect = match settled(first, ss_sums, total, MIN_TOL) {
        Some(rect) => rect,
        None => {
            // The residual pass only where it is likely to settle the fit: with an RMS (from
            // the sums) above a quarter of the tolerance, some residual of the ~80 is
            // almost surely beyond it, and the robust fit follows anyway. (Either way the
            // same fit results, up to the rounding of the sums.)
            let likely_settles = ss_sums <= total * (0.25 * MIN_TOL).powi(2);
            let (mut ss, mut big) = (0f64, !likely_settles);
            if likely_settles {
                for (side, span) in spans.iter().enumerate() {
                    let line = first.line(side);
                    let (width2, along0) = (side_width2(side), along0(side));
                    let (s, b) = side_residuals(slots.of(span), span, width2, per_profile, along0, line, MIN_TOL);
                    ss += s;
                    big |= b;
                }
            }
            if !big {
                RectFit {
                    rms: (ss / total.max(1.0)).sqrt(),
                    ..first
                }
            } else {
                pts.clear();
                for (side, span) in spans.iter().enumerate() {
                    let (width2, along0) = (side_width2(side), along0(side));
                    side_points(slots.of(span), span, width2, per_profile, along0, &mut pts.sides[side]);
                }
                fit_rect(pts, min_points, MIN_TOL, scratch).ok_or(Rejection::FewEdgePoints)?
            }
        }
    };
    // Outliers mean a bite, dust or a scratch on that side.
    for s in 0..4 {
        let n = sums[s].n as u32;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Slots with peaks, missing peaks, NaN offsets and vertices too far from their sample.
    fn random_slots(n: usize, seed: u32) -> PeakSlots {
        let mut state = seed;
        let mut next = |m: u32| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) % m
        };
        let mut slots = PeakSlots::with_capacity(n);
        let base = slots.extend(n);
        for i in base..base + n {
            if next(5) == 0 {
                continue; // no peak
            }
            slots.k[i] = next(12) as f32 - 6.0;
            slots.g[i] = 20.0 + next(200) as f32;
            slots.lb[i] = slots.g[i].ln();
            slots.curvature[i] = if next(7) == 0 {
                f32::NAN
            } else {
                -(next(1000) as f32) / 1000.0
            };
            slots.p[i] = if next(11) == 0 {
                f32::NAN
            } else {
                (next(2000) as f32 - 1000.0) / 1500.0
            };
            slots.q[i] = (next(200) as f32 - 100.0) / 400.0;
            slots.valid[i] = 1;
        }
        slots
    }

    #[test]
    fn dips_and_residuals_in_lanes_equal_one_by_one() {
        for round in 0..400u32 {
            let n = (round % 37) as usize;
            let slots = random_slots(n, 0xd1b5_0000 + round);
            let span = SideSpan {
                start: 0,
                len: n,
                from: -7 + (round % 11) as i32,
                queued: false,
            };
            let cols = SideColumns::new(&slots, &span);
            // Dips: one profile at a time.
            let (level, sigma_g) = (3.0 + (round % 9) as f32 * 0.4, 2.0 + (round % 5) as f32);
            // lb < level − max(4σ/g, DIP_DEFICIT), without the division: the deficit beyond it and, times
            // g (> 0 for a peak), beyond 4σ.
            let four_sigma = 4.0 * sigma_g;
            let dip = |i: usize| {
                let deficit = level - cols.lb[i];
                (cols.valid[i] != 0) & (deficit > DIP_DEFICIT) & (deficit * cols.g[i] > four_sigma)
            };
            let want = (1..n).any(|i| dip(i) && dip(i - 1));
            assert_eq!(adjacent_dips(&cols, level, sigma_g), want, "round {round}");
            // Residuals against a line.
            let per_profile = round % 2 == 0;
            let line = (0.3 - (round % 7) as f64 * 0.1, 0.01 * (round % 3) as f64);
            let tol = 0.2 + (round % 4) as f64 * 0.3;
            let (ws, wb) = side_residuals_scalar(&cols, span.from, 2.5, 1.4, per_profile, line, tol);
            let (gs, gb) = side_residuals(&slots, &span, 1.4, per_profile, 2.5, line, tol);
            assert!((gs - ws).abs() <= 1e-9 * (1.0 + ws), "round {round}: {gs} vs {ws}");
            assert_eq!(gb, wb, "round {round}");
        }
    }

    #[test]
    fn side_points_are_the_points_that_count_in_order() {
        for round in 0..500u32 {
            let n = (round % 53) as usize;
            let slots = random_slots(n, 0x9017_0000 + round);
            let span = SideSpan {
                start: 0,
                len: n,
                from: -15 + (round % 31) as i32,
                queued: false,
            };
            let per_profile = round % 2 == 0;
            let cols = SideColumns::new(&slots, &span);
            let want: Vec<[f32; 2]> = (0..n)
                .filter_map(|i| {
                    let (e, ok) = cols.point(i, 1.7, per_profile);
                    ok.then(|| [(span.from + i as i32) as f32 - 3.5, e])
                })
                .collect();
            let mut got = vec![[9.0; 2]; (round % 3) as usize];
            let before = got.clone();
            got.reserve(64);
            side_points(&slots, &span, 1.7, per_profile, 3.5, &mut got);
            assert_eq!(&got[..before.len()], &before[..], "round {round}: points before kept");
            let got = &got[before.len()..];
            assert_eq!(format!("{got:?}"), format!("{want:?}"), "round {round}");
        }
    }

    #[test]
    fn side_sums_in_lanes_equal_one_by_one() {
        for (round, n) in [0usize, 1, 3, 4, 5, 8, 9, 30, 31, 61].into_iter().enumerate() {
            let slots = random_slots(n, 0x5eed_0000 + round as u32);
            let span = SideSpan {
                start: 0,
                len: n,
                from: 40 + round as i32,
                queued: false,
            };
            for per_profile in [false, true] {
                let cols = SideColumns::new(&slots, &span);
                let (want, want_lb) = side_sums_scalar(&cols, span.from, 55.5, 1.6, per_profile);
                let (got, got_lb) = side_sums(&slots, &span, 1.6, per_profile, 55.5);
                let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + a.abs());
                assert_eq!(got.n, want.n, "n {n}");
                for (g, w) in [
                    (got.u, want.u),
                    (got.v, want.v),
                    (got.uu, want.uu),
                    (got.uv, want.uv),
                    (got.vv, want.vv),
                ] {
                    assert!(close(g, w), "n {n} per_profile {per_profile}: {g} vs {w}");
                }
                assert!(
                    (got_lb - want_lb).abs() <= 1e-4 * (1.0 + want_lb.abs()),
                    "{got_lb} vs {want_lb}"
                );
                if n > 8 {
                    assert!(want.n > 0.0 && want.n < n as f64, "some points count, some do not");
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn residuals_in_wide_lanes_equal_narrow_ones() {
        if !crate::edges::wide_lanes() {
            return;
        }
        for round in 0..600u32 {
            let n = (round % 75) as usize;
            let slots = random_slots(n, 0x7e57_0000 + round);
            let span = SideSpan {
                start: 0,
                len: n,
                from: -20 + (round % 41) as i32,
                queued: false,
            };
            let cols = SideColumns::new(&slots, &span);
            let line = (0.2 - (round % 9) as f64 * 0.05, 0.003 * (round % 5) as f64);
            let tol = 0.1 + (round % 6) as f64 * 0.2;
            for per_profile in [false, true] {
                // SAFETY: SSE2 is part of the x86_64 baseline; AVX2 is present.
                let (narrow, wide) = unsafe {
                    (
                        side_residuals_sse2(&cols, span.from, 17.5, 1.6, per_profile, line, tol),
                        side_residuals_avx2(&cols, span.from, 17.5, 1.6, per_profile, line, tol),
                    )
                };
                assert_eq!(
                    format!("{narrow:?}"),
                    format!("{wide:?}"),
                    "round {round} n {n} per_profile {per_profile}"
                );
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn side_sums_in_wide_lanes_equal_narrow_ones() {
        if !crate::edges::wide_lanes() {
            return;
        }
        for round in 0..600u32 {
            let n = (round % 75) as usize;
            let mut slots = random_slots(n, 0xa5a5_0000 + round);
            // ln g with all its bits, so that any change of the order of the f32 sums shows.
            for i in 0..n {
                slots.lb[i] = 1.0 + (slots.g[i] * 0.731).sin().abs() * 5.137;
            }
            let span = SideSpan {
                start: 0,
                len: n,
                from: -20 + (round % 41) as i32,
                queued: false,
            };
            let cols = SideColumns::new(&slots, &span);
            for per_profile in [false, true] {
                // SAFETY: SSE2 is part of the x86_64 baseline; AVX2 is present.
                let (narrow, wide) = unsafe {
                    (
                        side_sums_sse2(&cols, span.from, 17.5, 1.6, per_profile),
                        side_sums_avx2(&cols, span.from, 17.5, 1.6, per_profile),
                    )
                };
                assert_eq!(
                    format!("{narrow:?}"),
                    format!("{wide:?}"),
                    "round {round} n {n} per_profile {per_profile}"
                );
            }
        }
    }
}
