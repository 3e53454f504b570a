//! Calibration and homing on full (VGA) frames, before servoing (the paper's §III.A):
//! focus, shading, orientation, and the upper-left cup.
//!
//! - [`focus`]: the Laplacian sharpness, its threshold decision, and the focus search;
//! - [`shading`]: the paper's Gaussian background subtraction, and a flat field;
//! - [`hough`]: the paper's orientation, a probabilistic Hough transform on Sobel-x;
//! - [`grid_fit`]: ours, a least-squares grid through every measured cup;
//! - [`homing`]: the upper-left cup by eq. (1), the homing state machine, the ROI choice.
//!
//! [`Calibrator`] runs them on one frame: the Hough angle first (it needs no cups), then
//! the cups by the on-line step's edge fit, segmented by a Difference of Gaussians and
//! told the Hough angle so that it allows for tilted outlines, then the grid fit through
//! them (and, where the fit's angle differs from the hint by more than a quarter degree,
//! the cups once more with the better hint).

pub mod focus;
pub mod grid_fit;
pub mod homing;
pub mod hough;
pub mod shading;

use crate::detector::Detector;
use crate::types::{Algorithm, DetectError, DetectorConfig, Polarity, Rejection, Segmentation};
use grid_fit::{fit_grid_with, GridFit, GridFitConfig};
use hough::{Hough, HoughConfig};

/// Settings of a [`Calibrator`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibConfig {
    /// Largest frame, px.
    pub max_width: usize,
    pub max_height: usize,
    pub polarity: Polarity,
    /// Nominal cup size and pitch, px.
    pub cup_w_px: f64,
    pub cup_h_px: f64,
    pub pitch_x_px: f64,
    pub pitch_y_px: f64,
    pub hough: HoughConfig,
    /// Servoing is refused beyond this grid angle, radians (the paper's ±1°).
    pub max_angle_rad: f64,
    /// ... and when the frame's edges are wider than this, px (1σ of the gradient peak;
    /// 1.0 in focus, 1.5 at a PSF of σ ≈ 1.3 px, where centres are still good to 0.04 px).
    pub max_edge_width_px: f64,
}

impl Default for CalibConfig {
    fn default() -> Self {
        Self {
            max_width: 659,
            max_height: 493,
            polarity: Polarity::Auto,
            cup_w_px: 36.0,
            cup_h_px: 11.0,
            pitch_x_px: 44.0,
            pitch_y_px: 15.0,
            hough: HoughConfig::default(),
            max_angle_rad: 1f64.to_radians(),
            max_edge_width_px: 1.5,
        }
    }
}

/// What calibration found in one frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Calibration {
    /// Mean |Laplacian|, grey levels ([`focus::sharpness`]).
    pub focus: f64,
    /// Grid angle from the grid fit, radians (`None`: no grid).
    pub angle_rad: Option<f64>,
    /// The paper's Hough angle, radians (`None`: no lines).
    pub angle_hough_rad: Option<f64>,
    pub grid: Option<GridFit>,
    /// Centres of every fully visible cup, px (the edge fit's measured cups).
    pub centres: Vec<[f64; 2]>,
    /// Grid positions of the cups not measured (missing, defective, refused) inside the
    /// rows and columns of the measured ones and fully inside the frame, px.
    pub filled: Vec<[f64; 2]>,
    /// The cup nearest pixel (0, 0), eq. (1), of the measured and filled positions: a
    /// missing or refused corner cup is still the substrate's first.
    pub upper_left: Option<[f64; 2]>,
    /// The frame's gradient-peak widths across horizontal and vertical edges, px (1σ):
    /// about 1.0 in focus at σ_PSF 0.7, growing with defocus.
    pub edge_width_px: Option<[f32; 2]>,
}

/// Why calibration refuses to let servoing start.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CalibError {
    #[error("no cup grid found: the orientation cannot be measured")]
    NoGrid,
    #[error("out of focus: edges {width_px:.2} px wide (1σ), more than {limit_px:.2} px: adjust the camera's height")]
    OutOfFocus { width_px: f64, limit_px: f64 },
    #[error(
        "the substrate is turned {angle_deg:.3}° in the image, beyond the {limit_deg:.3}° allowed: turn the camera or re-place the substrate"
    )]
    AngleTooLarge { angle_deg: f64, limit_deg: f64 },
}

