//! The loop closed on vision: each centre set corrects the estimate, and a force command
//! follows for the time it will act; modes and safety (DESIGN.md §7).
//!
//! Per frame: the encoder reads the stage position at the frame's mid-exposure (the cups
//! counted with the prediction), the filter corrects its posterior there, the estimate is
//! predicted through the forces applied since to the moment the new command takes effect
//! (`command_delay_us` after now), and the command is
//!
//!   u = m̂·(a_ref + ω²·(p_ref − p̂) + 2ζω·(v_ref − v̂)) − d̂,
//!
//! state feedback with the model's mass as feedforward and the estimated disturbance
//! cancelled (integral action), clipped to the force limit. A frame without a reading is
//! blind: the command still follows, from the prediction (an axis crawling or at rest is
//! parked: no force, friction holds it), and printing is inhibited. Blind longer than
//! `blind_limit_ms`, or blind for two frames on an approach, a move or at the start of a
//! turn (where the prediction drifts fast): the stage decelerates to a stop and holds
//! (RECOVER) until the centres lock again, then the job resumes from the interrupted pass.
//! Lock lost, or the estimate beyond the reference's limit: the stage decelerates to a stop
//! and the job ends.

use crate::count::{self, CupMap, Verdict};
use crate::drift::{Drift, DriftConfig};
use crate::encoder::{self, EncoderConfig, NoReading, Reading};
use crate::geometry::Geometry;
use crate::home::{HomeConfig, HomeEvent, HomeFailure, HomeRun};
use crate::job::JobConfig;
use crate::kalman::{Estimator, FilterConfig, State};
use crate::trajectory::{PlanError, Purpose, Reference, Trajectory};
use serde::{Deserialize, Serialize};
use shm_schema::{control_mode, purpose, CameraCommand, CentreSet, ControlState, FrameMode, MotorCommand};
use std::collections::BTreeSet;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// The model's moving mass per axis, kg (the drive's data sheet: the true stage may
    /// differ; `sim.mass_scale` makes it).
    pub model_mass_kg: [f64; 2],
    /// Force limit per axis, N.
    pub force_limit_n: [f64; 2],
    /// Closed-loop bandwidth of the position feedback, Hz.
    pub bandwidth_hz: f64,
    /// Damping ratio of the feedback.
    pub damping: f64,
    /// From computing a command to the drive applying it, µs (publish, the drive's next
    /// servo substep).
    pub command_delay_us: f64,
    /// Blind longer than this: decelerate to a stop, ms (then recover). The prediction
    /// drifts quadratically: an unknown 0.05 N on the 3.5 kg axis moves it 18 µm in 50 ms,
    /// and the rows are told apart within 45 µm; the limit is for a camera or vision that
    /// has gone.
    pub blind_limit_ms: f64,
    /// Deceleration of a stop, m/s².
    pub stop_decel_m_s2: f64,
    /// The estimate more than this beyond the reference: fault and stop, µm.
    pub max_tracking_um: f64,
    /// Time at the start position before the trajectory starts (the filter settles), ms.
    pub start_hold_ms: f64,
    /// The stage position the job starts from (µm; homing's result: 0 = upper-left cup
    /// centred).
    pub start_um: [f64; 2],
    /// The nozzle's position relative to the image centre, µm (stage axes).
    pub nozzle_from_view_um: [f64; 2],
    /// The model's friction per axis (the guides' data): Coulomb, N, and viscous, N·s/m.
    /// Fed forward along the reference and known to the filter, whose disturbance then
    /// holds only what the model misses.
    pub model_coulomb_n: [f64; 2],
    pub model_viscous_n_s_per_m: [f64; 2],
    /// The Coulomb term's sign is smoothed over this speed, µm/s.
    pub friction_smoothing_um_s: f64,
    /// Steer across the row through the cups' measured positions (the substrate's
    /// deformation), not the nominal row.
    pub follow_cups: bool,
    /// Point to point: a dwell's clock starts once the estimate has stayed within
    /// `settle_um` of the cup for `settle_frames` measured frames (at most `settle_max_ms`
    /// later: then the dwell runs and print-proc finds it outside tolerance).
    pub settle_um: f64,
    pub settle_frames: u32,
    pub settle_max_ms: f64,
    /// Frames over which the substrate's measured rotation is averaged.
    pub angle_frames: f64,
    /// After a stop for lost centres: measured frames in a row, at rest, before the job
    /// resumes from the pass it was on; at most `max_recoveries` times a job, and no longer
    /// than `recover_timeout_s` without them (then the job ends on the fault).
    pub recover_frames: u32,
    pub max_recoveries: u32,
    pub recover_timeout_s: f64,
    /// The drive's watchdog (its data): with no command for this long it brakes at
    /// `drive_brake_m_s2` (on top of friction) until the next command, ms. Control folds
    /// that into its estimate when its own commands stopped (a stall of this process, or
    /// its predecessor's death).
    pub drive_watchdog_ms: f64,
    pub drive_brake_m_s2: f64,
    pub filter: FilterConfig,
    pub encoder: EncoderConfig,
    /// How far the prediction can drift without readings: whether a count can be trusted
    /// after a stretch without them.
    pub drift: DriftConfig,
    /// Calibration and homing before the job.
    pub home: HomeConfig,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            model_mass_kg: [2.0, 3.5],
            force_limit_n: [50.0, 50.0],
            bandwidth_hz: 100.0,
            damping: 0.8,
            command_delay_us: 50.0,
            blind_limit_ms: 50.0,
            stop_decel_m_s2: 5.0,
            max_tracking_um: 60.0,
            start_hold_ms: 30.0,
            start_um: [0.0; 2],
            nozzle_from_view_um: [0.0; 2],
            model_coulomb_n: [1.5, 2.0],
            model_viscous_n_s_per_m: [10.0, 15.0],
            friction_smoothing_um_s: 500.0,
            follow_cups: true,
            settle_um: 1.0,
            settle_frames: 3,
            settle_max_ms: 100.0,
            angle_frames: 200.0,
            recover_frames: 10,
            max_recoveries: 100,
            recover_timeout_s: 10.0,
            drive_watchdog_ms: 5.0,
            drive_brake_m_s2: 5.0,
            filter: FilterConfig::default(),
            encoder: EncoderConfig::default(),
            drift: DriftConfig::default(),
            home: HomeConfig::default(),
        }
    }
}

impl ControlConfig {
    pub fn validate(&self) -> Result<(), String> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(self.model_mass_kg.iter().all(|&m| pos(m)) && self.force_limit_n.iter().all(|&f| pos(f))) {
            return Err("control.model_mass_kg / force_limit_n: must be > 0".into());
        }
        if !(pos(self.bandwidth_hz) && self.bandwidth_hz <= 300.0) {
            return Err(format!("control.bandwidth_hz: {} outside (0, 300]", self.bandwidth_hz));
        }
        if !(pos(self.damping) && pos(self.blind_limit_ms) && pos(self.stop_decel_m_s2) && pos(self.max_tracking_um)) {
            return Err("control.damping / blind_limit_ms / stop_decel_m_s2 / max_tracking_um: must be > 0".into());
        }
        if !(pos(self.recover_timeout_s) && self.recover_frames > 0) {
            return Err("control.recover_timeout_s / recover_frames: must be > 0".into());
        }
        self.drift.validate()?;
        if !(pos(self.drive_watchdog_ms) && pos(self.drive_brake_m_s2)) {
            return Err("control.drive_watchdog_ms / drive_brake_m_s2: must be > 0".into());
        }
        if !(self.command_delay_us.is_finite() && (0.0..1000.0).contains(&self.command_delay_us)) {
            return Err("control.command_delay_us: outside [0, 1000)".into());
        }
        if !(pos(self.filter.measurement_um) && pos(self.filter.force_noise_n) && pos(self.filter.disturbance_noise_n))
        {
            return Err("control.filter: noise figures must be > 0".into());
        }
        self.home.validate()
    }
}

