//! Sub-pixel edge location along a line of pixels, and straight-line fits to edge points.

/// The paper's eq. (4)–(7): the offset in (−0.5, 0.5) of the vertex of the parabola
/// through three equally spaced samples a, b, c with b the largest; `None` when they have
/// no interior maximum.
#[inline]
pub fn parabola_peak(a: f32, b: f32, c: f32) -> Option<f32> {
    if !(b > 0.0 && b >= a && b >= c) {
        return None;
    }
    let den = a - 2.0 * b + c;
    if den >= -1e-6 {
        return None;
    }
    Some((0.5 * (a - c) / den).clamp(-0.5, 0.5))
}

/// ln(g) for the integer gradients g = 1 ..= 510 a pair of 8-bit pixels can give (entry 0
/// is 0: such samples carry no weight).
#[derive(Debug, Clone)]
pub struct LnTable(Box<[f32; 512]>);

impl Default for LnTable {
    fn default() -> Self {
        Self(Box::new(std::array::from_fn(|g| {
            if g == 0 {
                0.0
            } else {
                (g as f32).ln()
            }
        })))
    }
}

impl LnTable {
    /// ln(g) for 0 < g ≤ 510; 0 for g = 0.
    #[inline]
    pub fn ln(&self, g: u16) -> f32 {
        self.0[(g & 511) as usize]
    }
}

/// The gradient peak of one profile: index `k` of the largest symmetric difference
/// g(i) = sign·(l(i+1) − l(i−1)), and the weighted sums that fit a parabola of known
/// curvature to ln g over the differences kept around it (offsets i = −2 ..= 2; weights g²,
/// the inverse variance of the logarithm of a noisy sample; weight 0 where a difference is
/// outside the frame, beyond the reach or not positive).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PeakSample {
    pub k: f32,
    /// The peak difference, grey levels, and its logarithm.
    pub g: f32,
    pub lb: f32,
    /// ln g(k−1) − 2 ln g(k) + ln g(k+1): −1/s² for a Gaussian peak of width s (px); NaN
    /// when a neighbour is missing.
    pub curvature: f32,
    /// The weighted fit reduced to the two terms of its offset: δ = −p/κ + q (NaN when the
    /// samples do not determine it).
    p: f32,
    q: f32,
}

impl PeakSample {
    #[inline(always)]
    fn new<const R: usize>(k: f32, g: [u16; 5], ln: &LnTable) -> Self {
        let l = g.map(|v| ln.ln(v));
        let mut w = g.map(|v| v as f32 * v as f32);
        if R < 2 {
            w[0] = 0.0;
            w[4] = 0.0;
        }
        // Offsets −2, −1, 0, 1, 2.
        let sw = w[0] + w[1] + w[2] + w[3] + w[4];
        let si = 2.0 * (w[4] - w[0]) + (w[3] - w[1]);
        let sii = 4.0 * (w[4] + w[0]) + (w[3] + w[1]);
        let siii = 8.0 * (w[4] - w[0]) + (w[3] - w[1]);
        let wl = [w[0] * l[0], w[1] * l[1], w[2] * l[2], w[3] * l[3], w[4] * l[4]];
        let swl = (wl[0] + wl[4]) + (wl[1] + wl[3]) + wl[2];
        let swil = 2.0 * (wl[4] - wl[0]) + (wl[3] - wl[1]);
        let curvature = if g[1] > 0 && g[3] > 0 {
            l[1] - 2.0 * l[2] + l[3]
        } else {
            f32::NAN
        };
        Self::from_sums(k, g[2] as f32, l[2], curvature, [sw, si, sii, siii, swl, swil])
    }

    /// [`Self::new`] with reach 1 for the differences `g1, g2, g3` at offsets −1, 0, 1 (the
    /// outer two carry no weight), with the same operations on the terms that can be
    /// nonzero, so the same results bit for bit.
    #[inline(always)]
    fn new1(k: f32, g2: u16, g1: u16, g3: u16, ln: &LnTable) -> Self {
        let (l1, l2, l3) = (ln.ln(g1), ln.ln(g2), ln.ln(g3));
        let (w1, w2, w3) = (g1 as f32 * g1 as f32, g2 as f32 * g2 as f32, g3 as f32 * g3 as f32);
        // Every w and w·ln g is ≥ +0, so the zero terms of the reach-2 sums drop out exactly.
        let sw = w1 + w2 + w3;
        let si = w3 - w1;
        let sii = w3 + w1;
        let (wl1, wl2, wl3) = (w1 * l1, w2 * l2, w3 * l3);
        let swl = (wl1 + wl3) + wl2;
        let swil = wl3 - wl1;
        let curvature = if g1 > 0 && g3 > 0 { l1 - 2.0 * l2 + l3 } else { f32::NAN };
        Self::from_sums(k, g2 as f32, l2, curvature, [sw, si, sii, si, swl, swil])
    }

