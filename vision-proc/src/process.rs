//! `vision-proc run`: the live vision process around [`vision_proc::live::Worker`].
//!
//! It owns what the library must not touch: the iceoryx2 ports (frames in, centre sets out,
//! algorithm commands in, health out), the clock, the real-time setup and the
//! configuration. Each frame event takes every pending frame, oldest first, has the
//! worker measure it, stamps the set and publishes it: each set is a measurement at its
//! own exposure time, which control's filter uses even when it comes late (delay
//! compensation), and one costs ~15 µs, so the 4 frames the subscriber buffers after a
//! stall are cleared in well under a period. Sequence gaps count as lost. A deadline on the frames notices a silent camera (DESIGN.md §4–§5).
//!
//! Exit codes: 0 after SIGTERM or SIGINT, 1 when waiting itself fails while running, 2 for a
//! startup error (configuration, services, arguments).

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::prelude::{CallbackProgression, WaitSetBuilder};
use iceoryx2::waitset::WaitSetRunResult;
use servo_runtime::config::{vision_algorithm, CameraMode, Config, Wait};
use servo_runtime::health::{self, Reporter};
use servo_runtime::ipc::{self, FrameInlet, Inlet, Outlet, Svc};
use servo_runtime::{now_ns, rt};
use shm_schema::{centre_flags, process_kind, process_state, service, CentreSet, FrameMode, VisionCommand};
use std::fmt::Display;
use std::path::PathBuf;
use std::time::Duration;
use vision_proc::live::{algorithm_from_code, Worker, WorkerConfig};

/// Arguments of `vision-proc run`.
#[derive(clap::Args, Debug)]
pub(crate) struct RunArgs {
    /// Services live under `servo/<instance>/`.
    #[arg(long, default_value = shm_schema::DEFAULT_INSTANCE)]
    instance: String,
    /// A partial configuration merged over the embedded default.
    #[arg(long)]
    config: Option<PathBuf>,
    /// This process's number among the vision instances (node `vision-proc-<id>`, its core
    /// `cores.vision[id]`, `CentreSet::instance`).
    #[arg(long, default_value_t = 0)]
    id: u32,
    /// bbox, ruler, cog or edgefit (overrides `vision.algorithm`).
    #[arg(long)]
    algo: Option<String>,
}

pub(crate) const EXIT_STOPPED: i32 = 0;
pub(crate) const EXIT_RUNTIME: i32 = 1;
pub(crate) const EXIT_STARTUP: i32 = 2;

/// Frame errors are counted every time but reported (published with their message) at most
/// this often, ns: a camera sending nothing but bad frames at 1 kHz must not flood `health`.
const ERROR_REPORT_NS: u64 = 100_000_000;

/// In spin mode, how often the termination signals are looked at, ns (a system call).
const SPIN_SIGNAL_CHECK_NS: u64 = 1_000_000;

/// Runs the process; returns its exit code.
pub(crate) fn run(args: &RunArgs) -> i32 {
    let (node, ports, mut state, wait) = match setup(args) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("vision-proc run: {e:#}");
            return EXIT_STARTUP;
        }
    };
    let result = match wait {
        Wait::Event => event_loop(&ports, &mut state),
        Wait::Spin => {
            spin_loop(&node, &ports, &mut state);
            Ok(())
        }
    };
    let code = match result {
        Ok(()) => {
            state.health.health.state = process_state::STOPPING;
            EXIT_STOPPED
        }
        Err(LoopError::Startup(e)) => {
            eprintln!("vision-proc run: {e:#}");
            return EXIT_STARTUP;
        }
        Err(LoopError::Runtime(e)) => {
            eprintln!("vision-proc run: {e:#}");
            state.health.health.state = process_state::FAULT;
            state.health.health.set_error(&format!("{e:#}"));
            EXIT_RUNTIME
        }
    };
    state.health.publish(now_ns());
    code
}

/// The ports, read only while the WaitSet holds their listeners.
#[derive(Debug)]
struct Ports {
    frames: FrameInlet,
    centres: Outlet<CentreSet>,
    cmds: Inlet<VisionCommand>,
}

/// What changes from frame to frame.
#[derive(Debug)]
struct State {
    id: u32,
    /// The place among the instances (`id` modulo `vision.instances`): slot 0 measures
    /// full frames.
    slot: u32,
    worker: Worker,
    health: Reporter,
    /// The set being built; sent as a copy (336 bytes).
    set: CentreSet,
    /// Frame periods of the ROI and VGA modes, ns.
    period_ns: [u64; 2],
    deadline_periods: f64,
    late_after_ns: u64,
    /// The mode of the frames coming in (its period sets the deadline).
    mode: FrameMode,
    /// Sequence number of the last frame measured.
    last_seq: Option<u64>,
    /// Publication stamp of the last frame measured, ns.
    last_frame_published_ns: Option<u64>,
    /// When the last frame was taken (or the loop started), ns: the spin loop's deadline.
    last_frame_taken_ns: u64,
    /// A deadline was missed and no frame has come since.
    silent: bool,
    next_error_ns: u64,
}