/// A re-lock check (after a stop for lost centres or a take-over): the first reading's
/// exposure, the prediction, the reading's distance from it (µm, on the count taken) and
/// what the cups said of the count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelockCheck {
    pub t_ns: u64,
    pub predicted_um: [f64; 2],
    pub read_um: [f64; 2],
    /// How far the prediction could have gone (`drift`), µm.
    pub bound_um: [f64; 2],
    pub verdict: Verdict,
}

/// The counts a re-lock check allows are those within this many times the drift's bound
/// (measured over sweeps of outages on the lockstep machine, the prediction's true error
/// came to at most 0.96 of the bound, 1.07 on a stage 15 % heavier than its model) ...
const COUNT_MARGIN: f64 = 1.5;
/// ... and this much beyond (the measurement, the grid's rotation between stage and
/// substrate axes), µm.
const COUNT_SLACK_UM: f64 = 5.0;

/// Blind, the stage stops once the prediction can have gone this fraction of a pitch.
const STOP_DRIFT: f64 = 0.15;

/// Why the job ended early.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stop {
    Blind,
    LockLost,
    Tracking,
    /// Calibration refused, or homing failed.
    Home(HomeFailure),
    /// The job could not be planned from where homing ended.
    Plan,
    /// After a stretch without readings, the first was this far from the prediction, which
    /// can have gone this far (µm): more than one count fits, and the cups cannot tell.
    Relock([f64; 2], [f64; 2]),
}

impl Stop {
    pub fn reason(self) -> String {
        match self {
            Stop::Blind => "blind too long".into(),
            Stop::LockLost => "lock lost".into(),
            Stop::Tracking => "tracking error beyond the limit".into(),
            Stop::Home(f) => f.to_string(),
            Stop::Plan => "the job does not fit the substrate from where homing ended".into(),
            Stop::Relock(e, b) => format!(
                "re-lock uncertain: the first frame read ({:.0}, {:.0}) µm from a prediction that can have gone ({:.0}, {:.0}), and the cups cannot tell the count",
                e[0], e[1], b[0], b[1]
            ),
        }
    }
}

/// How homing went, for the report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Homed {
    /// From the first full frame to servoing on the ROI, s.
    pub time_s: f64,
    pub moves: usize,
    /// Moves abandoned on the way (the stage left their path) and asked for again.
    pub aborted: u32,
    /// The ROI's origin on the sensor, px, and the nine cups' smallest margin in it, px.
    pub roi_offset: [usize; 2],
    pub roi_margin_px: f64,
    /// How far the first full frame's estimate was from the absolute position, µm (the
    /// cups counted from the first upper-left cup to the substrate's corner).
    pub origin_shift_um: [f64; 2],
}

/// A controlled stop from a state: constant deceleration along the velocity.
#[derive(Debug, Clone, Copy)]
struct StopRamp {
    t0_ns: u64,
    p0: [f64; 2],
    v0: [f64; 2],
    dur_s: f64,
}

impl StopRamp {
    fn reference(&self, t_ns: u64) -> Reference {
        let t = (t_ns.saturating_sub(self.t0_ns) as f64 * 1e-9).min(self.dur_s);
        let f = if self.dur_s > 0.0 { t / self.dur_s } else { 1.0 };
        let mut r = Reference::default();
        for i in 0..2 {
            r.pos_um[i] = self.p0[i] + self.v0[i] * (t - 0.5 * t * f);
            r.vel_um_s[i] = self.v0[i] * (1.0 - f);
            r.acc_um_s2[i] = if f < 1.0 {
                -self.v0[i] / self.dur_s.max(1e-9)
            } else {
                0.0
            };
        }
        r
    }
}

/// The pure controller: time and inputs are arguments.
#[derive(Debug)]
pub struct Controller {
    cfg: ControlConfig,
    geometry: Geometry,
    traj: Trajectory,
    est: Estimator,
    period_ns: u64,
    mode: u8,
    /// Trajectory time zero.
    t_traj_ns: u64,
    last_measured_ns: u64,
    blind_frames: u32,
    refused_frames: u32,
    locked: bool,
    stop_ramp: Option<StopRamp>,
    stopped_for: Option<Stop>,
    seq: u64,
    command_seq: u64,
    frame_seq: u64,
    last_force: [f64; 2],
    /// How far the prediction can have gone since the last reading.
    drift: Drift,
    /// Axes parked while blind (no force, the estimate pinned).
    blind_parked: [bool; 2],
    /// The reference was crawling or at rest on each axis at the last step.
    ref_crawling: [bool; 2],
    last_reading: Option<Reading>,
    scratch: Vec<encoder::CupReading>,
    /// Measured grid angles seen so far (for the start), and whether the angle is known.
    angle_samples: u32,
    /// Each cup's measured place against the estimate (p̂ − the position its view says),
    /// over the frames that measured it, stage axes: where the path follows the cups, and
    /// what the count is checked on after a stretch without readings.
    cup_map: CupMap,
    /// Point to point: the dwell segment settled on, the measured frames in a row within
    /// `settle_um`, the time held so far, and the last step's time.
    settled_segment: Option<usize>,
    settle_count: u32,
    held_ns: u64,
    last_step_ns: u64,
    job: JobConfig,
    /// Homing under way (or done, waiting for the ROI's frames).
    home: Option<HomeRun>,
    homed: Option<Homed>,
    /// A camera command to send with this step's output.
    camera: Option<CameraCommand>,
    /// Full frames without cups before the first with cups.
    empty_frames: u32,
    /// The segment of the last measured step (where a blind stretch began).
    last_good_segment: usize,
    /// Stopped for lost centres: what is left of the job, to resume once re-locked.
    recover: Option<Recover>,
    recoveries: u32,
    drive_trips: u32,
    /// Taken over from a control-proc that died: the first live set starts the stop and
    /// the recovery (until then sets are only measured).
    taking_over: bool,
    /// Taking over: when the predecessor's watchdog trips (the drive brakes from there).
    brake_at_ns: Option<u64>,
    /// Each re-lock check so far.
    relock_checks: Vec<RelockCheck>,
    /// Rows print-proc reported with cups the stage passed before it could plan them, and
    /// those passed over again at the end of the job (each once).
    requeued: BTreeSet<i32>,
    repassed: BTreeSet<i32>,
}

/// A recovery under way: the rest of the job, since when, measured frames in a row.
#[derive(Debug, Clone)]
struct Recover {
    passes: Vec<(i32, Vec<i32>)>,
    since_ns: u64,
    good_frames: u32,
}

/// What one step produces.
#[derive(Debug, Clone, Copy)]
pub struct Output {
    pub command: MotorCommand,
    pub state: ControlState,
    /// Switch the camera (homing's full frames → the ROI it chose).
    pub camera: Option<CameraCommand>,
}

impl Controller {
    pub fn new(cfg: ControlConfig, geometry: Geometry, job: &JobConfig, period_ns: u64) -> Result<Self, PlanError> {
        let g = Geometry {
            nozzle_um: cfg.nozzle_from_view_um,
            ..geometry
        };
        // The start, at the angle known now (0 until frames measure it; the default start
        // is 0, where the angle does not matter).
        let start_substrate = g.substrate_of(cfg.start_um);
        let traj = Trajectory::plan_limited(job, &g, start_substrate, accel_limits(&cfg))?;
        Ok(Self {
            est: Estimator::new(cfg.model_mass_kg, period_ns as f64 * 1e-9, &cfg.filter),
            cfg,
            geometry: g,
            traj,
            period_ns,
            mode: control_mode::IDLE,
            t_traj_ns: 0,
            last_measured_ns: 0,
            blind_frames: 0,
            refused_frames: 0,
            locked: false,
            stop_ramp: None,
            stopped_for: None,
            seq: 0,
            command_seq: 0,
            frame_seq: 0,
            last_force: [0.0; 2],
            drift: Drift::new(cfg.drift, cfg.model_mass_kg, cfg.model_coulomb_n),
            blind_parked: [false; 2],
            ref_crawling: [false; 2],
            last_reading: None,
            scratch: Vec::with_capacity(16),
            angle_samples: 0,
            cup_map: CupMap::default(),
            settled_segment: None,
            settle_count: 0,
            held_ns: 0,
            last_step_ns: 0,
            job: job.clone(),
            home: None,
            homed: None,
            camera: None,
            empty_frames: 0,
            last_good_segment: 0,
            recover: None,
            recoveries: 0,
            drive_trips: 0,
            taking_over: false,
            brake_at_ns: None,
            relock_checks: Vec::new(),
            requeued: BTreeSet::new(),
            repassed: BTreeSet::new(),
        })
    }

