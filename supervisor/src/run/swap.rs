//! The running side of `servo swap-vision` (see `crate::swap`) and of vision fail-over:
//! which vision instance is active, named on `vision/active`.

use super::report::write_status;
use super::{Ports, State};
use crate::children::{self, Phase};
use crate::swap::{Agreement, Figures, Verdict};
use servo_runtime::clock::now_ns;
use servo_runtime::config::vision_algorithm_name;
use servo_runtime::ipc;
use shm_schema::{process_kind, reply_state, request_kind, CentreSet, ServoReply, ServoRequest, VisionActive};
use std::path::PathBuf;

/// Request ids answered, kept to answer each once (a client resends until answered).
const ANSWERED_MAX: usize = 64;
/// Frames between the switch's publication and the frame it takes effect from.
const SWITCH_AHEAD: u64 = 3;
/// Old instances get this long to exit after SIGTERM, ns.
const STOP_NS: u64 = 2_000_000_000;

/// Nice value of a vision instance while it starts: its start-up (40–55 ms of CPU here,
/// page faults and zeroed memory) at nice 0 held control off for over 5 ms on this 2-core
/// machine, and the drive's watchdog braked the stage; at nice 10 a drop landed 10.4 µm
/// off while the new standby started (control's loop held off); at 19 it takes the CPU
/// the loop leaves.
const START_NICE: i32 = 19;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    /// The candidate is starting.
    Starting,
    /// It runs; its sets are compared with the active one's.
    Comparing,
    /// The candidate is active from `from_frame`; the old ones run until control has used
    /// a frame from it on.
    Switched { from_frame: u64 },
    /// The old active instance was stopped; the new standbys are starting.
    Standbys { from_frame: u64 },
    /// The old standbys were sent SIGTERM.
    Stopping { until_ns: u64, from_frame: u64 },
}

/// A swap under way. One instance is started at a time (two start-ups at once on this
/// machine held control off for 12 ms, and the job stopped on its tracking error): the
/// candidate, compared and switched to; then each standby, after which the old ones stop.
#[derive(Debug)]
pub(super) struct SwapRun {
    req: ServoRequest,
    algorithm: Option<u8>,
    binary: Option<PathBuf>,
    /// Child indices: the instance active before the swap and the standbys beside it; the
    /// candidate; the new standbys (once started).
    old_active: Vec<usize>,
    old_standby: Vec<usize>,
    candidate: usize,
    new_standby: Vec<usize>,
    step: Step,
    agreement: Agreement,
    deadline_ns: u64,
}

impl SwapRun {
    /// Its new instances, started so far.
    fn new_ones(&self) -> impl Iterator<Item = usize> + '_ {
        std::iter::once(self.candidate).chain(self.new_standby.iter().copied())
    }

    /// Before the switch: the new instances can still be given up.
    fn before_switch(&self) -> bool {
        matches!(self.step, Step::Starting | Step::Comparing)
    }
}

/// The vision-proc children of the current generation: running, starting, or dead and
/// waiting for their restart.
fn current_vision(st: &State) -> Vec<usize> {
    st.children
        .iter()
        .enumerate()
        .filter(|(i, c)| {
            c.spec.kind == Some(process_kind::VISION)
                && match c.phase {
                    Phase::Starting | Phase::Running => true,
                    Phase::Died => st.pending_restarts.iter().any(|(k, _)| k == i),
                    Phase::Stopped => false,
                }
        })
        .map(|(i, _)| i)
        .collect()
}

fn reply(ports: &Ports, st: &State, req: &ServoRequest, state: u32, f: Figures, from_frame: u64, msg: &str) {
    let mut r = ServoReply {
        request_id: req.id,
        t_ns: now_ns(),
        from_frame,
        state,
        active: st.active.active,
        compared: f.compared,
        differing: f.differing,
        p99_px: f.p99_px as f32,
        max_px: f.max_px as f32,
        ..Default::default()
    };
    r.set_message(msg);
    let _ = ports.replies.send(r);
}

