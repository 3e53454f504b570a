//! `servo`: the one command a user runs (DESIGN.md §2).
//!
//! Exit codes: 0 success; 1 a runtime failure (a child failed to start, died, had to be
//! killed; the instance is already running; `servo status` of an instance that is not
//! running); 2 a configuration or usage error (the message names the file and the key).

use clap::{Parser, Subcommand};
use servo_runtime::config::Config;
use shm_schema::DEFAULT_INSTANCE;
use std::path::PathBuf;
use std::process::ExitCode;
use supervisor::run::{Failure, RunOptions};
use supervisor::{bench, clocks, run, rundir, status};

#[derive(Parser, Debug)]
#[command(
    name = "servo",
    version,
    about = "Runs, watches and measures the servo machine's processes",
    after_help = "Exit codes: 0 success; 1 runtime failure (a child failed to start or died, the instance is \
                  already running, status of an instance not running); 2 configuration or usage error.\n\
                  Child binaries are looked for beside servo, or in $SERVO_BIN_DIR."
)]
struct Cli {
    /// Instance: all services live under servo/<instance>/, the run directory is
    /// $XDG_RUNTIME_DIR/servo/<instance>/ (or /tmp/servo-<uid>/<instance>/); two instances
    /// never meet.
    #[arg(long, global = true, default_value = DEFAULT_INSTANCE)]
    instance: String,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Print the effective configuration (TOML): the embedded default with FILE merged over it.
    Config {
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Start sim-proc, vision-proc × N and camera-proc, measure the chain, stop them in
    /// order and print a summary. Ctrl-C (SIGINT) or SIGTERM stops the run cleanly.
    Run {
        /// Partial configuration (TOML) merged over the default.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seconds of frames: from the start of camera-proc to its stop (overrides run.duration_s;
        /// 0 = until Ctrl-C).
        #[arg(long)]
        duration: Option<f64>,
        /// Also write the summary as JSON to FILE (schema: frames, centres, latency_us, cpu, ...).
        #[arg(long, value_name = "FILE")]
        summary_json: Option<PathBuf>,
        /// Chaos: SIGKILL random processes (camera, vision, control, print) at random
        /// times of the job, from this seed; the summary's `faults` says what it cost.
        #[arg(long, value_name = "SEED")]
        chaos: Option<u64>,
        /// With --chaos: how many kills.
        #[arg(long, default_value_t = 20, requires = "chaos")]
        chaos_kills: u32,
        /// With --chaos: the mean time between kills, ms (each ± half of it).
        #[arg(long, default_value_t = 250.0, requires = "chaos")]
        chaos_interval_ms: f64,
        /// Write estimate.csv (control's estimate of every frame beside the simulator's
        /// truth of it) and stage.csv (the stage's truth and control's commands) into the
        /// run folder; kept in memory until the end, about 0.5 kB a frame (30 MB a minute):
        /// for jobs, not for runs of hours.
        #[arg(long)]
        trace: bool,
        /// The camera (overrides camera.source): "sim" renders the world in camera-proc;
        /// "gige-sim" hosts a simulated GigE Vision camera (gige-sim) that camera-proc
        /// takes through aravis over loopback; "aravis" is a real one (camera.gige.device).
        /// Both GigE choices need the build's gige feature.
        #[arg(long, value_name = "SOURCE")]
        camera: Option<String>,
    },
    /// List the processes of a running instance (from its status.json, pids checked now).
    /// Exits 1 when the instance is not running (with --json after printing
    /// {"instance": ..., "running": false, "processes": []}).
    Status {
        /// JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The whole machine in one process on a simulated clock (deterministic, faster than
    /// real time): the job of the configuration, then its placement figures.
    Lockstep {
        #[arg(long)]
        config: Option<PathBuf>,
        /// Longest simulated time, s.
        #[arg(long, default_value_t = 120.0)]
        max_s: f64,
    },
    /// Swap the vision instances of a running `servo run` without stopping motion: new
    /// instances start with the algorithm (or binary), the new active one's centres are
    /// compared with the active one's for `--frames` frames, control and print switch to it
    /// at a frame boundary, and the old instances stop. Prints each step; exits 0 when done,
    /// 1 when refused or failed (nothing changed then: the old instances stay active).
    SwapVision {
        /// bbox, ruler, cog or edgefit (default: the configured one).
        #[arg(long)]
        algo: Option<String>,
        /// Another vision-proc binary (same command line and schema).
        #[arg(long, value_name = "PATH")]
        binary: Option<PathBuf>,
        /// Frames to compare before the switch (default vision.swap_frames).
        #[arg(long)]
        frames: Option<u32>,
        /// 99 % of the cups must be within this of the active one's, px (default
        /// vision.swap_tolerance_px).
        #[arg(long)]
        tolerance_px: Option<f64>,
        /// Give up waiting for the end after this long, s.
        #[arg(long, default_value_t = 60.0)]
        timeout: f64,
        /// Print the last reply as JSON: {"state", "active", "from_frame", "compared",
        /// "differing", "p99_px", "max_px", "message"}.
        #[arg(long)]
        json: bool,
    },
    /// Watch a running instance in the terminal: its processes (state, rates, processing
    /// percentiles, deadline misses), the frame with its cups (+ measured, x filled from
    /// the grid, o rejected), the tracking and placement errors, the print progress. Keys:
    /// p pause, s save the frame as PNG with its cups, a swap the vision algorithm (through
    /// the supervisor), q quit. Read-only subscribers (safe overflow: a monitor held up
    /// never holds a publisher up), at idle priority; what its draws cost the loop on a
    /// small machine, `servo bench monitor` measures.
    Monitor {
        /// Draws a second (a draw took 0.9 ms here, which a 2-core machine's loop feels:
        /// `servo bench monitor`).
        #[arg(long, default_value_t = 5.0)]
        fps: f64,
        /// Where `s` saves frames (frame-<instance>-<seq>.png).
        #[arg(long, default_value = ".")]
        save_dir: PathBuf,
        /// Without a terminal: draw into memory (COLSxROWS, default 160x48) and print the
        /// last screen as text at the end (--duration or Ctrl-C).
        #[arg(long, value_name = "COLSxROWS", num_args = 0..=1, default_missing_value = "160x48")]
        headless: Option<String>,
        /// Stop after this long, s.
        #[arg(long)]
        duration: Option<f64>,
        /// With --headless: also save the last frame on view as PNG into --save-dir.
        #[arg(long, requires = "headless")]
        save_frame: bool,
    },
    /// Record a running instance: its frames and every message, with the time each was
    /// taken, into one file (format: docs/recording.md). Read-only subscribers (safe
    /// overflow: never holding a publisher up), at nice 10. Ends at --duration, Ctrl-C,
    /// the size bound or the instance's end.
    Record {
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// Seconds to record (default: until Ctrl-C or the instance's end).
        #[arg(long)]
        duration: Option<f64>,
        /// The file's size bound, MB (10⁶ bytes): recording stops before passing it.
        #[arg(long, default_value_t = 2000.0)]
        max_mb: f64,
    },
    /// Play a recording (`servo record`) through camera-proc's replay source: vision-proc
    /// measures the recorded frames on their recorded schedule, and servo scores the
    /// centres against the recorded truth of each frame, as in a live run (no world, no
    /// job: control's commands cannot move recorded frames). Prints the summary.
    Replay {
        /// The recording.
        file: PathBuf,
        /// bbox, ruler, cog or edgefit (default: the recorded run's).
        #[arg(long)]
        algo: Option<String>,
        /// 1 on the recorded schedule, 2 twice as fast.
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// A configuration merged over the default instead of the recorded one.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Also write the summary as JSON to FILE (the schema of `servo run`'s, with
        /// `replay`: recording, speed, algorithm).
        #[arg(long, value_name = "FILE")]
        summary_json: Option<PathBuf>,
    },
    /// Two vision algorithms on the ROI frames of one recording, side by side: each frame
    /// through vision-proc's worker once per algorithm (`recorded`: the sets the run
    /// published), each scored against the recorded truth, and the two against each other.
    Compare {
        /// The recording (`servo record`).
        file: PathBuf,
        /// bbox, ruler, cog, edgefit or recorded.
        #[arg(long, default_value = "edgefit")]
        a: String,
        #[arg(long, default_value = "cog")]
        b: String,
        /// At most this many ROI frames.
        #[arg(long)]
        frames: Option<u64>,
        /// Frames listed side by side: the first half of them, then the most different.
        #[arg(long, default_value_t = 20)]
        rows: usize,
        /// Also write the comparison as JSON to FILE.
        #[arg(long, value_name = "FILE")]
        json: Option<PathBuf>,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        bench: BenchCmd,
    },
}

#[derive(Subcommand, Debug)]
enum BenchCmd {
    /// Run the chain as `servo run` does and, in the same run, a raw iceoryx2
    /// publisher → subscriber pair with the same payload, rate and wait; compare the hops.
    Pipeline {
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seconds of frames (from the start of camera-proc).
        #[arg(long, default_value_t = 10.0)]
        duration: f64,
        /// Write the comparison as JSON to FILE.
        #[arg(long, value_name = "FILE")]
        json: Option<PathBuf>,
    },
    /// The loop's latency (control's exposure → command) and frame loss with nobody
    /// watching, with `servo monitor` attached, and with a monitor stalled (SIGSTOP),
    /// in phases cycled over one run of a 64-row job; ratios against the unwatched phases.
    Monitor {
        /// Seconds per phase, at least 0.8 (the first 0.4 s of each not counted).
        #[arg(long, default_value_t = 1.5)]
        phase_s: f64,
        /// Configuration merged over the bench's job.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Write the figures as JSON to FILE.
        #[arg(long, value_name = "FILE")]
        json: Option<PathBuf>,
        /// The monitor's draws a second.
        #[arg(long, default_value_t = 5.0)]
        monitor_fps: f64,
    },
    /// How often this machine holds a 1 kHz frame clock off its core: one clock, and two
    /// clocks on two cores (camera-proc's `cores.camera`), pinned and unpinned.
    Clocks(clocks::Clocks),
    /// (internal) The raw pair's publisher.
    #[command(hide = true)]
    RawPub {
        /// Samples per second (absolute-time sleeps).
        #[arg(long, default_value_t = 1000.0)]
        rate_hz: f64,
    },
    /// (internal) The raw pair's subscriber; writes its histogram to FILE at SIGTERM.
    #[command(hide = true)]
    RawSub {
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// A sample published later than this after its due time is late, µs.
        #[arg(long, default_value_t = 500.0)]
        late_after_us: f64,
    },
}

/// `servo run` or `servo replay`: the run, its summary printed (and written as JSON).
fn run_and_report(opts: &RunOptions, summary_json: Option<&std::path::Path>) -> ExitCode {
    let r = match run::run(opts) {
        Ok(r) => r,
        Err(f) => return report(f),
    };
    r.summary.print();
    if let Some(path) = summary_json {
        if let Err(e) = write_json(path, &r.summary) {
            eprintln!("servo: writing {}: {e:#}", path.display());
            return ExitCode::from(1);
        }
    }
    if let Some(f) = &r.failure {
        eprintln!("servo: {f}");
    }
    ExitCode::from(r.summary.exit_code)
}

fn write_json(path: &std::path::Path, v: &impl serde::Serialize) -> anyhow::Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(v)?)?;
    Ok(())
}

