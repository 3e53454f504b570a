//! Bit-packed binary images, thresholding and 3 × 3 morphology.
//!
//! A row is `words_per_row` u64 words, bit i of word w is pixel x = 64·w + i. Erosion and
//! dilation by the 3 × 3 square are three shifted ANDs (ORs) per row of words, so a
//! 132 × 45 frame is a few hundred word operations.

/// A binary image; pixels outside the frame count as background.
#[derive(Debug, Clone)]
pub struct BitImage {
    pub width: usize,
    pub height: usize,
    pub words_per_row: usize,
    pub bits: Vec<u64>,
}

impl BitImage {
    pub fn with_capacity(width: usize, height: usize) -> Self {
        let words_per_row = width.div_ceil(64).max(1);
        Self {
            width,
            height,
            words_per_row,
            bits: vec![0; words_per_row * height],
        }
    }

    /// Re-shapes for a frame of this size, reusing the buffer when it is large enough.
    pub fn reshape(&mut self, width: usize, height: usize) {
        self.width = width;
        self.height = height;
        self.words_per_row = width.div_ceil(64).max(1);
        let n = self.words_per_row * height;
        if self.bits.len() < n {
            self.bits.resize(n, 0);
        }
    }

    #[inline]
    pub fn row(&self, y: usize) -> &[u64] {
        &self.bits[y * self.words_per_row..(y + 1) * self.words_per_row]
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize) -> bool {
        x < self.width && y < self.height && (self.bits[y * self.words_per_row + x / 64] >> (x % 64)) & 1 == 1
    }

    fn last_word_mask(&self) -> u64 {
        match self.width % 64 {
            0 => u64::MAX,
            r => (1u64 << r) - 1,
        }
    }

    pub fn count_ones(&self) -> usize {
        self.bits[..self.words_per_row * self.height]
            .iter()
            .map(|w| w.count_ones() as usize)
            .sum()
    }
}

/// Sets bit = (pixel > t) for `above`, else bit = (pixel ≤ t).
pub fn threshold(pixels: &[u8], width: usize, height: usize, t: u8, above: bool, out: &mut BitImage) {
    out.reshape(width, height);
    let wpr = out.words_per_row;
    let m = out.last_word_mask();
    for y in 0..height {
        let row = &pixels[y * width..(y + 1) * width];
        let dst = &mut out.bits[y * wpr..(y + 1) * wpr];
        for (w, chunk) in row.chunks(64).enumerate() {
            dst[w] = pack_above(chunk, t);
        }
        if !above {
            for w in dst.iter_mut() {
                *w = !*w;
            }
            dst[wpr - 1] &= m;
        }
    }
}

/// Bits of (p > t) for up to 64 pixels.
#[inline]
fn pack_above(chunk: &[u8], t: u8) -> u64 {
    #[cfg(target_arch = "x86_64")]
    {
        if chunk.len() == 64 {
            // SAFETY: SSE2 is part of the x86_64 baseline; the chunk has 64 bytes.
            return unsafe { pack_above_sse2(chunk, t) };
        }
    }
    let mut w = 0u64;
    for (i, &p) in chunk.iter().enumerate() {
        w |= ((p > t) as u64) << i;
    }
    w
}

#[cfg(target_arch = "x86_64")]
#[inline]
unsafe fn pack_above_sse2(chunk: &[u8], t: u8) -> u64 {
    use std::arch::x86_64::*;
    debug_assert_eq!(chunk.len(), 64);
    // Unsigned p > t is signed (p ^ 0x80) > (t ^ 0x80).
    // SAFETY: the caller guarantees 64 readable bytes; loads are unaligned.
    unsafe {
        let bias = _mm_set1_epi8(i8::MIN);
        let tv = _mm_set1_epi8((t ^ 0x80) as i8);
        let mut w = 0u64;
        for k in 0..4 {
            let v = _mm_loadu_si128(chunk.as_ptr().add(16 * k) as *const __m128i);
            let gt = _mm_cmpgt_epi8(_mm_xor_si128(v, bias), tv);
            w |= (_mm_movemask_epi8(gt) as u16 as u64) << (16 * k);
        }
        w
    }
}

