//! Helpers of the `servo` integration tests: the real binaries, one instance per test, a
//! guard that leaves no process behind, and waits on conditions with a watchdog (never an
//! upper bound on how long something may take).

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// The child binaries of a run.
pub const CHILDREN: [&str; 3] = ["sim-proc", "camera-proc", "vision-proc"];
/// The processes of a chain-only run by name (two vision instances: the hot standby).
pub const CHAIN_PROCESSES: [&str; 4] = ["sim-proc", "camera-proc", "vision-proc-0", "vision-proc-1"];
/// The print run's processes beside the chain.
pub const PRINT_CHILDREN: [&str; 2] = ["control-proc", "print-proc"];

/// The chain runs at 1 kHz on a 2-core machine: the tests that start it take turns.
static CHAIN: Mutex<()> = Mutex::new(());

/// Holds the machine for one test that runs the chain.
pub fn chain_lock() -> MutexGuard<'static, ()> {
    CHAIN.lock().unwrap_or_else(|e| e.into_inner())
}

pub fn servo_exe() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_servo"))
}

/// Where servo looks for its children: `$SERVO_BIN_DIR`, else beside servo.
pub fn bin_dir() -> PathBuf {
    match std::env::var_os("SERVO_BIN_DIR").filter(|v| !v.is_empty()) {
        Some(d) => PathBuf::from(d),
        None => servo_exe().parent().expect("servo has a directory").to_path_buf(),
    }
}

/// Fails the test, saying what to build, when a child binary is missing.
pub fn require_children() {
    let dir = bin_dir();
    let missing: Vec<&str> = CHILDREN
        .iter()
        .chain(PRINT_CHILDREN.iter())
        .copied()
        .filter(|b| !dir.join(b).is_file())
        .collect();
    assert!(
        missing.is_empty(),
        "child binaries {missing:?} missing in {}: build them with `cargo test --workspace --release` \
         (or point SERVO_BIN_DIR at them)",
        dir.display()
    );
}

/// A unique instance name for this test process and test.
pub fn instance(name: &str) -> String {
    format!("t-{}-{name}", std::process::id())
}

/// The run directory of `instance` (as servo computes it).
pub fn run_dir(instance: &str) -> PathBuf {
    supervisor::rundir::run_dir(instance)
}

pub fn servo(args: &[&str]) -> Command {
    let mut c = Command::new(servo_exe());
    c.args(args);
    c
}

/// Runs servo to the end and returns its output.
pub fn servo_output(args: &[&str]) -> Output {
    servo(args).output().expect("running servo")
}

/// Pids of the processes whose command line has `--instance <instance>`.
pub fn pids_of_instance(instance: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return pids;
    };
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
            continue;
        };
        let args: Vec<&[u8]> = cmd.split(|&b| b == 0).collect();
        let ours = args
            .windows(2)
            .any(|w| w[0] == b"--instance" && w[1] == instance.as_bytes());
        if ours && supervisor::status::pid_alive(pid) {
            pids.push(pid);
        }
    }
    pids
}

