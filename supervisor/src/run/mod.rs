//! `servo run`: start the chain, measure what it does, stop it in order, report.
//!
//! 1. The configuration (file merged over the default; `--duration` over `run.duration_s`)
//!    is written to the run directory, whose lock refuses a second run of the instance.
//! 2. servo's own real-time request (`cores.supervisor`, FIFO, mlockall) with one warning
//!    for what is refused, and one for configured cores this machine does not have.
//! 3. Its node and subscribers (health, centres, frame truth) exist before any child, so
//!    nothing a child publishes is missed.
//! 4. Children in order sim-proc, vision-proc × N, camera-proc (no frame before vision
//!    listens), each waited for until its health says it runs (`run.start_timeout_s`).
//! 5. An event-driven loop (WaitSet: the centres listener, and a 50 ms interval for
//!    health, children, status and silence checks) until the duration ends or SIGINT /
//!    SIGTERM (iceoryx2's handler; the WaitSet reports it).
//! 6. Stop: camera-proc, then ~100 ms for the last centre sets, then vision, then sim; each
//!    SIGTERM, 2 s, SIGKILL; all reaped. Then no node or service of the instance may be left.

use crate::children::{self, BaseMask, ChildSpec, Phase, Supervised};
use crate::collect::Collector;
use crate::restart::{Decision, RestartPolicy, Restarts};
use crate::rundir::{self, RunLock};
use crate::summary::{Event, Summary};
use anyhow::{anyhow, Context};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use servo_runtime::clock::now_ns;
use servo_runtime::config::Config;
use servo_runtime::config::VisionConfig;
use servo_runtime::ipc::Outlet;
use servo_runtime::ipc::{self, Inlet, Svc};
use servo_runtime::rt::{self, RtRequest};
use shm_schema::{
    control_mode, process_kind, process_state, service, CentreSet, ControlState, DropReport, Health, MotorCommand,
    ServoReply, ServoRequest, StageTruth, ViewTruth, VisionActive,
};
use std::collections::{BTreeMap, VecDeque};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::time::Duration;

mod printing;
mod report;
mod swap;
use printing::PrintCollect;
use report::{build_summary, leftovers, write_status};

/// Housekeeping period of the collect loop (health, children, status, silences).
const TICK: Duration = Duration::from_millis(50);
/// A child gets this long to exit after SIGTERM before SIGKILL.
const STOP_TIMEOUT: Duration = Duration::from_secs(2);
/// After camera-proc has stopped, the last frames' centre sets still arrive for this long.
const DRAIN: Duration = Duration::from_millis(100);
/// Centre sets stopping for this long (while the camera runs) is a silence, ns.
const SILENCE_NS: u64 = 100_000_000;
/// Children are polled for exits (and restarts) at least this often, ns.
const POLL_NS: u64 = 5_000_000;
/// A running child without health for this long is reported, ns.
const HEALTH_SILENCE_NS: u64 = 1_000_000_000;

/// What to run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    pub instance: String,
    pub config: Option<PathBuf>,
    /// Overrides `run.duration_s` (0 = until SIGINT/SIGTERM), s.
    pub duration_s: Option<f64>,
    /// Also run the raw iceoryx2 pair of `servo bench pipeline`.
    pub bench_raw: bool,
    /// Chaos: SIGKILL random processes (camera, vision, control, print) at random times
    /// of the job, from this seed.
    pub chaos: Option<Chaos>,
    /// Write `estimate.csv` (control's estimate of every frame beside the simulator's truth
    /// of it) and `stage.csv` (the stage's truth and control's commands) into the run
    /// folder; about 0.5 kB a frame is kept until the end.
    pub trace: bool,
    /// `servo replay`: camera-proc plays a recording instead of rendering the world; no
    /// sim-proc, no job; the run ends with the recording.
    pub replay: Option<ReplayOptions>,
    /// `--camera`: overrides camera.source ("sim", "gige-sim", "aravis").
    pub camera: Option<String>,
}

/// What `servo replay` plays.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub recording: PathBuf,
    pub speed: f64,
    /// The vision algorithm (default: the recorded run's).
    pub algorithm: Option<String>,
}

/// What `--chaos` does: `kills` SIGKILLs, each `interval_ms` (± half) after the one before,
/// from the job's start on the ROI.
#[derive(Debug, Clone, Copy)]
pub struct Chaos {
    pub seed: u64,
    pub kills: u32,
    pub interval_ms: f64,
}

/// The outcome of a run that got as far as its run directory.
#[derive(Debug)]
pub struct RunResult {
    pub summary: Summary,
    /// The raw pair's report (`servo bench raw-sub --out`), when asked for.
    pub raw: Option<serde_json::Value>,
    /// The first failure, for the error message (None on a clean run).
    pub failure: Option<String>,
}

/// A run that could not start: what to print and the exit code (2: configuration or
/// usage, 1: anything else).
#[derive(Debug)]
pub struct Failure {
    pub code: u8,
    pub error: anyhow::Error,
}

fn fail(code: u8) -> impl FnOnce(anyhow::Error) -> Failure {
    move |error| Failure { code, error }
}

/// servo's subscribers; created before any child.
struct Ports {
    node: Node<Svc>,
    health: Inlet<Health>,
    centres: Inlet<CentreSet>,
    truth: Inlet<ViewTruth>,
    landed: Inlet<DropReport>,
    states: Inlet<ControlState>,
    /// The active vision instance (servo is its only publisher).
    active: Outlet<VisionActive>,
    requests: Inlet<ServoRequest>,
    replies: Outlet<ServoReply>,
    /// With `--trace`: the stage's truth and control's commands, for `stage.csv`.
    stage: Option<(Inlet<StageTruth>, Inlet<MotorCommand>)>,
}