fn report(f: Failure) -> ExitCode {
    eprintln!("servo: {:#}", f.error);
    ExitCode::from(f.code)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Err(e) = rundir::check_instance(&cli.instance) {
        eprintln!("servo: {e:#}");
        return ExitCode::from(2);
    }
    match cli.command {
        Cmd::Monitor {
            fps,
            save_dir,
            headless,
            duration,
            save_frame,
        } => {
            let size = match headless.as_deref().map(|s| s.split_once('x')) {
                None => None,
                Some(Some((w, h))) => match (w.parse::<u16>(), h.parse::<u16>()) {
                    (Ok(w), Ok(h)) if (60..=1000).contains(&w) && (20..=500).contains(&h) => Some((w, h)),
                    _ => {
                        eprintln!("servo: --headless {w}x{h}: at least 60x20 and at most 1000x500");
                        return ExitCode::from(2);
                    }
                },
                Some(None) => {
                    eprintln!("servo: --headless takes COLSxROWS, e.g. 160x48");
                    return ExitCode::from(2);
                }
            };
            let opts = supervisor::monitor::MonitorOptions {
                instance: cli.instance,
                fps,
                save_dir: save_dir.clone(),
                headless: size,
                duration_s: duration,
                save_last: save_frame,
            };
            match supervisor::monitor::monitor(&opts) {
                Ok(text) => {
                    print!("{text}");
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("servo: {e:#}");
                    ExitCode::from(1)
                }
            }
        }
        Cmd::Record { out, duration, max_mb } => {
            if !(max_mb.is_finite() && max_mb > 0.0) || duration.is_some_and(|d| !(d.is_finite() && d > 0.0)) {
                eprintln!("servo: --max-mb and --duration must be positive numbers");
                return ExitCode::from(2);
            }
            let opts = supervisor::record::RecordOptions {
                instance: cli.instance,
                out,
                duration_s: duration,
                max_bytes: (max_mb * 1e6) as u64,
            };
            printed(supervisor::record::record(&opts).map(|r| r.text()))
        }
        Cmd::Replay {
            file,
            algo,
            speed,
            config,
            summary_json,
        } => {
            let opts = RunOptions {
                instance: cli.instance,
                config,
                replay: Some(run::ReplayOptions {
                    recording: file,
                    speed,
                    algorithm: algo,
                }),
                ..RunOptions::default()
            };
            run_and_report(&opts, summary_json.as_deref())
        }
        Cmd::Compare {
            file,
            a,
            b,
            frames,
            rows,
            json,
        } => match supervisor::compare::compare(&file, &a, &b, frames, rows) {
            Ok(c) => {
                print!("{}", c.text());
                if let Some(path) = json {
                    if let Err(e) = write_json(&path, &c) {
                        eprintln!("servo: writing {}: {e:#}", path.display());
                        return ExitCode::from(1);
                    }
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("servo: {e:#}");
                ExitCode::from(2)
            }
        },
        Cmd::Config { config } => match Config::load(config.as_deref()) {
            Ok(c) => {
                print!("{}", c.to_toml());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("servo: {e:#}");
                ExitCode::from(2)
            }
        },
        Cmd::Run {
            config,
            duration,
            summary_json,
            chaos,
            chaos_kills,
            chaos_interval_ms,
            trace,
            camera,
        } => {
            if !(chaos_interval_ms.is_finite() && chaos_interval_ms > 0.0) {
                eprintln!("servo: --chaos-interval-ms {chaos_interval_ms}: must be > 0");
                return ExitCode::from(2);
            }
            let opts = RunOptions {
                instance: cli.instance,
                config,
                duration_s: duration,
                bench_raw: false,
                chaos: chaos.map(|seed| run::Chaos {
                    seed,
                    kills: chaos_kills,
                    interval_ms: chaos_interval_ms,
                }),
                trace,
                replay: None,
                camera,
            };
            run_and_report(&opts, summary_json.as_deref())
        }
        Cmd::Lockstep { config, max_s } => {
            let run = || -> anyhow::Result<()> {
                let c = Config::load(config.as_deref())?;
                let t = std::time::Instant::now();
                let o = supervisor::lockstep::run(&c, Default::default(), None, max_s)?;
                let (rms, p99, max) = supervisor::lockstep::placement(&o.landings, false);
                let (lrms, lp99, lmax) = supervisor::lockstep::placement(&o.landings, true);
                let n = o.tracking.len().max(1) as f64;
                let tr = (o
                    .tracking
                    .iter()
                    .map(|t| t.1[0] * t.1[0] + t.1[1] * t.1[1])
                    .sum::<f64>()
                    / n)
                    .sqrt();
                let es = (o
                    .tracking
                    .iter()
                    .map(|t| t.2[0] * t.2[0] + t.2[1] * t.2[1])
                    .sum::<f64>()
                    / n)
                    .sqrt();
                println!(
                    "{} frames ({:.2} s simulated, {:.1} s wall), mode {} {:?}",
                    o.frames,
                    o.duration_s,
                    t.elapsed().as_secs_f64(),
                    shm_schema::control_mode::name(o.final_mode),
                    o.stop_reason
                );
                println!(
                    "cups {} printed {} skipped {:?} drops {}",
                    o.cups_total,
                    o.printed,
                    o.skipped,
                    o.landings.len()
                );
                println!("aim error µm: rms {rms:.3} p99 {p99:.3} max {max:.3}; landed: rms {lrms:.3} p99 {lp99:.3} max {lmax:.3}");
                println!("tracking (ref − estimate) rms {tr:.3} µm; estimate − truth rms {es:.3} µm");
                if std::env::var_os("SERVO_LOCKSTEP_DUMP").is_some() {
                    for e in &o.journal {
                        if let print_proc::Entry::Skipped { .. } = e {
                            println!("{e:?}");
                        }
                    }
                    for l in &o.landings {
                        println!(
                            "drop ({}, {}) aim [{:+.3}, {:+.3}] late {}",
                            l.drop.fire.row, l.drop.fire.col, l.aim_error_um[0], l.aim_error_um[1], l.drop.fire.late
                        );
                    }
                    for t in o.tracking.iter().step_by(10) {
                        println!(
                            "track {} ref-est [{:+.3}, {:+.3}] est-true [{:+.3}, {:+.3}]",
                            t.0, t.1[0], t.1[1], t.2[0], t.2[1]
                        );
                    }
                }
                Ok(())
            };
            match run() {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("servo: {e:#}");
                    ExitCode::from(2)
                }
            }
        }
        Cmd::SwapVision {
            algo,
            binary,
            frames,
            tolerance_px,
            timeout,
            json,
        } => swap_vision(&cli.instance, algo, binary, frames, tolerance_px, timeout, json),
        Cmd::Status { json } => match status::command(&cli.instance, json) {
            Ok(code) => ExitCode::from(code),
            Err(e) => {
                eprintln!("servo: {e:#}");
                ExitCode::from(1)
            }
        },
        Cmd::Bench { bench } => match bench {
            BenchCmd::Clocks(c) => match clocks::clocks(&c, c.json.as_deref()) {
                Ok(code) => ExitCode::from(code),
                Err(e) => {
                    eprintln!("servo: {e:#}");
                    ExitCode::from(2)
                }
            },
            BenchCmd::Pipeline { config, duration, json } => {
                let opts = RunOptions {
                    instance: cli.instance,
                    config,
                    duration_s: Some(duration),
                    bench_raw: true,
                    ..RunOptions::default()
                };
                match bench::pipeline(&opts, json.as_deref()) {
                    Ok(code) => ExitCode::from(code),
                    Err(f) => report(f),
                }
            }
            BenchCmd::Monitor {
                phase_s,
                config,
                json,
                monitor_fps,
            } => {
                let o = supervisor::bench_monitor::BenchMonitorOptions {
                    instance: cli.instance,
                    phase_s,
                    config,
                    json,
                    monitor_fps,
                };
                printed(supervisor::bench_monitor::bench_monitor(&o).map(|r| r.text()))
            }
            BenchCmd::RawPub { rate_hz } => child_result(bench::raw_pub(&cli.instance, rate_hz)),
            BenchCmd::RawSub { out, late_after_us } => child_result(bench::raw_sub(&cli.instance, &out, late_after_us)),
        },
    }
}

