//! camera-proc's `aravis` source: a GigE Vision camera's frames onto `camera/frames`.
//!
//! Each buffer aravis completes is published from aravis's stream thread (the callback of
//! [`Grabber`]): its pixels, its window, and its exposure placed on the host's monotonic
//! clock from the camera's timestamp (`camera.gige.clock`, `camera.gige.stamp`). Frame
//! numbers run on from the clock as the `sim` source's do (a restarted camera-proc's follow
//! its predecessor's), advanced by the block ids that never came. The main thread follows
//! `camera/cmd` (window and rate: acquisition is stopped, the camera set, and started
//! again), keeps the heartbeat, and reopens the camera when it stops answering.
//!
//! From `gige-sim` (the simulated camera) each frame's truth comes on `sim/gige-truth`
//! under its block id; it is republished on `sim/frame-truth` with the frame's number.

use super::{stop, take_commands, window_of, Cli};
use anyhow::{Context, Result};
use camera_proc::gige::{Grabber, Mode};
use camera_proc::grab::{monotonic_minus_realtime_ns, GrabStats, MinOffset};
use camera_proc::source::Window;
use hdrhistogram::Histogram;
use servo_runtime::config::{CameraMode, Config, GigeClock, GigeStamp};
use servo_runtime::health::Reporter;
use servo_runtime::ipc::{self, FrameOutlet, Inlet, Outlet, SvcThreads};
use servo_runtime::{now_ns, rt};
use shm_schema::{process_kind, process_state, service, CameraCommand, FrameHeader, FrameMode, ViewTruth};
use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

/// Frames in each of the two windows the camera clock's offset is the fastest of.
const CLOCK_WINDOW: u32 = 1000;

/// Truths waiting for their frames (a frame's truth is sent before its packets).
const PENDING_TRUTHS: usize = 256;

/// What the stream thread and the main thread share.
struct Shared {
    frames: FrameOutlet<SvcThreads>,
    truth_out: Outlet<ViewTruth, SvcThreads>,
    truth_in: Inlet<ViewTruth, SvcThreads>,
    pending: VecDeque<ViewTruth>,
    health: Reporter<SvcThreads>,
    stats: GrabStats,
    /// Frame numbers: `seq_base + index`, the index advanced by each id and each id that
    /// never came.
    seq_base: u64,
    index: u64,
    last_seq: u64,
    clock: GigeClock,
    stamp: GigeStamp,
    latency_ns: i64,
    exposure_ns: u64,
    mono_minus_real: i64,
    min_offset: MinOffset,
    published: u64,
    frame_limit: u64,
    last_frame_ns: u64,
    /// The stream thread's first error has been printed.
    said_error: bool,
    /// |placed exposure − the simulation's| of frames with a truth, ns.
    stamp_error: Histogram<u64>,
}