/// 3 × 3 erosion (`erode`) or dilation of `src` into `dst`, using `tmp` as scratch: the
/// horizontal pass (the pixel and its left and right neighbours, with carries between
/// words) into `tmp`, then the vertical pass (rows above and below) into `dst`.
///
/// Pixels outside the frame are background, so erosion eats into a blob at the border (and
/// closing takes its border row away): whether a blob touches the frame's edge is judged on
/// the thresholded image, before morphology (see the detector).
pub fn morph3(src: &BitImage, dst: &mut BitImage, tmp: &mut BitImage, erode: bool) {
    if erode {
        morph3_impl::<true>(src, dst, tmp);
    } else {
        morph3_impl::<false>(src, dst, tmp);
    }
}

#[inline(always)]
fn op3<const ERODE: bool>(a: u64, b: u64, c: u64) -> u64 {
    if ERODE {
        a & b & c
    } else {
        a | b | c
    }
}

fn morph3_impl<const ERODE: bool>(src: &BitImage, dst: &mut BitImage, tmp: &mut BitImage) {
    let (w, h, wpr) = (src.width, src.height, src.words_per_row);
    dst.reshape(w, h);
    tmp.reshape(w, h);
    let n = wpr * h;
    if n == 0 {
        return;
    }
    let last = src.last_word_mask();
    // Frames up to 256 px wide (the on-line ROI is 132): one pass with the rows in registers.
    match wpr {
        1 => return morph3_narrow::<ERODE, 1>(&src.bits[..n], &mut dst.bits[..n], last),
        2 => return morph3_narrow::<ERODE, 2>(&src.bits[..n], &mut dst.bits[..n], last),
        3 => return morph3_narrow::<ERODE, 3>(&src.bits[..n], &mut dst.bits[..n], last),
        4 => return morph3_narrow::<ERODE, 4>(&src.bits[..n], &mut dst.bits[..n], last),
        _ => {}
    }
    {
        let s = &src.bits[..n];
        let t = &mut tmp.bits[..n];
        horizontal::<ERODE>(s, t, wpr, last);
    }
    let t = &tmp.bits[..n];
    let d = &mut dst.bits[..n];
    if h == 1 {
        for (d, &c) in d.iter_mut().zip(t) {
            *d = op3::<ERODE>(c, 0, 0);
        }
        return;
    }
    for i in 0..wpr {
        d[i] = op3::<ERODE>(t[i], 0, t[i + wpr]);
    }
    for i in wpr..n - wpr {
        d[i] = op3::<ERODE>(t[i], t[i - wpr], t[i + wpr]);
    }
    for i in n - wpr..n {
        d[i] = op3::<ERODE>(t[i], t[i - wpr], 0);
    }
}

/// [`morph3`] for rows of `WPR` words in one pass: each row's horizontal result is made
/// once and kept for the two output rows that also need it.
#[inline(always)]
fn morph3_narrow<const ERODE: bool, const WPR: usize>(s: &[u64], d: &mut [u64], last: u64) {
    let horizontal_row = |row: &[u64]| -> [u64; WPR] {
        let mut r = [0u64; WPR];
        r.copy_from_slice(row);
        // Bits beyond the width count as outside (background).
        r[WPR - 1] &= last;
        let mut out = [0u64; WPR];
        for k in 0..WPR {
            let prev = if k > 0 { r[k - 1] } else { 0 };
            let next = if k + 1 < WPR { r[k + 1] } else { 0 };
            let left = (r[k] << 1) | (prev >> 63); // bit x holds pixel x−1
            let right = (r[k] >> 1) | (next << 63); // bit x holds pixel x+1
            out[k] = op3::<ERODE>(r[k], left, right);
        }
        out[WPR - 1] &= last;
        out
    };
    let mut rows = s.chunks_exact(WPR);
    let mut above = [0u64; WPR];
    let mut cur = rows.next().map_or([0; WPR], horizontal_row);
    for drow in d.chunks_exact_mut(WPR) {
        let below = rows.next().map_or([0; WPR], horizontal_row);
        for k in 0..WPR {
            drow[k] = op3::<ERODE>(cur[k], above[k], below[k]);
        }
        above = cur;
        cur = below;
    }
}