pub fn kill(pid: u32, sig: i32) {
    // SAFETY: kill has no memory preconditions.
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

/// Polls `f` every 50 ms until it returns Some, or panics after `watchdog` with `what`.
pub fn wait_for<T>(what: &str, watchdog: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let end = Instant::now() + watchdog;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < end, "watchdog: {what} not seen within {watchdog:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A started process and everything of its instance: on drop, SIGTERM, a moment, then
/// SIGKILL for whatever of the instance still runs, and the run directory removed.
pub struct Guard {
    pub child: Option<Child>,
    pub instance: String,
}

impl Guard {
    /// Starts `servo <args>` with piped stdout and stderr.
    pub fn servo(instance: &str, args: &[&str]) -> Self {
        let child = servo(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("starting servo");
        Self {
            child: Some(child),
            instance: instance.to_string(),
        }
    }

    /// Starts any command belonging to `instance`, output inherited.
    pub fn command(instance: &str, mut cmd: Command) -> Self {
        let child = cmd.spawn().expect("starting a process");
        Self {
            child: Some(child),
            instance: instance.to_string(),
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// Whether it has exited (its output is still there for [`Guard::wait_output`]).
    pub fn exited(&mut self) -> bool {
        self.child
            .as_mut()
            .is_none_or(|c| c.try_wait().ok().flatten().is_some())
    }

    /// Waits for the exit (watchdog `watchdog`) and returns the output.
    pub fn wait_output(&mut self, watchdog: Duration) -> Output {
        let mut child = self.child.take().expect("a child");
        let end = Instant::now() + watchdog;
        loop {
            if child.try_wait().expect("try_wait").is_some() {
                return child.wait_with_output().expect("output");
            }
            if Instant::now() >= end {
                let _ = child.kill();
                let out = child.wait_with_output().expect("output");
                panic!(
                    "watchdog: process did not exit within {watchdog:?}; stderr:\n{}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            if c.try_wait().ok().flatten().is_none() {
                kill(c.id(), libc::SIGTERM);
                let end = Instant::now() + Duration::from_secs(8);
                while c.try_wait().ok().flatten().is_none() && Instant::now() < end {
                    std::thread::sleep(Duration::from_millis(50));
                }
                let _ = c.kill();
                let _ = c.wait();
            }
        }
        for pid in pids_of_instance(&self.instance) {
            kill(pid, libc::SIGKILL);
        }
        let _ = std::fs::remove_dir_all(run_dir(&self.instance));
    }
}

/// A temporary file under the target's temp dir, removed on drop.
pub struct TempFile(pub PathBuf);

impl TempFile {
    pub fn new(name: &str, text: &str) -> Self {
        let p = std::env::temp_dir().join(format!("servo-test-{}-{name}", std::process::id()));
        std::fs::write(&p, text).expect("writing a temp file");
        Self(p)
    }

    pub fn empty(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!("servo-test-{}-{name}", std::process::id()));
        let _ = std::fs::remove_file(&p);
        Self(p)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }

    pub fn str(&self) -> &str {
        self.0.to_str().expect("utf-8 temp path")
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// `servo status --instance I --json`, parsed; None when it fails.
pub fn status_json(instance: &str) -> Option<serde_json::Value> {
    let out = servo_output(&["status", "--instance", instance, "--json"]);
    serde_json::from_slice(&out.stdout).ok()
}

/// The pid of the alive supervised process `name` in a status document.
pub fn pid_in_status(status: &serde_json::Value, name: &str) -> Option<u32> {
    status["processes"].as_array()?.iter().find_map(|p| {
        (p["name"] == name && p["alive"] == true && p["supervised"] == true)
            .then(|| p["pid"].as_u64().map(|x| x as u32))
            .flatten()
    })
}

/// The number at `path` in `v` (the test fails naming it when it is not one).
pub fn f64_at(v: &serde_json::Value, path: &[&str]) -> f64 {
    let mut x = v;
    for k in path {
        x = &x[*k];
    }
    x.as_f64()
        .unwrap_or_else(|| panic!("{path:?} is not a number in {v:#}"))
}

/// Every one of the job's `total` cups printed or skipped with a reason, more than half
/// printed, none fired twice; returns the cups printed.
pub fn every_cup_accounted_for(s: &serde_json::Value, total: f64, text: &str) -> f64 {
    let printed = every_cup_reported(s, total, text);
    assert!(printed > 0.5 * total, "{text}");
    printed
}

/// Every one of the job's `total` cups printed or skipped with a reason (a job stopped on
/// a fault skips the rest), none fired twice; returns the cups printed.
pub fn every_cup_reported(s: &serde_json::Value, total: f64, text: &str) -> f64 {
    let printed = f64_at(s, &["cups", "printed"]);
    let skipped: f64 = s["cups"]["skipped"]
        .as_object()
        .expect("skipped by reason")
        .values()
        .map(|v| v.as_f64().expect("a count"))
        .sum();
    assert_eq!(f64_at(s, &["cups", "total"]), total, "{text}");
    assert_eq!(printed + skipped, total, "{text}");
    assert_eq!(f64_at(s, &["cups", "double_fired"]), 0.0, "{text}");
    printed
}