    /// [`Self::new`] with reach 2 for four peaks at once (SSE2 on x86_64, the same IEEE
    /// operations, so the same results bit for bit).
    #[inline]
    pub fn batch4_reach2(k: [f32; 4], g: [[u16; 5]; 4], ln: &LnTable) -> [Self; 4] {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: SSE2 is part of the x86_64 baseline, so the target feature is always
            // present.
            let [gv, lb, curvature, p, q] = unsafe { peak_parts4_reach2_sse2(g, ln) };
            std::array::from_fn(|i| Self {
                k: k[i],
                g: gv[i],
                lb: lb[i],
                curvature: curvature[i],
                p: p[i],
                q: q[i],
            })
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            std::array::from_fn(|i| Self::new::<2>(k[i], g[i], ln))
        }
    }

    /// From the weighted sums Σw, Σwi, Σwi², Σwi³, Σw·ln g, Σwi·ln g of a fit of
    /// ln g = α + β·i + κ·i²/2: β = (Σw·Σwiy − Σwi·Σwy)/(Σw·Σwi² − (Σwi)²) with
    /// y = ln g − κi²/2, and the vertex δ = −β/κ = −p/κ + q.
    #[inline(always)]
    fn from_sums(k: f32, g: f32, lb: f32, curvature: f32, s: [f32; 6]) -> Self {
        let [sw, si, sii, siii, swl, swil] = s;
        let den = sw * sii - si * si;
        let (p, q) = if den > 1e-6 * sw * sw {
            let inv = 1.0 / den;
            ((sw * swil - si * swl) * inv, 0.5 * (sw * siii - si * sii) * inv)
        } else {
            (f32::NAN, f32::NAN)
        };
        Self {
            k,
            g,
            lb,
            curvature,
            p,
            q,
        }
    }

    /// Sub-pixel peak position, given the curvature `kappa` (< 0) of the log-gradient.
    ///
    /// The derivative of a blurred step is the line-spread function, close to a Gaussian,
    /// whose logarithm is a parabola of curvature −1/s². With s known for the frame (all
    /// edges share the optics), only the parabola's offset and slope are fitted, by
    /// weighted least squares over the samples near the peak. That is less noisy than a
    /// free three-point fit and works with samples missing at the frame's border.
    #[inline]
    pub fn position(&self, kappa: f32) -> Option<f32> {
        let d = -self.p / kappa + self.q;
        (d.abs() <= 0.75).then_some(self.k + d)
    }
}

/// Most columns one call of [`long_side_peaks`] handles at once.
pub const SIDE_CHUNK: usize = 64;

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
fn peak_parts4_reach2_sse2(g: [[u16; 5]; 4], ln: &LnTable) -> [[f32; 4]; 5] {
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
/// `x0 .. x0 + n` (n ≤ [`SIDE_CHUNK`]) of a `width × height` frame, each searched within
/// ±2 rows of row `c`, with the ±1 neighbours of the peak (as [`Profile::peak_sample`] with
/// reach 1, and the same results). Eight columns at a time, the symmetric differences of
/// the nine rows around `c` are taken and the peak row of every column is picked without
/// branches (SSE2 on x86_64), instead of walking one column at a time. `out[i]` is `None`
/// where column x0 + i has no valid peak.
#[allow(clippy::too_many_arguments)]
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
    out: &mut [Option<PeakSample>],
) {
    let n = n.min(SIDE_CHUNK).min(out.len());
    out[..n].fill(None);
    long_side_peaks_each(px, width, height, x0, n, c, sign, min_gradient, ln, |i, p| {
        out[i] = Some(p)
    });
}

/// [`long_side_peaks`] for any number of columns, without a buffer: `emit(i, peak)` for
/// every column x0 + i (in increasing order) that has a valid peak.
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn long_side_peaks_each(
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

/// A line of pixels: `px[base + i·step]` for integer i in [0, len).
#[derive(Debug, Clone, Copy)]
pub struct Profile<'a> {
    pub px: &'a [u8],
    pub base: usize,
    pub step: usize,
    pub len: usize,
}

