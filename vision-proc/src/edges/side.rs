//! The sides of cups, eight profiles at a time: the columns of a long side (the top or
//! bottom of a cup) or the rows of a short one. The nine samples around the box edge of
//! each profile are brought into lanes, their differences taken, the peak picked without
//! branches and its sample computed in SIMD lanes (SSE2 on x86_64, the profile-by-profile
//! search elsewhere), with the results of [`super::Profile::peak_sample`] bit for bit.

use super::{LnTable, PeakSlots};

/// Profiles handled together.
const LANES: usize = 8;

/// The marker of a difference outside the frame.
#[cfg(target_arch = "x86_64")]
const NONE: i16 = i16::MIN;

/// Where a side's peaks are kept: within [`MAX_DRIFT`] px of the box edge `edge`, and
/// stored relative to `origin` (the cup's box centre across the side).
#[derive(Debug, Clone, Copy)]
pub struct SideFrame {
    pub edge: f32,
    pub origin: f32,
}

/// Largest distance of a side's gradient peak from the box edge, px.
pub const MAX_DRIFT: f32 = 2.0;

/// Stores four lanes of a group at `out[o..o + 4]`: `ok` is the lanes' peak tests (all
/// ones where passed), `kf` the peak rows, `edge` and `origin` the lanes' [`SideFrame`]s. A lane is valid when it passed, lies within
/// [`MAX_DRIFT`] of the edge and is one of the group's first `m` (`lane0` is the first
/// lane's index in the group).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
#[inline]
#[allow(clippy::too_many_arguments)]
fn store4(
    out: &Lanes,
    o: usize,
    ok: std::arch::x86_64::__m128,
    kf: std::arch::x86_64::__m128,
    [g, lb, curv, p, q]: [std::arch::x86_64::__m128; 5],
    [edge, origin]: [std::arch::x86_64::__m128; 2],
    lane0: usize,
    m: usize,
) {
    use std::arch::x86_64::*;
    assert!(o + 4 <= out.len, "slot {o} past the lanes");
    // |k − edge| ≤ MAX_DRIFT, as (k − edge).abs() > MAX_DRIFT is false (NaN-free here).
    let dk = _mm_sub_ps(kf, edge);
    let near = _mm_cmple_ps(_mm_andnot_ps(_mm_set1_ps(-0.0), dk), _mm_set1_ps(MAX_DRIFT));
    let passed = _mm_movemask_ps(_mm_and_ps(ok, near)) as u32;
    // The group's first m lanes only.
    let bits = passed & ((1u32 << m.saturating_sub(lane0).min(4)) - 1);
    // One byte (0 or 1) per lane bit.
    let bytes = (bits & 1) | (bits & 2) << 7 | (bits & 4) << 14 | (bits & 8) << 21;
    // SAFETY: o + 4 ≤ len (asserted above), and every array of `out` holds `len` slots.
    unsafe {
        std::ptr::write_unaligned(out.valid.add(o) as *mut u32, bytes);
        _mm_storeu_ps(out.k.add(o), _mm_sub_ps(kf, origin));
        _mm_storeu_ps(out.g.add(o), g);
        _mm_storeu_ps(out.lb.add(o), lb);
        _mm_storeu_ps(out.curvature.add(o), curv);
        _mm_storeu_ps(out.p.add(o), p);
        _mm_storeu_ps(out.q.add(o), q);
    }
}

/// What the lanes of a group may not share: the position c − 3 of their first difference
/// (i32, lanes 0..4 and 4..8), their [`SideFrame`]s, and (for `SIGN` = [`MIXED`]) which of
/// them look for a falling step (all ones in that i16 lane).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct LaneFrames {
    base: [std::arch::x86_64::__m128i; 2],
    edge: [std::arch::x86_64::__m128; 2],
    origin: [std::arch::x86_64::__m128; 2],
    neg: std::arch::x86_64::__m128i,
}

#[cfg(target_arch = "x86_64")]
impl LaneFrames {
    /// The same for every lane.
    #[target_feature(enable = "sse2")]
    fn uniform(c: isize, frame: SideFrame) -> Self {
        use std::arch::x86_64::*;
        let base = _mm_set1_epi32((c - 3) as i32);
        Self {
            base: [base; 2],
            edge: [_mm_set1_ps(frame.edge); 2],
            origin: [_mm_set1_ps(frame.origin); 2],
            neg: _mm_setzero_si128(),
        }
    }
}

/// The step's sign of a group: rising, falling, or per lane.
const RISING: u8 = 0;
const FALLING: u8 = 1;
#[cfg(target_arch = "x86_64")]
const MIXED: u8 = 2;

/// Raw pointers to the arrays of a [`PeakSlots`], each `len` long, for the stores of the
/// SIMD kernels (one bounds check a group instead of one a vector). Only made by
/// [`PeakSlots::lanes`], and only used while that borrow lasts.
#[cfg(target_arch = "x86_64")]
pub(crate) struct Lanes {
    pub(super) k: *mut f32,
    pub(super) g: *mut f32,
    pub(super) lb: *mut f32,
    pub(super) curvature: *mut f32,
    pub(super) p: *mut f32,
    pub(super) q: *mut f32,
    pub(super) valid: *mut u8,
    pub(super) len: usize,
}

/// Pixels `row[..m]` (m ≤ 8) as a little-endian word, zero past m.
#[inline(always)]
fn load8(row: &[u8]) -> u64 {
    if row.len() >= LANES {
        u64::from_le_bytes(row[..LANES].try_into().expect("8 bytes"))
    } else {
        let mut b = [0u8; LANES];
        b[..row.len()].copy_from_slice(row);
        u64::from_le_bytes(b)
    }
}

/// One group of up to [`LANES`] profiles at `out[at..at + m]`. Byte i of `words[j]` is
/// sample j (at c − 4 + j) of profile i; `present[j]` says whether sample j is inside the
/// frame (the same for every profile of a side). The peak is searched among c − 2 ..= c + 2
/// and the R differences on each side of it are kept (R = 1 across a long side, 2 across a
/// short one), as [`super::Profile::peak_sample`] with reach R.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn group<const R: usize, const ALL: bool>(
    words: &[u64; 9],
    present: &[bool; 9],
    neg: bool,
    min_g: i16,
    c: isize,
    ln: &LnTable,
    m: usize,
    out: &Lanes,
    at: usize,
    frame: SideFrame,
) {
    // SAFETY: SSE2 is part of the x86_64 baseline, so the target feature is always present.
    unsafe {
        use std::arch::x86_64::*;
        let r: [__m128i; 9] =
            std::array::from_fn(|j| _mm_unpacklo_epi8(_mm_cvtsi64_si128(words[j] as i64), _mm_setzero_si128()));
        let lanes = LaneFrames::uniform(c, frame);
        if neg {
            group_sse2::<R, FALLING, ALL>(&r, present, min_g, lanes, ln, m, out, at)
        } else {
            group_sse2::<R, RISING, ALL>(&r, present, min_g, lanes, ln, m, out, at)
        }
    }
}

