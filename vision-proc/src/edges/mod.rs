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
pub struct LnTable(pub(crate) Box<[f32; 512]>);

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
}

/// Largest offset of a fitted vertex from its peak sample, px: beyond it the samples do
/// not describe one peak.
pub const MAX_PEAK_OFFSET: f32 = 0.75;

/// The vertex's offset from the peak sample, δ = −p/κ + q = p·s² + q, from a sample's two
/// terms and the squared width s² = −1/κ of the log-gradient's parabola (κ < 0 its
/// curvature; the width is known per frame, so the division is made once, not per profile).
///
/// The derivative of a blurred step is the line-spread function, close to a Gaussian,
/// whose logarithm is a parabola of curvature −1/s². With s known for the frame (all
/// edges share the optics), only the parabola's offset and slope are fitted, by
/// weighted least squares over the samples near the peak. That is less noisy than a
/// free three-point fit and works with samples missing at the frame's border.
#[inline(always)]
pub fn peak_offset(p: f32, q: f32, width2: f32) -> f32 {
    p * width2 + q
}

/// Room past the last slot of a [`PeakSlots`]: the SIMD kernels store whole groups of
/// lanes, some past the end of the profiles they were given.
pub const SLOT_SLACK: usize = 32;

/// Gradient peaks of many profiles as columns (one slot per profile, whether it has a peak
/// or not), the form in which the SIMD kernels store their lanes. A slot holds a
/// [`PeakSample`] where `valid` is 1.
#[derive(Debug, Clone, Default)]
pub struct PeakSlots {
    pub k: Vec<f32>,
    pub g: Vec<f32>,
    pub lb: Vec<f32>,
    pub curvature: Vec<f32>,
    /// The two terms of the peak's offset, δ = −p/κ + q (see [`peak_offset`]).
    pub p: Vec<f32>,
    pub q: Vec<f32>,
    pub valid: Vec<u8>,
    len: usize,
}

impl PeakSlots {
    pub fn with_capacity(n: usize) -> Self {
        let mut s = Self::default();
        s.grow(n + SLOT_SLACK);
        s
    }

    fn grow(&mut self, n: usize) {
        for v in [
            &mut self.k,
            &mut self.g,
            &mut self.lb,
            &mut self.curvature,
            &mut self.p,
            &mut self.q,
        ] {
            v.resize(n, 0.0);
        }
        self.valid.resize(n, 0);
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends `n` slots without peaks and returns the index of the first. Allocates only
    /// when the frame needs more slots than any before.
    #[inline]
    pub fn extend(&mut self, n: usize) -> usize {
        let start = self.len;
        let need = start + n + SLOT_SLACK;
        if self.k.len() < need {
            self.grow(need.max(2 * self.k.len()));
        }
        // In words of eight (into the slack past the slots): a side's few dozen slots, for
        // which a call to memset costs more than the stores.
        for w in self.valid[start..start + n.next_multiple_of(8)].chunks_exact_mut(8) {
            w.copy_from_slice(&[0; 8]);
        }
        self.len += n;
        start
    }

    /// Raw pointers to the arrays for the SIMD stores (all arrays have the same length).
    #[cfg(target_arch = "x86_64")]
    pub(crate) fn lanes(&mut self) -> side::Lanes {
        // The shortest array (all have the same length unless a caller changed one of the
        // public vectors): every store the kernels check against `len` is then inside all.
        let len = [
            self.k.len(),
            self.g.len(),
            self.lb.len(),
            self.curvature.len(),
            self.p.len(),
            self.q.len(),
            self.valid.len(),
        ]
        .into_iter()
        .min()
        .unwrap_or(0);
        side::Lanes {
            k: self.k.as_mut_ptr(),
            g: self.g.as_mut_ptr(),
            lb: self.lb.as_mut_ptr(),
            curvature: self.curvature.as_mut_ptr(),
            p: self.p.as_mut_ptr(),
            q: self.q.as_mut_ptr(),
            valid: self.valid.as_mut_ptr(),
            len,
        }
    }

    /// Stores a peak in slot `i` (< `len`).
    #[inline]
    pub fn set(&mut self, i: usize, s: &PeakSample) {
        self.k[i] = s.k;
        self.g[i] = s.g;
        self.lb[i] = s.lb;
        self.curvature[i] = s.curvature;
        self.p[i] = s.p;
        self.q[i] = s.q;
        self.valid[i] = 1;
    }

    /// The peak of slot `i`, if it has one.
    pub fn get(&self, i: usize) -> Option<PeakSample> {
        (self.valid[i] != 0).then(|| PeakSample {
            k: self.k[i],
            g: self.g[i],
            lb: self.lb[i],
            curvature: self.curvature[i],
            p: self.p[i],
            q: self.q[i],
        })
    }
}

mod side;
pub use side::{
    long_side_peaks, short_rows_peaks, short_side_peaks, simd, wide_lanes, ShortRow, SideFrame, Simd, MAX_DRIFT,
};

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