fn lock(shared: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    // A panic in the buffer handler (caught there) poisons it; the counts are still whole.
    shared.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    fn on_buffer(&mut self, buf: &aravis::Buffer) -> Result<()> {
        let now = now_ns();
        if self.frame_limit > 0 && self.published >= self.frame_limit {
            return Ok(());
        }
        let id = buf.frame_id();
        let status = buf.status();
        if status != aravis::BufferStatus::Success {
            // Not published, but its number is used: the frames' numbers keep the gap.
            let missing = self.stats.on_incomplete(Some(id));
            self.index += 1 + missing;
            self.health.health.lost = self.stats.id_gaps + self.stats.incomplete;
            self.health.error(now, &format!("frame {id} came {status:?}"));
            return Ok(());
        }
        let missing = self.stats.on_frame(id, now);
        self.index += 1 + missing;
        let seq = self.seq_base + self.index;
        let (x, y, w, h) = buf.image_region();
        let (ptr, size) = buf.data();
        let bytes = w.max(0) as usize * h.max(0) as usize;
        if ptr.is_null() || bytes == 0 || bytes > size {
            anyhow::bail!("frame {id}: a {w}×{h} image in {size} bytes");
        }
        // SAFETY: aravis's buffer holds `size` ≥ `bytes` bytes, not written while it is
        // out of the stream (we are in its callback).
        let pixels = unsafe { std::slice::from_raw_parts(ptr, bytes) };
        let stamp = buf.timestamp() as i64;
        let at = match self.clock {
            GigeClock::HostRealtime => stamp + self.mono_minus_real,
            // Arrival: aravis's host time of the frame's leader (CLOCK_REALTIME, µs), not
            // the end of its transfer, which grows with the window.
            GigeClock::Camera => {
                let arrival = buf.system_timestamp() as i64 + self.mono_minus_real;
                stamp + self.min_offset.offset(arrival - stamp) - self.latency_ns
            }
        };
        let half = (self.exposure_ns / 2) as i64;
        let t_mid = match self.stamp {
            GigeStamp::ExposureEnd => at - half,
            GigeStamp::ExposureStart => at + half,
        }
        .max(0) as u64;
        let full = Window::full();
        let mode = if w as u32 == full.width && h as u32 == full.height {
            FrameMode::Vga
        } else {
            FrameMode::Roi
        };
        let t_copy = now_ns();
        let mut sample = self.frames.loan(bytes)?;
        sample.payload_mut().copy_from_slice(pixels);
        self.health.processing.record(now_ns() - t_copy);
        // The truth first, as the `sim` source sends it: its reader is not on the frame's
        // path.
        let pending = &mut self.pending;
        self.truth_in.drain(|t| {
            if pending.len() == PENDING_TRUTHS {
                pending.pop_front();
            }
            pending.push_back(t);
        })?;
        // Block ids are 16 bits: the newest truth of this id is this frame's.
        if let Some(i) = self.pending.iter().rposition(|t| t.seq == id) {
            let truth = self.pending.remove(i).expect("found");
            let _ = self.stamp_error.record(t_mid.abs_diff(truth.t_exposure_ns).max(1));
            self.truth_out.send(ViewTruth { seq, ..truth })?;
        }
        let t_published_ns = now_ns();
        *sample.user_header_mut() = FrameHeader {
            seq,
            t_exposure_ns: t_mid,
            t_published_ns,
            width: w as u32,
            height: h as u32,
            offset_x: x,
            offset_y: y,
            mode: mode as u32,
            exposure_ns: self.exposure_ns as u32,
        };
        self.frames.send(sample).context("publishing a frame")?;
        self.health.latency.record_between(t_mid, t_published_ns);
        self.published += 1;
        self.last_seq = seq;
        self.last_frame_ns = now;
        let h = &mut self.health.health;
        h.loops += 1;
        h.items = self.published;
        h.lost = self.stats.id_gaps + self.stats.incomplete;
        h.mode = mode as u8;
        self.health.set_state(now, process_state::RUNNING);
        Ok(())
    }
}

fn mode_of(config: &Config, window: Window, period_ns: u64) -> Mode {
    Mode {
        window,
        fps: 1e9 / period_ns as f64,
        exposure_us: config.camera.exposure_us,
    }
}

