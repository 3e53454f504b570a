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
    let ys: [usize; 4] = std::array::from_fn(|r| ya + (yb - ya) * r / 3);
    let xs: [usize; 4] = std::array::from_fn(|c| xa + (xb - xa) * c / 3);
    // Each row's four samples into a word (in registers: bytes stored one by one and read
    // back as a vector would wait for the stores).
    let row = |r: usize| -> u32 {
        let at = |c: usize| f.px[ys[r] * f.width + xs[c]] as u32;
        at(0) | at(1) << 8 | at(2) << 16 | at(3) << 24
    };
    let lo = row(0) as u64 | (row(1) as u64) << 32;
    let hi = row(2) as u64 | (row(3) as u64) << 32;
    nth_of_16(&(lo as u128 | (hi as u128) << 64).to_le_bytes(), 8)
}

/// The `k`-th smallest (from 0) of 16 values, as `select_nth_unstable` gives it: the value
/// whose rank (values below it, plus equal ones before it) is `k`.
fn nth_of_16(v: &[u8; 16], k: usize) -> u8 {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: SSE2 is part of the x86_64 baseline.
        unsafe { nth_of_16_sse2(v, k) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let mut out = 0u8;
        for i in 0..16 {
            let rank: usize = (0..16)
                .map(|j| ((v[j] < v[i]) | ((v[j] == v[i]) & (j < i))) as usize)
                .sum();
            if rank == k {
                out = v[i];
            }
        }
        out
    }
}

/// [`nth_of_16`]: the ranks of all 16 values at once, a lane each (one pass of compares
/// per value), then the value whose rank is `k`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
fn nth_of_16_sse2(v: &[u8; 16], k: usize) -> u8 {
    use std::arch::x86_64::*;
    let bytes = u128::from_le_bytes(*v);
    let all = _mm_set_epi64x((bytes >> 64) as i64, bytes as i64);
    // Unsigned order as signed order of the values with the top bit flipped.
    let flipped = _mm_xor_si128(all, _mm_set1_epi8(i8::MIN));
    let index = _mm_setr_epi8(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    // rank[j] = #{i : v[i] < v[j]} + #{i < j : v[i] = v[j]}, as −(sum of all-ones lanes).
    let mut rank = _mm_setzero_si128();
    for (i, &x) in v.iter().enumerate() {
        let xi = _mm_set1_epi8((x ^ 0x80) as i8);
        let above = _mm_cmpgt_epi8(flipped, xi);
        let equal_after = _mm_and_si128(
            _mm_cmpeq_epi8(flipped, xi),
            _mm_cmpgt_epi8(index, _mm_set1_epi8(i as i8)),
        );
        rank = _mm_sub_epi8(rank, _mm_or_si128(above, equal_after));
    }
    // The ranks are 0 ..= 15, each once: exactly one lane has rank k.
    let hit = _mm_movemask_epi8(_mm_cmpeq_epi8(rank, _mm_set1_epi8(k as i8))) as u32;
    v[(hit.trailing_zeros() as usize).min(15)]
}

/// Robust noise scale of the frame, grey levels: the median absolute second difference
/// 2·l(x) − l(x−2) − l(x+2) along the middle row of each candidate cup, over 0.6745·√6.
/// Smooth reflectance changes contribute little to it; noise does. `d` holds the
/// differences (scratch, reused from frame to frame; it grows only for more than the
/// detector sized it for).
///
/// The median level is found by bisection over counts, not from a histogram: noise
/// differences cluster in a few levels, and incrementing the same counter over and over
/// chains every sample on the last one's store.
pub(crate) fn noise_scale(f: &FrameRef, blobs: &[Blob], d: &mut Vec<u8>) -> f64 {
    // The differences, then level 255 up to a whole number of 32-byte groups: never
    // counted by the bisection, which asks for the levels up to 254 only.
    let mut n = 0usize;
    for b in blobs {
        let y = (b.y0 as usize + b.y1 as usize) / 2;
        let row = &f.px[y * f.width..(y + 1) * f.width];
        let (xa, xb) = (b.x0 as usize + 3, (b.x1 as usize).saturating_sub(3));
        if xb < xa {
            continue;
        }
        // Pixels xa − 2 ..= xb + 2 (one bounds check), and their second differences.
        let seg = &row[xa - 2..xb + 3];
        let m = xb + 1 - xa;
        if d.len() < (n + m).next_multiple_of(32) {
            d.resize((n + m).next_multiple_of(32), 0);
        }
        second_differences(seg, &mut d[n..n + m]);
        n += m;
    }
    if n == 0 {
        return 0.0;
    }
    let padded = n.next_multiple_of(32);
    d[n..padded].fill(u8::MAX);
    let d = &d[..padded];
    let half = n.div_ceil(2);
    // The smallest level whose count reaches half (count(255) = n does).
    let (mut lo, mut hi) = (0u8, 255u8);
    while lo < hi {
        let mid = lo + (hi - lo) / 2;
        if count_at_most(d, mid) >= half {
            hi = mid;
        } else {
            lo = mid + 1;
        }
    }
    lo as f64 / (0.6745 * 6f64.sqrt())
}

/// out[i] = min(|2·seg[i + 2] − seg[i] − seg[i + 4]|, 255) for every i of `out`
/// (`seg.len() = out.len() + 4`).
fn second_differences(seg: &[u8], out: &mut [u8]) {
    let m = out.len();
    assert_eq!(seg.len(), m + 4, "four more pixels than differences");
    #[cfg(target_arch = "x86_64")]
    {
        if m >= 16 && crate::edges::wide_lanes() {
            // SAFETY: AVX2 is present (checked just now); m ≥ 16.
            unsafe { second_differences_avx2(seg, out) };
            return;
        }
    }
    for (o, ((&l, &c), &r)) in out.iter_mut().zip(seg.iter().zip(&seg[2..]).zip(&seg[4..])) {
        *o = (2 * c as i16 - l as i16 - r as i16).unsigned_abs().min(255) as u8;
    }
}

/// [`second_differences`] sixteen at a time (the last group shifted back to end at the
/// last difference).
///
/// # Safety
/// AVX2 must be present; `out.len() ≥ 16` and `seg.len() = out.len() + 4`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn second_differences_avx2(seg: &[u8], out: &mut [u8]) {
    use std::arch::x86_64::*;
    let m = out.len();
    debug_assert!(m >= 16 && seg.len() == m + 4);
    let load = |i: usize| {
        debug_assert!(i + 16 <= seg.len());
        // SAFETY: i + 16 ≤ m + 4 = seg.len() for every i below (i ≤ m − 16 + 4).
        unsafe { _mm256_cvtepu8_epi16(_mm_loadu_si128(seg.as_ptr().add(i) as *const __m128i)) }
    };
    let mut i = 0;
    loop {
        let at = i.min(m - 16);
        let c = load(at + 2);
        let d = _mm256_abs_epi16(_mm256_sub_epi16(
            _mm256_sub_epi16(_mm256_add_epi16(c, c), load(at)),
            load(at + 4),
        ));
        // 0 ..= 510 to bytes, saturated at 255 (the two 128-bit halves back in order).
        let bytes = _mm256_packus_epi16(d, d);
        let bytes = _mm256_castsi256_si128(_mm256_permute4x64_epi64::<0b00_00_10_00>(bytes));
        // SAFETY: at + 16 ≤ m = out.len().
        unsafe { _mm_storeu_si128(out.as_mut_ptr().add(at) as *mut __m128i, bytes) };
        i += 16;
        if i >= m {
            break;
        }
    }
}

