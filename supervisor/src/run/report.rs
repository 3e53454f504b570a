//! What a run leaves for people: `status.json` while it runs, the leftover check and the
//! summary at the end.

use super::State;
use crate::children;
use crate::rundir;
use crate::status::{self, ProcStatus, StatusFile};
use crate::summary::{self, Cpu, Leftover, ProcSummary, Summary};
use servo_runtime::clock::{now_ns, process_cpu_ns};
use servo_runtime::ipc;
use shm_schema::{process_kind, process_state, Health};
use std::time::Duration;

/// `status.json` is rewritten this often, ns.
const STATUS_PERIOD_NS: u64 = 500_000_000;

fn core_of(h: Option<&Health>) -> Option<u32> {
    h.and_then(|h| u32::try_from(h.core).ok())
}

/// Rewrites `status.json` when due (or now with `force`).
pub(super) fn write_status(st: &mut State, force: bool) {
    let now = now_ns();
    if !force && now < st.next_status_ns {
        return;
    }
    st.next_status_ns = now + STATUS_PERIOD_NS;
    let mut processes: Vec<ProcStatus> = st
        .children
        .iter()
        .map(|c| {
            let h = c.health.as_ref().map(|(h, _)| h);
            ProcStatus {
                name: c.spec.name.clone(),
                binary: c.spec.binary.clone(),
                pid: c.pid,
                core: core_of(h),
                state: c.state_name(),
                alive: !c.exited(),
                supervised: true,
                started_ns: c.started_ns,
                items: h.map_or(0, |h| h.items),
                lost: h.map_or(0, |h| h.lost),
                late: h.map_or(0, |h| h.late),
                deadline_misses: h.map_or(0, |h| h.deadline_misses),
                errors: h.map_or(0, |h| h.errors),
                cpu_percent: Some(c.cpu_percent()),
                exit: c.exit.as_ref().map(children::describe),
                last_error: h.map_or(String::new(), |h| h.error().to_string()),
            }
        })
        .collect();
    for (&pid, (h, _)) in &st.external {
        let alive = status::pid_alive(pid);
        processes.push(ProcStatus {
            name: st.name_of_kind(h),
            binary: process_kind::name(h.process).to_string(),
            pid,
            core: core_of(Some(h)),
            state: if alive {
                process_state::name(h.state).to_string()
            } else {
                "exited".into()
            },
            alive,
            supervised: false,
            started_ns: 0,
            items: h.items,
            lost: h.lost,
            late: h.late,
            deadline_misses: h.deadline_misses,
            errors: h.errors,
            cpu_percent: None,
            exit: None,
            last_error: h.error().to_string(),
        });
    }
    let file = StatusFile {
        instance: st.instance.clone(),
        running: true,
        servo_pid: std::process::id(),
        started_ns: st.t0_ns,
        updated_ns: now,
        config: rundir::config_path(&st.dir).display().to_string(),
        processes,
    };
    if let Err(e) = status::write(&st.dir, &file) {
        // Status is for people looking in; the run goes on without it.
        eprintln!("servo: {e:#}");
    }
}

