//! Homing onto the substrate's upper-left cup (the paper's §III.A, eq. (1) and (2)), and
//! the choice of the ROI that the on-line step starts from.
//!
//! Each settled full frame gives the centres of its fully visible cups. The upper-left cup
//! is the one nearest pixel (0, 0) (eq. (1)); the stage is asked to move the view so that
//! this cup comes to the image centre. Where more cups lie beyond it up and to the left,
//! the next frame finds a new upper-left cup, and so on: the sequence ends when the cup
//! nearest the image's corner is the one at the centre, within a tolerance (eq. (2)),
//! which happens only at the substrate's corner cup. Then the 132 × 45 ROI is placed on
//! the sensor so that this cup is the upper-left one of the nine it sees.
//!
//! Pure: results of frames in, target moves out. Moves are of the view position (the
//! substrate point under the image centre, µm, DESIGN.md §3); the stage reports when it
//! has settled, and frames taken before that are not used.

use crate::calib::{Calibration, CupOutline};

/// Settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HomingConfig {
    /// Object-side pixel size, µm.
    pub um_per_px: f64,
    /// The upper-left cup is centred when it is this close to the image centre, px.
    pub tolerance_px: f64,
    /// Moves allowed before homing gives up.
    pub max_moves: usize,
    /// The ROI's size, px, and the sensor's (the full frame's).
    pub roi: [usize; 2],
    pub sensor: [usize; 2],
    /// Nominal cup size, px, for the ROI's margin check.
    pub cup_w_px: f64,
    pub cup_h_px: f64,
    /// Each of the nine cups' rectangles must be at least this far inside the ROI, px: the
    /// on-line step measures a cup whose blurred edge has a pixel's room (at 0.9° the nine
    /// cups leave 2 px in a 132 × 45 ROI, 1 px on each side when centred).
    pub roi_margin_px: f64,
    /// The ROI's offset is whole pixels: the last moves (at most `max_trims`) shift the
    /// substrate by the fraction left, until it is within `trim_tolerance_px`.
    pub max_trims: usize,
    pub trim_tolerance_px: f64,
}

impl Default for HomingConfig {
    fn default() -> Self {
        Self {
            um_per_px: 6.0,
            tolerance_px: 1.0,
            max_moves: 12,
            roi: [132, 45],
            sensor: [659, 493],
            cup_w_px: 36.0,
            cup_h_px: 11.0,
            roi_margin_px: 0.75,
            max_trims: 3,
            trim_tolerance_px: 0.2,
        }
    }
}

/// What homing asks for next.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HomingStep {
    /// Move the view by this much (substrate µm, x along a row, y down). Moves are
    /// numbered from 1; frames count again once the stage reports move `id` done and
    /// settled (see [`Homing::step`]).
    Move {
        id: u32,
        delta_view_um: [f64; 2],
    },
    /// The frame was exposed before the stage had settled after the last move: send the
    /// next one.
    Wait,
    /// The upper-left cup is centred and the ROI chosen.
    Done(HomingResult),
    Failed(HomingError),
}

/// The end of homing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HomingResult {
    /// The upper-left cup in the last full frame, px, and its distance from the centre.
    pub upper_left_px: [f64; 2],
    pub error_px: f64,
    /// Grid angle of the last frame, radians.
    pub angle_rad: f64,
    /// The ROI's offset on the sensor (its top-left pixel), px.
    pub roi_offset: [usize; 2],
    /// The nine cups' expected centres in ROI coordinates, row by row from the
    /// upper-left cup.
    pub roi_cups: [[f64; 2]; 9],
    /// The smallest distance of their rectangles from the ROI's edge, px.
    pub roi_margin_px: f64,
    /// Moves it took, the trims of the ROI's sub-pixel placement included.
    pub moves: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum HomingError {
    #[error("no cup in the full frame: the substrate is not under the camera")]
    NoCups,
    #[error("the grid could not be fitted to the cups in view (fewer than two rows and columns)")]
    NoGrid,
    #[error("the upper-left cup is still {error_px:.1} px from the image centre after {moves} moves")]
    NotConverging { moves: usize, error_px: f64 },
    #[error(
        "nine full cups do not fit the {w} × {h} px ROI at a grid angle of {angle_deg:.2}° (margin {margin_px:.2} px)"
    )]
    RoiDoesNotFit {
        w: usize,
        h: usize,
        angle_deg: f64,
        margin_px: f64,
    },
    #[error(
        "the ROI's sub-pixel trim did not converge in {trims} moves (still {residual_px:.2} px off, margin {margin_px:.2} px): the stage does not move as commanded"
    )]
    TrimNotConverging {
        trims: usize,
        residual_px: f64,
        margin_px: f64,
    },
    #[error("the ROI around the upper-left cup would leave the sensor")]
    RoiOffSensor,
}