    /// A controller taking over the job from a control-proc that died, from its last
    /// published state `last` (homed, the ROI at `roi_offset_px` on the sensor): the
    /// estimate starts at that state; sets measured since (vision's history) are fed to
    /// [`catch_up`](Self::catch_up), then the first live set stops the stage where it is
    /// (the drive's watchdog has braked it), and once re-locked the job resumes from the
    /// pass `last` was on (or leading to). The command numbering goes on from `last`'s.
    pub fn take_over(
        cfg: ControlConfig,
        geometry: Geometry,
        job: &JobConfig,
        period_ns: u64,
        last: &ControlState,
        roi_offset_px: [f64; 2],
    ) -> Result<Self, PlanError> {
        let mut c = Self::new(cfg, geometry, job, period_ns)?;
        c.geometry.roi_offset_px = roi_offset_px;
        if last.angle_rad.is_finite() {
            c.geometry.angle_rad = f64::from(last.angle_rad);
            c.angle_samples = c.cfg.angle_frames.max(1.0) as u32;
        }
        // The predecessor's last command held until the drive's watchdog, then the drive
        // braked to rest. The estimate starts at the last state and follows vision's sets
        // through the hold (the force is not known: the reference's acceleration stands in
        // for it, and the sets, a millisecond apart, correct it), and brakes with the
        // drive once they pass the trip. Predicted over the whole hold instead, a turn's
        // acceleration put the prior a row off.
        let trip_ns = last.t_published_ns.max(last.t_ns) + (c.cfg.drive_watchdog_ms * 1e6) as u64;
        c.est.reset(last.t_ns, last.pos_um, last.vel_um_s);
        let net: [f64; 2] = std::array::from_fn(|i| c.cfg.model_mass_kg[i] * 1e-6 * last.acc_um_s2[i]);
        c.est.apply(last.t_ns, net);
        // The disturbance's recent range is not in the state: a turn's friction reversal
        // stands for it (twice the sliding friction).
        let reversal: [f64; 2] = std::array::from_fn(|i| 2.0 * c.cfg.model_coulomb_n[i]);
        c.drift.restart(last.t_ns, net, reversal);
        c.last_force = net;
        c.brake_at_ns = Some(trip_ns);
        c.last_measured_ns = last.t_ns;
        c.frame_seq = last.frame_seq;
        c.seq = last.seq;
        c.command_seq = last.command_seq;
        c.locked = true;
        c.taking_over = true;
        c.mode = control_mode::RECOVER;
        let passes = job.passes();
        let from = passes.iter().position(|(r, _)| *r == last.target_row);
        let mut rest: Vec<(i32, Vec<i32>)> = match from {
            Some(i) => passes[i..].to_vec(),
            // At the end (or before the job): nothing left to resume.
            None if last.purpose == purpose::END => Vec::new(),
            None => passes,
        };
        if job.mode == crate::job::JobMode::PointToPoint && last.target_col >= 0 {
            if let Some(first) = rest.first_mut() {
                if let Some(i) = first.1.iter().position(|c| *c == last.target_col) {
                    first.1.drain(..i);
                }
            }
        }
        c.recover = Some(Recover {
            passes: rest,
            since_ns: last.t_ns,
            good_frames: 0,
        });
        Ok(c)
    }

    /// Each re-lock check so far (after a stop for lost centres or a take-over).
    pub fn relock_checks(&self) -> &[RelockCheck] {
        &self.relock_checks
    }

    /// How far the prediction can have gone from the stage since the last reading.
    pub fn drift(&self) -> &Drift {
        &self.drift
    }

    /// Still catching up on the sets measured before this controller took over.
    pub fn taking_over(&self) -> bool {
        self.taking_over
    }

    /// A set from before the take-over: corrects the estimate (the cups counted from
    /// frame to frame), commands nothing. False if it gave no reading.
    pub fn catch_up(&mut self, set: &CentreSet) -> bool {
        if set.mode != FrameMode::Roi as u8 || set.t_exposure_ns <= self.est.time_ns() {
            return false;
        }
        // Past the predecessor's watchdog the drive brakes, to rest: the estimate brakes
        // with it up to each set (to a nanosecond before, so that the set then corrects it).
        if let Some(trip_ns) = self.brake_at_ns.filter(|t| set.t_exposure_ns > *t + 1) {
            self.drift_braked(trip_ns, set.t_exposure_ns - 1);
            self.est.brake(trip_ns, set.t_exposure_ns - 1, self.brake_decel());
        }
        self.track_angle(set);
        self.measure(set)
    }

    /// No command reached the drive from `last_command_ns` to `now_ns`, longer than its
    /// watchdog: it braked meanwhile. The estimate brakes with it, and the job stops and
    /// recovers (the stage is off its path).
    pub fn drive_held(&mut self, last_command_ns: u64, now_ns: u64) {
        self.drive_held_measured(last_command_ns, now_ns, &[]);
    }

    /// [`drive_held`](Self::drive_held) with the sets measured while this controller was
    /// held off (`meanwhile`, oldest first): the estimate follows the braked stage through
    /// them, each correcting it as on a take-over, and brakes on from the last to `now_ns`.
    /// Braked on the model over the whole hold instead, a brake from a move at 75 mm/s
    /// left the prior far enough off for the frame after it to count its cups from the
    /// neighbour (every drop of the pass after it one pitch off, `--chaos 4`).
    pub fn drive_held_measured(&mut self, last_command_ns: u64, now_ns: u64, meanwhile: &[CentreSet]) {
        let trip_ns = last_command_ns + (self.cfg.drive_watchdog_ms * 1e6) as u64;
        if now_ns <= trip_ns || !self.est.started() {
            return;
        }
        if self.home.is_none() && !self.taking_over {
            let before = self.brake_at_ns.replace(trip_ns);
            for set in meanwhile.iter().filter(|s| s.t_exposure_ns < now_ns) {
                self.catch_up(set);
            }
            self.brake_at_ns = before;
        }
        self.drift_braked(trip_ns, now_ns);
        self.est.brake(trip_ns, now_ns, self.brake_decel());
        self.drive_trips += 1;
        // Homing: the move under way is abandoned where the braked stage is.
        if self.home.is_some() {
            self.abandon_move(self.est.posterior().pos_um, now_ns, now_ns);
            return;
        }
        if !matches!(self.mode, control_mode::DONE | control_mode::FAULT)
            && matches!(self.stopped_for, None | Some(Stop::Blind | Stop::Tracking))
        {
            // A stop from where the braked stage is (one under way planned from where it
            // was is void).
            self.stop_ramp = None;
            self.begin_stop(now_ns, Some(Stop::Blind));
        }
    }

    /// Homing: the move under way at `t_ns` is abandoned with the stage at `at_um`
    /// (`HomeRun::abort_move`); past `home::MAX_ABORTS` homing stops on the failure.
    fn abandon_move(&mut self, at_um: [f64; 2], t_ns: u64, now_ns: u64) {
        if let Some(Err(f)) = self.home.as_mut().map(|h| h.abort_move(at_um, t_ns)) {
            self.begin_stop(now_ns, Some(Stop::Home(f)));
        }
    }