/// The horizontal pass of [`morph3`] over rows of `wpr` words.
#[inline(always)]
fn horizontal<const ERODE: bool>(s: &[u64], t: &mut [u64], wpr: usize, last: u64) {
    for (srow, trow) in s.chunks_exact(wpr).zip(t.chunks_exact_mut(wpr)) {
        // Bits beyond the width count as outside (background).
        let mut prev = 0u64;
        let mut cur = if wpr == 1 { srow[0] & last } else { srow[0] };
        for k in 0..wpr {
            let next = if k + 1 >= wpr {
                0
            } else if k + 2 == wpr {
                srow[k + 1] & last
            } else {
                srow[k + 1]
            };
            let left = (cur << 1) | (prev >> 63); // bit x holds pixel x−1
            let right = (cur >> 1) | (next << 63); // bit x holds pixel x+1
            trow[k] = op3::<ERODE>(cur, left, right);
            prev = cur;
            cur = next;
        }
        trow[wpr - 1] &= last;
    }
}

/// Opening (erosion, then dilation) by the 3 × 3 square: removes specks and bridges up to
/// two pixels wide, keeps larger shapes. The result is written back into `img`.
pub fn open3(img: &mut BitImage, a: &mut BitImage, b: &mut BitImage) {
    morph3(img, a, b, true);
    morph3(a, img, b, false);
}

/// Closing (dilation, then erosion) by the 3 × 3 square: fills holes and notches up to two
/// pixels wide. The result is written back into `img`.
pub fn close3(img: &mut BitImage, a: &mut BitImage, b: &mut BitImage) {
    morph3(img, a, b, false);
    morph3(a, img, b, true);
}

/// Thresholds with a per-column threshold for each tile row: pixel (x, y) is foreground
/// when `pixel > thr[row_tile[y]·width + x]` (`above`), else when it is ≤.
pub fn threshold_by_column(
    pixels: &[u8],
    width: usize,
    height: usize,
    thr: &[u8],
    row_tile: &[u8],
    above: bool,
    out: &mut BitImage,
) {
    out.reshape(width, height);
    let wpr = out.words_per_row;
    let mask = out.last_word_mask();
    #[cfg(target_arch = "x86_64")]
    if width >= 16 {
        // Every row of `pixels`, every tile row of `thr` that `row_tile` names, and every
        // word of `out`, checked once for the whole frame.
        let tiles = row_tile[..height].iter().map(|&t| t as usize + 1).max().unwrap_or(0);
        assert!(pixels.len() >= width * height && thr.len() >= tiles * width && out.bits.len() >= wpr * height);
        if crate::edges::wide_lanes() {
            // SAFETY: AVX2 is present (checked just now); the bounds are checked above.
            unsafe { threshold_frame_avx2(pixels, width, height, thr, row_tile, above, &mut out.bits, wpr, mask) };
        } else {
            // SAFETY: SSE2 is part of the x86_64 baseline; the bounds are checked above.
            unsafe { threshold_frame_sse2(pixels, width, height, thr, row_tile, above, &mut out.bits, wpr, mask) };
        }
        return;
    }
    for y in 0..height {
        let row = &pixels[y * width..(y + 1) * width];
        let t = &thr[row_tile[y] as usize * width..(row_tile[y] as usize + 1) * width];
        let dst = &mut out.bits[y * wpr..(y + 1) * wpr];
        for (w, (chunk, tc)) in row.chunks(64).zip(t.chunks(64)).enumerate() {
            dst[w] = pack_above_each(chunk, tc);
        }
        if !above {
            for w in dst.iter_mut() {
                *w = !*w;
            }
            dst[wpr - 1] &= mask;
        }
    }
}