/// Names `active` the active instance from `from_frame` on.
fn publish_active(ports: &Ports, st: &mut State, active: u32, from_frame: u64) {
    let previous = st.active.for_frame(from_frame.saturating_sub(1));
    st.active = VisionActive {
        seq: st.active.seq + 1,
        from_frame,
        active,
        previous,
    };
    let _ = ports.active.send(st.active);
}

/// Requests from clients: each answered once.
pub(super) fn take_requests(ports: &Ports, st: &mut State) {
    while let Ok(Some(req)) = ports.requests.recv() {
        if st.answered.contains(&req.id) {
            continue;
        }
        if st.answered.len() == ANSWERED_MAX {
            st.answered.pop_front();
        }
        st.answered.push_back(req.id);
        let refuse = |st: &State, why: &str| reply(ports, st, &req, reply_state::REFUSED, Figures::default(), 0, why);
        if req.kind != request_kind::SWAP_VISION {
            refuse(st, &format!("unknown request kind {}", req.kind));
            continue;
        }
        if st.swap.is_some() {
            refuse(st, "a swap is already under way");
            continue;
        }
        if st.stop || st.job_over {
            refuse(st, "the run is ending");
            continue;
        }
        if !st.print.as_ref().is_none_or(|p| p.servoed) {
            refuse(
                st,
                "the machine is homing (full frames, measured by one instance): swap when it servos",
            );
            continue;
        }
        let algorithm = (req.algorithm != 0xff).then_some(req.algorithm);
        if algorithm.is_some_and(|a| vision_algorithm_name(a) == "unknown") {
            refuse(st, &format!("unknown algorithm code {}", req.algorithm));
            continue;
        }
        let binary = (!req.binary().is_empty()).then(|| PathBuf::from(req.binary()));
        if let Some(b) = &binary {
            if !is_executable(b) {
                refuse(st, &format!("--binary {}: not an executable file", b.display()));
                continue;
            }
        }
        start(ports, st, req, algorithm, binary);
    }
}

fn is_executable(p: &std::path::Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

/// The next free vision instance id.
fn next_id(st: &State) -> u32 {
    st.children
        .iter()
        .chain(&st.retired)
        .filter(|c| c.spec.kind == Some(process_kind::VISION))
        .map(|c| c.spec.id + 1)
        .max()
        .unwrap_or(0)
}

/// Starts instance `id` like `template` with the swap's algorithm and binary, at
/// [`START_NICE`]; its child index.
fn spawn_instance(
    st: &mut State,
    template: usize,
    id: u32,
    algorithm: Option<u8>,
    binary: Option<&PathBuf>,
) -> Result<usize, String> {
    let mut spec = st.children[template].spec.clone();
    spec.id = id;
    spec.name = format!("vision-proc-{id}");
    spec.nice = START_NICE;
    let mut args = Vec::new();
    let mut it = spec.args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--id" | "--algo" => {
                it.next();
            }
            _ => args.push(a.clone()),
        }
    }
    args.extend(["--id".into(), id.to_string()]);
    let algo = algorithm.or_else(|| algo_arg(&spec.args).and_then(servo_runtime::config::vision_algorithm));
    if let Some(a) = algo {
        args.extend(["--algo".into(), vision_algorithm_name(a).into()]);
    }
    spec.args = args;
    if let Some(b) = binary {
        spec.binary = b
            .file_name()
            .map_or_else(|| b.display().to_string(), |n| n.to_string_lossy().into());
        spec.path = b.clone();
    }
    ipc::cleanup_dead_nodes();
    match children::spawn(spec, st.mask) {
        Ok(c) => {
            let pid = c.pid;
            st.children.push(c);
            st.event(
                &format!("vision-proc-{id}"),
                pid,
                format!("swap: started at nice {START_NICE}"),
            );
            write_status(st, true);
            Ok(st.children.len() - 1)
        }
        Err(e) => Err(format!("vision-proc-{id} could not be started: {e:#}")),
    }
}

/// A new instance that reports ready: back to nice 0 (and so are its restarts).
fn settle(st: &mut State, i: usize) {
    let c = &mut st.children[i];
    if c.spec.nice == 0 {
        return;
    }
    c.spec.nice = 0;
    let (pid, name) = (c.pid, c.spec.name.clone());
    if let Err(e) = children::renice(pid, 0) {
        st.event(
            &name,
            pid,
            format!("swap: stays at nice {START_NICE}: back to 0 refused ({e})"),
        );
    }
}

