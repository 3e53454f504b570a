//! The report of a run: printed for people, written as JSON with `--summary-json`.
//!
//! JSON schema (keys are never renamed; new ones may be added):
//! ```json
//! {"instance": "line0", "duration_s": 3.0, "exit_code": 0,
//!  "frames": {"published": 3050, "lost": 0, "late": 0,
//!             "lost_at_camera": 0, "without_centres": 0},
//!  "centres": {"published": 3050, "received": 3050, "distinct_frames": 3050,
//!              "duplicates": 0, "stale": 0, "sets_without_truth": 0, "sets_not_roi": 0,
//!              "silences": 0, "per_second": [990, 1000, 1000, 60],
//!              "vision_error_px": {"rms": 0.01, "max": 0.05, "mean": 0.008, "matched": 27000,
//!                                  "false_cups": 0, "missed_cups": 0, "ignored_cups": 0,
//!                                  "sets": 3050}},
//!  "latency_us": {"exposure_to_published": S, "published_to_centres": S,
//!                 "exposure_to_centres": S, "frame_to_vision": S, "vision_processing": S,
//!                 "centres_to_servo": S, "transport": S},
//!  "cpu": {"servo": C, "sim-proc": C, "camera-proc": C, "vision-proc": C},
//!  "processes": [{"name": "camera-proc", "pid": 1, "core": null, "supervised": true,
//!                 "exit": "exit 0", "killed": false, "items": 3050, "lost": 0, "late": 0,
//!                 "deadline_misses": 0, "errors": 0, "last_error": "",
//!                 "processing_us": S, "latency_us": S}],
//!  "deadline_misses": 0,
//!  "events": [{"t_s": 1.2, "process": "vision-proc", "pid": 5, "what": "exited: signal 9 (SIGKILL)"}],
//!  "leftover": {"nodes": [], "services": []},
//!  "job": {"mode": "on-the-fly", "speed_mm_s": 20.0, "control_mode": "done", "drops": 199,
//!          "homing_s": 1.9, "folder": "servo-runs/line0-1765950000"},
//!  "cups": {"total": 200, "printed": 199, "skipped": {"outside tolerance": 1}, "double_fired": 0},
//!  "placement_um": E, "landed_um": E, "tracking_um": E,
//!  "faults": {"restarts": {"control-proc": 1}, "frames_without_centres": 41,
//!             "max_recovery_ms": 63.0, "job_resumed": 1}}
//! ```
//! (`job`, `cups`, `placement_um`, `landed_um`, `tracking_um` are null when the run does not
//! print; `latency_us` then also holds `exposure_to_command`), with
//! E = `{"count": n, "rms": µm, "p99": µm, "max": µm}`.
//! with S = `{"count": n, "p50": µs, "p99": µs, "p999": µs, "max": µs}` and
//! C = `{"percent": %, "cpu_s": s, "wall_s": s}`. `vision_error_px.rms`/`max`/`mean` are
//! null when no cup was matched. Sources: `frames.published`/`late`/`lost_at_camera` and
//! `exposure_to_published` are camera-proc's last health; `frames.lost` = `lost_at_camera` +
//! `without_centres` (frames published that never produced a centre set here, not below 0);
//! `centres.published` is the sum of every vision-proc's last health `items` (those started
//! by hand included); the other hops are measured here on each received centre set.

use serde::Serialize;
use servo_runtime::hist::StatsUs;
use shm_schema::Percentiles;
use std::collections::BTreeMap;

/// Processes that died during the run and what it cost.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Faults {
    /// Restarts per process (by its name in `processes`).
    pub restarts: BTreeMap<String, u32>,
    /// Frames of the job (on the ROI) for which no centre set reached control (from any
    /// vision instance; a frame the camera did not take counts too), over every
    /// control-proc of the run, the frames of a control-proc's own downtime included (its
    /// successor follows them from vision's history).
    pub frames_without_centres: u64,
    /// The longest time from a death to the restarted process's first useful output
    /// (frames, centres, commands, fires: its health says running), ms.
    pub max_recovery_ms: f64,
    /// Times the job resumed after a stop for lost centres.
    pub job_resumed: u64,
}

/// The run's frames.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Frames {
    pub published: u64,
    pub lost: u64,
    pub late: u64,
    pub lost_at_camera: u64,
    pub without_centres: u64,
}