/// Everything the loop keeps.
struct State {
    instance: String,
    dir: PathBuf,
    t0_ns: u64,
    children: Vec<Supervised>,
    /// Processes of the instance seen on health that servo did not start, by pid.
    external: BTreeMap<u32, (Health, u64)>,
    vision_instances: u32,
    collector: Collector,
    events: Vec<Event>,
    failure: Option<String>,
    silent: bool,
    silences: u64,
    health_silent: BTreeMap<u32, bool>,
    next_status_ns: u64,
    stop: bool,
    /// Every child has started (the collect loop runs, restarts are spawned): before, a
    /// child killed is a failed start like any other (nothing would restart it).
    collecting: bool,
    /// Centre sets taken by [`pump`] before they are scored (kept for its capacity).
    inbox: Vec<(CentreSet, u64)>,
    /// The print job's drops, states and cups (when the run prints).
    print: Option<PrintCollect>,
    /// Children start from this CPU mask (the one servo had before pinning itself).
    mask: BaseMask,
    restart_policy: RestartPolicy,
    /// Restarts per child name, and the restarts waiting for their backoff: (child index,
    /// when).
    restarts: BTreeMap<String, Restarts>,
    pending_restarts: Vec<(usize, u64)>,
    /// Children that died and were started again (kept for the report).
    retired: Vec<Supervised>,
    /// Restarted children waiting for their first useful output (health RUNNING).
    recovering: Vec<Recovering>,
    /// From a death to the restarted process's first useful output, ms, per restart.
    recoveries_ms: Vec<(String, f64)>,
    /// Chaos mode's state.
    chaos: Option<ChaosState>,
    /// With `--trace`: control's states with the truth of their frame.
    trace: Option<Vec<printing::TraceRow>>,
    /// With `--trace`: the stage's truth samples and control's commands, as they came.
    stage_trace: Vec<printing::StageRow>,
    /// The last time the children were polled, ns.
    last_poll_ns: u64,
    /// `[vision]`: the swap's settings.
    vision: VisionConfig,
    /// Whose centre sets count (as last published on `vision/active`).
    active: VisionActive,
    /// A `servo swap-vision` under way.
    swap: Option<swap::SwapRun>,
    /// Request ids answered.
    answered: VecDeque<u64>,
    /// The newest frame of any centre set taken, and of control's states.
    last_set_seq: u64,
    control_frame_seq: u64,
    /// The job has finished (its last drops draining).
    job_over: bool,
    /// The vision instance of control's last centre set, by its health.
    control_source: Option<u8>,
    /// A replay: camera-proc's end (exit 0) is the recording's, and ends the run.
    replay: bool,
}

/// Chaos mode under way.
struct ChaosState {
    cfg: Chaos,
    rng: u64,
    next_ns: Option<u64>,
    done: u32,
    /// Pids chaos killed, and when (the death's time for the recovery figure).
    killed: BTreeMap<u32, u64>,
}

impl ChaosState {
    /// splitmix64: a uniform u64.
    fn next(&mut self) -> u64 {
        self.rng = self.rng.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.rng;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// A uniform number in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn interval_ns(&mut self) -> u64 {
        ((0.5 + self.unit()) * self.cfg.interval_ms * 1e6) as u64
    }
}

impl State {
    fn event(&mut self, process: &str, pid: u32, what: String) {
        let t_s = now_ns().saturating_sub(self.t0_ns) as f64 / 1e9;
        eprintln!("servo: {process} (pid {pid}): {what}");
        self.events.push(Event {
            t_s,
            process: process.to_string(),
            pid,
            what,
        });
    }

    fn failed(&mut self, msg: String) {
        if self.failure.is_none() {
            self.failure = Some(msg);
        }
    }

    fn name_of_kind(&self, h: &Health) -> String {
        let base = process_kind::name(h.process);
        if h.process == process_kind::VISION && self.vision_instances > 1 {
            format!("{base}-{}", h.instance)
        } else {
            base.to_string()
        }
    }
}

