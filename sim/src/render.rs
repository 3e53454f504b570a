//! The optics and sensor model: renders a frame of the substrate with exact ground truth.
//!
//! Each cup is a rectangle with rounded corners in its own axes. Blurred by an isotropic
//! Gaussian PSF and integrated over a pixel, an axis-aligned rectangle is a product of two
//! differences of G(t) = t·Φ(t) + φ(t) (see [`GaussLut`]); the corners are removed as
//! small Gaussian blobs of the area they cut off. In-cup reflectance c(p) varies smoothly;
//! to first order blur(c·R) = c·blur(R) + σ²∇c·∇blur(R), which keeps the blurred edge where
//! physics puts it. Motion blur averages sub-exposures along the motion; shading multiplies
//! the radiance; shot and read noise are Gaussian with variance read² + shot·I; the sensor
//! quantises to 8 bits.

use crate::erf_lut::GaussLut;
use crate::rng::Rng;
use crate::substrate::{Blemish, DefectKind, Substrate};
use serde::{Deserialize, Serialize};

/// Lens and focus.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Optics {
    /// Object-side pixel size, µm.
    pub um_per_px: f64,
    /// Gaussian PSF width, px (1σ). Defocus widens it.
    pub sigma_px: f64,
}

impl Default for Optics {
    fn default() -> Self {
        Self {
            um_per_px: 6.0,
            sigma_px: 0.7,
        }
    }
}

/// Illumination and reflectance levels in grey values (before shading and noise).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Lighting {
    /// Grey level of the bank (between cups).
    pub bank_level: f64,
    /// Nominal grey level of a cup; below `bank_level` for dark polarity.
    pub cup_level: f64,
    /// Shading: 1 + sx·x̂ + sy·ŷ + sr·(x̂² + ŷ²) with x̂, ŷ ∈ [−1, 1] across the frame.
    pub shading: [f64; 3],
}

impl Default for Lighting {
    fn default() -> Self {
        Self {
            bank_level: 50.0,
            cup_level: 200.0,
            shading: [0.0; 3],
        }
    }
}

/// Sensor noise in grey levels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Noise {
    /// Read noise, grey levels (1σ).
    pub read: f64,
    /// Shot noise: variance in grey levels² per grey level of signal.
    pub shot: f64,
}

impl Default for Noise {
    fn default() -> Self {
        Self { read: 1.0, shot: 0.02 }
    }
}

/// Where the camera looks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct View {
    /// Substrate point (µm) at mid-exposure that appears at `at_px`.
    pub centre_um: [f64; 2],
    /// Image point where `centre_um` appears; `None` = the frame's centre.
    pub at_px: Option<[f64; 2]>,
    /// Rotation of the substrate in the image: its x axis is (cos a, sin a).
    pub angle_rad: f64,
    /// Displacement of the substrate image during the exposure, px.
    pub motion_px: [f64; 2],
}

impl Default for View {
    fn default() -> Self {
        Self {
            centre_um: [264.0, 90.0],
            at_px: None,
            angle_rad: 0.0,
            motion_px: [0.0; 2],
        }
    }
}

/// A complete description of what the camera sees, apart from the sensor noise draw.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub substrate: Substrate,
    pub optics: Optics,
    pub lighting: Lighting,
    pub noise: Noise,
}

/// The truth about one cup in one frame, in image pixels (DESIGN.md §3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CupTruth {
    pub row: i32,
    pub col: i32,
    /// Centre at mid-exposure, px.
    pub x: f64,
    pub y: f64,
    /// Width and height, px.
    pub w: f64,
    pub h: f64,
    /// Smallest distance from the cup's rectangle to the frame's edge, px; negative when
    /// the rectangle is cut by it.
    pub margin_px: f64,
    pub defect: Option<DefectKind>,
}

impl CupTruth {
    /// Fully visible, with at least `margin` px of frame around the rectangle.
    pub fn inside(&self, margin: f64) -> bool {
        self.margin_px >= margin
    }
}

/// Ground truth of a rendered frame. The default is an empty frame, for a caller that
/// reuses one truth across frames ([`crate::live::LiveRenderer`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameTruth {
    pub width: usize,
    pub height: usize,
    pub sigma_px: f64,
    pub angle_rad: f64,
    /// "bright" when cups are brighter than the bank, else "dark".
    pub polarity: String,
    pub contrast: f64,
    pub cups: Vec<CupTruth>,
}