impl Profile<'_> {
    #[inline]
    fn at(&self, i: usize) -> f32 {
        self.px[self.base + i * self.step] as f32
    }

    #[inline]
    fn at_i(&self, i: isize) -> i32 {
        self.px[self.base + i as usize * self.step] as i32
    }

    /// The gradient peak of a step of sign `sign` (+1 rising, −1 falling) near `near`:
    /// the largest symmetric difference g(i) = sign·(l(i+1) − l(i−1)) for i within ±2 of
    /// `near`, at least `min_gradient`, and a local maximum. `reach` (1 or 2) is how many
    /// differences on each side of the peak are kept: the samples stay within `reach + 1`
    /// px of the peak, so that they do not see the neighbouring cup.
    #[inline]
    pub fn peak_sample(
        &self,
        near: f32,
        sign: i32,
        min_gradient: i32,
        reach: usize,
        ln: &LnTable,
    ) -> Option<PeakSample> {
        if reach >= 2 {
            self.peak_sample_r::<2>(near, sign, min_gradient, ln)
        } else {
            self.peak_sample_r::<1>(near, sign, min_gradient, ln)
        }
    }

    #[inline(always)]
    fn peak_sample_r<const R: usize>(
        &self,
        near: f32,
        sign: i32,
        min_gradient: i32,
        ln: &LnTable,
    ) -> Option<PeakSample> {
        let (k, gk) = self.peak_candidate(near, sign, min_gradient)?;
        Some(if R < 2 {
            PeakSample::new1(k, gk[2], gk[1], gk[3], ln)
        } else {
            PeakSample::new::<R>(k, gk, ln)
        })
    }

    #[inline(always)]
    fn peak_candidate(&self, near: f32, sign: i32, min_gradient: i32) -> Option<(f32, [u16; 5])> {
        // Nearest integer without a libm call (`round` is not inlined on baseline x86-64);
        // `near` ≥ −0.5 here.
        let c = (near + 0.5).max(0.0) as isize;
        let len = self.len as isize;
        // Samples c − 4 ..= c + 4 give differences at c − 3 ..= c + 3 (g[0..7]); near the
        // frame's border the missing ones are marked and their differences dropped.
        let g: [i32; 7] = if c >= 4 && c + 4 < len {
            let st = self.step;
            let b = self.base + (c as usize - 4) * st;
            let px = &self.px[b..=b + 8 * st];
            let s: [i32; 9] = std::array::from_fn(|j| px[j * st] as i32);
            std::array::from_fn(|j| sign * (s[j + 2] - s[j]))
        } else {
            let s: [Option<i32>; 9] = std::array::from_fn(|j| {
                let i = c + j as isize - 4;
                (0..len).contains(&i).then(|| self.at_i(i))
            });
            std::array::from_fn(|j| match (s[j], s[j + 2]) {
                (Some(a), Some(b)) => sign * (b - a),
                _ => i32::MIN,
            })
        };
        // Candidates c − 2 ..= c + 2 are g[1..=5]: the binarised edge may be a pixel off.
        // The first largest, tracked with the differences around it (none beyond g[0..7]),
        // without branches.
        let gp = |i: usize| if (1..8).contains(&i) { g[i - 1] } else { i32::MIN };
        let (mut kk, mut v) = (1, [gp(0), gp(1), gp(2), gp(3), gp(4)]);
        for j in 2..=5 {
            let take = g[j] > v[2];
            kk = if take { j } else { kk };
            let cand = [gp(j - 1), gp(j), gp(j + 1), gp(j + 2), gp(j + 3)];
            v = std::array::from_fn(|i| if take { cand[i] } else { v[i] });
        }
        if v[2] < min_gradient.max(1) || v[1] > v[2] || v[3] > v[2] {
            return None;
        }
        let gk = v.map(|x| x.clamp(0, 510) as u16);
        Some(((c + kk as isize - 3) as f32, gk))
    }

    /// The peak index and the differences at offsets −2 ..= 2 from it that
    /// [`Self::peak_sample`] with reach 2 builds its sample from;
    /// [`PeakSample::batch4_reach2`] turns them into samples.
    #[inline]
    pub fn peak_candidate2(&self, near: f32, sign: i32, min_gradient: i32) -> Option<(f32, [u16; 5])> {
        self.peak_candidate(near, sign, min_gradient)
    }

    /// The paper's ruler step: from the bounding box's edge pixel `start`, the maximum of
    /// the gradient norm |l(i+1) − l(i−1)| (samples beyond the frame repeat the border
    /// pixel) among `start − 2 ..= start + 1`, refined by the 3-point parabola (eq. 4–7).
    pub fn ruler_step(&self, start: usize) -> Option<f32> {
        let len = self.len as isize;
        let at = |i: isize| self.at(i.clamp(0, len - 1) as usize);
        let g = |i: isize| (at(i + 1) - at(i - 1)).abs();
        let s = start as isize;
        let mut j = (s - 2).max(0);
        for i in (s - 1).max(0)..=(s + 1).min(len - 1) {
            if g(i) > g(j) {
                j = i;
            }
        }
        let d = parabola_peak(g(j - 1), g(j), g(j + 1))?;
        Some(j as f32 + d)
    }
}

