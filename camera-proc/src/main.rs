//! `camera-proc`: takes frames at a fixed rate from its source, stamps them and publishes
//! them zero-copy on `camera/frames` (loan shared memory, render in place, send).
//!
//! The frame clock is absolute (slot k ends at t0 + k·period, slept to with
//! `clock_nanosleep(TIMER_ABSTIME)`), so late wake-ups do not accumulate drift; slots
//! passed unseen are lost and counted, frames published after the tolerance are late and
//! counted (`health`). Modes switch on `camera/cmd`: the ROI at 1 kHz for servoing, the
//! full frame at up to 200 fps for calibration and homing.
//!
//! The clock runs on every core of `cores.camera` (one thread each, [`clock`]): the first
//! thread awake after a slot ends takes the camera and the frame, so one core held off by
//! the machine does not delay it. The ports are iceoryx2's thread-safe variant for that.

#[cfg(feature = "gige")]
mod aravis_source;

use anyhow::{anyhow, bail, Context, Result};
use camera_proc::replay::Replay;
use camera_proc::schedule::Schedule;
use camera_proc::source::{Exposure, FrameSource, SimSource, Window};
use camera_proc::truth;
use clap::Parser;
use iceoryx2::node::Node;
use servo_runtime::clock::next_on_grid_ns;
use servo_runtime::config::{CameraMode, Config};
use servo_runtime::health::Reporter;
use servo_runtime::ipc::{self, FrameOutlet, Inlet, Outlet, SvcThreads};
use servo_runtime::rt;
use servo_runtime::{now_ns, sleep_until_ns};
use shm_schema::{
    process_kind, process_state, service, CameraCommand, FrameHeader, FrameMode, StageTruth, ViewTruth,
    DEFAULT_INSTANCE,
};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, TryLockError};
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "camera-proc",
    version,
    about = "The camera: frames from a source onto camera/frames"
)]
struct Cli {
    /// Instance: all services live under servo/<instance>/.
    #[arg(long, default_value = DEFAULT_INSTANCE)]
    instance: String,
    /// Configuration (TOML), merged over the embedded default.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Frame source (overrides camera.source): sim, replay (with --recording), or aravis
    /// (a GigE Vision camera; built with the `gige` feature).
    #[arg(long)]
    source: Option<String>,
    /// The recording the replay source plays (`servo record`; docs/recording.md).
    #[arg(long, value_name = "FILE")]
    recording: Option<PathBuf>,
    /// The replay's speed: 1 on the recorded schedule, 2 twice as fast.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Stop after this many frames (0 = until SIGTERM).
    #[arg(long, default_value_t = 0)]
    frames: u64,
    /// The `aravis` source's camera: its id, serial number or IP address (overrides
    /// camera.gige.device).
    #[arg(long, value_name = "ADDRESS")]
    device: Option<String>,
    /// The `aravis` source: at the end, write what the stream delivered as JSON
    /// ({"received", "incomplete", "id_gaps", "fps", "interval_us": {"p50", "p99", "max"}}).
    #[arg(long, value_name = "FILE")]
    stats_json: Option<PathBuf>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("camera-proc: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn window_of(config: &Config, mode: CameraMode) -> Window {
    match mode {
        CameraMode::Vga => Window::full(),
        CameraMode::Roi => Window {
            mode: FrameMode::Roi,
            width: config.camera.roi_size[0],
            height: config.camera.roi_size[1],
            offset_x: config.camera.roi_offset[0],
            offset_y: config.camera.roi_offset[1],
        },
    }
}

/// The window and rate a command asks for, `None` if it is not valid (reported).
fn commanded(config: &Config, c: &CameraCommand) -> Result<(Window, u64)> {
    let (mode, default_fps, max_fps) = match c.mode {
        m if m == FrameMode::Roi as u32 => (CameraMode::Roi, config.camera.roi_fps, 20_000.0),
        m if m == FrameMode::Vga as u32 => (CameraMode::Vga, config.camera.vga_fps, 200.0),
        m => bail!("camera/cmd {}: unknown mode {m}", c.seq),
    };
    let mut w = window_of(config, mode);
    if mode == CameraMode::Roi && c.width > 0 && c.height > 0 {
        w.width = c.width;
        w.height = c.height;
        w.offset_x = c.offset_x;
        w.offset_y = c.offset_y;
    }
    if w.offset_x < 0 || w.offset_y < 0 || w.offset_x as u32 + w.width > 659 || w.offset_y as u32 + w.height > 493 {
        bail!(
            "camera/cmd {}: window {}×{} at ({}, {}) is not on the 659 × 493 sensor",
            c.seq,
            w.width,
            w.height,
            w.offset_x,
            w.offset_y
        );
    }
    let fps = if c.fps > 0.0 { c.fps as f64 } else { default_fps };
    if fps > max_fps {
        bail!("camera/cmd {}: {fps} fps is beyond the mode's {max_fps}", c.seq);
    }
    let period = (1e9 / fps).round() as u64;
    if (config.camera.exposure_us * 1e3) as u64 > period {
        bail!("camera/cmd {}: the exposure does not fit a {fps} fps period", c.seq);
    }
    Ok((w, period))
}

/// The commands that have come on `camera/cmd`, each acknowledged in the heartbeat
/// (`last_command_seq`); the last valid one's window and period (an invalid one is
/// reported).
fn take_commands<S: iceoryx2::service::Service>(
    config: &Config,
    cmd_in: &Inlet<CameraCommand, S>,
    health: &mut Reporter<S>,
    now: u64,
) -> Result<Option<(Window, u64)>> {
    let mut switched = None;
    while let Some(c) = cmd_in.recv()? {
        if c.seq <= health.health.last_command_seq {
            continue; // the history sample of a command already applied
        }
        health.health.last_command_seq = c.seq;
        match commanded(config, &c) {
            Ok(x) => switched = Some(x),
            Err(e) => health.error(now, &format!("{e:#}")),
        }
    }
    Ok(switched)
}

/// A schedule whose first exposure ends at the first grid point after `now_ns`
/// (`camera.phase_us` past a multiple of the period).
fn schedule_from(config: &Config, now_ns: u64, period_ns: u64, exposure_ns: u64, late_after_ns: u64) -> Schedule {
    let phase_ns = (config.camera.phase_us.max(0.0) * 1e3).round() as u64;
    let first_end = next_on_grid_ns(now_ns, period_ns, phase_ns);
    // Slot k ends at t0 + k·period, the first one taken being k = 1.
    Schedule::new(
        first_end.saturating_sub(period_ns),
        period_ns,
        exposure_ns,
        late_after_ns,
    )
}

/// The camera's whole state: one frame clock at a time steps it (under the mutex).
struct Camera {
    config: Config,
    /// Stop after this many frames (0 = until SIGTERM).
    frame_limit: u64,
    node: Node<SvcThreads>,
    frames: FrameOutlet<SvcThreads>,
    truth_out: Outlet<ViewTruth, SvcThreads>,
    truth_in: Inlet<StageTruth, SvcThreads>,
    cmd_in: Inlet<CameraCommand, SvcThreads>,
    health: Reporter<SvcThreads>,
    source: SimSource,
    exposure_ns: u64,
    late_after_ns: u64,
    window: Window,
    schedule: Schedule,
    /// Frame sequence numbers run on across mode switches: seq = base + slot index.
    seq_base: u64,
    lost_before: u64,
    late_before: u64,
    published: u64,
    /// Frames each clock took.
    by_clock: Vec<u64>,
}

/// What a step leaves to the clocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Flow {
    Continue,
    Stop,
}