/// [`group`] in SSE2 lanes, the step's sign fixed at compile time: the differences
/// g[0..7] at c − 3 ..= c + 3, the first largest of g[1..=5] with the differences around it
/// (missing ones past g[0..7]), the peak tests, and the arithmetic of [`PeakSample::new`]
/// (the same IEEE operations, so the same results), stored as whole vectors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
#[inline]
#[allow(clippy::too_many_arguments)]
fn group_sse2<const R: usize, const SIGN: u8, const ALL: bool>(
    r: &[std::arch::x86_64::__m128i; 9],
    present: &[bool; 9],
    min_g: i16,
    lanes: LaneFrames,
    ln: &LnTable,
    m: usize,
    out: &Lanes,
    at: usize,
) {
    use std::arch::x86_64::*;
    // Value-only intrinsics (no memory access) are safe inside this SSE2 function; the
    // stores are the unaligned ones into arrays of the right size.
    let zero = _mm_setzero_si128();
    let none = _mm_set1_epi16(NONE);
    // A difference with a sample outside the frame is missing.
    let g: [__m128i; 7] = std::array::from_fn(|j| {
        if !(ALL || present[j] && present[j + 2]) {
            none
        } else if SIGN == FALLING {
            _mm_sub_epi16(r[j], r[j + 2])
        } else if SIGN == RISING {
            _mm_sub_epi16(r[j + 2], r[j])
        } else {
            // d or −d by lane: (d ⊕ m) − m with m all ones where falling.
            let d = _mm_sub_epi16(r[j + 2], r[j]);
            _mm_sub_epi16(_mm_xor_si128(d, lanes.neg), lanes.neg)
        }
    });
    // Difference at index −1 ..= 7 (outside 0..7: missing); nb[i] is the one at offset
    // i − 2 from the peak, and only those within R are used.
    let at_g = |i: isize| if (0..7).contains(&i) { g[i as usize] } else { none };
    let used = |i: usize| i.abs_diff(2) <= R;
    let mut best = g[1];
    let mut kk = _mm_set1_epi16(1);
    let mut nb: [__m128i; 5] = std::array::from_fn(|i| at_g(i as isize - 1));
    for j in 2..=5isize {
        let take = _mm_cmpgt_epi16(g[j as usize], best);
        let blend = |t: __m128i, f: __m128i| _mm_or_si128(_mm_and_si128(take, t), _mm_andnot_si128(take, f));
        best = blend(g[j as usize], best);
        kk = blend(_mm_set1_epi16(j as i16), kk);
        for (i, v) in nb.iter_mut().enumerate() {
            if used(i) {
                *v = blend(at_g(j - 2 + i as isize), *v);
            }
        }
    }
    // Rejected: best < min_g, or a neighbour above it.
    let bad = _mm_or_si128(
        _mm_cmpgt_epi16(_mm_set1_epi16(min_g), best),
        _mm_or_si128(_mm_cmpgt_epi16(nb[1], best), _mm_cmpgt_epi16(nb[3], best)),
    );
    // Passed: the complement of `bad`, widened to 32-bit lanes for the float halves.
    let ok = _mm_andnot_si128(bad, _mm_set1_epi16(-1));
    let okh = [_mm_unpacklo_epi16(ok, ok), _mm_unpackhi_epi16(ok, ok)];
    // The differences as grey levels 0 ..= 510 (a missing one, i16::MIN, becomes 0), and
    // their logarithms; unused neighbours stay +0. (Loops rather than array maps, which
    // the compiler keeps out of line here.)
    let clamp = |v: __m128i| _mm_min_epi16(_mm_max_epi16(v, zero), _mm_set1_epi16(510));
    let mut gv = [zero; 5];
    let mut lns = [[0f32; LANES]; 5];
    for j in 0..5 {
        if !used(j) {
            continue;
        }
        gv[j] = clamp(nb[j]);
        let mut w = [0u16; LANES];
        // SAFETY: `w` holds 16 bytes.
        unsafe { _mm_storeu_si128(w.as_mut_ptr() as *mut __m128i, gv[j]) };
        for i in 0..LANES {
            lns[j][i] = ln.ln(w[i]);
        }
    }
    // Peak positions c − 3 + kk as i32 then f32 (exact: frames are below 2²⁴ px).
    for h in 0..2 {
        let half = |v: __m128i| {
            if h == 0 {
                _mm_unpacklo_epi16(v, zero)
            } else {
                _mm_unpackhi_epi16(v, zero)
            }
        };
        let f: [__m128; 5] = std::array::from_fn(|j| _mm_cvtepi32_ps(half(gv[j])));
        // SAFETY: four f32 from arrays of eight.
        let l: [__m128; 5] = std::array::from_fn(|j| unsafe { _mm_loadu_ps(lns[j][4 * h..].as_ptr()) });
        let [curv, p, q] = reach2_terms4(f, l);
        let kf = _mm_cvtepi32_ps(_mm_add_epi32(lanes.base[h], half(kk)));
        store4(
            out,
            at + 4 * h,
            _mm_castsi128_ps(okh[h]),
            kf,
            [f[2], l[2], curv, p, q],
            [lanes.edge[h], lanes.origin[h]],
            4 * h,
            m,
        );
    }
}

/// Portable form of [`group`]: per profile, the scalar search over the present samples.
#[cfg(not(target_arch = "x86_64"))]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn group<const R: usize, const ALL: bool>(
    words: &[u64; 9],
    present: &[bool; 9],
    neg: bool,
    min_g: i16,
    c: isize,
    ln: &LnTable,
    m: usize,
    out: &mut PeakSlots,
    at: usize,
    frame: SideFrame,
) {
    for i in 0..LANES {
        out.valid[at + i] = 0;
    }
    // The present samples are one stretch j0 ..= j1 (the frame cuts the nine at one end).
    let Some(j0) = present.iter().position(|&p| p) else {
        return;
    };
    let j1 = 8 - present.iter().rev().position(|&p| p).unwrap_or(0);
    for i in 0..m {
        let px: [u8; 9] = std::array::from_fn(|j| (words[j] >> (8 * i)) as u8);
        let profile = super::Profile {
            px: &px[j0..=j1],
            base: 0,
            step: 1,
            len: j1 - j0 + 1,
            pair: false,
        };
        let sign = if neg { -1 } else { 1 };
        if let Some(mut p) = profile.peak_sample((4 - j0) as f32, sign, min_g as i32, R, ln) {
            p.k += (c - 4 + j0 as isize) as f32;
            if (p.k - frame.edge).abs() <= MAX_DRIFT {
                p.k -= frame.origin;
                out.set(at + i, &p);
            }
        }
    }
}

/// The curvature, p and q of [`PeakSample::new`] with reach 2 for four lanes of
/// differences `f` (offsets −2 ..= 2) and their logarithms `l`. With the outer two lanes
/// +0 it is reach 1 ([`PeakSample::new1`]): every term they add is an exact +0 (all w and
/// w·ln g are ≥ +0), so the sums are the reach-1 sums bit for bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
#[inline]
fn reach2_terms4(
    f: [std::arch::x86_64::__m128; 5],
    l: [std::arch::x86_64::__m128; 5],
) -> [std::arch::x86_64::__m128; 3] {
    use std::arch::x86_64::*;
    // Value-only intrinsics (no memory access): safe inside this SSE2 function.
    let w: [__m128; 5] = std::array::from_fn(|j| _mm_mul_ps(f[j], f[j]));
    let c = _mm_set1_ps;
    let (add, sub, mul) = (
        |a, b| _mm_add_ps(a, b),
        |a, b| _mm_sub_ps(a, b),
        |a, b| _mm_mul_ps(a, b),
    );
    let sw = add(add(add(add(w[0], w[1]), w[2]), w[3]), w[4]);
    let si = add(mul(c(2.0), sub(w[4], w[0])), sub(w[3], w[1]));
    let sii = add(mul(c(4.0), add(w[4], w[0])), add(w[3], w[1]));
    let siii = add(mul(c(8.0), sub(w[4], w[0])), sub(w[3], w[1]));
    let wl: [__m128; 5] = std::array::from_fn(|j| mul(w[j], l[j]));
    let swl = add(add(add(wl[0], wl[4]), add(wl[1], wl[3])), wl[2]);
    let swil = add(mul(c(2.0), sub(wl[4], wl[0])), sub(wl[3], wl[1]));
    let nan = c(f32::NAN);
    let zero = _mm_setzero_ps();
    let blend = |m, t, e| _mm_or_ps(_mm_and_ps(m, t), _mm_andnot_ps(m, e));
    // g1 > 0 && g3 > 0 (as floats, exactly the same test).
    let both = _mm_and_ps(_mm_cmpgt_ps(f[1], zero), _mm_cmpgt_ps(f[3], zero));
    let curv = blend(both, add(sub(l[1], mul(c(2.0), l[2])), l[3]), nan);
    let den = sub(mul(sw, sii), mul(si, si));
    let ok = _mm_cmpgt_ps(den, mul(mul(c(1e-6), sw), sw));
    let inv = _mm_div_ps(c(1.0), den);
    let p = blend(ok, mul(sub(mul(sw, swil), mul(si, swl)), inv), nan);
    let q = blend(ok, mul(mul(c(0.5), sub(mul(sw, siii), mul(si, sii))), inv), nan);
    [curv, p, q]
}

