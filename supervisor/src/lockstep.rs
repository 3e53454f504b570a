//! The whole machine in one process on a simulated clock: the stage and printhead of
//! sim-proc, camera-proc's `sim` source, vision-proc's worker, control-proc's controller and
//! print-proc's scheduler, called in the order the live processes run them, with fixed
//! latencies between them. Deterministic for a configuration and seed, and much faster
//! than real time: the reference the live run is compared with, the determinism test,
//! and `servo run --lockstep`.
//!
//! One frame: the drive is advanced tick by tick (its truth published on the tick grid as
//! sim-proc does) to the end of the exposure; the frame is rendered from those samples;
//! vision measures it; the centres reach control `centres_after_us` after the exposure
//! ended, and its command takes effect `command_delay_us` later (as the live drive applies
//! a command on arrival); print-proc schedules from control's state; the printhead fires
//! at the scheduled times and judges each drop at the stage's true position.
//!
//! `LOCKSTEP_TRACE=FROM,TO` prints, for frames FROM..TO, control's prediction against the
//! truth with the drift's bound (stderr): what a re-lock check was judged on.

use crate::summary::ErrorUm;
use anyhow::{anyhow, Context, Result};
use camera_proc::source::{Exposure, FrameSource, SimSource, Window};
use camera_proc::truth::TruthHistory;
use control_proc::controller::config_of as control_config_of;
use control_proc::job::config_of as job_config_of;
use control_proc::{Controller, Geometry};
use print_proc::schedule::config_of as print_config_of;
use print_proc::{Action, Entry, Scheduler};
use servo_runtime::config::Config;
use servo_runtime::sim_io::printhead_order;
use shm_schema::{control_mode, CentreSet, ControlState, FrameHeader, FrameMode, StageTruth};
use sim::printhead::{Landing, PrintWorld, Printhead};
use sim::stage::{Drive, Motion};
use std::collections::HashMap;
use vision_proc::live::{Worker, WorkerConfig};

/// Latencies of the live chain, fixed here.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Latencies {
    /// From the end of the exposure to the centres at control, µs (render, publish,
    /// vision, publish: about what `servo bench pipeline` measures).
    pub centres_after_us: f64,
}

impl Default for Latencies {
    fn default() -> Self {
        Self {
            centres_after_us: 120.0,
        }
    }
}

/// A frame the run should lose (no centres), to test blind handling.
pub type DropFrame = fn(u64) -> bool;

/// What a lockstep run did.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub frames: u64,
    pub duration_s: f64,
    pub landings: Vec<Landing>,
    pub journal: Vec<Entry>,
    /// Per frame while servoing: (t_ns, control's tracking error µm, estimate − truth µm).
    pub tracking: Vec<(u64, [f64; 2], [f64; 2])>,
    /// Per frame control computed on, in any mode: (t_ns, mode, estimate − truth µm at the
    /// estimate's exposure).
    pub estimates: Vec<(u64, u8, [f64; 2])>,
    pub final_mode: u8,
    pub stop_reason: Option<String>,
    pub cups_total: usize,
    pub skipped: HashMap<String, usize>,
    pub printed: usize,
    /// Rows passed over again at the end for cups print passed unplanned.
    pub repassed: Vec<i32>,
    /// Times the job resumed after a stop (lost centres, a tracking error, a drive trip).
    pub resumed: u32,
    /// The re-lock checks of the controllers (the last one's, after a take-over), each
    /// with how far the prediction truly was from the stage (truth − prediction, µm).
    pub relocks: Vec<(control_proc::controller::RelockCheck, [f64; 2])>,
}

/// sim-proc's part: the drive, the truth it publishes on its tick grid (to the renderer,
/// and the exact record the printhead judges against) and the printhead.
struct World {
    drive: Drive,
    source: SimSource,
    exact: TruthHistory,
    world: PrintWorld,
    landings: Vec<Landing>,
    next_tick: u64,
    tick_ns: u64,
    /// Every tick's position (t_ns, µm): the truth a re-lock check is judged against.
    track: Vec<(u64, [f64; 2])>,
}

impl World {
    /// Advances to `t`: each tick publishes the truth and judges the drops landed by then.
    fn advance(&mut self, t: u64) {
        while self.next_tick <= t {
            self.drive.advance(self.next_tick);
            // As sim-proc: the drive's fault output disables the printhead while its
            // watchdog holds the stage (the fires waiting are dropped).
            if self.drive.watchdog_trip_ns().is_some() {
                self.world.head.disable();
            }
            let d = self.drive.truth();
            let s = StageTruth {
                t_ns: d.t_ns,
                pos_um: d.position_um,
                vel_um_s: d.velocity_um_s,
                ..StageTruth::default()
            };
            self.source.truth.push(s);
            self.exact.push(s);
            self.track.push((d.t_ns, d.position_um));
            let exact = &self.exact;
            self.world
                .land(self.next_tick, |tl| exact.position_at(tl), &mut self.landings);
            self.next_tick += self.tick_ns;
        }
        self.drive.advance(t);
    }
}