impl Camera {
    /// The stage truth samples that have come.
    fn take_truth(&mut self) -> Result<()> {
        let truth = &mut self.source.truth;
        self.truth_in.drain(|s| truth.take(s))?;
        Ok(())
    }

    /// One slot: called by `clock` once the schedule's next slot has ended.
    fn step(&mut self, clock: usize) -> Result<Flow> {
        if self.node.wait(Duration::ZERO).is_err() || (self.frame_limit > 0 && self.published >= self.frame_limit) {
            return Ok(Flow::Stop);
        }
        let now = now_ns();
        let slot = self.schedule.take(now);
        self.take_truth()?;
        // The truth of the exposure first: a world running late is waited for (the frame
        // goes out late, as a frame does whose transfer was held up), never extrapolated.
        let fresh = |c: &Self| c.source.truth.reaches(slot.t_end_ns, truth::FRESH_NS);
        while !fresh(self) && now_ns() < now + truth::WAIT_NS {
            if self.node.wait(Duration::from_micros(100)).is_err() {
                return Ok(Flow::Stop);
            }
            self.take_truth()?;
        }
        self.cmd_in.drain_events();
        // The heartbeat (about every 100 ms) before the frame, not between its send and the
        // sleep: the percentiles it computes would hold up the vision-proc it woke.
        self.health.tick(now);
        if let Some((w, period_ns)) = take_commands(&self.config, &self.cmd_in, &mut self.health, now)? {
            self.window = w;
            self.lost_before += self.schedule.lost;
            self.late_before += self.schedule.late;
            self.seq_base += slot.index;
            self.schedule = schedule_from(&self.config, now_ns(), period_ns, self.exposure_ns, self.late_after_ns);
            self.health.health.mode = w.mode as u8;
            self.health.publish(now);
            return Ok(Flow::Continue);
        }
        let exposure = Exposure {
            seq: self.seq_base + slot.index,
            t_start_ns: slot.t_start_ns,
            t_mid_ns: slot.t_mid_ns,
            t_end_ns: slot.t_end_ns,
        };
        if !fresh(self) {
            self.schedule.failed(&slot);
            if self.health.health.state != process_state::WAITING {
                self.health.error(
                    now,
                    "no stage truth for the exposure within 20 ms: frames are not taken",
                );
            }
            self.health.set_state(now, process_state::WAITING);
        } else {
            let t_render = now_ns();
            let window = self.window;
            let mut sample = self.frames.loan(window.bytes())?;
            match self.source.capture(&window, &exposure, sample.payload_mut()) {
                Ok(vt) => {
                    self.health.processing.record(now_ns() - t_render);
                    // The frame's truth goes first: its reader (servo) is not on the
                    // frame's path, and after the frame is sent this process does nothing
                    // but sleep, leaving its core to the vision-proc it just woke.
                    if let Some(vt) = vt {
                        self.truth_out.send(vt)?;
                    }
                    self.published += 1;
                    self.by_clock[clock] += 1;
                    self.health.set_state(now, process_state::RUNNING);
                    let t_published_ns = now_ns();
                    *sample.user_header_mut() = FrameHeader {
                        seq: exposure.seq,
                        t_exposure_ns: exposure.t_mid_ns,
                        t_published_ns,
                        width: window.width,
                        height: window.height,
                        offset_x: window.offset_x,
                        offset_y: window.offset_y,
                        mode: window.mode as u32,
                        exposure_ns: self.exposure_ns as u32,
                    };
                    self.frames.send(sample).context("publishing a frame")?;
                    self.schedule.published(&slot, t_published_ns);
                    self.health.latency.record_between(exposure.t_mid_ns, t_published_ns);
                }
                Err(e) => {
                    self.schedule.failed(&slot);
                    self.health.error(now, &e.to_string());
                }
            }
        }
        let h = &mut self.health.health;
        h.loops += 1;
        h.items = self.published;
        h.lost = self.lost_before + self.schedule.lost;
        h.late = self.late_before + self.schedule.late;
        Ok(if self.frame_limit > 0 && self.published >= self.frame_limit {
            Flow::Stop
        } else {
            Flow::Continue
        })
    }
}

