//! Calibration and homing through the loop (DESIGN.md §2; the paper's §III.A).
//!
//! At power-on nobody knows where the stage is: there is no encoder but the product. The
//! camera takes full frames; vision measures every cup in them, says whether calibration
//! lets servoing start (a grid, in focus, turned no more than allowed) and which cup is the
//! upper-left one. The estimate starts as if that cup were the substrate's first, cup
//! (0, 0); vision's [`Homing`] state machine (#3's library) then asks for view moves until
//! the upper-left cup of a settled frame is the one at the image centre, which happens
//! only at the substrate's corner. Each move is a jerk-limited move closed on the full
//! frames (the same filter and feedback, at their rate); each settled frame in which a new
//! upper-left cup appears moves the estimate's origin to it, so that when homing ends the
//! cup counted as (0, 0) is the substrate's first and the position is absolute. Then the
//! camera is switched to the ROI that homing chose, and servoing starts there.

use crate::geometry::Geometry;
use crate::trajectory::Reference;
use serde::{Deserialize, Serialize};
use shm_schema::{centre_flags, CentreSet, CupState, NO_CELL};
use vision_proc::calib::grid_fit::GridFit;
use vision_proc::calib::homing::{plan_roi, Homing, HomingConfig, HomingError, HomingResult, HomingStep};
use vision_proc::calib::Calibration;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HomeConfig {
    /// Calibrate and home on full frames before the job (off: the stage is taken to be at
    /// `control.start_um` already).
    pub enabled: bool,
    /// Closed-loop bandwidth while homing, Hz: full frames come at `camera.vga_fps`, a few
    /// milliseconds late.
    pub bandwidth_hz: f64,
    /// Acceleration of homing's moves, m/s²: gentle, so that the prediction between two
    /// full frames stays well inside the cups' unwrap limit on a heavier machine too.
    pub accel_m_s2: f64,
    /// A move has settled once it has ended and the estimate has moved by less than this
    /// between each of `settle_frames` full frames, µm. Where the stage rests need not be
    /// the move's end: on a loop closed at 50 Hz static friction holds it a few µm short;
    /// homing measures where it is and asks for the rest.
    pub rest_um: f64,
    pub settle_frames: u32,
    /// Without a measured full frame this long: stop, ms.
    pub blind_limit_ms: f64,
    /// Homing that has not finished after this long fails, s.
    pub timeout_s: f64,
    /// The upper-left cup counts as centred this close to the image centre, px: where a
    /// loop closed on full frames stops against static friction (a move shorter than this
    /// does not break it loose). The ROI is placed around the cup wherever it is.
    pub tolerance_px: f64,
}

impl Default for HomeConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            bandwidth_hz: 25.0,
            accel_m_s2: 0.2,
            rest_um: 0.25,
            settle_frames: 3,
            blind_limit_ms: 300.0,
            timeout_s: 20.0,
            tolerance_px: 2.0,
        }
    }
}

impl HomeConfig {
    pub fn validate(&self) -> Result<(), String> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(pos(self.bandwidth_hz)
            && pos(self.accel_m_s2)
            && pos(self.rest_um)
            && pos(self.blind_limit_ms)
            && pos(self.timeout_s)
            && pos(self.tolerance_px)
            && self.settle_frames > 0)
        {
            return Err("control.home: bandwidth_hz, accel_m_s2, rest_um, settle_frames, blind_limit_ms, timeout_s and tolerance_px must be > 0".into());
        }
        Ok(())
    }
}