/// Processes held or down for a while, by frame number `[from, to)`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Outages {
    /// print-proc down: it sees nothing meanwhile (the fires it had sent go off), and
    /// starts again from its journal.
    pub print_down: Option<(u64, u64)>,
    /// control-proc held off the CPU: no command reaches the drive (its watchdog brakes
    /// the stage), and at `to` control takes the sets measured meanwhile, as control-proc
    /// takes its subscriber's backlog, before the frame of `to`.
    pub control_held: Option<(u64, u64)>,
    /// With `control_held`: the backlog is not given to the drive's brake (control brakes
    /// on its model over the whole hold, as before the backlog was taken): to check that
    /// the test can fail.
    pub held_blind: bool,
    /// control-proc killed: no command meanwhile (the drive's watchdog brakes the stage),
    /// and at `to` a new controller takes the job over from the last state published
    /// before `from` (`Controller::take_over`), catching up on the sets measured since
    /// (vision's history), as a restarted control-proc does.
    pub control_killed: Option<(u64, u64)>,
}

/// Runs the job of `config` to its end (or `max_s` of simulated time).
pub fn run(config: &Config, lat: Latencies, lose: Option<DropFrame>, max_s: f64) -> Result<Outcome> {
    run_with(config, lat, lose, Outages::default(), max_s)
}