/// Instance `i` is going (it died, or is stopped): if it is the active one, another that
/// runs is named active from the next frame: one like the swap's candidate (or like `i`
/// without a swap), not of the generation a swap replaces, where there is the choice.
fn fail_over(ports: &Ports, st: &mut State, i: usize, why: &str) {
    let gone = st.children[i].spec.id;
    let next = st.last_set_seq + 1;
    if st.active.for_frame(next) != gone {
        return;
    }
    let like = st
        .swap
        .as_ref()
        .filter(|s| !s.before_switch())
        .map_or(i, |s| s.candidate);
    let same = |k: usize| {
        let (a, b) = (&st.children[k].spec, &st.children[like].spec);
        a.path == b.path && algo_arg(&a.args) == algo_arg(&b.args)
    };
    let old = |k: usize| {
        st.swap
            .as_ref()
            .is_some_and(|s| !s.before_switch() && (s.old_active.contains(&k) || s.old_standby.contains(&k)))
    };
    let mut standby: Vec<usize> = st
        .children
        .iter()
        .enumerate()
        .filter(|(k, c)| {
            *k != i
                && c.spec.kind == Some(process_kind::VISION)
                && c.phase == Phase::Running
                && !st.swap.as_ref().is_some_and(|s| s.before_switch() && s.candidate == *k)
        })
        .map(|(k, _)| k)
        .collect();
    standby.sort_by_key(|&k| (!same(k), old(k)));
    if let Some(&k) = standby.first() {
        let (id, name, pid) = (
            st.children[k].spec.id,
            st.children[k].spec.name.clone(),
            st.children[k].pid,
        );
        publish_active(ports, st, id, next);
        st.event(
            &name,
            pid,
            format!("active from frame {next} (vision-proc-{gone} {why})"),
        );
    }
}

/// Stops an old instance: another named active first if it is the active one, lowest
/// priority (its exit frees memory), then SIGTERM; no restart.
fn retire(ports: &Ports, st: &mut State, i: usize) {
    fail_over(ports, st, i, "stopped");
    let _ = children::renice(st.children[i].pid, 19);
    st.children[i].terminate();
    st.pending_restarts.retain(|(k, _)| *k != i);
    st.recovering.retain(|r| r.i != i);
}

/// Starts the candidate.
fn start(ports: &Ports, st: &mut State, req: ServoRequest, algorithm: Option<u8>, binary: Option<PathBuf>) {
    let old = current_vision(st);
    let active_id = st.active.for_frame(st.last_set_seq + 1);
    let Some(&template) = old
        .iter()
        .find(|&&i| st.children[i].spec.id == active_id)
        .or(old.first())
    else {
        reply(
            ports,
            st,
            &req,
            reply_state::REFUSED,
            Figures::default(),
            0,
            "no vision instance runs",
        );
        return;
    };
    let (old_active, old_standby): (Vec<usize>, Vec<usize>) =
        old.iter().partition(|&&i| st.children[i].spec.id == active_id);
    let what = format!(
        "{}{}",
        algorithm.map_or("the configured algorithm", vision_algorithm_name),
        binary
            .as_ref()
            .map_or(String::new(), |b| format!(", binary {}", b.display()))
    );
    let id = next_id(st);
    let candidate = match spawn_instance(st, template, id, algorithm, binary.as_ref()) {
        Ok(i) => i,
        Err(msg) => {
            st.event(&format!("vision-proc-{id}"), 0, format!("swap: {msg}"));
            reply(ports, st, &req, reply_state::FAILED, Figures::default(), 0, &msg);
            return;
        }
    };
    let v = &st.vision;
    let frames = if req.frames > 0 { req.frames } else { v.swap_frames };
    let tolerance = if req.tolerance_px > 0.0 {
        f64::from(req.tolerance_px)
    } else {
        v.swap_tolerance_px
    };
    let deadline_ns = now_ns() + (v.swap_timeout_s * 1e9) as u64;
    reply(
        ports,
        st,
        &req,
        reply_state::ACCEPTED,
        Figures::default(),
        0,
        &format!("starting vision-proc-{id} ({what}); {frames} frames to compare within {tolerance} px"),
    );
    st.swap = Some(SwapRun {
        req,
        algorithm,
        binary,
        old_active,
        old_standby,
        candidate,
        new_standby: Vec::new(),
        step: Step::Starting,
        agreement: Agreement::new(frames, tolerance),
        deadline_ns,
    });
}