/// A full frame's centre set as vision's calibration library takes it: the upper-left cup,
/// the measured angle, the cups, and the grid fitted to the cups' cells (counted by vision
/// from the upper-left cup) by least squares, p = ul + i·u + j·v.
pub fn calibration_of(set: &CentreSet) -> Calibration {
    let ul = upper_left(set);
    let angle = (set.flags & centre_flags::ANGLE_MEASURED != 0 && set.angle_rad.is_finite())
        .then_some(f64::from(set.angle_rad));
    let mut centres = Vec::with_capacity(set.cups().len());
    // Normal equations of [1 i j]·[o u v]ᵀ = p per image axis.
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = [nalgebra::Vector3::<f64>::zeros(); 2];
    let mut n = 0usize;
    for c in set.cups() {
        if CupState::from_u8(c.state) != Some(CupState::Measured) {
            continue;
        }
        let p = set.sensor_px(c.x_px, c.y_px);
        centres.push(p);
        if c.col == NO_CELL || c.row == NO_CELL {
            continue;
        }
        let a = nalgebra::Vector3::new(1.0, f64::from(c.col), f64::from(c.row));
        ata += a * a.transpose();
        atb[0] += a * p[0];
        atb[1] += a * p[1];
        n += 1;
    }
    let grid = ul.filter(|_| n >= 3).zip(ata.try_inverse()).and_then(|(ul, inv)| {
        let x = inv * atb[0];
        let y = inv * atb[1];
        let (u, v) = ([x[1], y[1]], [x[2], y[2]]);
        // Both directions measured: two columns and two rows among the cups.
        (u[0].hypot(u[1]) > 1.0 && v[0].hypot(v[1]) > 1.0).then(|| GridFit {
            origin: ul,
            u,
            v,
            angle_rad: angle.unwrap_or_else(|| u[1].atan2(u[0])),
            angle_sigma_rad: 0.0,
            rms_px: 0.0,
            used: n,
        })
    });
    Calibration {
        angle_rad: angle,
        grid,
        centres,
        upper_left: ul,
        ..Calibration::default()
    }
}

/// Frames in a row calibration must refuse before homing gives up.
const REFUSALS: u32 = 3;

/// Moves homing may abandon before it fails. A move is abandoned when the stage leaves its
/// path: the drive's watchdog braked it under a stalled loop (a loaded machine holds a
/// process off for more than the watchdog's 5 ms), or a frame came too far from the
/// prediction to count its cups. Each is asked for again from where the stage comes to
/// rest, so the homing library gets as many more moves.
pub const MAX_ABORTS: u32 = 20;

/// A homing move: a quintic from rest to rest (stage µm).
#[derive(Debug, Clone, Copy)]
struct Move {
    from: [f64; 2],
    to: [f64; 2],
    t0_ns: u64,
    dur_s: f64,
}

impl Move {
    fn end_ns(&self) -> u64 {
        self.t0_ns + (self.dur_s * 1e9) as u64
    }

    fn reference(&self, t_ns: u64) -> Reference {
        let t = (t_ns.saturating_sub(self.t0_ns) as f64 * 1e-9).min(self.dur_s);
        let s = t / self.dur_s;
        // 10s³ − 15s⁴ + 6s⁵ and its derivatives.
        let (q, dq, ddq) = (
            s * s * s * (10.0 - 15.0 * s + 6.0 * s * s),
            30.0 * s * s * (1.0 - s) * (1.0 - s) / self.dur_s,
            60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (self.dur_s * self.dur_s),
        );
        let mut r = Reference::default();
        for i in 0..2 {
            let d = self.to[i] - self.from[i];
            r.pos_um[i] = self.from[i] + d * q;
            r.vel_um_s[i] = d * dq;
            r.acc_um_s2[i] = d * ddq;
        }
        r
    }
}

/// What a full frame did to homing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HomeEvent {
    /// Nothing to act on (a move started, moving, settling, or waiting for the ROI's
    /// frames).
    None,
    /// Homed: switch the camera to this ROI.
    Done(HomingResult),
    Failed(HomeFailure),
}

/// Why homing failed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HomeFailure {
    Homing(HomingError),
    /// Calibration refuses the frame (`shm_schema::calib_refusal`).
    Calibration(u32),
    /// More than [`MAX_ABORTS`] moves left their path.
    Aborted(u32),
    Timeout,
}

impl std::fmt::Display for HomeFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            HomeFailure::Homing(e) => write!(f, "homing: {e}"),
            HomeFailure::Calibration(c) => write!(f, "calibration: {}", shm_schema::calib_refusal::name(*c)),
            HomeFailure::Aborted(n) => write!(f, "homing: {n} moves left their path"),
            HomeFailure::Timeout => write!(f, "homing did not finish in time"),
        }
    }
}

/// Homing's progress, driven by the controller.
#[derive(Debug, Clone)]
pub struct HomeRun {
    pub cfg: HomeConfig,
    homing: Homing,
    mv: Option<Move>,
    /// Where the reference rests (stage µm, from the cup counted as (0, 0)).
    target_um: [f64; 2],
    last_move: u32,
    settled_move: u32,
    settle_count: u32,
    /// The posterior at the last full frame.
    last_post: Option<[f64; 2]>,
    aborted: u32,
    /// Full frames in a row that calibration refused.
    refusals: u32,
    pub result: Option<HomingResult>,
    pub t_start_ns: u64,
    /// The origin's moves so far, µm: from the first frame's upper-left cup to the corner.
    pub origin_shift_um: [f64; 2],
}