/// The homing state machine.
#[derive(Debug, Clone)]
pub struct Homing {
    pub config: HomingConfig,
    moves: usize,
    /// The id of the last move asked for (0: none yet).
    last_move: u32,
    finished: bool,
    /// Sub-pixel trims made (the cup is centred from the first one on).
    trims: usize,
}

impl Homing {
    pub fn new(config: HomingConfig) -> Self {
        Self {
            config,
            moves: 0,
            last_move: 0,
            finished: false,
            trims: 0,
        }
    }

    /// Takes the result of a full frame and the id of the last move the stage had finished
    /// and settled on before the frame's exposure began (0 before any move). Frames
    /// exposed earlier than that, while the stage still moved or before it started (a
    /// camera's latency), are not used: they would ask for the same move twice.
    pub fn step(&mut self, frame: &Calibration, settled_move: u32) -> HomingStep {
        if self.finished || settled_move < self.last_move {
            return HomingStep::Wait;
        }
        let cfg = self.config;
        let Some(ul) = frame.upper_left else {
            return self.fail(HomingError::NoCups);
        };
        let centre = [(cfg.sensor[0] as f64 - 1.0) / 2.0, (cfg.sensor[1] as f64 - 1.0) / 2.0];
        let d = [ul[0] - centre[0], ul[1] - centre[1]];
        let error_px = d[0].hypot(d[1]);
        let angle = frame.angle_rad.or(frame.angle_hough_rad).unwrap_or(0.0);
        // Once trimming, the cup may sit off the centre by the trims (≤ 0.71 px with a
        // stage that moves as commanded) as well.
        let centred = error_px <= cfg.tolerance_px || (self.trims > 0 && error_px <= cfg.tolerance_px + 1.0);
        if !centred {
            if self.moves >= cfg.max_moves {
                return self.fail(HomingError::NotConverging {
                    moves: self.moves,
                    error_px,
                });
            }
            return self.move_by(image_to_view_um(cfg.um_per_px, angle, d));
        }
        let Some(grid) = frame.grid else {
            return self.fail(HomingError::NoGrid);
        };
        let plan = match plan_roi(&cfg, ul, grid.u, grid.v, angle) {
            Ok(p) => p,
            Err(e) => return self.fail(e),
        };
        let r = plan.residual_px;
        let off = r[0].abs().max(r[1].abs());
        // A trim gains at most the residual: where even that misses the margin, the nine
        // cups do not fit at this angle.
        if plan.margin_px + off < cfg.roi_margin_px {
            return self.fail(HomingError::RoiDoesNotFit {
                w: cfg.roi[0],
                h: cfg.roi[1],
                angle_deg: angle.to_degrees(),
                margin_px: plan.margin_px + off,
            });
        }
        // Trim what is over the tolerance, or anything at all where the margin is short.
        if off > cfg.trim_tolerance_px || (plan.margin_px < cfg.roi_margin_px && off > 0.02) {
            if self.trims < cfg.max_trims {
                self.trims += 1;
                return self.move_by(image_to_view_um(cfg.um_per_px, angle, r));
            }
            if plan.margin_px < cfg.roi_margin_px {
                return self.fail(HomingError::TrimNotConverging {
                    trims: self.trims,
                    residual_px: off,
                    margin_px: plan.margin_px,
                });
            }
        }
        if plan.margin_px < cfg.roi_margin_px {
            return self.fail(HomingError::RoiDoesNotFit {
                w: cfg.roi[0],
                h: cfg.roi[1],
                angle_deg: angle.to_degrees(),
                margin_px: plan.margin_px,
            });
        }
        self.finished = true;
        HomingStep::Done(HomingResult {
            upper_left_px: ul,
            error_px,
            angle_rad: angle,
            roi_offset: plan.offset,
            roi_cups: plan.cups,
            roi_margin_px: plan.margin_px,
            moves: self.moves,
        })
    }

    fn move_by(&mut self, delta_view_um: [f64; 2]) -> HomingStep {
        self.moves += 1;
        self.last_move += 1;
        HomingStep::Move {
            id: self.last_move,
            delta_view_um,
        }
    }