/// [`run`] with processes held or down (`outages`).
pub fn run_with(
    config: &Config,
    lat: Latencies,
    lose: Option<DropFrame>,
    outages: Outages,
    max_s: f64,
) -> Result<Outcome> {
    let print_down = outages.print_down;
    let ccfg = control_config_of(&config.control).map_err(|e| anyhow!(e))?;
    let job = job_config_of(&config.job).map_err(|e| anyhow!(e))?;
    let pcfg = print_config_of(&config.print).map_err(|e| anyhow!(e))?;
    let period_ns = config.frame_period_ns(servo_runtime::config::CameraMode::Roi);
    let exposure_ns = (config.camera.exposure_us * 1e3).round() as u64;
    let phase_ns = (config.camera.phase_us * 1e3).round() as u64;
    let tick_ns = (config.sim.tick_us * 1e3).round() as u64;
    let t0: u64 = 1_000_000_000;

    // The world.
    let stage = config.sim.true_stage()?;
    let mut drive = Drive::new(stage, config.sim.seed, t0, ccfg.start_um).map_err(|e| anyhow!("sim.stage: {e}"))?;
    drive
        .follow(t0, Motion::Hold { at_um: ccfg.start_um })
        .map_err(|e| anyhow!("{e}"))?;
    let scene = config.sim.world_scene();
    let world = PrintWorld::new(
        Printhead::new(config.sim.printhead, config.sim.seed),
        &scene.substrate,
        config.sim.rotation_rad(),
        ccfg.nozzle_from_view_um,
    );
    let mut sim = World {
        drive,
        source: SimSource::new(scene, config.sim.rotation_rad(), config.sim.seed ^ 0xca3e_0000),
        exact: TruthHistory::new(),
        world,
        landings: Vec::new(),
        next_tick: t0,
        tick_ns,
        track: Vec::new(),
    };
    let command_delay_ns = (ccfg.command_delay_us * 1e3) as u64;
    let watchdog_ns = (ccfg.drive_watchdog_ms * 1e6) as u64 + command_delay_ns;

    // The machine.
    let algorithm = servo_runtime::config::vision_algorithm(&config.vision.algorithm)
        .and_then(vision_proc::live::algorithm_from_code)
        .context("vision.algorithm")?;
    let mut worker = Worker::new(WorkerConfig::with_algorithm(algorithm));
    let geometry = Geometry {
        nozzle_um: ccfg.nozzle_from_view_um,
        ..Geometry::default()
    };
    let mut control = Controller::new(ccfg, geometry, &job, period_ns).map_err(|e| anyhow!("job: {e}"))?;
    let mut actions = Vec::new();
    let mut print = Scheduler::new(pcfg, geometry, &job, &HashMap::new(), 0, &mut actions);
    print.set_frame_size(config.camera.roi_size[0], config.camera.roi_size[1]);
    print.set_drive_watchdog(watchdog_ns);
    let mut journal: Vec<Entry> = Vec::new();

    let window = Window {
        mode: FrameMode::Roi,
        width: config.camera.roi_size[0],
        height: config.camera.roi_size[1],
        offset_x: config.camera.roi_offset[0],
        offset_y: config.camera.roi_offset[1],
    };
    let mut pixels = vec![0u8; window.width as usize * window.height as usize];
    let mut set = CentreSet::default();
    let mut tracking = Vec::new();
    let mut started = false;
    let mut frames = 0u64;
    let mut last_state = ControlState::default();
    let mut backlog: Vec<CentreSet> = Vec::new();
    let mut estimates = Vec::new();
    let mut last_command_ns = 0u64;
    let mut relocks = Vec::new();
    let mut relocks_seen = 0usize;
    let end_ns = t0 + (max_s * 1e9) as u64;
    let trace_frames: Option<(u64, u64)> = std::env::var("LOCKSTEP_TRACE").ok().and_then(|v| {
        let (a, b) = v.split_once(',')?;
        Some((a.parse().ok()?, b.parse().ok()?))
    });

    let mut k = 1u64;
    loop {
        let t_end = t0 + k * period_ns + phase_ns;
        if t_end > end_ns {
            break;
        }
        sim.advance(t_end);
        let exposure = Exposure {
            seq: k,
            t_start_ns: t_end - exposure_ns,
            t_mid_ns: t_end - exposure_ns / 2,
            t_end_ns: t_end,
        };
        let t_centres = t_end + (lat.centres_after_us * 1e3) as u64;
        let lost = lose.is_some_and(|f| f(k));
        let mut got = false;
        if !lost {
            if let Ok(Some(_)) = sim.source.capture(&window, &exposure, &mut pixels) {
                let header = FrameHeader {
                    seq: k,
                    t_exposure_ns: exposure.t_mid_ns,
                    t_published_ns: t_end + 60_000,
                    width: window.width,
                    height: window.height,
                    offset_x: window.offset_x,
                    offset_y: window.offset_y,
                    mode: FrameMode::Roi as u32,
                    exposure_ns: exposure_ns as u32,
                };
                got = worker.process(&header, &pixels, &mut set).is_ok();
            }
        }
        // The world runs on to the moment control computes.
        sim.advance(t_centres);
        if !started {
            control.start(t_centres);
            started = true;
        }
        let print_up = print_down.is_none_or(|(a, b)| k < a || k >= b);
        if print_down.is_some_and(|(_, b)| k == b) {
            // Restarted: what it knows is its journal.
            actions.clear();
            print = Scheduler::new(
                pcfg,
                geometry,
                &job,
                &print_proc::journal::records_of(journal.iter().cloned()),
                t_centres,
                &mut actions,
            );
            print.set_frame_size(config.camera.roi_size[0], config.camera.roi_size[1]);
            print.set_drive_watchdog(watchdog_ns);
            journal.extend(actions.drain(..).filter_map(|a| match a {
                Action::Journal(e) => Some(e),
                Action::Fire(_) => None,
            }));
        }
        if got && print_up {
            print.on_centres(&set);
        }
        let killed = outages.control_killed.is_some_and(|(a, b)| k >= a && k < b);
        if outages.control_killed.is_some_and(|(_, b)| k == b) {
            // Restarted: the job taken over from the last state its predecessor published,
            // the sets since (vision's history) caught up on.
            let requeued: Vec<i32> = control.requeued().iter().copied().collect();
            let roi = [f64::from(window.offset_x), f64::from(window.offset_y)];
            control = Controller::take_over(ccfg, geometry, &job, period_ns, &last_state, roi)
                .map_err(|e| anyhow!("job: {e}"))?;
            control.requeue(&requeued);
            relocks_seen = 0;
            for b in backlog.drain(..) {
                if b.t_exposure_ns > last_state.t_ns {
                    control.catch_up(&b);
                }
            }
        }
        let held = killed || outages.control_held.is_some_and(|(a, b)| k >= a && k < b);
        if held {
            // Held off the CPU: the set waits in control's subscriber; nothing is commanded.
            if got {
                backlog.push(set);
            }
            k += 1;
            frames += 1;
            continue;
        }
        if !backlog.is_empty() {
            // Back on the CPU: the drive braked meanwhile (control-proc's `drive_check`),
            // then each waiting set, then this frame's.
            if outages.held_blind {
                control.drive_held(last_command_ns, t_centres);
            } else {
                control.drive_held_measured(last_command_ns, t_centres, &backlog);
            }
            for b in backlog.drain(..) {
                let out = control.on_centres(&b, t_centres);
                sim.drive.command(t_centres + command_delay_ns, out.command.force_n);
            }
        }
        let out = if got {
            control.on_centres(&set, t_centres)
        } else {
            control.on_missed(t_centres)
        };
        sim.drive.command(t_centres + command_delay_ns, out.command.force_n);
        last_command_ns = t_centres + command_delay_ns;
        if trace_frames.is_some_and(|(a, b)| k >= a && k < b) {
            let p = control.estimator().predict(t_centres);
            let d = sim.drive.truth();
            let (f0, g) = control.drift().unknown();
            let b = control.drift().bound_um();
            eprintln!(
                "k {k} got {got} mode {} predicted ({:.1}, {:.1}) v ({:.0}, {:.0}) truth ({:.1}, {:.1}) v ({:.0}, {:.0}) F ({:.2}, {:.2}) drift bound ({:.1}, {:.1}) unknown ({:.2}, {:.2}) N + ({:.1}, {:.1}) N/s",
                out.state.mode, p.pos_um[0], p.pos_um[1], p.vel_um_s[0], p.vel_um_s[1],
                d.position_um[0], d.position_um[1], d.velocity_um_s[0], d.velocity_um_s[1],
                out.command.force_n[0], out.command.force_n[1], b[0], b[1], f0[0], f0[1], g[0], g[1]
            );
        }
        frames += 1;
        last_state = out.state;
        // Each new re-lock check against the truth (while its exposure is in the record).
        for c in control.relock_checks().iter().skip(relocks_seen) {
            let i = sim.track.partition_point(|(t, _)| *t <= c.t_ns);
            let p = match (i.checked_sub(1).and_then(|j| sim.track.get(j)), sim.track.get(i)) {
                (Some(a), Some(b)) => {
                    let w = (c.t_ns - a.0) as f64 / (b.0 - a.0) as f64;
                    [a.1[0] + w * (b.1[0] - a.1[0]), a.1[1] + w * (b.1[1] - a.1[1])]
                }
                (Some(a), None) => a.1,
                _ => [f64::NAN; 2],
            };
            relocks.push((*c, [p[0] - c.predicted_um[0], p[1] - c.predicted_um[1]]));
        }
        relocks_seen = control.relock_checks().len();
        // Diagnostics: the estimate against the truth at the same exposure.
        if out.state.t_ns > 0 {
            if let Some(p) = sim.exact.position_at(out.state.t_ns) {
                estimates.push((
                    out.state.t_ns,
                    out.state.mode,
                    [out.state.pos_um[0] - p[0], out.state.pos_um[1] - p[1]],
                ));
            }
        }
        if out.state.mode == control_mode::SERVO && out.state.t_ns == exposure.t_mid_ns {
            if let Some(p) = sim.exact.position_at(out.state.t_ns) {
                tracking.push((
                    out.state.t_ns,
                    out.state.tracking_um,
                    [out.state.pos_um[0] - p[0], out.state.pos_um[1] - p[1]],
                ));
            }
        }
        // print-proc runs after control's state.
        let t_print = t_centres + 10_000;
        actions.clear();
        if print_up {
            print.on_state(&out.state, t_print, &mut actions);
        }
        // Rows with cups passed before print could plan them: control passes over them
        // again at the end (print-proc → print/requeue → control-proc).
        if let Some(rows) = print.requeue_rows() {
            control.requeue(&rows);
        }
        for a in actions.drain(..) {
            match a {
                Action::Journal(e) => journal.push(e),
                Action::Fire(f) => sim.world.head.command(printhead_order(&f), t_print),
            }
        }
        if matches!(out.state.mode, control_mode::DONE | control_mode::FAULT)
            && print.done()
            && sim.world.head.pending() == 0
        {
            break;
        }
        k += 1;
    }
    // Let the last drops land.
    let t_last = t0 + k * period_ns + 5 * period_ns;
    sim.advance(t_last);
    // At the time limit the job is stopped: every open cup on record.
    actions.clear();
    print.finish(t_last, print_proc::Reason::JobStopped, &mut actions);
    journal.extend(actions.drain(..).filter_map(|a| match a {
        Action::Journal(e) => Some(e),
        Action::Fire(_) => None,
    }));
    let tally = print.tally();
    Ok(Outcome {
        frames,
        duration_s: (k * period_ns) as f64 * 1e-9,
        landings: std::mem::take(&mut sim.landings),
        journal,
        tracking,
        estimates,
        final_mode: last_state.mode,
        stop_reason: control.stopped_for().map(|s| s.reason()),
        cups_total: tally.total,
        skipped: tally.skipped,
        printed: tally.printed,
        repassed: control.repassed().iter().copied().collect(),
        resumed: control.recoveries(),
        relocks,
    })
}

/// Placement statistics of a run: RMS, p99 and max of the aim (or landed) error's length,
/// µm; NaN without drops.
pub fn placement(landings: &[Landing], landed: bool) -> (f64, f64, f64) {
    let e = ErrorUm::of(
        landings
            .iter()
            .map(|l| {
                let v = if landed { l.landed_error_um } else { l.aim_error_um };
                v[0].hypot(v[1])
            })
            .collect(),
    );
    let nan = |v: Option<f64>| v.unwrap_or(f64::NAN);
    (nan(e.rms), nan(e.p99), nan(e.max))
}