impl HomeRun {
    pub fn new(cfg: HomeConfig) -> Self {
        Self {
            cfg,
            homing: Homing::new(HomingConfig {
                tolerance_px: cfg.tolerance_px,
                max_moves: HomingConfig::default().max_moves + MAX_ABORTS as usize,
                ..HomingConfig::default()
            }),
            mv: None,
            target_um: [0.0; 2],
            last_move: 0,
            settled_move: 0,
            settle_count: 0,
            last_post: None,
            aborted: 0,
            refusals: 0,
            result: None,
            t_start_ns: 0,
            origin_shift_um: [0.0; 2],
        }
    }

    /// The reference at `t_ns`: the move under way, or rest at its end.
    pub fn reference(&self, t_ns: u64) -> Reference {
        match &self.mv {
            Some(m) => m.reference(t_ns),
            None => Reference {
                pos_um: self.target_um,
                ..Reference::default()
            },
        }
    }

    /// At rest between moves (a move's reference has ended, or homing is done): the drive
    /// is given no force, friction stops the stage within a micrometre and static friction
    /// holds it, and the estimate is pinned to each frame's measurement at rest. Servoing
    /// a stuck stage on frames 10–20 ms apart would wind the disturbance estimate up
    /// against static friction, and the velocity estimate into a growing oscillation,
    /// until the stage slips.
    pub fn parked(&self, t_ns: u64) -> bool {
        self.result.is_some() || self.mv.is_none_or(|m| t_ns >= m.end_ns())
    }

    /// The stage left the move under way at `t_ns` (the drive braked under a stalled
    /// loop, a knock, a frame too far from the prediction): the move ends where the stage
    /// is (`at_um`, as far as it is known), the stage is parked, and once it rests homing
    /// measures again and asks for the rest. Nothing depends on the cups having been
    /// counted right meanwhile: each settled frame's upper-left cup is counted from again,
    /// and the corner cup becomes (0, 0) when homing ends. Fails after [`MAX_ABORTS`].
    pub fn abort_move(&mut self, at_um: [f64; 2], t_ns: u64) -> Result<(), HomeFailure> {
        if self.parked(t_ns) {
            return Ok(());
        }
        self.mv = None;
        self.target_um = at_um;
        self.settle_count = 0;
        self.aborted += 1;
        if self.aborted > MAX_ABORTS {
            return Err(HomeFailure::Aborted(self.aborted));
        }
        Ok(())
    }

    /// Moves abandoned so far.
    pub fn aborted(&self) -> u32 {
        self.aborted
    }

    /// The first full frame: the estimate starts at rest with its upper-left cup as cup
    /// (0, 0); returns that position (`None`: no upper-left cup).
    pub fn origin_of(&mut self, g: &Geometry, set: &CentreSet) -> Option<[f64; 2]> {
        let ul = upper_left(set)?;
        let d = g.offset_um(ul);
        self.target_um = [-d[0], -d[1]];
        Some(self.target_um)
    }

    fn shift(&mut self, d: [f64; 2]) {
        self.target_um = [self.target_um[0] + d[0], self.target_um[1] + d[1]];
        self.origin_shift_um = [self.origin_shift_um[0] + d[0], self.origin_shift_um[1] + d[1]];
        if let Some(m) = &mut self.mv {
            m.from = [m.from[0] + d[0], m.from[1] + d[1]];
            m.to = [m.to[0] + d[0], m.to[1] + d[1]];
        }
    }

