//! Real-time setup of a process: core pinning, `SCHED_FIFO`, `mlockall`, and (held by the
//! supervisor for the machine) the CPUs' idle wake-up latency. Each is asked for
//! only where configured, and each falls back cleanly: the process runs on, and one warning
//! line says what it did not get and why (DESIGN.md §5; this 2-core machine without
//! privileges runs everything unpinned under the normal scheduler).

/// What a process asks for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RtRequest {
    pub core: Option<usize>,
    pub fifo_priority: Option<i32>,
    pub mlockall: bool,
}

/// What it got.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtReport {
    /// The core the calling thread is pinned to.
    pub core: Option<usize>,
    pub fifo: bool,
    pub locked: bool,
    /// What was asked for and not granted, one clause each.
    pub refused: Vec<String>,
}

impl RtReport {
    /// One line for the log, `None` when everything asked for was granted.
    pub fn warning(&self, process: &str) -> Option<String> {
        (!self.refused.is_empty()).then(|| format!("warning: {process}: {}", self.refused.join("; ")))
    }

    /// `core` for [`shm_schema::Health::core`].
    pub fn core_i32(&self) -> i32 {
        self.core.map_or(-1, |c| c as i32)
    }
}

/// Applies `req` to the calling thread (pinning, scheduling) and process (memory lock).
///
/// Always, and needing no privilege: the thread's timer slack goes from Linux's default
/// 50 µs to 1 µs, so that absolute-time sleeps (the camera's frame clock, the stage's tick)
/// wake when asked rather than up to 50 µs later to batch with other timers.
pub fn apply(req: &RtRequest) -> RtReport {
    // SAFETY: PR_SET_TIMERSLACK takes a value in ns and touches only this thread.
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1000 as libc::c_ulong) };
    let mut report = RtReport::default();
    if let Some(core) = req.core {
        let present = allowed_cores();
        match present.iter().find(|c| c.id == core) {
            Some(&id) if core_affinity::set_for_current(id) => report.core = Some(core),
            Some(_) => report
                .refused
                .push(format!("not pinned to core {core} (sched_setaffinity refused)")),
            None => report.refused.push(format!(
                "not pinned: core {core} is not present ({} cores), running unpinned",
                present.len()
            )),
        }
    }
    if let Some(prio) = req.fifo_priority {
        let param = libc::sched_param { sched_priority: prio };
        // SAFETY: a valid sched_param for the calling thread (pid 0).
        let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if r == 0 {
            report.fifo = true;
        } else {
            report.refused.push(format!(
                "SCHED_FIFO {prio} refused ({}), normal scheduling",
                std::io::Error::last_os_error()
            ));
        }
    }
    if req.mlockall {
        // SAFETY: mlockall has no memory-safety preconditions.
        let r = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if r == 0 {
            report.locked = true;
        } else {
            report.refused.push(format!(
                "mlockall refused ({}), memory may page",
                std::io::Error::last_os_error()
            ));
        }
    }
    report
}

/// Applies the configuration's real-time request for a process pinned to `core` (if any)
/// and prints the one warning line for what was refused.
pub fn apply_configured(config: &crate::Config, core: Option<usize>, process: &str) -> RtReport {
    let r = &config.realtime;
    let report = apply(&RtRequest {
        core,
        fifo_priority: r.sched_fifo.then_some(r.fifo_priority),
        mlockall: r.mlockall,
    });
    if let Some(w) = report.warning(process) {
        eprintln!("{w}");
    }
    report
}

/// A PM QoS request for the whole machine's CPU wake-up latency (`/dev/cpu_dma_latency`),
/// in force while this value lives; the kernel drops it when the file closes, also when the
/// holder dies.
///
/// Idle CPUs then stay in idle states that wake within the bound: at 0 they poll instead of
/// halting. On a virtual machine a halted vCPU is woken by the host, which costs a hop
/// between processes several µs at the median (measured with `servo bench pipeline`, see
/// the README); on bare metal it keeps the cores out of deep C-states. The cost is power:
/// idle cores spin while the run lasts. The request needs write access to the device
/// (root, or a udev rule); without it the caller falls back with one warning.
#[derive(Debug)]
pub struct IdleLatency {
    _file: std::fs::File,
    /// The bound in force, µs.
    pub us: i32,
}