/// Runs the chain; see the module documentation.
pub fn run(opts: &RunOptions) -> Result<RunResult, Failure> {
    rundir::check_instance(&opts.instance).map_err(fail(2))?;
    let mut config = match &opts.replay {
        Some(r) => replay_config(r, opts.config.as_deref()).map_err(fail(2))?,
        None => Config::load(opts.config.as_deref()).map_err(fail(2))?,
    };
    if let Some(c) = &opts.camera {
        if !["sim", "gige-sim", "aravis"].contains(&c.as_str()) {
            return Err(fail(2)(anyhow!("--camera {c:?}: sim, gige-sim or aravis")));
        }
        config.camera.source = c.clone();
    }
    if let Some(d) = opts.duration_s {
        if !(d.is_finite() && d >= 0.0) {
            return Err(fail(2)(anyhow!("--duration {d}: must be a number of seconds ≥ 0")));
        }
        config.run.duration_s = d;
    }
    let print = if config.run.print && !opts.bench_raw {
        let job = control_proc::job::config_of(&config.job).map_err(|e| fail(2)(anyhow!(e)))?;
        // Checked here, so a bad [control] is refused before anything starts.
        control_proc::controller::config_of(&config.control).map_err(|e| fail(2)(anyhow!(e)))?;
        let journal = rundir::run_dir(&opts.instance).join("journal.jsonl");
        Some(PrintCollect::new(job, journal))
    } else {
        None
    };
    let bin_dir = children::bin_dir().map_err(fail(1))?;
    let specs = child_specs(
        &config,
        &opts.instance,
        &bin_dir,
        opts.bench_raw,
        print.is_some(),
        opts.replay.as_ref(),
    )
    .map_err(fail(1))?;

    let lock = RunLock::acquire(&opts.instance).map_err(|e| fail(1)(e.into()))?;
    let dir = lock.dir().to_path_buf();
    // A run is a new job: a journal left by a run that did not clean up (killed) is not
    // this job's (print-proc resumes from the journal within a run, after a restart).
    if let Some(p) = &print {
        let _ = std::fs::remove_file(&p.journal);
        let _ = std::fs::remove_file(rundir::checkpoint_path(&dir));
    }
    let config_path = rundir::config_path(&dir);
    std::fs::write(&config_path, config.to_toml())
        .with_context(|| format!("writing {}", config_path.display()))
        .map_err(fail(1))?;

    // Children start from the CPU mask servo had before pinning itself.
    let mask = BaseMask::current();
    // Held until the run returns: the children's wake-ups do not wait for a halted CPU.
    let _idle_latency = apply_rt(&config);

    let t0_ns = now_ns();
    let mut st = State {
        instance: opts.instance.clone(),
        dir: dir.clone(),
        t0_ns,
        children: Vec::new(),
        external: BTreeMap::new(),
        vision_instances: config.vision.instances,
        collector: Collector::new(t0_ns),
        events: Vec::new(),
        failure: None,
        silent: false,
        silences: 0,
        health_silent: BTreeMap::new(),
        next_status_ns: 0,
        stop: false,
        collecting: false,
        inbox: Vec::with_capacity(64),
        print,
        mask,
        restart_policy: RestartPolicy::default(),
        restarts: BTreeMap::new(),
        pending_restarts: Vec::new(),
        retired: Vec::new(),
        recovering: Vec::new(),
        recoveries_ms: Vec::new(),
        trace: opts.trace.then(Vec::new),
        stage_trace: Vec::new(),
        chaos: opts.chaos.map(|cfg| ChaosState {
            cfg,
            rng: cfg.seed,
            next_ns: None,
            done: 0,
            killed: BTreeMap::new(),
        }),
        last_poll_ns: 0,
        vision: config.vision.clone(),
        active: VisionActive::default(),
        swap: None,
        answered: VecDeque::new(),
        last_set_seq: 0,
        control_frame_seq: 0,
        job_over: false,
        control_source: None,
        replay: opts.replay.is_some(),
    };
    write_status(&mut st, true);
    let (measure_s, raw) = {
        let ports = open_ports(&opts.instance, opts.trace).map_err(fail(1))?;
        // Installs iceoryx2's SIGINT/SIGTERM handler now (it is installed on first use),
        // so a Ctrl-C from here on stops the children in order.
        let _ = ports.node.wait(Duration::ZERO);
        let measure_s = phases(&ports, &mut st, specs, &config, mask).map_err(fail(1))?;
        drop(ports);
        let raw_path = dir.join("bench-raw.json");
        let raw = opts
            .bench_raw
            .then(|| std::fs::read_to_string(&raw_path).ok())
            .flatten()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
        (measure_s, raw)
    };
    let leftover = leftovers(&opts.instance);
    if !leftover.nodes.is_empty() || !leftover.services.is_empty() {
        eprintln!(
            "servo: left behind by the instance: nodes {:?}, services {:?}",
            leftover.nodes, leftover.services
        );
    }
    let mut summary = build_summary(&st, measure_s, leftover);
    summary.replay = opts.replay.as_ref().map(|r| crate::summary::ReplayInfo {
        recording: r.recording.display().to_string(),
        speed: r.speed,
        algorithm: config.vision.algorithm.clone(),
    });
    if let Some(p) = &st.print {
        let folder = run_folder(&config, &opts.instance);
        summary.cups = Some(p.cups());
        summary.placement_um = Some(p.placement(false));
        summary.landed_um = Some(p.placement(true));
        summary.tracking_um = Some(crate::summary::ErrorUm::of(p.tracking.clone()));
        summary.latency_us.exposure_to_command = p.exposure_to_command.stats_us();
        summary.job = Some(p.job_summary(&folder));
        if let Err(e) = write_folder(&folder, &summary, &p.journal) {
            eprintln!("servo: writing the run folder {}: {e:#}", folder.display());
        } else {
            for f in printing::write_plots(&folder, p) {
                eprintln!("servo: plot {f}");
            }
            if let Some(rows) = &st.trace {
                if let Err(e) = printing::write_trace(&folder.join("estimate.csv"), rows) {
                    eprintln!("servo: estimate.csv: {e:#}");
                }
                if let Err(e) = printing::write_stage(&folder.join("stage.csv"), &st.stage_trace) {
                    eprintln!("servo: stage.csv: {e:#}");
                }
            }
        }
    }
    lock.remove();
    Ok(RunResult {
        summary,
        raw,
        failure: st.failure.clone(),
    })
}

/// A replay's configuration: `file` merged over the default if given, else the recorded
/// run's (its effective configuration, kept in the recording), else the default; then no
/// job, until the recording ends, and the algorithm asked for.
fn replay_config(r: &ReplayOptions, file: Option<&Path>) -> anyhow::Result<Config> {
    if !(r.speed.is_finite() && r.speed > 0.0) {
        anyhow::bail!("--speed {}: must be > 0", r.speed);
    }
    let reader = servo_runtime::recording::Reader::open(&r.recording)?;
    let mut config = match (file, reader.meta.config.as_deref()) {
        (Some(f), _) => Config::load(Some(f))?,
        (None, Some(text)) => Config::from_toml(text, "the recording's configuration")?,
        (None, None) => Config::default_config(),
    };
    config.run.print = false;
    config.run.duration_s = 0.0;
    if let Some(a) = &r.algorithm {
        config.vision.algorithm = a.clone();
    }
    // Checked as a file would be (an unknown algorithm is refused by name).
    Config::from_toml(&config.to_toml(), "the replay's configuration")
}

/// `<run.out_dir>/<instance>-<unix seconds>`, a new one per run.
fn run_folder(config: &Config, instance: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let base = Path::new(&config.run.out_dir).join(format!("{instance}-{secs}"));
    let mut p = base.clone();
    let mut n = 1;
    while p.exists() {
        p = PathBuf::from(format!("{}-{n}", base.display()));
        n += 1;
    }
    p
}