/// How many of `d` (a whole number of 32-byte groups on x86_64) are ≤ `v`.
fn count_at_most(d: &[u8], v: u8) -> usize {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::edges::wide_lanes() && d.len().is_multiple_of(32) {
            // SAFETY: AVX2 is present (checked just now).
            return unsafe { count_at_most_avx2(d, v) };
        }
    }
    d.iter().filter(|&&x| x <= v).count()
}

/// [`count_at_most`] 32 bytes at a time.
///
/// # Safety
/// AVX2 must be present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn count_at_most_avx2(d: &[u8], v: u8) -> usize {
    use std::arch::x86_64::*;
    let (vv, one) = (_mm256_set1_epi8(v as i8), _mm256_set1_epi8(1));
    let mut acc = _mm256_setzero_si256();
    for c in d.chunks_exact(32) {
        // SAFETY: 32 bytes from a chunk of 32.
        let x = unsafe { _mm256_loadu_si256(c.as_ptr() as *const __m256i) };
        // x ≤ v exactly where min(x, v) = x; 1 per such byte, summed into four u64.
        let le = _mm256_and_si256(_mm256_cmpeq_epi8(_mm256_min_epu8(x, vv), x), one);
        acc = _mm256_add_epi64(acc, _mm256_sad_epu8(le, _mm256_setzero_si256()));
    }
    let mut lanes = [0u64; 4];
    // SAFETY: four u64 into an array of four.
    unsafe { _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, acc) };
    lanes.iter().sum::<u64>() as usize
}