/// The gradient peaks of a horizontal side (the top or bottom of a cup) for the columns
/// `x0 .. x0 + n` of a `width × height` frame, each searched within ±2 rows of row `c`,
/// with the ±1 neighbours of the peak (as [`super::Profile::peak_sample`] with reach 1, and
/// the same results), into slots `base .. base + n` of `out` (which [`PeakSlots::extend`]
/// made), eight columns at a time.
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn long_side_peaks(
    px: &[u8],
    width: usize,
    height: usize,
    x0: usize,
    n: usize,
    c: isize,
    sign: i32,
    min_gradient: i32,
    ln: &LnTable,
    out: &mut PeakSlots,
    base: usize,
    frame: SideFrame,
) {
    long_side_peaks_in(
        px,
        width,
        height,
        x0,
        n,
        c,
        sign,
        min_gradient,
        ln,
        out,
        base,
        frame,
        simd(),
    )
}

/// [`long_side_peaks`] with the kernels of `simd` at most (which must not be above what
/// [`simd`] detected).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn long_side_peaks_in(
    px: &[u8],
    width: usize,
    height: usize,
    x0: usize,
    n: usize,
    c: isize,
    sign: i32,
    min_gradient: i32,
    ln: &LnTable,
    out: &mut PeakSlots,
    base: usize,
    frame: SideFrame,
    simd: Simd,
) {
    // Never above what the CPU has.
    let simd = simd.min(self::simd());
    let n = n.min(width.saturating_sub(x0));
    let min_g = min_gradient.max(1) as i16;
    let neg = sign < 0;
    // Rows c − 4 ..= c + 4 inside the frame (the same for every column).
    let present: [bool; 9] = std::array::from_fn(|j| (0..height as isize).contains(&(c - 4 + j as isize)));
    // With all nine rows inside, and the last word of the last row too, loads need no
    // per-word checks.
    let unchecked = present.iter().all(|&p| p) && (c as usize + 4) * width + x0 + n.next_multiple_of(LANES) <= px.len();
    #[cfg(target_arch = "x86_64")]
    let out = &out.lanes();
    let mut x = 0;
    // Thirty-two columns at a time with AVX-512, sixteen with AVX2, where every load of
    // that width stays inside.
    #[cfg(target_arch = "x86_64")]
    {
        let last_row = (0..9).rev().find(|&j| present[j]).map(|j| c - 4 + j as isize);
        let fits = |g: usize| last_row.is_some_and(|r| r as usize * width + x0 + n.next_multiple_of(g) <= px.len());
        let all = present.iter().all(|&p| p);
        // Where sample j's row of the columns from x starts, if inside the frame.
        let rows = |x: usize| -> [Option<usize>; 9] {
            std::array::from_fn(|j| present[j].then(|| (c - 4 + j as isize) as usize * width + x0 + x))
        };
        if simd >= Simd::Avx512 && fits(WIDEST) {
            while x < n {
                let m = (n - x).min(WIDEST);
                let rows = rows(x);
                // SAFETY: AVX-512 F/BW/VL and AVX2 are present (`simd`); the 32-byte loads
                // from the present rows end by (last row)·width + x0 + ⌈n⌉₃₂ ≤ px.len(); the
                // stores go to slots base + x .. base + x + 32 ≤ len (the slack of
                // `PeakSlots`).
                unsafe {
                    match (neg, all) {
                        (true, true) => {
                            long_group_avx512::<true, true>(px, &rows, min_g, c, ln, m, out, base + x, frame)
                        }
                        (false, true) => {
                            long_group_avx512::<false, true>(px, &rows, min_g, c, ln, m, out, base + x, frame)
                        }
                        (true, false) => {
                            long_group_avx512::<true, false>(px, &rows, min_g, c, ln, m, out, base + x, frame)
                        }
                        (false, false) => {
                            long_group_avx512::<false, false>(px, &rows, min_g, c, ln, m, out, base + x, frame)
                        }
                    }
                };
                x += m;
            }
            return;
        }
        if simd >= Simd::Avx2 && fits(WIDE) {
            while x < n {
                let m = (n - x).min(WIDE);
                let rows = rows(x);
                // SAFETY: AVX2 is present (`simd`); the 16-byte loads from the present rows
                // end by (last row)·width + x0 + ⌈n⌉₁₆ ≤ px.len(); the stores go to slots
                // base + x .. base + x + 16 ≤ len (the slack of `PeakSlots`).
                unsafe {
                    match (neg, all) {
                        (true, true) => long_group_avx2::<true, true>(px, &rows, min_g, c, ln, m, out, base + x, frame),
                        (false, true) => {
                            long_group_avx2::<false, true>(px, &rows, min_g, c, ln, m, out, base + x, frame)
                        }
                        (true, false) => {
                            long_group_avx2::<true, false>(px, &rows, min_g, c, ln, m, out, base + x, frame)
                        }
                        (false, false) => {
                            long_group_avx2::<false, false>(px, &rows, min_g, c, ln, m, out, base + x, frame)
                        }
                    }
                };
                x += m;
            }
            return;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    while x < n {
        let m = (n - x).min(LANES);
        // Word j: the eight pixels of row c − 4 + j from column x0 + x.
        let start = |j: usize| (c + j as isize - 4) as usize * width + x0 + x;
        if unchecked {
            let words: [u64; 9] = std::array::from_fn(|j| {
                let i = start(j);
                debug_assert!(i + LANES <= px.len());
                // SAFETY: i + 8 ≤ (c + 4)·width + x0 + ⌈n⌉₈ ≤ px.len() (checked above).
                unsafe { std::ptr::read_unaligned(px.as_ptr().add(i) as *const u64) }
            });
            group::<1, true>(&words, &present, neg, min_g, c, ln, m, out, base + x, frame);
        } else {
            let words: [u64; 9] = std::array::from_fn(|j| {
                if present[j] {
                    let i = start(j);
                    load8(&px[i..(i + LANES).min(px.len())])
                } else {
                    0
                }
            });
            group::<1, false>(&words, &present, neg, min_g, c, ln, m, out, base + x, frame);
        }
        x += m;
    }
}

/// Profiles of the wide kernels (AVX2).
#[cfg(target_arch = "x86_64")]
const WIDE: usize = 16;

/// Columns of the widest kernel (AVX-512, the long sides).
#[cfg(target_arch = "x86_64")]
const WIDEST: usize = 32;

/// [`long_group_avx2`] for 32 columns in AVX-512: the same operations lane by lane, in the
/// same order, so the same results bit for bit (the blends by mask registers instead of
/// byte masks).
///
/// # Safety
/// AVX-512 F, BW and VL and AVX2 must be present; `start + 32 ≤ px.len()` for every
/// `Some(start)` of `rows`; slots `o .. o + 32` of `out` are inside its arrays.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt,avx512f,avx512bw,avx512vl")]
#[allow(clippy::too_many_arguments)]
unsafe fn long_group_avx512<const NEG: bool, const ALL: bool>(
    px: &[u8],
    rows: &[Option<usize>; 9],
    min_g: i16,
    c: isize,
    ln: &LnTable,
    m: usize,
    out: &Lanes,
    o: usize,
    frame: SideFrame,
) {
    use std::arch::x86_64::*;
    assert!(o + WIDEST <= out.len, "slot {o} past the lanes");
    debug_assert!(m <= WIDEST);
    // SAFETY (loads): start + 32 ≤ px.len() for every present row (the caller's contract).
    let r: [__m512i; 9] = std::array::from_fn(|j| match rows[j] {
        Some(start) => unsafe {
            debug_assert!(start + WIDEST <= px.len());
            _mm512_cvtepu8_epi16(_mm256_loadu_si256(px.as_ptr().add(start) as *const __m256i))
        },
        None => _mm512_setzero_si512(),
    });
    let none = _mm512_set1_epi16(NONE);
    // The differences at c − 3 ..= c + 3 of the step's sign; missing where a sample is
    // outside the frame.
    let g: [__m512i; 7] = std::array::from_fn(|j| {
        if !(ALL || rows[j].is_some() && rows[j + 2].is_some()) {
            none
        } else if NEG {
            _mm512_sub_epi16(r[j], r[j + 2])
        } else {
            _mm512_sub_epi16(r[j + 2], r[j])
        }
    });
    // The first largest of g[1..=5], and its neighbours (reach 1).
    let mut best = g[1];
    let mut kk = _mm512_set1_epi16(1);
    let (mut below, mut above) = (g[0], g[2]);
    for j in 2..=5usize {
        let take = _mm512_cmpgt_epi16_mask(g[j], best);
        best = _mm512_mask_blend_epi16(take, best, g[j]);
        kk = _mm512_mask_blend_epi16(take, kk, _mm512_set1_epi16(j as i16));
        below = _mm512_mask_blend_epi16(take, below, g[j - 1]);
        above = _mm512_mask_blend_epi16(take, above, g[j + 1]);
    }
    let bad = _mm512_cmpgt_epi16_mask(_mm512_set1_epi16(min_g), best)
        | _mm512_cmpgt_epi16_mask(below, best)
        | _mm512_cmpgt_epi16_mask(above, best);
    let ok: u32 = !bad;
    // Grey levels 0 ..= 510 (a missing difference becomes 0).
    let clamp = |v: __m512i| _mm512_min_epi16(_mm512_max_epi16(v, _mm512_setzero_si512()), _mm512_set1_epi16(510));
    let gv = [clamp(below), clamp(best), clamp(above)];
    let table = ln.0.as_ptr();
    let lanes = if m >= WIDEST { u32::MAX } else { (1u32 << m) - 1 };
    let base = _mm512_set1_epi32((c - 3) as i32);
    let (edge, origin) = (_mm512_set1_ps(frame.edge), _mm512_set1_ps(frame.origin));
    for h in 0..2 {
        let half = |v: __m512i| {
            if h == 0 {
                _mm512_cvtepu16_epi32(_mm512_castsi512_si256(v))
            } else {
                _mm512_cvtepu16_epi32(_mm512_extracti64x4_epi64::<1>(v))
            }
        };
        let idx = gv.map(half);
        let f = idx.map(|i| _mm512_cvtepi32_ps(i));
        // SAFETY: every index is in 0 ..= 510, inside the table of 512.
        let l = idx.map(|i| unsafe { _mm512_i32gather_ps::<4>(i, table) });
        let [curv, p, q] = reach1_terms16(f, l);
        let kf = _mm512_cvtepi32_ps(_mm512_add_epi32(base, half(kk)));
        // Passed, and within MAX_DRIFT of the box edge.
        let dk = _mm512_sub_ps(kf, edge);
        let near = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(_mm512_abs_ps(dk), _mm512_set1_ps(MAX_DRIFT));
        let bits = near & ((ok & lanes) >> (16 * h)) as u16;
        let s = o + 16 * h;
        // SAFETY: s + 16 ≤ o + 32 ≤ len (asserted above), and every array holds len slots.
        unsafe {
            _mm_storeu_si128(
                out.valid.add(s) as *mut __m128i,
                _mm_maskz_mov_epi8(bits, _mm_set1_epi8(1)),
            );
            _mm512_storeu_ps(out.k.add(s), _mm512_sub_ps(kf, origin));
            _mm512_storeu_ps(out.g.add(s), f[1]);
            _mm512_storeu_ps(out.lb.add(s), l[1]);
            _mm512_storeu_ps(out.curvature.add(s), curv);
            _mm512_storeu_ps(out.p.add(s), p);
            _mm512_storeu_ps(out.q.add(s), q);
        }
    }
}

/// [`reach1_terms8`] for sixteen lanes in AVX-512 (the same operations in the same order).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt,avx512f,avx512bw,avx512vl")]
#[inline]
fn reach1_terms16(
    f: [std::arch::x86_64::__m512; 3],
    l: [std::arch::x86_64::__m512; 3],
) -> [std::arch::x86_64::__m512; 3] {
    use std::arch::x86_64::*;
    let c = _mm512_set1_ps;
    let (add, sub, mul) = (
        |a, b| _mm512_add_ps(a, b),
        |a, b| _mm512_sub_ps(a, b),
        |a, b| _mm512_mul_ps(a, b),
    );
    let w = f.map(|v| mul(v, v));
    let sw = add(add(w[0], w[1]), w[2]);
    let si = sub(w[2], w[0]);
    let sii = add(w[2], w[0]);
    let wl = [mul(w[0], l[0]), mul(w[1], l[1]), mul(w[2], l[2])];
    let swl = add(add(wl[0], wl[2]), wl[1]);
    let swil = sub(wl[2], wl[0]);
    let nan = c(f32::NAN);
    let zero = _mm512_setzero_ps();
    let both = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(f[0], zero) & _mm512_cmp_ps_mask::<_CMP_GT_OQ>(f[2], zero);
    let curv = _mm512_mask_blend_ps(both, nan, add(sub(l[0], mul(c(2.0), l[1])), l[2]));
    let den = sub(mul(sw, sii), mul(si, si));
    let ok = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(den, mul(mul(c(1e-6), sw), sw));
    let inv = _mm512_div_ps(c(1.0), den);
    let p = _mm512_mask_blend_ps(ok, nan, mul(sub(mul(sw, swil), mul(si, swl)), inv));
    // Σwi³ = Σwi at reach 1.
    let q = _mm512_mask_blend_ps(ok, nan, mul(mul(c(0.5), sub(mul(sw, si), mul(si, sii))), inv));
    [curv, p, q]
}

/// The vector instructions a kernel may use, in increasing order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Simd {
    /// SSE2 on x86_64 (its baseline), scalar code elsewhere.
    Narrow,
    Avx2,
    /// AVX2 with AVX-512 F, BW and VL: the long sides' columns 32 at a time (the other
    /// kernels stay at AVX2).
    Avx512,
}

/// The kernels in use: what this CPU has, capped by the environment variable
/// `VISION_SIMD` (`sse2` or `avx2`; to compare the kernels on one machine, or to rule the
/// wide ones out). Found once, then a load.
#[inline]
pub fn simd() -> Simd {
    static LEVEL: std::sync::OnceLock<Simd> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        // (Any other value, or none: what the CPU has.)
        let cap = match std::env::var("VISION_SIMD").map(|v| v.to_ascii_lowercase()).as_deref() {
            Ok("sse2") => Simd::Narrow,
            Ok("avx2") => Simd::Avx2,
            _ => Simd::Avx512,
        };
        detected_simd().min(cap)
    })
}