/// The run folder: report.json (the summary) and the journal.
fn write_folder(folder: &Path, summary: &Summary, journal: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(folder)?;
    std::fs::write(folder.join("report.json"), serde_json::to_string_pretty(summary)?)?;
    if journal.exists() {
        std::fs::copy(journal, folder.join("journal.jsonl"))?;
    }
    Ok(())
}

fn apply_rt(config: &Config) -> Option<rt::IdleLatency> {
    let req = RtRequest {
        core: config.cores.supervisor,
        fifo_priority: config.realtime.sched_fifo.then_some(config.realtime.fifo_priority),
        mlockall: config.realtime.mlockall,
    };
    if let Some(w) = rt::apply(&req).warning("servo") {
        eprintln!("{w}");
    }
    // The children warn for their own cores; one line here says the configuration does
    // not fit this machine (servo's own core was in the line above).
    let n = rt::cores_present();
    let c = &config.cores;
    let mut absent: Vec<String> = Vec::new();
    absent.extend(c.sim.filter(|&k| k >= n).map(|k| format!("sim {k}")));
    for (i, &k) in c.camera.iter().enumerate() {
        if k >= n {
            absent.push(format!("camera[{i}] {k}"));
        }
    }
    for (i, &k) in c.vision.iter().enumerate() {
        if k >= n {
            absent.push(format!("vision[{i}] {k}"));
        }
    }
    if !absent.is_empty() {
        eprintln!(
            "warning: servo: configured cores not present on this machine ({n} cores): {}; those processes run unpinned",
            absent.join(", ")
        );
    }
    rt::IdleLatency::configured(config, "servo")
}

fn open_ports(instance: &str, trace: bool) -> anyhow::Result<Ports> {
    let node = ipc::node(instance, "servo")?;
    let health = Inlet::new(&node, instance, service::HEALTH)?;
    let centres = Inlet::new(&node, instance, service::CENTRES)?;
    let truth = Inlet::new(&node, instance, service::FRAME_TRUTH)?;
    let landed = Inlet::new(&node, instance, service::SIM_LANDED)?;
    let states = Inlet::new(&node, instance, service::CONTROL_STATE)?;
    let active = Outlet::new(&node, instance, service::VISION_ACTIVE)?;
    // Instance 0 first (kept as the service's history for every reader).
    active.send(VisionActive::default())?;
    let requests = Inlet::new(&node, instance, service::SERVO_REQUEST)?;
    let replies = Outlet::new(&node, instance, service::SERVO_REPLY)?;
    let stage = if trace {
        Some((
            Inlet::new(&node, instance, service::SIM_TRUTH)?,
            Inlet::new(&node, instance, service::MOTOR_COMMAND)?,
        ))
    } else {
        None
    };
    Ok(Ports {
        node,
        health,
        centres,
        truth,
        landed,
        states,
        active,
        requests,
        replies,
        stage,
    })
}

/// The children in start order (stop order is the reverse).
fn child_specs(
    config: &Config,
    instance: &str,
    bin_dir: &Path,
    bench_raw: bool,
    print: bool,
    replay: Option<&ReplayOptions>,
) -> anyhow::Result<Vec<ChildSpec>> {
    let cfg = rundir::config_path(&rundir::run_dir(instance)).display().to_string();
    let common = ["--instance".to_string(), instance.to_string(), "--config".into(), cfg];
    let running = vec![process_state::RUNNING];
    let mut specs = Vec::new();
    let spec = |name: String, binary: &str, pre: &[&str], post: Vec<String>, kind, id, ready: Vec<u8>| {
        let path = children::find_binary(bin_dir, binary)?;
        let mut args: Vec<String> = pre.iter().map(|s| s.to_string()).collect();
        args.extend(common.iter().cloned());
        args.extend(post);
        anyhow::Ok(ChildSpec {
            name,
            binary: binary.to_string(),
            path,
            args,
            kind,
            id,
            ready_states: ready,
            nice: 0,
        })
    };
    // A replay has no world: its frames are recorded.
    if replay.is_none() {
        specs.push(spec(
            "sim-proc".into(),
            "sim-proc",
            &["run"],
            if print { vec!["--job-start".into()] } else { vec![] },
            Some(process_kind::SIM),
            0,
            running.clone(),
        )?);
    }
    // The simulated GigE Vision camera: the world seen through aravis on loopback. It
    // waits (WAITING) until camera-proc, last, opens it.
    let gige_sim = replay.is_none() && config.camera.source == "gige-sim";
    if gige_sim {
        specs.push(spec(
            "gige-sim".into(),
            "gige-sim",
            &[],
            vec![],
            Some(process_kind::GIGE_SIM),
            0,
            vec![process_state::RUNNING, process_state::WAITING],
        )?);
    }
    let n = config.vision.instances;
    for id in 0..n {
        let name = if n == 1 {
            "vision-proc".to_string()
        } else {
            format!("vision-proc-{id}")
        };
        // Vision runs before its frames exist: WAITING (no input yet) counts as started.
        let ready = vec![process_state::RUNNING, process_state::WAITING];
        specs.push(spec(
            name,
            "vision-proc",
            &["run"],
            vec!["--id".into(), id.to_string()],
            Some(process_kind::VISION),
            id,
            ready,
        )?);
    }
    if print {
        // Both wait for their inputs (WAITING counts as started); the camera comes last.
        let ready = vec![process_state::RUNNING, process_state::WAITING];
        let checkpoint = rundir::checkpoint_path(&rundir::run_dir(instance));
        specs.push(spec(
            "control-proc".into(),
            "control-proc",
            &[],
            vec!["--checkpoint".into(), checkpoint.display().to_string()],
            Some(process_kind::CONTROL),
            0,
            ready.clone(),
        )?);
        let journal = rundir::run_dir(instance).join("journal.jsonl");
        specs.push(spec(
            "print-proc".into(),
            "print-proc",
            &[],
            vec!["--journal".into(), journal.display().to_string()],
            Some(process_kind::PRINT),
            0,
            ready,
        )?);
    }
    let camera_args = match replay {
        Some(r) => vec![
            "--source".into(),
            "replay".into(),
            "--recording".into(),
            r.recording.display().to_string(),
            "--speed".into(),
            r.speed.to_string(),
        ],
        None => vec![],
    };
    specs.push(spec(
        "camera-proc".into(),
        "camera-proc",
        &[],
        camera_args,
        Some(process_kind::CAMERA),
        0,
        running,
    )?);
    if bench_raw {
        specs.extend(crate::bench::raw_specs(instance, config)?);
    }
    Ok(specs)
}

