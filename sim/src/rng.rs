//! A small, seeded, portable random number generator.
//!
//! The simulator must give the same frames for the same seed on every machine and every
//! release, so it does not depend on a generator whose stream may change between crate
//! versions. SplitMix64 (Steele, Lea and Flood, "Fast splittable pseudorandom number
//! generators", OOPSLA 2014) passes BigCrush and is one multiply-xorshift per draw.

/// SplitMix64's state increment.
const GOLDEN_GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

/// SplitMix64's output function of its state.
#[inline(always)]
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// SplitMix64 with a Box–Muller normal deviate.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
    spare_normal: Option<f64>,
}

impl Rng {
    /// A generator whose whole stream is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            state: seed ^ 0x6a09_e667_f3bc_c909,
            spare_normal: None,
        }
    }

    /// An independent generator for a named sub-stream (substrate, noise, defects ...), so
    /// that adding draws to one part of the scene does not change the others.
    pub fn fork(&self, stream: u64) -> Self {
        let mut r = Self::new(self.state ^ stream.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        r.next_u64();
        r
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN_GAMMA);
        mix(self.state)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        self.uniform() < p
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.uniform() * n as f64) as usize).min(n.saturating_sub(1))
    }

    /// Standard normal deviate (Box–Muller, polar form).
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        loop {
            let u = 2.0 * self.uniform() - 1.0;
            let v = 2.0 * self.uniform() - 1.0;
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                let m = (-2.0 * s.ln() / s).sqrt();
                self.spare_normal = Some(v * m);
                return u * m;
            }
        }
    }
}

/// Standard normal deviates for the live renderer, about 40 times cheaper than
/// [`Rng::normal`] (whose logarithm and square root per pair are most of an exact frame's
/// noise cost).
///
/// Each draw is the inverse CDF of a uniform 16-bit index: the midpoints of 2¹⁶
/// equal-probability bins of the standard normal (rescaled to unit variance), four per
/// SplitMix64 output. The values are fresh for every pixel of every frame, so there is no
/// periodicity within or across frames (unlike a pre-drawn table read from an offset); the
/// price is the tails, cut at ±4.32σ (a true normal exceeds that once in 65 000 draws,
/// about five pixels of a VGA frame) and a 2⁻¹⁶ granularity in probability, both far
/// below what an 8-bit sensor shows.
#[derive(Clone)]
pub struct FastNormal {
    rng: Rng,
    table: &'static [f32; QUANTILES],
}

const QUANTILES: usize = 1 << 16;

impl std::fmt::Debug for FastNormal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FastNormal")
            .field("rng", &self.rng)
            .finish_non_exhaustive()
    }
}

impl FastNormal {
    /// A source whose whole stream is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Self::from_rng(Rng::new(seed))
    }

    /// A source drawing its indices from `rng` (e.g. a [`Rng::fork`] of a scene's root).
    pub fn from_rng(rng: Rng) -> Self {
        static TABLE: std::sync::OnceLock<Box<[f32; QUANTILES]>> = std::sync::OnceLock::new();
        let table = TABLE.get_or_init(quantile_table);
        Self { rng, table }
    }

    /// Fills `out` with standard normal deviates: out[4k + q] from bits 16q.. of the k-th
    /// next SplitMix64 output. SplitMix64's k-th output is a function of its start state
    /// and k alone, so the outputs are computed side by side (the loop vectorises).
    pub fn fill(&mut self, out: &mut [f32]) {
        let t = self.table;
        let base = self.rng.state;
        let mut chunks = out.chunks_exact_mut(4);
        let n = chunks.len() as u64;
        for (k, c) in (&mut chunks).enumerate() {
            let r = mix(base.wrapping_add((k as u64 + 1).wrapping_mul(GOLDEN_GAMMA)));
            c[0] = t[(r & 0xffff) as usize];
            c[1] = t[((r >> 16) & 0xffff) as usize];
            c[2] = t[((r >> 32) & 0xffff) as usize];
            c[3] = t[(r >> 48) as usize];
        }
        self.rng.state = base.wrapping_add(n.wrapping_mul(GOLDEN_GAMMA));
        let rest = chunks.into_remainder();
        if !rest.is_empty() {
            let r = self.rng.next_u64();
            for (q, z) in rest.iter_mut().enumerate() {
                *z = t[((r >> (16 * q)) & 0xffff) as usize];
            }
        }
    }

    /// One standard normal deviate (one SplitMix64 draw each; [`FastNormal::fill`] gets
    /// four from a draw).
    pub fn normal(&mut self) -> f32 {
        self.table[(self.rng.next_u64() >> 48) as usize]
    }
}