/// Dust or a scratch inside the cup: at least three interior pixels that are either a
/// local dip or peak (second difference over ±2 px, across or along the cup, beyond 20 %
/// of the contrast and four noise widths), or further than 35 % of the contrast plus three
/// noise widths from the interior's median toward the bank (a large dark patch).
///
/// `trim` rows more are left out at the top and bottom: those a cup turned in the image
/// leaves to its tilted long sides (see `rotation_trim`).
pub(crate) fn interior_anomaly(f: &FrameRef, b: &Blob, sign: f32, contrast: f64, noise: f64, trim: usize) -> bool {
    // The ±2 px support 5 px inside both short sides needs at least 11 columns.
    if b.height() < 7 + 2 * trim as u32 || b.width() < 11 {
        return false;
    }
    let med = sample_median(f, b) as i32;
    let patch = (0.35 * contrast + 3.0 * noise) as i32;
    let dip = (0.2 * contrast).max(4.0 * noise * 6f64.sqrt()) as i32;
    let s = sign as i32;
    // Second differences over ±2 px keep their support 3 px inside the edges, where the
    // blurred edge no longer curves the profile (vertical ones only on the middle rows);
    // the ends of each row, 3 to 5 px from the short sides, use ±1 px.
    let (ya, yb) = (b.y0 as usize + 1 + trim, b.y1 as usize - 1 - trim);
    let (xa, xb) = (b.x0 as usize + 5, b.x1 as usize - 5);
    let mid = (b.y0 as usize + b.y1 as usize) / 2;
    let w = f.width;
    let n = xb + 1 - xa;
    let rows = InteriorRows {
        ya,
        yb,
        xa,
        n,
        // Rows with the vertical test too.
        vertical: |y: usize| y + 1 >= mid && y <= mid + 1 && y >= b.y0 as usize + 5 && y + 5 <= b.y1 as usize,
    };
    #[cfg(target_arch = "x86_64")]
    {
        if crate::edges::wide_lanes() {
            // SAFETY: AVX2 is present (checked just now).
            if let Some(bad) = unsafe { interior_bad_bytes_avx2(f.px, w, &rows, [dip, patch, med, s]) } {
                return bad >= 3;
            }
            // SAFETY: as above.
            if let Some(bad) = unsafe { interior_bad_avx2(f.px, w, &rows, [dip, patch, med, s]) } {
                return bad >= 3;
            }
        }
        // SAFETY: SSE2 is part of the x86_64 baseline.
        if let Some(bad) = unsafe { interior_bad_sse2(f.px, w, &rows, [dip, patch, med, s]) } {
            return bad >= 3;
        }
    }
    interior_bad_rows(f.px, w, &rows, [dip, patch, med, s]) >= 3
}

/// The interior rows of a cup that [`interior_anomaly`] looks at: ya ..= yb, columns
/// xa .. xa + n with ±2 px differences (and the two pixels past each end with ±1 px ones,
/// except on rows ya and yb, which end in the rounded corners).
struct InteriorRows<V: Fn(usize) -> bool> {
    ya: usize,
    yb: usize,
    xa: usize,
    n: usize,
    vertical: V,
}

impl<V: Fn(usize) -> bool> InteriorRows<V> {
    /// Whether the AVX2 kernels can take these rows in a frame `w` × `h`: rows of 12 to
    /// 32 767 pixels (lane indices are i16), columns xa − 4 ..= xa + n + 3 and the rows
    /// y ± 2 of those with the vertical test inside the frame.
    fn wide_fits(&self, w: usize, h: usize) -> bool {
        let (ya, yb, xa, n) = (self.ya, self.yb, self.xa, self.n);
        n >= 12
            && n + 4 <= i16::MAX as usize
            && xa >= 4
            && xa + n + 4 <= w
            && ya <= yb
            && yb < h
            && !(ya..=yb).any(|y| (self.vertical)(y) && (y < 2 || y + 2 >= h))
    }
}

/// [`interior_anomaly`]'s count of anomalous pixels over its rows, row by row.
fn interior_bad_rows<V: Fn(usize) -> bool>(
    px: &[u8],
    w: usize,
    rows: &InteriorRows<V>,
    [dip, patch, med, s]: [i32; 4],
) -> u32 {
    let (ya, yb, xa, n) = (rows.ya, rows.yb, rows.xa, rows.n);
    let mut bad = 0u32;
    for y in ya..=yb {
        let vertical = (rows.vertical)(y);
        // The rows next to the long sides are dimmed by their blur: no level test there.
        let patch_here = if y > ya && y < yb { patch } else { i32::MAX };
        bad += count_anomalies(
            px,
            [
                y * w + xa,
                (y - 2 * vertical as usize) * w + xa,
                (y + 2 * vertical as usize) * w + xa,
            ],
            n,
            [dip, patch_here, med, s],
        );
        if y == ya || y == yb {
            continue; // the ends of these rows are in the rounded corners
        }
        bad += row_ends(&px[y * w..(y + 1) * w], xa, n, [dip, patch_here, med, s]);
    }
    bad
}

/// The anomalous ones of the two pixels at each end of a row, xa − 2, xa − 1 and
/// xa + n, xa + n + 1 (3 and 4 px inside the short sides), from ±1 px second differences.
#[inline(always)]
fn row_ends(row: &[u8], xa: usize, n: usize, [dip, patch, med, s]: [i32; 4]) -> u32 {
    // Pixels xa − 3 ..= xa and xa + n − 1 ..= xa + n + 2 (one bounds check each).
    let (l, r): (&[u8; 4], &[u8; 4]) = (
        row[xa - 3..xa + 1].try_into().expect("four pixels"),
        row[xa + n - 1..xa + n + 3].try_into().expect("four pixels"),
    );
    let one = |a: u8, p: u8, b: u8| {
        let p = p as i32;
        let d1 = 2 * p - a as i32 - b as i32;
        ((d1.abs() > dip) | (s * (med - p) > patch)) as u32
    };
    one(l[0], l[1], l[2]) + one(l[1], l[2], l[3]) + one(r[0], r[1], r[2]) + one(r[1], r[2], r[3])
}

