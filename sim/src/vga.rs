//! Full-frame (VGA) views of a large substrate, for calibration and homing: a given view
//! position, rotation and focus.

use crate::render::{Lighting, Noise, Optics, Scene, View};
use crate::rng::Rng;
use crate::scene::{render_scene, RenderedFrame};
use crate::substrate::{Geometry, Substrate, SubstrateConfig};
use crate::Renderer;
use serde::{Deserialize, Serialize};

/// The camera's full frame (the paper's Prosilica GC640M: 659 × 493 px at up to 197 fps).
pub const VGA_WIDTH: usize = 659;
pub const VGA_HEIGHT: usize = 493;

/// The calibration substrate: 32 columns × 64 rows of cups (8.4 × 5.8 mm), cup (0, 0) at
/// the upper left, bank beyond its outermost cups.
pub const VGA_SUBSTRATE_COLS: usize = 32;
pub const VGA_SUBSTRATE_ROWS: usize = 64;

/// Focus: a Gaussian PSF whose width grows with the distance from the plane of best focus,
/// σ(z) = √(σ₀² + (g·(z − z₀))²).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Focus {
    /// Height of best focus, µm.
    pub best_z_um: f64,
    /// PSF width in focus, px (1σ).
    pub sigma0_px: f64,
    /// Growth of the PSF width per µm of defocus, px/µm.
    pub px_per_um: f64,
}

impl Default for Focus {
    fn default() -> Self {
        // About 1 px more blur 20 µm out of focus: a 0.3-NA lens's geometric blur cone.
        Self {
            best_z_um: 0.0,
            sigma0_px: 0.7,
            px_per_um: 0.05,
        }
    }
}

impl Focus {
    /// PSF width at camera height `z_um`, px.
    pub fn sigma_px(&self, z_um: f64) -> f64 {
        let d = self.px_per_um * (z_um - self.best_z_um);
        (self.sigma0_px * self.sigma0_px + d * d).sqrt()
    }
}

/// Where and how the camera sees the substrate in a full frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VgaView {
    /// Substrate point under the image centre, µm.
    pub view_um: [f64; 2],
    /// Substrate rotation in the image: its x axis is (cos a, sin a).
    pub angle_rad: f64,
    /// PSF width, px (1σ).
    pub sigma_px: f64,
}

/// The seeded calibration scene: the large substrate under clean-frame lighting (contrast
/// ≈ 110–180 levels, shading up to ±20 % across the frame, read and shot noise).
pub fn vga_scene(seed: u64, sigma_px: f64) -> Scene {
    let root = Rng::new(seed ^ 0x06a0_0000);
    let mut rng = root.fork(1);
    let config = SubstrateConfig {
        geometry: Geometry::default(),
        rows: VGA_SUBSTRATE_ROWS,
        cols: VGA_SUBSTRATE_COLS,
        ..Default::default()
    };
    let substrate = Substrate::random(&config, rng.next_u64());
    let mut shading = [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)];
    let peak = shading[0].abs() + shading[1].abs() + 2.0 * shading[2].abs();
    let scale = rng.range(0.3, 1.0) * 0.2 / peak.max(1e-9);
    for s in &mut shading {
        *s *= scale;
    }
    Scene {
        substrate,
        optics: Optics {
            um_per_px: Optics::default().um_per_px,
            sigma_px,
        },
        lighting: Lighting {
            bank_level: rng.range(40.0, 70.0),
            cup_level: rng.range(180.0, 220.0),
            shading,
        },
        noise: Noise { read: 1.0, shot: 0.02 },
    }
}

/// A seeded homing start: rotation within ±`max_angle_deg`, PSF σ 0.5–1 px, and a view
/// that has cup (0, 0) somewhere in the frame's upper-left half (so the substrate's corner
/// is in sight, as after a coarse placement).
pub fn vga_scenario(seed: u64, max_angle_deg: f64) -> (Scene, VgaView) {
    let mut rng = Rng::new(seed ^ 0x06a0_0001).fork(2);
    let sigma_px = rng.range(0.5, 1.0);
    let angle_rad = rng.range(-max_angle_deg, max_angle_deg).to_radians();
    let k = Optics::default().um_per_px;
    // Cup (0, 0) lands at image point (fx·W, fy·H).
    let (fx, fy) = (rng.range(0.08, 0.5), rng.range(0.08, 0.5));
    let at = [fx * VGA_WIDTH as f64, fy * VGA_HEIGHT as f64];
    let centre = [(VGA_WIDTH as f64 - 1.0) / 2.0, (VGA_HEIGHT as f64 - 1.0) / 2.0];
    let view_um = view_putting(k, angle_rad, [0.0, 0.0], at, centre);
    (
        vga_scene(seed, sigma_px),
        VgaView {
            view_um,
            angle_rad,
            sigma_px,
        },
    )
}

