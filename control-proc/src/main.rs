//! `control-proc`: closes the loop on vision. Each centre set on `vision/centres` corrects
//! the estimate and sends a force command on `motor/command` and the estimate on
//! `control/state`; a frame period and a half without a set is a missed frame (blind: the
//! command follows from the prediction). With `control.home.enabled` (the default) it
//! first asks the camera for full frames on `camera/cmd`, calibrates and homes on them,
//! and switches the camera to the ROI that homing chose; the job starts on its first ROI
//! frame. Before the first set nothing is commanded (the drive holds the stage itself).

use anyhow::{anyhow, Result};
use clap::Parser;
use control_proc::controller::config_of;
use control_proc::job::config_of as job_config_of;
use control_proc::{Controller, Geometry};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use servo_runtime::config::{CameraMode, Config};
use servo_runtime::health::{self, Reporter};
use servo_runtime::ipc::{self, Inlet, Outlet, Svc};
use servo_runtime::{now_ns, rt};
use shm_schema::{
    control_mode, process_kind, process_state, service, CameraCommand, CentreSet, ControlState, MotorCommand,
    DEFAULT_INSTANCE,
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

fn run(cli: &Cli) -> Result<()> {
    let config = Config::load(cli.config.as_deref())?;
    let ccfg = config_of(&config.control).map_err(|e| anyhow!(e))?;
    let job = job_config_of(&config.job).map_err(|e| anyhow!(e))?;
    let period_ns = config.frame_period_ns(CameraMode::Roi);
    let mut control = Controller::new(ccfg, Geometry::default(), &job, period_ns).map_err(|e| anyhow!("job: {e}"))?;
    let first_camera = control.with_homing(config.frame_period_ns(CameraMode::Vga));
    let rt = rt::apply_configured(&config, None, "control-proc");
    let instance = &cli.instance;
    let node = ipc::node(instance, "control-proc")?;
    let centres = Inlet::<CentreSet>::new(&node, instance, service::CENTRES)?;
    let commands = Outlet::<MotorCommand>::new(&node, instance, service::MOTOR_COMMAND)?;
    let states = Outlet::<ControlState>::new(&node, instance, service::CONTROL_STATE)?;
    let camera = Outlet::<CameraCommand>::new(&node, instance, service::CAMERA_CMD)?;
    if let Some(c) = first_camera {
        // Kept as the service's history: the camera takes it when it starts.
        camera.send(c)?;
    }
    let mut health = Reporter::new(&node, instance, process_kind::CONTROL, 0, rt.core_i32())?;
    health.set_state(now_ns(), process_state::WAITING);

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
    let mut last_seq = 0u64;
    let send = |out: control_proc::Output, control: &Controller, health: &mut Reporter, t_in: u64| -> Result<()> {
        let mut state = out.state;
        state.t_published_ns = now_ns();
        commands.send(out.command)?;
        states.send(state)?;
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
                    "control-proc: homed in {:.2} s, {} moves: the ROI at ({}, {}), the nine cups {:.2} px inside it; counted {:.0}, {:.0} µm from the first frame's upper-left cup",
                    h.time_s, h.moves, h.roi_offset[0], h.roi_offset[1], h.roi_margin_px, h.origin_shift_um[0], h.origin_shift_um[1]
                );
            }
        }
        health.health.mode = state.mode;
        health.health.last_command_seq = out.command.seq;
        Ok(())
    };
    loop {
        let mut missed = false;
        let r = ws.wait_and_process_once(|id| {
            if id.has_missed_deadline(&guard) {
                missed = true;
            }
            CallbackProgression::Continue
        });
        match r {
            Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => break,
            Ok(_) => {}
            Err(e) => return Err(anyhow!("waiting on vision/centres: {e:?}")),
        }
        health.health.loops += 1;
        let mut got = false;
        loop {
            while let Some(set) = centres.recv()? {
                // Several vision instances publish the same frame: the first set counts.
                if set.seq <= last_seq {
                    continue;
                }
                last_seq = set.seq;
                let now = now_ns();
                if !started {
                    control.start(now);
                    started = true;
                    health.set_state(now, process_state::RUNNING);
                }
                health.latency.record_between(set.t_exposure_ns, now);
                let out = control.on_centres(&set, now);
                send(out, &control, &mut health, now)?;
                got = true;
            }
            centres.drain_events();
            if !centres.has_samples() {
                break;
            }
        }
        if missed && !got && started {
            let now = now_ns();
            // Full frames come far apart: between them the loop runs on the prediction.
            if !control.homing() {
                health.health.late += 1;
            }
            let out = control.on_missed(now);
            send(out, &control, &mut health, now)?;
        }
        let now = now_ns();
        if now >= next_connect_ns {
            // The camera command is kept as history; a camera that has come since gets it
            // when the publisher next looks for subscribers.
            camera.update_connections()?;
            next_connect_ns = now + 20_000_000;
        }
        health.tick(now);
    }
    health.set_state(now_ns(), process_state::STOPPING);
    health.publish(now_ns());
    Ok(())
}
