//! `servo bench pipeline`: the chain as `servo run` runs it, and in the same run a raw
//! iceoryx2 publisher → subscriber pair with the same payload, rate and wait strategy, so
//! that the chain's frame hop (camera-proc publishes → vision-proc takes) is compared with
//! what iceoryx2 itself costs on this machine under the same load.
//!
//! The pair is two extra children, the hidden commands `servo bench raw-pub` and
//! `servo bench raw-sub`, on the service `servo/<instance>/bench/raw` (publish-subscribe of
//! `[u8]` with a [`FrameHeader`] user header and the settings of `camera/frames`, and an
//! event service of the same name): 132 × 45 bytes at 1000 Hz with absolute-time sleeps,
//! notify after send; the subscriber waits in a WaitSet on the event and stamps each
//! sample as it takes it. At SIGTERM it writes its histogram as JSON (`--out`).
//!
//! Output of `servo bench pipeline --json FILE`:
//! ```json
//! {"ours": {"hop_us": S, "published_to_centres_us": S, "vision_processing_us": S,
//!           "transport_us": S},
//!  "raw": {"hop_us": S, "received": n, "gaps": n, "late": n, "wake_late_us": S},
//!  "budget_p50_us": 2 × raw.hop.p50 + vision_processing.p50,
//!  "frames_lost": n, "ratio_p50": 1.1, "duration_s": 10.0, "exit_code": 0,
//!  "summary": {…the servo run summary…}}
//! ```
//! S = `{"count", "p50", "p99", "p999", "max"}` in µs; ours.hop is `frame_to_vision` of the
//! summary; `ratio_p50` = ours.hop.p50 / raw.hop.p50 (null when raw has no samples).

