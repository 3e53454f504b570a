//! The run directory of an instance and its lock.
//!
//! `$XDG_RUNTIME_DIR/servo/<instance>/`, or `/tmp/servo-<uid>/<instance>/` where the
//! session has no runtime directory. It holds:
//!
//! - `lock`: held with an exclusive `flock` by the `servo run` of the instance for its whole
//!   life (the kernel drops the lock when the process dies, however it dies, so a crashed run
//!   never blocks the next one); it contains the holder's pid, for the refusal message;
//! - `config.toml`: the effective configuration, the `--config` of every child;
//! - `status.json`: what `servo status` reads (see [`crate::status`]).
//!
//! The directory is removed at the end of a run.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// Why the run directory could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum RunLockError {
    #[error("instance '{instance}' is already running (servo pid {pid}; lock {lock})")]
    AlreadyRunning {
        instance: String,
        pid: String,
        lock: PathBuf,
    },
    #[error("run directory {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// Checks an instance name: it becomes a directory name and the second component of every
/// service name (`servo/<instance>/…`), so only `[A-Za-z0-9_.-]`, not starting with a dot,
/// at most 64 characters.
pub fn check_instance(instance: &str) -> anyhow::Result<()> {
    let ok = !instance.is_empty()
        && instance.len() <= 64
        && !instance.starts_with('.')
        && instance
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if !ok {
        anyhow::bail!("--instance {instance:?}: use 1 to 64 of A-Z a-z 0-9 _ - . (not starting with a dot)");
    }
    Ok(())
}

/// The run directory of `instance` (not created).
pub fn run_dir(instance: &str) -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").filter(|v| !v.is_empty()) {
        Some(x) => PathBuf::from(x).join("servo").join(instance),
        None => {
            // SAFETY: getuid has no preconditions and cannot fail.
            let uid = unsafe { libc::getuid() };
            PathBuf::from(format!("/tmp/servo-{uid}")).join(instance)
        }
    }
}

/// control-proc's checkpoint in a run directory (its last state, for a restart).
pub fn checkpoint_path(dir: &Path) -> PathBuf {
    dir.join("control.ckpt")
}

/// The effective configuration in a run directory.
pub fn config_path(dir: &Path) -> PathBuf {
    dir.join("config.toml")
}

/// The status file in a run directory.
pub fn status_path(dir: &Path) -> PathBuf {
    dir.join("status.json")
}

fn lock_path(dir: &Path) -> PathBuf {
    dir.join("lock")
}

/// `flock(LOCK_EX | LOCK_NB)`: `Ok(true)` when taken, `Ok(false)` when another process
/// holds it.
fn try_flock(file: &File) -> std::io::Result<bool> {
    // SAFETY: a valid open descriptor.
    let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if r == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

/// The held run directory of a `servo run`; the lock lasts as long as this value.
#[derive(Debug)]
pub struct RunLock {
    dir: PathBuf,
    /// The open lock file: the `flock` lasts as long as it is open.
    _file: File,
}

impl RunLock {
    /// Creates the run directory of `instance` and takes its lock, or says who holds it.
    pub fn acquire(instance: &str) -> Result<Self, RunLockError> {
        let dir = run_dir(instance);
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| RunLockError::Io { path, source }
        };
        // A crashed run may leave the directory; another run may remove it at any moment
        // (its end), so the lock is taken on an open file and then checked to still be the
        // file at the path: otherwise two runs could each hold a lock on a different inode.
        for attempt in 0..8 {
            std::fs::create_dir_all(&dir).map_err(io(&dir))?;
            let path = lock_path(&dir);
            let mut file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .mode(0o600)
                .open(&path)
                .map_err(io(&path))?;
            if !try_flock(&file).map_err(io(&path))? {
                let mut pid = String::new();
                let _ = file.read_to_string(&mut pid);
                let pid = pid.trim();
                // No pid: `is_running` testing the lock for a moment (an observer polls
                // it), or a run between its lock and its pid: look again.
                if pid.is_empty() && attempt < 7 {
                    std::thread::sleep(std::time::Duration::from_millis(5));
                    continue;
                }
                return Err(RunLockError::AlreadyRunning {
                    instance: instance.to_string(),
                    pid: if pid.is_empty() {
                        "unknown".into()
                    } else {
                        pid.to_string()
                    },
                    lock: path,
                });
            }
            let held = file.metadata().map_err(io(&path))?;
            match std::fs::metadata(&path) {
                Ok(now) if now.ino() == held.ino() && now.dev() == held.dev() => {
                    file.set_len(0).map_err(io(&path))?;
                    file.rewind().map_err(io(&path))?;
                    write!(file, "{}", std::process::id()).map_err(io(&path))?;
                    return Ok(Self { dir, _file: file });
                }
                // Removed or replaced since we opened it: try again on the new one.
                _ => continue,
            }
        }
        Err(RunLockError::Io {
            path: lock_path(&dir),
            source: std::io::Error::other("the lock file kept being replaced"),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Removes the run directory (config, status, lock), then releases the lock (also
    /// what dropping it does, on every error path).
    pub fn remove(self) {
        drop(self);
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        for f in [
            "config.toml",
            "status.json",
            "status.json.tmp",
            "bench-raw.json",
            "journal.jsonl",
            "lock",
        ] {
            let _ = std::fs::remove_file(self.dir.join(f));
        }
        let _ = std::fs::remove_dir(&self.dir);
        // `_file` closes after this: the lock is released once the directory is gone.
    }
}

/// Whether a `servo run` of `instance` holds its lock now.
pub fn is_running(instance: &str) -> bool {
    let path = lock_path(&run_dir(instance));
    let Ok(file) = OpenOptions::new().read(true).open(&path) else {
        return false;
    };
    // Taking the lock for a moment is the test; it is released when `file` closes.
    matches!(try_flock(&file), Ok(false))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instance_names_are_checked() {
        assert!(check_instance("line0").is_ok());
        assert!(check_instance("t-123-run.a_b").is_ok());
        for bad in ["", "a/b", "..", ".x", "a b", &"x".repeat(65)] {
            assert!(check_instance(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_second_lock_is_refused_and_the_directory_removed() {
        let instance = format!("unit-{}-lock", std::process::id());
        let lock = RunLock::acquire(&instance).expect("first lock");
        assert!(is_running(&instance));
        match RunLock::acquire(&instance) {
            Err(RunLockError::AlreadyRunning { pid, .. }) => assert_eq!(pid, std::process::id().to_string()),
            other => panic!("expected a refusal, got {other:?}"),
        }
        let dir = lock.dir().to_path_buf();
        lock.remove();
        assert!(!dir.exists());
        assert!(!is_running(&instance));
    }
}