/// [`interior_anomaly`]'s count over all rows: eight pixels at a time (the last group
/// shifted back to end at the row's end), the row ends as [`row_ends`]; `None` (nothing read) unless every
/// pixel it reads is inside the frame: the rows ya ..= yb, columns xa − 3 ..= xa + n + 2
/// (n ≥ 8), and rows y ± 2 of the rows with the vertical test. The bounds are checked once
/// here, not at every load.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
fn interior_bad_sse2<V: Fn(usize) -> bool>(
    px: &[u8],
    w: usize,
    rows: &InteriorRows<V>,
    [dip, patch, med, s]: [i32; 4],
) -> Option<u32> {
    use std::arch::x86_64::*;
    let (ya, yb, xa, n) = (rows.ya, rows.yb, rows.xa, rows.n);
    let h = px.len() / w.max(1);
    if !(n >= 8 && xa >= 3 && xa + n + 3 <= w && ya <= yb && yb < h) {
        return None;
    }
    if (ya..=yb).any(|y| (rows.vertical)(y) && (y < 2 || y + 2 >= h)) {
        return None;
    }
    let (dip16, patch16) = (dip.min(i16::MAX as i32) as i16, patch.min(i16::MAX as i32) as i16);
    let load = |i: usize| -> __m128i {
        debug_assert!(i + 8 <= px.len());
        // SAFETY: every offset below lies in the rows and columns checked above.
        let v = unsafe { std::ptr::read_unaligned(px.as_ptr().add(i) as *const u64) };
        _mm_unpacklo_epi8(_mm_cvtsi64_si128(v as i64), _mm_setzero_si128())
    };
    let abs = |v: __m128i| _mm_max_epi16(v, _mm_sub_epi16(_mm_setzero_si128(), v));
    let (dipv, medv) = (_mm_set1_epi16(dip16), _mm_set1_epi16(med as i16));
    let groups = n.div_ceil(8);
    // Lanes of the last group that the groups before it counted: the first 8·groups − n.
    let overlap = 8 * groups - n;
    let first_lanes = _mm_cmplt_epi16(_mm_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7), _mm_set1_epi16(overlap as i16));
    // Lane counts per row in i16 (a row's at most ⌈n/8⌉ ≤ 8192 a lane), added up in i32.
    let mut total = _mm_setzero_si128();
    let mut ends = 0u32;
    for y in ya..=yb {
        let mut count = _mm_setzero_si128();
        let edge_row = y == ya || y == yb;
        // The rows next to the long sides are dimmed by their blur: no level test there.
        let patchv = _mm_set1_epi16(if edge_row { i16::MAX } else { patch16 });
        let vertical = (rows.vertical)(y);
        let at = y * w + xa;
        for g in 0..groups {
            let last = g + 1 == groups;
            let o = at + if last { n - 8 } else { 8 * g };
            let p = load(o);
            let p2 = _mm_add_epi16(p, p);
            let dh = _mm_sub_epi16(_mm_sub_epi16(p2, load(o - 2)), load(o + 2));
            let mut bad = _mm_cmpgt_epi16(abs(dh), dipv);
            if vertical {
                let dv = _mm_sub_epi16(_mm_sub_epi16(p2, load(o - 2 * w)), load(o + 2 * w));
                bad = _mm_or_si128(bad, _mm_cmpgt_epi16(abs(dv), dipv));
            }
            // s·(med − p), s = ±1.
            let lvl = _mm_sub_epi16(medv, p);
            let lvl = if s < 0 {
                _mm_sub_epi16(_mm_setzero_si128(), lvl)
            } else {
                lvl
            };
            bad = _mm_or_si128(bad, _mm_cmpgt_epi16(lvl, patchv));
            let bad = if last { _mm_andnot_si128(first_lanes, bad) } else { bad };
            // A bad lane is −1.
            count = _mm_sub_epi16(count, bad);
        }
        total = _mm_add_epi32(total, _mm_madd_epi16(count, _mm_set1_epi16(1)));
        if !edge_row {
            ends += row_ends(&px[y * w..(y + 1) * w], xa, n, [dip, patch, med, s]);
        }
    }
    let quad = _mm_add_epi32(total, _mm_shuffle_epi32(total, 0b01_00_11_10));
    let sum = _mm_add_epi32(quad, _mm_shuffle_epi32(quad, 0b10_11_00_01));
    Some(_mm_cvtsi128_si32(sum) as u32 + ends)
}

