//! The real `servo` binary with the real child binaries (`cargo test --workspace --release`
//! builds them all into one target directory; a missing one fails the test).

mod util;

use std::time::Duration;
use util::*;

/// Long enough for a loaded 2-core machine; only a watchdog, never a timing assert.
const WATCHDOG: Duration = Duration::from_secs(120);

/// The camera → vision chain alone (the drive on its open-loop raster, no job).
const CHAIN_ONLY: &str = "[run]\nprint = false\n";

#[test]
fn config_prints_toml_that_parses() {
    let out = servo_output(&["config"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).expect("utf-8");
    let table: toml::Table = toml::from_str(&text).expect("servo config prints TOML");
    assert!(table["camera"]["roi_fps"].as_float().is_some(), "{text}");
    let parsed = servo_runtime::Config::from_toml(&text, "servo config").expect("a complete configuration");
    assert_eq!(parsed, servo_runtime::Config::default_config());

    // A partial file is merged over the default.
    let part = TempFile::new("part.toml", "[vision]\ninstances = 2\n");
    let out = servo_output(&["config", "--config", part.str()]);
    assert!(out.status.success());
    let table: toml::Table = toml::from_str(&String::from_utf8_lossy(&out.stdout)).expect("TOML");
    assert_eq!(table["vision"]["instances"].as_integer(), Some(2));
}

#[test]
fn a_bad_config_is_refused_naming_the_key() {
    let name = instance("badconfig");
    for (file, text, key) in [
        ("bad1.toml", "[camera]\nfps = 500.0\n", "fps"),
        ("bad2.toml", "[vision]\nalgorithm = \"magic\"\n", "vision.algorithm"),
    ] {
        let f = TempFile::new(file, text);
        let out = servo_output(&["run", "--instance", &name, "--config", f.str(), "--duration", "1"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains(key) && err.contains(f.str()), "{err}");
    }
    assert!(!run_dir(&name).exists());
    assert!(pids_of_instance(&name).is_empty());
}

#[test]
fn status_of_an_instance_not_running_exits_1() {
    let name = instance("nostatus");
    let out = servo_output(&["status", "--instance", &name]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not running"));
    let out = servo_output(&["status", "--instance", &name, "--json"]);
    assert_eq!(out.status.code(), Some(1));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(v["running"], false);
    assert_eq!(v["processes"].as_array().map(Vec::len), Some(0));
}

#[test]
fn a_three_second_run_measures_the_chain_and_leaves_nothing() {
    require_children();
    let _machine = chain_lock();
    let name = instance("run3");
    let summary = TempFile::empty("run3.json");
    let chain = TempFile::new("run3.toml", CHAIN_ONLY);
    let mut servo = Guard::servo(
        &name,
        &[
            "run",
            "--instance",
            &name,
            "--config",
            chain.str(),
            "--duration",
            "3",
            "--summary-json",
            summary.str(),
        ],
    );
    let out = servo.wait_output(WATCHDOG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "servo run failed:\n{stderr}");
    let text = std::fs::read_to_string(summary.path()).expect("the summary JSON");
    let s: serde_json::Value = serde_json::from_str(&text).expect("summary parses");

    // Frames flow at about the rate and are counted; on a shared CI machine whole
    // milliseconds are lost to other work, so loss is bounded loosely here and measured
    // against its target by `servo bench pipeline`.
    let published = f64_at(&s, &["frames", "published"]);
    assert!(
        (2000.0..=3300.0).contains(&published),
        "frames published {published}\n{text}"
    );
    let lost = f64_at(&s, &["frames", "lost"]);
    let late = f64_at(&s, &["frames", "late"]);
    assert!(
        lost + late <= 0.5 * published,
        "lost {lost} + late {late} of {published}\n{text}"
    );
    assert!(f64_at(&s, &["centres", "published"]) > 0.5 * published, "{text}");
    assert!(f64_at(&s, &["centres", "vision_error_px", "matched"]) > 0.0, "{text}");
    let rms = f64_at(&s, &["centres", "vision_error_px", "rms"]);
    assert!(rms <= 0.05, "vision error rms {rms} px\n{text}");
    f64_at(&s, &["centres", "vision_error_px", "max"]);
    for hop in ["exposure_to_published", "published_to_centres", "exposure_to_centres"] {
        for q in ["p50", "p99", "p999", "max"] {
            let v = f64_at(&s, &["latency_us", hop, q]);
            assert!(v > 0.0, "{hop}.{q} = {v}\n{text}");
        }
    }
    for p in ["sim-proc", "camera-proc", "vision-proc-0", "vision-proc-1", "servo"] {
        f64_at(&s, &["cpu", p, "percent"]);
    }
    assert_eq!(s["leftover"]["nodes"].as_array().map(Vec::len), Some(0), "{text}");
    assert_eq!(s["leftover"]["services"].as_array().map(Vec::len), Some(0), "{text}");

    // Nothing of the instance is left: processes, iceoryx2 services, run directory.
    assert!(
        pids_of_instance(&name).is_empty(),
        "left: {:?}",
        pids_of_instance(&name)
    );
    servo_runtime::ipc::cleanup_dead_nodes();
    assert!(
        servo_runtime::ipc::services_of(&name).is_empty(),
        "{:?}",
        servo_runtime::ipc::services_of(&name)
    );
    assert!(servo_runtime::ipc::live_nodes(&name).is_empty());
    assert!(!run_dir(&name).exists());
}

#[test]
fn status_lists_a_running_instance_and_a_second_run_is_refused() {
    require_children();
    let _machine = chain_lock();
    let name = instance("status");
    let chain = TempFile::new("status.toml", CHAIN_ONLY);
    let mut servo = Guard::servo(
        &name,
        &["run", "--instance", &name, "--config", chain.str(), "--duration", "0"],
    );
    let status = wait_for(
        "sim-proc, camera-proc and vision-proc running in servo status",
        WATCHDOG,
        || {
            let s = status_json(&name)?;
            let running = |c: &str| {
                pid_in_status(&s, c).is_some()
                    && s["processes"]
                        .as_array()
                        .is_some_and(|a| a.iter().any(|p| p["name"] == c && p["state"] == "running"))
            };
            CHAIN_PROCESSES.iter().all(|c| running(c)).then_some(s)
        },
    );
    for c in CHAIN_PROCESSES {
        let pid = pid_in_status(&status, c).expect("listed");
        assert!(std::path::Path::new(&format!("/proc/{pid}")).exists(), "{c} pid {pid}");
        let p = status["processes"]
            .as_array()
            .and_then(|a| a.iter().find(|p| p["name"] == c))
            .expect("entry");
        assert!(p["core"].is_null() || p["core"].is_u64(), "{p}");
        assert!(p["state"].is_string(), "{p}");
    }

    let out = servo_output(&["run", "--instance", &name, "--duration", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0));
    assert!(err.contains("already running"), "{err}");
    // The refused run touched nothing: the first one still runs.
    assert!(status_json(&name).is_some_and(|s| s["running"] == true));

    kill(servo.pid(), libc::SIGTERM);
    let out = servo.wait_output(WATCHDOG);
    assert_eq!(
        out.status.code(),
        Some(0),
        "SIGTERM is a clean stop:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(pids_of_instance(&name).is_empty());
    assert_eq!(servo_output(&["status", "--instance", &name]).status.code(), Some(1));
}

#[test]
fn a_vision_proc_killed_is_restarted_by_servo_and_the_centres_resume() {
    require_children();
    let _machine = chain_lock();
    let name = instance("restart");
    let summary = TempFile::empty("restart.json");
    let chain = TempFile::new("restart.toml", CHAIN_ONLY);
    let mut servo = Guard::servo(
        &name,
        &[
            "run",
            "--instance",
            &name,
            "--config",
            chain.str(),
            "--duration",
            "6",
            "--summary-json",
            summary.str(),
        ],
    );
    // The first of the two instances (the other, the hot standby, carries on meanwhile).
    let vision = wait_for("vision-proc publishing centres", WATCHDOG, || {
        let s = status_json(&name)?;
        let pid = pid_in_status(&s, "vision-proc-0")?;
        let items = s["processes"].as_array()?.iter().find(|p| p["pid"] == pid)?["items"].as_u64()?;
        (items > 200).then_some(pid)
    });
    kill(vision, libc::SIGKILL);
    // servo reaps it, cleans its node and starts another after the backoff.
    let again = wait_for("servo's new vision-proc", WATCHDOG, || {
        let s = status_json(&name)?;
        let pid = pid_in_status(&s, "vision-proc-0")?;
        (pid != vision).then_some(pid)
    });
    assert!(!supervisor::status::pid_alive(vision));

    let out = servo.wait_output(WATCHDOG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Restarted within the budget: the run carried on and is not a failure.
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    let text = std::fs::read_to_string(summary.path()).expect("the summary JSON");
    let s: serde_json::Value = serde_json::from_str(&text).expect("summary parses");
    let events = s["events"].as_array().expect("events");
    let died = events
        .iter()
        .find(|e| e["process"] == "vision-proc-0" && e["pid"] == vision)
        .unwrap_or_else(|| panic!("no event for the killed vision-proc\n{text}"));
    let what = died["what"].as_str().unwrap_or_default();
    assert!(what.contains("SIGKILL") && what.contains("restart 1 in"), "{died}");
    let back = events
        .iter()
        .find(|e| e["pid"] == again && e["what"].as_str().is_some_and(|w| w.contains("restarted")))
        .unwrap_or_else(|| panic!("no restart event for pid {again}\n{text}"));
    let t_back = back["t_s"].as_f64().expect("t_s");
    // Centres after the restart: every whole second from the one after it came back.
    let per_second: Vec<u64> = s["centres"]["per_second"]
        .as_array()
        .expect("per_second")
        .iter()
        .map(|v| v.as_u64().unwrap_or(0))
        .collect();
    let after: u64 = per_second.iter().skip(t_back.ceil() as usize).sum();
    assert!(
        after > 500,
        "centres after the restart at {t_back} s: {per_second:?}\n{text}"
    );
    // Both in the report: the killed one and its successor, each supervised.
    let procs = s["processes"].as_array().expect("processes");
    for pid in [vision, again] {
        assert!(
            procs.iter().any(|p| p["pid"] == pid && p["supervised"] == true),
            "pid {pid} not in the report\n{text}"
        );
    }
    let new = procs.iter().find(|p| p["pid"] == again).expect("the new one");
    assert!(new["items"].as_u64().is_some_and(|n| n > 500), "{new}");
}

#[test]
fn bench_pipeline_compares_our_hop_with_raw_iceoryx2() {
    require_children();
    let _machine = chain_lock();
    let name = instance("bench");
    let json = TempFile::empty("bench.json");
    let mut servo = Guard::servo(
        &name,
        &[
            "bench",
            "pipeline",
            "--instance",
            &name,
            "--duration",
            "2",
            "--json",
            json.str(),
        ],
    );
    let out = servo.wait_output(WATCHDOG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    let text = std::fs::read_to_string(json.path()).expect("the bench JSON");
    let b: serde_json::Value = serde_json::from_str(&text).expect("bench JSON parses");
    for q in ["p50", "p99", "p999", "max"] {
        assert!(f64_at(&b, &["ours", "hop_us", q]) > 0.0, "{text}");
        assert!(f64_at(&b, &["raw", "hop_us", q]) > 0.0, "{text}");
        f64_at(&b, &["ours", "published_to_centres_us", q]);
        f64_at(&b, &["ours", "vision_processing_us", q]);
    }
    assert!(f64_at(&b, &["raw", "received"]) > 1000.0, "{text}");
    assert!(f64_at(&b, &["ratio_p50"]) > 0.0, "{text}");
    f64_at(&b, &["frames_lost"]);
    assert!(pids_of_instance(&name).is_empty());
    assert!(servo_runtime::ipc::services_of(&name).is_empty());
}

/// `servo run` of a print job under `name` with `cfg`, its summary into `summary`.
fn print_run(name: &str, cfg: &TempFile, summary: &TempFile) -> Guard {
    Guard::servo(
        name,
        &[
            "run",
            "--instance",
            name,
            "--config",
            cfg.str(),
            "--summary-json",
            summary.str(),
        ],
    )
}

/// A print job of rows 0 to `last_row` (20 cups each) that starts at the homed position
/// (no homing: what a test does falls in the job), with its instance, configuration,
/// summary and run folder (left behind by a failed test, for its post-mortem).
struct Job {
    name: String,
    cfg: TempFile,
    summary: TempFile,
    out_dir: std::path::PathBuf,
}

impl Job {
    fn at_home(tag: &str, last_row: u32) -> Self {
        let out_dir = std::env::temp_dir().join(format!("servo-{tag}-runs-{}", std::process::id()));
        let cfg = TempFile::new(
            &format!("{tag}.toml"),
            &format!(
                "[run]\nout_dir = \"{}\"\n[job]\nrows = [0, {last_row}]\n[control.home]\nenabled = false\n",
                out_dir.display()
            ),
        );
        Self {
            name: instance(tag),
            cfg,
            summary: TempFile::empty(&format!("{tag}.json")),
            out_dir,
        }
    }

    /// `servo run` of the job, with `extra` arguments.
    fn start(&self, extra: &[&str]) -> Guard {
        let mut args = vec![
            "run",
            "--instance",
            &self.name,
            "--config",
            self.cfg.str(),
            "--summary-json",
            self.summary.str(),
        ];
        args.extend_from_slice(extra);
        Guard::servo(&self.name, &args)
    }

    /// print-proc has printed `n` cups: the pid of `process` then (None: the run ended
    /// first).
    fn pid_once_printed(&self, servo: &mut Guard, n: u64, process: &str) -> Option<u32> {
        wait_for("the cups printed, or the run's end", WATCHDOG, || {
            if servo.exited() {
                return Some(None);
            }
            let s = status_json(&self.name)?;
            let print = pid_in_status(&s, "print-proc")?;
            let items = s["processes"].as_array()?.iter().find(|p| p["pid"] == print)?["items"].as_u64()?;
            (items >= n).then(|| pid_in_status(&s, process)).flatten().map(Some)
        })
    }

    /// Waits for the run's end (a success); its summary, the summary's text and stderr.
    fn end(&self, servo: &mut Guard) -> (serde_json::Value, String, String) {
        let out = servo.wait_output(WATCHDOG);
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        assert_eq!(out.status.code(), Some(0), "servo run failed:\n{stderr}");
        let text = std::fs::read_to_string(self.summary.path()).expect("the summary JSON");
        let s: serde_json::Value = serde_json::from_str(&text).expect("summary parses");
        (s, text, stderr)
    }

    /// Passed: the run folder goes, and no process of the instance is left.
    fn clean(self) {
        let _ = std::fs::remove_dir_all(&self.out_dir);
        assert!(pids_of_instance(&self.name).is_empty());
    }
}

/// The run ended before the test could do its part: its output.
fn ended_early(servo: &mut Guard, what: &str) -> ! {
    let out = servo.wait_output(WATCHDOG);
    panic!("the run ended before {what}:\n{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_print_run_does_the_job_and_accounts_for_every_cup() {
    require_children();
    let _machine = chain_lock();
    let name = instance("print");
    let summary = TempFile::empty("print.json");
    let out_dir = std::env::temp_dir().join(format!("servo-print-runs-{}", std::process::id()));
    let cfg = TempFile::new(
        "print.toml",
        // The stage starts 3 mm right of and 2 mm below the corner cup, which is then out
        // of the first full frame: homing has to walk to it.
        &format!(
            "[run]\nout_dir = \"{}\"\n[job]\nrows = [0, 3]\n[sim]\nstart_um = [3000.0, 2000.0]\n",
            out_dir.display()
        ),
    );
    let mut servo = print_run(&name, &cfg, &summary);
    let out = servo.wait_output(WATCHDOG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "servo run failed:\n{stderr}");
    assert!(stderr.contains("the job is done"), "{stderr}");
    let text = std::fs::read_to_string(summary.path()).expect("the summary JSON");
    let s: serde_json::Value = serde_json::from_str(&text).expect("summary parses");
    // Homed on full frames: a move the stage left (the drive braked under a loop held off
    // on this loaded machine) is asked for again, never a fault.
    assert!(stderr.contains("control-proc: homed in"), "{stderr}");
    assert_eq!(s["job"]["control_mode"], "done", "{text}");
    // Calibrated and homed on full frames first; counted from the corner, or every drop
    // below would miss its cup by a pitch.
    assert!(f64_at(&s, &["job", "homing_s"]) > 0.0, "{text}");
    // 4 rows × 20 cups, each printed or skipped with a reason, none twice.
    let printed = every_cup_accounted_for(&s, 80.0, &text);
    // A fire without its drop only where the drive's watchdog disabled the printhead.
    if !stderr.contains("watchdog tripped") {
        assert!(s["cups"]["skipped"].get("fired, no drop landed").is_none(), "{text}");
    }
    assert_eq!(f64_at(&s, &["cups", "double_fired"]), 0.0, "{text}");
    // Every drop the printhead fired is within 10 µm of its cup (a result, not a timing:
    // one outside is a misprint).
    assert_eq!(f64_at(&s, &["job", "drops"]), printed, "{text}");
    assert!(f64_at(&s, &["placement_um", "max"]) < 10.0, "{text}");
    f64_at(&s, &["placement_um", "rms"]);
    f64_at(&s, &["placement_um", "p99"]);
    f64_at(&s, &["tracking_um", "rms"]);
    f64_at(&s, &["tracking_um", "max"]);
    assert!(
        f64_at(&s, &["latency_us", "exposure_to_command", "count"]) > 100.0,
        "{text}"
    );
    // The run folder: the report and the journal.
    let folder = std::path::PathBuf::from(s["job"]["folder"].as_str().expect("folder"));
    assert!(folder.join("report.json").exists() && folder.join("journal.jsonl").exists());
    let _ = std::fs::remove_dir_all(&out_dir);
    assert!(pids_of_instance(&name).is_empty());
    servo_runtime::ipc::cleanup_dead_nodes();
    assert!(
        servo_runtime::ipc::services_of(&name).is_empty(),
        "{:?}",
        servo_runtime::ipc::services_of(&name)
    );
}

#[test]
fn a_print_proc_killed_mid_job_is_restarted_and_resumes_from_its_journal() {
    require_children();
    let _machine = chain_lock();
    let job = Job::at_home("printkill", 5);
    let mut servo = job.start(&[]);
    // Killed once it has fired some cups.
    let Some(print) = job.pid_once_printed(&mut servo, 20, "print-proc") else {
        ended_early(&mut servo, "print-proc printed 20 cups");
    };
    // Held off the CPU for 200 ms first (15 cups pass at 20 mm/s: a restart alone can
    // take 50 ms, and no cup pass), then killed.
    kill(print, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(200));
    kill(print, libc::SIGKILL);
    let (s, text, stderr) = job.end(&mut servo);
    assert_eq!(s["job"]["control_mode"], "done", "{text}");
    // The cups that passed meanwhile were printed: on a pass over their rows at the end,
    // or on the pass resumed after a stop (its restart's start-up can hold control off
    // long enough for the drive's watchdog to brake the stage).
    assert!(s["cups"]["skipped"].get("passed unplanned").is_none(), "{text}");
    if f64_at(&s, &["faults", "job_resumed"]) == 0.0 {
        assert!(stderr.contains("control-proc: passing over rows"), "{stderr}");
    }
    let events = s["events"].as_array().expect("events");
    assert!(
        events
            .iter()
            .any(|e| e["process"] == "print-proc" && e["what"].as_str().is_some_and(|w| w.starts_with("restarted"))),
        "{text}"
    );
    // Every cup accounted for, none fired twice, no drop outside 10 µm.
    every_cup_accounted_for(&s, 120.0, &text);
    assert!(f64_at(&s, &["placement_um", "max"]) < 10.0, "{text}");
    job.clean();
}

#[test]
fn control_camera_and_vision_killed_one_after_another_no_cup_is_misprinted_doubled_or_lost() {
    require_children();
    let _machine = chain_lock();
    let job = Job::at_home("killall", 5);
    let mut servo = job.start(&[]);
    // Each killed with SIGKILL once print-proc has printed this many cups.
    for (victim, after) in [("control-proc", 15), ("camera-proc", 45), ("vision-proc-0", 75)] {
        // A job that ended early (a recovery it could not trust stops it on a fault) gets
        // no more kills; what it did is checked below all the same.
        let Some(pid) = job.pid_once_printed(&mut servo, after, victim) else {
            assert_ne!(victim, "control-proc", "the run ended before the first kill");
            break;
        };
        kill(pid, libc::SIGKILL);
    }
    let (s, text, stderr) = job.end(&mut servo);
    let events = s["events"].as_array().expect("events");
    // Each one killed was restarted once; control-proc took over from its checkpoint.
    let killed = events
        .iter()
        .filter(|e| e["what"].as_str().is_some_and(|w| w.contains("SIGKILL")))
        .count();
    let restarts: f64 = s["faults"]["restarts"]
        .as_object()
        .expect("restarts by process")
        .values()
        .map(|v| v.as_f64().expect("a count"))
        .sum();
    assert_eq!(restarts, killed as f64, "{text}");
    assert_eq!(f64_at(&s, &["faults", "restarts", "control-proc"]), 1.0, "{text}");
    assert!(f64_at(&s, &["faults", "max_recovery_ms"]) > 0.0, "{text}");
    f64_at(&s, &["faults", "frames_without_centres"]);
    assert!(stderr.contains("taking over the job"), "{stderr}");
    // Done (the job resumed after each stop), or stopped on a fault it names; either way
    // every cup printed or reported, none fired twice, no drop outside 10 µm.
    let mode = s["job"]["control_mode"].as_str().unwrap_or_default();
    if mode == "done" {
        assert!(f64_at(&s, &["faults", "job_resumed"]) >= 1.0, "{text}");
    } else {
        assert_eq!(mode, "fault", "{text}");
    }
    every_cup_reported(&s, 120.0, &text);
    assert!(f64_at(&s, &["placement_um", "max"]) < 10.0, "{text}");
    job.clean();
}

#[test]
fn chaos_mode_kills_processes_during_the_job_and_the_summary_counts_the_faults() {
    require_children();
    let _machine = chain_lock();
    let job = Job::at_home("chaos", 5);
    let mut servo = job.start(&["--chaos", "5", "--chaos-kills", "4", "--chaos-interval-ms", "300"]);
    let (s, text, _) = job.end(&mut servo);
    let events = s["events"].as_array().expect("events");
    let kills = events
        .iter()
        .filter(|e| e["what"].as_str().is_some_and(|w| w.starts_with("chaos: SIGKILL")))
        .count();
    // Four, unless the job ended first (on a fault it names: checked below).
    assert!((1..=4).contains(&kills), "{text}");
    // Every kill restarted and counted by process.
    let restarts: f64 = s["faults"]["restarts"]
        .as_object()
        .expect("restarts by process")
        .values()
        .map(|v| v.as_f64().expect("a count"))
        .sum();
    assert_eq!(restarts, kills as f64, "{text}");
    assert!(f64_at(&s, &["faults", "max_recovery_ms"]) > 0.0, "{text}");
    // The job ends: done, or stopped on a fault it names (a re-lock it could not trust is
    // one); either way every cup printed or reported, none twice, no drop outside 10 µm.
    let mode = s["job"]["control_mode"].as_str().unwrap_or_default();
    assert!(mode == "done" || mode == "fault", "{text}");
    let printed = every_cup_reported(&s, 120.0, &text);
    if printed > 0.0 {
        assert!(f64_at(&s, &["placement_um", "max"]) < 10.0, "{text}");
    }
    job.clean();
}

/// The frames control went without a centre set are the camera's own losses: a vision
/// instance dying or swapped out cost it none.
fn no_frame_without_centres_but_the_cameras(s: &serde_json::Value, text: &str) {
    let without = f64_at(s, &["faults", "frames_without_centres"]);
    let camera = f64_at(s, &["frames", "lost_at_camera"]);
    assert!(
        without <= camera,
        "{without} frames without centres, {camera} lost at the camera\n{text}"
    );
}

#[test]
fn the_active_vision_proc_killed_mid_job_control_fails_over_without_a_frame() {
    require_children();
    let _machine = chain_lock();
    let job = Job::at_home("failover", 5);
    let mut servo = job.start(&[]);
    let Some(vision) = job.pid_once_printed(&mut servo, 30, "vision-proc-0") else {
        ended_early(&mut servo, "the kill");
    };
    // Instance 0 is active (servo names it first); instance 1 stands by.
    kill(vision, libc::SIGKILL);
    let (s, text, _) = job.end(&mut servo);
    let events = s["events"].as_array().expect("events");
    let said = |process: &str, what: &str| {
        events
            .iter()
            .any(|e| e["process"] == process && e["what"].as_str().is_some_and(|w| w.contains(what)))
    };
    assert!(said("vision-proc-1", "active from frame"), "{text}");
    assert!(said("control-proc", "centres from vision-proc-1"), "{text}");
    assert!(said("vision-proc-0", "restarted"), "{text}");
    no_frame_without_centres_but_the_cameras(&s, &text);
    every_cup_accounted_for(&s, 120.0, &text);
    assert!(f64_at(&s, &["placement_um", "max"]) < 10.0, "{text}");
    job.clean();
}

#[test]
fn swap_vision_switches_control_to_a_new_algorithm_mid_job_and_a_broken_one_changes_nothing() {
    require_children();
    let _machine = chain_lock();
    let job = Job::at_home("swap", 31);
    let name = job.name.clone();
    // Without a run there is nothing to swap.
    let none = servo_output(&["swap-vision", "--instance", &name, "--algo", "cog"]);
    assert_eq!(none.status.code(), Some(1), "{none:?}");
    let mut servo = job.start(&[]);
    if job.pid_once_printed(&mut servo, 10, "print-proc").is_none() {
        ended_early(&mut servo, "the swap");
    }
    let swap = |extra: &[&str]| -> (Option<i32>, serde_json::Value, String) {
        let mut args = vec!["swap-vision", "--instance", &name, "--json"];
        args.extend_from_slice(extra);
        let out = servo_output(&args);
        let stdout = String::from_utf8_lossy(&out.stdout).to_string();
        let all = format!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
        let v = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {all}"));
        (out.status.code(), v, all)
    };
    // A binary that exits at once: the swap fails before its switch, the run goes on.
    let (code, v, all) = swap(&["--binary", "/bin/false"]);
    assert_eq!(code, Some(1), "{all}");
    assert_eq!(v["state"], "failed", "{all}");
    assert_eq!(v["active"], 0, "{all}");
    // Another algorithm: compared, switched at a frame boundary, the old ones stopped.
    let (code, v, all) = swap(&["--algo", "cog", "--frames", "150"]);
    assert_eq!(code, Some(0), "{all}");
    assert_eq!(v["state"], "done", "{all}");
    assert!(v["compared"].as_u64().is_some_and(|n| n >= 150), "{all}");
    assert!(v["p99_px"].as_f64().is_some_and(|p| p <= 1.0), "{all}");
    let active = v["active"].as_u64().expect("active");
    assert!(active >= 2, "{all}");
    assert!(v["from_frame"].as_u64().is_some_and(|f| f > 0), "{all}");
    let s = status_json(&name).expect("status while running");
    for old in ["vision-proc-0", "vision-proc-1"] {
        let p = s["processes"]
            .as_array()
            .and_then(|ps| ps.iter().find(|p| p["name"] == old))
            .unwrap_or_else(|| panic!("{old} not in {s}"));
        assert_eq!(p["state"], "stopped", "{s}");
    }
    let (s, text, _) = job.end(&mut servo);
    let events = s["events"].as_array().expect("events");
    let source = format!("centres from vision-proc-{active}");
    assert!(
        events
            .iter()
            .any(|e| e["process"] == "control-proc" && e["what"].as_str().is_some_and(|w| w == source)),
        "{text}"
    );
    // The old instances stopped cleanly; nothing was restarted.
    let procs = s["processes"].as_array().expect("processes");
    for old in ["vision-proc-0", "vision-proc-1"] {
        assert!(
            procs.iter().any(|p| p["name"] == old && p["exit"] == "exit 0"),
            "{old}\n{text}"
        );
    }
    assert!(
        s["faults"]["restarts"].as_object().is_some_and(|r| r.is_empty()),
        "{text}"
    );
    assert_eq!(s["job"]["control_mode"], "done", "{text}");
    no_frame_without_centres_but_the_cameras(&s, &text);
    every_cup_accounted_for(&s, 640.0, &text);
    assert!(f64_at(&s, &["placement_um", "max"]) < 10.0, "{text}");
    job.clean();
    servo_runtime::ipc::cleanup_dead_nodes();
    assert!(
        servo_runtime::ipc::services_of(&name).is_empty(),
        "{:?}",
        servo_runtime::ipc::services_of(&name)
    );
}
