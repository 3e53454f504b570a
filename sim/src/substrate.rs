//! The substrate: a grid of OLED cups with manufacturing scatter and defects.
//!
//! Coordinates are those of DESIGN.md §3: micrometres, origin at the centre of cup
//! (row 0, col 0), x along a row, y down.

use crate::rng::Rng;
use serde::{Deserialize, Serialize};

/// The nominal cup grid. Defaults are the design's: 216 × 66 µm cups on a 264 × 90 µm
/// pitch, which at 6 µm/px is 36 × 11 px cups on a 44 × 15 px pitch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Geometry {
    /// Cup width along a row, µm.
    pub cup_w_um: f64,
    /// Cup height across rows, µm.
    pub cup_h_um: f64,
    /// Distance between cup centres along a row, µm.
    pub pitch_x_um: f64,
    /// Distance between cup centres across rows, µm.
    pub pitch_y_um: f64,
    /// Radius of the cups' rounded corners, µm.
    pub corner_radius_um: f64,
}

impl Default for Geometry {
    fn default() -> Self {
        Self {
            cup_w_um: 216.0,
            cup_h_um: 66.0,
            pitch_x_um: 264.0,
            pitch_y_um: 90.0,
            corner_radius_um: 9.0,
        }
    }
}

/// How a substrate deviates from the nominal grid; all figures are 1σ unless named as a range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SubstrateConfig {
    pub geometry: Geometry,
    pub rows: usize,
    pub cols: usize,
    /// Per-cup position scatter, µm (1σ, each axis).
    pub position_jitter_um: f64,
    /// Per-cup size scatter, µm (1σ, each dimension).
    pub size_jitter_um: f64,
    /// Smooth in-cup reflectance variation: peak amplitude as a fraction of the cup–bank
    /// contrast (a linear gradient across the cup plus one or two Gaussian bumps).
    pub nonuniformity: f64,
    /// Probability that a cup is missing entirely.
    pub p_missing: f64,
    /// Probability that a cup is broken (a notch bitten out of one side).
    pub p_broken: f64,
}

impl Default for SubstrateConfig {
    fn default() -> Self {
        Self {
            geometry: Geometry::default(),
            rows: 7,
            cols: 7,
            position_jitter_um: 0.5,
            size_jitter_um: 0.5,
            nonuniformity: 0.10,
            p_missing: 0.0,
            p_broken: 0.0,
        }
    }
}

/// A smooth reflectance bump inside a cup, in the cup's own axes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bump {
    /// Offset from the cup centre, µm.
    pub at_um: [f64; 2],
    /// Width, µm (1σ).
    pub sigma_um: f64,
    /// Relative amplitude (fraction of contrast), signed.
    pub amplitude: f64,
}

/// The reflectance of a cup relative to its nominal value: 1 + g·d + Σ bumps, where d is
/// the offset from the cup centre in µm.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Reflectance {
    /// Linear gradient, fraction per µm, in the cup's axes.
    pub gradient_per_um: [f64; 2],
    pub bumps: Vec<Bump>,
}

/// A notch bitten out of a cup: an axis-aligned rectangle in the cup's frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Notch {
    pub at_um: [f64; 2],
    pub half_size_um: [f64; 2],
}

/// What is wrong with a cup, if anything.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DefectKind {
    Missing,
    Broken,
    Dust,
    Scratch,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cup {
    pub row: i32,
    pub col: i32,
    /// True centre in substrate coordinates, µm.
    pub centre_um: [f64; 2],
    /// True width and height, µm.
    pub size_um: [f64; 2],
    pub reflectance: Reflectance,
    pub missing: bool,
    pub notch: Option<Notch>,
}

