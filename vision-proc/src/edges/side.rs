//! The long sides of cups, a group of columns at a time: row differences and the peak
//! selection in SIMD lanes (SSE2 on x86_64, the same steps in scalar code elsewhere).

use super::{LnTable, PeakSample};

/// Columns handled together by the peak selection of [`long_side_peaks`].
const LANES: usize = 8;

/// The marker of a difference outside the frame.
const NONE: i16 = i16::MIN;

/// The peak selection of one group of [`LANES`] columns: the largest of the differences
/// g[1..=5] (the first on ties), its index and its two neighbours.
struct Selected {
    best: [i16; LANES],
    kk: [i16; LANES],
    below: [i16; LANES],
    above: [i16; LANES],
    /// Bit i set where lane i passes the peak tests (at least `min_g`, a local maximum).
    valid: u32,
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

/// Differences at rows c − 3 ..= c + 3 for the group, 8 i16 lanes packed per row as
/// words of the 8 bytes of rows c − 4 ..= c + 4 (`None` for rows outside the frame).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn select_group(rows: &[Option<u64>; 9], neg: bool, min_g: i16) -> Selected {
    // SAFETY: SSE2 is part of the x86_64 baseline, so the target feature is always present.
    unsafe { select_group_sse2(rows, neg, min_g) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
#[inline]
fn select_group_sse2(rows: &[Option<u64>; 9], neg: bool, min_g: i16) -> Selected {
    use std::arch::x86_64::*;
    // Value-only intrinsics (no memory access): safe inside this SSE2 function.
    let zero = _mm_setzero_si128();
    let none = _mm_set1_epi16(NONE);
    let r: [Option<__m128i>; 9] =
        std::array::from_fn(|j| rows[j].map(|w| _mm_unpacklo_epi8(_mm_cvtsi64_si128(w as i64), zero)));
    let g: [__m128i; 7] = std::array::from_fn(|j| match (r[j], r[j + 2]) {
        (Some(u), Some(v)) => {
            if neg {
                _mm_sub_epi16(u, v)
            } else {
                _mm_sub_epi16(v, u)
            }
        }
        _ => none,
    });
    let mut best = g[1];
    let mut kk = _mm_set1_epi16(1);
    let mut below = g[0];
    let mut above = g[2];
    for j in 2..=5 {
        let take = _mm_cmpgt_epi16(g[j], best);
        let blend = |t: __m128i, f: __m128i| _mm_or_si128(_mm_and_si128(take, t), _mm_andnot_si128(take, f));
        best = blend(g[j], best);
        kk = blend(_mm_set1_epi16(j as i16), kk);
        below = blend(g[j - 1], below);
        above = blend(g[j + 1], above);
    }
    // Rejected: best < min_g, below > best or above > best.
    let bad = _mm_or_si128(
        _mm_cmpgt_epi16(_mm_set1_epi16(min_g), best),
        _mm_or_si128(_mm_cmpgt_epi16(below, best), _mm_cmpgt_epi16(above, best)),
    );
    // One bit per i16 lane: the even bytes of the byte mask.
    let m = !_mm_movemask_epi8(bad) as u32 & 0xffff;
    let mut valid = 0u32;
    for i in 0..LANES {
        valid |= ((m >> (2 * i)) & 1) << i;
    }
    let store = |v: __m128i| -> [i16; LANES] {
        let lo = _mm_cvtsi128_si64(v) as u64;
        let hi = _mm_cvtsi128_si64(_mm_unpackhi_epi64(v, v)) as u64;
        std::array::from_fn(|i| {
            let w = if i < 4 { lo } else { hi };
            (w >> (16 * (i % 4))) as u16 as i16
        })
    };
    Selected {
        best: store(best),
        kk: store(kk),
        below: store(below),
        above: store(above),
        valid,
    }
}

/// Portable form of the SSE2 group selection.
#[cfg(not(target_arch = "x86_64"))]
#[inline(always)]
fn select_group(rows: &[Option<u64>; 9], neg: bool, min_g: i16) -> Selected {
    let px = |j: usize, i: usize| rows[j].map(|w| (w >> (8 * i)) as u8 as i16);
    let g: [[i16; LANES]; 7] = std::array::from_fn(|j| {
        std::array::from_fn(|i| match (px(j, i), px(j + 2, i)) {
            (Some(u), Some(v)) => {
                if neg {
                    u - v
                } else {
                    v - u
                }
            }
            _ => NONE,
        })
    });
    let mut s = Selected {
        best: g[1],
        kk: [1; LANES],
        below: g[0],
        above: g[2],
        valid: 0,
    };
    for j in 2..=5 {
        for i in 0..LANES {
            let take = g[j][i] > s.best[i];
            s.best[i] = if take { g[j][i] } else { s.best[i] };
            s.kk[i] = if take { j as i16 } else { s.kk[i] };
            s.below[i] = if take { g[j - 1][i] } else { s.below[i] };
            s.above[i] = if take { g[j + 1][i] } else { s.above[i] };
        }
    }
    for i in 0..LANES {
        let b = s.best[i];
        if !(b < min_g || s.below[i] > b || s.above[i] > b) {
            s.valid |= 1 << i;
        }
    }
    s
}

/// The peak samples of the lanes of one group into `out` (up to [`LANES`] columns).
#[cfg(not(target_arch = "x86_64"))]
#[inline(always)]
fn emit_group(s: &Selected, c: isize, ln: &LnTable, m: usize, emit: &mut impl FnMut(usize, PeakSample)) {
    for i in 0..m {
        if s.valid >> i & 1 != 0 {
            let k = (c + s.kk[i] as isize - 3) as f32;
            let g = |v: i16| v.clamp(0, 510) as u16;
            emit(i, PeakSample::new1(k, g(s.best[i]), g(s.below[i]), g(s.above[i]), ln));
        }
    }
}

/// The peak samples of the lanes of one group into `out` (up to [`LANES`] columns), the
/// arithmetic of [`PeakSample::new1`] four lanes at a time (the same IEEE operations, so
/// the same results).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn emit_group(s: &Selected, c: isize, ln: &LnTable, m: usize, emit: &mut impl FnMut(usize, PeakSample)) {
    let valid = s.valid & ((1u32 << m) - 1);
    if valid == 0 {
        return;
    }
    let g = |v: &[i16; LANES]| v.map(|v| v.clamp(0, 510) as u16);
    let (g1, g2, g3) = (g(&s.below), g(&s.best), g(&s.above));
    let mut parts = [[0f32; LANES]; 5];
    for h in 0..2 {
        let q = |v: &[u16; LANES]| -> [u16; 4] { std::array::from_fn(|i| v[4 * h + i]) };
        // SAFETY: SSE2 is part of the x86_64 baseline, so the target feature is always present.
        let r = unsafe { peak_parts4_sse2(q(&g1), q(&g2), q(&g3), ln) };
        for (p, r) in parts.iter_mut().zip(r) {
            p[4 * h..4 * h + 4].copy_from_slice(&r);
        }
    }
    let [gv, lb, curvature, p, q] = parts;
    for i in 0..m {
        if valid >> i & 1 != 0 {
            let p = PeakSample {
                k: (c + s.kk[i] as isize - 3) as f32,
                g: gv[i],
                lb: lb[i],
                curvature: curvature[i],
                p: p[i],
                q: q[i],
            };
            emit(i, p);
        }
    }
}

/// [`PeakSample::new1`] for four lanes: g, ln g, curvature, p and q.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
#[inline]
fn peak_parts4_sse2(g1: [u16; 4], g2: [u16; 4], g3: [u16; 4], ln: &LnTable) -> [[f32; 4]; 5] {
    use std::arch::x86_64::*;
    // Value-only intrinsics (no memory access): safe inside this SSE2 function.
    let f = |g: [u16; 4]| _mm_cvtepi32_ps(_mm_setr_epi32(g[0] as i32, g[1] as i32, g[2] as i32, g[3] as i32));
    let l = |g: [u16; 4]| _mm_setr_ps(ln.ln(g[0]), ln.ln(g[1]), ln.ln(g[2]), ln.ln(g[3]));
    let (f1, f2, f3) = (f(g1), f(g2), f(g3));
    let (l1, l2, l3) = (l(g1), l(g2), l(g3));
    let (w1, w2, w3) = (_mm_mul_ps(f1, f1), _mm_mul_ps(f2, f2), _mm_mul_ps(f3, f3));
    let sw = _mm_add_ps(_mm_add_ps(w1, w2), w3);
    let si = _mm_sub_ps(w3, w1);
    let sii = _mm_add_ps(w3, w1);
    let (wl1, wl2, wl3) = (_mm_mul_ps(w1, l1), _mm_mul_ps(w2, l2), _mm_mul_ps(w3, l3));
    let swl = _mm_add_ps(_mm_add_ps(wl1, wl3), wl2);
    let swil = _mm_sub_ps(wl3, wl1);
    let nan = _mm_set1_ps(f32::NAN);
    let zero = _mm_setzero_ps();
    // g1 > 0 && g3 > 0 (as floats, exactly the same test).
    let both = _mm_and_ps(_mm_cmpgt_ps(f1, zero), _mm_cmpgt_ps(f3, zero));
    let curv = _mm_add_ps(_mm_sub_ps(l1, _mm_mul_ps(_mm_set1_ps(2.0), l2)), l3);
    let curv = _mm_or_ps(_mm_and_ps(both, curv), _mm_andnot_ps(both, nan));
    // from_sums with siii = si.
    let den = _mm_sub_ps(_mm_mul_ps(sw, sii), _mm_mul_ps(si, si));
    let ok = _mm_cmpgt_ps(den, _mm_mul_ps(_mm_mul_ps(_mm_set1_ps(1e-6), sw), sw));
    let inv = _mm_div_ps(_mm_set1_ps(1.0), den);
    let p = _mm_mul_ps(_mm_sub_ps(_mm_mul_ps(sw, swil), _mm_mul_ps(si, swl)), inv);
    let q = _mm_mul_ps(
        _mm_mul_ps(_mm_set1_ps(0.5), _mm_sub_ps(_mm_mul_ps(sw, si), _mm_mul_ps(si, sii))),
        inv,
    );
    let p = _mm_or_ps(_mm_and_ps(ok, p), _mm_andnot_ps(ok, nan));
    let q = _mm_or_ps(_mm_and_ps(ok, q), _mm_andnot_ps(ok, nan));
    [lanes4(f2), lanes4(l2), lanes4(curv), lanes4(p), lanes4(q)]
}

/// [`PeakSample::new`] with reach 2 for four peaks: g, ln g, curvature, p and q.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
#[inline]
pub(super) fn peak_parts4_reach2_sse2(g: [[u16; 5]; 4], ln: &LnTable) -> [[f32; 4]; 5] {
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
    [lanes4(f[2]), lanes4(l[2]), lanes4(curv), lanes4(p), lanes4(q)]
}

/// The four lanes of a vector.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
#[inline]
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

/// The gradient peaks of a horizontal side (the top or bottom of a cup) for the columns
/// `x0 .. x0 + n` of a `width × height` frame, each searched within ±2 rows of row `c`,
/// with the ±1 neighbours of the peak (as [`super::Profile::peak_sample`] with reach 1, and
/// the same results): `emit(i, peak)` for every column x0 + i (in increasing order) that
/// has a valid peak. Eight columns at a time, the symmetric differences of the nine rows
/// around `c` are taken and the peak row of every column is picked without branches (SSE2
/// on x86_64), instead of walking one column at a time.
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
    mut emit: impl FnMut(usize, PeakSample),
) {
    let n = n.min(width.saturating_sub(x0));
    let min_g = min_gradient.max(1) as i16;
    let neg = sign < 0;
    let mut x = 0;
    while x < n {
        let m = (n - x).min(LANES);
        // Rows c − 4 ..= c + 4.
        let rows: [Option<u64>; 9] = std::array::from_fn(|j| {
            let y = c + j as isize - 4;
            (y >= 0 && y < height as isize).then(|| {
                let start = y as usize * width + x0 + x;
                load8(&px[start..(start + LANES).min(px.len())])
            })
        });
        let s = select_group(&rows, neg, min_g);
        emit_group(&s, c, ln, m, &mut |i, p| emit(x + i, p));
        x += m;
    }
}
