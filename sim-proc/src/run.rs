//! `sim-proc run`: the stage in real time.
//!
//! Every tick (default 500 µs) the drive is advanced to the present and its true state is
//! published on `sim/truth`; camera-proc's `sim` source places each exposure from these
//! samples. Force commands on `motor/command` switch the drive to external mode, watched by
//! its watchdog (DESIGN.md §4); before any command the drive follows the configured
//! open-loop motion on its own encoder, so that vision sees moving frames before control
//! exists.

use anyhow::{anyhow, Result};
use camera_proc::truth::TruthHistory;
use clap::Args;
use serde::Deserialize;
use servo_runtime::clock::next_on_grid_ns;
use servo_runtime::config::Config;
use servo_runtime::health::Reporter;
use servo_runtime::ipc::{self, Inlet, Outlet};
use servo_runtime::rt;
use servo_runtime::sim_io::printhead_order;
use servo_runtime::{now_ns, sleep_until_ns};
use shm_schema::{
    process_kind, process_state, service, DropReport, FireCommand, MotorCommand, StageTruth, DEFAULT_INSTANCE,
};
use sim::printhead::{PrintWorld, Printhead};
use sim::stage::{Drive, Motion, StageConfig};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Instance: all services live under servo/<instance>/.
    #[arg(long, default_value = DEFAULT_INSTANCE)]
    instance: String,
    /// Configuration (TOML), merged over the embedded default.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Hold the stage where the run starts (`sim.start_um` with homing, else
    /// `control.start_um`) until motor commands come, instead of following `sim.motion`
    /// (`servo run` passes it for a print run).
    #[arg(long)]
    job_start: bool,
}

/// The true machine's stage and the motion sections of the configuration, typed:
/// `sim.stage` with the true mass (`sim.mass_scale` times the data sheet's) and the floor
/// vibration (`sim.vibration_um`, `sim.vibration_hz`).
pub fn stage_of(config: &Config) -> Result<(StageConfig, Motion)> {
    let stage = config.sim.true_stage()?;

    let motion = if config.sim.motion.is_empty() {
        Motion::default()
    } else {
        Motion::deserialize(toml::Value::Table(config.sim.motion.clone())).map_err(|e| anyhow!("sim.motion: {e}"))?
    };
    motion.validate().map_err(|e| anyhow!("sim.motion: {e}"))?;
    Ok((stage, motion))
}