/// Edge points of the four sides of one cup, in coordinates local to the cup's box centre:
/// `top` and `bottom` as (x, y) with y the sub-pixel edge; `left` and `right` as (y, x).
#[derive(Debug, Clone, Default)]
pub struct SidePoints {
    pub sides: [Vec<[f32; 2]>; 4],
}

pub const TOP: usize = 0;
pub const BOTTOM: usize = 1;
pub const LEFT: usize = 2;
pub const RIGHT: usize = 3;

impl SidePoints {
    pub fn with_capacity(n: usize) -> Self {
        Self {
            sides: std::array::from_fn(|_| Vec::with_capacity(n)),
        }
    }
    pub fn clear(&mut self) {
        for s in &mut self.sides {
            s.clear();
        }
    }
}

/// A rectangle fitted to four sides: the long sides y = a + b·x (top, bottom), the short
/// sides x = c − b·y (left, right), one slope b for all four since the sides of a cup are
/// parallel and perpendicular. Coordinates are local to the cup's box centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RectFit {
    pub slope: f64,
    pub top: f64,
    pub bottom: f64,
    pub left: f64,
    pub right: f64,
    /// RMS distance of the inliers from their lines, px.
    pub rms: f64,
    /// Inlier counts and outlier counts per side.
    pub inliers: [u32; 4],
    pub outliers: [u32; 4],
}

impl RectFit {
    /// The centre (crossing of the two mid-lines), local coordinates.
    pub fn centre(&self) -> [f64; 2] {
        let y0 = 0.5 * (self.top + self.bottom);
        let x0 = 0.5 * (self.left + self.right);
        let b = self.slope;
        // y = y0 + b·x and x = x0 − b·y.
        let x = (x0 - b * y0) / (1.0 + b * b);
        [x, y0 + b * x]
    }

    /// Width and height of the fitted rectangle, px.
    pub fn size(&self) -> [f64; 2] {
        let k = 1.0 / (1.0 + self.slope * self.slope).sqrt();
        [(self.right - self.left) * k, (self.bottom - self.top) * k]
    }
}

/// Per-side sums of the kept points: n, Σu, Σv, Σu², Σuv.
#[derive(Debug, Clone, Copy, Default)]
struct SideSums {
    n: f64,
    u: f64,
    v: f64,
    uu: f64,
    uv: f64,
}

impl SideSums {
    #[inline]
    fn add(&mut self, q: [f32; 2]) {
        let (u, v) = (q[0] as f64, q[1] as f64);
        self.n += 1.0;
        self.u += u;
        self.v += v;
        self.uu += u * u;
        self.uv += u * v;
    }
}

/// Least-squares rectangle from per-side sums; `None` when a side has fewer than
/// `min_points`.
fn fit_sums(sums: &[SideSums; 4], min_points: [usize; 4]) -> Option<RectFit> {
    let (mut num, mut den) = (0.0, 0.0);
    let mut mean = [[0f64; 2]; 4];
    for s in 0..4 {
        let q = &sums[s];
        if q.n < min_points[s] as f64 || q.n < 1.0 {
            return None;
        }
        mean[s] = [q.u / q.n, q.v / q.n];
        // Centred second moments.
        let suu = q.uu - q.u * mean[s][0];
        let suv = q.uv - q.u * mean[s][1];
        // Long sides: v − v̄ = b (u − ū); short sides, stored as (y, x): x − x̄ = −b (y − ȳ).
        num += if s < LEFT { suv } else { -suv };
        den += suu;
    }
    let b = if den > 1e-9 { num / den } else { 0.0 };
    let icpt = |s: usize, sign: f64| mean[s][1] - sign * b * mean[s][0];
    Some(RectFit {
        slope: b,
        top: icpt(TOP, 1.0),
        bottom: icpt(BOTTOM, 1.0),
        left: icpt(LEFT, -1.0),
        right: icpt(RIGHT, -1.0),
        rms: 0.0,
        inliers: std::array::from_fn(|s| sums[s].n as u32),
        outliers: [0; 4],
    })
}