    /// The reference for the kernels: a profile's own peak, kept within the drift and made
    /// local as the kernels do.
    fn reference(
        p: &Profile,
        near: f32,
        sign: i32,
        reach: usize,
        frame: SideFrame,
        ln: &LnTable,
    ) -> Option<PeakSample> {
        let mut s = p.peak_sample(near, sign, 20, reach, ln)?;
        if (s.k - frame.edge).abs() > MAX_DRIFT {
            return None;
        }
        s.k -= frame.origin;
        Some(s)
    }

    /// Long sides on random frames (noise, ties, saturated and flat runs), every width and
    /// height from tiny to a few words, rows c − 4 ..= c + 4 inside and outside the frame:
    /// every SIMD level the CPU has gives the narrow kernels' slots bit for bit.
    #[test]
    fn long_sides_agree_at_every_simd_level() {
        let ln = LnTable::default();
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut wide_groups = 0usize;
        for round in 0..1500 {
            let w = [1usize, 2, 7, 16, 31, 32, 33, 63, 64, 65, 96, 129, 200][round % 13];
            let h = 1 + (next() % 24) as usize;
            let px: Vec<u8> = (0..w * h)
                .map(|_| match next() % 8 {
                    0 => 0,
                    1 => 255,
                    2 => 128,
                    _ => (next() % 256) as u8,
                })
                .collect();
            let x0 = (next() as usize) % w;
            let n = 1 + (next() as usize) % (w - x0);
            let c = (next() % (h as u64 + 8)) as isize - 4;
            let sign = if next() % 2 == 0 { 1 } else { -1 };
            let min_g = (next() % 40) as i32 - 2;
            let frame = SideFrame {
                edge: c as f32 - 0.5,
                origin: 1.25,
            };
            let slots_at = |level: Simd| {
                let mut slots = PeakSlots::with_capacity(4);
                let base = slots.extend(n);
                side::long_side_peaks_in(&px, w, h, x0, n, c, sign, min_g, &ln, &mut slots, base, frame, level);
                (0..n).map(|i| format!("{:?}", slots.get(base + i))).collect::<Vec<_>>()
            };
            let want = slots_at(Simd::Narrow);
            for level in [Simd::Avx2, Simd::Avx512].into_iter().filter(|&l| l <= simd()) {
                assert_eq!(
                    slots_at(level),
                    want,
                    "round {round}: {level:?}, {w} × {h}, x0 {x0} n {n} c {c}"
                );
            }
            wide_groups +=
                (simd() >= Simd::Avx512 && (c + 4) as usize * w + x0 + n.next_multiple_of(32) <= px.len()) as usize;
        }
        assert!(
            simd() < Simd::Avx512 || wide_groups > 100,
            "{wide_groups} sides in AVX-512"
        );
    }

