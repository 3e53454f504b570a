//! Tabulated Gaussian integrals for the renderer.
//!
//! A Gaussian-blurred edge is Φ(t), the standard normal CDF; integrated over a pixel it is a
//! difference of G(t) = t·Φ(t) + φ(t), the antiderivative of Φ; averaged over a linear
//! motion as well, a difference of H(t) = ((t² + 1)·Φ(t) + t·φ(t)) / 2, the antiderivative
//! of G. All three are smooth, so tables at 1/128 with linear interpolation are exact to a
//! few 1e-6 (far below one grey level) and cost two loads and a multiply-add per value.

const T_MAX: f64 = 8.0;
const STEPS_PER_UNIT: f64 = 128.0;
const N: usize = (2.0 * T_MAX * STEPS_PER_UNIT) as usize + 1;

#[derive(Debug, Clone)]
pub struct GaussLut {
    /// (Φ, G, H) at t = −T_MAX + i / STEPS_PER_UNIT.
    table: Vec<[f64; 3]>,
}

/// Standard normal density.
pub fn normal_pdf(t: f64) -> f64 {
    (-0.5 * t * t).exp() * 0.398_942_280_401_432_7
}

/// Standard normal CDF.
pub fn normal_cdf(t: f64) -> f64 {
    0.5 * libm::erfc(-t * std::f64::consts::FRAC_1_SQRT_2)
}

/// G(t) = ∫Φ = t·Φ(t) + φ(t).
pub fn g_exact(t: f64) -> f64 {
    t * normal_cdf(t) + normal_pdf(t)
}

/// H(t) = ∫G = ((t² + 1)·Φ(t) + t·φ(t)) / 2.
pub fn h_exact(t: f64) -> f64 {
    0.5 * ((t * t + 1.0) * normal_cdf(t) + t * normal_pdf(t))
}

impl Default for GaussLut {
    fn default() -> Self {
        Self::new()
    }
}

impl GaussLut {
    pub fn new() -> Self {
        let table = (0..N)
            .map(|i| {
                let t = -T_MAX + i as f64 / STEPS_PER_UNIT;
                [normal_cdf(t), g_exact(t), h_exact(t)]
            })
            .collect();
        Self { table }
    }

    /// Interpolated (Φ(t), G(t), H(t)); beyond ±T_MAX the asymptotes (0, 0, 0) and
    /// (1, t, (t² + 1)/2).
    #[inline(always)]
    pub(crate) fn eval3(&self, t: f64) -> [f64; 3] {
        if t <= -T_MAX {
            return [0.0; 3];
        }
        if t >= T_MAX {
            return [1.0, t, 0.5 * (t * t + 1.0)];
        }
        let x = (t + T_MAX) * STEPS_PER_UNIT;
        let i = (x as usize).min(N - 2);
        let f = x - i as f64;
        let (a, b) = (self.table[i], self.table[i + 1]);
        [
            a[0] + f * (b[0] - a[0]),
            a[1] + f * (b[1] - a[1]),
            a[2] + f * (b[2] - a[2]),
        ]
    }

    /// (G(t), Φ(t)).
    #[inline(always)]
    pub fn eval(&self, t: f64) -> (f64, f64) {
        let [p, g, _] = self.eval3(t);
        (g, p)
    }

    /// A box [−half, half] blurred by a Gaussian of width σ and integrated over the unit
    /// pixel centred at x: returns (value, d value / dx).
    #[inline(always)]
    pub fn pixel_box(&self, x: f64, half: f64, sigma: f64) -> (f64, f64) {
        let inv = 1.0 / sigma;
        let (g1, p1) = self.eval((x + 0.5 + half) * inv);
        let (g2, p2) = self.eval((x - 0.5 + half) * inv);
        let (g3, p3) = self.eval((x + 0.5 - half) * inv);
        let (g4, p4) = self.eval((x - 0.5 - half) * inv);
        (sigma * (g1 - g2 - g3 + g4), p1 - p2 - p3 + p4)
    }

    /// As [`GaussLut::pixel_box`], also averaged over a motion of length `m` (> 0) along x
    /// during the exposure: (value, d value / dx).
    #[inline(always)]
    pub fn moving_pixel_box(&self, x: f64, half: f64, sigma: f64, m: f64) -> (f64, f64) {
        let inv = 1.0 / sigma;
        let hm = 0.5 * m;
        let mut v = 0.0;
        let mut d = 0.0;
        // ±½ pixel, ±half box, ±m/2 motion: 8 corners, signs by parity.
        for (sp, pe) in [(1.0, 0.5), (-1.0, -0.5)] {
            for (sb, bo) in [(1.0, half), (-1.0, -half)] {
                for (sm, mo) in [(1.0, hm), (-1.0, -hm)] {
                    let [_, g, h] = self.eval3((x + pe + bo + mo) * inv);
                    let s = sp * sb * sm;
                    v += s * h;
                    d += s * g;
                }
            }
        }
        (sigma * sigma * v / m, sigma * d / m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_matches_closed_form() {
        let lut = GaussLut::new();
        let mut t = -9.0;
        while t < 9.0 {
            let (g, p) = lut.eval(t);
            assert!((p - normal_cdf(t)).abs() < 1e-5, "Φ({t})");
            assert!((g - g_exact(t)).abs() < 1e-5, "G({t})");
            let [_, _, h] = lut.eval3(t);
            assert!((h - h_exact(t)).abs() < 2e-5, "H({t})");
            t += 0.0137;
        }
    }

    #[test]
    fn pixel_box_integrates_to_width() {
        // Summed over all pixels, a blurred box of width 2·half has area 2·half.
        let lut = GaussLut::new();
        let sum: f64 = (-40..=40).map(|i| lut.pixel_box(i as f64 + 0.3, 7.25, 0.8).0).sum();
        assert!((sum - 14.5).abs() < 1e-4, "{sum}");
    }

    #[test]
    fn moving_box_is_the_average_of_shifted_boxes() {
        let lut = GaussLut::new();
        let (half, sigma, m) = (5.5, 0.7, 1.6);
        for k in -100..100 {
            let x = k as f64 * 0.1;
            let n = 400;
            let avg: f64 = (0..n)
                .map(|j| {
                    lut.pixel_box(x + m * ((j as f64 + 0.5) / n as f64 - 0.5), half, sigma)
                        .0
                })
                .sum::<f64>()
                / n as f64;
            let (v, _) = lut.moving_pixel_box(x, half, sigma, m);
            assert!((v - avg).abs() < 1e-4, "x {x}: {v} vs {avg}");
        }
    }
}