/// A centre set (every one servo takes), for the comparison.
pub(super) fn offer_set(st: &mut State, set: &CentreSet) {
    let active = st.active.for_frame(set.seq);
    let Some(s) = st.swap.as_mut() else {
        return;
    };
    let candidate = st.children[s.candidate].spec.id;
    if s.step == Step::Comparing && (set.instance == active || set.instance == candidate) {
        s.agreement.offer(set, set.instance == active);
    }
}

/// A swap that failed before its switch: the new instances stopped, the old stay active.
fn give_up(ports: &Ports, st: &mut State, why: &str) {
    let Some(s) = st.swap.take() else {
        return;
    };
    for i in s.new_ones() {
        retire(ports, st, i);
    }
    let f = s.agreement.figures();
    st.event("servo", std::process::id(), format!("swap failed: {why}"));
    write_status(st, true);
    reply(ports, st, &s.req, reply_state::FAILED, f, 0, why);
}

/// The run ends with a swap under way: its client is told (it stops waiting).
pub(super) fn abandon(ports: &Ports, st: &mut State) {
    if let Some(s) = st.swap.take() {
        let f = s.agreement.figures();
        reply(
            ports,
            st,
            &s.req,
            reply_state::FAILED,
            f,
            0,
            "the run ended before the swap did",
        );
    }
}

/// A vision child that died: part of a swap not yet switched (the swap fails, no restart:
/// returns true), or the active instance (another is named active at once).
pub(super) fn on_vision_death(ports: &Ports, st: &mut State, i: usize, what: &str) -> bool {
    let before_switch = st.swap.as_ref().is_some_and(|s| s.before_switch() && s.candidate == i);
    if before_switch {
        let name = st.children[i].spec.name.clone();
        give_up(ports, st, &format!("{name} {what} before the switch"));
        return true;
    }
    fail_over(ports, st, i, "died");
    false
}

fn algo_arg(args: &[String]) -> Option<&str> {
    args.iter()
        .position(|a| a == "--algo")
        .and_then(|k| args.get(k + 1))
        .map(String::as_str)
}