/// Drains the frame truth, then the centre sets (the wake-ups first: a set sent between
/// the two reads wakes the next wait instead of waiting for the tick).
fn pump(ports: &Ports, st: &mut State) {
    // The centre sets are taken and stamped before anything else: the hop ends when they
    // are taken, not after the frame truth they are scored against has been read. The
    // events are consumed after the take and the take repeated, so a set arriving in
    // between is neither stamped late nor left without its wake-up.
    let mut inbox = std::mem::take(&mut st.inbox);
    loop {
        while let Ok(Some(set)) = ports.centres.recv() {
            inbox.push((set, now_ns()));
        }
        ports.centres.drain_events();
        if !ports.centres.has_samples() {
            break;
        }
    }
    let _ = ports.truth.drain(|t| st.collector.on_truth(t));
    if let Some((truth, commands)) = &ports.stage {
        let rows = &mut st.stage_trace;
        let _ = truth.drain(|t| rows.push(printing::StageRow::Truth(t)));
        let _ = commands.drain(|c| rows.push(printing::StageRow::Command(c)));
    }
    if let Some(p) = st.print.as_mut() {
        let _ = ports.landed.drain(|d| p.on_drop(d));
        let frame = &mut st.control_frame_seq;
        let (trace, truth) = (&mut st.trace, &st.collector.truth);
        let _ = ports.states.drain(|s| {
            *frame = (*frame).max(s.frame_seq);
            if let Some(rows) = trace.as_mut() {
                rows.push(printing::TraceRow::new(&s, truth.get(s.frame_seq)));
            }
            p.on_state(s)
        });
    }
    for (set, t) in inbox.drain(..) {
        st.last_set_seq = st.last_set_seq.max(set.seq);
        swap::offer_set(st, &set);
        st.collector.on_centres(set, t);
    }
    st.inbox = inbox;
    st.collector.settle(false);
}

/// Health messages to their children (or to the external processes of the instance).
fn take_health(ports: &Ports, st: &mut State) {
    let mut fresh = Vec::new();
    let _ = ports.health.drain(|h| fresh.push(h));
    let now = now_ns();
    for h in fresh {
        if h.process == process_kind::CONTROL && h.state == process_state::RUNNING && h.items > 0 {
            // Whose centres control takes (the active vision instance; another only when
            // the active one's set of a frame came late).
            if st.control_source != Some(h.source) {
                if st.control_source.is_some() {
                    st.event("control-proc", h.pid, format!("centres from vision-proc-{}", h.source));
                }
                st.control_source = Some(h.source);
            }
        }
        if st.children.iter_mut().any(|c| c.offer(&h, now)) {
            continue;
        }
        if h.pid == std::process::id() {
            continue;
        }
        if !st.external.contains_key(&h.pid) {
            let name = st.name_of_kind(&h);
            st.event(&name, h.pid, "seen on health, not started by servo".into());
        }
        st.external.insert(h.pid, (h, now));
    }
}

/// Children that exited on their own: reported, their dead nodes cleaned, and a vision-proc
/// that crashed after it ran started again after a backoff, within a budget
/// ([`crate::restart`]; control, print, camera and the stage are not restarted yet: a job
/// does not survive them, #6).
fn watch_children(ports: &Ports, st: &mut State) {
    let seen_ns = now_ns();
    let collecting = st.collecting;
    let mut died = Vec::new();
    for (i, c) in st.children.iter_mut().enumerate() {
        let starting = c.phase == Phase::Starting;
        if let Some(status) = c.poll() {
            if c.phase == Phase::Died {
                use std::os::unix::process::ExitStatusExt;
                let killed = status.signal() == Some(libc::SIGKILL) && collecting;
                died.push((i, children::describe(&status), starting, killed));
            }
        }
    }
    for (i, status, starting, killed) in died {
        let (name, pid, tail) = {
            let c = &st.children[i];
            (c.spec.name.clone(), c.pid, c.stderr_tail())
        };
        let how = if starting {
            "failed to start"
        } else {
            "exited unexpectedly"
        };
        let what = if tail.is_empty() {
            format!("{how} ({status})")
        } else {
            format!("{how} ({status}); stderr: {tail}")
        };
        ipc::cleanup_dead_nodes();
        if st.replay && st.children[i].spec.kind == Some(process_kind::CAMERA) {
            // Never restarted: a new one would play the recording from its start again.
            if status == "exit 0" && !starting {
                st.event(&name, pid, "the recording ended".into());
            } else {
                st.failed(format!("{name} (pid {pid}) {what}: the replay ends"));
                st.event(&name, pid, format!("{what}; the replay ends"));
            }
            st.stop = true;
            continue;
        }
        if st.children[i].spec.kind == Some(process_kind::VISION) && swap::on_vision_death(ports, st, i, &what) {
            // A new instance of a swap not yet switched: the swap fails, nothing restarts.
            st.event(&name, pid, format!("{what}; the swap fails"));
            continue;
        }
        let c = &st.children[i];
        // Every process but the simulated world: vision (the other instance carries on
        // meanwhile), print-proc (it resumes from the journal: nothing fired twice),
        // control-proc (it takes over from its checkpoint, the drive's watchdog having
        // braked the stage), camera-proc (control is blind meanwhile, and stops).
        let restartable = matches!(
            c.spec.kind,
            Some(process_kind::VISION | process_kind::PRINT | process_kind::CONTROL | process_kind::CAMERA)
        ) && !st.stop;
        let died_ns = st
            .chaos
            .as_ref()
            .and_then(|ch| ch.killed.get(&pid).copied())
            .unwrap_or(seen_ns);
        // The backoff runs from when the death was seen: the dead nodes' cleanup above
        // (15–30 ms on this machine) is part of it, not added to it.
        let decision = restartable.then(|| {
            let policy = st.restart_policy;
            let r = st.restarts.entry(name.clone()).or_default();
            if killed {
                r.on_kill(&policy, seen_ns)
            } else {
                r.on_exit(&policy, seen_ns, c.ready_ns)
            }
        });
        match decision {
            Some(Decision::RestartAt { t_ns, n }) => {
                let wait_ms = t_ns.saturating_sub(seen_ns) as f64 / 1e6;
                st.event(&name, pid, format!("{what}; restart {n} in {wait_ms:.0} ms"));
                st.pending_restarts.push((i, t_ns));
                st.recovering.retain(|r| r.i != i);
                st.recovering.push(Recovering {
                    i,
                    name: name.clone(),
                    died_ns,
                    seen_ns,
                });
            }
            Some(Decision::GiveUp(why)) => {
                st.failed(format!("{name} (pid {pid}) {what}; not restarted: {why}"));
                st.event(&name, pid, format!("{what}; not restarted: {why}"));
            }
            None => {
                st.failed(format!("{name} (pid {pid}) {what}"));
                st.event(&name, pid, what);
            }
        }
    }
}

