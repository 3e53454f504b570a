//! `servo bench monitor`: the loop's latency and frame loss with nobody watching, with a
//! monitor attached, and with a stalled one, in phases of one run.
//!
//! A `servo run` of a longer job (64 rows) runs as a child. Once control servoes, the
//! bench cycles three phases of `phase_s` each, over and over until the job ends:
//! - `none`: nothing attached but the bench's own light observer (control's states and
//!   the heartbeats: the same in every phase);
//! - `monitor`: `servo monitor --headless` (drawing 5 times a second into memory: all of a
//!   monitor's work but the terminal's);
//! - `stalled`: a monitor stopped (SIGSTOP) once its node exists: its subscribers on the
//!   frames, centres, states and heartbeats never read again while the machine runs on.
//!
//! Per phase kind it reports control's exposure → command latency (p50, p99, max) and the
//! frames lost: frames control published no state for (gaps in its frame numbers), the
//! camera's lost and late frames and the vision instances' deadline misses (from the
//! heartbeats' counters over the phase). Ratios are against `none` in the same run: the
//! machine's noise is in all three alike.

use crate::tap::{Msg, Scope, Tap};
use anyhow::{anyhow, Context, Result};
use serde::Serialize;
use servo_runtime::hist::{Hist, StatsUs};
use servo_runtime::now_ns;
use shm_schema::{control_mode, process_kind};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

#[derive(Debug, Clone)]
pub struct BenchMonitorOptions {
    pub instance: String,
    pub phase_s: f64,
    /// Extra configuration merged over the bench's job.
    pub config: Option<PathBuf>,
    pub json: Option<PathBuf>,
    /// The monitor's draws a second.
    pub monitor_fps: f64,
}

const PHASES: [&str; 3] = ["none", "monitor", "stalled"];

/// The start of each phase left out.
const SETTLE_NS: u64 = 400_000_000;

/// The bench's job: all 64 rows, 20 cups each (1280), about 20 s of servoing.
const JOB: &str = "[job]\nrows = [0, 63]\ncols = [0, 19]\n\n[run]\nduration_s = 120.0\n";

#[derive(Debug, Default)]
struct Acc {
    latency: Hist,
    phases: u32,
    seconds: f64,
    states: u64,
    /// Frames control published no state for.
    gaps: u64,
    camera_lost: u64,
    camera_late: u64,
    vision_misses: u64,
}