/// The swap's next step, when its time has come (called on every loop).
pub(super) fn step(ports: &Ports, st: &mut State) {
    let Some(s) = st.swap.as_ref() else {
        return;
    };
    let now = now_ns();
    let (req, candidate) = (s.req, s.candidate);
    let cand_id = st.children[candidate].spec.id;
    match s.step {
        Step::Starting | Step::Comparing if now >= s.deadline_ns => {
            let why = match s.step {
                Step::Starting => format!("vision-proc-{cand_id} did not start in time"),
                _ => format!("{} frames compared in time", s.agreement.figures().compared),
            };
            give_up(
                ports,
                st,
                &format!("{why} (vision.swap_timeout_s {} s)", st.vision.swap_timeout_s),
            );
        }
        Step::Starting => {
            if st.children[candidate].ready() {
                settle(st, candidate);
                if let Some(s) = st.swap.as_mut() {
                    s.step = Step::Comparing;
                }
                let msg = format!("vision-proc-{cand_id} running; comparing its centres with the active one's");
                reply(ports, st, &req, reply_state::COMPARING, Figures::default(), 0, &msg);
            }
        }
        Step::Comparing => match s.agreement.verdict() {
            None => {}
            Some(Verdict::Disagree(f, why)) => {
                let msg = format!(
                    "{why}: {} frames compared, {} with other cups measured, p99 {:.3} px, max {:.3} px",
                    f.compared, f.differing, f.p99_px, f.max_px
                );
                give_up(ports, st, &msg);
            }
            Some(Verdict::Agree(f)) => {
                let from_frame = st.last_set_seq + SWITCH_AHEAD;
                publish_active(ports, st, cand_id, from_frame);
                if let Some(s) = st.swap.as_mut() {
                    s.step = Step::Switched { from_frame };
                }
                let msg = format!(
                    "vision-proc-{cand_id} active from frame {from_frame}: {} frames compared, {} with other cups measured, p99 {:.3} px, max {:.3} px",
                    f.compared, f.differing, f.p99_px, f.max_px
                );
                st.event(
                    &format!("vision-proc-{cand_id}"),
                    st.children[candidate].pid,
                    format!("swap: {msg}"),
                );
                reply(ports, st, &req, reply_state::SWITCHED, f, from_frame, &msg);
            }
        },
        Step::Switched { from_frame } => {
            // Control has used a frame from the switch on (or there is no control).
            let has_control = st.children.iter().any(|c| c.spec.kind == Some(process_kind::CONTROL));
            let used = if has_control {
                st.control_frame_seq >= from_frame
            } else {
                st.last_set_seq >= from_frame + SWITCH_AHEAD
            };
            if !used && now < s.deadline_ns + STOP_NS {
                return;
            }
            let (old_active, n, algorithm, binary) =
                (s.old_active.clone(), s.old_standby.len(), s.algorithm, s.binary.clone());
            for i in old_active {
                retire(ports, st, i);
            }
            let mut new_standby = Vec::new();
            let mut failed = Vec::new();
            for _ in 0..n {
                let id = next_id(st);
                match spawn_instance(st, candidate, id, algorithm, binary.as_ref()) {
                    Ok(i) => new_standby.push(i),
                    Err(msg) => failed.push(msg),
                }
            }
            for msg in failed {
                st.event("servo", std::process::id(), format!("swap: {msg}"));
            }
            if let Some(s) = st.swap.as_mut() {
                s.new_standby = new_standby;
                s.step = Step::Standbys { from_frame };
                s.deadline_ns = now + (st.vision.swap_timeout_s * 1e9) as u64;
            }
        }
        Step::Standbys { from_frame } => {
            // The old standbys stand by until the new ones run (or could not start).
            let waiting = s
                .new_standby
                .iter()
                .any(|&i| !st.children[i].ready() && st.children[i].phase == Phase::Starting);
            if waiting && now < s.deadline_ns {
                return;
            }
            let (new, old) = (s.new_standby.clone(), s.old_standby.clone());
            for i in new {
                if st.children[i].ready() {
                    settle(st, i);
                }
            }
            for i in old {
                retire(ports, st, i);
            }
            if let Some(s) = st.swap.as_mut() {
                s.step = Step::Stopping {
                    until_ns: now + STOP_NS,
                    from_frame,
                };
            }
        }
        Step::Stopping { until_ns, from_frame } => {
            let old: Vec<usize> = s.old_active.iter().chain(&s.old_standby).copied().collect();
            for &i in &old {
                st.children[i].poll();
            }
            let all = old.iter().all(|&i| st.children[i].exited());
            if !all && now < until_ns {
                return;
            }
            let mut ends = Vec::new();
            for &i in &old {
                if !st.children[i].exited() {
                    st.children[i].kill();
                }
                let c = &st.children[i];
                ends.push(format!("{} {}", c.spec.name, c.exit_text()));
            }
            let Some(s) = st.swap.take() else {
                return;
            };
            let f = s.agreement.figures();
            let algo = s.algorithm.map_or("the configured algorithm", vision_algorithm_name);
            let standbys: Vec<String> = s
                .new_standby
                .iter()
                .map(|&i| format!("{} ({})", st.children[i].spec.name, st.children[i].state_name()))
                .collect();
            let msg = format!(
                "vision-proc-{cand_id} ({algo}) active from frame {from_frame}{}; stopped: {}",
                if standbys.is_empty() {
                    String::new()
                } else {
                    format!(", standby {}", standbys.join(", "))
                },
                ends.join(", ")
            );
            st.event("servo", std::process::id(), format!("swap done: {msg}"));
            write_status(st, true);
            reply(ports, st, &s.req, reply_state::DONE, f, from_frame, &msg);
        }
    }
}