fn mode_index(mode: FrameMode) -> usize {
    match mode {
        FrameMode::Roi => 0,
        FrameMode::Vga => 1,
    }
}

fn frame_mode(code: u32) -> Option<FrameMode> {
    [FrameMode::Roi, FrameMode::Vga].into_iter().find(|&m| m as u32 == code)
}

fn setup(args: &RunArgs) -> Result<(iceoryx2::node::Node<Svc>, Ports, State, Wait)> {
    let config = Config::load(args.config.as_deref()).context("configuration")?;
    let name = args.algo.as_deref().unwrap_or(&config.vision.algorithm);
    let Some(code) = vision_algorithm(name) else {
        bail!("unknown algorithm {name:?}: expected bbox, ruler, cog or edgefit");
    };
    let algorithm = algorithm_from_code(code).ok_or_else(|| anyhow!("algorithm code {code} unknown"))?;
    let v = &config.vision;
    // Checked here because the shared configuration does not: a deadline of zero would make
    // the WaitSet fire on every wait.
    if !(v.deadline_periods.is_finite() && v.deadline_periods > 0.0) {
        bail!(
            "vision.deadline_periods: {} must be a positive number of frame periods",
            v.deadline_periods
        );
    }
    if !(v.late_after_us.is_finite() && v.late_after_us >= 0.0) {
        bail!(
            "vision.late_after_us: {} must be a non-negative number of µs",
            v.late_after_us
        );
    }

    let rt_config = &config.realtime;
    let report = rt::apply_configured(
        &config,
        // An instance swapped in (`servo swap-vision`: ids counted on) takes the core of
        // the one it replaces.
        config
            .cores
            .vision
            .get((args.id % config.vision.instances.max(1)) as usize)
            .copied(),
        &format!("vision-proc {}", args.id),
    );

    let instance = args.instance.as_str();
    let node = ipc::node(instance, &format!("vision-proc-{}", args.id))?;
    let ports = Ports {
        frames: FrameInlet::new(&node, instance)?,
        centres: Outlet::new(&node, instance, service::CENTRES)?,
        cmds: Inlet::new(&node, instance, service::VISION_CMD)?,
    };
    let mut health = Reporter::new(&node, instance, process_kind::VISION, args.id, report.core_i32())?;
    health.health.mode = code;
    let now = now_ns();
    let mut state = State {
        id: args.id,
        slot: args.id % config.vision.instances.max(1),
        worker: Worker::new(WorkerConfig::with_algorithm(algorithm)),
        health,
        set: CentreSet::default(),
        period_ns: [
            config.frame_period_ns(CameraMode::Roi),
            config.frame_period_ns(CameraMode::Vga),
        ],
        deadline_periods: v.deadline_periods,
        late_after_ns: (v.late_after_us * 1e3) as u64,
        mode: match config.camera.mode {
            CameraMode::Roi => FrameMode::Roi,
            CameraMode::Vga => FrameMode::Vga,
        },
        last_seq: None,
        last_frame_published_ns: None,
        last_frame_taken_ns: now,
        silent: false,
        next_error_ns: 0,
    };
    // The command kept as history (the mode the supervisor last asked for) comes without
    // an event: take it up now.
    state.on_commands(&ports);
    // The first heartbeat says the ports exist: a peer may start publishing. Until a frame
    // comes the process waits for its input.
    state.health.set_state(now, process_state::WAITING);
    Ok((node, ports, state, rt_config.wait))
}

#[derive(Debug)]
enum LoopError {
    /// The WaitSet could not be set up.
    Startup(anyhow::Error),
    /// Waiting failed while running.
    Runtime(anyhow::Error),
}

/// What woke the WaitSet.
#[derive(Debug, Default, Clone, Copy)]
struct Wake {
    frames: bool,
    missed: bool,
    cmds: bool,
    tick: bool,
}