    /// The drive's braking per axis, µm/s²: its own (`drive_brake_m_s2`) on top of the
    /// model's sliding friction.
    fn brake_decel(&self) -> [f64; 2] {
        std::array::from_fn(|i| {
            self.cfg.drive_brake_m_s2 * 1e6 + self.cfg.model_coulomb_n[i] / self.cfg.model_mass_kg[i] * 1e6
        })
    }

    /// The drift's bound through the drive's braking from `trip_ns` to `t_ns` (before the
    /// estimate brakes: from its speed at the trip).
    fn drift_braked(&mut self, trip_ns: u64, t_ns: u64) {
        self.drift.advance(trip_ns, self.last_force, self.blind_parked);
        let speed = self.est.predict(trip_ns.max(self.est.time_ns())).vel_um_s;
        self.drift.braked(t_ns, self.brake_decel(), speed.map(f64::abs));
    }

    /// Times the drive's watchdog braked the stage under this controller.
    pub fn drive_trips(&self) -> u32 {
        self.drive_trips
    }

    /// Times the job resumed after a stop for lost centres.
    /// Rows print-proc reports with cups the stage passed before it could plan them (it
    /// was down): each is passed over once more at the end of the job, where print-proc
    /// prints the cups still open.
    pub fn requeue(&mut self, rows: &[i32]) {
        let job = self.job.rows;
        self.requeued
            .extend(rows.iter().copied().filter(|r| (job[0]..=job[1]).contains(r)));
    }

    /// The rows requeued so far (a controller taking over is given them).
    pub fn requeued(&self) -> &BTreeSet<i32> {
        &self.requeued
    }

    /// The rows passed over again so far.
    pub fn repassed(&self) -> &BTreeSet<i32> {
        &self.repassed
    }

    /// At the end of the trajectory: the requeued rows not yet passed over again, planned
    /// from where the stage is; false when there are none (the job is done).
    fn repass(&mut self, now_ns: u64) -> bool {
        let rows: BTreeSet<i32> = self.requeued.difference(&self.repassed).copied().collect();
        if rows.is_empty() {
            return false;
        }
        self.repassed.extend(&rows);
        let passes: Vec<(i32, Vec<i32>)> = self
            .job
            .passes()
            .into_iter()
            .filter(|(r, _)| rows.contains(r))
            .collect();
        if passes.is_empty() {
            return false;
        }
        let start = self.geometry.substrate_of(self.est.posterior().pos_um);
        match Trajectory::plan_passes(&self.job, &self.geometry, start, accel_limits(&self.cfg), passes) {
            Ok(t) => {
                self.traj = t;
                self.t_traj_ns = now_ns + (self.cfg.start_hold_ms * 1e6) as u64;
                self.last_good_segment = 0;
                self.settled_segment = None;
                self.settle_count = 0;
                self.held_ns = 0;
                true
            }
            Err(_) => false,
        }
    }

    pub fn recoveries(&self) -> u32 {
        self.recoveries
    }

    /// Calibrates and homes on full frames (`vga_period_ns` apart) before the job, if
    /// `home.enabled`: the camera command to send first (full frames), `None` otherwise.
    pub fn with_homing(&mut self, vga_period_ns: u64) -> Option<CameraCommand> {
        if !self.cfg.home.enabled {
            return None;
        }
        self.home = Some(HomeRun::new(self.cfg.home));
        self.est = Estimator::new(self.cfg.model_mass_kg, vga_period_ns as f64 * 1e-9, &self.cfg.filter);
        Some(CameraCommand {
            seq: 1,
            mode: FrameMode::Vga as u32,
            ..CameraCommand::default()
        })
    }

    /// Homing's outcome once servoing has started on the ROI.
    pub fn homed(&self) -> Option<Homed> {
        self.homed
    }

    /// Whether the loop is still homing.
    pub fn homing(&self) -> bool {
        self.home.is_some()
    }

    pub fn trajectory(&self) -> &Trajectory {
        &self.traj
    }

    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    pub fn mode(&self) -> u8 {
        self.mode
    }

    pub fn stopped_for(&self) -> Option<Stop> {
        self.stopped_for
    }

    pub fn estimator(&self) -> &Estimator {
        &self.est
    }

    /// Locks at the start position (at rest) at `t_ns`; the trajectory starts
    /// `start_hold_ms` later.
    pub fn start(&mut self, t_ns: u64) {
        if let Some(h) = &mut self.home {
            // The estimate starts with the first full frame that shows cups.
            h.t_start_ns = t_ns;
            self.last_measured_ns = t_ns;
            self.locked = false;
            self.mode = control_mode::HOME;
            return;
        }
        self.est.reset(t_ns, self.cfg.start_um, [0.0; 2]);
        self.drift.restart(t_ns, [0.0; 2], [0.0; 2]);
        self.t_traj_ns = t_ns + (self.cfg.start_hold_ms * 1e6) as u64;
        self.last_measured_ns = t_ns;
        self.locked = true;
        self.mode = control_mode::SERVO;
    }

    /// The reference at `t_ns` (stage axes) with the trajectory's segment index and purpose.
    fn reference(&self, t_ns: u64) -> (Reference, usize, Purpose) {
        if let Some(r) = &self.stop_ramp {
            return (r.reference(t_ns), self.traj.segments.len(), Purpose::End);
        }
        if let Some(h) = &self.home {
            return (h.reference(t_ns), 0, Purpose::Approach);
        }
        let t_s = if t_ns >= self.t_traj_ns {
            (t_ns - self.t_traj_ns) as f64 * 1e-9
        } else {
            0.0
        };
        let (seg, rs) = self.traj.substrate_reference(t_s);
        let g = &self.geometry;
        let mut r = Reference {
            pos_um: g.stage_of(rs.pos_um),
            vel_um_s: g.stage_of(rs.vel_um_s),
            acc_um_s2: g.stage_of(rs.acc_um_s2),
        };
        if t_ns < self.t_traj_ns {
            r.vel_um_s = [0.0; 2];
            r.acc_um_s2 = [0.0; 2];
        }
        if self.cfg.follow_cups {
            let offset = self.cup_offset(seg.purpose, rs.pos_um);
            r.pos_um[0] += offset[0];
            r.pos_um[1] += offset[1];
        }
        let purpose = seg.purpose;
        (r, self.traj.segment_index_at(t_s), purpose)
    }

    /// The substrate's rotation from the frames' measured grid angles: the mean of the
    /// first ones (while the stage holds at the start), then a slow running mean
    /// (time constant `angle_frames` frames), so the encoder and the trajectory follow the
    /// product's orientation without its frame-to-frame noise.
    fn track_angle(&mut self, set: &CentreSet) {
        if set.flags & shm_schema::centre_flags::ANGLE_MEASURED == 0 || !set.angle_rad.is_finite() {
            return;
        }
        let a = f64::from(set.angle_rad);
        self.angle_samples += 1;
        let n = f64::from(self.angle_samples).min(self.cfg.angle_frames.max(1.0));
        self.geometry.angle_rad += (a - self.geometry.angle_rad) / n;
    }

    fn offset_of(&self, cell: (i32, i32)) -> Option<[f64; 2]> {
        self.cup_map.mean(cell)
    }