/// [`interior_bad_sse2`] sixteen pixels at a time in AVX2 (the same count), the row ends
/// included: each row is taken from xa − 2 to xa + n + 1, the two pixels at each end with
/// their ±1 px differences (and no vertical test, and not on rows ya and yb) as
/// [`row_ends`], the others as before. `None` (nothing read) for rows of fewer than 12
/// pixels or where a read would leave the frame.
///
/// # Safety
/// AVX2 must be present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn interior_bad_avx2<V: Fn(usize) -> bool>(
    px: &[u8],
    w: usize,
    rows: &InteriorRows<V>,
    [dip, patch, med, s]: [i32; 4],
) -> Option<u32> {
    use std::arch::x86_64::*;
    let (ya, yb, xa, n) = (rows.ya, rows.yb, rows.xa, rows.n);
    if !rows.wide_fits(w, px.len() / w.max(1)) {
        return None;
    }
    // The row from xs = xa − 2, m pixels; loads reach 2 px further on each side.
    let (xs, m) = (xa - 2, n + 4);
    let (dip16, patch16) = (dip.min(i16::MAX as i32) as i16, patch.min(i16::MAX as i32) as i16);
    let load = |i: usize| -> __m256i {
        debug_assert!(i + 16 <= px.len());
        // SAFETY: every offset below lies in the rows and columns checked above (a group
        // of 16 from o − 2 … o + 2 stays within xa − 4 ..= xa + n + 3 of a row, or of rows
        // y ± 2 for the vertical test).
        unsafe { _mm256_cvtepu8_epi16(_mm_loadu_si128(px.as_ptr().add(i) as *const __m128i)) }
    };
    let abs = |v: __m256i| _mm256_abs_epi16(v);
    let (dipv, medv) = (_mm256_set1_epi16(dip16), _mm256_set1_epi16(med as i16));
    let lane = _mm256_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    let groups = m.div_ceil(16);
    // Per group: where it starts in the row, the lanes that are row ends, and the lanes
    // that count (the last group, shifted back to end at the row's end, skips those the
    // groups before it counted).
    let group = |g: usize| {
        let last = g + 1 == groups;
        let at = if last { m - 16 } else { 16 * g };
        let i = _mm256_add_epi16(lane, _mm256_set1_epi16(at as i16));
        let ends = _mm256_or_si256(
            _mm256_cmpgt_epi16(_mm256_set1_epi16(2), i),
            _mm256_cmpgt_epi16(i, _mm256_set1_epi16(m as i16 - 3)),
        );
        let counted = if last {
            _mm256_cmpgt_epi16(lane, _mm256_set1_epi16((16 * groups - m) as i16 - 1))
        } else {
            _mm256_set1_epi16(-1)
        };
        (at, ends, counted)
    };
    // Lane counts per row in i16 (a row's at most ⌈m/16⌉ a lane), added up in i32.
    let mut total = _mm256_setzero_si256();
    for y in ya..=yb {
        let mut count = _mm256_setzero_si256();
        let edge_row = y == ya || y == yb;
        // The rows next to the long sides are dimmed by their blur: no level test there,
        // and their ends are in the rounded corners.
        let patchv = _mm256_set1_epi16(if edge_row { i16::MAX } else { patch16 });
        let vertical = (rows.vertical)(y);
        let row = y * w + xs;
        for g in 0..groups {
            let (at, ends, counted) = group(g);
            let o = row + at;
            let p = load(o);
            let p2 = _mm256_add_epi16(p, p);
            let d2 = _mm256_sub_epi16(_mm256_sub_epi16(p2, load(o - 2)), load(o + 2));
            let mut inner = _mm256_cmpgt_epi16(abs(d2), dipv);
            if vertical {
                let dv = _mm256_sub_epi16(_mm256_sub_epi16(p2, load(o - 2 * w)), load(o + 2 * w));
                inner = _mm256_or_si256(inner, _mm256_cmpgt_epi16(abs(dv), dipv));
            }
            let d1 = _mm256_sub_epi16(_mm256_sub_epi16(p2, load(o - 1)), load(o + 1));
            let end = _mm256_cmpgt_epi16(abs(d1), dipv);
            let mut bad = _mm256_blendv_epi8(inner, end, ends);
            // s·(med − p), s = ±1.
            let lvl = _mm256_sub_epi16(medv, p);
            let lvl = if s < 0 {
                _mm256_sub_epi16(_mm256_setzero_si256(), lvl)
            } else {
                lvl
            };
            bad = _mm256_or_si256(bad, _mm256_cmpgt_epi16(lvl, patchv));
            let mut keep = counted;
            if edge_row {
                keep = _mm256_andnot_si256(ends, keep);
            }
            // A bad lane is −1.
            count = _mm256_sub_epi16(count, _mm256_and_si256(bad, keep));
        }
        total = _mm256_add_epi32(total, _mm256_madd_epi16(count, _mm256_set1_epi16(1)));
    }
    let quad = _mm_add_epi32(_mm256_castsi256_si128(total), _mm256_extracti128_si256::<1>(total));
    let pair = _mm_add_epi32(quad, _mm_shuffle_epi32(quad, 0b01_00_11_10));
    let sum = _mm_add_epi32(pair, _mm_shuffle_epi32(pair, 0b10_11_00_01));
    Some(_mm_cvtsi128_si32(sum) as u32)
}

