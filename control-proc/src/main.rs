//! `control-proc`: closes the loop on vision. Each centre set on `vision/centres` corrects
//! the estimate and sends a force command on `motor/command` and the estimate on
//! `control/state`; a frame period and a half without a set is a missed frame (blind: the
//! command follows from the prediction). With `control.home.enabled` (the default) it
//! first asks the camera for full frames on `camera/cmd`, calibrates and homes on them,
//! and switches the camera to the ROI that homing chose; the job starts on its first ROI
//! frame. Before the first set nothing is commanded (the drive holds the stage itself).
//! Every state also goes to `--checkpoint`; with `--resume` (servo restarting it after a
//! crash) it takes the job over from there (`Controller::take_over`).

use anyhow::{anyhow, Result};
use clap::Parser;
use control_proc::controller::config_of;
use control_proc::count::Verdict;
use control_proc::job::config_of as job_config_of;
use control_proc::{Controller, Geometry};
use iceoryx2::prelude::*;
use iceoryx2::waitset::{WaitSetAttachmentId, WaitSetRunResult};
use servo_runtime::checkpoint::Checkpoint;
use servo_runtime::config::{CameraMode, Config};
use servo_runtime::health::{self, Reporter};
use servo_runtime::ipc::{self, Inlet, Outlet, Svc};
use servo_runtime::select::Selector;
use servo_runtime::{now_ns, rt};
use shm_schema::{
    control_mode, process_kind, process_state, service, CameraCommand, CentreSet, ControlState, FrameMode,
    MotorCommand, PrintRequeue, VisionActive, DEFAULT_INSTANCE,
};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "control-proc",
    version,
    about = "Closes the stage's loop on vision and runs the job's trajectory"
)]
struct Cli {
    /// Instance: all services live under servo/<instance>/.
    #[arg(long, default_value = DEFAULT_INSTANCE)]
    instance: String,
    /// Configuration (TOML), merged over the embedded default.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Every published state is also kept in this file (memory-mapped), for a
    /// control-proc that takes over after this one dies.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Take over the job from the checkpoint's last state (a restart after a crash): no
    /// homing; the stage is followed through vision's recent centre sets, stopped, and
    /// the job resumed from the pass it was on.
    #[arg(long, requires = "checkpoint")]
    resume: bool,
}

