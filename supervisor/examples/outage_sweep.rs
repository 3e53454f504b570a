//! Sweeps one outage over a job on the lockstep machine (`servo::lockstep`): for each
//! start frame, one run; a line per run (how it ended, drops over 10 µm from their cups,
//! each re-lock check with the prediction's true error against its bound) and a summary.
//!
//! ```text
//! cargo run --release -p supervisor --example outage_sweep -- camera --from 200 --to 3000 --step 11 --len 100
//! ```
//!
//! `camera`: frames lost (camera-proc restarting); `held`: control-proc off the CPU (the
//! drive's watchdog brakes); `killed`: control-proc restarted, its successor taking over.
//! `--extra` is TOML merged over the defaults (another machine, another job).

use anyhow::{anyhow, Result};
use clap::{Parser, ValueEnum};
use servo_runtime::config::Config;
use std::sync::atomic::{AtomicU64, Ordering};
use supervisor::lockstep::{self, Latencies, Outages};

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Kind {
    Camera,
    Held,
    Killed,
}

#[derive(Debug, Parser)]
struct Cli {
    kind: Kind,
    #[arg(long, default_value_t = 200)]
    from: u64,
    #[arg(long, default_value_t = 3000)]
    to: u64,
    #[arg(long, default_value_t = 11)]
    step: u64,
    /// Frames the outage lasts.
    #[arg(long, default_value_t = 100)]
    len: u64,
    #[arg(long, default_value = "")]
    extra: String,
}

static LOSE_FROM: AtomicU64 = AtomicU64::new(0);
static LOSE_TO: AtomicU64 = AtomicU64::new(0);

fn lose(k: u64) -> bool {
    (LOSE_FROM.load(Ordering::Relaxed)..LOSE_TO.load(Ordering::Relaxed)).contains(&k)
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    if cli.step == 0 {
        return Err(anyhow!("--step must be > 0"));
    }
    let config = Config::merged(&cli.extra, "--extra")?;
    let (mut runs, mut misprinted_runs, mut not_done, mut ratios) = (0, 0, 0, Vec::new());
    let mut k = cli.from;
    while k < cli.to {
        let mut outages = Outages::default();
        let mut drop_frame: Option<lockstep::DropFrame> = None;
        match cli.kind {
            Kind::Camera => {
                LOSE_FROM.store(k, Ordering::Relaxed);
                LOSE_TO.store(k + cli.len, Ordering::Relaxed);
                drop_frame = Some(lose);
            }
            Kind::Held => outages.control_held = Some((k, k + cli.len)),
            Kind::Killed => outages.control_killed = Some((k, k + cli.len)),
        }
        let o = lockstep::run_with(&config, Latencies::default(), drop_frame, outages, 60.0)?;
        let errors: Vec<f64> = o
            .landings
            .iter()
            .map(|l| l.aim_error_um[0].hypot(l.aim_error_um[1]))
            .collect();
        let bad = errors.iter().filter(|e| **e > 10.0).count();
        let worst = errors.iter().copied().fold(0.0, f64::max);
        let done = o.final_mode == shm_schema::control_mode::DONE;
        runs += 1;
        misprinted_runs += usize::from(bad > 0);
        not_done += usize::from(!done);
        println!(
            "{:?} {k}+{}: mode {} printed {} over 10 µm {bad} worst {worst:.1} resumed {} stop {}",
            cli.kind,
            cli.len,
            o.final_mode,
            o.printed,
            o.resumed,
            o.stop_reason.as_deref().unwrap_or("-")
        );
        for (c, truth) in &o.relocks {
            // The true error against the bound (with the check's 5 µm of slack).
            let ratio = (truth[0].abs() / (c.bound_um[0] + 5.0)).max(truth[1].abs() / (c.bound_um[1] + 5.0));
            ratios.push(ratio);
            println!(
                "  re-lock: read ({:.1}, {:.1}) truly ({:.1}, {:.1}) bound ({:.1}, {:.1}) ratio {ratio:.2} {:?}",
                c.read_um[0], c.read_um[1], truth[0], truth[1], c.bound_um[0], c.bound_um[1], c.verdict
            );
        }
        k += cli.step;
    }
    ratios.sort_by(f64::total_cmp);
    let q = |p: f64| ratios.get(((ratios.len() as f64 - 1.0) * p).round() as usize).copied();
    println!(
        "SUMMARY {:?} len {}: {runs} runs, {misprinted_runs} with a drop over 10 µm, {not_done} not done; {} re-lock checks, true error / bound median {:.2} p90 {:.2} max {:.2}",
        cli.kind,
        cli.len,
        ratios.len(),
        q(0.5).unwrap_or(f64::NAN),
        q(0.9).unwrap_or(f64::NAN),
        q(1.0).unwrap_or(f64::NAN)
    );
    Ok(())
}