/// Renders frames; owns its tables and its accumulation buffer, which it reuses (the
/// ground truth it returns is allocated per frame).
#[derive(Debug, Clone)]
pub struct Renderer {
    lut: GaussLut,
    acc: Vec<f64>,
}

impl Default for Renderer {
    fn default() -> Self {
        Self::new()
    }
}

/// Beyond this many PSF widths a blurred edge contributes nothing visible.
pub(crate) const REACH_SIGMAS: f64 = 5.0;

/// What both renderers derive from the scene and the view before drawing a frame: scale,
/// PSF, where the view appears, the rotation, the contrast, and the motion blur split into
/// the part along the cups' long axis u (integrated in closed form, a box along u, see
/// `GaussLut::moving_pixel_box`) and the part across (v, small in a scan along a row:
/// sub-exposures at most 0.25 px apart).
#[derive(Debug, Clone, Copy)]
pub(crate) struct FrameGeometry {
    /// µm per px.
    pub k: f64,
    /// PSF width, px (at least 0.05).
    pub sigma: f64,
    /// Image point of the view position, px.
    pub at: [f64; 2],
    pub sa: f64,
    pub ca: f64,
    /// Cup level − bank level, grey levels (negative: dark cups).
    pub contrast: f64,
    pub corner_px: f64,
    /// |motion along u|, px, or 0 below 0.05 px.
    pub motion_u: f64,
    /// Motion across (v), px, signed.
    pub motion_v: f64,
    /// Sub-exposures for the motion across.
    pub steps: usize,
}

impl FrameGeometry {
    pub(crate) fn new(scene: &Scene, view: &View, width: usize, height: usize) -> Self {
        let k = scene.optics.um_per_px;
        let at = view
            .at_px
            .unwrap_or([(width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0]);
        let (sa, ca) = view.angle_rad.sin_cos();
        let motion_u = ca * view.motion_px[0] + sa * view.motion_px[1];
        let motion_v = -sa * view.motion_px[0] + ca * view.motion_px[1];
        Self {
            k,
            sigma: scene.optics.sigma_px.max(0.05),
            at,
            sa,
            ca,
            contrast: scene.lighting.cup_level - scene.lighting.bank_level,
            corner_px: scene.substrate.config.geometry.corner_radius_um / k,
            motion_u: if motion_u.abs() >= 0.05 { motion_u.abs() } else { 0.0 },
            motion_v,
            steps: if motion_v.abs() >= 0.05 {
                ((motion_v.abs() / 0.25).ceil() as usize).clamp(1, 32)
            } else {
                1
            },
        }
    }

    /// Image position of substrate point `s` (µm), px.
    pub(crate) fn to_image(self, view: &View, s: [f64; 2]) -> [f64; 2] {
        let (k, at, sa, ca) = (self.k, self.at, self.sa, self.ca);
        let d = [(s[0] - view.centre_um[0]) / k, (s[1] - view.centre_um[1]) / k];
        [at[0] + ca * d[0] - sa * d[1], at[1] + sa * d[0] + ca * d[1]]
    }
}

impl Renderer {
    pub fn new() -> Self {
        Self {
            lut: GaussLut::new(),
            acc: Vec::new(),
        }
    }

    /// Renders `width × height` 8-bit pixels into `out` (row-major, stride = width) and
    /// returns the ground truth of every cup that reaches into the frame.
    pub fn render(
        &mut self,
        scene: &Scene,
        view: &View,
        width: usize,
        height: usize,
        noise_rng: &mut Rng,
        out: &mut [u8],
    ) -> FrameTruth {
        assert!(out.len() >= width * height, "output buffer too small");
        let (truth, signal) = self.render_expected(scene, view, width, height);
        for (o, &signal) in out[..width * height].iter_mut().zip(signal) {
            let sd_noise = (scene.noise.read * scene.noise.read + scene.noise.shot * signal).sqrt();
            let v = signal + sd_noise * noise_rng.normal();
            // Round to nearest (the clamp makes the value non-negative).
            *o = (v.clamp(0.0, 255.0) + 0.5) as u8;
        }
        truth
    }