/// What the frame clocks share besides the camera.
struct Clocks {
    camera: Mutex<Camera>,
    /// When the schedule's next slot ends, ns (the clocks sleep until then).
    next_end_ns: AtomicU64,
    period_ns: AtomicU64,
    stop: AtomicBool,
}

/// A frame clock: sleeps until the next slot ends and, unless another clock is already on
/// it, takes the frame. With clocks on two cores, a core the machine holds off (a
/// hypervisor descheduling its vCPU, a kernel thread that does not yield) no longer delays
/// the frame: the other clock takes it, as a real camera's sensor exposes on its own clock
/// whatever the host does.
fn clock(clocks: &Clocks, index: usize) -> Result<()> {
    while !clocks.stop.load(Ordering::Acquire) {
        let due = clocks.next_end_ns.load(Ordering::Acquire);
        sleep_until_ns(due);
        if clocks.stop.load(Ordering::Acquire) {
            break;
        }
        let mut camera = match clocks.camera.try_lock() {
            Ok(c) => c,
            // The other clock is taking this slot's frame: wait for the next one (a period
            // from now if that one is held off past it, so that this clock never spins).
            Err(TryLockError::WouldBlock) => {
                sleep_until_ns(due.max(now_ns()) + clocks.period_ns.load(Ordering::Acquire));
                continue;
            }
            Err(TryLockError::Poisoned(_)) => {
                clocks.stop.store(true, Ordering::Release);
                bail!("the other frame clock panicked");
            }
        };
        if now_ns() < camera.schedule.next_end_ns() {
            continue; // the other clock took it while this one woke
        }
        let flow = camera.step(index);
        clocks
            .next_end_ns
            .store(camera.schedule.next_end_ns(), Ordering::Release);
        clocks.period_ns.store(camera.schedule.period_ns(), Ordering::Release);
        if !matches!(flow, Ok(Flow::Continue)) {
            // Before the camera is let go: no other clock takes one more frame.
            clocks.stop.store(true, Ordering::Release);
        }
        drop(camera);
        match flow {
            Ok(Flow::Continue) => {}
            Ok(Flow::Stop) => break,
            Err(e) => {
                clocks.stop.store(true, Ordering::Release);
                return Err(e);
            }
        }
    }
    clocks.stop.store(true, Ordering::Release);
    Ok(())
}

