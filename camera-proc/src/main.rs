//! `camera-proc`: takes frames at a fixed rate from its source, stamps them and publishes
//! them zero-copy on `camera/frames` (loan shared memory, render in place, send).
//!
//! The frame clock is absolute (slot k ends at t0 + k·period, slept to with
//! `clock_nanosleep(TIMER_ABSTIME)`), so late wake-ups do not accumulate drift; slots
//! passed unseen are lost and counted, frames published after the tolerance are late and
//! counted (`health`). Modes switch on `camera/cmd`: the ROI at 1 kHz for servoing, the
//! full frame at up to 200 fps for calibration and homing.

use anyhow::{bail, Context, Result};
use camera_proc::schedule::Schedule;
use camera_proc::source::{Exposure, FrameSource, SimSource, Window};
use clap::Parser;
use servo_runtime::config::{CameraMode, Config};
use servo_runtime::health::Reporter;
use servo_runtime::ipc::{self, FrameOutlet, Inlet, Outlet};
use servo_runtime::rt;
use servo_runtime::{now_ns, sleep_until_ns};
use shm_schema::{
    process_kind, process_state, service, CameraCommand, FrameHeader, FrameMode, StageTruth, ViewTruth,
    DEFAULT_INSTANCE,
};
use std::path::PathBuf;
use std::process::ExitCode;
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
    /// Frame source (overrides camera.source): sim.
    #[arg(long)]
    source: Option<String>,
    /// Stop after this many frames (0 = until SIGTERM).
    #[arg(long, default_value_t = 0)]
    frames: u64,
}

/// The stage truth is stale (sim-proc gone) beyond this: no frame can be rendered.
const TRUTH_STALE_NS: u64 = 20_000_000;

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

fn run(cli: &Cli) -> Result<()> {
    let config = Config::load(cli.config.as_deref())?;
    let source_name = cli.source.clone().unwrap_or_else(|| config.camera.source.clone());
    if source_name != "sim" {
        bail!("source {source_name:?} is not in this build (sim)");
    }
    let rt = rt::apply_configured(&config, config.cores.camera, "camera-proc");
    let instance = &cli.instance;
    let node = ipc::node(instance, "camera-proc")?;
    let frames = FrameOutlet::new(&node, instance)?;
    let truth_out = Outlet::<ViewTruth>::new(&node, instance, service::FRAME_TRUTH)?;
    let truth_in = Inlet::<StageTruth>::new(&node, instance, service::SIM_TRUTH)?;
    let cmd_in = Inlet::<CameraCommand>::new(&node, instance, service::CAMERA_CMD)?;
    let mut health = Reporter::new(&node, instance, process_kind::CAMERA, 0, rt.core_i32())?;

    let scene = config.sim.scene.scene(config.sim.seed);
    let mut source = SimSource::new(
        scene,
        config.sim.scene.angle_deg.to_radians(),
        config.sim.seed ^ 0xca3e_0000,
    );
    let exposure_ns = (config.camera.exposure_us * 1e3).round() as u64;
    let late_after_ns = (config.camera.late_after_us * 1e3).round() as u64;
    let mut window = window_of(&config, config.camera.mode);
    let mut period_ns = config.frame_period_ns(config.camera.mode);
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

    let mut schedule = Schedule::new(now_ns(), period_ns, exposure_ns, late_after_ns);
    // Frame sequence numbers run on across mode switches: seq = base + slot index.
    let mut seq_base = 0u64;
    let (mut lost_before, mut late_before) = (0u64, 0u64);
    let mut published = 0u64;
    loop {
        sleep_until_ns(schedule.next_end_ns());
        if node.wait(Duration::ZERO).is_err() {
            break;
        }
        let now = now_ns();
        let slot = schedule.take(now);
        truth_in.drain(|s| {
            // A restarted sim-proc starts its own clock of samples over.
            if source.truth.newest().is_some_and(|n| s.seq < n.seq) {
                source.truth.clear();
            }
            source.truth.push(s)
        })?;
        cmd_in.drain_events();
        let mut switched = false;
        while let Some(c) = cmd_in.recv()? {
            if c.seq <= health.health.last_command_seq {
                continue; // the history sample of a command already applied
            }
            health.health.last_command_seq = c.seq;
            match commanded(&config, &c) {
                Ok((w, p)) => {
                    window = w;
                    period_ns = p;
                    switched = true;
                }
                Err(e) => health.error(now, &format!("{e:#}")),
            }
        }
        if switched {
            lost_before += schedule.lost;
            late_before += schedule.late;
            seq_base += slot.index;
            schedule = Schedule::new(now_ns(), period_ns, exposure_ns, late_after_ns);
            health.health.mode = window.mode as u8;
            health.publish(now);
            continue;
        }
        let exposure = Exposure {
            seq: seq_base + slot.index,
            t_start_ns: slot.t_start_ns,
            t_mid_ns: slot.t_mid_ns,
            t_end_ns: slot.t_end_ns,
        };
        let stale = source
            .truth
            .newest()
            .is_none_or(|n| slot.t_end_ns > n.t_ns + TRUTH_STALE_NS);
        if stale {
            schedule.failed(&slot);
            if health.health.state != process_state::WAITING {
                health.error(now, "no stage truth for 20 ms: frames are not taken");
            }
            health.set_state(now, process_state::WAITING);
        } else {
            let t_render = now_ns();
            let mut sample = frames.loan(window.bytes())?;
            match source.capture(&window, &exposure, sample.payload_mut()) {
                Ok(vt) => {
                    let t_rendered = now_ns();
                    health.processing.record(t_rendered - t_render);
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
                        exposure_ns: exposure_ns as u32,
                    };
                    frames.send(sample).context("publishing a frame")?;
                    schedule.published(&slot, t_published_ns);
                    health.latency.record_between(exposure.t_mid_ns, t_published_ns);
                    if let Some(vt) = vt {
                        truth_out.send(vt)?;
                    }
                    published += 1;
                    health.set_state(now, process_state::RUNNING);
                }
                Err(e) => {
                    schedule.failed(&slot);
                    health.error(now, &e.to_string());
                }
            }
        }
        health.health.loops += 1;
        health.health.items = published;
        health.health.lost = lost_before + schedule.lost;
        health.health.late = late_before + schedule.late;
        health.tick(now_ns());
        if cli.frames > 0 && published >= cli.frames {
            break;
        }
    }
    stop(&mut health)
}

fn stop(health: &mut Reporter) -> Result<()> {
    health.health.state = process_state::STOPPING;
    health.publish(now_ns());
    Ok(())
}