/// Restarts whose backoff has passed: the child's spec spawned again in its place.
fn restart_due(st: &mut State) {
    let now = now_ns();
    let due: Vec<usize> = st
        .pending_restarts
        .iter()
        .filter(|(_, t)| *t <= now)
        .map(|(i, _)| *i)
        .collect();
    st.pending_restarts.retain(|(_, t)| *t > now);
    for i in due {
        let mut spec = st.children[i].spec.clone();
        if spec.kind == Some(process_kind::CONTROL) && !spec.args.iter().any(|a| a == "--resume") {
            // It takes over the job from its predecessor's checkpoint.
            spec.args.push("--resume".into());
        }
        let name = spec.name.clone();
        ipc::cleanup_dead_nodes();
        match children::spawn(spec, st.mask) {
            Ok(c) => {
                let pid = c.pid;
                let old = std::mem::replace(&mut st.children[i], c);
                st.retired.push(old);
                st.event(
                    &name,
                    pid,
                    format!("restarted (was pid {})", st.retired.last().map_or(0, |o| o.pid)),
                );
                write_status(st, true);
            }
            Err(e) => {
                st.failed(format!("{name} could not be restarted: {e:#}"));
                st.event(&name, 0, format!("could not be restarted: {e:#}"));
            }
        }
    }
}

/// Restarted children whose first useful output (health RUNNING) has come: the time
/// from the death to it, and where it went (the death seen, the new process spawned).
fn note_recoveries(st: &mut State) {
    let mut done = Vec::new();
    for (k, r) in st.recovering.iter().enumerate() {
        let c = &st.children[r.i];
        if c.started_ns < r.died_ns {
            continue; // not restarted yet
        }
        if let Some((h, _)) = &c.health {
            if h.state == process_state::RUNNING {
                let ms = |t: u64| t.saturating_sub(r.died_ns) as f64 / 1e6;
                let how = format!("seen {:.0}, spawned {:.0}", ms(r.seen_ns), ms(c.started_ns));
                done.push((k, r.name.clone(), c.pid, ms(h.t_ns), how));
            }
        }
    }
    for (k, name, pid, ms, how) in done.into_iter().rev() {
        st.recovering.remove(k);
        st.event(
            &name,
            pid,
            format!("recovered: first output {ms:.0} ms after the death ({how} ms)"),
        );
        st.recoveries_ms.push((name, ms));
    }
}

/// Children polled for exits and restarts; called often (not only on the tick), so a
/// death is seen and its restart spawned within a few ms.
fn poll_children(ports: &Ports, st: &mut State) {
    take_health(ports, st);
    watch_children(ports, st);
    restart_due(st);
    note_recoveries(st);
    st.last_poll_ns = now_ns();
}

/// Chaos mode: the next SIGKILL when its time has come (from the job's start on the ROI).
fn chaos_step(st: &mut State) {
    let servoing = st.print.as_ref().is_none_or(|p| p.servoed);
    let Some(ch) = st.chaos.as_mut() else {
        return;
    };
    if ch.done >= ch.cfg.kills || !servoing {
        return;
    }
    let now = now_ns();
    let next = match ch.next_ns {
        Some(t) => t,
        None => {
            let t = now + ch.interval_ns();
            ch.next_ns = Some(t);
            t
        }
    };
    if now < next {
        return;
    }
    let victims: Vec<usize> = st
        .children
        .iter()
        .enumerate()
        .filter(|(_, c)| {
            c.phase == Phase::Running
                && matches!(
                    c.spec.kind,
                    Some(process_kind::CAMERA | process_kind::VISION | process_kind::CONTROL | process_kind::PRINT)
                )
        })
        .map(|(i, _)| i)
        .collect();
    if victims.is_empty() {
        ch.next_ns = Some(now + 10_000_000);
        return;
    }
    let i = victims[(ch.next() % victims.len() as u64) as usize];
    let (pid, name) = (st.children[i].pid, st.children[i].spec.name.clone());
    // SAFETY: kill(2) on our own child's pid (not yet reaped: its phase is Running).
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGKILL);
    }
    ch.killed.insert(pid, now);
    ch.done += 1;
    ch.next_ns = Some(now + ch.interval_ns());
    let what = format!("chaos: SIGKILL {} of {}", ch.done, ch.cfg.kills);
    st.event(&name, pid, what);
}

