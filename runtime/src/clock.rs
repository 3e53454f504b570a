//! `CLOCK_MONOTONIC` time in nanoseconds, the time base of every message (DESIGN.md §3).

/// Now, `CLOCK_MONOTONIC`, ns.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// CPU time of the calling process (all threads), ns.
pub fn process_cpu_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: as above.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// The first time after `t_ns` that is `phase_ns` past a multiple of `period_ns` on the
/// monotonic clock: processes that tick on such grids keep a fixed phase to each other
/// without talking, also across restarts.
pub fn next_on_grid_ns(t_ns: u64, period_ns: u64, phase_ns: u64) -> u64 {
    let period = period_ns.max(1);
    let phase = phase_ns % period;
    let base = t_ns - t_ns % period + phase;
    if base > t_ns {
        base
    } else {
        base + period
    }
}

/// Sleeps until the absolute monotonic time `t_ns` (no drift from relative sleeps; returns
/// at once if it has passed). Interrupted sleeps are resumed.
pub fn sleep_until_ns(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with
        // TIMER_ABSTIME.
        let r = unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
        if r != libc::EINTR {
            return;
        }
        if now_ns() >= t_ns {
            return;
        }
    }
}

/// CPU time (user + system) of process `pid` from `/proc/<pid>/stat`, ns; `None` if the
/// process is gone.
pub fn proc_cpu_ns(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may contain spaces.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // Fields 14 and 15 (utime, stime) are 11 and 12 after the state (field 3).
    let ticks: u64 = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
    Some(ticks * 1_000_000_000 / hz)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_points_are_after_the_time_and_on_the_phase() {
        assert_eq!(next_on_grid_ns(1_000, 500, 50), 1_050);
        assert_eq!(next_on_grid_ns(1_050, 500, 50), 1_550);
        assert_eq!(next_on_grid_ns(1_049, 500, 50), 1_050);
        assert_eq!(next_on_grid_ns(1_499, 500, 0), 1_500);
        assert_eq!(next_on_grid_ns(7, 500, 550), 50);
    }

    #[test]
    fn sleeps_until_the_absolute_time() {
        let t0 = now_ns();
        sleep_until_ns(t0 + 2_000_000);
        let t1 = now_ns();
        assert!(t1 >= t0 + 2_000_000);
        sleep_until_ns(t0); // in the past: returns
    }

    #[test]
    fn reads_own_cpu_time_from_proc() {
        // Burn 50 ms of CPU (/proc counts in clock ticks, usually 10 ms).
        let start = process_cpu_ns();
        let mut x = 0u64;
        while process_cpu_ns() < start + 50_000_000 {
            x = std::hint::black_box(x.wrapping_mul(31).wrapping_add(1));
        }
        let cpu = proc_cpu_ns(std::process::id()).expect("own /proc entry");
        assert!(cpu >= 30_000_000 && cpu <= process_cpu_ns() + 20_000_000, "{cpu}");
        assert!(proc_cpu_ns(u32::MAX).is_none());
    }
}
