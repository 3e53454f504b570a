//! `print-proc`: schedules the nozzle's fires. Centre sets (`vision/centres`) say where
//! each cup is; each control state (`control/state`) gives the estimate to time the fires
//! with; fires go out on `print/fire`, every decision to the journal first. On start the
//! journal is read back: a cup fired, or scheduled and not cancelled, is never fired again
//! (a fire still ahead is taken over, corrected or cancelled in time).
//! Health: `items` cups fired, `mode` 1 once every cup of the job is fired or skipped.

use anyhow::{anyhow, Context, Result};
use clap::Parser;
use control_proc::job::config_of as job_config_of;
use control_proc::Geometry;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use print_proc::schedule::config_of;
use print_proc::{Action, Journal, Scheduler};
use servo_runtime::config::Config;
use servo_runtime::health::{self, Reporter};
use servo_runtime::ipc::{self, Inlet, Outlet, Svc};
use servo_runtime::select::Selector;
use servo_runtime::{now_ns, rt};
use shm_schema::{
    process_kind, process_state, service, CentreSet, ControlState, FireCommand, PrintRequeue, VisionActive,
    DEFAULT_INSTANCE,
};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "print-proc",
    version,
    about = "Schedules the nozzle's fires over the job's cups"
)]
struct Cli {
    /// Instance: all services live under servo/<instance>/.
    #[arg(long, default_value = DEFAULT_INSTANCE)]
    instance: String,
    /// Configuration (TOML), merged over the embedded default.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The print journal (JSON lines, appended; read back on start).
    #[arg(long, default_value = "print-journal.jsonl")]
    journal: PathBuf,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("print-proc: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: &Cli) -> Result<()> {
    let config = Config::load(cli.config.as_deref())?;
    let pcfg = config_of(&config.print).map_err(|e| anyhow!(e))?;
    let job = job_config_of(&config.job).map_err(|e| anyhow!(e))?;
    let (mut journal, records) =
        Journal::open(&cli.journal).with_context(|| format!("opening the journal {}", cli.journal.display()))?;
    let mut actions = Vec::new();
    let ccfg = control_proc::controller::config_of(&config.control).map_err(|e| anyhow!(e))?;
    let geometry = Geometry {
        nozzle_um: ccfg.nozzle_from_view_um,
        ..Geometry::default()
    };
    let mut scheduler = Scheduler::new(pcfg, geometry, &job, &records, now_ns(), &mut actions);
    scheduler.set_frame_size(config.camera.roi_size[0], config.camera.roi_size[1]);
    scheduler.set_drive_watchdog(((ccfg.drive_watchdog_ms * 1e3 + ccfg.command_delay_us) * 1e3) as u64);
    let rt = rt::apply_configured(&config, None, "print-proc");
    let instance = &cli.instance;
    let node = ipc::node(instance, "print-proc")?;
    let centres = Inlet::<CentreSet>::new(&node, instance, service::CENTRES)?;
    let active = Inlet::<VisionActive>::new(&node, instance, service::VISION_ACTIVE)?;
    let mut selector = Selector::new((config.vision.failover_us * 1e3) as u64);
    let states = Inlet::<ControlState>::new(&node, instance, service::CONTROL_STATE)?;
    let fires = Outlet::<FireCommand>::new(&node, instance, service::PRINT_FIRE)?;
    // Kept as history: a restarted control-proc learns the rows to pass over again.
    let requeue = Outlet::<PrintRequeue>::new(&node, instance, service::PRINT_REQUEUE)?;
    let mut requeue_seq = 0u64;
    let mut next_connect_ns = 0u64;
    let mut health = Reporter::new(&node, instance, process_kind::PRINT, 0, rt.core_i32())?;
    health.set_state(now_ns(), process_state::WAITING);

    let mut apply = |actions: &mut Vec<Action>, health: &mut Reporter| -> Result<()> {
        for a in actions.drain(..) {
            match a {
                Action::Journal(e) => journal.append(&e).context("writing the journal")?,
                Action::Fire(f) => {
                    fires.send(f)?;
                    health.health.last_command_seq = f.fire_id;
                }
            }
        }
        Ok(())
    };
    apply(&mut actions, &mut health)?;

    let ws = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| anyhow!("creating the WaitSet: {e:?}"))?;
    let _tick = ws
        .attach_interval(Duration::from_nanos(health::PERIOD_NS))
        .map_err(|e| anyhow!("attaching the health interval: {e:?}"))?;
    let _state_guard = ws
        .attach_notification(states.listener())
        .map_err(|e| anyhow!("attaching control/state: {e:?}"))?;
    let mut running = false;
    loop {
        let r = ws.wait_and_process_once(|_| CallbackProgression::Continue);
        match r {
            Ok(WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt) => break,
            Ok(_) => {}
            Err(e) => return Err(anyhow!("waiting on control/state: {e:?}")),
        }
        health.health.loops += 1;
        loop {
            // The sets first: a state is matched with its frame's set (the active vision
            // instance's, as control takes them).
            while let Some(rule) = active.recv()? {
                selector.set_rule(rule);
            }
            while let Some(set) = centres.recv()? {
                selector.offer(set, now_ns(), |s| scheduler.on_centres(&s));
            }
            selector.poll(now_ns(), |s| scheduler.on_centres(&s));
            let mut any = false;
            while let Some(st) = states.recv()? {
                let now = now_ns();
                // Control used that frame: a standby set of it held here is taken now.
                selector.take_through(st.frame_seq, |s| scheduler.on_centres(&s));
                if !running {
                    running = true;
                    health.set_state(now, process_state::RUNNING);
                }
                health.latency.record_between(st.t_published_ns, now);
                let dropped = scheduler.dropped_fires();
                scheduler.on_state(&st, now, &mut actions);
                if scheduler.dropped_fires() > dropped {
                    // Rare, and worth a line: cups open again after a drive trip.
                    eprintln!(
                        "print-proc: {} fire(s) due after the drive's watchdog tripped never went off: their cups are open again",
                        scheduler.dropped_fires() - dropped
                    );
                }
                apply(&mut actions, &mut health)?;
                if let Some(rows) = scheduler.requeue_rows() {
                    requeue_seq += 1;
                    requeue.send(PrintRequeue::of(requeue_seq, now, &rows))?;
                }
                health.processing.record_between(now, now_ns());
                any = true;
            }
            states.drain_events();
            if !any && !states.has_samples() {
                break;
            }
        }
        // The requeue is kept as history; a control-proc started since gets it when the
        // publisher next looks for subscribers.
        let now = now_ns();
        if now >= next_connect_ns {
            requeue.update_connections()?;
            next_connect_ns = now + 20_000_000;
        }
        let tally = scheduler.tally();
        health.health.items = tally.printed as u64;
        health.health.mode = u8::from(scheduler.done());
        health.tick(now_ns());
    }
    // Stopped (SIGTERM) with cups open: fires already at the printhead stand, the rest of
    // the job is skipped, all on record.
    scheduler.finish(now_ns(), print_proc::Reason::JobStopped, &mut actions);
    apply(&mut actions, &mut health)?;
    health.set_state(now_ns(), process_state::STOPPING);
    health.publish(now_ns());
    Ok(())
}
