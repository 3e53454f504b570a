//! `status.json` in the run directory (written by `servo run` at start and about every
//! 500 ms) and the `servo status` command that reads it.
//!
//! Schema (`servo status --json` prints the same, with `alive` checked now):
//! ```json
//! {"instance": "line0", "running": true, "servo_pid": 100, "started_ns": 1, "updated_ns": 2,
//!  "config": "/run/user/1000/servo/line0/config.toml",
//!  "processes": [{"name": "vision-proc", "binary": "vision-proc", "pid": 123, "core": null,
//!                 "state": "running", "alive": true, "supervised": true, "started_ns": 3,
//!                 "items": 1000, "lost": 0, "late": 0, "deadline_misses": 0, "errors": 0,
//!                 "cpu_percent": 12.5, "exit": null, "last_error": ""}]}
//! ```
//! `core` is null when the process is unpinned; `state` is the process's last health state
//! (`starting`, `running`, `waiting`, `stopping`, `fault`), `stopped`/`exited` once servo
//! has seen it end, `dead` when its pid is gone although the file says otherwise (servo
//! itself was killed); `supervised` is false for a process of the instance that servo did
//! not start (one started by hand), known from its health messages only.

use crate::rundir;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One process of the instance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcStatus {
    pub name: String,
    pub binary: String,
    pub pid: u32,
    /// Pinned core, null when unpinned.
    pub core: Option<u32>,
    pub state: String,
    /// Checked by `servo status` (/proc/<pid>, not a zombie); as servo saw it in the file.
    pub alive: bool,
    /// Started by servo (false: seen on `health` only).
    pub supervised: bool,
    /// Started, `CLOCK_MONOTONIC` ns (0 when not known).
    pub started_ns: u64,
    /// Health counters (see `shm_schema::Health`).
    pub items: u64,
    pub lost: u64,
    pub late: u64,
    pub deadline_misses: u64,
    pub errors: u64,
    /// CPU time over the wall time it ran, %.
    pub cpu_percent: Option<f64>,
    /// How it ended (`exit 0`, `signal 9 (SIGKILL)`), null while running.
    pub exit: Option<String>,
    pub last_error: String,
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusFile {
    pub instance: String,
    pub running: bool,
    pub servo_pid: u32,
    pub started_ns: u64,
    pub updated_ns: u64,
    pub config: String,
    pub processes: Vec<ProcStatus>,
}

/// Writes `status` to the run directory atomically (a reader never sees half a file).
pub fn write(dir: &Path, status: &StatusFile) -> Result<()> {
    let path = rundir::status_path(dir);
    let tmp = dir.join("status.json.tmp");
    let text = serde_json::to_string_pretty(status)?;
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// Whether `pid` is a live process now (exists and is not a zombie).
pub fn pid_alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat
            .rfind(')')
            .and_then(|i| stat[i + 1..].split_whitespace().next())
            .is_some_and(|state| state != "Z" && state != "X"),
        Err(_) => false,
    }
}

/// `servo status`: prints the processes of `instance`; exit code 0 when it is running,
/// 1 when not (with `--json`, `{"instance": …, "running": false, "processes": []}`).
pub fn command(instance: &str, json: bool) -> Result<u8> {
    let dir = rundir::run_dir(instance);
    if !rundir::is_running(instance) {
        if json {
            let empty = serde_json::json!({"instance": instance, "running": false, "processes": []});
            println!("{}", serde_json::to_string_pretty(&empty)?);
        } else {
            eprintln!(
                "servo: instance '{instance}' is not running (no servo run holds {})",
                dir.display()
            );
        }
        return Ok(1);
    }
    let path = rundir::status_path(&dir);
    let mut status = match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str::<StatusFile>(&text).with_context(|| format!("parsing {}", path.display()))?,
        // Running but not written yet (the first moment of a run).
        Err(_) => StatusFile {
            instance: instance.to_string(),
            running: true,
            servo_pid: 0,
            started_ns: 0,
            updated_ns: 0,
            config: rundir::config_path(&dir).display().to_string(),
            processes: Vec::new(),
        },
    };
    for p in &mut status.processes {
        p.alive = pid_alive(p.pid);
        if !p.alive && p.exit.is_none() {
            p.state = "dead".into();
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&status)?);
    } else {
        print_table(&status);
    }
    Ok(0)
}

fn print_table(s: &StatusFile) {
    println!(
        "instance {} (servo pid {}, config {})",
        s.instance, s.servo_pid, s.config
    );
    println!(
        "{:<16} {:>8} {:>5} {:<9} {:>5} {:>10} {:>7} {:>7} {:>6}",
        "process", "pid", "core", "state", "alive", "items", "lost", "late", "cpu %"
    );
    for p in &s.processes {
        let core = p.core.map_or("-".to_string(), |c| c.to_string());
        let cpu = p.cpu_percent.map_or("-".to_string(), |c| format!("{c:.1}"));
        let name = if p.supervised {
            p.name.clone()
        } else {
            format!("{} (ext)", p.name)
        };
        println!(
            "{:<16} {:>8} {:>5} {:<9} {:>5} {:>10} {:>7} {:>7} {:>6}",
            name,
            p.pid,
            core,
            p.state,
            if p.alive { "yes" } else { "no" },
            p.items,
            p.lost,
            p.late,
            cpu
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn own_pid_is_alive_and_a_missing_one_is_not() {
        assert!(pid_alive(std::process::id()));
        assert!(!pid_alive(u32::MAX - 1));
    }

    #[test]
    fn status_round_trips_with_null_core() {
        let s = StatusFile {
            instance: "x".into(),
            running: true,
            servo_pid: 1,
            started_ns: 2,
            updated_ns: 3,
            config: "c".into(),
            processes: vec![ProcStatus {
                name: "vision-proc".into(),
                binary: "vision-proc".into(),
                pid: 5,
                core: None,
                state: "running".into(),
                alive: true,
                supervised: true,
                started_ns: 4,
                items: 1,
                lost: 0,
                late: 0,
                deadline_misses: 0,
                errors: 0,
                cpu_percent: Some(1.5),
                exit: None,
                last_error: String::new(),
            }],
        };
        let text = serde_json::to_string(&s).expect("json");
        assert!(text.contains("\"core\":null"), "{text}");
        assert_eq!(serde_json::from_str::<StatusFile>(&text).expect("parse"), s);
    }
}
