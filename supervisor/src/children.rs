//! The child processes: where their binaries are, how they are started (own process
//! group, parent-death signal, a clean CPU mask), their output (prefixed lines on servo's
//! stderr, the last lines kept for error messages), their CPU time, and how they are stopped
//! (SIGTERM, a timeout, SIGKILL, always reaped).

use anyhow::{anyhow, bail, Context, Result};
use servo_runtime::clock::{now_ns, proc_cpu_ns};
use shm_schema::{process_kind, process_state, Health};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// Environment variable naming the directory of the child binaries (default: the directory
/// of the running `servo`).
pub const BIN_DIR_ENV: &str = "SERVO_BIN_DIR";

/// Lines of a child's stderr kept for error messages.
const TAIL_LINES: usize = 4;

/// The directory of the child binaries: `$SERVO_BIN_DIR`, else the directory of the running
/// executable (cargo puts every binary of the workspace in the same target directory).
pub fn bin_dir() -> Result<PathBuf> {
    if let Some(d) = std::env::var_os(BIN_DIR_ENV).filter(|v| !v.is_empty()) {
        return Ok(PathBuf::from(d));
    }
    let exe = std::env::current_exe().context("locating the servo executable")?;
    exe.parent()
        .map(Path::to_path_buf)
        .ok_or_else(|| anyhow!("{} has no parent directory", exe.display()))
}

/// The path of `binary` in `dir`, or an error that says where it was looked for.
pub fn find_binary(dir: &Path, binary: &str) -> Result<PathBuf> {
    let p = dir.join(binary);
    if p.is_file() {
        Ok(p)
    } else if binary == "gige-sim" {
        bail!(
            "gige-sim not found in {}: the simulated GigE camera needs the gige feature \
             (Debian: libaravis-dev libusb-1.0-0-dev pkg-config; then \
             cargo build --release --workspace --features camera-proc/gige)",
            dir.display()
        )
    } else {
        bail!(
            "{binary} not found in {} (build the workspace: cargo build --release --workspace; or set {BIN_DIR_ENV})",
            dir.display()
        )
    }
}

/// What to start.
#[derive(Debug, Clone)]
pub struct ChildSpec {
    /// Name in summaries and status: `sim-proc`, `camera-proc`, `vision-proc` or, with
    /// several vision instances, `vision-proc-<id>`.
    pub name: String,
    /// The binary's file name (for status and messages).
    pub binary: String,
    /// Its full path (see [`find_binary`]).
    pub path: PathBuf,
    pub args: Vec<String>,
    /// `process_kind` of its health messages, `None` for a child without health (the raw
    /// pair of the benchmark).
    pub kind: Option<u8>,
    /// Instance number in its health messages (vision: 0, 1, ...).
    pub id: u32,
    /// Health states that count as started: RUNNING, and for vision also WAITING (its
    /// frames come from camera-proc, which starts after it).
    pub ready_states: Vec<u8>,
    /// Nice value to start with (0: servo's). A vision instance swapped in starts at a
    /// low priority so its start-up does not hold the loop's processes off the cores.
    pub nice: i32,
}

/// Where a child is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Starting,
    Running,
    /// Stopped by servo.
    Stopped,
    /// Exited on its own.
    Died,
}

/// A started child.
#[derive(Debug)]
pub struct Supervised {
    pub spec: ChildSpec,
    child: Child,
    pub pid: u32,
    /// Spawn time, ns.
    pub started_ns: u64,
    /// Exit (or stop) time, ns.
    pub ended_ns: Option<u64>,
    pub phase: Phase,
    pub exit: Option<ExitStatus>,
    /// Its last health message and when it came, ns.
    pub health: Option<(Health, u64)>,
    /// CPU time last read from /proc, ns.
    pub cpu_ns: u64,
    /// Killed with SIGKILL after the stop timeout.
    pub killed: bool,
    /// When it first reported one of its ready states, ns.
    pub ready_ns: Option<u64>,
    tail: Arc<Mutex<VecDeque<String>>>,
    threads: Vec<JoinHandle<()>>,
}

/// Copies `from` to servo's stderr line by line as `[name] line`, keeping the last lines in
/// `tail` when given.
fn relay(
    name: String,
    from: impl Read + Send + 'static,
    tail: Option<Arc<Mutex<VecDeque<String>>>>,
) -> Result<JoinHandle<()>> {
    let thread_name = format!("relay-{name}");
    std::thread::Builder::new()
        .name(thread_name)
        .spawn(move || {
            let mut r = BufReader::new(from);
            let mut buf = Vec::new();
            loop {
                buf.clear();
                match r.read_until(b'\n', &mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(_) => {}
                }
                let line = String::from_utf8_lossy(&buf);
                let line = line.trim_end_matches(['\n', '\r']);
                let _ = writeln!(std::io::stderr().lock(), "[{name}] {line}");
                if let Some(t) = &tail {
                    if let Ok(mut t) = t.lock() {
                        if t.len() == TAIL_LINES {
                            t.pop_front();
                        }
                        t.push_back(line.to_string());
                    }
                }
            }
        })
        .context("starting an output relay thread")
}