/// The vision error against the truth, px.
#[derive(Debug, Clone, Default, Serialize)]
pub struct VisionError {
    pub rms: Option<f64>,
    pub max: Option<f64>,
    pub mean: Option<f64>,
    pub matched: u64,
    pub false_cups: u64,
    pub missed_cups: u64,
    pub ignored_cups: u64,
    pub sets: u64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Centres {
    pub published: u64,
    pub received: u64,
    pub distinct_frames: u64,
    pub duplicates: u64,
    pub stale: u64,
    pub sets_without_truth: u64,
    pub sets_not_roi: u64,
    /// Times the centres stopped for longer than the silence limit.
    pub silences: u64,
    /// Centre sets received in each second of the run (from the start of the first child).
    pub per_second: Vec<u64>,
    pub vision_error_px: VisionError,
}

/// Latencies of each hop, µs.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LatencyUs {
    pub exposure_to_published: StatsUs,
    pub published_to_centres: StatsUs,
    pub exposure_to_centres: StatsUs,
    pub frame_to_vision: StatsUs,
    pub vision_processing: StatsUs,
    pub centres_to_servo: StatsUs,
    /// `published_to_centres` less each set's own `vision_processing`: the two hops and
    /// vision-proc's handling around its algorithm.
    pub transport: StatsUs,
    /// The frame's mid-exposure to control's command (and state) for it.
    pub exposure_to_command: StatsUs,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Cpu {
    pub percent: f64,
    pub cpu_s: f64,
    pub wall_s: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct ProcSummary {
    pub name: String,
    pub pid: u32,
    pub core: Option<u32>,
    pub supervised: bool,
    pub exit: Option<String>,
    pub killed: bool,
    pub items: u64,
    pub lost: u64,
    pub late: u64,
    pub deadline_misses: u64,
    pub errors: u64,
    pub last_error: String,
    pub processing_us: StatsUs,
    pub latency_us: StatsUs,
}

/// Something that happened during the run.
#[derive(Debug, Clone, Serialize)]
pub struct Event {
    /// Since the run started, s.
    pub t_s: f64,
    pub process: String,
    pub pid: u32,
    pub what: String,
}

/// Nodes and services of the instance still there after every child was reaped.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Leftover {
    pub nodes: Vec<String>,
    pub services: Vec<String>,
}

/// The job's cups: every cup of the region printed or skipped with a reason.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Cups {
    pub total: u64,
    pub printed: u64,
    pub skipped: BTreeMap<String, u64>,
    /// Cups fired more than once (the printhead's count): must be 0.
    pub double_fired: u64,
}

/// Lengths of 2-D errors, µm.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ErrorUm {
    pub count: u64,
    pub rms: Option<f64>,
    pub p99: Option<f64>,
    pub max: Option<f64>,
}

impl ErrorUm {
    pub fn of(mut v: Vec<f64>) -> Self {
        v.retain(|x| x.is_finite());
        if v.is_empty() {
            return Self::default();
        }
        v.sort_by(f64::total_cmp);
        let n = v.len();
        Self {
            count: n as u64,
            rms: Some((v.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt()),
            p99: Some(v[((n as f64 * 0.99).ceil() as usize).clamp(1, n) - 1]),
            max: Some(v[n - 1]),
        }
    }
}

/// How the job went.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Job {
    pub mode: String,
    pub speed_mm_s: f64,
    /// control-proc's last mode ("done", "fault", ...).
    pub control_mode: String,
    /// Drops reported by the printhead.
    pub drops: u64,
    /// Calibration and homing on full frames, from control's first homing state to its
    /// last, s (null without homing).
    pub homing_s: Option<f64>,
    /// The run folder with report.json and the journal.
    pub folder: String,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Summary {
    pub instance: String,
    /// Wall time from the start of camera-proc to the stop, s.
    pub duration_s: f64,
    pub exit_code: u8,
    pub frames: Frames,
    pub centres: Centres,
    pub latency_us: LatencyUs,
    pub cpu: BTreeMap<String, Cpu>,
    pub processes: Vec<ProcSummary>,
    pub deadline_misses: u64,
    pub events: Vec<Event>,
    pub leftover: Leftover,
    /// The print job (when the run prints: `run.print`).
    pub job: Option<Job>,
    pub cups: Option<Cups>,
    /// Where the nozzle pointed at each drop's landing against the cup's true centre.
    pub placement_um: Option<ErrorUm>,
    /// Where the drop landed (with its own direction error).
    pub landed_um: Option<ErrorUm>,
    /// Control's reference − estimate, per frame while servoing on a pass or at a cup.
    pub tracking_um: Option<ErrorUm>,
    pub faults: Faults,
    /// `servo replay`: what was played (null for a live run).
    pub replay: Option<ReplayInfo>,
}

/// The recording a replay played, and how.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ReplayInfo {
    pub recording: String,
    pub speed: f64,
    /// The algorithm vision ran on the recorded frames.
    pub algorithm: String,
}