/// What this CPU has.
fn detected_simd() -> Simd {
    #[cfg(target_arch = "x86_64")]
    {
        // AVX2 with the bit instructions that come with it on every CPU that has it (the
        // x86-64-v3 level without FMA): the wide kernels are compiled for all of them.
        if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("bmi1")
            && std::arch::is_x86_feature_detected!("bmi2")
            && std::arch::is_x86_feature_detected!("lzcnt")
            && std::arch::is_x86_feature_detected!("popcnt")
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw")
                && std::arch::is_x86_feature_detected!("avx512vl")
            {
                Simd::Avx512
            } else {
                Simd::Avx2
            }
        } else {
            Simd::Narrow
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Simd::Narrow
    }
}

/// Whether this CPU has the wide kernels' instructions (AVX2 at least).
#[inline]
pub fn wide_lanes() -> bool {
    simd() >= Simd::Avx2
}

/// Byte i of entry b is bit i of b: eight lane bits as eight `valid` bytes.
#[cfg(target_arch = "x86_64")]
const BYTES_OF_BITS: [u64; 256] = {
    let mut t = [0u64; 256];
    let mut b = 0;
    while b < 256 {
        let mut i = 0;
        while i < 8 {
            if (b >> i) & 1 == 1 {
                t[b] |= 1 << (8 * i);
            }
            i += 1;
        }
        b += 1;
    }
    t
};