    /// A measured full frame (`post`: the posterior at its exposure, `t_ns`): settles the
    /// move, then, at rest, re-origins on a new upper-left cup and steps homing. Returns
    /// what happened and the shift of the origin (µm, zero if none), by which the caller
    /// moves its estimate.
    pub fn on_frame(&mut self, g: &Geometry, set: &CentreSet, post: [f64; 2], t_ns: u64) -> (HomeEvent, [f64; 2]) {
        let none = (HomeEvent::None, [0.0; 2]);
        // Also after Done: the ROI's frames must come.
        if t_ns.saturating_sub(self.t_start_ns) as f64 > self.cfg.timeout_s * 1e9 {
            return (HomeEvent::Failed(HomeFailure::Timeout), [0.0; 2]);
        }
        if self.result.is_some() {
            return none;
        }
        // Settled: past the move's end and at rest for a few frames.
        let step = self
            .last_post
            .map_or(f64::INFINITY, |l| (post[0] - l[0]).hypot(post[1] - l[1]));
        self.last_post = Some(post);
        if self.settled_move < self.last_move {
            let end = self.mv.map_or(0, |m| m.end_ns());
            self.settle_count = if t_ns >= end && step <= self.cfg.rest_um {
                self.settle_count + 1
            } else {
                0
            };
            if self.settle_count < self.cfg.settle_frames {
                return none;
            }
            self.settled_move = self.last_move;
            self.settle_count = 0;
        }
        // Calibration's verdict on frames at rest (a moving frame may miss the grid),
        // confirmed over a few in a row.
        self.refusals = if set.calib != shm_schema::calib_refusal::NONE {
            self.refusals + 1
        } else {
            0
        };
        if self.refusals >= REFUSALS {
            return (HomeEvent::Failed(HomeFailure::Calibration(set.calib)), [0.0; 2]);
        }
        if self.refusals > 0 {
            return none;
        }
        // A new upper-left cup (up or left of the one counted from): it becomes (0, 0).
        let mut shift = [0.0; 2];
        if let Some(ul) = upper_left(set) {
            let d = g.offset_um(ul);
            let (cell, _) = g.nearest_cup(g.substrate_of([post[0] + d[0], post[1] + d[1]]));
            if cell != (0, 0) {
                let c = g.stage_of(g.cup_um(cell.0, cell.1));
                shift = [-c[0], -c[1]];
                self.shift(shift);
            }
        }
        let post = [post[0] + shift[0], post[1] + shift[1]];
        self.last_post = Some(post);
        let cal = calibration_of(set);
        let event = match self.homing.step(&cal, self.settled_move) {
            HomingStep::Wait => HomeEvent::None,
            HomingStep::Move { id, delta_view_um } => {
                let dp = g.stage_of(delta_view_um);
                let to = [post[0] + dp[0], post[1] + dp[1]];
                let dist = dp[0].hypot(dp[1]);
                // A quintic's peak acceleration is 5.77·D/T².
                let dur_s = (5.774 * dist * 1e-6 / self.cfg.accel_m_s2).sqrt().max(0.05);
                self.mv = Some(Move {
                    from: post,
                    to,
                    t0_ns: t_ns,
                    dur_s,
                });
                self.target_um = to;
                self.last_move = id;
                self.settle_count = 0;
                HomeEvent::None
            }
            HomingStep::Done(r) => self.done(r),
            // The nine cups fit the ROI, only not with the margin the library asks of a
            // frame taken at rest (and the stage cannot be trimmed by a fraction of a
            // pixel against static friction): servoing measures whatever cups it sees, so
            // the ROI is placed around the cup where it is.
            HomingStep::Failed(e @ (HomingError::TrimNotConverging { .. } | HomingError::RoiDoesNotFit { .. })) => {
                match self.roi_here(&cal) {
                    Some(r) => self.done(r),
                    None => HomeEvent::Failed(HomeFailure::Homing(e)),
                }
            }
            HomingStep::Failed(e) => HomeEvent::Failed(HomeFailure::Homing(e)),
        };
        (event, shift)
    }

    fn done(&mut self, r: HomingResult) -> HomeEvent {
        self.result = Some(r);
        HomeEvent::Done(r)
    }

    /// The ROI around the upper-left cup where it is, if its nine cups are inside it.
    fn roi_here(&self, cal: &Calibration) -> Option<HomingResult> {
        let (ul, grid) = (cal.upper_left?, cal.grid?);
        let cfg = &self.homing.config;
        let angle = cal.angle_rad.unwrap_or(grid.angle_rad);
        let plan = plan_roi(cfg, ul, grid.u, grid.v, angle).ok()?;
        let centre = [(cfg.sensor[0] as f64 - 1.0) / 2.0, (cfg.sensor[1] as f64 - 1.0) / 2.0];
        (plan.margin_px >= 0.0).then_some(HomingResult {
            upper_left_px: ul,
            error_px: (ul[0] - centre[0]).hypot(ul[1] - centre[1]),
            angle_rad: angle,
            roi_offset: plan.offset,
            roi_cups: plan.cups,
            roi_margin_px: plan.margin_px,
            moves: self.last_move as usize,
        })
    }
}