fn event_loop(ports: &Ports, state: &mut State) -> Result<(), LoopError> {
    let startup = |e: &dyn std::fmt::Debug, what: &str| LoopError::Startup(anyhow!("{what}: {e:?}"));
    let ws = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| startup(&e, "creating the WaitSet"))?;
    let cmd_guard = ws
        .attach_notification(ports.cmds.listener())
        .map_err(|e| startup(&e, "attaching vision/cmd"))?;
    let tick_guard = ws
        .attach_interval(Duration::from_nanos(health::PERIOD_NS))
        .map_err(|e| startup(&e, "attaching the health interval"))?;
    let mut attached = state.mode;
    let mut frame_guard = ws
        .attach_deadline(ports.frames.listener(), Duration::from_nanos(state.deadline_ns()))
        .map_err(|e| startup(&e, "attaching camera/frames"))?;
    loop {
        let mut wake = Wake::default();
        let r = ws.wait_and_process_once(|id| {
            if id.has_event_from(&frame_guard) {
                wake.frames = true;
            } else if id.has_missed_deadline(&frame_guard) {
                wake.missed = true;
            } else if id.has_event_from(&cmd_guard) {
                wake.cmds = true;
            } else if id.has_event_from(&tick_guard) {
                // The heartbeat below goes by time; commands are looked for too, since
                // one handed over as history comes without an event.
                wake.tick = true;
            }
            CallbackProgression::Continue
        });
        match r {
            Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => return Ok(()),
            Ok(_) => {}
            Err(e) => {
                return Err(LoopError::Runtime(anyhow!(
                    "waiting on camera/frames and vision/cmd: {e:?}"
                )))
            }
        }
        state.health.health.loops += 1;
        // Before the frames: a command sent before a frame applies to that frame when both
        // wake the same wait. Only on the command's event or the heartbeat's interval, so
        // a frame's wake-up takes the frame first thing (a command whose sample is seen
        // before its event comes is applied at that event, a moment later).
        if wake.cmds {
            ports.cmds.drain_events();
        }
        if wake.cmds || wake.tick {
            state.on_commands(ports);
        }
        if wake.missed {
            state.on_deadline_missed();
        }
        if wake.frames {
            // The frames first, their wake-ups consumed after: neither the take nor the
            // processing waits for the drain's syscall, which overlaps the reader's wake-up
            // instead. A frame sent between the last take and the drain has lost its
            // wake-up, so look once more.
            state.on_frames(ports);
            ports.frames.drain_events();
            state.on_frames(ports);
        }
        state.health.tick(now_ns());
        if state.mode != attached {
            // Frames of the other mode: the deadline follows their period. The guard must go
            // before the listener can be attached again.
            drop(frame_guard);
            frame_guard = ws
                .attach_deadline(ports.frames.listener(), Duration::from_nanos(state.deadline_ns()))
                .map_err(|e| LoopError::Runtime(anyhow!("re-attaching camera/frames: {e:?}")))?;
            attached = state.mode;
        }
    }
}

/// The same work without a WaitSet: poll frames and commands, the deadline and heartbeat by
/// the clock; returns on SIGTERM or SIGINT.
fn spin_loop(node: &iceoryx2::node::Node<Svc>, ports: &Ports, state: &mut State) {
    let mut next_signal_check_ns = 0;
    loop {
        state.health.health.loops += 1;
        state.on_commands(ports);
        let now = now_ns();
        if !state.on_frames(ports) && now.saturating_sub(state.last_frame_taken_ns) > state.deadline_ns() {
            state.on_deadline_missed();
        }
        state.health.tick(now);
        if now >= next_signal_check_ns {
            if node.wait(Duration::ZERO).is_err() {
                return;
            }
            // Nobody waits on the listeners here; their wake-ups are only discarded.
            ports.frames.drain_events();
            ports.cmds.drain_events();
            next_signal_check_ns = now + SPIN_SIGNAL_CHECK_NS;
        }
        std::hint::spin_loop();
    }
}

impl State {
    /// The frames' deadline in the current mode, ns (at least 1 µs).
    fn deadline_ns(&self) -> u64 {
        ((self.deadline_periods * self.period_ns[mode_index(self.mode)] as f64) as u64).max(1_000)
    }

    /// Counts a frame error; publishes its message unless one was published within
    /// [`ERROR_REPORT_NS`].
    fn error(&mut self, now: u64, msg: impl Display) {
        if now >= self.next_error_ns {
            self.health.error(now, &msg.to_string());
            self.next_error_ns = now + ERROR_REPORT_NS;
        } else {
            self.health.health.errors += 1;
        }
    }

    fn on_commands(&mut self, ports: &Ports) {
        loop {
            let cmd = match ports.cmds.recv() {
                Ok(Some(c)) => c,
                Ok(None) => return,
                Err(e) => return self.error(now_ns(), format_args!("vision/cmd: {e:#}")),
            };
            if cmd.instance != u32::MAX && cmd.instance != self.id {
                continue;
            }
            let now = now_ns();
            match self.worker.set_algorithm(cmd.algorithm) {
                Ok(_) => {
                    self.health.health.mode = cmd.algorithm;
                    self.health.health.last_command_seq = cmd.seq;
                    // Published at once: the acknowledgement is what the sender waits for.
                    self.health.publish(now);
                }
                Err(e) => self.error(now, format_args!("vision/cmd {}: {e}", cmd.seq)),
            }
        }
    }