impl RectFit {
    /// The side's line as v = a + b·u in its stored coordinates.
    #[inline]
    fn line(&self, side: usize) -> (f64, f64) {
        match side {
            TOP => (self.top, self.slope),
            BOTTOM => (self.bottom, self.slope),
            LEFT => (self.left, -self.slope),
            _ => (self.right, -self.slope),
        }
    }
}

/// Scratch for the robust fit.
#[derive(Debug, Clone, Default)]
pub struct FitScratch {
    abs_res: Vec<f32>,
    residual_of: Vec<f32>,
}

impl FitScratch {
    /// Scratch for up to `n` points in all.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            abs_res: Vec::with_capacity(n),
            residual_of: Vec::with_capacity(n),
        }
    }
}

/// Robust rectangle fit: least squares, then points farther than
/// max(`min_tol`, 3.5 × the robust residual spread) from their line are dropped and the fit
/// repeated. Outliers are counted per side against the final fit.
pub fn fit_rect(p: &SidePoints, min_points: [usize; 4], min_tol: f64, scratch: &mut FitScratch) -> Option<RectFit> {
    let mut all = [SideSums::default(); 4];
    for s in 0..4 {
        for &q in &p.sides[s] {
            all[s].add(q);
        }
    }
    let first = fit_sums(&all, min_points)?;
    // Residuals of the first fit; when none exceeds `min_tol` there is nothing to drop.
    scratch.abs_res.clear();
    // Whether some residual exceeds `min_tol` (a flag rather than the largest residual: no
    // NaN-aware maximum in the loop; NaNs exceed nothing either way).
    let (mut ss, mut big) = (0.0f64, false);
    for s in 0..4 {
        let (a, b) = first.line(s);
        for &q in &p.sides[s] {
            let r = q[1] as f64 - a - b * q[0] as f64;
            ss += r * r;
            big |= r.abs() > min_tol;
            scratch.abs_res.push(r.abs() as f32);
        }
    }
    let total = scratch.abs_res.len();
    if !big {
        let mut fit = first;
        fit.rms = (ss / total.max(1) as f64).sqrt();
        return Some(fit);
    }
    // Robust spread: the median absolute residual.
    let mid = total / 2;
    scratch.residual_of.clear();
    scratch.residual_of.extend_from_slice(&scratch.abs_res);
    let (_, med, _) = scratch.abs_res.select_nth_unstable_by(mid, f32::total_cmp);
    let med = *med;
    let tol = (3.5 * 1.4826 * med as f64).max(min_tol);
    let mut kept = [SideSums::default(); 4];
    let mut i = 0;
    for s in 0..4 {
        for &q in &p.sides[s] {
            if scratch.residual_of[i] as f64 <= tol {
                kept[s].add(q);
            }
            i += 1;
        }
    }
    let mut fit = fit_sums(&kept, min_points)?;
    let (mut ss, mut n) = (0.0, 0usize);
    for s in 0..4 {
        let mut out = 0;
        let (a, b) = fit.line(s);
        for &q in &p.sides[s] {
            let r = q[1] as f64 - a - b * q[0] as f64;
            if r.abs() <= tol {
                ss += r * r;
                n += 1;
            } else {
                out += 1;
            }
        }
        fit.outliers[s] = out;
    }
    fit.rms = (ss / n.max(1) as f64).sqrt();
    Some(fit)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `w × h` frame with a blurred horizontal step at row `edge` plus deterministic noise.
    fn step_frame(w: usize, h: usize, edge: f32, noise: u32) -> Vec<u8> {
        let mut state = 0x1234_5678u32;
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let e = edge + 0.02 * x;
                let v = 50.0 + 150.0 / (1.0 + (-(y - e) * 1.7).exp());
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                let n = (state >> 16) % (2 * noise + 1);
                (v + n as f32 - noise as f32).clamp(0.0, 255.0) as u8
            })
            .collect()
    }

    #[test]
    fn batched_side_equals_profile_by_profile() {
        let ln = LnTable::default();
        let (w, h) = (70usize, 20usize);
        for (edge, c) in [(8.3f32, 8isize), (8.3, 9), (1.4, 1), (1.4, 2), (17.8, 18), (0.6, 0)] {
            for sign in [1, -1] {
                let px = step_frame(w, h, edge, 6);
                let mut batch = [None; SIDE_CHUNK];
                long_side_peaks(&px, w, h, 3, 60, c, sign, 20, &ln, &mut batch);
                for (i, got) in batch[..60].iter().enumerate() {
                    let col = Profile {
                        px: &px,
                        base: 3 + i,
                        step: w,
                        len: h,
                    };
                    let want = col.peak_sample(c as f32, sign, 20, 1, &ln);
                    // Debug form, so that a NaN curvature compares equal to itself.
                    assert_eq!(
                        format!("{got:?}"),
                        format!("{want:?}"),
                        "edge {edge} c {c} sign {sign} column {}",
                        3 + i
                    );
                }
                if sign == 1 && c >= 2 {
                    assert!(batch[..60].iter().any(Option::is_some), "edge {edge}: peaks found");
                }
            }
        }
    }

    /// Bits of a sample, so that NaNs compare equal.
    fn bits(p: &PeakSample) -> [u32; 6] {
        [p.k, p.g, p.lb, p.curvature, p.p, p.q].map(f32::to_bits)
    }

    #[test]
    fn fast_samples_equal_the_reference_bit_for_bit() {
        let ln = LnTable::default();
        let mut state = 0x9e37_79b9u32;
        let mut next = |m: u32| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) % m
        };
        for round in 0..20_000 {
            // Small values and zeros often, the whole range sometimes.
            let m = if round % 3 == 0 { 4 } else { 511 };
            let gs: [[u16; 5]; 4] = std::array::from_fn(|_| std::array::from_fn(|_| next(m) as u16));
            let ks: [f32; 4] = std::array::from_fn(|_| next(40) as f32);
            let batch = PeakSample::batch4_reach2(ks, gs, &ln);
            for i in 0..4 {
                let want = PeakSample::new::<2>(ks[i], gs[i], &ln);
                assert_eq!(bits(&batch[i]), bits(&want), "reach 2, {:?}", gs[i]);
                let g = gs[i];
                let want = PeakSample::new::<1>(ks[i], g, &ln);
                assert_eq!(
                    bits(&PeakSample::new1(ks[i], g[2], g[1], g[3], &ln)),
                    bits(&want),
                    "reach 1, {g:?}"
                );
            }
        }
    }

    #[test]
    fn parabola_peaks() {
        assert_eq!(parabola_peak(1.0, 2.0, 1.0), Some(0.0));
        // The parabola through samples of itself is exact.
        let p = |x: f32| 5.0 - (x - 0.3) * (x - 0.3);
        let d = parabola_peak(p(-1.0), p(0.0), p(1.0)).expect("peak");
        assert!((d - 0.3).abs() < 1e-5, "{d}");
        assert_eq!(parabola_peak(3.0, 2.0, 1.0), None);
        assert_eq!(parabola_peak(2.0, 2.0, 2.0), None);
    }

    #[test]
    fn rect_fit_recovers_a_tilted_rectangle_and_drops_outliers() {
        let b = 0.01f64;
        let (t, bo, l, r) = (-5.5, 5.5, -18.0, 18.0);
        let mut p = SidePoints::with_capacity(64);
        for i in -14..=14 {
            let x = i as f64;
            p.sides[TOP].push([x as f32, (t + b * x) as f32]);
            p.sides[BOTTOM].push([x as f32, (bo + b * x) as f32]);
        }
        for i in -3..=3 {
            let y = i as f64;
            p.sides[LEFT].push([y as f32, (l - b * y) as f32]);
            p.sides[RIGHT].push([y as f32, (r - b * y) as f32]);
        }
        p.sides[TOP][3][1] += 3.0; // a notch
        let mut s = FitScratch::default();
        let f = fit_rect(&p, [5, 5, 3, 3], 0.3, &mut s).expect("fit");
        assert!((f.slope - b).abs() < 1e-5);
        assert!((f.top - t).abs() < 1e-5 && (f.right - r).abs() < 1e-5);
        assert_eq!(f.outliers, [1, 0, 0, 0]);
        let c = f.centre();
        assert!(c[0].abs() < 1e-5 && c[1].abs() < 1e-5, "{c:?}");
    }
}