fn housekeeping(ports: &Ports, st: &mut State) {
    poll_children(ports, st);
    // The active vision instance is kept as history: a process started since (a restarted
    // control-proc or print-proc) gets it when the publisher next looks for subscribers.
    let _ = ports.active.update_connections();
    let now = now_ns();
    // Centres that stop while the camera runs.
    let camera_running = st
        .children
        .iter()
        .any(|c| c.spec.kind == Some(process_kind::CAMERA) && c.phase == Phase::Running);
    let last = st.collector.last_receive_ns;
    if camera_running && last > 0 {
        let quiet = now.saturating_sub(last);
        if !st.silent && quiet >= SILENCE_NS {
            st.silent = true;
            st.silences += 1;
            st.event(
                "vision/centres",
                0,
                format!("no centre set for {} ms", quiet / 1_000_000),
            );
        }
    }
    if st.silent && now.saturating_sub(last) < SILENCE_NS {
        st.silent = false;
        st.event("vision/centres", 0, "centre sets resumed".into());
    }
    // Children whose health stops.
    let mut newly = Vec::new();
    for c in &st.children {
        if c.phase != Phase::Running || c.spec.kind.is_none() {
            continue;
        }
        let since = c.health.as_ref().map_or(c.started_ns, |(_, t)| *t);
        let silent = now.saturating_sub(since) >= HEALTH_SILENCE_NS;
        let was = st.health_silent.get(&c.pid).copied().unwrap_or(false);
        if silent != was {
            newly.push((c.spec.name.clone(), c.pid, silent));
        }
    }
    for (name, pid, silent) in newly {
        st.health_silent.insert(pid, silent);
        let what = if silent { "no health for 1 s" } else { "health resumed" };
        st.event(&name, pid, what.into());
    }
    write_status(st, false);
}

/// A child that died and is being started again, until its first useful output.
#[derive(Debug, Clone)]
pub(crate) struct Recovering {
    /// Its index in `State::children`.
    pub i: usize,
    pub name: String,
    /// When it died (or chaos killed it), ns.
    pub died_ns: u64,
    /// When the supervisor saw the death, ns.
    pub seen_ns: u64,
}

/// How the WaitSet woke up.
enum Wake {
    Events { tick: bool },
    Stop,
}