    /// One missed deadline per silence: the WaitSet reports the deadline again every
    /// deadline period while no frame comes, and the spin loop would see it on every pass;
    /// only the first report of a silence counts, the next frame ends it. Before the first
    /// frame nothing is counted: the camera has not started yet, which is no miss.
    fn on_deadline_missed(&mut self) {
        if self.silent {
            return;
        }
        let now = now_ns();
        if self.last_seq.is_some() {
            self.silent = true;
            self.health.health.deadline_misses += 1;
        }
        self.health.set_state(now, process_state::WAITING);
    }

    /// Measures every pending frame, oldest first, and publishes a set for each; returns
    /// whether there was one.
    fn on_frames(&mut self, ports: &Ports) -> bool {
        let mut any = false;
        loop {
            match ports.frames.recv() {
                Ok(Some(sample)) => {
                    any = true;
                    self.on_frame(ports, sample, now_ns());
                }
                Ok(None) => break,
                Err(e) => {
                    self.error(now_ns(), format_args!("{e:#}"));
                    break;
                }
            }
        }
        any
    }

    /// One frame: measured, stamped and published.
    fn on_frame(&mut self, ports: &Ports, sample: ipc::FrameSample, t_taken_ns: u64) {
        let prev_published_ns = self.last_frame_published_ns;
        let header = *sample.user_header();
        if self.slot > 0 && header.mode == FrameMode::Vga as u32 {
            // Full frames (calibration and homing: 1.5 ms each here, 10 ms apart) are
            // measured by instance 0 (or the one swapped in for it) alone: a second measuring them doubles the load on
            // the cores homing's timing depends on, and homing bridges a restart of
            // instance 0 (300 ms blind). The standby is for the 1 kHz loop.
            drop(sample);
            self.last_seq = Some(header.seq);
            self.last_frame_published_ns = Some(header.t_published_ns);
            self.last_frame_taken_ns = t_taken_ns;
            self.mode = FrameMode::Vga;
            return;
        }
        let t_start_ns = now_ns();
        let result = self.worker.process(&header, sample.payload(), &mut self.set);
        let t_done_ns = now_ns();
        // Back to the camera's pool before anything else.
        drop(sample);

        let h = &mut self.health.health;
        // The gap in sequence numbers covers the frames the camera lost and those the
        // subscriber's buffer dropped (a camera that restarted its numbering has none).
        h.lost += match self.last_seq {
            Some(last) if header.seq > last => header.seq - last - 1,
            _ => 0,
        };
        self.last_seq = Some(header.seq);
        self.last_frame_published_ns = Some(header.t_published_ns);
        self.last_frame_taken_ns = t_taken_ns;
        let mode = frame_mode(header.mode);
        let switched = mode.is_some_and(|m| m != self.mode);
        if let Some(m) = mode {
            self.mode = m;
        }
        // Late input: the camera published it more than 1.5 periods after the frame before
        // (not judged across a mode switch, where the gap is the switch's).
        let period = self.period_ns[mode_index(self.mode)];
        if !switched && prev_published_ns.is_some_and(|p| header.t_published_ns > p + period + period / 2) {
            self.set.flags |= centre_flags::LATE_INPUT;
        }
        self.set.t_frame_received_ns = t_taken_ns;
        self.set.processing_ns = (t_done_ns - t_start_ns).min(u32::MAX as u64) as u32;
        self.set.instance = self.id;
        // The bookkeeping before the send, so that after it this process only goes back to
        // its wait and leaves the core to the reader it woke.
        self.health.latency.record_between(header.t_published_ns, t_taken_ns);
        if result.is_ok() {
            self.health.processing.record(t_done_ns - t_start_ns);
        }
        self.silent = false;
        self.health.set_state(t_done_ns, process_state::RUNNING);
        self.set.t_published_ns = now_ns();
        if header.t_published_ns != 0
            && self.set.t_published_ns.saturating_sub(header.t_published_ns) > self.late_after_ns
        {
            self.health.health.late += 1;
        }
        match ports.centres.send(self.set) {
            Ok(()) => self.health.health.items += 1,
            Err(e) => self.error(now_ns(), format_args!("vision/centres: {e:#}")),
        }
        if let Err(e) = result {
            self.error(t_done_ns, e);
        }
    }
}