/// Runs calibration on full frames; owns its buffers.
#[derive(Debug, Clone)]
pub struct Calibrator {
    pub config: CalibConfig,
    detector: Detector,
    hough: Hough,
    angles: Vec<f64>,
    nodes: Vec<(i32, i32)>,
    indices: Vec<(f64, f64)>,
    /// Box centres of the refused cup-shaped blobs of the last pass.
    seen: Vec<[f64; 2]>,
}

/// The detector's hint is renewed when the grid's angle is this far from it, radians.
const REHINT_RAD: f64 = 0.25 * std::f64::consts::PI / 180.0;

impl Calibrator {
    pub fn new(config: CalibConfig) -> Self {
        let detector = Detector::new(DetectorConfig {
            algorithm: Algorithm::EdgeFit,
            polarity: config.polarity,
            cup_w_px: config.cup_w_px,
            cup_h_px: config.cup_h_px,
            pitch_x_px: config.pitch_x_px,
            pitch_y_px: config.pitch_y_px,
            max_width: config.max_width,
            max_height: config.max_height,
            segmentation: Segmentation::Dog,
            ..Default::default()
        });
        Self {
            config,
            detector,
            hough: Hough::new(config.hough),
            angles: Vec::new(),
            nodes: Vec::new(),
            indices: Vec::new(),
            seen: Vec::new(),
        }
    }

    /// Calibration of one 8-bit frame (row-major, stride = width).
    pub fn calibrate(&mut self, pixels: &[u8], width: usize, height: usize) -> Result<Calibration, DetectError> {
        self.detector.check_frame(pixels, width, height)?;
        let mut out = Calibration::default();
        let hough = self.hough.run(pixels, width, height);
        let hint = hough.angle_rad.unwrap_or(0.0);
        self.measure_into(pixels, width, height, hint, &mut out)?;
        out.angle_hough_rad = hough.angle_rad;
        out.focus = focus::sharpness(pixels, width, height);
        Ok(out)
    }

    /// The cups of a full frame, the grid through them and the upper-left cup, without the
    /// focus measure and the Hough transform: the per-frame work of homing, given the
    /// angle from calibration (or 0) as the detector's first hint.
    pub fn measure(
        &mut self,
        pixels: &[u8],
        width: usize,
        height: usize,
        angle_hint_rad: f64,
    ) -> Result<Calibration, DetectError> {
        let mut out = Calibration::default();
        self.measure_into(pixels, width, height, angle_hint_rad, &mut out)?;
        Ok(out)
    }