/// How this control-proc starts.
enum Start {
    /// A new job: calibration and homing first (with `control.home.enabled`).
    Fresh,
    /// Taking over from the state a predecessor left; the controller is made with the
    /// first ROI set (it gives the ROI's place on the sensor).
    TakeOver(ControlState),
    /// The predecessor had ended the job (done or fault): nothing to do but say so.
    Ended(u8),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("control-proc: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// A re-lock check made since there were `before` of them: one line (rare: once per
/// recovery or take-over).
fn report_relock(control: &Controller, before: usize, how: &str) {
    if let Some(c) = control.relock_checks().get(before) {
        let (p, e) = (c.predicted_um, c.read_um);
        let cups = match c.verdict {
            Verdict::Only(_) => "one count within it".to_string(),
            Verdict::Fits { best, next } => format!(
                "the cups fit the count shifted by {:?} (rows, cols): {:.2} µm RMS, the next {:?} {:.2} µm",
                best.shift, best.rms_um, next.shift, next.rms_um
            ),
            Verdict::Unknown { best, .. } => format!(
                "several counts within it, and the cups cannot tell (best {})",
                best.map_or("none".into(), |b| format!("{:?} {:.2} µm", b.shift, b.rms_um))
            ),
            Verdict::Beyond => "no count within it".to_string(),
        };
        let b = c.bound_um;
        eprintln!(
            "control-proc: re-lock check{how} at {}: predicted ({:.1}, {:.1}), read ({:+.1}, {:+.1}) µm from it, which can have gone ({:.0}, {:.0}); {cups}",
            c.t_ns, p[0], p[1], e[0], e[1], b[0], b[1]
        );
    }
}

/// Before a step: if this process's commands stopped for longer than the drive's watchdog
/// (since `last_command_ns`, 0 before the first), the controller folds the braking in; the
/// trip goes to health.
fn drive_check(
    control: &mut Controller,
    health: &mut Reporter,
    last_command_ns: u64,
    now: u64,
    meanwhile: &[CentreSet],
) {
    if last_command_ns == 0 {
        return;
    }
    let trips = control.drive_trips();
    control.drive_held_measured(last_command_ns, now, meanwhile);
    if control.drive_trips() > trips {
        let gap_ms = now.saturating_sub(last_command_ns) as f64 / 1e6;
        let msg = format!(
            "no command for {gap_ms:.1} ms: the drive braked; {} set(s) measured meanwhile; stopping to re-lock",
            meanwhile.len()
        );
        // Rare, and worth a line: the stage was braked under the job.
        eprintln!("control-proc: {msg}");
        health.error(now, &msg);
    }
}

fn run(cli: &Cli) -> Result<()> {
    let config = Config::load(cli.config.as_deref())?;
    let ccfg = config_of(&config.control).map_err(|e| anyhow!(e))?;
    let job = job_config_of(&config.job).map_err(|e| anyhow!(e))?;
    let period_ns = config.frame_period_ns(CameraMode::Roi);
    let mut control = Controller::new(ccfg, Geometry::default(), &job, period_ns).map_err(|e| anyhow!("job: {e}"))?;
    let mut checkpoint = match &cli.checkpoint {
        Some(p) => Some(Checkpoint::<ControlState>::open(p)?),
        None => None,
    };
    let last = checkpoint.as_ref().and_then(|c| c.last());
    let start = match (cli.resume, last) {
        (true, Some(st)) if matches!(st.mode, control_mode::DONE | control_mode::FAULT) => Start::Ended(st.mode),
        // Stopping with nowhere to resume: a stop for a fault (a recoverable one names the
        // row it resumes at).
        (true, Some(st)) if st.mode == control_mode::STOPPING && st.target_row < 0 => {
            eprintln!("control-proc: the predecessor was stopping on a fault: the job ends there");
            Start::Ended(control_mode::FAULT)
        }
        (true, Some(st))
            if !matches!(
                st.mode,
                control_mode::IDLE | control_mode::HOME | control_mode::CALIBRATE
            ) =>
        {
            eprintln!(
                "control-proc: taking over the job from state {} ({} at {:.1}, {:.1} µm, {:.0}, {:.0} µm/s, row {}, exposure {})",
                st.seq,
                control_mode::name(st.mode),
                st.pos_um[0],
                st.pos_um[1],
                st.vel_um_s[0],
                st.vel_um_s[1],
                st.target_row,
                st.t_ns
            );
            Start::TakeOver(st)
        }
        // Nothing on record, or it died homing: start the job over (homing from wherever
        // the stage is).
        _ => Start::Fresh,
    };
    let first_camera = match start {
        Start::Fresh => control.with_homing(config.frame_period_ns(CameraMode::Vga)),
        _ => None,
    };
    let rt = rt::apply_configured(&config, None, "control-proc");
    let instance = &cli.instance;
    let node = ipc::node(instance, "control-proc")?;
    let centres = Inlet::<CentreSet>::new(&node, instance, service::CENTRES)?;
    let active = Inlet::<VisionActive>::new(&node, instance, service::VISION_ACTIVE)?;
    let requeue = Inlet::<PrintRequeue>::new(&node, instance, service::PRINT_REQUEUE)?;
    let commands = Outlet::<MotorCommand>::new(&node, instance, service::MOTOR_COMMAND)?;
    let states = Outlet::<ControlState>::new(&node, instance, service::CONTROL_STATE)?;
    let camera = Outlet::<CameraCommand>::new(&node, instance, service::CAMERA_CMD)?;
    if let Some(c) = first_camera {
        // Kept as the service's history: the camera takes it when it starts.
        camera.send(c)?;
    }
    let mut health = Reporter::new(&node, instance, process_kind::CONTROL, 0, rt.core_i32())?;
    health.set_state(now_ns(), process_state::WAITING);
    let mut take_over = match start {
        Start::TakeOver(st) => Some(st),
        Start::Ended(mode) => {
            // The job is over: report it (servo ends the run) and command nothing.
            health.health.mode = mode;
            health.set_state(now_ns(), process_state::RUNNING);
            None
        }
        Start::Fresh => None,
    };
    let mut ended = match start {
        Start::Ended(mode) => Some(mode),
        _ => None,
    };
    let t_started_ns = now_ns();
    let mut next_ended_ns = 0u64;

    let ws = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| anyhow!("creating the WaitSet: {e:?}"))?;
    let tick = ws
        .attach_interval(Duration::from_nanos(health::PERIOD_NS))
        .map_err(|e| anyhow!("attaching the health interval: {e:?}"))?;
    let _ = &tick;
    // A set and a half periods late is a missed frame.
    let guard = ws
        .attach_deadline(centres.listener(), Duration::from_nanos(period_ns * 3 / 2))
        .map_err(|e| anyhow!("attaching vision/centres: {e:?}"))?;
    let mut started = false;
    let mut next_connect_ns = 0u64;
    let mut last_seq = take_over.map_or(0, |st| st.frame_seq);
    // The last set was a ROI frame's (sequence gaps between two are frames without
    // centres: none reached control from any vision instance, or none was taken).
    let mut last_roi = take_over.is_some();
    // When this process last commanded the drive (its watchdog brakes after a gap).
    let last_command_ns = std::cell::Cell::new(0u64);
    // Rows passed over again so far (reported as they grow).
    let repassed = std::cell::Cell::new(0usize);
    let send = |out: control_proc::Output,
                control: &Controller,
                health: &mut Reporter,
                checkpoint: &mut Option<Checkpoint<ControlState>>,
                t_in: u64|
     -> Result<()> {
        let mut state = out.state;
        state.t_published_ns = now_ns();
        commands.send(out.command)?;
        last_command_ns.set(state.t_published_ns);
        states.send(state)?;
        if let Some(c) = checkpoint.as_mut() {
            c.write(&state);
        }
        if let Some(c) = out.camera {
            camera.send(c)?;
        }
        let done = now_ns();
        health.processing.record_between(t_in, done);
        health.health.items += 1;
        if state.mode != health.health.mode {
            if let Some(why) = control.stopped_for() {
                health.error(now_ns(), &format!("job stopped: {}", why.reason()));
            }
        }
        if state.mode != health.health.mode && health.health.mode == control_mode::HOME {
            if let Some(h) = control.homed() {
                eprintln!(
                    "control-proc: homed in {:.2} s, {} moves ({} abandoned and asked for again): the ROI at ({}, {}), the nine cups {:.2} px inside it; counted {:.0}, {:.0} µm from the first frame's upper-left cup",
                    h.time_s, h.moves, h.aborted, h.roi_offset[0], h.roi_offset[1], h.roi_margin_px, h.origin_shift_um[0], h.origin_shift_um[1]
                );
            }
        }
        if control.repassed().len() != repassed.get() {
            repassed.set(control.repassed().len());
            eprintln!(
                "control-proc: passing over rows {:?} again: cups print-proc could not plan (it was down)",
                control.repassed()
            );
        }
        health.health.mode = state.mode;
        health.health.last_command_seq = out.command.seq;
        Ok(())
    };
    // The active vision instance's set of each frame, a standby's when it is late.
    let mut selector = Selector::new((config.vision.failover_us * 1e3) as u64);
    selector.skip_to(last_seq);
    let mut batch: Vec<CentreSet> = Vec::with_capacity(64);
    loop {
        let mut missed = false;
        let on_event = |id: WaitSetAttachmentId<Svc>| {
            if id.has_missed_deadline(&guard) {
                missed = true;
            }
            CallbackProgression::Continue
        };
        // A standby set held for a late active one wakes the loop at its deadline.
        let r = match selector.due_ns() {
            Some(due) => {
                ws.wait_and_process_once_with_timeout(on_event, Duration::from_nanos(due.saturating_sub(now_ns())))
            }
            None => ws.wait_and_process_once(on_event),
        };
        match r {
            Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => break,
            Ok(_) => {}
            Err(e) => return Err(anyhow!("waiting on vision/centres: {e:?}")),
        }
        health.health.loops += 1;
        let mut got = false;
        loop {
            while let Some(rule) = active.recv()? {
                selector.set_rule(rule);
            }
            while let Some(r) = requeue.recv()? {
                control.requeue(&r.row_list());
            }
            while let Some(set) = centres.recv()? {
                selector.offer(set, now_ns(), |s| batch.push(s));
            }
            selector.poll(now_ns(), |s| batch.push(s));
            // Held off past the drive's watchdog: the sets measured meanwhile (this batch)
            // follow the braked stage before the stop is planned from it (the controller
            // tells whether the drive tripped). Not while a take-over catches up: braked to
            // now first, its catch-up would pass over every set of the batch.
            let trips = control.drive_trips();
            if !batch.is_empty() && !control.taking_over() {
                drive_check(&mut control, &mut health, last_command_ns.get(), now_ns(), &batch);
            }
            let trip_checked = control.drive_trips() > trips;
            for set in batch.drain(..) {
                if set.seq <= last_seq || ended.is_some() {
                    continue;
                }
                let roi = set.mode == FrameMode::Roi as u8;
                if roi && last_roi && last_seq > 0 && !control.homing() {
                    health.health.lost += set.seq - last_seq - 1;
                }
                last_seq = set.seq;
                last_roi = roi;
                health.health.source = set.instance as u8;
                let now = now_ns();
                if let Some(st) = take_over {
                    if set.mode != FrameMode::Roi as u8 || set.t_exposure_ns <= st.t_ns {
                        continue;
                    }
                    let roi = [f64::from(set.offset_x), f64::from(set.offset_y)];
                    // The rows to pass over again came to the controller it replaces.
                    let requeued: Vec<i32> = control.requeued().iter().copied().collect();
                    control = Controller::take_over(ccfg, Geometry::default(), &job, period_ns, &st, roi)
                        .map_err(|e| anyhow!("job: {e}"))?;
                    control.requeue(&requeued);
                    take_over = None;
                    started = true;
                    health.set_state(now, process_state::RUNNING);
                    // The camera stays on (or, restarted, comes back to) the ROI homing chose.
                    camera.send(CameraCommand {
                        seq: 2,
                        mode: FrameMode::Roi as u32,
                        width: control.geometry().roi_px[0] as u32,
                        height: control.geometry().roi_px[1] as u32,
                        offset_x: set.offset_x,
                        offset_y: set.offset_y,
                        fps: 0.0,
                    })?;
                }
                if !started {
                    control.start(now);
                    started = true;
                    health.set_state(now, process_state::RUNNING);
                }
                // Sets from before this process took over (vision's history) follow the
                // stage to now without commanding.
                if control.taking_over() && now.saturating_sub(set.t_exposure_ns) > 3 * period_ns {
                    let checks = control.relock_checks().len();
                    control.catch_up(&set);
                    report_relock(&control, checks, " (catching up)");
                    continue;
                }
                health.latency.record_between(set.t_exposure_ns, now);
                // (Once per hold: taken above with the sets measured meanwhile.)
                if !trip_checked {
                    drive_check(&mut control, &mut health, last_command_ns.get(), now, &[]);
                }
                let checks = control.relock_checks().len();
                let out = control.on_centres(&set, now);
                report_relock(&control, checks, "");
                send(out, &control, &mut health, &mut checkpoint, now)?;
                got = true;
            }
            centres.drain_events();
            if !centres.has_samples() {
                break;
            }
        }
        // Until a take-over has caught up the drive's watchdog holds the stage: nothing is
        // commanded.
        if missed && !got && started && !control.taking_over() {
            let now = now_ns();
            // Full frames come far apart: between them the loop runs on the prediction.
            if !control.homing() {
                health.health.late += 1;
            }
            drive_check(&mut control, &mut health, last_command_ns.get(), now, &[]);
            let out = control.on_missed(now);
            send(out, &control, &mut health, &mut checkpoint, now)?;
        }
        let now = now_ns();
        if now >= next_connect_ns {
            // The camera command is kept as history; a camera that has come since gets it
            // when the publisher next looks for subscribers.
            camera.update_connections()?;
            next_connect_ns = now + 20_000_000;
        }
        // Taking over, no centre set of the job for the recovery's timeout: the job ends
        // on the fault (nothing else would end it).
        if take_over.is_some() && now.saturating_sub(t_started_ns) as f64 > ccfg.recover_timeout_s * 1e9 {
            take_over = None;
            ended = Some(control_mode::FAULT);
            health.health.mode = control_mode::FAULT;
            health.error(now, "job stopped: taking over, no centre set came");
        }
        // The job was over before this process: its end is published now and then, for a
        // print-proc that missed it.
        if let (Some(mode), Some(st)) = (ended, last) {
            if now >= next_ended_ns {
                states.send(ControlState {
                    mode,
                    t_published_ns: now,
                    ..st
                })?;
                next_ended_ns = now + 100_000_000;
            }
        }
        health.tick(now);
    }
    health.set_state(now_ns(), process_state::STOPPING);
    health.publish(now_ns());
    Ok(())
}