    fn fail(&mut self, e: HomingError) -> HomingStep {
        self.finished = true;
        HomingStep::Failed(e)
    }
}

/// The view move (substrate µm) that shifts image content by −`d_px`: the point at
/// centre + d comes to the centre. Image = centre + R(a)·(s − v)/k, so Δv = k·R(−a)·d.
pub fn image_to_view_um(um_per_px: f64, angle_rad: f64, d_px: [f64; 2]) -> [f64; 2] {
    let (s, c) = angle_rad.sin_cos();
    [
        um_per_px * (c * d_px[0] + s * d_px[1]),
        um_per_px * (-s * d_px[0] + c * d_px[1]),
    ]
}

/// The cup nearest pixel (0, 0), eq. (1).
pub fn upper_left(centres: impl IntoIterator<Item = [f64; 2]>) -> Option<[f64; 2]> {
    centres
        .into_iter()
        .min_by(|a, b| a[0].hypot(a[1]).total_cmp(&b[0].hypot(b[1])))
}

/// An ROI placement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoiPlan {
    /// The ROI's offset on the sensor (its top-left pixel), px.
    pub offset: [usize; 2],
    /// The nine cups' expected centres in ROI coordinates, row by row from the upper-left
    /// cup, and the smallest margin of their rectangles from the ROI's edge, px.
    pub cups: [[f64; 2]; 9],
    pub margin_px: f64,
    /// What the whole-pixel offset leaves: the middle cup sits this far from the ROI's
    /// centre, px (a move by it, [`image_to_view_um`], centres the nine).
    pub residual_px: [f64; 2],
}