/// One phase kind's figures.
#[derive(Debug, Clone, Serialize)]
pub struct PhaseFigures {
    pub phase: String,
    pub phases: u32,
    pub seconds: f64,
    pub states: u64,
    pub exposure_to_command_us: StatsUs,
    pub frames_without_state: u64,
    pub camera_lost: u64,
    pub camera_late: u64,
    pub vision_deadline_misses: u64,
    /// p50 and p99 latency over the `none` phases'.
    pub p50_ratio: Option<f64>,
    pub p99_ratio: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchMonitorReport {
    pub instance: String,
    pub phase_s: f64,
    pub phases: Vec<PhaseFigures>,
    /// The run's own summary (placement, cups, ...).
    pub run: Option<serde_json::Value>,
}

/// Counters of the heartbeats, per process, at a moment.
fn counters(last: &BTreeMap<(u8, u32), (u32, u64, u64, u64)>) -> (u64, u64, u64) {
    let mut c = (0, 0, 0);
    for ((kind, _), (_, lost, late, misses)) in last {
        match *kind {
            process_kind::CAMERA => {
                c.0 += lost;
                c.1 += late;
            }
            process_kind::VISION => c.2 += misses,
            _ => {}
        }
    }
    c
}

pub fn bench_monitor(o: &BenchMonitorOptions) -> Result<BenchMonitorReport> {
    let exe = std::env::current_exe().context("finding servo")?;
    let dir = std::env::temp_dir().join(format!("servo-bench-monitor-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    if !(o.phase_s.is_finite() && o.phase_s >= 0.8) {
        anyhow::bail!(
            "--phase-s {}: at least 0.8 (the first 0.4 s of each phase is left out)",
            o.phase_s
        );
    }
    // The user's file merged over the bench's job, key by key.
    let mut config: toml::Table = toml::from_str(JOB)?;
    if let Some(p) = &o.config {
        let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        let over: toml::Table = toml::from_str(&text).with_context(|| format!("{}", p.display()))?;
        merge(&mut config, over);
    }
    let config = toml::to_string(&config)?;
    let config_path = dir.join("bench.toml");
    std::fs::write(&config_path, config)?;
    let summary_path = dir.join("summary.json");
    let log = std::fs::File::create(dir.join("run.log"))?;
    let mut run = Command::new(&exe)
        .args(["--instance", &o.instance, "run", "--config"])
        .arg(&config_path)
        .arg("--summary-json")
        .arg(&summary_path)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("starting servo run")?;
    let result = measure(o, &exe, &mut run);
    // However the measurement ended, the run ends with it.
    if run.try_wait()?.is_none() {
        if result.is_err() {
            signal(&run, libc::SIGINT);
        }
        let _ = run.wait();
    }
    let mut report = result?;
    report.run = std::fs::read_to_string(&summary_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    if let Some(p) = &o.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(report)
}

/// `over` into `base`, tables key by key.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// A monitor the bench started: however the bench ends, it is woken (if stopped) and
/// killed, never left stopped holding its subscribers.
struct Watcher(Child);

impl Drop for Watcher {
    fn drop(&mut self) {
        signal(&self.0, libc::SIGCONT);
        signal(&self.0, libc::SIGTERM);
        let end = now_ns() + 2_000_000_000;
        while matches!(self.0.try_wait(), Ok(None)) && now_ns() < end {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn signal(c: &Child, sig: i32) {
    // SAFETY: kill(2) on our own child's pid; no memory is touched.
    unsafe {
        libc::kill(c.id() as i32, sig);
    }
}

fn start_monitor(exe: &Path, instance: &str, fps: f64) -> Result<Watcher> {
    Command::new(exe)
        .args([
            "--instance",
            instance,
            "monitor",
            "--headless",
            "160x48",
            "--fps",
            &fps.to_string(),
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .map(Watcher)
        .context("starting servo monitor")
}

/// Whether the monitor's node exists: it has attached.
fn attached(instance: &str, w: &Watcher) -> bool {
    let node = format!("servo/{instance}/observer/monitor-{}", w.0.id());
    servo_runtime::ipc::live_nodes(instance).contains(&node)
}

fn measure(o: &BenchMonitorOptions, exe: &Path, run: &mut Child) -> Result<BenchMonitorReport> {
    // The run's services exist once its children run: attach when they do.
    let t_start = now_ns();
    while !crate::rundir::is_running(&o.instance) {
        if run.try_wait()?.is_some() || now_ns() - t_start > 30_000_000_000 {
            return Err(anyhow!("servo run did not start (see its log)"));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut tap = Tap::open(&o.instance, "bench", Scope::Loop)?;
    let phase_ns = (o.phase_s.max(0.2) * 1e9) as u64;
    let mut acc: Vec<Acc> = (0..PHASES.len()).map(|_| Acc::default()).collect();
    // (pid, lost, late, deadline misses) per process.
    let mut last: BTreeMap<(u8, u32), (u32, u64, u64, u64)> = BTreeMap::new();
    let mut servoing = false;
    let mut done = false;
    let mut last_frame: Option<u64> = None;
    let (mut phase, mut phase_end, mut phase_start_counters) = (0usize, 0u64, (0, 0, 0));
    let mut child: Option<Watcher> = None;
    let mut stop_at: Option<u64> = None;
    let mut settled = false;
    eprintln!("servo bench monitor: waiting for control to servo");
    loop {
        // Polled every 5 ms (states keep 64, heartbeats 64): the bench's own observer
        // wakes 200 times a second in every phase, not with every set.
        if !tap.sleep(Duration::from_millis(5)) {
            break;
        }
        let now = now_ns();
        let cur = phase;
        // The first 400 ms of each phase are not counted: the monitor's start-up (40-55
        // ms of CPU for a process here) is not its steady cost; the same for every phase.
        let counting = servoing && phase_end > 0 && now + phase_ns >= phase_end + SETTLE_NS;
        tap.poll(|_, m| match m {
            Msg::ControlState(s) => {
                if s.mode == control_mode::SERVO {
                    servoing = true;
                }
                if matches!(s.mode, control_mode::DONE | control_mode::FAULT) {
                    done = true;
                }
                if counting && s.mode == control_mode::SERVO {
                    let a = &mut acc[cur];
                    a.latency.record_between(s.t_ns, s.t_published_ns);
                    a.states += 1;
                    if let Some(l) = last_frame {
                        a.gaps += s.frame_seq.saturating_sub(l + 1).min(100);
                    }
                }
                last_frame = Some(s.frame_seq);
            }
            Msg::Health(h) => {
                let e = last
                    .entry((h.process, h.instance))
                    .or_insert((h.pid, h.lost, h.late, h.deadline_misses));
                if e.0 == h.pid {
                    *e = (h.pid, h.lost, h.late, h.deadline_misses);
                }
            }
            _ => {}
        })?;
        if done || run.try_wait()?.is_some() {
            break;
        }
        if let Some(t) = stop_at {
            if now >= t {
                // Stopped once attached (its node made, its subscribers with it).
                match &child {
                    Some(c) if attached(&o.instance, c) => {
                        signal(&c.0, libc::SIGSTOP);
                        stop_at = None;
                    }
                    Some(_) => stop_at = Some(now + 20_000_000),
                    None => stop_at = None,
                }
            }
        }
        if !settled && phase_end > 0 && now + phase_ns >= phase_end + SETTLE_NS {
            phase_start_counters = counters(&last);
            settled = true;
        }
        if servoing && now >= phase_end {
            // Close the phase that ran, open the next.
            if phase_end > 0 {
                let c = counters(&last);
                let a = &mut acc[phase];
                a.phases += 1;
                a.seconds += phase_ns.saturating_sub(SETTLE_NS) as f64 / 1e9;
                a.camera_lost += c.0.saturating_sub(phase_start_counters.0);
                a.camera_late += c.1.saturating_sub(phase_start_counters.1);
                a.vision_misses += c.2.saturating_sub(phase_start_counters.2);
                drop(child.take());
                phase = (phase + 1) % PHASES.len();
            }
            match PHASES[phase] {
                "monitor" => child = Some(start_monitor(exe, &o.instance, o.monitor_fps)?),
                "stalled" => {
                    child = Some(start_monitor(exe, &o.instance, o.monitor_fps)?);
                    // Stopped once attached: looked for from 100 ms on.
                    stop_at = Some(now_ns() + 100_000_000);
                }
                _ => {}
            }
            settled = false;
            phase_end = now_ns() + phase_ns;
        }
    }
    // A phase cut short by the job's end is left out (its latencies stay: they are real).
    drop(child.take());
    drop(tap);
    let none = acc[0].latency.stats_us();
    let phases = acc
        .into_iter()
        .zip(PHASES)
        .map(|(a, name)| {
            let s = a.latency.stats_us();
            let ratio = |x: f64, y: f64| (y > 0.0 && a.states > 0).then(|| x / y);
            PhaseFigures {
                phase: name.to_string(),
                phases: a.phases,
                seconds: a.seconds,
                states: a.states,
                p50_ratio: ratio(s.p50, none.p50),
                p99_ratio: ratio(s.p99, none.p99),
                exposure_to_command_us: s,
                frames_without_state: a.gaps,
                camera_lost: a.camera_lost,
                camera_late: a.camera_late,
                vision_deadline_misses: a.vision_misses,
            }
        })
        .collect();
    Ok(BenchMonitorReport {
        instance: o.instance.clone(),
        phase_s: o.phase_s,
        phases,
        run: None,
    })
}

impl BenchMonitorReport {
    pub fn text(&self) -> String {
        let mut s = format!(
            "bench monitor of instance {}: phases of {} s, cycled none → monitor → stalled\n",
            self.instance, self.phase_s
        );
        s.push_str(&format!(
            "{:<9} {:>6} {:>7} {:>8} {:>8} {:>8} {:>6} {:>6} {:>9} {:>6} {:>6} {:>7}\n",
            "phase",
            "count",
            "states",
            "p50 µs",
            "p99 µs",
            "max µs",
            "p50 ×",
            "p99 ×",
            "no state",
            "lost",
            "late",
            "misses"
        ));
        for p in &self.phases {
            let r = |x: Option<f64>| x.map_or("-".into(), |v| format!("{v:.2}"));
            let l = &p.exposure_to_command_us;
            s.push_str(&format!(
                "{:<9} {:>6} {:>7} {:>8.1} {:>8.1} {:>8.1} {:>6} {:>6} {:>9} {:>6} {:>6} {:>7}\n",
                p.phase,
                p.phases,
                p.states,
                l.p50,
                l.p99,
                l.max,
                r(p.p50_ratio),
                r(p.p99_ratio),
                p.frames_without_state,
                p.camera_lost,
                p.camera_late,
                p.vision_deadline_misses
            ));
        }
        if let Some(run) = &self.run {
            let cups = &run["cups"];
            let pl = &run["placement_um"];
            s.push_str(&format!(
                "the run: {} of {} cups printed, placement max {} µm, exit code {}\n",
                cups["printed"], cups["total"], pl["max"], run["exit_code"]
            ));
        }
        s
    }
}