    /// The noise-free expected signal of every pixel (grey levels, row-major, before
    /// quantisation), as [`Renderer::render`] adds noise to it, with the frame's truth: the
    /// reference a faster renderer is checked against.
    pub fn render_expected(&mut self, scene: &Scene, view: &View, width: usize, height: usize) -> (FrameTruth, &[f64]) {
        self.acc.clear();
        self.acc.resize(width * height, 0.0);
        let g = FrameGeometry::new(scene, view, width, height);
        let FrameGeometry {
            k,
            sigma,
            at: _,
            sa,
            ca,
            contrast,
            corner_px,
            motion_u,
            motion_v,
            steps,
        } = g;
        let to_image = |s: [f64; 2]| g.to_image(view, s);
        let mut truths = Vec::new();
        for cup in &scene.substrate.cups {
            let c = to_image(cup.centre_um);
            let (hw, hh) = (cup.size_um[0] / (2.0 * k), cup.size_um[1] / (2.0 * k));
            let ext_x = hw * ca.abs() + hh * sa.abs();
            let ext_y = hw * sa.abs() + hh * ca.abs();
            let margin_px = (c[0] - ext_x + 0.5)
                .min(width as f64 - 0.5 - (c[0] + ext_x))
                .min(c[1] - ext_y + 0.5)
                .min(height as f64 - 0.5 - (c[1] + ext_y));
            let reach = REACH_SIGMAS * sigma + 1.0 + view.motion_px[0].abs().max(view.motion_px[1].abs());
            if margin_px < -(2.0 * ext_x.max(ext_y) + reach) {
                continue;
            }
            if margin_px > -(2.0 * ext_x.max(ext_y)) {
                truths.push(CupTruth {
                    row: cup.row,
                    col: cup.col,
                    x: c[0],
                    y: c[1],
                    w: 2.0 * hw,
                    h: 2.0 * hh,
                    margin_px,
                    defect: scene.substrate.defect_of(cup, 1.0),
                });
            }
            if cup.missing {
                continue;
            }
            for s in 0..steps {
                let t = if steps > 1 {
                    (s as f64 + 0.5) / steps as f64 - 0.5
                } else {
                    0.0
                };
                let cc = [c[0] - t * sa * motion_v, c[1] + t * ca * motion_v];
                self.add_cup(
                    cup,
                    cc,
                    [ca, sa],
                    corner_px,
                    motion_u,
                    k,
                    sigma,
                    contrast / steps as f64,
                    width,
                    height,
                );
            }
        }
        let shading = scene.lighting.shading;
        let (cx, cy) = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
        let (nx, ny) = (cx.max(0.5), cy.max(0.5));
        let blemishes: Vec<([f64; 2], [f64; 2], &Blemish)> = scene
            .substrate
            .blemishes
            .iter()
            .map(|b| match b {
                Blemish::Dust { at_um, .. } => (to_image(*at_um), [0.0; 2], b),
                Blemish::Scratch { a_um, b_um, .. } => (to_image(*a_um), to_image(*b_um), b),
            })
            .collect();
        let sd = (sigma * sigma + 1.0 / 12.0).sqrt();
        for j in 0..height {
            for i in 0..width {
                let idx = j * width + i;
                let (x, y) = (i as f64, j as f64);
                let mut radiance = scene.lighting.bank_level + self.acc[idx];
                for (p, q, b) in &blemishes {
                    radiance *= 1.0 - blemish_cover(&self.lut, b, *p, *q, x, y, k, sd);
                }
                let (xn, yn) = ((x - cx) / nx, (y - cy) / ny);
                let shade = 1.0 + shading[0] * xn + shading[1] * yn + shading[2] * (xn * xn + yn * yn);
                self.acc[idx] = (radiance * shade).max(0.0);
            }
        }
        let truth = FrameTruth {
            width,
            height,
            sigma_px: sigma,
            angle_rad: view.angle_rad,
            polarity: if contrast >= 0.0 { "bright" } else { "dark" }.to_string(),
            contrast: contrast.abs(),
            cups: truths,
        };
        (truth, &self.acc[..width * height])
    }

