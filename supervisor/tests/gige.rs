//! `servo run --camera gige-sim`: the whole machine through a real GigE Vision stack.
//! gige-sim hosts the simulated camera on loopback (aravis's GvFakeCamera), camera-proc
//! takes its frames through aravis: calibration and homing on full frames, then the job on
//! the ROI at 1 kHz.
#![cfg(feature = "gige")]

mod util;

use std::os::fd::AsRawFd;
use std::time::Duration;
use util::*;

const WATCHDOG: Duration = Duration::from_secs(180);

/// One GigE camera per address: taken in turn with camera-proc's tests.
fn lock_address() -> std::fs::File {
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(std::env::temp_dir().join("servo-gige-127.0.0.1.lock"))
        .expect("lock file");
    // SAFETY: a valid descriptor; blocks until the other holder lets go.
    assert_eq!(unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) }, 0);
    f
}

#[test]
fn a_print_job_through_the_simulated_gige_camera() {
    require_children();
    assert!(
        bin_dir().join("gige-sim").is_file(),
        "gige-sim missing: build with --features camera-proc/gige"
    );
    let _address = lock_address();
    let _machine = chain_lock();
    let name = instance("gige");
    let summary = TempFile::empty("gige.json");
    let out_dir = std::env::temp_dir().join(format!("servo-gige-runs-{}", std::process::id()));
    let cfg = TempFile::new(
        "gige.toml",
        &format!("[run]\nout_dir = \"{}\"\n[job]\nrows = [0, 3]\n", out_dir.display()),
    );
    let mut servo = Guard::servo(
        &name,
        &[
            "run",
            "--instance",
            &name,
            "--config",
            cfg.str(),
            "--summary-json",
            summary.str(),
            "--camera",
            "gige-sim",
        ],
    );
    let out = servo.wait_output(WATCHDOG);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "servo run failed:\n{stderr}");
    assert!(stderr.contains("the job is done"), "{stderr}");
    assert!(stderr.contains("control-proc: homed in"), "{stderr}");
    let text = std::fs::read_to_string(summary.path()).expect("the summary JSON");
    let s: serde_json::Value = serde_json::from_str(&text).expect("summary parses");
    assert_eq!(s["job"]["control_mode"], "done", "{text}");
    // The camera was gige-sim's, through aravis.
    let procs = s["processes"].as_array().expect("processes");
    assert!(procs.iter().any(|p| p["name"] == "gige-sim"), "{text}");
    // 4 rows × 20 cups, each printed or skipped with a reason, none twice; the drops within
    // 10 µm of their cups.
    every_cup_accounted_for(&s, 80.0, &text);
    assert!(f64_at(&s, &["placement_um", "max"]) < 10.0, "{text}");
    let _ = std::fs::remove_dir_all(&out_dir);
    assert!(pids_of_instance(&name).is_empty());
    servo_runtime::ipc::cleanup_dead_nodes();
    assert!(
        servo_runtime::ipc::services_of(&name).is_empty(),
        "{:?}",
        servo_runtime::ipc::services_of(&name)
    );
}
