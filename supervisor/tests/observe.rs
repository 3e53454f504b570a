//! Watching a running instance with the real binaries: `servo monitor` and `servo record`
//! attached to a print run, then the recording played again (`servo replay`), compared
//! (`servo compare`) and measured by `vision-proc detect`.

mod util;

use std::time::Duration;
use util::*;

const WATCHDOG: Duration = Duration::from_secs(120);

#[test]
fn a_monitor_and_a_recorder_watch_a_print_run_and_the_recording_replays_through_vision() {
    require_children();
    let _machine = chain_lock();
    let name = instance("observe");
    let dir = std::env::temp_dir().join(format!("servo-observe-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    let rec = dir.join("run.servorec");
    let summary = TempFile::empty("observe-run.json");
    let cfg = TempFile::new(
        "observe.toml",
        &format!(
            "[run]\nout_dir = \"{}\"\n[job]\nrows = [0, 5]\n",
            dir.join("runs").display()
        ),
    );
    let mut run = Guard::servo(
        &name,
        &[
            "run",
            "--instance",
            &name,
            "--config",
            cfg.str(),
            "--summary-json",
            summary.str(),
        ],
    );
    wait_for("the run's lock", WATCHDOG, || {
        supervisor::rundir::is_running(&name).then_some(())
    });
    let mut recorder = Guard::servo(
        &name,
        &["record", "--instance", &name, "--out", rec.to_str().expect("utf-8")],
    );
    // The monitor attaches once the camera runs, draws into memory and saves its last
    // frame.
    wait_for("camera-proc running", WATCHDOG, || {
        status_json(&name).and_then(|s| pid_in_status(&s, "camera-proc"))
    });
    let mut monitor = Guard::servo(
        &name,
        &[
            "monitor",
            "--instance",
            &name,
            "--headless",
            "160x48",
            "--duration",
            "2",
            "--save-frame",
            "--save-dir",
            dir.to_str().expect("utf-8"),
        ],
    );
    let out = monitor.wait_output(WATCHDOG);
    let screen = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{screen}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(screen.contains(&format!("servo monitor: {name}")), "{screen}");
    for process in [
        "sim-proc",
        "camera-proc",
        "vision-proc-0",
        "vision-proc-1",
        "control-proc",
        "print-proc",
    ] {
        assert!(screen.contains(process), "{process} missing:\n{screen}");
    }
    assert!(screen.contains("of 120 cups printed"), "{screen}");
    // The frame in half blocks (its rows open with the border and a half block), with at
    // least one measured cup marked on it.
    let frame_rows: Vec<&str> = screen.lines().filter(|l| l.starts_with("│▀")).collect();
    assert!(frame_rows.len() >= 5, "{screen}");
    assert!(
        frame_rows
            .iter()
            .any(|l| l.split('│').nth(1).is_some_and(|f| f.contains('+'))),
        "{screen}"
    );
    let saved = screen
        .lines()
        .find_map(|l| l.strip_prefix("saved "))
        .expect("the saved frame");
    let png = image::open(saved).expect("the saved frame is a PNG").to_rgb8();
    // A ROI (132 × 45) at 4×, or a full frame (homing) at 1×; its cups drawn in colour.
    assert!(
        matches!((png.width(), png.height()), (528, 180) | (659, 493)),
        "{}×{}",
        png.width(),
        png.height()
    );
    assert!(png.pixels().any(|p| p.0 == [0, 230, 0]), "no measured cup drawn");

    // The run is unaffected by its watchers: it ends done, and what they held is theirs.
    let out = run.wait_output(WATCHDOG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    let text = std::fs::read_to_string(summary.path()).expect("the run's summary");
    let s: serde_json::Value = serde_json::from_str(&text).expect("summary parses");
    assert_eq!(s["job"]["control_mode"], "done", "{text}");
    assert!(f64_at(&s, &["placement_um", "max"]) < 10.0, "{text}");
    assert_eq!(s["leftover"]["nodes"].as_array().map(Vec::len), Some(0), "{text}");
    // The recorder ends with the instance.
    let out = recorder.wait_output(WATCHDOG);
    let report = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{report}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(report.contains("ended: instance stopped"), "{report}");
    let recorded: u64 = report
        .split(" frames (ended")
        .next()
        .and_then(|h| h.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .expect("frames recorded");
    assert!(recorded > 500, "{report}");
    for svc in [
        "vision/centres",
        "control/state",
        "health",
        "sim/frame-truth",
        "sim/landed",
        "print/fire",
    ] {
        assert!(report.contains(svc), "{svc} not recorded:\n{report}");
    }

    // Played again with another algorithm: every frame measured and scored against the
    // recorded truth.
    let replayed = TempFile::empty("observe-replay.json");
    let replay_name = instance("replay");
    let mut replay = Guard::servo(
        &replay_name,
        &[
            "replay",
            "--instance",
            &replay_name,
            rec.to_str().expect("utf-8"),
            "--algo",
            "cog",
            "--summary-json",
            replayed.str(),
        ],
    );
    let out = replay.wait_output(WATCHDOG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert!(stderr.contains("the recording ended"), "{stderr}");
    let text = std::fs::read_to_string(replayed.path()).expect("the replay's summary");
    let r: serde_json::Value = serde_json::from_str(&text).expect("replay summary parses");
    assert_eq!(r["replay"]["algorithm"], "cog", "{text}");
    assert_eq!(f64_at(&r, &["frames", "published"]) as u64, recorded, "{text}");
    // cog is the paper's centre of gravity: within a pixel on the simulated frames.
    let rms = f64_at(&r, &["centres", "vision_error_px", "rms"]);
    assert!(rms > 0.0 && rms < 1.0, "{text}");
    assert!(r["job"].is_null(), "a replay has no job: {text}");

    // Side by side: offline edgefit against what the run's edgefit published.
    let cmp = TempFile::empty("observe-compare.json");
    let out = servo_output(&[
        "compare",
        rec.to_str().expect("utf-8"),
        "--a",
        "edgefit",
        "--b",
        "recorded",
        "--json",
        cmp.str(),
    ]);
    let table = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(0),
        "{table}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(table.contains("error vs truth rms px"), "{table}");
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cmp.path()).expect("compare JSON")).expect("parses");
    let roi = f64_at(&c, &["frames"]);
    assert!(roi > 0.5 * recorded as f64 - f64_at(&c, &["full_frames"]), "{c}");
    // The same worker on the same frames measures the same centres.
    assert!(f64_at(&c, &["agreement", "p99_px"]) < 0.05, "{c}");
    assert!(f64_at(&c, &["a", "error_px", "max"]) < 0.5, "{c}");

    // vision-proc takes the recording as its frames.
    let det = TempFile::empty("observe-detect.json");
    let out = std::process::Command::new(bin_dir().join("vision-proc"))
        .args([
            "detect",
            "--algo",
            "ruler",
            "--json",
            det.str(),
            rec.to_str().expect("utf-8"),
        ])
        .output()
        .expect("vision-proc detect");
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let d: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(det.path()).expect("detect JSON")).expect("parses");
    // Every ROI frame of the recording (compare took those with a recorded set).
    let images = d["images"].as_array().map_or(0, Vec::len) as f64;
    assert!(
        images >= roi && images <= recorded as f64,
        "{images} images, {roi} compared"
    );

    drop((run, recorder, replay));
    assert!(pids_of_instance(&name).is_empty() && pids_of_instance(&replay_name).is_empty());
    servo_runtime::ipc::cleanup_dead_nodes();
    assert!(
        servo_runtime::ipc::services_of(&name).is_empty(),
        "{:?}",
        servo_runtime::ipc::services_of(&name)
    );
    assert!(servo_runtime::ipc::services_of(&replay_name).is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_monitor_of_an_instance_not_running_waits_and_leaves_nothing_behind() {
    let name = instance("nobody");
    let out = servo_output(&["monitor", "--instance", &name, "--headless", "--duration", "0.3"]);
    let screen = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(screen.contains("is not running: waiting for it"), "{screen}");
    assert!(screen.contains("no frame yet"), "{screen}");
    servo_runtime::ipc::cleanup_dead_nodes();
    assert!(servo_runtime::ipc::live_nodes(&name).is_empty());
    assert!(
        servo_runtime::ipc::services_of(&name).is_empty(),
        "{:?}",
        servo_runtime::ipc::services_of(&name)
    );
    // A recorder refuses, naming the instance.
    let out = servo_output(&["record", "--instance", &name, "--out", "/dev/null"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("is not running"));
}