/// The frame's upper-left cup on the sensor, px.
fn upper_left(set: &CentreSet) -> Option<[f64; 2]> {
    let ul = set.sensor_px(set.upper_left_px[0], set.upper_left_px[1]);
    (set.count > 0 && ul.iter().all(|v| v.is_finite())).then_some(ul)
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::CupCentre;

    /// A full frame of the nominal grid at angle `a` with its upper-left cup at `ul`.
    fn vga_set(ul: [f64; 2], a: f64) -> CentreSet {
        let (s, c) = a.sin_cos();
        let u = [44.0 * c, 44.0 * s];
        let v = [-15.0 * s, 15.0 * c];
        let mut set = CentreSet {
            mode: 1,
            angle_rad: a as f32,
            flags: centre_flags::ANGLE_MEASURED,
            upper_left_px: [ul[0] as f32, ul[1] as f32],
            ..CentreSet::default()
        };
        for j in 0..4u8 {
            for i in 0..4u8 {
                set.push(CupCentre {
                    x_px: (ul[0] + f64::from(i) * u[0] + f64::from(j) * v[0]) as f32,
                    y_px: (ul[1] + f64::from(i) * u[1] + f64::from(j) * v[1]) as f32,
                    state: CupState::Measured as u8,
                    col: i,
                    row: j,
                    ..CupCentre::default()
                });
            }
        }
        set
    }

    #[test]
    fn a_full_frames_set_gives_the_grid_the_homing_library_needs() {
        let a = 0.5f64.to_radians();
        let cal = calibration_of(&vga_set([100.25, 80.5], a));
        let g = cal.grid.expect("grid");
        assert!(
            (g.u[0] - 44.0 * a.cos()).abs() < 1e-3 && (g.u[1] - 44.0 * a.sin()).abs() < 1e-3,
            "{g:?}"
        );
        assert!(
            (g.v[0] + 15.0 * a.sin()).abs() < 1e-3 && (g.v[1] - 15.0 * a.cos()).abs() < 1e-3,
            "{g:?}"
        );
        assert_eq!(cal.upper_left, Some([100.25, 80.5]));
        assert_eq!(cal.centres.len(), 16);
        // No cups: no upper-left cup, no grid (homing then says the substrate is not there).
        let cal = calibration_of(&CentreSet::default());
        assert!(cal.upper_left.is_none() && cal.grid.is_none());
    }

    #[test]
    fn homing_moves_until_the_corner_is_centred_and_counts_from_it() {
        // A camera 3 mm right and 2 mm below the corner cup sees cup (6, 4)-ish as its
        // upper-left; homing follows the upper-left cups to the corner and ends with the
        // estimate's origin at cup (0, 0).
        let g = Geometry::default();
        let mut h = HomeRun::new(HomeConfig::default());
        let truth = |p: [f64; 2]| {
            // The upper-left visible cup of a 659 × 493 frame at stage position p.
            let (w, hh) = (329.0 * 6.0, 246.0 * 6.0);
            let c0 = ((p[0] - w) / 264.0).ceil().max(0.0);
            let r0 = ((p[1] - hh) / 90.0).ceil().max(0.0);
            let ul = [(c0 * 264.0 - p[0]) / 6.0 + 329.0, (r0 * 90.0 - p[1]) / 6.0 + 246.0];
            vga_set(ul, 0.0)
        };
        let mut p_true = [3_000.0, 2_000.0];
        let mut est = h.origin_of(&g, &truth(p_true)).expect("a cup");
        let mut t = 0u64;
        let mut done = None;
        for _ in 0..400 {
            t += 20_000_000;
            // A stage that follows the reference exactly.
            let r = h.reference(t);
            let moved = [r.pos_um[0] - est[0], r.pos_um[1] - est[1]];
            p_true = [p_true[0] + moved[0], p_true[1] + moved[1]];
            est = r.pos_um;
            let (event, shift) = h.on_frame(&g, &truth(p_true), est, t);
            est = [est[0] + shift[0], est[1] + shift[1]];
            match event {
                HomeEvent::Done(res) => {
                    done = Some(res);
                    break;
                }
                HomeEvent::Failed(f) => panic!("{f}"),
                HomeEvent::None => {}
            }
        }
        let res = done.expect("homed");
        assert!(res.moves >= 2, "{res:?}");
        // The estimate is absolute: it equals the true position (the corner cup at 0).
        assert!(
            (est[0] - p_true[0]).abs() < 1e-6 && (est[1] - p_true[1]).abs() < 1e-6,
            "{est:?} {p_true:?}"
        );
        assert!(p_true[0].abs() < 6.0 && p_true[1].abs() < 6.0, "{p_true:?}");
    }
}