/// Health percentiles (ns) in the summary's form (µs).
pub fn stats_of(p: &Percentiles) -> StatsUs {
    let us = |ns: u32| f64::from(ns) / 1000.0;
    StatsUs {
        count: p.count,
        p50: us(p.p50_ns),
        p99: us(p.p99_ns),
        p999: us(p.p999_ns),
        max: us(p.max_ns),
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.digits$}"))
}

impl Summary {
    /// The report for people, on stdout.
    pub fn print(&self) {
        let f = &self.frames;
        let c = &self.centres;
        let e = &c.vision_error_px;
        println!(
            "servo run of instance {}: {:.1} s measured",
            self.instance, self.duration_s
        );
        println!(
            "frames   published {}, lost {} (camera {}, without centres {}), late {}",
            f.published, f.lost, f.lost_at_camera, f.without_centres, f.late
        );
        println!(
            "centres  published {}, received {} ({} frames), {} silences",
            c.published, c.received, c.distinct_frames, c.silences
        );
        println!(
            "vision   error rms {} px, max {} px over {} cups of {} sets; {} false, {} missed, {} not scored",
            opt(e.rms, 4),
            opt(e.max, 4),
            e.matched,
            e.sets,
            e.false_cups,
            e.missed_cups,
            e.ignored_cups
        );
        println!("latency (µs)              count      p50      p99     p999      max");
        let l = &self.latency_us;
        for (name, s) in [
            ("exposure → published", &l.exposure_to_published),
            ("frame → vision", &l.frame_to_vision),
            ("vision processing", &l.vision_processing),
            ("centres → servo", &l.centres_to_servo),
            ("published → centres", &l.published_to_centres),
            ("  less processing", &l.transport),
            ("exposure → centres", &l.exposure_to_centres),
        ] {
            println!(
                "  {name:<22} {:>8} {:>8.1} {:>8.1} {:>8.1} {:>8.1}",
                s.count, s.p50, s.p99, s.p999, s.max
            );
        }
        println!("cpu");
        for (name, cpu) in &self.cpu {
            println!(
                "  {name:<22} {:>6.1} %  ({:.2} s of {:.2} s)",
                cpu.percent, cpu.cpu_s, cpu.wall_s
            );
        }
        println!("processes");
        for p in &self.processes {
            println!(
                "  {:<16} pid {:>7} core {:>3} {:<10} items {:>8} lost {:>5} late {:>5} deadline misses {:>4} errors {:>3}{}",
                p.name,
                p.pid,
                p.core.map_or("-".into(), |c| c.to_string()),
                p.exit.clone().unwrap_or_else(|| "running".into()),
                p.items,
                p.lost,
                p.late,
                p.deadline_misses,
                p.errors,
                if p.last_error.is_empty() { String::new() } else { format!(" last error: {}", p.last_error) }
            );
        }
        if let (Some(j), Some(c)) = (&self.job, &self.cups) {
            println!(
                "job      {} at {} mm/s, control {}: {} of {} cups printed, skipped {:?}, {} fired twice; folder {}",
                j.mode, j.speed_mm_s, j.control_mode, c.printed, c.total, c.skipped, c.double_fired, j.folder
            );
            if let Some(h) = j.homing_s {
                println!("  homing                 {h:.2} s (calibration and homing on full frames)");
            }
            let show = |name: &str, e: &Option<ErrorUm>| {
                if let Some(e) = e {
                    println!(
                        "  {name:<22} rms {} p99 {} max {} µm over {}",
                        opt(e.rms, 3),
                        opt(e.p99, 3),
                        opt(e.max, 3),
                        e.count
                    );
                }
            };
            show("placement (aim)", &self.placement_um);
            show("landed", &self.landed_um);
            show("tracking", &self.tracking_um);
            let l = &self.latency_us.exposure_to_command;
            println!(
                "  exposure → command     {:>8} {:>8.1} {:>8.1} {:>8.1} {:>8.1} µs (count p50 p99 p999 max)",
                l.count, l.p50, l.p99, l.p999, l.max
            );
        }
        let fl = &self.faults;
        if !fl.restarts.is_empty() || fl.frames_without_centres > 0 {
            println!(
                "faults   restarts {:?}; {} frames without centres at control; longest recovery {:.0} ms; job resumed {} times",
                fl.restarts, fl.frames_without_centres, fl.max_recovery_ms, fl.job_resumed
            );
        }
        if !self.events.is_empty() {
            println!("events");
            for ev in &self.events {
                println!("  {:>8.3} s  {} (pid {}): {}", ev.t_s, ev.process, ev.pid, ev.what);
            }
        }
        if !self.leftover.nodes.is_empty() || !self.leftover.services.is_empty() {
            println!(
                "leftover nodes {:?}, services {:?}",
                self.leftover.nodes, self.leftover.services
            );
        }
    }
}