/// The PM QoS device.
pub const CPU_DMA_LATENCY: &str = "/dev/cpu_dma_latency";

impl IdleLatency {
    /// Asks for idle states that wake within `us` µs, on the device at `path`.
    pub fn request(path: &std::path::Path, us: i32) -> Result<Self, String> {
        use std::io::Write;
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(|e| format!("{} not opened ({e})", path.display()))?;
        // The device takes the bound as a native 32-bit integer.
        file.write_all(&us.to_ne_bytes())
            .map_err(|e| format!("{} not written ({e})", path.display()))?;
        Ok(Self { _file: file, us })
    }

    /// [`Self::request`] on [`CPU_DMA_LATENCY`] for the configuration's bound (`None` when
    /// it asks for none), with the one warning line when refused.
    pub fn configured(config: &crate::Config, process: &str) -> Option<Self> {
        let us = u32::try_from(config.realtime.cpu_dma_latency_us).ok()?;
        let us = i32::try_from(us).unwrap_or(i32::MAX);
        match Self::request(std::path::Path::new(CPU_DMA_LATENCY), us) {
            Ok(q) => Some(q),
            Err(e) => {
                eprintln!("warning: {process}: CPU idle latency not bounded: {e}; idle CPUs may sleep deeply");
                None
            }
        }
    }
}

/// The cores this process may run on, as they were at the first call (before any of its
/// threads was pinned: a thread inherits its creator's affinity, so asking later from a
/// thread spawned by a pinned one would see that one core).
fn allowed_cores() -> &'static [core_affinity::CoreId] {
    static ALLOWED: std::sync::OnceLock<Vec<core_affinity::CoreId>> = std::sync::OnceLock::new();
    ALLOWED.get_or_init(|| core_affinity::get_core_ids().unwrap_or_default())
}

/// Lets the calling thread run on every core the process may use (a thread inherits its
/// creator's pinning); a refusal leaves it as it was.
pub fn unpin_current() {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET only writes within it, and
    // sched_setaffinity reads it for the calling thread (pid 0).
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for c in allowed_cores() {
            libc::CPU_SET(c.id, &mut set);
        }
        libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set);
    }
}

/// Number of cores present.
pub fn cores_present() -> usize {
    allowed_cores().len().max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_asked_nothing_refused() {
        let r = apply(&RtRequest::default());
        // SAFETY: reads this thread's timer slack.
        assert_eq!(unsafe { libc::prctl(libc::PR_GET_TIMERSLACK) }, 1000);
        assert_eq!(r, RtReport::default());
        assert!(r.warning("x").is_none());
        assert_eq!(r.core_i32(), -1);
    }

    #[test]
    fn the_idle_latency_request_writes_the_bound_and_reports_a_refusal() {
        let dir = std::env::temp_dir().join(format!("servo-rt-qos-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let dev = dir.join("cpu_dma_latency");
        std::fs::write(&dev, b"").expect("stand-in device");
        let q = IdleLatency::request(&dev, 7).expect("granted");
        assert_eq!(q.us, 7);
        assert_eq!(std::fs::read(&dev).expect("read back"), 7i32.to_ne_bytes());
        let e = IdleLatency::request(&dir.join("absent"), 0).expect_err("no such device");
        assert!(e.contains("absent") && e.contains("not opened"), "{e}");
        std::fs::remove_dir_all(&dir).expect("cleanup");
    }

    #[test]
    fn an_absent_core_falls_back_with_one_warning() {
        let r = apply(&RtRequest {
            core: Some(4096),
            ..Default::default()
        });
        assert_eq!(r.core, None);
        let w = r.warning("vision-proc").expect("a warning");
        assert!(w.contains("core 4096") && w.lines().count() == 1, "{w}");
    }
}