    /// The reference's offset from the nominal path: on a pass, across the row through the
    /// measured cups on either side (linear along the row); at and towards a cup (point to
    /// point), that cup's measured place.
    fn cup_offset(&self, purpose: Purpose, s_ref: [f64; 2]) -> [f64; 2] {
        let g = &self.geometry;
        match purpose {
            Purpose::Pass { row } => {
                // The substrate point under the nozzle.
                let n = g.to_substrate_axes(g.nozzle_um);
                let x = (s_ref[0] + n[0]) / g.pitch_um[0];
                let c0 = x.floor();
                let w = x - c0;
                let a = self.offset_of((row, c0 as i32));
                let b = self.offset_of((row, c0 as i32 + 1));
                let e = match (a, b) {
                    (Some(a), Some(b)) => [a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1])],
                    (Some(a), None) => a,
                    (None, Some(b)) => b,
                    (None, None) => return [0.0; 2],
                };
                // Only the part across the row: along it the fire's timing takes the cup's
                // place.
                let across = g.to_substrate_axes(e)[1];
                g.stage_of([0.0, across])
            }
            Purpose::Move { row, col } | Purpose::Dwell { row, col } => self.offset_of((row, col)).unwrap_or([0.0; 2]),
            _ => [0.0; 2],
        }
    }

    /// A centre set arrived at `now_ns`.
    pub fn on_centres(&mut self, set: &CentreSet, now_ns: u64) -> Output {
        if self.home.is_some() {
            return self.on_home_centres(set, now_ns);
        }
        if self.taking_over {
            // Live: from here the loop commands again. The stage is stopped where it is
            // (its estimate caught up on the sets since the last state).
            self.taking_over = false;
            let _ = self.catch_up(set);
            // Commanded again from here: the drive's brake lets go.
            self.brake_at_ns = None;
            // (A count the catch-up could not settle has stopped the job already.)
            if !matches!(self.stopped_for, Some(Stop::Relock(..))) {
                self.stop_ramp = None;
                self.begin_stop(now_ns, Some(Stop::Blind));
            }
            self.blind_frames = 0;
            return self.step(now_ns);
        }
        self.track_angle(set);
        let mut measured = false;
        if self.est.started() && set.t_exposure_ns > self.est.time_ns() && set.mode == FrameMode::Roi as u8 {
            measured = self.measure(set);
            if measured {
                let post = self.est.posterior().pos_um;
                for &(cell, p, _) in &self.scratch {
                    let e = [post[0] - p[0], post[1] - p[1]];
                    if e[0].abs() <= self.cfg.encoder.outlier_um && e[1].abs() <= self.cfg.encoder.outlier_um {
                        self.cup_map.add(cell, e);
                    }
                }
            }
        }
        if !measured {
            self.blind_frames += 1;
        }
        if let Some(r) = self.recover.as_mut() {
            if self.mode == control_mode::RECOVER {
                r.good_frames = if measured { r.good_frames + 1 } else { 0 };
                if r.good_frames >= self.cfg.recover_frames {
                    self.resume(now_ns);
                }
            }
        }
        self.step(now_ns)
    }

    /// Re-locked at rest after a stop for lost centres: the rest of the job is planned
    /// from where the stage is, and servoing resumes.
    fn resume(&mut self, now_ns: u64) {
        let Some(r) = self.recover.take() else {
            return;
        };
        self.recoveries += 1;
        self.last_good_segment = 0;
        if r.passes.is_empty() {
            // Stopped on the way to the end: the job is done once the stop is (and a
            // stall meanwhile has nothing left to resume).
            self.last_good_segment = self.traj.segments.len();
            self.stopped_for = None;
            self.mode = control_mode::STOPPING;
            return;
        }
        let post = self.est.posterior();
        let start = self.geometry.substrate_of(post.pos_um);
        match Trajectory::plan_passes(&self.job, &self.geometry, start, accel_limits(&self.cfg), r.passes) {
            Ok(t) => {
                self.traj = t;
                self.t_traj_ns = now_ns + (self.cfg.start_hold_ms * 1e6) as u64;
                self.stop_ramp = None;
                self.stopped_for = None;
                self.settled_segment = None;
                self.settle_count = 0;
                self.held_ns = 0;
                self.blind_frames = 0;
                self.refused_frames = 0;
                self.last_measured_ns = post.t_ns;
                self.mode = control_mode::SERVO;
            }
            Err(_) => self.stopped_for = Some(Stop::Plan),
        }
    }

    /// The encoder's reading of `set` corrects the estimate; false if it gave none.
    fn measure(&mut self, set: &CentreSet) -> bool {
        let predicted = self.est.predict(set.t_exposure_ns);
        self.drift
            .advance(set.t_exposure_ns, self.last_force, self.blind_parked);
        let bound = self.drift.bound_um();
        let g = self.geometry;
        // The count is checked wherever the prediction can have gone a tenth of a pitch
        // since the last reading (a blind stretch, a stop, a take-over); the frame is then
        // read however far it is from the prediction, and the check says which count it
        // is. Within a tenth, the nearest cups are the right ones.
        if matches!(self.stopped_for, Some(Stop::Relock(..))) {
            // The count is lost: nothing more is read on it.
            return false;
        }
        let checking = self.home.is_none() && (bound[0] > 0.1 * g.pitch_um[0] || bound[1] > 0.1 * g.pitch_um[1]);
        // Homing, parked: nothing is commanded on the count, and each settled frame is
        // counted from its own upper-left cup; the frame is read however far it is from
        // the prediction (the nearest cups), so that a stage coming to rest after an
        // abandoned move is followed there.
        let mut encoder = self.cfg.encoder;
        if checking || self.home.as_ref().is_some_and(|h| h.parked(set.t_exposure_ns)) {
            encoder.ambiguity = 0.0;
        }
        match encoder::read(&self.geometry, &encoder, set, predicted.pos_um, &mut self.scratch) {
            Ok(mut reading) => {
                // Off by over half a pitch, the prediction counts the cups from a
                // neighbour, and that reading is as self-consistent as the right one. The
                // counts the prediction allows are those within the drift's bound of it
                // (`count::candidates`); if several, the cups' own scatter tells which
                // (`count::check`); if it cannot, no count is taken and the stage stops:
                // nothing is printed on a count that may be wrong.
                if checking {
                    let outlier = self.cfg.encoder.outlier_um;
                    let cups: Vec<((i32, i32), [f64; 2])> = self
                        .scratch
                        .iter()
                        .map(|&(cell, p, _)| (cell, [reading.pos_um[0] - p[0], reading.pos_um[1] - p[1]]))
                        .filter(|(_, e)| e[0].abs() <= outlier && e[1].abs() <= outlier)
                        .collect();
                    let read = [
                        reading.pos_um[0] - predicted.pos_um[0],
                        reading.pos_um[1] - predicted.pos_um[1],
                    ];
                    let wide = [COUNT_MARGIN * bound[0], COUNT_MARGIN * bound[1]];
                    let shifts = count::candidates(read, wide, g.pitch_um, COUNT_SLACK_UM);
                    let verdict = count::check(&self.cup_map, &cups, &shifts, &count::CheckConfig::default());
                    if let Some((dr, dc)) = verdict.shift().filter(|s| *s != (0, 0)) {
                        // Counted from the neighbour: every cup is the one the shift
                        // names.
                        let d = g.stage_of([f64::from(dc) * g.pitch_um[0], f64::from(dr) * g.pitch_um[1]]);
                        reading.pos_um[0] += d[0];
                        reading.pos_um[1] += d[1];
                        reading.centre_cup = (reading.centre_cup.0 + dr, reading.centre_cup.1 + dc);
                        for c in self.scratch.iter_mut() {
                            c.0 = (c.0 .0 + dr, c.0 .1 + dc);
                            c.1 = [c.1[0] + d[0], c.1[1] + d[1]];
                        }
                    }
                    let e = [
                        reading.pos_um[0] - predicted.pos_um[0],
                        reading.pos_um[1] - predicted.pos_um[1],
                    ];
                    self.relock_checks.push(RelockCheck {
                        t_ns: set.t_exposure_ns,
                        predicted_um: predicted.pos_um,
                        read_um: e,
                        bound_um: bound,
                        verdict,
                    });
                    if verdict.shift().is_none() {
                        self.recover = None;
                        if self.stop_ramp.is_none() {
                            self.begin_stop(set.t_exposure_ns, Some(Stop::Relock(read, bound)));
                        }
                        self.stopped_for = Some(Stop::Relock(read, bound));
                        return false;
                    }
                }
                self.est.correct(set.t_exposure_ns, reading.pos_um);
                let post = self.est.posterior();
                self.drift
                    .measured(set.t_exposure_ns, post.disturbance_n, self.last_force);
                self.last_reading = Some(reading);
                self.last_measured_ns = set.t_exposure_ns;
                self.frame_seq = set.seq;
                self.blind_frames = 0;
                self.refused_frames = 0;
                true
            }
            Err(NoReading::Ambiguous) => {
                self.refused_frames += 1;
                false
            }
            Err(NoReading::NoCups) => false,
        }
    }

    /// A centre set while homing: full frames measure and step homing; once homed, the
    /// first ROI frame starts the job.
    fn on_home_centres(&mut self, set: &CentreSet, now_ns: u64) -> Output {
        let homed = self.home.as_ref().is_some_and(|h| h.result.is_some());
        if homed && set.mode == FrameMode::Roi as u8 && self.stop_ramp.is_none() {
            self.finish_homing(now_ns);
            return self.on_centres(set, now_ns);
        }
        if set.mode != FrameMode::Vga as u8 || self.stop_ramp.is_some() {
            self.blind_frames += 1;
            return self.step(now_ns);
        }
        self.track_angle(set);
        let mut measured = false;
        if !self.est.started() {
            let Some(h) = self.home.as_mut() else {
                return self.step(now_ns);
            };
            // A bad or empty frame before the first with cups is passed over, a few times:
            // then homing says the substrate is not there.
            if set.count == 0 && self.empty_frames < 10 {
                self.empty_frames += 1;
                return self.step(now_ns);
            }
            if let Some(p0) = h.origin_of(&self.geometry, set) {
                self.est.reset(set.t_exposure_ns, p0, [0.0; 2]);
                self.locked = true;
                self.last_measured_ns = set.t_exposure_ns;
                self.frame_seq = set.seq;
                self.blind_frames = 0;
                measured = true;
            }
        } else if set.t_exposure_ns > self.est.time_ns() {
            let refused = self.refused_frames;
            measured = self.measure(set);
            if measured && self.home.as_ref().is_some_and(|h| h.parked(set.t_exposure_ns)) {
                let p = self.est.posterior().pos_um;
                self.est.reset(set.t_exposure_ns, p, [0.0; 2]);
            }
            // A frame too far from the prediction to count its cups, in a move: the move
            // is abandoned (the loop would run on a prediction gone astray).
            if self.refused_frames > refused {
                self.abandon_move(self.est.posterior().pos_um, set.t_exposure_ns, now_ns);
                self.refused_frames = 0;
            }
        }
        if measured || !self.est.started() {
            let post = self.est.posterior().pos_um;
            let g = self.geometry;
            let (ev, shift) = match self.home.as_mut() {
                Some(h) => h.on_frame(&g, set, post, set.t_exposure_ns),
                None => (HomeEvent::None, [0.0; 2]),
            };
            if shift != [0.0; 2] {
                self.est.shift(shift);
            }
            match ev {
                HomeEvent::Done(r) => {
                    self.camera = Some(CameraCommand {
                        seq: 2,
                        mode: FrameMode::Roi as u32,
                        width: self.geometry.roi_px[0] as u32,
                        height: self.geometry.roi_px[1] as u32,
                        offset_x: r.roi_offset[0] as i32,
                        offset_y: r.roi_offset[1] as i32,
                        fps: 0.0,
                    });
                }
                HomeEvent::Failed(f) => self.begin_stop(now_ns, Some(Stop::Home(f))),
                _ => {}
            }
        }
        if !measured {
            self.blind_frames += 1;
        }
        self.step(now_ns)
    }

    /// Homed, and the ROI's frames have come: the filter takes the ROI's rate, the
    /// geometry the ROI homing chose, and the job is planned from where the stage rests.
    fn finish_homing(&mut self, now_ns: u64) {
        let Some(h) = self.home.take() else {
            return;
        };
        let Some(r) = h.result else {
            return;
        };
        // At rest, held by static friction: the ROI's filter starts there with no velocity
        // and no disturbance.
        let post = self.est.posterior();
        self.est = Estimator::new(self.cfg.model_mass_kg, self.period_ns as f64 * 1e-9, &self.cfg.filter);
        self.est.reset(post.t_ns, post.pos_um, [0.0; 2]);
        // At rest since: the bound starts with the ROI's first frame.
        self.drift.restart(post.t_ns.max(now_ns), [0.0; 2], [0.0; 2]);
        self.geometry.roi_offset_px = [r.roi_offset[0] as f64, r.roi_offset[1] as f64];
        // From where the stage rests (static friction holds it a little short of the
        // target), which is where the ROI was placed.
        let start = self.geometry.substrate_of(post.pos_um);
        match Trajectory::plan_limited(&self.job, &self.geometry, start, accel_limits(&self.cfg)) {
            Ok(t) => self.traj = t,
            Err(_) => self.begin_stop(now_ns, Some(Stop::Plan)),
        }
        self.t_traj_ns = now_ns + (self.cfg.start_hold_ms * 1e6) as u64;
        self.blind_frames = 0;
        self.refused_frames = 0;
        if self.stop_ramp.is_none() {
            self.mode = control_mode::SERVO;
        }
        self.homed = Some(Homed {
            time_s: now_ns.saturating_sub(h.t_start_ns) as f64 * 1e-9,
            moves: r.moves,
            aborted: h.aborted(),
            roi_offset: r.roi_offset,
            roi_margin_px: r.roi_margin_px,
            origin_shift_um: h.origin_shift_um,
        });
    }

    /// A frame period passed at `now_ns` without a centre set.
    pub fn on_missed(&mut self, now_ns: u64) -> Output {
        self.blind_frames += 1;
        self.step(now_ns)
    }

    fn begin_stop(&mut self, now_ns: u64, why: Option<Stop>) {
        if self.stop_ramp.is_some() {
            return;
        }
        // A lost count stays the reason (nothing resumes on it).
        let why = match self.stopped_for {
            Some(s @ Stop::Relock(..)) => Some(s),
            _ => why,
        };
        let s = self.est.predict(now_ns);
        let speed = s.vel_um_s[0].hypot(s.vel_um_s[1]);
        self.stop_ramp = Some(StopRamp {
            t0_ns: now_ns,
            p0: s.pos_um,
            v0: s.vel_um_s,
            dur_s: speed / (self.cfg.stop_decel_m_s2 * 1e6),
        });
        self.stopped_for = why;
        self.mode = control_mode::STOPPING;
        // Lost centres while servoing the job: the rest of the job from where the blind
        // stretch began waits for the lock to come back. So does a tracking error (the
        // stage off its path while measured, the count intact: a stall of this VM held
        // the loop off; ending the job there lost its rest).
        if matches!(why, Some(Stop::Blind | Stop::Tracking))
            && self.home.is_none()
            && self.recover.is_none()
            && self.recoveries < self.cfg.max_recoveries
        {
            self.recover = Some(Recover {
                passes: self.traj.remaining_from(self.last_good_segment),
                since_ns: now_ns,
                good_frames: 0,
            });
        }
    }

    /// Blind for more than one frame where the prediction does not hold: the stage is
    /// stopped at once rather than after `blind_limit_ms`.
    ///
    /// - **On an approach or a point-to-point move**: the way back to a pass after a
    ///   recovery runs at up to 150 mm/s and 7.5 m/s²; driven blind, it ended 120–250 µm
    ///   (up to a column) from the prediction.
    /// - **About to enter a turn** (within the time a stop takes): through a turn the axis
    ///   crossing the rows breaks away from static friction at up to 9 m/s², and a turn
    ///   driven blind ended 45 µm (half a row) from the prediction. Stopped on the pass
    ///   instead, the job resumes there once the centres are back.
    ///
    /// On a pass the prediction holds (constant velocity, sliding friction): a gap there
    /// is bridged up to the limit. A turn already under way is driven on: a stop in its
    /// middle is the worse guess (measured 25 µm off after 10 frames, where driving on
    /// was within 3 µm). An approach stops wherever it is: beside the first column, with
    /// no whole cup in view, the stage cannot lock again and the job ends on the
    /// recovery's timeout, a fault rather than the misprint driving on gave.
    fn accelerating_blind(&self, now_ns: u64) -> bool {
        if self.blind_frames < 2 || self.home.is_some() || self.stop_ramp.is_some() {
            return false;
        }
        match self.reference(now_ns).2 {
            Purpose::Approach | Purpose::Move { .. } => true,
            Purpose::Turn => false,
            _ => {
                let s = self.est.predict(now_ns);
                let ramp_s = s.vel_um_s[0].hypot(s.vel_um_s[1]) / (self.cfg.stop_decel_m_s2 * 1e6);
                let ahead = now_ns + (self.cfg.command_delay_us * 1e3) as u64 + (ramp_s * 1e9) as u64 + self.period_ns;
                matches!(
                    self.reference(ahead).2,
                    Purpose::Turn | Purpose::Approach | Purpose::Move { .. }
                )
            }
        }
    }

    /// Blind, and the prediction can have gone over `STOP_DRIFT` of a pitch: the stage
    /// stops at once, before the count is lost (the bound grows with the square of the
    /// time and faster: a stop later can leave several counts within it).
    fn drifting_wide(&self) -> bool {
        if self.blind_frames < 2 || self.home.is_some() || self.stop_ramp.is_some() {
            return false;
        }
        let b = self.drift.bound_um();
        let p = self.geometry.pitch_um;
        b[0] > STOP_DRIFT * p[0] || b[1] > STOP_DRIFT * p[1]
    }

    fn step(&mut self, now_ns: u64) -> Output {
        let started = self.est.started();
        if started && !self.taking_over {
            self.drift.advance(now_ns, self.last_force, self.blind_parked);
        }
        // Keep the posterior recent while blind (bounded input history).
        if started && now_ns > self.est.time_ns() + 50 * self.period_ns {
            self.est.coast(now_ns - 10 * self.period_ns);
        }
        // Modes and safety.
        if started && !matches!(self.mode, control_mode::FAULT | control_mode::DONE) {
            let blind_ns = now_ns.saturating_sub(self.last_measured_ns);
            let blind_limit_ms = if self.home.is_some() {
                self.cfg.home.blind_limit_ms
            } else {
                self.cfg.blind_limit_ms
            };
            if self.refused_frames >= self.cfg.encoder.unlock_frames {
                self.locked = false;
                self.begin_stop(now_ns, Some(Stop::LockLost));
            } else if blind_ns as f64 > blind_limit_ms * 1e6 || self.accelerating_blind(now_ns) || self.drifting_wide()
            {
                self.begin_stop(now_ns, Some(Stop::Blind));
            }
            if self.stop_ramp.is_none() {
                self.mode = if self.home.is_some() {
                    control_mode::HOME
                } else if self.blind_frames > 0 {
                    control_mode::BLIND
                } else {
                    control_mode::SERVO
                };
            }
        }
        // A dwell waits, its clock held, until the stage has settled at the cup.
        if started && self.stop_ramp.is_none() && self.home.is_none() && self.last_step_ns > 0 {
            let (_, seg, purp) = self.reference(now_ns);
            if matches!(purp, Purpose::Dwell { .. }) && self.settled_segment != Some(seg) {
                let post = self.est.posterior();
                let (r, _, _) = self.reference(post.t_ns);
                let e = (r.pos_um[0] - post.pos_um[0]).hypot(r.pos_um[1] - post.pos_um[1]);
                if self.blind_frames == 0 {
                    self.settle_count = if e <= self.cfg.settle_um {
                        self.settle_count + 1
                    } else {
                        0
                    };
                }
                let dt = now_ns.saturating_sub(self.last_step_ns);
                if self.settle_count >= self.cfg.settle_frames || self.held_ns as f64 >= self.cfg.settle_max_ms * 1e6 {
                    self.settled_segment = Some(seg);
                    self.settle_count = 0;
                    self.held_ns = 0;
                } else {
                    // The trajectory's clock pinned at the dwell's start.
                    let t0_ns = (self.traj.segments[seg].t0_s * 1e9).round() as u64;
                    self.t_traj_ns = now_ns.saturating_sub(t0_ns);
                    self.held_ns += dt;
                }
            }
        }
        self.last_step_ns = now_ns;
        let t_act = now_ns + (self.cfg.command_delay_us * 1e3) as u64;
        let (r, segment, purp) = self.reference(t_act);
        let x = if started {
            self.est.predict(t_act)
        } else {
            State::default()
        };
        // The tracking error at the posterior's time (the last measured exposure).
        let post = self.est.posterior();
        let (r_post, _, _) = self.reference(post.t_ns);
        let tracking = [r_post.pos_um[0] - post.pos_um[0], r_post.pos_um[1] - post.pos_um[1]];
        if started
            && self.stop_ramp.is_none()
            && tracking[0].hypot(tracking[1]) > self.cfg.max_tracking_um
            && self.blind_frames == 0
        {
            if self.home.is_some() {
                // Homing starts over from where the stage comes to rest (parked, there is
                // no path to track).
                self.abandon_move(post.pos_um, post.t_ns, now_ns);
            } else {
                self.begin_stop(now_ns, Some(Stop::Tracking));
            }
        }
        // End of the trajectory: hold, then the rows to pass over again, or done.
        let end_s = self.traj.duration_s();
        if started
            && self.stop_ramp.is_none()
            && self.home.is_none()
            && t_act > self.t_traj_ns + (end_s * 1e9) as u64 + 20_000_000
            && !(self.mode == control_mode::SERVO && self.repass(now_ns))
        {
            self.mode = control_mode::DONE;
        }
        // Recovering: a lock lost again, or no lock within the timeout, ends the job.
        if let Some(r) = &self.recover {
            if self.refused_frames >= self.cfg.encoder.unlock_frames {
                self.recover = None;
                self.stopped_for = Some(Stop::LockLost);
            } else if now_ns.saturating_sub(r.since_ns) as f64 > self.cfg.recover_timeout_s * 1e9 {
                self.recover = None;
                self.stopped_for = Some(Stop::Blind);
            }
        }
        let ramp_over = self
            .stop_ramp
            .as_ref()
            .is_some_and(|ramp| t_act as f64 > ramp.t0_ns as f64 + ramp.dur_s * 1e9 + 20e6);
        if ramp_over {
            self.mode = if self.recover.is_some() {
                control_mode::RECOVER
            } else if self.stopped_for.is_some() {
                control_mode::FAULT
            } else if self.mode != control_mode::DONE && self.repass(now_ns) {
                // Stopped on the way to the end (nothing of the job left to resume): the
                // requeued rows are still to pass over.
                self.stop_ramp = None;
                control_mode::SERVO
            } else {
                control_mode::DONE
            }
        }
        let mut force = [0.0; 2];
        // Homing parks at rest, and on any stop (the full frames no longer correct the
        // estimate then: friction stops the stage).
        let parked = self
            .home
            .as_ref()
            .is_some_and(|h| self.stop_ramp.is_some() || h.parked(t_act));
        if started && parked {
            self.est.apply(t_act, [0.0; 2]);
        } else if started {
            let bandwidth = if self.home.is_some() {
                self.cfg.home.bandwidth_hz
            } else {
                self.cfg.bandwidth_hz
            };
            let w = 2.0 * std::f64::consts::PI * bandwidth;
            let mut net = [0.0; 2];
            for i in 0..2 {
                let m = self.cfg.model_mass_kg[i] * 1e-6; // N per µm/s²
                let a = r.acc_um_s2[i]
                    + w * w * (r.pos_um[i] - x.pos_um[i])
                    + 2.0 * self.cfg.damping * w * (r.vel_um_s[i] - x.vel_um_s[i]);
                // The modelled friction along the reference.
                let v = r.vel_um_s[i];
                let friction = -(self.cfg.model_coulomb_n[i] * (v / self.cfg.friction_smoothing_um_s).tanh()
                    + self.cfg.model_viscous_n_s_per_m[i] * v * 1e-6);
                let u = m * a - friction - x.disturbance_n[i];
                let lim = self.cfg.force_limit_n[i];
                force[i] = if u.is_finite() { u.clamp(-lim, lim) } else { 0.0 };
                // Blind, an axis crawling or at rest (across a tilted row on a pass,
                // both once stopped, at a cup) is parked: no force, friction stops it
                // within a fraction of a µm and holds it, and its estimate is pinned
                // there. Below the friction's smoothing speed the prediction cannot tell
                // how much of the force friction takes: on the prediction such an axis
                // slid by 57 µm in 75 ms (0.15 N off on 3.5 kg), beyond the half pitch
                // (45 µm) within which the rows are counted when the centres come back.
                let crawling = r.vel_um_s[i].abs() < self.cfg.friction_smoothing_um_s && r.acc_um_s2[i].abs() < 1e3;
                // Parked only once the prediction is slow too: a reference that comes to
                // rest faster than the stage can (the job's final stop from 20 mm/s takes
                // 2.5 ms) left the predicted axis at 12 mm/s, and parking pinned it there
                // while the stage, under the same decelerating force, bounced back 46 µm
                // (and, the loop held off the CPU for a few ms under that force, hundreds
                // of µm: a re-lock counted two columns off). Until the prediction is slow
                // the loop drives it to rest on the model, and the stage with it.
                let slow = x.vel_um_s[i].abs() < self.cfg.friction_smoothing_um_s;
                // The reference leaves a crawl (the axis crossing the rows at a turn's
                // start, any axis leaving rest): the disturbance estimated while static
                // friction held the axis is that friction's reaction, gone once it slides
                // (the model's sliding friction takes over). Kept, it doubled the friction
                // through the turn, 1.8 N on y: blind, the turn ended 45 µm (half a row)
                // off; seen, the filter corrects it within frames either way.
                // Blind, the posterior first coasts to now: the inputs since it (−d̂ on
                // a parked axis, which held the prediction in place) stay as they acted.
                // Cleared at an older posterior instead, those inputs pushed the whole
                // blind stretch again: the way to the job's end, driven blind from a
                // parked y, jumped the prediction by 487 µm (five rows).
                if self.ref_crawling[i] && !crawling && self.home.is_none() {
                    if self.blind_frames > 0 {
                        self.est.coast(now_ns);
                    }
                    self.est.clear_disturbance(i);
                    // Static friction's reaction against sliding friction (20 % above it).
                    self.drift.forget(i, t_act, 0.25 * self.cfg.model_coulomb_n[i]);
                }
                self.ref_crawling[i] = crawling;
                // (Homing runs between full frames far apart on the prediction, slowly:
                // it parks at rest itself.)
                if self.blind_frames > 0 && crawling && (slow || self.blind_parked[i]) && self.home.is_none() {
                    if !self.blind_parked[i] {
                        // The speed the pin takes off the prediction (under the crawl's
                        // speed) may still be in the stage (the drift is at now already).
                        let v = self.est.predict(t_act).vel_um_s[i];
                        self.drift.parked(i, v);
                        self.blind_parked[i] = true;
                        self.est.park(i, t_act);
                    }
                    force[i] = 0.0;
                    net[i] = -self.est.predict(t_act).disturbance_n[i];
                    continue;
                }
                self.blind_parked[i] = false;
                net[i] = force[i] + friction;
            }
            // The filter's input: the force less the modelled friction.
            self.est.apply(t_act, net);
        }
        self.last_force = force;
        self.command_seq += 1;
        self.seq += 1;
        if started && self.stop_ramp.is_none() && self.home.is_none() && self.blind_frames == 0 {
            self.last_good_segment = segment;
        }
        // Approach and turn name the row they lead to (where a take-over resumes).
        let next_row = self
            .traj
            .segments
            .get(segment)
            .and_then(|s| self.traj.passes.get(s.pass))
            .map_or(-1, |(row, _)| *row);
        let (target_row, target_col, code) = match purp {
            Purpose::Approach => (next_row, -1, purpose::APPROACH),
            Purpose::Pass { row } => (row, -1, purpose::PASS),
            Purpose::Turn => (next_row, -1, purpose::TURN),
            Purpose::Move { row, col } => (row, col, purpose::MOVE),
            Purpose::Dwell { row, col } => (row, col, purpose::DWELL),
            Purpose::End => (-1, -1, purpose::END),
        };
        // Stopped to recover: where the job will resume (a control-proc taking over
        // resumes there too).
        let blind_rest = (self.blind_frames > 0 && self.stop_ramp.is_none() && self.home.is_none())
            .then(|| self.traj.remaining_from(self.last_good_segment));
        let (target_row, target_col) = match (&self.stop_ramp, &self.recover, &blind_rest) {
            // Blind: where a stop now would resume (a take-over too).
            (None, _, Some(rest)) if !rest.is_empty() => {
                let (row, cols) = &rest[0];
                let col = if self.job.mode == crate::job::JobMode::PointToPoint {
                    cols.first().copied().unwrap_or(-1)
                } else {
                    -1
                };
                (*row, col)
            }
            (Some(_), Some(r), _) => r.passes.first().map_or((-1, -1), |(row, cols)| {
                let col = if self.job.mode == crate::job::JobMode::PointToPoint {
                    cols.first().copied().unwrap_or(-1)
                } else {
                    -1
                };
                (*row, col)
            }),
            _ => (target_row, target_col),
        };
        let sigma = self.est.position_sigma_um();
        let cup = self.last_reading.map_or((-1, -1), |r| r.centre_cup);
        let state = ControlState {
            seq: self.seq,
            frame_seq: self.frame_seq,
            t_ns: post.t_ns,
            t_published_ns: now_ns,
            pos_um: post.pos_um,
            vel_um_s: post.vel_um_s,
            acc_um_s2: r_post.acc_um_s2,
            setpoint_um: r_post.pos_um,
            tracking_um: tracking,
            sigma_um: [sigma[0] as f32, sigma[1] as f32],
            angle_rad: self.geometry.angle_rad as f32,
            mode: self.mode,
            locked: u8::from(self.locked),
            blind_frames: self.blind_frames.min(u16::MAX as u32) as u16,
            cup_row: cup.0,
            cup_col: cup.1,
            segment: segment as u32,
            purpose: code,
            target_row,
            target_col,
            command_seq: self.command_seq,
        };
        Output {
            command: MotorCommand {
                seq: self.command_seq,
                t_ns: now_ns,
                force_n: force,
                flags: 0,
                reserved: 0,
            },
            state,
            camera: self.camera.take(),
        }
    }
}

/// The planned accelerations leave 40 % of each drive's force for the model's errors (a
/// heavier carriage, friction) and the feedback.
fn accel_limits(cfg: &ControlConfig) -> [f64; 2] {
    std::array::from_fn(|i| 0.6 * cfg.force_limit_n[i] / cfg.model_mass_kg[i])
}

/// `[control]` of the configuration, typed and checked.
pub fn config_of(table: &toml::Table) -> Result<ControlConfig, String> {
    let c = ControlConfig::deserialize(toml::Value::Table(table.clone())).map_err(|e| format!("control: {e}"))?;
    c.validate()?;
    Ok(c)
}