    #[test]
    fn batched_sides_equal_profile_by_profile() {
        let ln = LnTable::default();
        let (w, h) = (70usize, 20usize);
        for (edge, near) in [
            (8.3f32, 7.5f32),
            (8.3, 8.5),
            (1.4, 0.5),
            (1.4, 1.5),
            (17.8, 17.5),
            (0.6, -0.5),
        ] {
            let c = (near + 0.5).max(0.0) as isize;
            let frame = SideFrame {
                edge: near,
                origin: 3.25,
            };
            // Every kernel: eight columns at a time, sixteen where the CPU has AVX2, and
            // thirty-two where it has AVX-512.
            for (sign, wide) in [Simd::Narrow, Simd::Avx2, Simd::Avx512]
                .into_iter()
                .flat_map(|w| [(1, w), (-1, w)])
            {
                if wide > simd() {
                    continue;
                }
                let px = step_frame(w, h, edge, 6);
                let mut slots = PeakSlots::with_capacity(4);
                let base = slots.extend(60);
                side::long_side_peaks_in(&px, w, h, 3, 60, c, sign, 20, &ln, &mut slots, base, frame, wide);
                for i in 0..60 {
                    let col = Profile {
                        px: &px,
                        base: 3 + i,
                        step: w,
                        len: h,
                    };
                    let want = reference(&col, near, sign, 1, frame, &ln);
                    // Debug form, so that a NaN curvature compares equal to itself.
                    assert_eq!(
                        format!("{:?}", slots.get(base + i)),
                        format!("{want:?}"),
                        "edge {edge} near {near} sign {sign} {wide:?} column {}",
                        3 + i
                    );
                }
                if sign == 1 && c >= 2 {
                    assert!(
                        (0..60).any(|i| slots.get(base + i).is_some()),
                        "edge {edge}: peaks found"
                    );
                }
            }
        }
        // The short sides: rows of the transposed frame (a vertical step), reach 2, any
        // count of rows (groups of eight and a remainder).
        // Also with columns c − 4 ..= c + 4 past the frame's left and right edges.
        for (edge, near) in [
            (30.3f32, 29.5f32),
            (30.3, 30.5),
            (5.2, 4.5),
            (64.4, 64.5),
            (2.2, 1.5),
            (0.8, -0.5),
            (68.1, 68.5),
            (67.2, 66.5),
        ] {
            let c = (near + 0.5).max(0.0) as usize;
            let frame = SideFrame {
                edge: near,
                origin: -1.5,
            };
            let col_major = step_frame(h, w, edge, 6);
            let px: Vec<u8> = (0..w * h).map(|i| col_major[(i % w) * h + i / w]).collect();
            // Every kernel width the CPU has.
            let levels = [Simd::Narrow, Simd::Avx2].into_iter().filter(|&l| l <= simd());
            for (sign, level) in levels.flat_map(|l| [(1, l), (-1, l)]) {
                for n in [1usize, 7, 8, 9, 17] {
                    let mut slots = PeakSlots::with_capacity(4);
                    let base = slots.extend(n);
                    side::short_side_peaks_in(&px, w, 2, n, c, sign, 20, &ln, &mut slots, base, frame, level);
                    for i in 0..n {
                        let row = Profile {
                            px: &px,
                            base: (2 + i) * w,
                            step: 1,
                            len: w,
                        };
                        let want = reference(&row, near, sign, 2, frame, &ln);
                        assert_eq!(
                            format!("{:?}", slots.get(base + i)),
                            format!("{want:?}"),
                            "edge {edge} near {near} sign {sign} n {n} {level:?} row {}",
                            2 + i
                        );
                    }
                    if sign == 1 {
                        assert!(
                            (0..n).any(|i| slots.get(base + i).is_some()),
                            "edge {edge}: peaks found"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn packed_rows_equal_side_by_side() {
        // Rows of many short sides in one queue (mixed signs, columns, frames, some whose
        // nine columns leave the frame) against each row measured on its own.
        let ln = LnTable::default();
        let (w, h) = (70usize, 20usize);
        let col_major = step_frame(h, w, 30.3, 6);
        let mut px: Vec<u8> = (0..w * h).map(|i| col_major[(i % w) * h + i / w]).collect();
        // A second, falling step further right.
        for y in 0..h {
            for x in 45..w {
                px[y * w + x] = 255 - px[y * w + x].min(200);
            }
        }
        let mut rows = Vec::new();
        let mut state = 0x51f1_5eedu32;
        for k in 0..61 {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            // Rows 40..44 leave the frame (their group goes row by row); the other groups
            // of eight are measured together.
            let c = if (40..44).contains(&k) {
                [2u32, 67, 3, 66][k % 4]
            } else {
                [30u32, 31, 29, 45, 46, 4, 65][k % 7]
            };
            rows.push(ShortRow {
                y: (state >> 16) % h as u32,
                c,
                falling: (state >> 8) & 1 == 1,
                frame: SideFrame {
                    edge: c as f32 - 0.5 + ((state >> 4) & 1) as f32,
                    origin: (k % 5) as f32 - 2.25,
                },
            });
        }
        // Every kernel width the CPU has (groups of 8 or 16 rows).
        for level in [Simd::Narrow, Simd::Avx2] {
            if level > simd() {
                continue;
            }
            let mut packed = PeakSlots::with_capacity(4);
            let base = packed.extend(rows.len());
            side::short_rows_peaks_in(&px, w, &rows, 20, &ln, &mut packed, base, level);
            let mut found = 0;
            for (i, r) in rows.iter().enumerate() {
                let mut one = PeakSlots::with_capacity(4);
                let b = one.extend(1);
                let sign = if r.falling { -1 } else { 1 };
                short_side_peaks(
                    &px,
                    w,
                    r.y as usize,
                    1,
                    r.c as usize,
                    sign,
                    20,
                    &ln,
                    &mut one,
                    b,
                    r.frame,
                );
                assert_eq!(
                    format!("{:?}", packed.get(base + i)),
                    format!("{:?}", one.get(b)),
                    "{level:?} row {i}: {r:?}"
                );
                found += one.get(b).is_some() as usize;
            }
            assert!(found > 10, "peaks found: {found}");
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
            // Lane i of a kernel's [g, ln g, curvature, p, q] against the reference peak.
            let check = |parts: &[&[f32]; 5], i: usize, k: f32, g: [u16; 5], reach: usize, what: &str| {
                let got = PeakSample {
                    k,
                    g: parts[0][i],
                    lb: parts[1][i],
                    curvature: parts[2][i],
                    p: parts[3][i],
                    q: parts[4][i],
                };
                let want = if reach == 2 {
                    PeakSample::new::<2>(k, g, &ln)
                } else {
                    PeakSample::new::<1>(k, g, &ln)
                };
                assert_eq!(bits(&got), bits(&want), "{what} reach {reach}, {g:?}");
            };
            // The kernels' arithmetic: reach 2, and reach 1 as reach 2 with the outer two
            // differences zero.
            #[cfg(target_arch = "x86_64")]
            for (reach, gs) in [(2, gs), (1, gs.map(|g| [0, g[1], g[2], g[3], 0]))] {
                let parts = side::peak_parts4(gs, &ln);
                for i in 0..4 {
                    check(&parts.each_ref().map(|v| &v[..]), i, ks[i], gs[i], reach, "SSE2");
                }
            }
            // The AVX2 arithmetic, eight peaks at a time (these four and four more).
            #[cfg(target_arch = "x86_64")]
            if simd() >= Simd::Avx2 {
                let more: [[u16; 5]; 4] = std::array::from_fn(|_| std::array::from_fn(|_| next(m) as u16));
                let eight: [[u16; 5]; 8] = std::array::from_fn(|i| if i < 4 { gs[i] } else { more[i - 4] });
                for reach in [1, 2] {
                    // SAFETY: AVX2 is present (checked above).
                    let parts = unsafe { side::peak_parts8(eight, &ln, reach) };
                    for i in 0..8 {
                        check(&parts.each_ref().map(|v| &v[..]), i, 3.0, eight[i], reach, "AVX2");
                    }
                }
            }
            for i in 0..4 {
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
}