/// [`group`] for sixteen columns of a long side (reach 1, one sign), in AVX2: sample j of
/// column i is pixel `rows[j] + i`, missing where `rows[j]` is `None` (`ALL`: none is).
///
/// # Safety
/// AVX2 must be present; `start + 16 ≤ px.len()` for every `Some(start)` of `rows`;
/// slots `o .. o + 16` of `out` are inside its arrays.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
#[allow(clippy::too_many_arguments)]
unsafe fn long_group_avx2<const NEG: bool, const ALL: bool>(
    px: &[u8],
    rows: &[Option<usize>; 9],
    min_g: i16,
    c: isize,
    ln: &LnTable,
    m: usize,
    out: &Lanes,
    o: usize,
    frame: SideFrame,
) {
    use std::arch::x86_64::*;
    // SAFETY (loads): start + 16 ≤ px.len() for every present row (the caller's contract).
    let r: [__m256i; 9] = std::array::from_fn(|j| match rows[j] {
        Some(start) => unsafe {
            debug_assert!(start + WIDE <= px.len());
            _mm256_cvtepu8_epi16(_mm_loadu_si128(px.as_ptr().add(start) as *const __m128i))
        },
        None => _mm256_setzero_si256(),
    });
    let present: [bool; 9] = std::array::from_fn(|j| rows[j].is_some());
    let base = _mm256_set1_epi32((c - 3) as i32);
    let frames = WideFrames {
        base: [base; 2],
        edge: [_mm256_set1_ps(frame.edge); 2],
        origin: [_mm256_set1_ps(frame.origin); 2],
        neg: _mm256_setzero_si256(),
    };
    // SAFETY: AVX2 is present, and the slots are inside `out` (the caller's contract).
    unsafe {
        if NEG {
            group_avx2::<1, FALLING, ALL>(&r, &present, min_g, frames, ln, m, out, o)
        } else {
            group_avx2::<1, RISING, ALL>(&r, &present, min_g, frames, ln, m, out, o)
        }
    }
}

/// Sample j (pixel `starts[i] + j`, j < 9) of sixteen rows i in the i16 lanes of vector j:
/// two 8 × 16 byte transposes, widened.
///
/// # Safety
/// AVX2 must be present; every `starts[i] + 16 ≤ px.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn rows_16x9_avx2(px: &[u8], starts: &[usize; WIDE]) -> [std::arch::x86_64::__m256i; 9] {
    use std::arch::x86_64::*;
    let (a, b) = (
        starts[..LANES].try_into().expect("eight rows"),
        starts[LANES..].try_into().expect("eight rows"),
    );
    // SAFETY: 16 readable bytes from every start (the caller's contract).
    let (wa, wb) = unsafe { (transpose_8x9_sse2(px, a), transpose_8x9_sse2(px, b)) };
    std::array::from_fn(|j| _mm256_cvtepu8_epi16(_mm_set_epi64x(wb[j] as i64, wa[j] as i64)))
}

/// Sixteen rows of one short side in AVX2, into slots `o .. o + 16`: `starts[i]` is the
/// index of pixel c − 4 of row i, `present[j]` whether column c − 4 + j is inside the
/// frame (the samples that are not are not used).
///
/// # Safety
/// AVX2 must be present; every `starts[i] + 16 ≤ px.len()`; the slots are inside `out`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
#[allow(clippy::too_many_arguments)]
unsafe fn short_side_avx2(
    px: &[u8],
    starts: &[usize; WIDE],
    present: &[bool; 9],
    neg: bool,
    min_g: i16,
    c: usize,
    ln: &LnTable,
    m: usize,
    out: &Lanes,
    o: usize,
    frame: SideFrame,
) {
    use std::arch::x86_64::*;
    // SAFETY: 16 readable bytes from every start (the caller's contract).
    let r = unsafe { rows_16x9_avx2(px, starts) };
    let base = _mm256_set1_epi32(c as i32 - 3);
    let frames = WideFrames {
        base: [base; 2],
        edge: [_mm256_set1_ps(frame.edge); 2],
        origin: [_mm256_set1_ps(frame.origin); 2],
        neg: _mm256_setzero_si256(),
    };
    // SAFETY: AVX2 is present and the slots are inside `out` (the caller's contract).
    unsafe {
        if neg {
            group_avx2::<2, FALLING, false>(&r, present, min_g, frames, ln, m, out, o)
        } else {
            group_avx2::<2, RISING, false>(&r, present, min_g, frames, ln, m, out, o)
        }
    }
}

/// Sixteen queued rows (any sides, signs and frames) in AVX2, into slots `o .. o + 16`.
///
/// # Safety
/// AVX2 must be present; for every row, `y·width + c − 4 + 16 ≤ px.len()` and c ≥ 4; the
/// slots are inside `out`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn short_rows_avx2(
    px: &[u8],
    width: usize,
    group: &[ShortRow; WIDE],
    min_g: i16,
    ln: &LnTable,
    out: &Lanes,
    o: usize,
) {
    use std::arch::x86_64::*;
    let starts: [usize; WIDE] = std::array::from_fn(|k| group[k].y as usize * width + group[k].c as usize - 4);
    // SAFETY: 16 readable bytes from every start (the caller's contract).
    let r = unsafe { rows_16x9_avx2(px, &starts) };
    let i32s = |h: usize, v: fn(&ShortRow) -> i32| {
        let g = &group[8 * h..8 * h + 8];
        _mm256_setr_epi32(
            v(&g[0]),
            v(&g[1]),
            v(&g[2]),
            v(&g[3]),
            v(&g[4]),
            v(&g[5]),
            v(&g[6]),
            v(&g[7]),
        )
    };
    let f32s = |h: usize, v: fn(&ShortRow) -> f32| {
        let g = &group[8 * h..8 * h + 8];
        _mm256_setr_ps(
            v(&g[0]),
            v(&g[1]),
            v(&g[2]),
            v(&g[3]),
            v(&g[4]),
            v(&g[5]),
            v(&g[6]),
            v(&g[7]),
        )
    };
    let n = |k: usize| -(group[k].falling as i16);
    let frames = WideFrames {
        base: [i32s(0, |r| r.c as i32 - 3), i32s(1, |r| r.c as i32 - 3)],
        edge: [f32s(0, |r| r.frame.edge), f32s(1, |r| r.frame.edge)],
        origin: [f32s(0, |r| r.frame.origin), f32s(1, |r| r.frame.origin)],
        neg: _mm256_setr_epi16(
            n(0),
            n(1),
            n(2),
            n(3),
            n(4),
            n(5),
            n(6),
            n(7),
            n(8),
            n(9),
            n(10),
            n(11),
            n(12),
            n(13),
            n(14),
            n(15),
        ),
    };
    // SAFETY: AVX2 is present and the slots are inside `out` (the caller's contract).
    unsafe { group_avx2::<2, MIXED, true>(&r, &[true; 9], min_g, frames, ln, WIDE, out, o) }
}

/// [`LaneFrames`] for sixteen lanes: the i32 bases and the side frames of lanes 0..8 and
/// 8..16, and the falling lanes (all ones in that i16 lane, for [`MIXED`]).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct WideFrames {
    base: [std::arch::x86_64::__m256i; 2],
    edge: [std::arch::x86_64::__m256; 2],
    origin: [std::arch::x86_64::__m256; 2],
    neg: std::arch::x86_64::__m256i,
}