/// [`interior_bad_avx2`] thirty-two pixels at a time, in bytes, with the same count. The
/// tests are exact in bytes: with h = ⌈(a + b)/2⌉ (the byte average) and r = (a + b) mod 2,
/// 2p − a − b = 2(p − h) + r, so 2p − a − b > D exactly where p − h ≥ ⌊(D − r)/2⌋ + 1, and
/// a + b − 2p > D where h − p ≥ ⌊(D + r)/2⌋ + 1, both thresholds between 1 and 255 for
/// 2 ≤ D ≤ 508 (the differences as saturating byte subtractions, which are 0 below the
/// thresholds). `None` (nothing read) outside that range of `dip`, for a negative
/// `patch`, and where [`interior_bad_avx2`] declines or a 32-byte load would leave the
/// pixels.
///
/// # Safety
/// AVX2 must be present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
unsafe fn interior_bad_bytes_avx2<V: Fn(usize) -> bool>(
    px: &[u8],
    w: usize,
    rows: &InteriorRows<V>,
    [dip, patch, med, s]: [i32; 4],
) -> Option<u32> {
    use std::arch::x86_64::*;
    let (ya, yb, xa, n) = (rows.ya, rows.yb, rows.xa, rows.n);
    if !rows.wide_fits(w, px.len() / w.max(1)) || !(2..=508).contains(&dip) || patch < 0 {
        return None;
    }
    // The row from xs = xa − 2, m pixels; loads reach 2 px further on each side.
    let (xs, m) = (xa - 2, n + 4);
    let groups = m.div_ceil(32);
    // A group starts at `at` ≤ m − 32 (or at 0 for a row of fewer than 32), and its loads
    // end at o + 2 + 32: past the row's end for a short row (those lanes are not counted),
    // but inside the pixels, which the last row read must show.
    let last_row = (ya..=yb)
        .map(|y| y + 2 * (rows.vertical)(y) as usize)
        .max()
        .unwrap_or(yb);
    if last_row * w + xs + m.max(32) + 2 > px.len() {
        return None;
    }
    let load = |i: usize| -> __m256i {
        debug_assert!(i + 32 <= px.len());
        // SAFETY: every load below starts at or after xa − 4 of a checked row (xa ≥ 4) and
        // ends by the end of the last row read plus xs + max(m, 32) + 2 ≤ px.len().
        unsafe { _mm256_loadu_si256(px.as_ptr().add(i) as *const __m256i) }
    };
    let zero = _mm256_setzero_si256();
    let one = _mm256_set1_epi8(1);
    // Thresholds E + 1 − r (D even) and E + 1 + r (D odd), E = ⌊D/2⌋.
    let e1 = _mm256_set1_epi8(((dip >> 1) + 1) as u8 as i8);
    let odd = dip & 1 == 1;
    let at_least = |x: __m256i, t: __m256i| _mm256_cmpeq_epi8(_mm256_subs_epu8(t, x), zero);
    // |2p − a − b| > D, all ones where it is.
    let exceeds = |p: __m256i, a: __m256i, b: __m256i| {
        let avg = _mm256_avg_epu8(a, b);
        let r = _mm256_and_si256(_mm256_xor_si256(a, b), one);
        let (t1, t2) = if odd {
            (e1, _mm256_add_epi8(e1, r))
        } else {
            (_mm256_sub_epi8(e1, r), e1)
        };
        _mm256_or_si256(
            at_least(_mm256_subs_epu8(p, avg), t1),
            at_least(_mm256_subs_epu8(avg, p), t2),
        )
    };
    // s·(med − p) > patch: the difference toward the bank at least patch + 1 (never for a
    // patch of 255 or more).
    let medv = _mm256_set1_epi8(med.clamp(0, 255) as u8 as i8);
    let patch_test = patch < 255;
    let patch1 = _mm256_set1_epi8((patch.min(254) + 1) as u8 as i8);
    let lane = _mm256_setr_epi8(
        0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29,
        30, 31,
    );
    // Per group: where it starts in the row, the lanes that are row ends, and the lanes
    // that count (inside the row, and not counted by the group before: the last group is
    // shifted back to end at the row's end). Limits relative to the group, within −1 ..= 33.
    let group = |g: usize| {
        let at = if g + 1 == groups && m > 32 { m - 32 } else { 32 * g };
        let rel = |v: isize| _mm256_set1_epi8((v - at as isize).clamp(-1, 33) as i8);
        let ends = _mm256_or_si256(
            _mm256_cmpgt_epi8(rel(2), lane),
            _mm256_cmpgt_epi8(lane, rel(m as isize - 3)),
        );
        let counted = _mm256_and_si256(
            _mm256_cmpgt_epi8(lane, rel(32 * g as isize - 1)),
            _mm256_cmpgt_epi8(rel(m as isize), lane),
        );
        (at, ends, counted)
    };
    let mut total = 0u32;
    for g in 0..groups {
        let (at, ends, counted) = group(g);
        for y in ya..=yb {
            let edge_row = y == ya || y == yb;
            let o = y * w + xs + at;
            let p = load(o);
            let mut inner = exceeds(p, load(o - 2), load(o + 2));
            if (rows.vertical)(y) {
                inner = _mm256_or_si256(inner, exceeds(p, load(o - 2 * w), load(o + 2 * w)));
            }
            let end = exceeds(p, load(o - 1), load(o + 1));
            let mut bad = _mm256_blendv_epi8(inner, end, ends);
            // The rows next to the long sides are dimmed by their blur: no level test
            // there, and their ends are in the rounded corners.
            let keep = if edge_row {
                _mm256_andnot_si256(ends, counted)
            } else {
                if patch_test {
                    let toward = if s < 0 {
                        _mm256_subs_epu8(p, medv)
                    } else {
                        _mm256_subs_epu8(medv, p)
                    };
                    bad = _mm256_or_si256(bad, at_least(toward, patch1));
                }
                counted
            };
            total += (_mm256_movemask_epi8(_mm256_and_si256(bad, keep)) as u32).count_ones();
        }
    }
    Some(total)
}