/// The start, collect and stop phases; returns the measured duration, s.
fn phases(
    ports: &Ports,
    st: &mut State,
    specs: Vec<ChildSpec>,
    config: &Config,
    mask: BaseMask,
) -> anyhow::Result<f64> {
    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| anyhow!("creating the WaitSet: {e:?}"))?;
    let centres_guard = waitset
        .attach_notification(ports.centres.listener())
        .map_err(|e| anyhow!("attaching the centres listener: {e:?}"))?;
    let tick_guard = waitset
        .attach_interval(TICK)
        .map_err(|e| anyhow!("attaching the interval: {e:?}"))?;
    let wait = |timeout: Duration| -> anyhow::Result<Wake> {
        let mut tick = false;
        let r = waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&tick_guard) {
                        tick = true;
                    }
                    let _ = id.has_event_from(&centres_guard);
                    CallbackProgression::Continue
                },
                timeout,
            )
            .map_err(|e| anyhow!("WaitSet: {e:?}"))?;
        Ok(match r {
            WaitSetRunResult::TerminationRequest => Wake::Stop,
            // A signal interrupted the wait: the next wait reports it if it was SIGINT or
            // SIGTERM (others, like SIGCONT, only wake us).
            _ => Wake::Events { tick },
        })
    };

    // Start, in order, each waited for.
    let start_timeout_ns = (config.run.start_timeout_s.max(0.1) * 1e9) as u64;
    'start: for spec in specs {
        let name = spec.name.clone();
        let c = match children::spawn(spec, mask) {
            Ok(c) => c,
            Err(e) => {
                st.failed(format!("{name} could not be started: {e:#}"));
                break;
            }
        };
        st.children.push(c);
        write_status(st, true);
        let i = st.children.len() - 1;
        let deadline = now_ns() + start_timeout_ns;
        loop {
            if let Wake::Stop = wait(Duration::from_millis(10))? {
                st.stop = true;
                st.event(
                    "servo",
                    std::process::id(),
                    format!("stop requested while starting {name}"),
                );
                break 'start;
            }
            pump(ports, st);
            take_health(ports, st);
            watch_children(ports, st);
            if st.failure.is_some() {
                break 'start;
            }
            let c = &st.children[i];
            if c.ready() {
                let core = c.health.as_ref().map(|(h, _)| h.core).unwrap_or(-1);
                eprintln!(
                    "servo: {} started (pid {}, {})",
                    c.spec.name,
                    c.pid,
                    if core >= 0 {
                        format!("core {core}")
                    } else {
                        "unpinned".into()
                    }
                );
                break;
            }
            if now_ns() >= deadline {
                let last = match &c.health {
                    Some((h, _)) => format!(
                        "its last health says {}{}",
                        process_state::name(h.state),
                        if h.error().is_empty() {
                            String::new()
                        } else {
                            format!(", last error: {}", h.error())
                        }
                    ),
                    None => "no health message came".into(),
                };
                let msg = format!(
                    "{} (pid {}) did not report running within {} s ({last})",
                    c.spec.name, c.pid, config.run.start_timeout_s
                );
                let (n, p) = (c.spec.name.clone(), c.pid);
                st.failed(msg.clone());
                st.event(&n, p, msg);
                break 'start;
            }
        }
    }
    write_status(st, true);

    // Collect.
    // The run lasts `duration_s` from the start of camera-proc, the source of the frames:
    // that many seconds of frames, whatever the start of the other children took.
    let t_measure = st
        .children
        .iter()
        .find(|c| c.spec.kind == Some(process_kind::CAMERA))
        .map_or_else(now_ns, |c| c.started_ns);
    let end_ns = (config.run.duration_s > 0.0).then(|| t_measure + (config.run.duration_s * 1e9) as u64);
    let mut next_tick = 0u64;
    st.collecting = true;
    if st.failure.is_none() && !st.stop {
        eprintln!(
            "servo: instance {} running{}",
            st.instance,
            match end_ns {
                _ if st.replay => " until the recording ends".into(),
                None => " until Ctrl-C".into(),
                Some(_) => format!(" for {} s", config.run.duration_s),
            }
        );
        // A progress bar of the job's cups (drawn only on a terminal).
        let bar = st.print.as_ref().map(|p| {
            let b = indicatif::ProgressBar::new(p.job.cups().len() as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template("{elapsed:>4} [{bar:40}] {pos}/{len} cups printed  {msg}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            b
        });
        loop {
            // Centre sets wake the loop every frame; when they stop (the camera or both
            // vision instances died) the wait still ends within a poll, so a death is seen
            // within POLL_NS, not a TICK later (camera-proc's deaths were seen 40–48 ms late).
            let w = wait(Duration::from_nanos(POLL_NS))?;
            pump(ports, st);
            swap::take_requests(ports, st);
            swap::step(ports, st);
            chaos_step(st);
            let now = now_ns();
            if now.saturating_sub(st.last_poll_ns) >= POLL_NS {
                poll_children(ports, st);
            }
            let tick = matches!(w, Wake::Events { tick: true });
            if tick || now >= next_tick {
                housekeeping(ports, st);
                next_tick = now + TICK.as_nanos() as u64;
                if let (Some(b), Some(p)) = (&bar, &st.print) {
                    let printed = st
                        .children
                        .iter()
                        .find(|c| c.spec.kind == Some(process_kind::PRINT))
                        .and_then(|c| c.health.as_ref().map(|(h, _)| h.items))
                        .unwrap_or(0);
                    b.set_position(printed);
                    b.set_message(format!(
                        "control {}, {} drops",
                        control_mode::name(p.control_mode),
                        p.drops.len()
                    ));
                }
            }
            if matches!(w, Wake::Stop) {
                st.stop = true;
                st.event("servo", std::process::id(), "stop requested (SIGINT/SIGTERM)".into());
                break;
            }
            if end_ns.is_some_and(|e| now >= e) {
                break;
            }
            if st.replay && st.stop {
                // The recording ended: the last frames' sets drain in the stop below.
                break;
            }
            if st.print.is_some() && job_finished(st) {
                st.job_over = true;
                // The last drops land within a tick of the sim after their fire.
                let end = now_ns() + DRAIN.as_nanos() as u64;
                while now_ns() < end {
                    let _ = wait(Duration::from_millis(10))?;
                    pump(ports, st);
                }
                if let Some(b) = &bar {
                    b.finish_and_clear();
                }
                eprintln!("servo: the job is done");
                break;
            }
        }
    }
    let measured_s = now_ns().saturating_sub(t_measure) as f64 / 1e9;
    swap::abandon(ports, st);

    // Stop in the reverse order of the start, the camera first (vision instances swapped
    // in came after it), the last frames' centres drained after it.
    let mut order: Vec<usize> = (0..st.children.len()).rev().collect();
    order.sort_by_key(|&i| st.children[i].spec.kind != Some(process_kind::CAMERA));
    for i in order {
        stop_child(ports, st, i);
        if st.children[i].spec.kind == Some(process_kind::CAMERA) {
            let end = now_ns() + DRAIN.as_nanos() as u64;
            while now_ns() < end {
                let _ = wait(Duration::from_millis(10))?;
                pump(ports, st);
            }
        }
    }
    pump(ports, st);
    take_health(ports, st);
    st.collector.settle(true);
    for c in &mut st.children {
        c.join_relays();
    }
    write_status(st, true);
    Ok(measured_s)
}

/// control-proc done (or stopped on a fault) and print-proc with every cup decided, by
/// their last health.
fn job_finished(st: &State) -> bool {
    let health_of = |kind: u8| {
        st.children
            .iter()
            .find(|c| c.spec.kind == Some(kind))
            .and_then(|c| c.health.as_ref().map(|(h, _)| *h))
    };
    let control =
        health_of(process_kind::CONTROL).is_some_and(|h| matches!(h.mode, control_mode::DONE | control_mode::FAULT));
    let print = health_of(process_kind::PRINT).is_some_and(|h| h.mode == 1);
    control && print
}

/// SIGTERM, up to [`STOP_TIMEOUT`] for the exit (draining meanwhile), then SIGKILL.
fn stop_child(ports: &Ports, st: &mut State, i: usize) {
    if st.children[i].exited() {
        return;
    }
    st.children[i].terminate();
    let end = now_ns() + STOP_TIMEOUT.as_nanos() as u64;
    loop {
        st.children[i].poll();
        if st.children[i].exited() {
            break;
        }
        if now_ns() >= end {
            st.children[i].kill();
            break;
        }
        pump(ports, st);
        take_health(ports, st);
        std::thread::sleep(Duration::from_millis(2));
    }
    let c = &st.children[i];
    let (name, pid, status, killed) = (c.spec.name.clone(), c.pid, c.exit_text(), c.killed);
    let term_before_ready = c.ready_ns.is_none() && c.exit.as_ref().and_then(|x| x.signal()) == Some(libc::SIGTERM);
    if term_before_ready {
        // Stopped (a Ctrl-C during the start) before it had set up its signal handling:
        // the default action of SIGTERM is what it got, not a failure of the child.
        st.event(&name, pid, "stopped before it had started (SIGTERM)".into());
    } else if killed {
        let msg = format!("did not exit within {} s of SIGTERM: killed", STOP_TIMEOUT.as_secs());
        st.failed(format!("{name} (pid {pid}) {msg}"));
        st.event(&name, pid, msg);
    } else if status != "exit 0" {
        let msg = format!("ended with {status} after SIGTERM (expected exit 0)");
        st.failed(format!("{name} (pid {pid}) {msg}"));
        st.event(&name, pid, msg);
    }
}
