//! Real-time setup of a process: core pinning, `SCHED_FIFO`, `mlockall`. Each is asked for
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
        let present = core_affinity::get_core_ids().unwrap_or_default();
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

/// Number of cores present.
pub fn cores_present() -> usize {
    core_affinity::get_core_ids().map_or(1, |c| c.len())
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