fn run(cli: &Cli) -> Result<()> {
    let config = Config::load(cli.config.as_deref())?;
    let seq_base = now_ns() / config.frame_period_ns(CameraMode::Roi).max(1);
    let source_name = cli.source.clone().unwrap_or_else(|| config.camera.source.clone());
    if source_name == "replay" {
        return run_replay(cli, &config);
    }
    // "gige-sim": the simulated GigE camera that servo hosts (gige-sim), at
    // camera.gige.sim_address, taken as any GigE Vision camera.
    if source_name == "aravis" || source_name == "gige-sim" {
        #[cfg(feature = "gige")]
        return aravis_source::run_aravis(cli, &config, source_name == "gige-sim");
        #[cfg(not(feature = "gige"))]
        bail!(
            "source \"aravis\" needs camera-proc built with the gige feature \
             (cargo build --release --workspace --features camera-proc/gige; Debian: libaravis-dev libusb-1.0-0-dev pkg-config)"
        );
    }
    if source_name != "sim" {
        bail!("source {source_name:?} is not a source (sim, replay, aravis, gige-sim)");
    }
    // One frame clock per configured core (one unpinned clock when none is).
    let cores: Vec<Option<usize>> = if config.cores.camera.is_empty() {
        vec![None]
    } else {
        config.cores.camera.iter().map(|&c| Some(c)).collect()
    };
    let rt = rt::apply_configured(&config, cores[0], "camera-proc");
    let instance = &cli.instance;
    let node = ipc::node_of::<SvcThreads>(instance, "camera-proc")?;
    let frames = FrameOutlet::new(&node, instance)?;
    let truth_out = Outlet::new(&node, instance, service::FRAME_TRUTH)?;
    let truth_in = Inlet::new(&node, instance, service::SIM_TRUTH)?;
    let cmd_in = Inlet::new(&node, instance, service::CAMERA_CMD)?;
    let mut health = Reporter::new(&node, instance, process_kind::CAMERA, 0, rt.core_i32())?;

    let scene = config.sim.world_scene();
    let mut source = SimSource::new(scene, config.sim.rotation_rad(), config.sim.seed ^ 0xca3e_0000);
    let exposure_ns = (config.camera.exposure_us * 1e3).round() as u64;
    let late_after_ns = (config.camera.late_after_us * 1e3).round() as u64;
    let window = window_of(&config, config.camera.mode);
    let period_ns = config.frame_period_ns(config.camera.mode);
    health.health.mode = window.mode as u8;

    // No frame before the world exists: wait for the first stage truth.
    health.set_state(now_ns(), process_state::WAITING);
    while source.truth.is_empty() {
        if node.wait(Duration::from_millis(1)).is_err() {
            return stop(&mut health);
        }
        truth_in.drain(|s| source.truth.push(s))?;
        health.tick(now_ns());
    }
    health.set_state(now_ns(), process_state::RUNNING);

    let schedule = schedule_from(&config, now_ns(), period_ns, exposure_ns, late_after_ns);
    let clock_config = config.clone();
    let clocks = Clocks {
        next_end_ns: AtomicU64::new(schedule.next_end_ns()),
        period_ns: AtomicU64::new(period_ns),
        stop: AtomicBool::new(false),
        camera: Mutex::new(Camera {
            config,
            frame_limit: cli.frames,
            node,
            frames,
            truth_out,
            truth_in,
            cmd_in,
            health,
            source,
            exposure_ns,
            late_after_ns,
            window,
            schedule,
            // Numbers run on from the clock in ROI periods (the fastest mode), so those
            // of a restarted camera-proc follow its predecessor's, a subscriber's "newer
            // than the last" holds across the restart, and the gap is the frames not
            // taken meanwhile.
            seq_base,
            lost_before: 0,
            late_before: 0,
            published: 0,
            by_clock: vec![0; cores.len()],
        }),
    };
    let result = std::thread::scope(|scope| {
        let others: Vec<_> = cores
            .iter()
            .enumerate()
            .skip(1)
            .map(|(i, &core)| {
                let clocks = &clocks;
                let config = &clock_config;
                scope.spawn(move || {
                    // Not clock 0's core, which this thread inherited: its own, or any.
                    rt::unpin_current();
                    rt::apply_configured(config, core, &format!("camera-proc (frame clock {i})"));
                    clock(clocks, i)
                })
            })
            .collect();
        let mut result = clock(&clocks, 0);
        for t in others {
            let r = t.join().unwrap_or_else(|_| Err(anyhow!("a frame clock panicked")));
            result = result.and(r);
        }
        result
    });
    let mut camera = clocks
        .camera
        .into_inner()
        .map_err(|_| anyhow!("a frame clock panicked"))?;
    if camera.by_clock.len() > 1 {
        let taken: Vec<String> = cores
            .iter()
            .zip(&camera.by_clock)
            .map(|(c, n)| format!("{n} on core {}", c.map_or("-".into(), |c| c.to_string())))
            .collect();
        eprintln!("camera-proc: frames taken by the frame clocks: {}", taken.join(", "));
    }
    result?;
    stop(&mut camera.health)
}