/// Opens the camera for `mode` and starts it; on failure, says so and tries again every
/// half second until it answers (or the process is told to stop: `None`), or, with
/// `give_up_ns`, fails after that long.
fn open(
    config: &Config,
    node: &iceoryx2::node::Node<SvcThreads>,
    shared: &Arc<Mutex<Shared>>,
    mode: &Mode,
    give_up_ns: Option<u64>,
) -> Result<Option<Grabber>> {
    let mut said = false;
    let t0 = now_ns();
    loop {
        let cb_shared = shared.clone();
        let opened = Grabber::open(&config.camera.gige, mode, move |buf| {
            let mut s = lock(&cb_shared);
            if let Err(e) = s.on_buffer(buf) {
                let now = now_ns();
                let msg = format!("{e:#}");
                if !s.said_error {
                    eprintln!("camera-proc: aravis: {msg}");
                    s.said_error = true;
                }
                s.health.error(now, &msg);
            }
        })
        .and_then(|mut g| g.start().map(|()| g));
        match opened {
            Ok(g) => {
                eprintln!(
                    "camera-proc: aravis: {} ({}×{} sensor)",
                    g.description, g.sensor.0, g.sensor.1
                );
                let mut s = lock(shared);
                s.last_frame_ns = now_ns();
                s.health.set_state(now_ns(), process_state::RUNNING);
                return Ok(Some(g));
            }
            Err(e) => {
                let mut s = lock(shared);
                let now = now_ns();
                if give_up_ns.is_some_and(|g| now - t0 > g) {
                    return Err(e);
                }
                if !said {
                    eprintln!("camera-proc: aravis: {e:#} (trying again every 0.5 s)");
                    s.health.error(now, &format!("{e:#}"));
                    said = true;
                }
                s.health.set_state(now, process_state::WAITING);
                s.health.tick(now);
            }
        }
        if node.wait(Duration::from_millis(500)).is_err() {
            return Ok(None);
        }
    }
}

/// `simulated`: the camera is gige-sim's, at `camera.gige.sim_address` (unless `--device`).
pub fn run_aravis(cli: &Cli, config: &Config, simulated: bool) -> Result<()> {
    let mut c = config.clone();
    if simulated {
        c.camera.gige.device = c.camera.gige.sim_address.clone();
    }
    if let Some(d) = &cli.device {
        c.camera.gige.device = d.clone();
    }
    run_with(cli, &c)
}