/// The CPU mask servo had before pinning itself: children start from it, not from servo's
/// own core, and apply their own request.
#[derive(Clone, Copy)]
pub struct BaseMask(libc::cpu_set_t);

impl std::fmt::Debug for BaseMask {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // SAFETY: CPU_COUNT only reads the set.
        let n = unsafe { libc::CPU_COUNT(&self.0) };
        write!(f, "BaseMask({n} cpus)")
    }
}

impl BaseMask {
    /// The calling thread's mask now.
    pub fn current() -> Self {
        // SAFETY: a zeroed cpu_set_t is a valid empty set; sched_getaffinity writes at most
        // its size.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set) != 0 {
                for c in 0..libc::CPU_SETSIZE as usize {
                    libc::CPU_SET(c, &mut set);
                }
            }
            Self(set)
        }
    }
}

/// Starts `spec`.
///
/// The child gets its own process group (a Ctrl-C on the terminal reaches servo only, which
/// stops the children in order), SIGTERM when servo dies (`PR_SET_PDEATHSIG`: no orphan
/// keeps publishing), the CPU mask servo started with and the normal scheduler (a pinned or
/// SCHED_FIFO servo must not hand its core or class down; each child applies its own
/// configuration). Its stdout and stderr are relayed to servo's stderr, prefixed.
pub fn spawn(spec: ChildSpec, mask: BaseMask) -> Result<Supervised> {
    let path = spec.path.clone();
    let mut cmd = Command::new(&path);
    cmd.args(&spec.args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .process_group(0);
    // SAFETY: getpid has no preconditions.
    let parent = unsafe { libc::getpid() };
    let set = mask.0;
    let nice = spec.nice;
    // SAFETY: the closure runs between fork and exec and only makes async-signal-safe
    // system calls on the calling (child) process.
    unsafe {
        cmd.pre_exec(move || {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong, 0, 0, 0);
            if libc::getppid() != parent {
                // servo died between fork and prctl.
                libc::_exit(1);
            }
            libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set);
            let p = libc::sched_param { sched_priority: 0 };
            libc::sched_setscheduler(0, libc::SCHED_OTHER, &p);
            if nice != 0 {
                libc::setpriority(libc::PRIO_PROCESS, 0, nice);
            }
            Ok(())
        });
    }
    let mut child = cmd.spawn().with_context(|| format!("starting {}", path.display()))?;
    let phase = if spec.kind.is_none() {
        Phase::Running
    } else {
        Phase::Starting
    };
    let pid = child.id();
    let tail = Arc::new(Mutex::new(VecDeque::with_capacity(TAIL_LINES)));
    let mut threads = Vec::new();
    if let Some(out) = child.stdout.take() {
        threads.push(relay(spec.name.clone(), out, None)?);
    }
    if let Some(err) = child.stderr.take() {
        threads.push(relay(spec.name.clone(), err, Some(tail.clone()))?);
    }
    Ok(Supervised {
        spec,
        child,
        pid,
        started_ns: now_ns(),
        ended_ns: None,
        phase,
        exit: None,
        health: None,
        cpu_ns: 0,
        killed: false,
        ready_ns: (phase == Phase::Running).then(now_ns),
        tail,
        threads,
    })
}

/// Sets the nice value of every thread of `pid`; the OS error of the first refused.
pub fn renice(pid: u32, nice: i32) -> std::io::Result<()> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task"))?;
    let mut first_err = None;
    for t in tasks.flatten() {
        let Some(tid) = t.file_name().to_str().and_then(|n| n.parse::<libc::id_t>().ok()) else {
            continue;
        };
        // SAFETY: setpriority has no memory preconditions.
        if unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, nice) } != 0 && first_err.is_none() {
            first_err = Some(std::io::Error::last_os_error());
        }
    }
    first_err.map_or(Ok(()), Err)
}