/// Nodes and services of `instance` still there; dead nodes are cleaned first and the
/// check repeated for up to a second (a child's last resources go as it exits).
pub(super) fn leftovers(instance: &str) -> Leftover {
    let mut left = Leftover::default();
    for attempt in 0..10 {
        ipc::cleanup_dead_nodes();
        // An observer (a monitor, a recorder) may stay attached: its node is not the
        // run's, and the services it subscribes to are held open by it (the others, the
        // supervisor's request and reply among them, still count).
        let (observers, nodes): (Vec<String>, Vec<String>) = ipc::live_nodes(instance)
            .into_iter()
            .partition(|n| crate::tap::is_observer(n, instance));
        left.nodes = nodes;
        left.services = ipc::services_of(instance)
            .into_iter()
            .filter(|svc| observers.is_empty() || !crate::tap::observed(svc, instance))
            .collect();
        if left.nodes.is_empty() && left.services.is_empty() {
            break;
        }
        if attempt < 9 {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    left.nodes.sort();
    left.services.sort();
    left.services.dedup();
    left
}

pub(super) fn build_summary(st: &State, measured_s: f64, leftover: Leftover) -> Summary {
    let col = &st.collector;
    let camera = st
        .children
        .iter()
        .filter(|c| c.spec.kind == Some(process_kind::CAMERA))
        .find_map(|c| c.health.as_ref().map(|(h, _)| *h));
    let mut s = Summary {
        instance: st.instance.clone(),
        duration_s: measured_s,
        exit_code: u8::from(st.failure.is_some()),
        ..Default::default()
    };
    // Every camera-proc of the run (one restarted goes on from its predecessor).
    for h in st
        .children
        .iter()
        .chain(&st.retired)
        .filter(|c| c.spec.kind == Some(process_kind::CAMERA))
        .filter_map(|c| c.health.as_ref().map(|(h, _)| h))
    {
        s.frames.published += h.items;
        s.frames.late += h.late;
        s.frames.lost_at_camera += h.lost;
    }
    if let Some(h) = &camera {
        s.latency_us.exposure_to_published = summary::stats_of(&h.latency);
    }
    s.faults = summary::Faults {
        restarts: st
            .restarts
            .iter()
            .filter(|(_, r)| r.total > 0)
            .map(|(n, r)| (n.clone(), r.total))
            .collect(),
        frames_without_centres: st
            .children
            .iter()
            .chain(&st.retired)
            .filter(|c| c.spec.kind == Some(process_kind::CONTROL))
            .filter_map(|c| c.health.as_ref().map(|(h, _)| h.lost))
            .sum(),
        max_recovery_ms: st.recoveries_ms.iter().map(|(_, ms)| *ms).fold(0.0, f64::max),
        job_resumed: st.print.as_ref().map_or(0, |p| p.resumed),
    };
    s.frames.without_centres = s.frames.published.saturating_sub(col.seqs.distinct());
    s.frames.lost = s.frames.lost_at_camera + s.frames.without_centres;

    let vision_items: u64 = st
        .children
        .iter()
        .filter_map(|c| c.health.as_ref().map(|(h, _)| h))
        .chain(st.external.values().map(|(h, _)| h))
        .filter(|h| h.process == process_kind::VISION)
        .map(|h| h.items)
        .sum();
    let e = &col.errors;
    s.centres = summary::Centres {
        published: vision_items,
        received: col.received,
        distinct_frames: col.seqs.distinct(),
        duplicates: col.seqs.duplicates(),
        stale: col.seqs.stale(),
        sets_without_truth: col.sets_without_truth,
        sets_not_roi: col.sets_not_roi,
        silences: st.silences,
        per_second: col.per_second.clone(),
        vision_error_px: summary::VisionError {
            rms: e.rms_px(),
            max: e.max_px(),
            mean: e.mean_px(),
            matched: e.matched,
            false_cups: e.false_cups,
            missed_cups: e.missed_cups,
            ignored_cups: e.ignored_cups,
            sets: e.sets,
        },
    };
    let h = &col.hops;
    s.latency_us.published_to_centres = h.published_to_centres.stats_us();
    s.latency_us.exposure_to_centres = h.exposure_to_centres.stats_us();
    s.latency_us.frame_to_vision = h.frame_to_vision.stats_us();
    s.latency_us.vision_processing = h.vision_processing.stats_us();
    s.latency_us.centres_to_servo = h.centres_to_servo.stats_us();
    s.latency_us.transport = h.transport.stats_us();

    let servo_wall = now_ns().saturating_sub(st.t0_ns);
    let cpu = |cpu_ns: u64, wall_ns: u64| Cpu {
        percent: if wall_ns == 0 {
            0.0
        } else {
            cpu_ns as f64 * 100.0 / wall_ns as f64
        },
        cpu_s: cpu_ns as f64 / 1e9,
        wall_s: wall_ns as f64 / 1e9,
    };
    s.cpu.insert("servo".into(), cpu(process_cpu_ns(), servo_wall));
    for c in &st.children {
        s.cpu.insert(c.spec.name.clone(), cpu(c.cpu_ns, c.wall_ns()));
    }

    let proc_summary = |name: String, pid: u32, supervised: bool, h: Option<&Health>| ProcSummary {
        name,
        pid,
        core: core_of(h),
        supervised,
        items: h.map_or(0, |h| h.items),
        lost: h.map_or(0, |h| h.lost),
        late: h.map_or(0, |h| h.late),
        deadline_misses: h.map_or(0, |h| h.deadline_misses),
        errors: h.map_or(0, |h| h.errors),
        last_error: h.map_or(String::new(), |h| h.error().to_string()),
        processing_us: h.map_or_else(Default::default, |h| summary::stats_of(&h.processing)),
        latency_us: h.map_or_else(Default::default, |h| summary::stats_of(&h.latency)),
        ..Default::default()
    };
    for c in st.retired.iter().chain(&st.children) {
        let mut p = proc_summary(c.spec.name.clone(), c.pid, true, c.health.as_ref().map(|(h, _)| h));
        p.exit = c.exit.as_ref().map(children::describe);
        p.killed = c.killed;
        s.processes.push(p);
    }
    for (&pid, (h, _)) in &st.external {
        s.processes.push(proc_summary(st.name_of_kind(h), pid, false, Some(h)));
    }
    s.deadline_misses = s.processes.iter().map(|p| p.deadline_misses).sum();
    s.events = st.events.clone();
    s.leftover = leftover;
    s
}