/// A substrate-wide defect that may touch several cups.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Blemish {
    /// An opaque particle: a disc, µm.
    Dust {
        at_um: [f64; 2],
        radius_um: f64,
        opacity: f64,
    },
    /// A thin straight scratch from `a_um` to `b_um` that darkens (depth > 0) or
    /// brightens (depth < 0) what it crosses.
    Scratch {
        a_um: [f64; 2],
        b_um: [f64; 2],
        width_um: f64,
        depth: f64,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Substrate {
    pub config: SubstrateConfig,
    pub cups: Vec<Cup>,
    pub blemishes: Vec<Blemish>,
}

impl Substrate {
    /// The nominal centre of cup (row, col), µm.
    pub fn nominal_centre_um(g: &Geometry, row: i32, col: i32) -> [f64; 2] {
        [col as f64 * g.pitch_x_um, row as f64 * g.pitch_y_um]
    }

    /// A seeded random substrate. Cups are indexed from (0, 0) to (rows−1, cols−1).
    pub fn random(config: &SubstrateConfig, seed: u64) -> Self {
        let root = Rng::new(seed);
        let mut rng = root.fork(1);
        let g = config.geometry;
        let mut cups = Vec::with_capacity(config.rows * config.cols);
        for row in 0..config.rows as i32 {
            for col in 0..config.cols as i32 {
                let nominal = Self::nominal_centre_um(&g, row, col);
                let centre_um = [
                    nominal[0] + config.position_jitter_um * rng.normal(),
                    nominal[1] + config.position_jitter_um * rng.normal(),
                ];
                let size_um = [
                    g.cup_w_um + config.size_jitter_um * rng.normal(),
                    g.cup_h_um + config.size_jitter_um * rng.normal(),
                ];
                let reflectance = random_reflectance(&mut rng, config.nonuniformity, size_um);
                let missing = rng.chance(config.p_missing);
                let broken = !missing && rng.chance(config.p_broken);
                let notch = broken.then(|| random_notch(&mut rng, size_um));
                cups.push(Cup {
                    row,
                    col,
                    centre_um,
                    size_um,
                    reflectance,
                    missing,
                    notch,
                });
            }
        }
        Self {
            config: *config,
            cups,
            blemishes: Vec::new(),
        }
    }

    pub fn cup(&self, row: i32, col: i32) -> Option<&Cup> {
        if row < 0 || col < 0 || row as usize >= self.config.rows || col as usize >= self.config.cols {
            return None;
        }
        self.cups.get(row as usize * self.config.cols + col as usize)
    }

    /// The defect that spoils a cup, if any: its own (missing, broken) or a blemish that
    /// reaches at least `depth_um` into the cup's real outline (the rounded rectangle).
    pub fn defect_of(&self, cup: &Cup, depth_um: f64) -> Option<DefectKind> {
        if cup.missing {
            return Some(DefectKind::Missing);
        }
        if cup.notch.is_some() {
            return Some(DefectKind::Broken);
        }
        let shape = RoundedRect {
            centre: cup.centre_um,
            half: [cup.size_um[0] / 2.0, cup.size_um[1] / 2.0],
            radius: self.config.geometry.corner_radius_um,
        };
        for b in &self.blemishes {
            match *b {
                Blemish::Dust { at_um, radius_um, .. } => {
                    if shape.distance(at_um) < radius_um - depth_um {
                        return Some(DefectKind::Dust);
                    }
                }
                Blemish::Scratch {
                    a_um, b_um, width_um, ..
                } => {
                    let len = (b_um[0] - a_um[0]).hypot(b_um[1] - a_um[1]);
                    let steps = (len / 0.5).ceil().max(1.0) as usize;
                    let hit = (0..=steps).any(|i| {
                        let t = i as f64 / steps as f64;
                        let p = [a_um[0] + t * (b_um[0] - a_um[0]), a_um[1] + t * (b_um[1] - a_um[1])];
                        shape.distance(p) < width_um / 2.0 - depth_um
                    });
                    if hit {
                        return Some(DefectKind::Scratch);
                    }
                }
            }
        }
        None
    }
}

/// A rectangle with rounded corners, µm.
struct RoundedRect {
    centre: [f64; 2],
    half: [f64; 2],
    radius: f64,
}

impl RoundedRect {
    /// Signed distance from `p` to the outline: negative inside.
    fn distance(&self, p: [f64; 2]) -> f64 {
        let r = self.radius.min(self.half[0]).min(self.half[1]);
        let q = [
            (p[0] - self.centre[0]).abs() - (self.half[0] - r),
            (p[1] - self.centre[1]).abs() - (self.half[1] - r),
        ];
        let outside = q[0].max(0.0).hypot(q[1].max(0.0));
        let inside = q[0].max(q[1]).min(0.0);
        outside + inside - r
    }
}

fn random_reflectance(rng: &mut Rng, amplitude: f64, size_um: [f64; 2]) -> Reflectance {
    if amplitude <= 0.0 {
        return Reflectance::default();
    }
    // A gradient whose ends reach ±amplitude/2 across the cup, plus bumps of up to
    // ±amplitude, so the peak deviation stays near ±amplitude.
    let ga = rng.range(-0.5, 0.5) * amplitude;
    let gb = rng.range(-0.5, 0.5) * amplitude;
    let gradient_per_um = [ga / (size_um[0] / 2.0), gb / (size_um[1] / 2.0)];
    let n = 1 + rng.below(2);
    let bumps = (0..n)
        .map(|_| Bump {
            at_um: [rng.range(-0.4, 0.4) * size_um[0], rng.range(-0.4, 0.4) * size_um[1]],
            sigma_um: rng.range(12.0, 36.0),
            amplitude: rng.range(-1.0, 1.0) * amplitude * 0.7,
        })
        .collect();
    Reflectance { gradient_per_um, bumps }
}

fn random_notch(rng: &mut Rng, size_um: [f64; 2]) -> Notch {
    let (w, h) = (size_um[0], size_um[1]);
    // A bite out of one of the four sides, 15–40 % of that side long and 25–50 % of the
    // cup deep.
    let side = rng.below(4);
    match side {
        0 | 1 => {
            let len = rng.range(0.15, 0.4) * w;
            let depth = rng.range(0.25, 0.5) * h;
            let x = rng.range(-0.3, 0.3) * w;
            let y = if side == 0 {
                -h / 2.0 + depth / 2.0 - 1.0
            } else {
                h / 2.0 - depth / 2.0 + 1.0
            };
            Notch {
                at_um: [x, y],
                half_size_um: [len / 2.0, depth / 2.0 + 1.0],
            }
        }
        _ => {
            let len = rng.range(0.3, 0.6) * h;
            let depth = rng.range(0.1, 0.25) * w;
            let y = rng.range(-0.2, 0.2) * h;
            let x = if side == 2 {
                -w / 2.0 + depth / 2.0 - 1.0
            } else {
                w / 2.0 - depth / 2.0 + 1.0
            };
            Notch {
                at_um: [x, y],
                half_size_um: [depth / 2.0 + 1.0, len / 2.0],
            }
        }
    }
}

/// Whether segment a–b meets the rectangle [x0, y0, x1, y1] (Liang–Barsky clipping).
#[cfg(test)]
fn segment_hits_rect(a: [f64; 2], b: [f64; 2], r: [f64; 4]) -> bool {
    let d = [b[0] - a[0], b[1] - a[1]];
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    let checks = [
        (-d[0], a[0] - r[0]),
        (d[0], r[2] - a[0]),
        (-d[1], a[1] - r[1]),
        (d[1], r[3] - a[1]),
    ];
    for (p, q) in checks {
        if p == 0.0 {
            if q < 0.0 {
                return false;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
            if t0 > t1 {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_grid_and_lookup() {
        let s = Substrate::random(&SubstrateConfig::default(), 3);
        let c = s.cup(2, 3).expect("cup (2, 3)");
        assert_eq!((c.row, c.col), (2, 3));
        assert!((c.centre_um[0] - 3.0 * 264.0).abs() < 5.0);
        assert!((c.centre_um[1] - 2.0 * 90.0).abs() < 5.0);
        assert!(s.cup(7, 0).is_none() && s.cup(-1, 0).is_none());
    }

    #[test]
    fn same_seed_same_substrate() {
        let cfg = SubstrateConfig {
            p_broken: 0.3,
            ..Default::default()
        };
        assert_eq!(Substrate::random(&cfg, 11), Substrate::random(&cfg, 11));
        assert_ne!(Substrate::random(&cfg, 11), Substrate::random(&cfg, 12));
    }

    #[test]
    fn rounded_rect_distance() {
        let r = RoundedRect {
            centre: [0.0, 0.0],
            half: [10.0, 5.0],
            radius: 2.0,
        };
        assert!((r.distance([0.0, 0.0]) + 5.0).abs() < 1e-12);
        assert!((r.distance([12.0, 0.0]) - 2.0).abs() < 1e-12);
        // Beyond the rounded corner: the rectangle's corner itself is outside the cup.
        assert!(r.distance([10.0, 5.0]) > 0.8);
    }

    #[test]
    fn segment_rect() {
        let r = [0.0, 0.0, 10.0, 10.0];
        assert!(segment_hits_rect([-5.0, 5.0], [15.0, 5.0], r));
        assert!(!segment_hits_rect([-5.0, 15.0], [15.0, 15.0], r));
        assert!(segment_hits_rect([5.0, 5.0], [6.0, 6.0], r));
    }
}