/// `exit 0`, `exit 2`, `signal 9 (SIGKILL)`.
pub fn describe(status: &ExitStatus) -> String {
    if let Some(code) = status.code() {
        format!("exit {code}")
    } else if let Some(sig) = status.signal() {
        let name = match sig {
            libc::SIGTERM => " (SIGTERM)",
            libc::SIGKILL => " (SIGKILL)",
            libc::SIGINT => " (SIGINT)",
            libc::SIGSEGV => " (SIGSEGV)",
            libc::SIGABRT => " (SIGABRT)",
            libc::SIGBUS => " (SIGBUS)",
            _ => "",
        };
        format!("signal {sig}{name}")
    } else {
        format!("{status}")
    }
}

impl Supervised {
    /// Whether its health says it has started (a child without health: once spawned).
    pub fn ready(&self) -> bool {
        self.spec.kind.is_none()
            || self
                .health
                .as_ref()
                .is_some_and(|(h, _)| self.spec.ready_states.contains(&h.state))
    }

    /// The state for status and summaries: the last health state while it lives.
    pub fn state_name(&self) -> String {
        match self.phase {
            Phase::Stopped => "stopped".into(),
            Phase::Died => "exited".into(),
            _ => match &self.health {
                Some((h, _)) => process_state::name(h.state).into(),
                None if self.spec.kind.is_none() => "running".into(),
                None => "starting".into(),
            },
        }
    }

    /// The kind's name of its health messages.
    pub fn kind_name(&self) -> &'static str {
        self.spec.kind.map_or("-", process_kind::name)
    }

    /// Notes a health message if it is this child's.
    pub fn offer(&mut self, h: &Health, received_ns: u64) -> bool {
        if h.pid != self.pid {
            return false;
        }
        self.health = Some((*h, received_ns));
        if self.phase == Phase::Starting && self.ready() {
            self.phase = Phase::Running;
            self.ready_ns.get_or_insert(received_ns);
        }
        true
    }

    /// Reads its CPU time (also from a zombie: /proc keeps it until reaped), then reaps it
    /// if it has exited. Returns its exit status the first time it is seen exited.
    pub fn poll(&mut self) -> Option<ExitStatus> {
        if self.exit.is_some() {
            return None;
        }
        if let Some(c) = proc_cpu_ns(self.pid) {
            self.cpu_ns = c;
        }
        match self.child.try_wait() {
            Ok(Some(status)) => {
                self.exit = Some(status);
                self.ended_ns = Some(now_ns());
                if self.phase != Phase::Stopped {
                    self.phase = Phase::Died;
                }
                Some(status)
            }
            _ => None,
        }
    }

    /// Whether it has exited (and been reaped).
    pub fn exited(&self) -> bool {
        self.exit.is_some()
    }

    /// Sends SIGTERM (after reading its CPU time) unless it has exited.
    pub fn terminate(&mut self) {
        if self.exit.is_some() {
            return;
        }
        if let Some(c) = proc_cpu_ns(self.pid) {
            self.cpu_ns = c;
        }
        self.phase = Phase::Stopped;
        // SAFETY: kill has no memory preconditions; the pid is our unreaped child, so it
        // cannot have been reused.
        unsafe { libc::kill(self.pid as libc::pid_t, libc::SIGTERM) };
    }

    /// SIGKILL and reap (blocking: a killed process exits at once).
    pub fn kill(&mut self) {
        if self.exit.is_some() {
            return;
        }
        self.killed = true;
        self.phase = Phase::Stopped;
        let _ = self.child.kill();
        if let Ok(status) = self.child.wait() {
            self.exit = Some(status);
            self.ended_ns = Some(now_ns());
        }
    }

    /// Wall time it ran, ns.
    pub fn wall_ns(&self) -> u64 {
        self.ended_ns.unwrap_or_else(now_ns).saturating_sub(self.started_ns)
    }

    /// CPU time over wall time, %.
    pub fn cpu_percent(&self) -> f64 {
        let wall = self.wall_ns();
        if wall == 0 {
            0.0
        } else {
            self.cpu_ns as f64 * 100.0 / wall as f64
        }
    }

    /// The last lines of its stderr, joined for an error message.
    pub fn stderr_tail(&self) -> String {
        self.tail
            .lock()
            .map(|t| t.iter().cloned().collect::<Vec<_>>().join(" | "))
            .unwrap_or_default()
    }

    /// Waits for the relay threads (after the child has exited, its pipes close).
    pub fn join_relays(&mut self) {
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }

    /// How it ended, for messages: `exit 0`, `signal 9 (SIGKILL)`, or `running`.
    pub fn exit_text(&self) -> String {
        self.exit.as_ref().map_or_else(|| "running".into(), describe)
    }
}

impl Drop for Supervised {
    /// A child is never left behind: one still running when its record goes away (an error
    /// path) is killed and reaped.
    fn drop(&mut self) {
        if self.exit.is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