/// [`group_sse2`] for sixteen profiles in AVX2 (`r[j]`: sample j of every profile as i16
/// lanes; `present[j]`: inside the frame, for all profiles): per lane the same IEEE
/// operations, so the same results bit for bit; the logarithms come by gathers.
///
/// # Safety
/// AVX2 must be present; slots `o .. o + 16` of `out` are inside its arrays.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
#[allow(clippy::too_many_arguments)]
unsafe fn group_avx2<const R: usize, const SIGN: u8, const ALL: bool>(
    r: &[std::arch::x86_64::__m256i; 9],
    present: &[bool; 9],
    min_g: i16,
    frames: WideFrames,
    ln: &LnTable,
    m: usize,
    out: &Lanes,
    o: usize,
) {
    use std::arch::x86_64::*;
    assert!(o + WIDE <= out.len, "slot {o} past the lanes");
    let none = _mm256_set1_epi16(NONE);
    // The differences at c − 3 ..= c + 3 of the step's sign; missing where a sample is
    // outside the frame.
    let g: [__m256i; 7] = std::array::from_fn(|j| {
        if !(ALL || present[j] && present[j + 2]) {
            none
        } else if SIGN == FALLING {
            _mm256_sub_epi16(r[j], r[j + 2])
        } else if SIGN == RISING {
            _mm256_sub_epi16(r[j + 2], r[j])
        } else {
            let d = _mm256_sub_epi16(r[j + 2], r[j]);
            _mm256_sub_epi16(_mm256_xor_si256(d, frames.neg), frames.neg)
        }
    });
    // The first largest of g[1..=5]; nb[i] the difference at offset i − 2 from it
    // (missing outside g[0..7]), only those within R used.
    let at_g = |i: isize| if (0..7).contains(&i) { g[i as usize] } else { none };
    let used = |i: usize| i.abs_diff(2) <= R;
    let mut best = g[1];
    let mut kk = _mm256_set1_epi16(1);
    let mut nb: [__m256i; 5] = std::array::from_fn(|i| at_g(i as isize - 1));
    for j in 2..=5isize {
        let take = _mm256_cmpgt_epi16(g[j as usize], best);
        best = _mm256_blendv_epi8(best, g[j as usize], take);
        kk = _mm256_blendv_epi8(kk, _mm256_set1_epi16(j as i16), take);
        for (i, v) in nb.iter_mut().enumerate() {
            if used(i) && i != 2 {
                *v = _mm256_blendv_epi8(*v, at_g(j - 2 + i as isize), take);
            }
        }
    }
    nb[2] = best;
    let bad = _mm256_or_si256(
        _mm256_cmpgt_epi16(_mm256_set1_epi16(min_g), best),
        _mm256_or_si256(_mm256_cmpgt_epi16(nb[1], best), _mm256_cmpgt_epi16(nb[3], best)),
    );
    let ok16 = _mm256_andnot_si256(bad, _mm256_set1_epi16(-1));
    // Grey levels 0 ..= 510 (a missing difference becomes 0); unused neighbours +0.
    let clamp = |v: __m256i| _mm256_min_epi16(_mm256_max_epi16(v, _mm256_setzero_si256()), _mm256_set1_epi16(510));
    let gv: [__m256i; 5] = std::array::from_fn(|j| if used(j) { clamp(nb[j]) } else { _mm256_setzero_si256() });
    let table = ln.0.as_ptr();
    let lanes_lo = (1u32 << m.min(8)) - 1;
    let lanes_hi = (1u32 << m.saturating_sub(8)) - 1;
    for h in 0..2 {
        let half = |v: __m256i| {
            if h == 0 {
                _mm256_cvtepu16_epi32(_mm256_castsi256_si128(v))
            } else {
                _mm256_cvtepu16_epi32(_mm256_extracti128_si256::<1>(v))
            }
        };
        let idx: [__m256i; 5] = std::array::from_fn(|j| if used(j) { half(gv[j]) } else { _mm256_setzero_si256() });
        let f: [__m256; 5] = std::array::from_fn(|j| {
            if used(j) {
                _mm256_cvtepi32_ps(idx[j])
            } else {
                _mm256_setzero_ps()
            }
        });
        // SAFETY: every index is in 0 ..= 510, inside the table of 512.
        let l: [__m256; 5] = std::array::from_fn(|j| {
            if used(j) {
                unsafe { _mm256_i32gather_ps::<4>(table, idx[j]) }
            } else {
                _mm256_setzero_ps()
            }
        });
        let [curv, p, q] = if R == 1 {
            reach1_terms8([f[1], f[2], f[3]], [l[1], l[2], l[3]])
        } else {
            reach2_terms8(f, l)
        };
        let kf = _mm256_cvtepi32_ps(_mm256_add_epi32(frames.base[h], half(kk)));
        // Passed (sign-extended: all ones), and within MAX_DRIFT of the box edge.
        let passed = if h == 0 {
            _mm256_cvtepi16_epi32(_mm256_castsi256_si128(ok16))
        } else {
            _mm256_cvtepi16_epi32(_mm256_extracti128_si256::<1>(ok16))
        };
        let dk = _mm256_sub_ps(kf, frames.edge[h]);
        let near = _mm256_cmp_ps::<_CMP_LE_OQ>(_mm256_andnot_ps(_mm256_set1_ps(-0.0), dk), _mm256_set1_ps(MAX_DRIFT));
        let bits = _mm256_movemask_ps(_mm256_and_ps(_mm256_castsi256_ps(passed), near)) as u32
            & if h == 0 { lanes_lo } else { lanes_hi };
        let s = o + 8 * h;
        // SAFETY: s + 8 ≤ o + 16 ≤ len (asserted above), and every array holds len slots.
        unsafe {
            std::ptr::write_unaligned(out.valid.add(s) as *mut u64, BYTES_OF_BITS[bits as usize]);
            _mm256_storeu_ps(out.k.add(s), _mm256_sub_ps(kf, frames.origin[h]));
            _mm256_storeu_ps(out.g.add(s), f[2]);
            _mm256_storeu_ps(out.lb.add(s), l[2]);
            _mm256_storeu_ps(out.curvature.add(s), curv);
            _mm256_storeu_ps(out.p.add(s), p);
            _mm256_storeu_ps(out.q.add(s), q);
        }
    }
}

/// [`reach2_terms8`] with the outer two differences +0 (reach 1), without their terms:
/// each is an exact +0 there (every w and w·ln g is ≥ +0, and x + (+0) = x, (+0)·k = +0),
/// so the sums, and so the results, are the same bit for bit (as [`PeakSample::new1`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
#[inline]
fn reach1_terms8(
    f: [std::arch::x86_64::__m256; 3],
    l: [std::arch::x86_64::__m256; 3],
) -> [std::arch::x86_64::__m256; 3] {
    use std::arch::x86_64::*;
    let c = _mm256_set1_ps;
    let (add, sub, mul) = (
        |a, b| _mm256_add_ps(a, b),
        |a, b| _mm256_sub_ps(a, b),
        |a, b| _mm256_mul_ps(a, b),
    );
    let w = f.map(|v| mul(v, v));
    let sw = add(add(w[0], w[1]), w[2]);
    let si = sub(w[2], w[0]);
    let sii = add(w[2], w[0]);
    let wl = [mul(w[0], l[0]), mul(w[1], l[1]), mul(w[2], l[2])];
    let swl = add(add(wl[0], wl[2]), wl[1]);
    let swil = sub(wl[2], wl[0]);
    let nan = c(f32::NAN);
    let zero = _mm256_setzero_ps();
    let both = _mm256_and_ps(
        _mm256_cmp_ps::<_CMP_GT_OQ>(f[0], zero),
        _mm256_cmp_ps::<_CMP_GT_OQ>(f[2], zero),
    );
    let curv = _mm256_blendv_ps(nan, add(sub(l[0], mul(c(2.0), l[1])), l[2]), both);
    let den = sub(mul(sw, sii), mul(si, si));
    let ok = _mm256_cmp_ps::<_CMP_GT_OQ>(den, mul(mul(c(1e-6), sw), sw));
    let inv = _mm256_div_ps(c(1.0), den);
    let p = _mm256_blendv_ps(nan, mul(sub(mul(sw, swil), mul(si, swl)), inv), ok);
    // Σwi³ = Σwi at reach 1.
    let q = _mm256_blendv_ps(nan, mul(mul(c(0.5), sub(mul(sw, si), mul(si, sii))), inv), ok);
    [curv, p, q]
}

/// [`reach2_terms4`] for eight lanes in AVX (the same operations in the same order).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
#[inline]
fn reach2_terms8(
    f: [std::arch::x86_64::__m256; 5],
    l: [std::arch::x86_64::__m256; 5],
) -> [std::arch::x86_64::__m256; 3] {
    use std::arch::x86_64::*;
    let w: [__m256; 5] = std::array::from_fn(|j| _mm256_mul_ps(f[j], f[j]));
    let c = _mm256_set1_ps;
    let (add, sub, mul) = (
        |a, b| _mm256_add_ps(a, b),
        |a, b| _mm256_sub_ps(a, b),
        |a, b| _mm256_mul_ps(a, b),
    );
    let sw = add(add(add(add(w[0], w[1]), w[2]), w[3]), w[4]);
    let si = add(mul(c(2.0), sub(w[4], w[0])), sub(w[3], w[1]));
    let sii = add(mul(c(4.0), add(w[4], w[0])), add(w[3], w[1]));
    let siii = add(mul(c(8.0), sub(w[4], w[0])), sub(w[3], w[1]));
    let wl: [__m256; 5] = std::array::from_fn(|j| mul(w[j], l[j]));
    let swl = add(add(add(wl[0], wl[4]), add(wl[1], wl[3])), wl[2]);
    let swil = add(mul(c(2.0), sub(wl[4], wl[0])), sub(wl[3], wl[1]));
    let nan = c(f32::NAN);
    let zero = _mm256_setzero_ps();
    // g1 > 0 && g3 > 0 (as floats, exactly the same test).
    let both = _mm256_and_ps(
        _mm256_cmp_ps::<_CMP_GT_OQ>(f[1], zero),
        _mm256_cmp_ps::<_CMP_GT_OQ>(f[3], zero),
    );
    let curv = _mm256_blendv_ps(nan, add(sub(l[1], mul(c(2.0), l[2])), l[3]), both);
    let den = sub(mul(sw, sii), mul(si, si));
    let ok = _mm256_cmp_ps::<_CMP_GT_OQ>(den, mul(mul(c(1e-6), sw), sw));
    let inv = _mm256_div_ps(c(1.0), den);
    let p = _mm256_blendv_ps(nan, mul(sub(mul(sw, swil), mul(si, swl)), inv), ok);
    let q = _mm256_blendv_ps(nan, mul(mul(c(0.5), sub(mul(sw, siii), mul(si, sii))), inv), ok);
    [curv, p, q]
}