/// Φ⁻¹((i + ½) / 2¹⁶) for every i, symmetric about zero and scaled to unit variance.
fn quantile_table() -> Box<[f32; QUANTILES]> {
    let n = QUANTILES;
    let mut z = vec![0f64; n];
    for i in n / 2..n {
        let q = inverse_normal_cdf((i as f64 + 0.5) / n as f64);
        z[i] = q;
        z[n - 1 - i] = -q;
    }
    let var = z.iter().map(|v| v * v).sum::<f64>() / n as f64;
    let scale = 1.0 / var.sqrt();
    let mut table = Box::new([0f32; QUANTILES]);
    for (t, v) in table.iter_mut().zip(&z) {
        *t = (v * scale) as f32;
    }
    table
}

/// Φ⁻¹(p) for p in (0, 1): Acklam's rational approximation (relative error 1.2e-9) with
/// one Halley step on the exact CDF, to double precision.
fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    let x = if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    };
    let e = crate::erf_lut::normal_cdf(x) - p;
    let u = e / crate::erf_lut::normal_pdf(x);
    x - u / (1.0 + 0.5 * x * u)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..100 {
            assert_eq!(a.next_u64(), b.next_u64());
        }
        assert_ne!(Rng::new(7).next_u64(), Rng::new(8).next_u64());
    }

    #[test]
    fn normal_has_unit_variance() {
        let mut r = Rng::new(1);
        let n = 20_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for _ in 0..n {
            let z = r.normal();
            s += z;
            s2 += z * z;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
    }
    #[test]
    fn inverse_cdf_inverts_the_cdf() {
        for i in 1..1000 {
            let p = i as f64 / 1000.0;
            let x = inverse_normal_cdf(p);
            assert!((crate::erf_lut::normal_cdf(x) - p).abs() < 1e-13, "p {p}: x {x}");
        }
        assert!((inverse_normal_cdf(0.5 / 65536.0) + 4.324_919).abs() < 1e-5);
    }

    /// Moments, tails and serial correlation of the fast source over four VGA frames' worth
    /// of draws, as [`Rng::normal`] would give them.
    #[test]
    fn fast_normal_is_standard_normal_without_periodicity() {
        let n = 1 << 20;
        let mut z = vec![0f32; n];
        let mut src = FastNormal::new(5);
        // Rows of a VGA frame's width, as the renderer draws them.
        for row in z.chunks_mut(659) {
            src.fill(row);
        }
        let zs: Vec<f64> = z.iter().map(|&v| v as f64).collect();
        let mean = zs.iter().sum::<f64>() / n as f64;
        let var = zs.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
        let kurt = zs.iter().map(|v| (v - mean).powi(4)).sum::<f64>() / n as f64 / (var * var);
        // Standard errors: mean 0.001, variance 0.0014, kurtosis 0.005.
        assert!(mean.abs() < 0.005, "mean {mean}");
        assert!((var - 1.0).abs() < 0.007, "var {var}");
        assert!((kurt - 3.0).abs() < 0.03, "kurtosis {kurt}");
        for (k, p) in [(1.0, 0.3173), (2.0, 0.0455), (3.0, 0.0027)] {
            let f = zs.iter().filter(|v| v.abs() > k).count() as f64 / n as f64;
            let se = (p * (1.0 - p) / n as f64).sqrt();
            assert!((f - p).abs() < 5.0 * se + 1e-4, "P(|z| > {k}) = {f}, want {p}");
        }
        // No serial correlation at short lags, at the four draws of one SplitMix64 output,
        // at a row and at longer strides (standard error 1/√n ≈ 0.001).
        let lags = (1..=16).chain([31, 32, 64, 659, 660, 1318, 4096, 65_536, 131_072, 262_144]);
        for lag in lags {
            let c = (0..n - lag).map(|i| zs[i] * zs[i + lag]).sum::<f64>() / (n - lag) as f64;
            assert!(c.abs() < 0.006, "lag {lag}: correlation {c}");
        }
        // Deterministic per seed, different across seeds.
        let (mut a, mut b, mut c) = (FastNormal::new(9), FastNormal::new(9), FastNormal::new(10));
        let (mut za, mut zb, mut zc) = ([0f32; 37], [0f32; 37], [0f32; 37]);
        a.fill(&mut za);
        b.fill(&mut zb);
        c.fill(&mut zc);
        assert_eq!(za, zb);
        assert_ne!(za, zc);
    }
}