/// The view position that puts substrate point `s_um` at image point `at_px` when the image
/// centre is `centre_px`.
pub fn view_putting(k: f64, angle_rad: f64, s_um: [f64; 2], at_px: [f64; 2], centre_px: [f64; 2]) -> [f64; 2] {
    let (sa, ca) = angle_rad.sin_cos();
    // image = centre + R·(s − v)/k  ⇒  v = s − k·Rᵀ·(image − centre).
    let d = [at_px[0] - centre_px[0], at_px[1] - centre_px[1]];
    [
        s_um[0] - k * (ca * d[0] + sa * d[1]),
        s_um[1] - k * (-sa * d[0] + ca * d[1]),
    ]
}

/// Renders a full frame of `scene` seen through `view`; the scene's PSF is replaced by the
/// view's.
pub fn render_vga(renderer: &mut Renderer, scene: &Scene, view: &VgaView, noise_seed: u64) -> RenderedFrame {
    let mut scene_here = scene.clone();
    scene_here.optics.sigma_px = view.sigma_px;
    let v = View {
        centre_um: view.view_um,
        at_px: None,
        angle_rad: view.angle_rad,
        motion_px: [0.0; 2],
    };
    render_scene(renderer, &scene_here, &v, VGA_WIDTH, VGA_HEIGHT, noise_seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn focus_is_sharpest_at_best_z() {
        let f = Focus::default();
        assert_eq!(f.sigma_px(f.best_z_um), f.sigma0_px);
        assert!(f.sigma_px(10.0) > f.sigma0_px && (f.sigma_px(10.0) - f.sigma_px(-10.0)).abs() < 1e-12);
        assert!(f.sigma_px(40.0) > f.sigma_px(20.0));
    }

    #[test]
    fn view_putting_puts_the_point_there() {
        let a = 2.0f64.to_radians();
        let centre = [329.0, 246.0];
        let v = view_putting(6.0, a, [264.0, 90.0], [100.0, 50.0], centre);
        let (sa, ca) = a.sin_cos();
        let d = [(264.0 - v[0]) / 6.0, (90.0 - v[1]) / 6.0];
        let img = [centre[0] + ca * d[0] - sa * d[1], centre[1] + sa * d[0] + ca * d[1]];
        assert!((img[0] - 100.0).abs() < 1e-9 && (img[1] - 50.0).abs() < 1e-9);
    }
}

#[cfg(test)]
mod render_tests {
    use super::*;

    #[test]
    fn scenario_puts_the_corner_cup_in_the_upper_left_half() {
        let mut r = Renderer::new();
        for seed in 0..6 {
            let (scene, view) = vga_scenario(seed, 3.0);
            assert!(view.angle_rad.abs() <= 3f64.to_radians() && (0.5..=1.0).contains(&view.sigma_px));
            let f = render_vga(&mut r, &scene, &view, seed);
            assert_eq!(
                (f.width, f.height, f.pixels.len()),
                (VGA_WIDTH, VGA_HEIGHT, VGA_WIDTH * VGA_HEIGHT)
            );
            let corner = f
                .truth
                .cups
                .iter()
                .find(|c| (c.row, c.col) == (0, 0))
                .expect("corner cup");
            assert!(corner.inside(1.0), "seed {seed}: corner margin {}", corner.margin_px);
            assert!(corner.x < VGA_WIDTH as f64 / 2.0 + 1.0 && corner.y < VGA_HEIGHT as f64 / 2.0 + 1.0);
            // Hundreds of cups in view, and nothing up and to the left of the corner.
            assert!(f.truth.cups.iter().filter(|c| c.inside(1.0)).count() > 150);
            let left_of = f
                .truth
                .cups
                .iter()
                .filter(|c| c.x.hypot(c.y) < corner.x.hypot(corner.y) - 1.0);
            assert!(
                left_of.clone().all(|c| !c.inside(1.0)),
                "seed {seed}: a visible cup nearer (0, 0)"
            );
        }
    }

    #[test]
    fn view_off_the_substrate_is_bare_bank() {
        let (scene, view) = vga_scenario(3, 1.0);
        let far = VgaView {
            view_um: [-20_000.0, -20_000.0],
            ..view
        };
        let f = render_vga(&mut Renderer::new(), &scene, &far, 1);
        assert!(f.truth.cups.is_empty());
        let (lo, hi) = f.pixels.iter().fold((255u8, 0u8), |(a, b), &p| (a.min(p), b.max(p)));
        // Bank under up to ±20 % shading and noise: no cup's level anywhere.
        assert!(hi as f64 <= scene.lighting.bank_level * 1.25 + 6.0, "{lo}..{hi}");
    }
}