    /// [`Calibrator::measure`] into `out`, reusing its buffers: after a first frame of each
    /// size, no allocation.
    pub fn measure_into(
        &mut self,
        pixels: &[u8],
        width: usize,
        height: usize,
        angle_hint_rad: f64,
        out: &mut Calibration,
    ) -> Result<(), DetectError> {
        // Not measured here (`calibrate` adds them).
        out.focus = 0.0;
        out.angle_hough_rad = None;
        let frame_centre = [(width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0];
        let grid_cfg = GridFitConfig {
            pitch_x_px: self.config.pitch_x_px,
            pitch_y_px: self.config.pitch_y_px,
            ..Default::default()
        };
        let mut hint = angle_hint_rad;
        for pass in 1..=2 {
            self.detector.config.angle_hint_rad = hint;
            let d = self.detector.detect(pixels, width, height)?;
            out.centres.clear();
            out.centres.extend(d.measured().map(|c| [c.x, c.y]));
            // Cup-shaped blobs refused by a defect test still mark where a cup is.
            self.seen.clear();
            self.seen.extend(
                d.rejected()
                    .filter(|c| {
                        !matches!(
                            c.rejection,
                            Some(Rejection::TouchesBorder | Rejection::Size | Rejection::Shape | Rejection::Duplicate)
                        )
                    })
                    .map(|c| {
                        let b = c.bbox;
                        [(b[0] as f64 + b[2] as f64) / 2.0, (b[1] as f64 + b[3] as f64) / 2.0]
                    }),
            );
            // The first angle for the grid's indices: the cups' own (median), else the hint.
            self.angles.clear();
            self.angles.extend(d.measured().map(|c| c.angle_rad as f64));
            let first = median(&mut self.angles).unwrap_or(hint);
            out.grid = fit_grid_with(&out.centres, first, frame_centre, &grid_cfg, &mut self.indices);
            out.angle_rad = out.grid.map(|g| g.angle_rad);
            out.edge_width_px = d.edge_width_px;
            match out.angle_rad {
                Some(a) if (a - hint).abs() > REHINT_RAD && pass == 1 => hint = a,
                _ => break,
            }
        }
        out.filled.clear();
        if let Some(g) = out.grid {
            self.fill(&g, width, height, out);
        }
        out.upper_left = homing::upper_left(out.centres.iter().chain(&out.filled).copied());
        Ok(())
    }

    /// The grid nodes without a measured cup, inside the index span of the cups on the grid
    /// (measured, or refused blobs within 2 px of a node: their box centres) and with the
    /// cup's rectangle at least a pixel inside the frame.
    fn fill(&mut self, g: &GridFit, width: usize, height: usize, out: &mut Calibration) {
        const MAX_FILLED: usize = 4096;
        let max_residual = GridFitConfig::default().max_residual_px;
        self.nodes.clear();
        self.nodes.extend(
            out.centres
                .iter()
                .filter_map(|&p| g.node_of(p))
                .filter(|&(_, r)| r <= max_residual)
                .map(|(n, _)| n),
        );
        let seen = self
            .seen
            .iter()
            .filter_map(|&p| g.node_of(p))
            .filter(|&(_, r)| r <= 2.0)
            .map(|(n, _)| n);
        let mut span: Option<((i32, i32), (i32, i32))> = None;
        for (i, j) in self.nodes.iter().copied().chain(seen) {
            let (lo, hi) = span.get_or_insert(((i, j), (i, j)));
            *lo = (lo.0.min(i), lo.1.min(j));
            *hi = (hi.0.max(i), hi.1.max(j));
        }
        let Some((lo, hi)) = span else { return };
        self.nodes.sort_unstable();
        let cup = CupOutline::new(self.config.cup_w_px, self.config.cup_h_px, g.angle_rad);
        out.filled.clear();
        for j in lo.1..=hi.1 {
            for i in lo.0..=hi.0 {
                if self.nodes.binary_search(&(i, j)).is_ok() || out.filled.len() >= MAX_FILLED {
                    continue;
                }
                let q = g.at(i, j);
                if cup.margin_px(q, [width, height]) >= 1.0 {
                    out.filled.push(q);
                }
            }
        }
    }

    /// Whether servoing may start: a grid, in focus, turned no more than the configured
    /// limit.
    pub fn check(&self, c: &Calibration) -> Result<(), CalibError> {
        let a = c.angle_rad.ok_or(CalibError::NoGrid)?;
        if let Some(w) = c.edge_width_px {
            let width_px = w[0].max(w[1]) as f64;
            if width_px > self.config.max_edge_width_px {
                return Err(CalibError::OutOfFocus {
                    width_px,
                    limit_px: self.config.max_edge_width_px,
                });
            }
        }
        if a.abs() > self.config.max_angle_rad {
            return Err(CalibError::AngleTooLarge {
                angle_deg: a.to_degrees(),
                limit_deg: self.config.max_angle_rad.to_degrees(),
            });
        }
        Ok(())
    }
}

/// A cup's rectangle turned by the grid angle, by its half extents along the image axes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CupOutline {
    half: [f64; 2],
}

impl CupOutline {
    pub(crate) fn new(cup_w_px: f64, cup_h_px: f64, angle_rad: f64) -> Self {
        let (s, c) = angle_rad.sin_cos();
        Self {
            half: [
                0.5 * (cup_w_px * c.abs() + cup_h_px * s.abs()),
                0.5 * (cup_w_px * s.abs() + cup_h_px * c.abs()),
            ],
        }
    }

    /// The smallest distance from the cup centred at `p` to the edge of a frame `size`
    /// px (pixel k covers [k − ½, k + ½), so the frame spans −½ … size − ½); negative
    /// where the frame cuts it.
    pub(crate) fn margin_px(&self, p: [f64; 2], size: [usize; 2]) -> f64 {
        (p[0] - self.half[0] + 0.5)
            .min(size[0] as f64 - 0.5 - (p[0] + self.half[0]))
            .min(p[1] - self.half[1] + 0.5)
            .min(size[1] as f64 - 0.5 - (p[1] + self.half[1]))
    }
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m)
}
