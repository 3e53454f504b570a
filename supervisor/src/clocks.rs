//! `servo bench clocks`: how often this machine holds a 1 kHz frame clock off its core, for
//! one clock and for two clocks on two cores (camera-proc's `cores.camera`).
//!
//! Two threads wake at the same absolute times, every period, each spinning for `work_us`
//! (the camera's render) before sleeping again; each slot's lateness (wake time − due time)
//! is kept per thread. A slot is late for one clock when that thread woke more than
//! `late_after_us` after it was due, and late for the pair when both did (the camera takes
//! a slot with whichever clock wakes first). Run once with the threads pinned to cores 0
//! and 1 and once unpinned, with idle CPUs polling as during `servo run`
//! (`realtime.cpu_dma_latency_us` of the default configuration). Output (`--json FILE`):
//!
//! ```json
//! {"period_us": 1000.0, "work_us": 70.0, "late_after_us": 500.0, "slots": 20000,
//!  "pinned": {"late": [57, 38], "late_both": 0, "lateness_us": [S, S]},
//!  "unpinned": {"late": [96, 128], "late_both": 71, "lateness_us": [S, S]}}
//! ```
//! S = `{"count", "p50", "p99", "p999", "max"}` in µs.

use anyhow::{anyhow, Result};
use servo_runtime::clock::{now_ns, sleep_until_ns};
use servo_runtime::hist::{Hist, StatsUs};
use servo_runtime::rt::{self, RtRequest};
use std::path::{Path, PathBuf};

/// Arguments of `servo bench clocks`.
#[derive(Debug, Clone, clap::Args)]
pub struct Clocks {
    /// Seconds in all (half pinned, half unpinned).
    #[arg(long, default_value_t = 40.0)]
    pub duration: f64,
    /// The clock's period, µs.
    #[arg(long, default_value_t = 1000.0)]
    pub period_us: f64,
    /// Work after each wake (the camera's render), µs.
    #[arg(long, default_value_t = 70.0)]
    pub work_us: f64,
    /// A wake later than this after the slot was due is late, µs.
    #[arg(long, default_value_t = 500.0)]
    pub late_after_us: f64,
    /// Write the result as JSON to FILE.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// One arrangement's result.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Arrangement {
    /// Slots each clock was late for.
    pub late: [u64; 2],
    /// Slots both were late for.
    pub late_both: u64,
    pub lateness_us: [StatsUs; 2],
}

/// Runs `slots` slots with two clocks, pinned to cores 0 and 1 or not.
pub fn measure(slots: usize, period_ns: u64, work_ns: u64, late_after_ns: u64, pinned: bool) -> Arrangement {
    let t0 = now_ns() + 2 * period_ns;
    let run = |core: usize| {
        if pinned {
            rt::apply(&RtRequest {
                core: Some(core),
                ..Default::default()
            });
        } else {
            rt::apply(&RtRequest::default());
        }
        let mut lateness = Vec::with_capacity(slots);
        for k in 0..slots as u64 {
            let due = t0 + (k + 1) * period_ns;
            sleep_until_ns(due);
            let woke = now_ns();
            lateness.push(woke.saturating_sub(due));
            while now_ns() < woke + work_ns {
                std::hint::spin_loop();
            }
        }
        lateness
    };
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| run(0));
        let b = s.spawn(|| run(1));
        (a.join().unwrap_or_default(), b.join().unwrap_or_default())
    });
    let mut late = [0u64; 2];
    let mut late_both = 0;
    let mut hists = [Hist::new(), Hist::new()];
    for (&x, &y) in a.iter().zip(&b) {
        let (lx, ly) = (x > late_after_ns, y > late_after_ns);
        late[0] += lx as u64;
        late[1] += ly as u64;
        late_both += (lx && ly) as u64;
        hists[0].record(x.max(1));
        hists[1].record(y.max(1));
    }
    Arrangement {
        late,
        late_both,
        lateness_us: [hists[0].stats_us(), hists[1].stats_us()],
    }
}

/// `servo bench clocks`: prints both arrangements, writes JSON if asked; returns the exit
/// code.
pub fn clocks(c: &Clocks, json: Option<&Path>) -> Result<u8> {
    if !(c.duration > 0.0 && c.period_us > 0.0 && c.work_us >= 0.0 && c.work_us < c.period_us) {
        return Err(anyhow!("need duration > 0 and 0 ≤ work < period"));
    }
    if rt::cores_present() < 2 {
        eprintln!("warning: servo: one core: the pinned arrangement has both clocks on it");
    }
    // As during `servo run`: idle CPUs poll (the default `realtime.cpu_dma_latency_us`).
    let _idle = rt::IdleLatency::configured(&servo_runtime::config::Config::default_config(), "servo");
    let period_ns = (c.period_us * 1e3) as u64;
    let slots = (c.duration * 1e6 / c.period_us) as usize;
    let (work_ns, late_ns) = ((c.work_us * 1e3) as u64, (c.late_after_us * 1e3) as u64);
    // Half the time each, pinned first.
    let pinned = measure(slots / 2, period_ns, work_ns, late_ns, true);
    let unpinned = measure(slots / 2, period_ns, work_ns, late_ns, false);
    println!(
        "frame clocks: {} slots of {} µs each way, {} µs of work, late = more than {} µs",
        slots / 2,
        c.period_us,
        c.work_us,
        c.late_after_us
    );
    for (name, a) in [("pinned to cores 0 and 1", &pinned), ("unpinned", &unpinned)] {
        println!(
            "  {name:<24} late: clock A {:>5}  clock B {:>5}  both {:>5}   lateness p50 {:.1} / {:.1} µs, max {:.0} / {:.0} µs",
            a.late[0],
            a.late[1],
            a.late_both,
            a.lateness_us[0].p50,
            a.lateness_us[1].p50,
            a.lateness_us[0].max,
            a.lateness_us[1].max
        );
    }
    if let Some(path) = json {
        let doc = serde_json::json!({
            "period_us": c.period_us,
            "work_us": c.work_us,
            "late_after_us": c.late_after_us,
            "slots": slots / 2,
            "pinned": pinned,
            "unpinned": unpinned,
        });
        std::fs::write(path, serde_json::to_string_pretty(&doc)?)?;
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_slot_is_measured_for_both_clocks_and_both_late_is_the_overlap() {
        for pinned in [true, false] {
            // A 0 µs threshold makes every slot late for both: the overlap is then all.
            let all = measure(20, 1_000_000, 10_000, 0, pinned);
            assert_eq!([all.lateness_us[0].count, all.lateness_us[1].count], [20, 20]);
            assert_eq!((all.late, all.late_both), ([20, 20], 20));
            // A threshold beyond the run: none late.
            let none = measure(20, 1_000_000, 10_000, 10_000_000_000, pinned);
            assert_eq!((none.late, none.late_both), ([0, 0], 0));
        }
    }
}