fn run_with(cli: &Cli, config: &Config) -> Result<()> {
    let gige = &config.camera.gige;
    let rt = rt::apply_configured(config, config.cores.camera.first().copied(), "camera-proc");
    let instance = &cli.instance;
    let node = ipc::node_of::<SvcThreads>(instance, "camera-proc")?;
    let cmd_in: Inlet<CameraCommand, SvcThreads> = Inlet::new(&node, instance, service::CAMERA_CMD)?;
    let mut health = Reporter::new(&node, instance, process_kind::CAMERA, 0, rt.core_i32())?;
    health.set_state(now_ns(), process_state::STARTING);
    let roi_period = config.frame_period_ns(CameraMode::Roi).max(1);
    let shared = Arc::new(Mutex::new(Shared {
        frames: FrameOutlet::new(&node, instance)?,
        truth_out: Outlet::new(&node, instance, service::FRAME_TRUTH)?,
        truth_in: Inlet::new(&node, instance, service::GIGE_TRUTH)?,
        pending: VecDeque::with_capacity(PENDING_TRUTHS),
        health,
        stats: GrabStats::new(),
        seq_base: now_ns() / roi_period,
        index: 0,
        last_seq: 0,
        clock: gige.clock,
        stamp: gige.stamp,
        latency_ns: (gige.latency_us * 1e3).round() as i64,
        exposure_ns: (config.camera.exposure_us * 1e3).round() as u64,
        mono_minus_real: monotonic_minus_realtime_ns(),
        min_offset: MinOffset::new(CLOCK_WINDOW),
        published: 0,
        frame_limit: cli.frames,
        last_frame_ns: now_ns(),
        said_error: false,
        stamp_error: Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid bounds"),
    }));
    let mut mode = mode_of(
        config,
        window_of(config, config.camera.mode),
        config.frame_period_ns(config.camera.mode),
    );
    // The first time the camera must answer within 10 s; once it has, it is waited for.
    let mut grabber = open(config, &node, &shared, &mode, Some(10_000_000_000))?;
    let timeout_ns = u64::from(gige.frame_timeout_ms.max(50)) * 1_000_000;
    let mut offset_read_ns = now_ns();
    while let Some(g) = grabber.as_mut() {
        if node.wait(Duration::from_millis(5)).is_err() {
            break;
        }
        let now = now_ns();
        let switched;
        let (done, silent) = {
            let mut s = lock(&shared);
            s.health.tick(now);
            if now - offset_read_ns > 1_000_000_000 {
                s.mono_minus_real = monotonic_minus_realtime_ns();
                offset_read_ns = now;
            }
            cmd_in.drain_events();
            switched = take_commands(config, &cmd_in, &mut s.health, now)?;
            (
                s.frame_limit > 0 && s.published >= s.frame_limit,
                now.saturating_sub(s.last_frame_ns) > timeout_ns,
            )
        };
        if done {
            break;
        }
        if let Some((window, period_ns)) = switched {
            let asked = mode_of(config, window, period_ns);
            let r = g.set_mode(&asked);
            // A mode the camera refused leaves it as it was, acquiring.
            let restored = match &r {
                Ok(()) => {
                    mode = asked;
                    Ok(())
                }
                Err(_) => g
                    .set_mode(&mode)
                    .and_then(|()| if g.is_acquiring() { Ok(()) } else { g.start() }),
            };
            let mut s = lock(&shared);
            // The camera's clock is read again from this window's frames.
            s.min_offset = MinOffset::new(CLOCK_WINDOW);
            s.last_frame_ns = now_ns();
            match (r, restored) {
                (Ok(()), _) => {
                    s.health.health.mode = window.mode as u8;
                    s.health.publish(now_ns());
                }
                (Err(e), Ok(())) => s.health.error(now_ns(), &format!("{e:#} (the camera stays as it was)")),
                (Err(e), Err(e2)) => s.health.error(now_ns(), &format!("{e:#}; and setting it back: {e2:#}")),
            }
            continue;
        }
        if g.control_lost.load(std::sync::atomic::Ordering::Acquire) || silent {
            let why = if silent {
                "no frame within camera.gige.frame_timeout_ms"
            } else {
                "the camera stopped answering"
            };
            eprintln!("camera-proc: aravis: {why}: reopening the camera");
            {
                let mut s = lock(&shared);
                s.health.error(now, &format!("{why}: reopening the camera"));
                s.health.set_state(now, process_state::WAITING);
            }
            drop(grabber.take()); // joins the stream thread
            {
                let mut s = lock(&shared);
                s.stats.on_reopen();
                s.min_offset = MinOffset::new(CLOCK_WINDOW);
                // Numbers go on past the last, and past the time the camera was away.
                let base = (s.last_seq + 1).max(now_ns() / roi_period);
                s.seq_base = base;
                s.index = 0;
            }
            grabber = open(config, &node, &shared, &mode, None)?;
        }
    }
    let aravis_stats = grabber.as_ref().map(|g| (g.statistics(), g.frame_rate()));
    drop(grabber); // stops acquisition and joins the stream thread
    let mut s = lock(&shared);
    let j = s.stats.json();
    let (p50, p99) = if s.stamp_error.is_empty() {
        ("-".to_string(), "-".to_string())
    } else {
        (
            format!("{:.1} µs", s.stamp_error.value_at_quantile(0.5) as f64 / 1e3),
            format!("{:.1} µs", s.stamp_error.value_at_quantile(0.99) as f64 / 1e3),
        )
    };
    eprintln!(
        "camera-proc: aravis: {} frames received ({:.1} fps), {} incomplete, {} ids missing, {} restarts; \
         interval p50 {:.0} p99 {:.0} max {:.0} µs, {} pauses of 50 ms or more; exposure placed against the simulation's: p50 {p50}, p99 {p99}{}",
        j.received,
        j.fps,
        j.incomplete,
        j.id_gaps,
        s.stats.restarts,
        j.interval_us.p50,
        j.interval_us.p99,
        j.interval_us.max,
        s.stats.pauses_over(50_000_000),
        aravis_stats.map_or(String::new(), |((done, failures, underruns), fps)| format!(
            "; aravis: {done} completed, {failures} failures, {underruns} underruns, camera at {:.1} fps",
            fps.unwrap_or(0.0)
        )),
    );
    if let Some(path) = &cli.stats_json {
        std::fs::write(path, serde_json::to_string_pretty(&j)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    stop(&mut s.health)
}