use crate::children::ChildSpec;
use crate::run::{self, Failure, RunOptions};
use anyhow::{anyhow, Context, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use servo_runtime::clock::{next_on_grid_ns, now_ns, sleep_until_ns};
use servo_runtime::hist::{Hist, StatsUs};
use servo_runtime::ipc::{self, Svc};
use shm_schema::{FrameHeader, FrameMode};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Suffix of the raw pair's services (under `servo/<instance>/`).
pub const RAW_SUFFIX: &str = "bench/raw";

/// The ROI frame: 132 × 45 bytes.
pub const RAW_WIDTH: u32 = 132;
pub const RAW_HEIGHT: u32 = 45;

/// The raw subscriber's report file in the run directory.
pub fn raw_out_path(instance: &str) -> PathBuf {
    crate::rundir::run_dir(instance).join("bench-raw.json")
}

/// The raw pair as children of the run: the subscriber first, so the publisher finds it.
pub fn raw_specs(instance: &str, config: &servo_runtime::config::Config) -> Result<Vec<ChildSpec>> {
    let exe = std::env::current_exe().context("locating the servo executable")?;
    let out = raw_out_path(instance).display().to_string();
    let mk = |name: &str, args: Vec<String>| ChildSpec {
        name: name.to_string(),
        binary: "servo".into(),
        path: exe.clone(),
        args,
        kind: None,
        id: 0,
        ready_states: Vec::new(),
        nice: 0,
    };
    let base = |cmd: &str| -> Vec<String> {
        ["bench", cmd, "--instance", instance]
            .iter()
            .map(|s| s.to_string())
            .collect()
    };
    let mut sub = base("raw-sub");
    sub.extend([
        "--out".to_string(),
        out,
        "--late-after-us".into(),
        config.camera.late_after_us.to_string(),
    ]);
    let mut publisher = base("raw-pub");
    publisher.extend(["--rate-hz".to_string(), config.camera.roi_fps.to_string()]);
    Ok(vec![mk("raw-sub", sub), mk("raw-pub", publisher)])
}

/// `servo bench raw-pub`: 132 × 45-byte samples at `rate_hz` until SIGTERM.
pub fn raw_pub(instance: &str, rate_hz: f64) -> Result<()> {
    if !(rate_hz > 0.0 && rate_hz <= 20_000.0) {
        anyhow::bail!("--rate-hz {rate_hz}: outside (0, 20000]");
    }
    let node = ipc::node(instance, "bench-raw-pub")?;
    // The settings of camera/frames, so the pair pays what the chain's frame hop pays.
    let factory = ipc::frames_service(&node, instance, RAW_SUFFIX)?;
    let len = (RAW_WIDTH * RAW_HEIGHT) as usize;
    let publisher: Publisher<Svc, [u8], FrameHeader> = factory
        .publisher_builder()
        .initial_max_slice_len(len)
        .create()
        .map_err(|e| anyhow!("raw publisher: {e:?}"))?;
    let notifier: Notifier<Svc> = ipc::event_service(&node, instance, RAW_SUFFIX)?
        .notifier_builder()
        .create()
        .map_err(|e| anyhow!("raw notifier: {e:?}"))?;
    // Wait (up to 5 s) for the subscriber, so its count starts with the first sample.
    let until = now_ns() + 5_000_000_000;
    while factory.dynamic_config().number_of_subscribers() == 0 && now_ns() < until {
        if node.wait(Duration::from_millis(5)).is_err() {
            return Ok(());
        }
    }
    let period_ns = (1e9 / rate_hz).round() as u64;
    // On the monotonic clock's grid like the chain, three quarters of a period past it:
    // away from the chain's frames (50 µs past) and sim-proc's ticks (on the half
    // periods at the default 2 kHz), so that neither pair runs into the simulator.
    let t0 = next_on_grid_ns(now_ns(), period_ns, period_ns * 3 / 4).saturating_sub(period_ns);
    // Slot k is due at t0 + (k + 1)·period; its number is the sample's seq, so the
    // subscriber sees skipped slots as gaps.
    let mut slot = 0u64;
    loop {
        let due = t0 + (slot + 1) * period_ns;
        sleep_until_ns(due);
        if node.wait(Duration::ZERO).is_err() {
            return Ok(());
        }
        // Slots whose successor is also due are skipped, as the camera's are (lost): no
        // burst. The wake-up lateness of this do-nothing process is the machine's floor
        // for the camera's frame clock under the same load.
        let now = now_ns();
        let newest_due = (now - t0) / period_ns;
        if newest_due > slot + 1 {
            slot = newest_due - 1;
        }
        let due = t0 + (slot + 1) * period_ns;
        let mut sample = publisher.loan_slice(len).map_err(|e| anyhow!("raw loan: {e:?}"))?;
        *sample.user_header_mut() = FrameHeader {
            seq: slot,
            t_exposure_ns: due,
            t_published_ns: now_ns(),
            width: RAW_WIDTH,
            height: RAW_HEIGHT,
            mode: FrameMode::Roi as u32,
            ..Default::default()
        };
        sample.send().map_err(|e| anyhow!("raw send: {e:?}"))?;
        notifier.notify().map_err(|e| anyhow!("raw notify: {e:?}"))?;
        slot += 1;
    }
}

/// `servo bench raw-sub`: takes the samples as they are notified, records send → take,
/// writes the report to `out` at SIGTERM.
pub fn raw_sub(instance: &str, out: &Path, late_after_us: f64) -> Result<()> {
    let late_after_ns = (late_after_us.max(0.0) * 1e3) as u64;
    let node = ipc::node(instance, "bench-raw-sub")?;
    // The settings of camera/frames, so the pair pays what the chain's frame hop pays.
    let factory = ipc::frames_service(&node, instance, RAW_SUFFIX)?;
    let subscriber: Subscriber<Svc, [u8], FrameHeader> = factory
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("raw subscriber: {e:?}"))?;
    let listener: Listener<Svc> = ipc::event_service(&node, instance, RAW_SUFFIX)?
        .listener_builder()
        .create()
        .map_err(|e| anyhow!("raw listener: {e:?}"))?;
    let waitset = WaitSetBuilder::new()
        .create::<Svc>()
        .map_err(|e| anyhow!("WaitSet: {e:?}"))?;
    let _event = waitset
        .attach_notification(&listener)
        .map_err(|e| anyhow!("attach: {e:?}"))?;
    // Bounds the wait: a SIGTERM landing just before the wait is seen within 100 ms.
    let _tick = waitset
        .attach_interval(Duration::from_millis(100))
        .map_err(|e| anyhow!("attach: {e:?}"))?;
    let mut hop = Hist::new();
    let mut wake = Hist::new();
    let (mut received, mut gaps, mut late, mut last_seq) = (0u64, 0u64, 0u64, None::<u64>);
    loop {
        let r = waitset
            .wait_and_process_once(|_| CallbackProgression::Continue)
            .map_err(|e| anyhow!("WaitSet: {e:?}"))?;
        if r == WaitSetRunResult::TerminationRequest {
            break;
        }
        let _ = listener.try_wait(|_| {});
        while let Ok(Some(sample)) = subscriber.receive() {
            let taken = now_ns();
            let h = sample.user_header();
            hop.record_between(h.t_published_ns, taken);
            wake.record_between(h.t_exposure_ns, h.t_published_ns);
            late += (h.t_published_ns > h.t_exposure_ns + late_after_ns) as u64;
            if let Some(l) = last_seq {
                gaps += h.seq.saturating_sub(l + 1);
            }
            last_seq = Some(h.seq);
            received += 1;
        }
    }
    let report = serde_json::json!({
        "hop_us": hop.stats_us(),
        "received": received,
        "gaps": gaps,
        "late": late,
        "wake_late_us": wake.stats_us(),
    });
    std::fs::write(out, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

fn stats_from(v: &serde_json::Value) -> Option<StatsUs> {
    serde_json::from_value(v.get("hop_us")?.clone()).ok()
}

/// `servo bench pipeline`: returns the exit code.
pub fn pipeline(opts: &RunOptions, json: Option<&Path>) -> Result<u8, Failure> {
    let opts = RunOptions {
        bench_raw: true,
        ..opts.clone()
    };
    let r = run::run(&opts)?;
    let s = &r.summary;
    let ours = s.latency_us.frame_to_vision;
    let raw = r.raw.as_ref().and_then(stats_from);
    let ratio = raw.filter(|x| x.p50 > 0.0).map(|x| ours.p50 / x.p50);
    println!("bench pipeline of instance {}: {:.1} s", s.instance, s.duration_s);
    println!("hop (µs)                    count      p50      p99     p999      max");
    let row = |name: &str, x: &StatsUs| {
        println!(
            "  {name:<24} {:>8} {:>8.1} {:>8.1} {:>8.1} {:>8.1}",
            x.count, x.p50, x.p99, x.p999, x.max
        );
    };
    row("ours frame → vision", &ours);
    match &raw {
        Some(x) => row("raw publish → take", x),
        None => println!("  raw publish → take       (no report from raw-sub)"),
    }
    row("ours published → centres", &s.latency_us.published_to_centres);
    row("ours vision processing", &s.latency_us.vision_processing);
    row("ours … less processing", &s.latency_us.transport);
    // The issue's bound on the chain: two raw hops and the vision time, medians.
    let budget = raw.map(|x| 2.0 * x.p50 + s.latency_us.vision_processing.p50);
    if let Some(b) = budget {
        let p = s.latency_us.published_to_centres.p50;
        println!(
            "published → centres p50 {p:.1} µs vs 2 × raw p50 + vision p50 = {b:.1} µs ({:.2}); less each set's processing {:.1} µs vs 2 × raw {:.1} µs",
            p / b,
            s.latency_us.transport.p50,
            b - s.latency_us.vision_processing.p50
        );
    }
    println!(
        "frames lost {}, ratio p50 ours/raw {}",
        s.frames.lost,
        ratio.map_or("-".into(), |x| format!("{x:.2}"))
    );
    // The floor: what a process doing nothing but wake on the same absolute frame clock
    // loses and is late by on this machine, in the same run.
    let floor = r.raw.as_ref().and_then(|v| {
        let n = |k: &str| v.get(k).and_then(|x| x.as_u64());
        Some((n("received")?, n("gaps")?, n("late")?))
    });
    let cam = s.frames.lost_at_camera + s.frames.late;
    let pct = |x: u64, of: u64| 100.0 * x as f64 / of.max(1) as f64;
    let floor_text = floor.map_or("-".into(), |(rx, gaps, late)| {
        format!(
            "{gaps} lost + {late} late of {} slots ({:.3} %)",
            rx + gaps,
            pct(gaps + late, rx + gaps)
        )
    });
    println!(
        "camera lost + late: ours {} + {} of {} slots ({:.3} %); raw timer floor {floor_text}",
        s.frames.lost_at_camera,
        s.frames.late,
        s.frames.published + s.frames.lost_at_camera,
        pct(cam, s.frames.published + s.frames.lost_at_camera),
    );
    if let Some(f) = &r.failure {
        eprintln!("servo: {f}");
    }
    let mut raw_json = r.raw.clone().unwrap_or(serde_json::json!({"hop_us": null}));
    if raw_json.get("hop_us").is_none() {
        raw_json["hop_us"] = serde_json::Value::Null;
    }
    let doc = serde_json::json!({
        "ours": {
            "hop_us": ours,
            "published_to_centres_us": s.latency_us.published_to_centres,
            "vision_processing_us": s.latency_us.vision_processing,
            "transport_us": s.latency_us.transport,
        },
        "budget_p50_us": budget,
        "raw": raw_json,
        "frames_lost": s.frames.lost,
        "ratio_p50": ratio,
        "duration_s": s.duration_s,
        "exit_code": s.exit_code,
        "summary": s,
    });
    if let Some(path) = json {
        let text = serde_json::to_string_pretty(&doc).map_err(|e| Failure {
            code: 1,
            error: e.into(),
        })?;
        std::fs::write(path, text)
            .with_context(|| format!("writing {}", path.display()))
            .map_err(|e| Failure { code: 1, error: e })?;
    }
    Ok(s.exit_code)
}