    /// Adds `amp` × (blurred, pixel-integrated cup with its reflectance) into the
    /// accumulator.
    #[allow(clippy::too_many_arguments)]
    fn add_cup(
        &mut self,
        cup: &crate::substrate::Cup,
        c: [f64; 2],
        axes: [f64; 2],
        corner_px: f64,
        motion_u: f64,
        k: f64,
        sigma: f64,
        amp: f64,
        width: usize,
        height: usize,
    ) {
        let [ca, sa] = axes;
        let (hw, hh) = (cup.size_um[0] / (2.0 * k), cup.size_um[1] / (2.0 * k));
        let r = corner_px.min(hw).min(hh);
        let reach = REACH_SIGMAS * sigma + 1.0;
        let ext_x = (hw + 0.5 * motion_u) * ca.abs() + hh * sa.abs() + reach;
        let ext_y = (hw + 0.5 * motion_u) * sa.abs() + hh * ca.abs() + reach;
        let i0 = (c[0] - ext_x).floor().max(0.0) as usize;
        let i1 = ((c[0] + ext_x).ceil().max(0.0) as usize).min(width);
        let j0 = (c[1] - ext_y).floor().max(0.0) as usize;
        let j1 = ((c[1] + ext_y).ceil().max(0.0) as usize).min(height);
        if i0 >= i1 || j0 >= j1 {
            return;
        }
        // Corner cut-outs: area r²(1 − π/4) centred 0.2234·r inside each corner.
        let corner_area = r * r * (1.0 - std::f64::consts::FRAC_PI_4);
        let corner_in = 0.2234 * r;
        let sc2 = sigma * sigma + 1.0 / 12.0 + (0.15 * r) * (0.15 * r);
        let corner_norm = corner_area / (2.0 * std::f64::consts::PI * sc2);
        let corner_reach2 = 25.0 * sc2;
        let notch = cup.notch.map(|n| {
            // Clip the notch to the cup so that subtracting it never darkens the bank.
            let lo = [
                (n.at_um[0] - n.half_size_um[0]).max(-cup.size_um[0] / 2.0) / k,
                (n.at_um[1] - n.half_size_um[1]).max(-cup.size_um[1] / 2.0) / k,
            ];
            let hi = [
                (n.at_um[0] + n.half_size_um[0]).min(cup.size_um[0] / 2.0) / k,
                (n.at_um[1] + n.half_size_um[1]).min(cup.size_um[1] / 2.0) / k,
            ];
            (
                [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0],
                [(hi[0] - lo[0]) / 2.0, (hi[1] - lo[1]) / 2.0],
            )
        });
        let refl = &cup.reflectance;
        let s2 = sigma * sigma;
        let lut = &self.lut;
        let inner_u = hw - 0.5 - 0.5 * motion_u - 5.5 * sigma;
        let inner_v = hh - 0.5 - 5.5 * sigma;
        // Bumps along a row: the exponent is a quadratic in the column, so exp(−q) follows
        // from the previous column by two multiplications (E ← E·R, R ← R·Q).
        const MAX_BUMPS: usize = 4;
        let nb = refl.bumps.len().min(MAX_BUMPS);
        let (alpha, beta) = (k * ca, -k * sa);
        let bump_q: [f64; MAX_BUMPS] = std::array::from_fn(|b| {
            if b < nb {
                let inv = 1.0 / (refl.bumps[b].sigma_um * refl.bumps[b].sigma_um);
                (-inv * (alpha * alpha + beta * beta)).exp()
            } else {
                0.0
            }
        });
        for j in j0..j1 {
            let dy = j as f64 - c[1];
            let dx0 = i0 as f64 - c[0];
            let (u0, v0) = (ca * dx0 + sa * dy, -sa * dx0 + ca * dy);
            let mut bump_e = [0f64; MAX_BUMPS];
            let mut bump_r = [0f64; MAX_BUMPS];
            for b in 0..nb {
                let bp = &refl.bumps[b];
                let inv = 1.0 / (bp.sigma_um * bp.sigma_um);
                let (du0, dv0) = (u0 * k - bp.at_um[0], v0 * k - bp.at_um[1]);
                bump_e[b] = bp.amplitude * (-0.5 * inv * (du0 * du0 + dv0 * dv0)).exp();
                bump_r[b] = (-0.5 * inv * (2.0 * (du0 * alpha + dv0 * beta) + alpha * alpha + beta * beta)).exp();
            }
            for i in i0..i1 {
                let dx = i as f64 - c[0];
                let u = ca * dx + sa * dy;
                let v = -sa * dx + ca * dy;
                // This column's bump values; advance the recurrence for the next one.
                let e_here = bump_e;
                for b in 0..nb {
                    bump_e[b] *= bump_r[b];
                    bump_r[b] *= bump_q[b];
                }
                // Deep inside the cup the blurred box is 1 with zero slope (to 1e-7).
                let (pu, dpu) = if u.abs() < inner_u {
                    (1.0, 0.0)
                } else if motion_u > 0.0 {
                    lut.moving_pixel_box(u, hw, sigma, motion_u)
                } else {
                    lut.pixel_box(u, hw, sigma)
                };
                if pu < 1e-9 {
                    continue;
                }
                let (pv, dpv) = if v.abs() < inner_v {
                    (1.0, 0.0)
                } else {
                    lut.pixel_box(v, hh, sigma)
                };
                if pv < 1e-9 {
                    continue;
                }
                let mut m = pu * pv;
                let (mu, mv) = (dpu * pv, pu * dpv);
                // Reflectance and its gradient (per px) at (u, v).
                let (uu, vu) = (u * k, v * k);
                let mut cval = 1.0 + refl.gradient_per_um[0] * uu + refl.gradient_per_um[1] * vu;
                let mut gu = refl.gradient_per_um[0] * k;
                let mut gv = refl.gradient_per_um[1] * k;
                for (b, &e) in refl.bumps.iter().zip(&e_here) {
                    let (du, dv) = (uu - b.at_um[0], vu - b.at_um[1]);
                    let inv = 1.0 / (b.sigma_um * b.sigma_um);
                    cval += e;
                    gu -= e * du * inv * k;
                    gv -= e * dv * inv * k;
                }
                if r > 0.0 && u.abs() > hw - r - 6.0 * sigma && v.abs() > hh - r - 6.0 * sigma {
                    let qu = u.abs() - (hw - corner_in);
                    let qv = v.abs() - (hh - corner_in);
                    let d2 = qu * qu + qv * qv;
                    if d2 < corner_reach2 {
                        m -= corner_norm * (-0.5 * d2 / sc2).exp();
                    }
                }
                if let Some((nc, nh)) = notch {
                    let (nu, _) = if motion_u > 0.0 {
                        lut.moving_pixel_box(u - nc[0], nh[0], sigma, motion_u)
                    } else {
                        lut.pixel_box(u - nc[0], nh[0], sigma)
                    };
                    let (nv, _) = lut.pixel_box(v - nc[1], nh[1], sigma);
                    m -= nu * nv;
                }
                let value = cval * m + s2 * (gu * mu + gv * mv);
                self.acc[j * width + i] += amp * value;
            }
        }
    }
}

/// Fraction of light a blemish takes away at image point (x, y).
#[allow(clippy::too_many_arguments)]
fn blemish_cover(lut: &GaussLut, b: &Blemish, p: [f64; 2], q: [f64; 2], x: f64, y: f64, k: f64, sd: f64) -> f64 {
    let normal_cdf = |t: f64| lut.eval(t).1;
    match *b {
        Blemish::Dust { radius_um, opacity, .. } => {
            let r = (x - p[0]).hypot(y - p[1]);
            let rad = radius_um / k;
            if r > rad + 6.0 * sd {
                return 0.0;
            }
            opacity * normal_cdf((rad - r) / sd)
        }
        Blemish::Scratch { width_um, depth, .. } => {
            let d = [q[0] - p[0], q[1] - p[1]];
            let len2 = d[0] * d[0] + d[1] * d[1];
            if len2 <= 0.0 {
                return 0.0;
            }
            let t = ((x - p[0]) * d[0] + (y - p[1]) * d[1]) / len2;
            if !(0.0..=1.0).contains(&t) {
                return 0.0;
            }
            let dist = (((x - p[0]) * d[1] - (y - p[1]) * d[0]) / len2.sqrt()).abs();
            let half = width_um / (2.0 * k);
            if dist > half + 6.0 * sd {
                return 0.0;
            }
            depth * (normal_cdf((dist + half) / sd) - normal_cdf((dist - half) / sd))
        }
    }
}