/// [`threshold_by_column`] for frames at least 16 px wide: sixteen pixels a compare,
/// the last, partial group from the row's last 16 bytes, shifted; complemented for `!above`.
///
/// # Safety
/// `pixels` holds `height` rows of `width` ≥ 16, `thr` the tile rows `row_tile` names,
/// `bits` `height` rows of `wpr` = ⌈width/64⌉ words.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse2")]
#[allow(clippy::too_many_arguments)]
unsafe fn threshold_frame_sse2(
    pixels: &[u8],
    width: usize,
    height: usize,
    thr: &[u8],
    row_tile: &[u8],
    above: bool,
    bits: &mut [u64],
    wpr: usize,
    mask: u64,
) {
    // SAFETY: the caller's bounds; SSE2 is part of the x86_64 baseline.
    unsafe {
        threshold_rows(
            pixels,
            width,
            height,
            thr,
            row_tile,
            above,
            bits,
            wpr,
            mask,
            |row, t, i| {
                above16(row, t, i) as u64
                    | (above16(row, t, i + 16) as u64) << 16
                    | (above16(row, t, i + 32) as u64) << 32
                    | (above16(row, t, i + 48) as u64) << 48
            },
        )
    }
}

/// [`threshold_frame_sse2`] with the whole words 32 pixels a compare (the same bits).
///
/// # Safety
/// AVX2 must be present; the bounds as for [`threshold_frame_sse2`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2,lzcnt,popcnt")]
#[allow(clippy::too_many_arguments)]
unsafe fn threshold_frame_avx2(
    pixels: &[u8],
    width: usize,
    height: usize,
    thr: &[u8],
    row_tile: &[u8],
    above: bool,
    bits: &mut [u64],
    wpr: usize,
    mask: u64,
) {
    use std::arch::x86_64::*;
    let bias = _mm256_set1_epi8(i8::MIN);
    // Bits of p > t for the 32 pixels from i.
    let above32 = |row: *const u8, t: *const u8, i: usize| -> u32 {
        // SAFETY: i + 32 ≤ 64·⌊width/64⌋ ≤ width for both rows (`threshold_rows`' whole words).
        let (v, tv) = unsafe {
            (
                _mm256_loadu_si256(row.add(i) as *const __m256i),
                _mm256_loadu_si256(t.add(i) as *const __m256i),
            )
        };
        // Unsigned p > t is signed (p ^ 0x80) > (t ^ 0x80).
        _mm256_movemask_epi8(_mm256_cmpgt_epi8(_mm256_xor_si256(v, bias), _mm256_xor_si256(tv, bias))) as u32
    };
    // SAFETY: the caller's bounds; AVX2 is present (the caller's contract).
    unsafe {
        threshold_rows(
            pixels,
            width,
            height,
            thr,
            row_tile,
            above,
            bits,
            wpr,
            mask,
            |row, t, i| above32(row, t, i) as u64 | (above32(row, t, i + 32) as u64) << 32,
        )
    }
}

/// Bits of p > t for the sixteen pixels from `i` of a row and its thresholds.
///
/// # Safety
/// `i + 16` bytes are readable at `row` and at `t`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn above16(row: *const u8, t: *const u8, i: usize) -> u32 {
    use std::arch::x86_64::*;
    // SAFETY: the caller's bounds; SSE2 is part of the x86_64 baseline.
    unsafe {
        let (v, tv) = (
            _mm_loadu_si128(row.add(i) as *const __m128i),
            _mm_loadu_si128(t.add(i) as *const __m128i),
        );
        // Unsigned p > t is signed (p ^ 0x80) > (t ^ 0x80).
        let bias = _mm_set1_epi8(i8::MIN);
        _mm_movemask_epi8(_mm_cmpgt_epi8(_mm_xor_si128(v, bias), _mm_xor_si128(tv, bias))) as u32
    }
}