/// The `replay` source: the recording's frames on its schedule (scaled by `--speed`), each
/// with its recorded truth; `camera/cmd` is not followed (the frames' modes and windows are
/// the recorded ones). Ends at the recording's end.
fn run_replay(cli: &Cli, config: &Config) -> Result<()> {
    let path = cli
        .recording
        .as_ref()
        .ok_or_else(|| anyhow!("--source replay needs --recording FILE"))?;
    if !(cli.speed.is_finite() && cli.speed > 0.0) {
        bail!("--speed {}: must be > 0", cli.speed);
    }
    let rt = rt::apply_configured(config, config.cores.camera.first().copied(), "camera-proc");
    let instance = &cli.instance;
    let node = ipc::node_of::<SvcThreads>(instance, "camera-proc")?;
    let frames = FrameOutlet::new(&node, instance)?;
    let truth_out: Outlet<ViewTruth, SvcThreads> = Outlet::new(&node, instance, service::FRAME_TRUTH)?;
    let mut health = Reporter::new(&node, instance, process_kind::CAMERA, 0, rt.core_i32())?;
    let late_after_ns = (config.camera.late_after_us * 1e3).round() as u64;
    // Running from here: the first pass over a large file keeps the heartbeat going.
    health.set_state(now_ns(), process_state::RUNNING);
    let mut replay = Replay::open_with(path, cli.speed, || health.tick(now_ns()))?;
    // Vision has started before the camera (servo's order): the first frame 20 ms on.
    let start = now_ns() + 20_000_000;
    let (mut published, mut late) = (0u64, 0u64);
    while let Some(f) = replay.next_frame()? {
        if cli.frames > 0 && published >= cli.frames {
            break;
        }
        let due = start + f.due_ns;
        loop {
            let now = now_ns();
            if node.wait(Duration::ZERO).is_err() {
                return stop(&mut health);
            }
            if now >= due {
                break;
            }
            health.tick(now);
            sleep_until_ns(due.min(now + 50_000_000));
        }
        let exposure = start + f.header.t_exposure_ns;
        if let Some(t) = f.truth {
            truth_out.send(ViewTruth {
                t_exposure_ns: exposure,
                ..t
            })?;
        }
        let mut sample = frames.loan(f.pixels.len())?;
        sample.payload_mut().copy_from_slice(&f.pixels);
        let t_published_ns = now_ns();
        *sample.user_header_mut() = FrameHeader {
            t_exposure_ns: exposure,
            t_published_ns,
            ..f.header
        };
        frames.send(sample).context("publishing a frame")?;
        health.latency.record_between(exposure, t_published_ns);
        published += 1;
        late += u64::from(t_published_ns > due + late_after_ns);
        let h = &mut health.health;
        h.loops += 1;
        h.items = published;
        h.late = late;
        h.mode = f.header.mode as u8;
        // Also when frames come back to back (a high --speed): about every 100 ms.
        health.tick(t_published_ns);
    }
    eprintln!(
        "camera-proc: replayed {published} frames of {} ({} late, {} records not whole frames)",
        path.display(),
        late,
        replay.bad_frames
    );
    stop(&mut health)
}

fn stop(health: &mut Reporter<SvcThreads>) -> Result<()> {
    health.health.state = process_state::STOPPING;
    health.publish(now_ns());
    Ok(())
}