fn swap_vision(
    instance: &str,
    algo: Option<String>,
    binary: Option<PathBuf>,
    frames: Option<u32>,
    tolerance_px: Option<f64>,
    timeout_s: f64,
    json: bool,
) -> ExitCode {
    let algorithm = match algo.as_deref().map(|a| (a, servo_runtime::config::vision_algorithm(a))) {
        None => None,
        Some((_, Some(code))) => Some(code),
        Some((a, None)) => {
            eprintln!("servo: --algo {a:?}: expected bbox, ruler, cog or edgefit");
            return ExitCode::from(2);
        }
    };
    if tolerance_px.is_some_and(|t| !(t.is_finite() && t > 0.0)) || frames == Some(0) {
        eprintln!("servo: --tolerance-px must be > 0 and --frames ≥ 1");
        return ExitCode::from(2);
    }
    let binary = match binary.map(|b| std::fs::canonicalize(&b).map_err(|e| (b, e))) {
        None => None,
        Some(Ok(b)) => Some(b.display().to_string()),
        Some(Err((b, e))) => {
            eprintln!("servo: --binary {}: {e}", b.display());
            return ExitCode::from(2);
        }
    };
    let args = supervisor::swap::SwapArgs {
        algorithm,
        binary,
        frames,
        tolerance_px,
        timeout_s,
    };
    let r = supervisor::swap::request(instance, &args, |r| {
        if !json {
            println!("{}: {}", shm_schema::reply_state::name(r.state), r.message());
        }
    });
    match r {
        Ok(r) => {
            if json {
                let v = serde_json::json!({
                    "state": shm_schema::reply_state::name(r.state),
                    "active": r.active,
                    "from_frame": r.from_frame,
                    "compared": r.compared,
                    "differing": r.differing,
                    "p99_px": r.p99_px,
                    "max_px": r.max_px,
                    "message": r.message(),
                });
                println!("{v}");
            }
            if r.state == shm_schema::reply_state::DONE {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            }
        }
        Err(e) => {
            eprintln!("servo: swap-vision: {e:#}");
            ExitCode::from(1)
        }
    }
}

/// The raw pair follow the children's contract: 0 on SIGTERM, 2 with a message on error.
/// A command's report on stdout, or its error (exit 1).
fn printed(r: anyhow::Result<String>) -> ExitCode {
    match r {
        Ok(text) => {
            print!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("servo: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn child_result(r: anyhow::Result<()>) -> ExitCode {
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("servo bench: {e:#}");
            ExitCode::from(2)
        }
    }
}