/// The rows of [`threshold_frame_sse2`] and [`threshold_frame_avx2`]: `word(row, t, i)`
/// gives the bits of the whole word of pixels from i (a multiple of 64), the row's last,
/// partial word comes sixteen pixels a compare, from its last 16 bytes shifted where fewer
/// are left; complemented for `!above`. (Inlined always, into the function whose
/// instructions `word` uses.)
///
/// # Safety
/// The bounds as for [`threshold_frame_sse2`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn threshold_rows(
    pixels: &[u8],
    width: usize,
    height: usize,
    thr: &[u8],
    row_tile: &[u8],
    above: bool,
    bits: &mut [u64],
    wpr: usize,
    mask: u64,
    word: impl Fn(*const u8, *const u8, usize) -> u64,
) {
    let words = width / 64;
    let rem = width - 64 * words;
    let flip = if above { 0 } else { !0u64 };
    for y in 0..height {
        // SAFETY: row y of the pixels, its tile row of thresholds and row y of the words are
        // inside their slices (the caller's bounds).
        let (row, t, dst) = unsafe {
            (
                pixels.as_ptr().add(y * width),
                thr.as_ptr().add(row_tile[y] as usize * width),
                bits.as_mut_ptr().add(y * wpr),
            )
        };
        for k in 0..words {
            // SAFETY: word k < wpr of row y.
            unsafe { *dst.add(k) = word(row, t, 64 * k) ^ flip };
        }
        if rem > 0 {
            let i = 64 * words;
            let mut w = 0u64;
            // SAFETY (the loads): i + 16·(j + 1) ≤ width, and width − 16 ≥ 0.
            for j in 0..rem / 16 {
                w |= (unsafe { above16(row, t, i + 16 * j) } as u64) << (16 * j);
            }
            if !rem.is_multiple_of(16) {
                // The row's last 16 bytes, shifted down to the missing pixels.
                w |= ((unsafe { above16(row, t, width - 16) } >> (16 - rem % 16)) as u64) << (16 * (rem / 16));
            }
            // SAFETY: word `words` < wpr of row y.
            unsafe { *dst.add(words) = (w ^ flip) & mask };
        } else if !above {
            // SAFETY: the row's last word.
            unsafe { *dst.add(wpr - 1) &= mask };
        }
    }
}