/// The ROI that shows the 3 × 3 cups from the upper-left cup at `ul` (sensor px) on the
/// grid with pitch vectors `u`, `v`: the whole-pixel offset nearest to centring the middle
/// cup.
pub fn plan_roi(
    cfg: &HomingConfig,
    ul: [f64; 2],
    u: [f64; 2],
    v: [f64; 2],
    angle_rad: f64,
) -> Result<RoiPlan, HomingError> {
    let mid = [ul[0] + u[0] + v[0], ul[1] + u[1] + v[1]];
    let half = [(cfg.roi[0] as f64 - 1.0) / 2.0, (cfg.roi[1] as f64 - 1.0) / 2.0];
    let exact = [mid[0] - half[0], mid[1] - half[1]];
    let (ox, oy) = (exact[0].round(), exact[1].round());
    if ox < 0.0 || oy < 0.0 || ox as usize + cfg.roi[0] > cfg.sensor[0] || oy as usize + cfg.roi[1] > cfg.sensor[1] {
        return Err(HomingError::RoiOffSensor);
    }
    let cup = CupOutline::new(cfg.cup_w_px, cfg.cup_h_px, angle_rad);
    let mut cups = [[0.0; 2]; 9];
    let mut margin = f64::INFINITY;
    for j in 0..3 {
        for i in 0..3 {
            let p = [
                ul[0] + i as f64 * u[0] + j as f64 * v[0] - ox,
                ul[1] + i as f64 * u[1] + j as f64 * v[1] - oy,
            ];
            cups[j * 3 + i] = p;
            margin = margin.min(cup.margin_px(p, cfg.roi));
        }
    }
    Ok(RoiPlan {
        offset: [ox as usize, oy as usize],
        cups,
        margin_px: margin,
        residual_px: [exact[0] - ox, exact[1] - oy],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::grid_fit::GridFit;

    fn frame_with(ul: Option<[f64; 2]>, angle: f64) -> Calibration {
        let (s, c) = angle.sin_cos();
        Calibration {
            upper_left: ul,
            angle_rad: Some(angle),
            grid: ul.map(|o| GridFit {
                origin: o,
                u: [44.0 * c, 44.0 * s],
                v: [-15.0 * s, 15.0 * c],
                angle_rad: angle,
                angle_sigma_rad: 0.0,
                rms_px: 0.0,
                used: 100,
            }),
            ..Default::default()
        }
    }

    #[test]
    fn moves_toward_the_cup_then_waits_then_trims_then_finishes() {
        let mut h = Homing::new(HomingConfig::default());
        let step = h.step(&frame_with(Some([100.0, 50.0]), 0.0), 0);
        let HomingStep::Move { id: 1, delta_view_um } = step else {
            panic!("{step:?}")
        };
        // The cup is 229 px left of and 196 px above the centre: the view moves that way.
        assert!((delta_view_um[0] - 6.0 * (100.0 - 329.0)).abs() < 1e-9);
        assert!((delta_view_um[1] - 6.0 * (50.0 - 246.0)).abs() < 1e-9);
        // Frames exposed before move 1 had settled (the same view, or on the way) are not
        // used: they would ask for the move again.
        assert_eq!(h.step(&frame_with(Some([100.0, 50.0]), 0.0), 0), HomingStep::Wait);
        assert_eq!(h.step(&frame_with(Some([200.0, 150.0]), 0.0), 0), HomingStep::Wait);
        // Centred within the tolerance: the middle cup (1, 1) at (373.3, 261.3) wants the
        // offset (307.8, 239.3); the ROI takes (308, 239) and a trim moves by the rest.
        let step = h.step(&frame_with(Some([329.3, 246.3]), 0.0), 1);
        let HomingStep::Move { id: 2, delta_view_um } = step else {
            panic!("{step:?}")
        };
        assert!((delta_view_um[0] - 6.0 * -0.2).abs() < 1e-9 && (delta_view_um[1] - 6.0 * 0.3).abs() < 1e-9);
        assert_eq!(h.step(&frame_with(Some([329.3, 246.3]), 0.0), 1), HomingStep::Wait);
        let done = h.step(&frame_with(Some([329.5, 246.0]), 0.0), 2);
        let HomingStep::Done(r) = done else { panic!("{done:?}") };
        assert_eq!(r.moves, 2);
        assert_eq!(r.roi_offset, [308, 239]);
        assert!((r.roi_cups[0][0] - 21.5).abs() < 1e-9 && (r.roi_cups[0][1] - 7.0).abs() < 1e-9);
        assert!((r.roi_margin_px - 2.0).abs() < 1e-9, "{}", r.roi_margin_px);
        assert_eq!(
            h.step(&frame_with(Some([329.5, 246.0]), 0.0), 2),
            HomingStep::Wait,
            "finished"
        );
    }

    #[test]
    fn trims_that_do_not_converge_are_reported() {
        // A stage that does not move at all: the trims keep asking for the same 0.45 px
        // (the middle cup at y 262.45 wants the offset 240.45).
        // At 0.9° the nine cups fit only when centred.
        let mut h = Homing::new(HomingConfig::default());
        let a = 0.9f64.to_radians();
        let mut settled = 0;
        let last = loop {
            match h.step(&frame_with(Some([329.0, 246.761]), a), settled) {
                HomingStep::Move { id, .. } => settled = id,
                other => break other,
            }
        };
        assert!(
            matches!(
                last,
                HomingStep::Failed(HomingError::TrimNotConverging { trims: 3, .. })
            ),
            "{last:?}"
        );
    }

    #[test]
    fn rotation_of_the_move() {
        // Turned by a, an image offset along the grid's x axis is a move along a row.
        let a = 0.8f64.to_radians();
        let d = image_to_view_um(6.0, a, [10.0 * a.cos(), 10.0 * a.sin()]);
        assert!((d[0] - 60.0).abs() < 1e-9 && d[1].abs() < 1e-9);
    }

    #[test]
    fn failures() {
        let mut h = Homing::new(HomingConfig::default());
        assert_eq!(
            h.step(&frame_with(None, 0.0), 0),
            HomingStep::Failed(HomingError::NoCups)
        );
        let mut h = Homing::new(HomingConfig {
            max_moves: 2,
            ..Default::default()
        });
        for id in 1..=2 {
            assert!(matches!(
                h.step(&frame_with(Some([10.0, 10.0]), 0.0), id - 1),
                HomingStep::Move { id: i, .. } if i == id
            ));
        }
        assert!(matches!(
            h.step(&frame_with(Some([10.0, 10.0]), 0.0), 2),
            HomingStep::Failed(HomingError::NotConverging { moves: 2, .. })
        ));
        // At 4° the nine cups do not fit 45 rows.
        let mut h = Homing::new(HomingConfig::default());
        assert!(matches!(
            h.step(&frame_with(Some([329.0, 246.0]), 4f64.to_radians()), 0),
            HomingStep::Failed(HomingError::RoiDoesNotFit { .. })
        ));
        assert_eq!(upper_left([[5.0, 5.0], [1.0, 6.0], [3.0, 3.0]]), Some([3.0, 3.0]));
        assert_eq!(upper_left([]), None);
    }
}
