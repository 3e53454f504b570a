//! Tabulated Gaussian integrals for the renderer.
//!
//! A Gaussian-blurred edge is Φ(t), the standard normal CDF; integrated over a pixel it is a
//! difference of G(t) = t·Φ(t) + φ(t), the antiderivative of Φ. Both are smooth, so a table
//! with cubic Hermite interpolation (using G' = Φ and Φ' = φ at the nodes) is exact to about
//! 1e-9 and costs a few multiplies instead of an `erf` and an `exp` per call.

const T_MAX: f64 = 8.0;
const STEPS_PER_UNIT: f64 = 32.0;
const N: usize = (2.0 * T_MAX * STEPS_PER_UNIT) as usize + 1;

#[derive(Debug, Clone)]
pub struct GaussLut {
    g: Vec<f64>,
    phi_cdf: Vec<f64>,
    phi_pdf: Vec<f64>,
}

/// Standard normal density.
pub fn normal_pdf(t: f64) -> f64 {
    (-0.5 * t * t).exp() * 0.398_942_280_401_432_7
}

/// Standard normal CDF.
pub fn normal_cdf(t: f64) -> f64 {
    0.5 * libm::erfc(-t * std::f64::consts::FRAC_1_SQRT_2)
}

impl Default for GaussLut {
    fn default() -> Self {
        Self::new()
    }
}

impl GaussLut {
    pub fn new() -> Self {
        let mut g = Vec::with_capacity(N);
        let mut phi_cdf = Vec::with_capacity(N);
        let mut phi_pdf = Vec::with_capacity(N);
        for i in 0..N {
            let t = -T_MAX + i as f64 / STEPS_PER_UNIT;
            let cdf = normal_cdf(t);
            let pdf = normal_pdf(t);
            g.push(t * cdf + pdf);
            phi_cdf.push(cdf);
            phi_pdf.push(pdf);
        }
        Self { g, phi_cdf, phi_pdf }
    }

    /// (G(t), Φ(t)).
    #[inline]
    pub fn eval(&self, t: f64) -> (f64, f64) {
        if t <= -T_MAX {
            return (0.0, 0.0);
        }
        if t >= T_MAX {
            return (t, 1.0);
        }
        let x = (t + T_MAX) * STEPS_PER_UNIT;
        let i = (x as usize).min(N - 2);
        let f = x - i as f64;
        let h = 1.0 / STEPS_PER_UNIT;
        let f2 = f * f;
        let f3 = f2 * f;
        let h00 = 2.0 * f3 - 3.0 * f2 + 1.0;
        let h10 = f3 - 2.0 * f2 + f;
        let h01 = -2.0 * f3 + 3.0 * f2;
        let h11 = f3 - f2;
        let g = h00 * self.g[i] + h10 * h * self.phi_cdf[i] + h01 * self.g[i + 1] + h11 * h * self.phi_cdf[i + 1];
        let p = h00 * self.phi_cdf[i]
            + h10 * h * self.phi_pdf[i]
            + h01 * self.phi_cdf[i + 1]
            + h11 * h * self.phi_pdf[i + 1];
        (g, p)
    }

    /// A box [−half, half] blurred by a Gaussian of width σ and integrated over the unit
    /// pixel centred at x: returns (value, d value / dx).
    #[inline]
    pub fn pixel_box(&self, x: f64, half: f64, sigma: f64) -> (f64, f64) {
        let inv = 1.0 / sigma;
        let (g1, p1) = self.eval((x + 0.5 + half) * inv);
        let (g2, p2) = self.eval((x - 0.5 + half) * inv);
        let (g3, p3) = self.eval((x + 0.5 - half) * inv);
        let (g4, p4) = self.eval((x - 0.5 - half) * inv);
        (sigma * (g1 - g2 - g3 + g4), p1 - p2 - p3 + p4)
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
            let exact_p = normal_cdf(t);
            let exact_g = t * exact_p + normal_pdf(t);
            assert!((p - exact_p).abs() < 1e-7, "Φ({t})");
            assert!((g - exact_g).abs() < 1e-7, "G({t})");
            t += 0.0137;
        }
    }

    #[test]
    fn pixel_box_integrates_to_width() {
        // Summed over all pixels, a blurred box of width 2·half has area 2·half.
        let lut = GaussLut::new();
        let sum: f64 = (-40..=40).map(|i| lut.pixel_box(i as f64 + 0.3, 7.25, 0.8).0).sum();
        assert!((sum - 14.5).abs() < 1e-6, "{sum}");
    }
}
