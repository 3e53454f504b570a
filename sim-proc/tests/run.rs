//! `sim-proc run` as a process: the stage's truth on the tick, moving along the
//! configured raster, a clean exit on SIGTERM, and a refused configuration.

use servo_runtime::ipc::{self, Inlet};
use shm_schema::{service, stage_flags, StageTruth};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_sim-proc");

/// Kills the child on drop, so a failing test leaves no process behind.
struct Guard(Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn the_stage_publishes_its_truth_and_stops_on_sigterm() {
    let instance = format!("t-sim-{}", std::process::id());
    let node = ipc::node(&instance, "test").expect("node");
    let truth = Inlet::<StageTruth>::new(&node, &instance, service::SIM_TRUTH).expect("truth");
    let mut child = Guard(
        Command::new(BIN)
            .args(["run", "--instance", &instance])
            .spawn()
            .expect("sim-proc"),
    );
    let mut got = Vec::new();
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(10) && got.len() < 1000 {
        truth.drain(|t| got.push(t)).expect("receive");
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(got.len() >= 1000, "{} samples", got.len());
    // The subscriber's buffer (64) is drained every 5 ms: at 2 kHz nothing is dropped unless
    // this test is held off the CPU; the samples are in order either way.
    assert!(got.windows(2).all(|w| w[1].seq > w[0].seq && w[1].t_ns > w[0].t_ns));
    // The tick rate (2 kHz by default): the median spacing of consecutive samples. A tick
    // the process was held off for is skipped, not caught up (a shared CI machine holds it
    // off often), so the mean rate is not the tick rate, but the median spacing is.
    let mut spacing_us: Vec<f64> = got
        .windows(2)
        .filter(|w| w[1].seq == w[0].seq + 1)
        .map(|w| (w[1].t_ns - w[0].t_ns) as f64 * 1e-3)
        .collect();
    assert!(spacing_us.len() >= 500, "{} consecutive pairs", spacing_us.len());
    spacing_us.sort_by(f64::total_cmp);
    let median = spacing_us[spacing_us.len() / 2];
    assert!((450.0..=550.0).contains(&median), "median spacing {median} µs");
    // The default raster: the drive's own profile, along x at up to 10 mm/s on row 10.
    let last = got[got.len() - 1];
    assert!(last.flags & stage_flags::PROFILE != 0 && last.motion == 1, "{last:?}");
    assert!(
        last.vel_um_s[0].abs() <= 10_050.0 && (last.pos_um[1] - 900.0).abs() < 5.0,
        "{last:?}"
    );
    assert!(
        got.iter().any(|t| t.vel_um_s[0].abs() > 1000.0),
        "the stage does not move"
    );

    // SAFETY: a signal to our own child.
    unsafe { libc::kill(child.0.id() as i32, libc::SIGTERM) };
    let t = Instant::now();
    let code = loop {
        if let Some(s) = child.0.try_wait().expect("wait") {
            break s.code();
        }
        assert!(t.elapsed() < Duration::from_secs(3), "no exit after SIGTERM");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(code, Some(0));
    drop(truth);
    drop(node);
    assert!(
        ipc::services_of(&instance).is_empty(),
        "{:?}",
        ipc::services_of(&instance)
    );
}

#[test]
fn a_bad_stage_configuration_is_refused_naming_the_key() {
    let path = std::env::temp_dir().join(format!("sim-run-{}.toml", std::process::id()));
    std::fs::write(&path, "[sim.stage]\nmass_kg = 2.0\n").expect("config");
    let out = Command::new(BIN)
        .args(["run", "--instance", &format!("t-simbad-{}", std::process::id())])
        .arg("--config")
        .arg(&path)
        .output()
        .expect("sim-proc");
    let _ = std::fs::remove_file(&path);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("sim.stage"), "{err}");
}