/// Pixels `px[at + i]`, i < n, that are anomalous (one at a time: the rows that
/// [`interior_bad_sse2`] declines, and the reference it is tested against): |2·p − p(−2) − p(+2)| along the row, or
/// |2·p − u − d| with u, d at `up + i`, `down + i` (the same row for no vertical test), beyond
/// `dip`, or s·(med − p) > `patch`. `[dip, patch, med, s]`; every index from `at − 2` to
/// `at + n + 1` (and `up`, `down` up to `+ n − 1`) is in the frame.
fn count_anomalies(px: &[u8], [at, up, down]: [usize; 3], n: usize, [dip, patch, med, s]: [i32; 4]) -> u32 {
    let (dip, patch) = (dip.min(i16::MAX as i32) as i16, patch.min(i16::MAX as i32) as i16);
    let one = |i: usize| -> u32 {
        let p = px[at + i] as i16;
        let dh = 2 * p - px[at + i - 2] as i16 - px[at + i + 2] as i16;
        let dv = 2 * p - px[up + i] as i16 - px[down + i] as i16;
        ((dh.abs() > dip) | (dv.abs() > dip) | (s as i16 * (med as i16 - p) > patch)) as u32
    };
    (0..n).map(one).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn xorshift(state: &mut u64) -> u64 {
        *state ^= *state << 13;
        *state ^= *state >> 7;
        *state ^= *state << 17;
        *state
    }

    #[test]
    fn noise_scale_is_the_median_difference() {
        let mut state = 0x51ed_270bu64;
        let (w, h) = (140usize, 40usize);
        let mut scratch = vec![0u8; 64];
        for round in 0..400 {
            // Noise of a few levels, sometimes large spikes (differences beyond 255).
            let px: Vec<u8> = (0..w * h)
                .map(|_| {
                    let r = xorshift(&mut state);
                    if r.is_multiple_of(17) {
                        (r >> 8) as u8
                    } else {
                        120 + ((r >> 8) % (1 + round % 9)) as u8
                    }
                })
                .collect();
            let f = FrameRef {
                px: &px,
                width: w,
                height: h,
            };
            let blobs: Vec<Blob> = (0..round % 12)
                .map(|_| {
                    let r = xorshift(&mut state);
                    let (x0, y0) = (2 + (r % 60) as u16, (r >> 8) as u16 % 30);
                    Blob {
                        x0,
                        y0,
                        x1: x0 + 3 + ((r >> 16) % 70) as u16,
                        y1: y0 + ((r >> 24) % 10) as u16,
                        area: 1,
                        first_run: 0,
                        first_x: x0,
                    }
                })
                .collect();
            let mut d: Vec<u8> = Vec::new();
            for b in &blobs {
                let y = (b.y0 as usize + b.y1 as usize) / 2;
                let (xa, xb) = (b.x0 as usize + 3, (b.x1 as usize).saturating_sub(3));
                for x in xa..=xb {
                    let p = |x: usize| px[y * w + x] as i32;
                    d.push((2 * p(x) - p(x - 2) - p(x + 2)).unsigned_abs().min(255) as u8);
                }
            }
            d.sort_unstable();
            let want = if d.is_empty() {
                0.0
            } else {
                d[d.len().div_ceil(2) - 1] as f64 / (0.6745 * 6f64.sqrt())
            };
            assert_eq!(noise_scale(&f, &blobs, &mut scratch), want, "round {round}");
        }
    }

    #[test]
    fn differences_and_counts_in_lanes_equal_one_by_one() {
        let mut state = 0x0bad_cafeu64;
        for m in 0..100usize {
            let seg: Vec<u8> = (0..m + 4).map(|_| xorshift(&mut state) as u8).collect();
            let mut got = vec![0u8; m];
            second_differences(&seg, &mut got);
            let want: Vec<u8> = (0..m)
                .map(|i| {
                    (2 * seg[i + 2] as i32 - seg[i] as i32 - seg[i + 4] as i32)
                        .unsigned_abs()
                        .min(255) as u8
                })
                .collect();
            assert_eq!(got, want, "m {m}");
            let d: Vec<u8> = (0..32 * (m % 7)).map(|_| xorshift(&mut state) as u8).collect();
            for v in [0u8, 1, 17, 128, 254, 255] {
                assert_eq!(
                    count_at_most(&d, v),
                    d.iter().filter(|&&x| x <= v).count(),
                    "m {m} v {v}"
                );
            }
        }
    }

    #[test]
    fn nth_of_16_is_select_nth() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for round in 0..20_000 {
            // Few distinct values often (ties), the whole range sometimes.
            let m = if round % 2 == 0 { 4 } else { 256 };
            let v: [u8; 16] = std::array::from_fn(|_| (xorshift(&mut state) % m) as u8);
            for k in [0, 7, 8, 15] {
                let mut w = v;
                assert_eq!(nth_of_16(&v, k), *w.select_nth_unstable(k).1, "{v:?} k {k}");
            }
        }
    }

    #[test]
    fn interior_counts_of_all_rows_match_row_by_row() {
        let mut state = 0x0dd_ba11u64;
        let (w, h) = (64usize, 24usize);
        let (mut checked, mut declined, mut wide_checked, mut bytes_checked) = (0, 0, 0usize, 0usize);
        // Thresholds at the ends of the byte kernel's range, and past them.
        const EDGE_DIPS: [i32; 12] = [0, 1, 2, 3, 4, 254, 255, 256, 507, 508, 509, 510];
        for round in 0..6_000 {
            let px: Vec<u8> = (0..w * h)
                .map(|_| {
                    let r = xorshift(&mut state);
                    if round % 3 == 0 || r.is_multiple_of(29) {
                        (r >> 8) as u8
                    } else {
                        100 + ((r >> 8) % 13) as u8
                    }
                })
                .collect();
            let r = xorshift(&mut state);
            let (ya, xa) = (2 + (r % 21) as usize, 3 + ((r >> 8) % 30) as usize);
            let yb = ya + ((r >> 16) % 12) as usize;
            let n = 8 + ((r >> 24) % 30) as usize;
            if yb >= h || xa + n + 2 > w {
                continue;
            }
            let mid = (ya + yb) / 2;
            let rows = InteriorRows {
                ya,
                yb,
                xa,
                n,
                vertical: |y: usize| y + 1 >= mid && y <= mid + 1 && y >= ya + 2,
            };
            let params = [
                if round % 4 == 1 {
                    EDGE_DIPS[(r >> 32) as usize % EDGE_DIPS.len()]
                } else {
                    8 + (round % 25)
                },
                match round % 5 {
                    0 => i32::MAX,
                    1 => [0, 253, 254, 255, 300][(r >> 40) as usize % 5],
                    _ => 10 + (round % 7),
                },
                if round % 7 == 3 { (r >> 48) as u8 as i32 } else { 106 },
                if round % 2 == 0 { 1 } else { -1 },
            ];
            // Where the reads would leave the frame (rows ± 2 of a vertical row, the column
            // past a row end) there is no reference: the fast path must decline.
            let fits = xa + n + 3 <= w && (ya..=yb).all(|y| !(rows.vertical)(y) || y + 2 < h);
            #[cfg(target_arch = "x86_64")]
            {
                // SAFETY: SSE2 is part of the x86_64 baseline.
                let got = unsafe { interior_bad_sse2(&px, w, &rows, params) };
                assert_eq!(got.is_some(), fits, "round {round}");
                if let Some(got) = got {
                    assert_eq!(got, interior_bad_rows(&px, w, &rows, params), "round {round}");
                }
                if crate::edges::wide_lanes() {
                    // SAFETY: AVX2 is present (checked just now).
                    let wide = unsafe { interior_bad_avx2(&px, w, &rows, params) };
                    let wide_fits = fits && n >= 12 && xa >= 4 && xa + n + 4 <= w;
                    assert_eq!(wide.is_some(), wide_fits, "round {round}");
                    wide_checked += wide_fits as usize;
                    if let Some(wide) = wide {
                        assert_eq!(wide, interior_bad_rows(&px, w, &rows, params), "round {round} (AVX2)");
                    }
                    // SAFETY: AVX2 is present (checked above).
                    let bytes = unsafe { interior_bad_bytes_avx2(&px, w, &rows, params) };
                    if let Some(bytes) = bytes {
                        assert!(wide_fits, "round {round}: bytes where the AVX2 kernel declines");
                        let want = interior_bad_rows(&px, w, &rows, params);
                        assert_eq!(bytes, want, "round {round} (bytes) {params:?}");
                        bytes_checked += 1;
                    }
                }
            }
            if fits {
                checked += 1;
            } else {
                declined += 1;
            }
        }
        assert!(
            checked > 1_000 && declined > 10,
            "compared {checked}, declined {declined}"
        );
        assert!(
            !crate::edges::wide_lanes() || wide_checked > 1_000 && bytes_checked > 800,
            "compared {wide_checked} in AVX2, {bytes_checked} in bytes"
        );
    }

    #[test]
    fn anomaly_counts_match_pixel_by_pixel() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let w = 60usize;
        for round in 0..2_000 {
            let px: Vec<u8> = (0..w * 7)
                .map(|_| {
                    let r = xorshift(&mut state);
                    // A flat level with noise, and now and then a spike.
                    if r.is_multiple_of(23) {
                        (r >> 8) as u8
                    } else {
                        120 + ((r >> 8) % 9) as u8
                    }
                })
                .collect();
            let n = 1 + round % 50;
            let at = 3 * w + 2 + round % 5;
            let vertical = round % 3 != 0;
            let (up, down) = if vertical { (at - 2 * w, at + 2 * w) } else { (at, at) };
            let params = [
                10 + (round % 20) as i32,
                if round % 4 == 0 { i32::MAX } else { 15 },
                124,
                if round % 2 == 0 { 1 } else { -1 },
            ];
            let [dip, patch, med, s] = params;
            let want: u32 = (0..n)
                .map(|i| {
                    let p = px[at + i] as i32;
                    let dh = 2 * p - px[at + i - 2] as i32 - px[at + i + 2] as i32;
                    let dv = 2 * p - px[up + i] as i32 - px[down + i] as i32;
                    ((dh.abs() > dip) | (dv.abs() > dip) | (s * (med - p) > patch)) as u32
                })
                .sum();
            assert_eq!(
                count_anomalies(&px, [at, up, down], n, params),
                want,
                "round {round} n {n}"
            );
        }
    }
}