pub fn run(args: &RunArgs) -> Result<()> {
    let config = Config::load(args.config.as_deref())?;
    let (stage, mut motion) = stage_of(&config)?;
    // The controller's calibrated nozzle offset (taken as exact) and the job's start.
    let control = control_proc::controller::config_of(&config.control).map_err(|e| anyhow!(e))?;
    if args.job_start {
        // Where the loader left the stage (control-proc homes from there), or, without
        // homing, the job's start; the drive holds it on its own until control-proc
        // commands.
        motion = Motion::Hold {
            at_um: if control.home.enabled {
                config.sim.start_um
            } else {
                control.start_um
            },
        };
    }
    let rt = rt::apply_configured(&config, config.cores.sim, "sim-proc");
    let instance = &args.instance;
    let node = ipc::node(instance, "sim-proc")?;
    let truth_out = Outlet::<StageTruth>::new(&node, instance, service::SIM_TRUTH)?;
    let commands = Inlet::<MotorCommand>::new(&node, instance, service::MOTOR_COMMAND)?;
    let fires = Inlet::<FireCommand>::new(&node, instance, service::PRINT_FIRE)?;
    let landed_out = Outlet::<DropReport>::new(&node, instance, service::SIM_LANDED)?;
    let mut health = Reporter::new(&node, instance, process_kind::SIM, 0, rt.core_i32())?;
    let mut world = PrintWorld::new(
        Printhead::new(config.sim.printhead, config.sim.seed),
        &config.sim.world_scene().substrate,
        config.sim.rotation_rad(),
        control.nozzle_from_view_um,
    );
    let mut history = TruthHistory::new();
    let mut landings = Vec::new();

    let tick_ns = (config.sim.tick_us * 1e3).round() as u64;
    let t0 = now_ns();
    let mut drive =
        Drive::new(stage, config.sim.seed, t0, motion.initial_um()).map_err(|e| anyhow!("sim.stage: {e}"))?;
    drive.follow(t0, motion).map_err(|e| anyhow!("sim.motion: {e}"))?;
    health.set_state(t0, process_state::RUNNING);
    let mut seq = 0u64;
    let mut last_command_seq = 0u64;
    let mut trips = 0u64;
    let watchdog_ms = stage.watchdog_ms;
    // Ticks on the monotonic clock's multiples of the tick, the grid camera-proc's frame
    // clock is phased against (`camera.phase_us`).
    let mut next = next_on_grid_ns(t0, tick_ns, 0);
    loop {
        sleep_until_ns(next);
        if node.wait(Duration::ZERO).is_err() {
            break;
        }
        let now = now_ns();
        health.latency.record_between(next, now);
        commands.drain_events();
        commands.drain(|c| {
            // Commands apply from their own time; one stamped in the future (another
            // clock) applies now.
            drive.command(c.t_ns.min(now), c.force_n);
            last_command_seq = c.seq;
        })?;
        drive.advance(now);
        let t = drive.truth();
        // The drive's fault output disables the printhead: nothing fires over a braking
        // stage, nor later on a fire planned before it braked (the fires that come while
        // it holds are dropped as they come, below).
        let holding = drive.watchdog_trip_ns().is_some();
        let tripped = drive.watchdog_trips() != trips;
        trips = drive.watchdog_trips();
        if tripped {
            // Worth a line each: the stage was braked under a job.
            let v = t.velocity_um_s[0].hypot(t.velocity_um_s[1]) * 1e-3;
            let msg = format!(
                "the drive's watchdog tripped (no motor command for {watchdog_ms} ms): braking from {v:.2} mm/s"
            );
            eprintln!("sim-proc: {msg}");
            health.error(now, &msg);
        }
        // The printhead: commands in, then the drops that have landed by now, judged at
        // the stage's true position when they landed.
        fires.drain_events();
        fires.drain(|f| {
            world.head.command(
                printhead_order(&f),
                // Received when sent (the hop is microseconds; this loop looks every tick).
                f.t_sent_ns.min(now),
            )
        })?;
        if holding || tripped {
            let n = world.head.disable();
            if n > 0 {
                eprintln!("sim-proc: {n} fire(s) not fired: the printhead is disabled by the drive's watchdog");
            }
        }
        history.push(StageTruth {
            t_ns: t.t_ns,
            pos_um: t.position_um,
            vel_um_s: t.velocity_um_s,
            ..StageTruth::default()
        });
        landings.clear();
        world.land(now, |tl| history.position_at(tl), &mut landings);
        for l in &landings {
            landed_out.send(DropReport {
                fire_id: l.drop.fire.fire_id,
                t_scheduled_ns: l.drop.fire.t_scheduled_ns,
                t_fired_ns: l.drop.t_fired_ns,
                row: l.drop.fire.row,
                col: l.drop.fire.col,
                aim_error_um: l.aim_error_um,
                landed_error_um: l.landed_error_um,
                flags: (u32::from(l.drop.fire.late) * shm_schema::drop_flags::LATE)
                    | (u32::from(l.drop.double) * shm_schema::drop_flags::DOUBLE),
                reserved: 0,
            })?;
        }
        seq += 1;
        truth_out.send(StageTruth {
            seq,
            t_ns: t.t_ns,
            pos_um: t.position_um,
            vel_um_s: t.velocity_um_s,
            acc_um_s2: t.acceleration_um_s2,
            force_n: t.force_n,
            flags: t.flags,
            motion: if drive.reference().is_some() { 1 } else { 2 },
            last_command_seq,
        })?;
        let done = now_ns();
        health.processing.record_between(now, done);
        health.health.loops += 1;
        health.health.items = seq;
        health.health.last_command_seq = last_command_seq;
        // A tick overrun by more than a tick is skipped, not caught up in a burst; the
        // next one is on the grid again.
        next += tick_ns;
        if done > next {
            health.health.late += 1;
            next = next_on_grid_ns(done, tick_ns, 0);
        }
        health.tick(done);
    }
    health.health.state = process_state::STOPPING;
    health.publish(now_ns());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schema_names_the_drives_flag_bits() {
        use shm_schema::stage_flags as s;
        use sim::stage::flags as d;
        let pairs = [
            (s::WATCHDOG, d::WATCHDOG),
            (s::STOPPED, d::STOPPED),
            (s::SATURATED_X, d::SATURATED_X),
            (s::SATURATED_Y, d::SATURATED_Y),
            (s::END_STOP_X, d::END_STOP_X),
            (s::END_STOP_Y, d::END_STOP_Y),
            (s::PROFILE, d::PROFILE),
            (s::BAD_COMMAND, d::BAD_COMMAND),
        ];
        for (a, b) in pairs {
            assert_eq!(a, b);
        }
    }

    #[test]
    fn the_default_configuration_gives_the_raster() {
        let (stage, motion) = stage_of(&Config::default_config()).expect("typed");
        assert_eq!(stage.watchdog_ms, 5.0);
        match motion {
            Motion::Scan(scan) => {
                assert_eq!((scan.rows, scan.velocity_um_s, scan.repeat), (40, 10_000.0, true));
            }
            other => panic!("{other:?}"),
        }
        let mut c = Config::default_config();
        c.sim.stage.insert("mass_kg".into(), toml::Value::Float(2.0));
        let e = format!("{:#}", stage_of(&c).expect_err("a scalar for a pair"));
        assert!(e.contains("sim.stage"), "{e}");
    }
}