/// The gradient peaks of a vertical side (the left or right of a cup) for the rows
/// `y0 .. y0 + n` of a frame `width` px wide, each searched within ±2 columns of column
/// `c`, with the ±2 neighbours of the peak (as [`super::Profile::peak_sample`] with reach 2,
/// and the same results, also where columns c − 4 ..= c + 4 leave the frame), into slots
/// `base .. base + n` of `out`. Eight rows at a time: the nine pixels c − 4 ..= c + 4 of
/// each row are brought into lanes (an 8 × 16 byte transpose on x86_64), then handled as
/// the long sides' columns.
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn short_side_peaks(
    px: &[u8],
    width: usize,
    y0: usize,
    n: usize,
    c: usize,
    sign: i32,
    min_gradient: i32,
    ln: &LnTable,
    out: &mut PeakSlots,
    base: usize,
    frame: SideFrame,
) {
    short_side_peaks_in(px, width, y0, n, c, sign, min_gradient, ln, out, base, frame, simd())
}

/// [`short_side_peaks`] with the kernels of `simd` at most.
#[allow(clippy::too_many_arguments)]
#[inline]
pub(super) fn short_side_peaks_in(
    px: &[u8],
    width: usize,
    y0: usize,
    n: usize,
    c: usize,
    sign: i32,
    min_gradient: i32,
    ln: &LnTable,
    out: &mut PeakSlots,
    base: usize,
    frame: SideFrame,
    simd: Simd,
) {
    // Never above what the CPU has.
    #[cfg(target_arch = "x86_64")]
    let simd = simd.min(self::simd());
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    let min_g = min_gradient.max(1) as i16;
    let neg = sign < 0;
    // Columns c − 4 ..= c + 4 inside the frame (the same for every row).
    let present: [bool; 9] = std::array::from_fn(|j| (0..width as isize).contains(&(c as isize - 4 + j as isize)));
    #[cfg(target_arch = "x86_64")]
    let out = &out.lanes();
    let mut y = 0;
    #[cfg(target_arch = "x86_64")]
    let wide = simd >= Simd::Avx2;
    while y < n {
        // Sixteen rows at a time in AVX2, where more than eight are left.
        #[cfg(target_arch = "x86_64")]
        if wide && n - y > LANES {
            let m = (n - y).min(WIDE);
            let start = |i: usize| (y0 + y + i) * width + c;
            if start(0) >= 4 && start(m - 1) + 12 <= px.len() {
                // Lanes past m repeat the first row (their results are not kept).
                let starts: [usize; WIDE] = std::array::from_fn(|i| start(if i < m { i } else { 0 }) - 4);
                // SAFETY: AVX2 is present; every start + 16 ≤ px.len() (the rows increase,
                // and the last one was checked); slots base + y .. base + y + 16 are inside
                // `out` (the slack).
                unsafe { short_side_avx2(px, &starts, &present, neg, min_g, c, ln, m, out, base + y, frame) };
                y += m;
                continue;
            }
        }
        let m = (n - y).min(LANES);
        // Word j holds pixel c − 4 + j of rows y0 + y + i in byte i.
        let start = |i: usize| (y0 + y + i) * width + c;
        // The 16 bytes from c − 4 of every row, where they are inside the pixels (past the
        // frame's left or right edge they belong to the row before or after: the missing
        // samples, which the kernel does not use).
        #[cfg(target_arch = "x86_64")]
        let words = if start(0) >= 4 && start(m - 1) + 12 <= px.len() {
            // Lanes past m repeat the first row (their results are not kept).
            let starts: [usize; LANES] = std::array::from_fn(|i| start(if i < m { i } else { 0 }) - 4);
            // SAFETY: SSE2 is part of the x86_64 baseline; every start + 16 ≤ px.len()
            // (the rows increase, and the last one was checked).
            unsafe { transpose_8x9_sse2(px, &starts) }
        } else {
            gather_8x9(px, m, &present, start)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let words = gather_8x9(px, m, &present, start);
        group::<2, false>(&words, &present, neg, min_g, c as isize, ln, m, out, base + y, frame);
        y += m;
    }
}

/// One row across a short side, for [`short_rows_peaks`].
#[derive(Debug, Clone, Copy)]
pub struct ShortRow {
    /// The row, and the column c around which its peak is searched.
    pub y: u32,
    pub c: u32,
    /// A falling step (the right side of a bright cup, the left of a dark one).
    pub falling: bool,
    pub frame: SideFrame,
}

/// The gradient peaks of `rows` (of any sides and cups) into slots `base + i` of `out`, as
/// [`short_side_peaks`] would give them one row at a time (the same results bit for bit),
/// eight rows at a time whatever side they belong to: the short sides of a cup have only
/// about ten rows, which would leave most lanes of a second group of eight empty.
#[allow(clippy::too_many_arguments)]
pub fn short_rows_peaks(
    px: &[u8],
    width: usize,
    rows: &[ShortRow],
    min_gradient: i32,
    ln: &LnTable,
    out: &mut PeakSlots,
    base: usize,
) {
    short_rows_peaks_in(px, width, rows, min_gradient, ln, out, base, simd())
}

/// [`short_rows_peaks`] with the kernels of `simd` at most (which must not be above what
/// [`simd`] detected).
#[allow(clippy::too_many_arguments)]
pub(super) fn short_rows_peaks_in(
    px: &[u8],
    width: usize,
    rows: &[ShortRow],
    min_gradient: i32,
    ln: &LnTable,
    out: &mut PeakSlots,
    base: usize,
    simd: Simd,
) {
    // Never above what the CPU has.
    let simd = simd.min(self::simd());
    let one = |out: &mut PeakSlots, i: usize| {
        let r = rows[i];
        let sign = if r.falling { -1 } else { 1 };
        short_side_peaks(
            px,
            width,
            r.y as usize,
            1,
            r.c as usize,
            sign,
            min_gradient,
            ln,
            out,
            base + i,
            r.frame,
        );
    };
    #[cfg(target_arch = "x86_64")]
    {
        let min_g = min_gradient.max(1) as i16;
        let mut i = 0;
        // Sixteen rows at a time where the CPU has AVX2 (as many as fill whole groups and
        // lie inside; the rest eight at a time).
        let inside = |r: &ShortRow| {
            let (c, y) = (r.c as usize, r.y as usize);
            c >= 4 && c + 4 < width && y * width + c + 12 <= px.len()
        };
        if simd >= Simd::Avx2 {
            while i + WIDE <= rows.len() {
                let group: &[ShortRow; WIDE] = rows[i..i + WIDE].try_into().expect("sixteen rows");
                if !group.iter().all(inside) {
                    break;
                }
                // SAFETY: AVX2 is present; every start + 16 ≤ px.len() (checked above); the
                // slots base + i .. base + i + 16 are inside `out` (one per row, and the
                // slack).
                unsafe { short_rows_avx2(px, width, group, min_g, ln, &out.lanes(), base + i) };
                i += WIDE;
            }
        }
        while i < rows.len() {
            let group = &rows[i..(i + LANES).min(rows.len())];
            let m = group.len();
            // Columns c − 4 ..= c + 4 inside the frame, and 16 bytes from c − 4 inside the
            // pixels, for every row of the group; otherwise one row at a time.
            if !group.iter().all(inside) {
                for k in i..i + m {
                    one(out, k);
                }
                i += m;
                continue;
            }
            // Lanes past m repeat the first row (their results are not kept).
            let lane = |k: usize| group[if k < m { k } else { 0 }];
            let starts: [usize; LANES] = std::array::from_fn(|k| {
                let r = lane(k);
                r.y as usize * width + r.c as usize - 4
            });
            // SAFETY: SSE2 is part of the x86_64 baseline; every start + 16 ≤ px.len()
            // (checked above).
            unsafe {
                use std::arch::x86_64::*;
                let words = transpose_8x9_sse2(px, &starts);
                let r: [__m128i; 9] =
                    std::array::from_fn(|j| _mm_unpacklo_epi8(_mm_cvtsi64_si128(words[j] as i64), _mm_setzero_si128()));
                let f = |k: usize, v: fn(&ShortRow) -> f32| -> __m128 {
                    _mm_setr_ps(v(&lane(k)), v(&lane(k + 1)), v(&lane(k + 2)), v(&lane(k + 3)))
                };
                let b = |k: usize| (lane(k).c as i32) - 3;
                let lanes = LaneFrames {
                    base: [
                        _mm_setr_epi32(b(0), b(1), b(2), b(3)),
                        _mm_setr_epi32(b(4), b(5), b(6), b(7)),
                    ],
                    edge: [f(0, |r| r.frame.edge), f(4, |r| r.frame.edge)],
                    origin: [f(0, |r| r.frame.origin), f(4, |r| r.frame.origin)],
                    neg: {
                        let n = |k: usize| -(lane(k).falling as i16);
                        _mm_setr_epi16(n(0), n(1), n(2), n(3), n(4), n(5), n(6), n(7))
                    },
                };
                group_sse2::<2, MIXED, true>(&r, &[true; 9], min_g, lanes, ln, m, &out.lanes(), base + i);
            }
            i += m;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    for i in 0..rows.len() {
        one(out, i);
    }
}

/// The pixels c − 4 + j (j < 9, where `present`) of the rows i < m, `start(i)` being the
/// index of pixel c of row i, as words: byte i of word j is pixel j of row i (zero for rows
/// past m and for missing pixels).
#[inline(always)]
fn gather_8x9(px: &[u8], m: usize, present: &[bool; 9], start: impl Fn(usize) -> usize) -> [u64; 9] {
    let mut cols = [0u64; 9];
    for i in 0..m {
        let s = start(i);
        for (j, w) in cols.iter_mut().enumerate() {
            if present[j] {
                *w |= (px[s + j - 4] as u64) << (8 * i);
            }
        }
    }
    cols
}

/// [`gather_8x9`] for eight rows by an 8 × 16 byte transpose in SSE2 unpacks.
///
/// # Safety
/// Every `starts[i] + 16 ≤ px.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
unsafe fn transpose_8x9_sse2(px: &[u8], starts: &[usize; LANES]) -> [u64; 9] {
    use std::arch::x86_64::*;
    // SAFETY: the caller guarantees 16 readable bytes from every start.
    let r: [__m128i; 8] =
        std::array::from_fn(|i| unsafe { _mm_loadu_si128(px.as_ptr().add(starts[i]) as *const __m128i) });
    // Bytes 0..8 of row pairs interleaved, then pairs of pairs, then quads: word j of the
    // results is byte j of all eight rows.
    let a: [__m128i; 4] = std::array::from_fn(|k| _mm_unpacklo_epi8(r[2 * k], r[2 * k + 1]));
    let b = [
        _mm_unpacklo_epi16(a[0], a[1]),
        _mm_unpackhi_epi16(a[0], a[1]),
        _mm_unpacklo_epi16(a[2], a[3]),
        _mm_unpackhi_epi16(a[2], a[3]),
    ];
    let q = [
        _mm_unpacklo_epi32(b[0], b[2]),
        _mm_unpackhi_epi32(b[0], b[2]),
        _mm_unpacklo_epi32(b[1], b[3]),
        _mm_unpackhi_epi32(b[1], b[3]),
    ];
    // Byte 8 of every row: the high halves, the same way, first word only.
    let ah: [__m128i; 4] = std::array::from_fn(|k| _mm_unpackhi_epi8(r[2 * k], r[2 * k + 1]));
    let b8 = _mm_unpacklo_epi32(_mm_unpacklo_epi16(ah[0], ah[1]), _mm_unpacklo_epi16(ah[2], ah[3]));
    let lo = |v: __m128i| _mm_cvtsi128_si64(v) as u64;
    let hi = |v: __m128i| _mm_cvtsi128_si64(_mm_unpackhi_epi64(v, v)) as u64;
    [
        lo(q[0]),
        hi(q[0]),
        lo(q[1]),
        hi(q[1]),
        lo(q[2]),
        hi(q[2]),
        lo(q[3]),
        hi(q[3]),
        lo(b8),
    ]
}

/// Test access to the reach-2 arithmetic of the kernels: g, ln g, curvature, p and q of
/// four peaks from their differences at offsets −2 ..= 2.
#[cfg(all(test, target_arch = "x86_64"))]
pub(super) fn peak_parts4(g: [[u16; 5]; 4], ln: &LnTable) -> [[f32; 4]; 5] {
    // SAFETY: SSE2 is part of the x86_64 baseline.
    unsafe { peak_parts4_sse2(g, ln) }
}

#[cfg(all(test, target_arch = "x86_64"))]
#[target_feature(enable = "sse2")]
fn peak_parts4_sse2(g: [[u16; 5]; 4], ln: &LnTable) -> [[f32; 4]; 5] {
    use std::arch::x86_64::*;
    // Value-only intrinsics (no memory access): safe inside this SSE2 function.
    let f: [__m128; 5] = std::array::from_fn(|j| {
        _mm_cvtepi32_ps(_mm_setr_epi32(
            g[0][j] as i32,
            g[1][j] as i32,
            g[2][j] as i32,
            g[3][j] as i32,
        ))
    });
    let l: [__m128; 5] =
        std::array::from_fn(|j| _mm_setr_ps(ln.ln(g[0][j]), ln.ln(g[1][j]), ln.ln(g[2][j]), ln.ln(g[3][j])));
    let [curv, p, q] = reach2_terms4(f, l);
    [lanes4(f[2]), lanes4(l[2]), lanes4(curv), lanes4(p), lanes4(q)]
}

/// [`peak_parts4`] for eight peaks in AVX2 ([`reach2_terms8`], or [`reach1_terms8`] on
/// the middle three differences for `reach` 1).
///
/// # Safety
/// AVX2 must be present.
#[cfg(all(test, target_arch = "x86_64"))]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
pub(super) unsafe fn peak_parts8(g: [[u16; 5]; 8], ln: &LnTable, reach: usize) -> [[f32; 8]; 5] {
    use std::arch::x86_64::*;
    let f: [__m256; 5] = std::array::from_fn(|j| {
        let v: [f32; 8] = std::array::from_fn(|i| g[i][j] as f32);
        // SAFETY: eight f32 from an array of eight.
        unsafe { _mm256_loadu_ps(v.as_ptr()) }
    });
    let l: [__m256; 5] = std::array::from_fn(|j| {
        let v: [f32; 8] = std::array::from_fn(|i| ln.ln(g[i][j]));
        // SAFETY: eight f32 from an array of eight.
        unsafe { _mm256_loadu_ps(v.as_ptr()) }
    });
    let [curv, p, q] = if reach == 1 {
        reach1_terms8([f[1], f[2], f[3]], [l[1], l[2], l[3]])
    } else {
        reach2_terms8(f, l)
    };
    let lanes = |v: __m256| {
        let mut out = [0f32; 8];
        // SAFETY: eight f32 into an array of eight.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) };
        out
    };
    [lanes(f[2]), lanes(l[2]), lanes(curv), lanes(p), lanes(q)]
}

/// The four lanes of a vector.
#[cfg(all(test, target_arch = "x86_64"))]
#[target_feature(enable = "sse2")]
fn lanes4(v: std::arch::x86_64::__m128) -> [f32; 4] {
    use std::arch::x86_64::*;
    // Value-only intrinsics (no memory access): safe inside this SSE2 function.
    let lo = _mm_cvtsi128_si64(_mm_castps_si128(v)) as u64;
    let hi = _mm_cvtsi128_si64(_mm_castps_si128(_mm_movehl_ps(v, v))) as u64;
    [
        f32::from_bits(lo as u32),
        f32::from_bits((lo >> 32) as u32),
        f32::from_bits(hi as u32),
        f32::from_bits((hi >> 32) as u32),
    ]
}
