//! Seeded scene sets for tests, benchmarks and the accuracy report.

use crate::render::{FrameTruth, Lighting, Noise, Optics, Renderer, Scene, View};
use crate::rng::Rng;
use crate::substrate::{Blemish, Geometry, Substrate, SubstrateConfig};
use serde::{Deserialize, Serialize};

/// The default region of interest: nine cups, 3 × 3.
pub const ROI_WIDTH: usize = 132;
pub const ROI_HEIGHT: usize = 45;

/// Families of scenes, each drawn at random from its seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// Good contrast (~150 levels), PSF σ 0.5–1 px, rotation within ±1°, in-cup
    /// non-uniformity ±10 % of contrast (±15 levels), shading up to ±20 %, read + shot noise.
    Clean,
    /// ~40 levels of contrast, noise σ 4 levels; otherwise as clean.
    LowContrast,
    /// Cups darker than the bank; otherwise as clean.
    Dark,
    /// As clean, plus missing and broken cups, dust and scratches.
    Defects,
    /// As clean, but seen anywhere along the grid (the view anywhere within a pitch, so
    /// cups are cut by the frame's edges) and moving along the row during the exposure
    /// (0–2 px of motion blur), as when printing on the fly.
    Scan,
}

impl Preset {
    pub const ALL: [Preset; 5] = [
        Preset::Clean,
        Preset::LowContrast,
        Preset::Dark,
        Preset::Defects,
        Preset::Scan,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Clean => "clean",
            Preset::LowContrast => "low-contrast",
            Preset::Dark => "dark",
            Preset::Defects => "defects",
            Preset::Scan => "scan",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == s)
    }
}

/// Draws a scene and a view of the default ROI from a preset and seed. Except for `Scan`,
/// the view keeps the nominal nine cups inside the frame (grid offset within ±1.5 px
/// across, ±0.5 px down, rotation within ±1°), so each visible, intact cup should be
/// measured.
pub fn scenario(preset: Preset, seed: u64) -> (Scene, View) {
    let root = Rng::new(seed ^ 0x5ce9_e000);
    let mut rng = root.fork(2);
    let sigma_px = rng.range(0.5, 1.0);
    let angle_rad = rng.range(-1.0, 1.0).to_radians();
    let g = Geometry::default();
    let (bank, cup, noise) = match preset {
        Preset::Clean | Preset::Defects | Preset::Scan => (
            rng.range(40.0, 70.0),
            rng.range(180.0, 220.0),
            Noise { read: 1.0, shot: 0.02 },
        ),
        Preset::LowContrast => {
            let b = rng.range(90.0, 110.0);
            (b, b + rng.range(36.0, 44.0), Noise { read: 4.0, shot: 0.0 })
        }
        Preset::Dark => (
            rng.range(180.0, 220.0),
            rng.range(40.0, 70.0),
            Noise { read: 1.0, shot: 0.02 },
        ),
    };
    let shading = random_shading(&mut rng, 0.2);
    let mut sub_cfg = SubstrateConfig {
        geometry: g,
        rows: 5,
        cols: 5,
        ..Default::default()
    };
    if preset == Preset::Defects {
        sub_cfg.p_missing = 0.06;
        sub_cfg.p_broken = 0.12;
    }
    let mut substrate = Substrate::random(&sub_cfg, rng.next_u64());
    let centre = Substrate::nominal_centre_um(&g, 2, 2);
    let k = Optics::default().um_per_px;
    let (half_x, half_y) = if preset == Preset::Scan {
        (g.pitch_x_um / 2.0, g.pitch_y_um / 2.0)
    } else {
        (1.5 * k, 0.5 * k)
    };
    let view_centre = [
        centre[0] + rng.range(-half_x, half_x),
        centre[1] + rng.range(-half_y, half_y),
    ];
    let motion_px = if preset == Preset::Scan {
        [rng.range(0.0, 2.0), 0.0]
    } else {
        [0.0; 2]
    };
    if preset == Preset::Defects {
        add_blemishes(&mut rng, &mut substrate, view_centre, k);
    }
    let scene = Scene {
        substrate,
        optics: Optics { um_per_px: k, sigma_px },
        lighting: Lighting {
            bank_level: bank,
            cup_level: cup,
            shading,
        },
        noise,
    };
    let view = View {
        centre_um: view_centre,
        at_px: None,
        angle_rad,
        motion_px,
    };
    (scene, view)
}

/// Shading coefficients whose peak deviation across the frame is at most `max`.
fn random_shading(rng: &mut Rng, max: f64) -> [f64; 3] {
    let mut s = [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)];
    let peak = s[0].abs() + s[1].abs() + 2.0 * s[2].abs();
    let scale = rng.range(0.3, 1.0) * max / peak.max(1e-9);
    for v in &mut s {
        *v *= scale;
    }
    s
}

fn add_blemishes(rng: &mut Rng, substrate: &mut Substrate, view: [f64; 2], k: f64) {
    let half = [ROI_WIDTH as f64 * k / 2.0, ROI_HEIGHT as f64 * k / 2.0];
    if rng.chance(0.7) {
        substrate.blemishes.push(Blemish::Dust {
            at_um: [
                view[0] + rng.range(-1.0, 1.0) * half[0],
                view[1] + rng.range(-1.0, 1.0) * half[1],
            ],
            radius_um: rng.range(9.0, 27.0),
            opacity: rng.range(0.5, 0.9),
        });
    }
    if rng.chance(0.5) {
        let a = rng.range(0.0, std::f64::consts::PI);
        let (s, c) = a.sin_cos();
        let at = [
            view[0] + rng.range(-0.6, 0.6) * half[0],
            view[1] + rng.range(-0.6, 0.6) * half[1],
        ];
        let len = rng.range(60.0, 400.0);
        substrate.blemishes.push(Blemish::Scratch {
            a_um: [at[0] - c * len / 2.0, at[1] - s * len / 2.0],
            b_um: [at[0] + c * len / 2.0, at[1] + s * len / 2.0],
            width_um: rng.range(5.0, 12.0),
            depth: rng.range(0.3, 0.7),
        });
    }
}

/// A rendered frame with its truth.
#[derive(Debug, Clone)]
pub struct RenderedFrame {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
    pub truth: FrameTruth,
}

/// Renders the default ROI of `scenario(preset, seed)` with noise drawn from `noise_seed`.
pub fn render_preset(renderer: &mut Renderer, preset: Preset, seed: u64, noise_seed: u64) -> RenderedFrame {
    let (scene, view) = scenario(preset, seed);
    render_scene(renderer, &scene, &view, ROI_WIDTH, ROI_HEIGHT, noise_seed)
}

pub fn render_scene(
    renderer: &mut Renderer,
    scene: &Scene,
    view: &View,
    width: usize,
    height: usize,
    noise_seed: u64,
) -> RenderedFrame {
    let mut pixels = vec![0u8; width * height];
    let mut noise = Rng::new(noise_seed).fork(3);
    let truth = renderer.render(scene, view, width, height, &mut noise, &mut pixels);
    RenderedFrame {
        width,
        height,
        pixels,
        truth,
    }
}