/// Bits of (p[i] > t[i]) for up to 64 pixels (rows too narrow for [`threshold_frame_sse2`]).
#[inline]
fn pack_above_each(chunk: &[u8], t: &[u8]) -> u64 {
    let mut w = 0u64;
    for (i, (&p, &q)) in chunk.iter().zip(t).enumerate() {
        w |= ((p > q) as u64) << i;
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;

    fn from_rows(rows: &[&str]) -> BitImage {
        let (w, h) = (rows[0].len(), rows.len());
        let px: Vec<u8> = rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| if b == b'#' { 255 } else { 0 }))
            .collect();
        let mut img = BitImage::with_capacity(w, h);
        threshold(&px, w, h, 127, true, &mut img);
        img
    }

    fn to_rows(img: &BitImage) -> Vec<String> {
        (0..img.height)
            .map(|y| (0..img.width).map(|x| if img.get(x, y) { '#' } else { '.' }).collect())
            .collect()
    }

    #[test]
    fn column_thresholds_pack_every_width() {
        let mut state = 0x853c_49e6_748f_ea9bu64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for w in [1usize, 15, 16, 17, 31, 63, 64, 65, 80, 127, 128, 132, 150, 200, 659] {
            let h = 5;
            let px: Vec<u8> = (0..w * h).map(|_| next() as u8).collect();
            let thr: Vec<u8> = (0..w * 2).map(|_| next() as u8).collect();
            let row_tile: Vec<u8> = (0..h).map(|y| (y % 2) as u8).collect();
            for above in [true, false] {
                let mut img = BitImage::with_capacity(w, h);
                threshold_by_column(&px, w, h, &thr, &row_tile, above, &mut img);
                for y in 0..h {
                    for x in 0..w {
                        let fg = px[y * w + x] > thr[(y % 2) * w + x];
                        assert_eq!(img.get(x, y), fg == above, "w {w} x {x} y {y} above {above}");
                    }
                }
                let ones: usize = (0..h).map(|y| (0..w).filter(|&x| img.get(x, y)).count()).sum();
                assert_eq!(img.count_ones(), ones, "bits beyond the width stay clear");
            }
        }
    }

    #[test]
    fn threshold_packs_every_width() {
        for w in [1usize, 5, 63, 64, 65, 127, 128, 132, 200] {
            let px: Vec<u8> = (0..w * 3).map(|i| if i % 3 == 0 { 200 } else { 10 }).collect();
            let mut img = BitImage::with_capacity(w, 3);
            threshold(&px, w, 3, 100, true, &mut img);
            for y in 0..3 {
                for x in 0..w {
                    assert_eq!(img.get(x, y), (y * w + x) % 3 == 0, "w {w} x {x} y {y}");
                }
            }
            let mut inv = BitImage::with_capacity(w, 3);
            threshold(&px, w, 3, 100, false, &mut inv);
            assert_eq!(img.count_ones() + inv.count_ones(), w * 3);
        }
    }

    #[test]
    fn opening_removes_specks_and_keeps_blocks() {
        let mut img = from_rows(&[
            "..........",
            ".####...#.",
            ".####.....",
            ".####..#..",
            "......###.",
            "#.........",
        ]);
        let (mut a, mut b) = (BitImage::with_capacity(1, 1), BitImage::with_capacity(1, 1));
        open3(&mut img, &mut a, &mut b);
        assert_eq!(
            to_rows(&img),
            vec![
                "..........",
                ".####.....",
                ".####.....",
                ".####.....",
                "..........",
                ".........."
            ]
        );
    }

    #[test]
    fn outside_the_frame_is_background() {
        let full = from_rows(&["####", "####", "####"]);
        let (mut e, mut t) = (BitImage::with_capacity(1, 1), BitImage::with_capacity(1, 1));
        morph3(&full, &mut e, &mut t, true);
        assert_eq!(to_rows(&e), vec!["....", ".##.", "...."]);
        // Opening keeps a thick blob at the border; closing does not grow one into it.
        let rows = ["######....", "######....", "######....", "..........", ".........."];
        let (mut a, mut b) = (BitImage::with_capacity(1, 1), BitImage::with_capacity(1, 1));
        let mut img = from_rows(&rows);
        open3(&mut img, &mut a, &mut b);
        assert_eq!(to_rows(&img), rows.map(String::from).to_vec());
        let mut img = from_rows(&["..........", ".######...", ".######...", ".######...", ".........."]);
        close3(&mut img, &mut a, &mut b);
        assert_eq!(to_rows(&img)[0], "..........");
    }

    #[test]
    fn morphology_matches_a_pixel_by_pixel_reference() {
        let mut state = 0x853c_49e6_748f_ea9bu64;
        for &w in &[1usize, 5, 63, 64, 65, 70, 127, 128, 129, 132, 150, 192, 193, 260] {
            for h in [1usize, 2, 7] {
                let px: Vec<u8> = (0..w * h)
                    .map(|_| {
                        state ^= state << 13;
                        state ^= state >> 7;
                        state ^= state << 17;
                        if state % 5 < 3 {
                            255
                        } else {
                            0
                        }
                    })
                    .collect();
                let mut img = BitImage::with_capacity(w, h);
                threshold(&px, w, h, 127, true, &mut img);
                for erode in [true, false] {
                    let (mut d, mut t) = (BitImage::with_capacity(1, 1), BitImage::with_capacity(1, 1));
                    morph3(&img, &mut d, &mut t, erode);
                    for y in 0..h {
                        for x in 0..w {
                            let mut all = true;
                            let mut any = false;
                            for dy in -1i64..=1 {
                                for dx in -1i64..=1 {
                                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                                    let v = xx >= 0 && yy >= 0 && img.get(xx as usize, yy as usize);
                                    all &= v;
                                    any |= v;
                                }
                            }
                            assert_eq!(d.get(x, y), if erode { all } else { any }, "w {w} h {h} x {x} y {y}");
                        }
                    }
                    let ones: usize = (0..h).map(|y| (0..w).filter(|&x| d.get(x, y)).count()).sum();
                    assert_eq!(d.count_ones(), ones, "bits beyond the width stay clear");
                }
            }
        }
    }

    #[test]
    fn erosion_at_word_boundaries() {
        // 70 px wide: the second word holds 6 pixels; a gap at x = 64 erodes its neighbours,
        // and the frame's edges erode the first and last pixel and the outer rows.
        let row: String = (0..70).map(|x| if x == 64 { '.' } else { '#' }).collect();
        let img = from_rows(&[&row, &row, &row]);
        let (mut e, mut t) = (BitImage::with_capacity(1, 1), BitImage::with_capacity(1, 1));
        morph3(&img, &mut e, &mut t, true);
        let want: String = (0..70)
            .map(|x| {
                if (63..=65).contains(&x) || x == 0 || x == 69 {
                    '.'
                } else {
                    '#'
                }
            })
            .collect();
        let none = ".".repeat(70);
        assert_eq!(to_rows(&e), vec![none.clone(), want, none]);
    }
}
