//! The live vision step: `vision_proc::live::Worker` on rendered frames (the same centres
//! as the offline detector, the upper-left cup of full frames against the simulator's
//! truth, bad input flagged, the algorithm switch), and the real `vision-proc run` process
//! fed through shared memory by this test, which plays the camera.

use servo_runtime::ipc::{FrameOutlet, Inlet, Outlet};
use servo_runtime::now_ns;
use shm_schema::{
    centre_flags, process_state, service, CentreSet, FrameHeader, FrameMode, Health, VisionCommand, NO_CELL,
};
use sim::{render_preset, render_vga, vga_scenario, Preset, Renderer};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use vision_proc::live::{FrameError, Worker, WorkerConfig};
use vision_proc::message::{algorithm_code, fill_centre_set};
use vision_proc::{Algorithm, Detector, DetectorConfig};

const BIN: &str = env!("CARGO_BIN_EXE_vision-proc");
const W: u32 = 132;
const H: u32 = 45;

fn roi_header(seq: u64, width: u32, height: u32) -> FrameHeader {
    FrameHeader {
        seq,
        t_exposure_ns: 1_000_000 + seq * 1_000_000,
        t_published_ns: 1_300_000 + seq * 1_000_000,
        width,
        height,
        offset_x: 263,
        offset_y: 224,
        mode: FrameMode::Roi as u32,
        exposure_ns: 200_000,
    }
}

fn vga_header(seq: u64) -> FrameHeader {
    FrameHeader {
        width: sim::VGA_WIDTH as u32,
        height: sim::VGA_HEIGHT as u32,
        offset_x: 0,
        offset_y: 0,
        mode: FrameMode::Vga as u32,
        ..roi_header(seq, 0, 0)
    }
}

/// The offline answer: the detector as `vision-proc detect` builds it, then the message.
fn offline(algorithm: Algorithm, pixels: &[u8]) -> CentreSet {
    let mut d = Detector::new(DetectorConfig {
        algorithm,
        ..Default::default()
    });
    let mut set = CentreSet::default();
    fill_centre_set(
        d.detect(pixels, W as usize, H as usize).expect("frame"),
        algorithm,
        &mut set,
    );
    set
}

/// The same cups (within `tol_px`), angle, polarity, algorithm and flags (but the
/// process's LATE_INPUT).
fn assert_same_cups(tag: &str, got: &CentreSet, want: &CentreSet, tol_px: f32) {
    assert_eq!(got.count, want.count, "{tag}: count");
    assert_eq!(got.algorithm, want.algorithm, "{tag}: algorithm");
    assert_eq!(got.polarity, want.polarity, "{tag}: polarity");
    assert_eq!(got.flags & !centre_flags::LATE_INPUT, want.flags, "{tag}: flags");
    assert!((got.angle_rad - want.angle_rad).abs() <= 1e-6, "{tag}: angle");
    for (k, (a, b)) in got.cups().iter().zip(want.cups()).enumerate() {
        assert!(
            (a.x_px - b.x_px).abs() <= tol_px && (a.y_px - b.y_px).abs() <= tol_px,
            "{tag}: cup {k} at ({}, {}), offline ({}, {})",
            a.x_px,
            a.y_px,
            b.x_px,
            b.y_px
        );
        assert_eq!(
            (a.state, a.col, a.row, a.reason),
            (b.state, b.col, b.row, b.reason),
            "{tag}: cup {k}"
        );
    }
}

fn roi_frames(n: u64) -> Vec<Vec<u8>> {
    let mut r = Renderer::new();
    [
        Preset::Clean,
        Preset::Dark,
        Preset::Defects,
        Preset::LowContrast,
        Preset::Scan,
    ]
    .into_iter()
    .flat_map(|p| (0..n).map(move |s| (p, s)))
    .map(|(p, s)| render_preset(&mut r, p, 700 + s, 700 + s).pixels)
    .collect()
}

#[test]
fn roi_sets_equal_the_offline_detectors() {
    let frames = roi_frames(4);
    for algorithm in Algorithm::ALL {
        let mut worker = Worker::new(WorkerConfig::with_algorithm(algorithm));
        let mut set = CentreSet::default();
        let mut measured = 0;
        for (k, f) in frames.iter().enumerate() {
            let header = roi_header(k as u64 + 10, W, H);
            worker.process(&header, f, &mut set).expect("a good frame");
            let tag = format!("{} frame {k}", algorithm.name());
            assert_same_cups(&tag, &set, &offline(algorithm, f), 0.0);
            assert_eq!(
                (set.seq, set.t_exposure_ns, set.t_frame_published_ns),
                (header.seq, header.t_exposure_ns, header.t_published_ns),
                "{tag}"
            );
            assert_eq!((set.offset_x, set.offset_y, set.mode), (263, 224, 0), "{tag}");
            assert!(set.upper_left_px[0].is_nan(), "{tag}: no upper-left cup in an ROI");
            // Left to the process.
            assert_eq!((set.t_frame_received_ns, set.t_published_ns, set.instance), (0, 0, 0));
            measured += set.cups().iter().filter(|c| c.state == 0).count();
        }
        assert!(measured > 100, "{}: {measured} cups measured", algorithm.name());
    }
}

#[test]
fn vga_upper_left_and_cells_match_the_truth() {
    let mut renderer = Renderer::new();
    let mut worker = Worker::new(WorkerConfig::default());
    let mut set = CentreSet::default();
    for seed in 3000..3006u64 {
        let (scene, view) = vga_scenario(seed, 1.0);
        let f = render_vga(&mut renderer, &scene, &view, seed);
        worker
            .process(&vga_header(seed), &f.pixels, &mut set)
            .expect("a full frame");
        let tag = format!("seed {seed} ({:.2}°)", view.angle_rad.to_degrees());
        let corner = f
            .truth
            .cups
            .iter()
            .find(|c| c.row == 0 && c.col == 0)
            .expect("the scenario shows cup (0, 0)");
        let ul = set.upper_left_px;
        let d = (ul[0] as f64 - corner.x).hypot(ul[1] as f64 - corner.y);
        assert!(
            d < 0.1,
            "{tag}: upper-left {ul:?}, truth ({:.3}, {:.3})",
            corner.x,
            corner.y
        );
        assert_eq!(set.mode, FrameMode::Vga as u8, "{tag}");
        assert_eq!(set.algorithm, algorithm_code(Algorithm::EdgeFit), "{tag}");
        assert!(set.flags & centre_flags::ANGLE_MEASURED != 0, "{tag}");
        assert!(
            (set.angle_rad as f64 - view.angle_rad).abs() < 0.01f64.to_radians(),
            "{tag}: angle {}",
            set.angle_rad
        );
        assert_eq!(set.count, 16, "{tag}: a full frame has more than 16 cups");
        // The upper-left cup is measured here, so it comes first, in cell (0, 0).
        let first = set.cups()[0];
        assert_eq!((first.col, first.row), (0, 0), "{tag}");
        // Every cup in the cell of the true cup with those indices, nearest first.
        let mut last = 0.0;
        for c in set.cups() {
            assert_ne!(c.col, NO_CELL, "{tag}: a cup without a cell");
            let t = f
                .truth
                .cups
                .iter()
                .find(|t| t.row == c.row as i32 && t.col == c.col as i32)
                .unwrap_or_else(|| panic!("{tag}: no true cup ({}, {})", c.row, c.col));
            let e = (c.x_px as f64 - t.x).hypot(c.y_px as f64 - t.y);
            assert!(e < 0.2, "{tag}: cup ({}, {}) off its truth by {e:.3} px", c.row, c.col);
            let r = (c.x_px - ul[0]).hypot(c.y_px - ul[1]);
            assert!(r >= last, "{tag}: nearest first");
            last = r;
        }
    }
}

#[test]
fn bad_frames_are_flagged_not_panicking() {
    let mut worker = Worker::new(WorkerConfig::default());
    let mut set = CentreSet::default();
    let good = &roi_frames(1)[0];
    let cases: [(FrameHeader, Vec<u8>); 5] = [
        (roi_header(1, W, H), vec![128; 100]),
        (roi_header(2, 0, H), Vec::new()),
        (roi_header(3, 700, 500), vec![0; 700 * 500]),
        (
            FrameHeader {
                mode: 7,
                ..roi_header(4, W, H)
            },
            good.clone(),
        ),
        (roi_header(5, u32::MAX, u32::MAX), vec![0; 10]),
    ];
    for (header, pixels) in &cases {
        let e = worker.process(header, pixels, &mut set).expect_err("refused");
        let tag = format!("frame {}: {e}", header.seq);
        assert_eq!(set.flags, centre_flags::BAD_FRAME, "{tag}");
        assert_eq!(set.count, 0, "{tag}");
        assert_eq!(set.seq, header.seq, "{tag}: the set still names its frame");
        assert!(e.to_string().contains(&format!("frame {}", header.seq)), "{tag}");
        match (header.seq, e) {
            (1, FrameError::Length { expected, got, .. }) => {
                assert_eq!((expected, got), (132 * 45, 100));
                assert!(e.to_string().contains("100"), "{tag}");
            }
            (2, FrameError::Empty { .. }) | (3 | 5, FrameError::TooLarge { .. }) => {}
            (4, FrameError::UnknownMode { mode: 7, .. }) => {}
            _ => panic!("{tag}: unexpected error {e:?}"),
        }
    }
    // And the next good frame is measured as ever.
    worker.process(&roi_header(6, W, H), good, &mut set).expect("good");
    assert_eq!(set.flags & centre_flags::BAD_FRAME, 0);
    assert!(set.count >= 9);
}

#[test]
fn blank_saturated_and_junk_frames_give_no_cups() {
    let mut worker = Worker::new(WorkerConfig::default());
    let mut set = CentreSet::default();
    let (vw, vh) = (sim::VGA_WIDTH, sim::VGA_HEIGHT);
    let mut rng = sim::Rng::new(5);
    let noise: Vec<u8> = (0..vw * vh).map(|_| rng.next_u64() as u8).collect();
    for level in [0u8, 255] {
        worker
            .process(&roi_header(1, W, H), &vec![level; (W * H) as usize], &mut set)
            .expect("a blank frame is a frame");
        assert_eq!(set.count, 0, "ROI at level {level}");
        worker
            .process(&vga_header(2), &vec![level; vw * vh], &mut set)
            .expect("a blank frame is a frame");
        assert_eq!(set.count, 0, "VGA at level {level}");
        assert!(set.upper_left_px[0].is_nan());
    }
    // Noise and a full-sized ROI: answered, whatever they hold.
    worker.process(&vga_header(3), &noise, &mut set).expect("noise");
    worker
        .process(&roi_header(4, vw as u32, vh as u32), &noise, &mut set)
        .expect("a sensor-sized ROI");
}

#[test]
fn algorithm_switch_applies_to_the_next_frame() {
    let frames = roi_frames(1);
    let mut worker = Worker::new(WorkerConfig::with_algorithm(Algorithm::EdgeFit));
    let mut set = CentreSet::default();
    worker
        .process(&roi_header(1, W, H), &frames[0], &mut set)
        .expect("frame");
    assert_same_cups("edgefit", &set, &offline(Algorithm::EdgeFit, &frames[0]), 0.0);
    for a in [Algorithm::Ruler, Algorithm::BBox, Algorithm::Cog, Algorithm::EdgeFit] {
        assert_eq!(worker.set_algorithm(algorithm_code(a)), Ok(a));
        for (k, f) in frames.iter().enumerate() {
            worker
                .process(&roi_header(2 + k as u64, W, H), f, &mut set)
                .expect("frame");
            assert_same_cups(&format!("{} frame {k}", a.name()), &set, &offline(a, f), 0.0);
        }
    }
    assert_eq!(worker.set_algorithm(9).map_err(|e| e.code), Err(9));
    assert_eq!(
        worker.algorithm(),
        Algorithm::EdgeFit,
        "an unknown code changes nothing"
    );
}

// ---------------------------------------------------------------------------------------
// The real process.

/// Kills the child (if still running) when the test ends, also when it fails.
struct ChildGuard(std::process::Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A file removed when dropped.
struct TempFile(PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn unique(tag: &str) -> String {
    static N: AtomicUsize = AtomicUsize::new(0);
    format!(
        "t-live-{}-{}-{tag}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// The test's side of the services: it is the camera and the supervisor.
struct Peer {
    child: ChildGuard,
    pid: u32,
    frames: FrameOutlet,
    centres: Inlet<CentreSet>,
    health: Inlet<Health>,
    cmd: Outlet<VisionCommand>,
    /// The child's last heartbeat and every state it reported.
    last_health: Option<Health>,
    states: Vec<u8>,
    _config: TempFile,
    _node: iceoryx2::node::Node<servo_runtime::ipc::Svc>,
}

/// Polls `f` every 200 µs until it gives a value; fails after `timeout` (a watchdog, not
/// a timing requirement).
fn wait_for<T>(what: &str, timeout: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let end = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(Instant::now() < end, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(Duration::from_micros(200));
    }
}

impl Peer {
    /// Opens the services, starts `vision-proc run` with `config` and waits for its first
    /// heartbeat (its ports exist from then on).
    fn start(tag: &str, config: &str, extra: &[&str]) -> Self {
        Self::start_after(tag, config, extra, None)
    }

    /// [`Self::start`], with `command` sent on `vision/cmd` before the process exists (it
    /// reaches it only as the service's history).
    fn start_after(tag: &str, config: &str, extra: &[&str], command: Option<VisionCommand>) -> Self {
        let instance = unique(tag);
        let path = std::env::temp_dir().join(format!("{instance}.toml"));
        std::fs::write(&path, config).expect("write config");
        let node = servo_runtime::ipc::node(&instance, "test-camera").expect("node");
        let frames = FrameOutlet::new(&node, &instance).expect("frames");
        let centres = Inlet::new(&node, &instance, service::CENTRES).expect("centres");
        let health = Inlet::new(&node, &instance, service::HEALTH).expect("health");
        let cmd = Outlet::new(&node, &instance, service::VISION_CMD).expect("cmd");
        if let Some(c) = command {
            cmd.send(c).expect("command before the start");
        }
        let child = Command::new(BIN)
            .args(["run", "--instance", &instance, "--config"])
            .arg(&path)
            .args(extra)
            .stdin(Stdio::null())
            .spawn()
            .expect("start vision-proc run");
        let pid = child.id();
        let mut peer = Self {
            child: ChildGuard(child),
            pid,
            frames,
            centres,
            health,
            cmd,
            last_health: None,
            states: Vec::new(),
            _config: TempFile(path),
            _node: node,
        };
        wait_for("the first heartbeat", Duration::from_secs(20), || {
            assert!(
                peer.child.0.try_wait().expect("child").is_none(),
                "vision-proc exited at start"
            );
            peer.poll_health();
            peer.last_health
        });
        peer
    }

    fn poll_health(&mut self) {
        while let Some(h) = self.health.recv().expect("health") {
            if h.pid == self.pid {
                if self.states.last() != Some(&h.state) {
                    self.states.push(h.state);
                }
                self.last_health = Some(h);
            }
        }
    }

    /// Publishes a frame the way camera-proc does: loaned shared memory, written in place.
    fn send(&self, header: FrameHeader, pixels: &[u8]) -> FrameHeader {
        let mut loan = self.frames.loan(pixels.len()).expect("loan");
        loan.payload_mut().copy_from_slice(pixels);
        let header = FrameHeader {
            t_exposure_ns: now_ns() - 150_000,
            t_published_ns: now_ns(),
            ..header
        };
        *loan.user_header_mut() = header;
        self.frames.send(loan).expect("send frame");
        header
    }

    /// The set answering frame `seq` (earlier ones are a failure: every frame is answered
    /// in order).
    fn answer(&mut self, seq: u64) -> CentreSet {
        let centres = &self.centres;
        let set = wait_for(&format!("the set of frame {seq}"), Duration::from_secs(10), || {
            centres.recv().expect("centres")
        });
        self.poll_health();
        assert_eq!(set.seq, seq, "sets come in frame order, none skipped");
        set
    }

    /// Sends SIGTERM; the exit status within 2 s.
    fn terminate(&mut self) -> std::process::ExitStatus {
        // SAFETY: kill has no memory-safety preconditions; the pid is our live child's.
        assert_eq!(unsafe { libc::kill(self.pid as i32, libc::SIGTERM) }, 0);
        let child = &mut self.child.0;
        wait_for("the exit after SIGTERM", Duration::from_secs(2), || {
            child.try_wait().expect("wait")
        })
    }
}

const PERIOD_MS: u64 = 5;

#[test]
fn the_process_answers_every_frame_like_the_offline_detector() {
    // 200 Hz: the ROI period of the config, so LATE_INPUT is only set after the pause; a
    // deadline of 20 periods (100 ms) that the pause below overruns six times over.
    let config = "[camera]\nroi_fps = 200.0\n[vision]\nalgorithm = \"ruler\"\ndeadline_periods = 20.0\n";
    let mut peer = Peer::start("event", config, &["--algo", "edgefit"]);
    let frames = roi_frames(6);

    // No frame yet: waiting, and no deadline counted for a camera that has not started.
    std::thread::sleep(Duration::from_millis(250));
    peer.poll_health();
    let h = peer.last_health.expect("health");
    assert_eq!((h.state, h.deadline_misses), (process_state::WAITING, 0), "{h:?}");
    assert_eq!(
        h.mode,
        algorithm_code(Algorithm::EdgeFit),
        "--algo overrides the config"
    );

    let mut algorithm = Algorithm::EdgeFit;
    let mut seq = 0;
    let mut sent_at = Vec::new();
    let t0 = Instant::now();
    // Lock-step at about 200 Hz: each frame once the last is answered and its slot has
    // come, so that none is skipped however the machine is loaded.
    for (k, f) in frames.iter().enumerate() {
        if k == 12 {
            peer.cmd
                .send(VisionCommand {
                    seq: 41,
                    instance: u32::MAX,
                    algorithm: algorithm_code(Algorithm::Ruler),
                    pad: [0; 3],
                })
                .expect("command");
            algorithm = Algorithm::Ruler;
        }
        if k == 20 {
            // A bad frame: the header says 132 × 45, the payload has 100 bytes.
            seq += 1;
            let sent = peer.send(roi_header(seq, W, H), &[7; 100]);
            sent_at.push(Instant::now());
            let set = peer.answer(seq);
            assert_eq!(
                (set.flags & centre_flags::BAD_FRAME, set.count),
                (centre_flags::BAD_FRAME, 0)
            );
            assert_eq!(set.t_frame_published_ns, sent.t_published_ns);
        }
        if k == 24 {
            // Silence: the deadline is missed; counted once however often it fires.
            std::thread::sleep(Duration::from_millis(600));
            wait_for("the WAITING heartbeat", Duration::from_secs(5), || {
                peer.poll_health();
                peer.last_health
                    .filter(|h| h.state == process_state::WAITING && h.deadline_misses >= 1)
            });
        }
        let due = t0 + Duration::from_millis(PERIOD_MS * (k as u64 + 1));
        std::thread::sleep(due.saturating_duration_since(Instant::now()));
        seq += 1;
        let sent = peer.send(roi_header(seq, W, H), f);
        sent_at.push(Instant::now());
        let set = peer.answer(seq);
        let tag = format!("frame {seq} ({})", algorithm.name());
        assert_same_cups(&tag, &set, &offline(algorithm, f), 1e-4);
        assert_eq!(set.t_exposure_ns, sent.t_exposure_ns, "{tag}");
        assert_eq!(set.t_frame_published_ns, sent.t_published_ns, "{tag}");
        assert!(
            set.t_frame_published_ns <= set.t_frame_received_ns && set.t_frame_received_ns <= set.t_published_ns,
            "{tag}: stamps out of order: {set:?}"
        );
        assert!(set.processing_ns > 0 && set.processing_ns as u64 <= set.t_published_ns - set.t_frame_received_ns);
        assert_eq!(
            (set.offset_x, set.offset_y, set.mode, set.instance),
            (263, 224, 0, 0),
            "{tag}"
        );
        if k == 24 {
            assert!(
                set.flags & centre_flags::LATE_INPUT != 0,
                "{tag}: after 600 ms of silence"
            );
        }
    }
    // A full frame (homing) and back to the ROI: the deadline follows the mode.
    let mut r = Renderer::new();
    let (scene, view) = vga_scenario(3002, 1.0);
    let vga = render_vga(&mut r, &scene, &view, 3002);
    seq += 1;
    peer.send(vga_header(seq), &vga.pixels);
    sent_at.push(Instant::now());
    let set = peer.answer(seq);
    assert_eq!((set.mode, set.count), (FrameMode::Vga as u8, 16), "{set:?}");
    let corner = vga
        .truth
        .cups
        .iter()
        .find(|c| c.row == 0 && c.col == 0)
        .expect("corner");
    let ul = set.upper_left_px;
    assert!((ul[0] as f64 - corner.x).hypot(ul[1] as f64 - corner.y) < 0.1, "{ul:?}");
    seq += 1;
    peer.send(roi_header(seq, W, H), &frames[0]);
    sent_at.push(Instant::now());
    let set = peer.answer(seq);
    assert_same_cups("ROI after VGA", &set, &offline(algorithm, &frames[0]), 1e-4);

    // The silences: the pause, any stall of this test, and the one after the last frame,
    // which may already have missed the deadline when the heartbeat below goes out.
    let silences = 1 + sent_at
        .windows(2)
        .filter(|w| w[1] - w[0] > Duration::from_millis(50))
        .count();
    let h = wait_for("a heartbeat after the last frame", Duration::from_secs(5), || {
        peer.poll_health();
        peer.last_health.filter(|h| h.items == seq)
    });
    assert_eq!(h.lost, 0, "lock-step: nothing skipped");
    assert!(
        h.errors >= 1 && h.error().contains("100"),
        "the bad frame is in health: {h:?}"
    );
    assert_eq!(h.last_command_seq, 41);
    assert_eq!(h.mode, algorithm_code(Algorithm::Ruler));
    assert!(
        (1..=silences as u64).contains(&h.deadline_misses),
        "one miss per silence: {} misses, {silences} silences",
        h.deadline_misses
    );
    assert_eq!(h.processing.count, seq - 1, "every good frame timed");
    assert_eq!(h.latency.count, seq);
    let status = peer.terminate();
    assert_eq!(status.code(), Some(0), "{status:?}");
    peer.poll_health();
    assert_eq!(peer.states.last(), Some(&process_state::STOPPING), "{:?}", peer.states);
    assert!(peer.states.contains(&process_state::WAITING) && peer.states.contains(&process_state::RUNNING));
}

#[test]
fn spin_mode_answers_and_stops() {
    let config = "[realtime]\nwait = \"spin\"\n[camera]\nroi_fps = 200.0\n";
    let mut peer = Peer::start("spin", config, &[]);
    let frames = roi_frames(1);
    for (k, f) in frames.iter().enumerate() {
        let seq = k as u64 + 1;
        peer.send(roi_header(seq, W, H), f);
        let set = peer.answer(seq);
        assert_same_cups(&format!("frame {seq}"), &set, &offline(Algorithm::EdgeFit, f), 1e-4);
    }
    let status = peer.terminate();
    assert_eq!(status.code(), Some(0), "{status:?}");
    peer.poll_health();
    assert_eq!(peer.states.last(), Some(&process_state::STOPPING), "{:?}", peer.states);
}

#[test]
fn startup_errors_exit_2_with_a_message() {
    let instance = unique("bad");
    let run = |args: &[&str]| {
        let out = Command::new(BIN)
            .args(["run", "--instance", &instance])
            .args(args)
            .output()
            .expect("run");
        (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    let (code, err) = run(&["--algo", "magic"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("magic"), "{err}");
    let path = std::env::temp_dir().join(format!("{instance}.toml"));
    let _cleanup = TempFile(path.clone());
    std::fs::write(&path, "[vision]\nalgoritm = \"bbox\"\n").expect("write");
    let (code, err) = run(&["--config", path.to_str().expect("utf-8 path")]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("algoritm") && err.contains(".toml"), "{err}");
    std::fs::write(&path, "[vision]\ndeadline_periods = 0.0\n").expect("write");
    let (code, err) = run(&["--config", path.to_str().expect("utf-8 path")]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("deadline_periods"), "{err}");
}

#[test]
fn a_started_process_takes_up_the_last_command() {
    // The supervisor asked for cog before this vision-proc existed (as for one restarted):
    // the command's history sample is applied without any event or frame.
    let command = VisionCommand {
        seq: 7,
        instance: u32::MAX,
        algorithm: algorithm_code(Algorithm::Cog),
        ..Default::default()
    };
    let mut peer = Peer::start_after("history", "[vision]\nalgorithm = \"edgefit\"\n", &[], Some(command));
    let h = wait_for("the history command applied", Duration::from_secs(5), || {
        // History is handed over by the publisher (as the supervisor does now and then);
        // the process finds it at its next heartbeat at the latest.
        peer.cmd.update_connections().expect("update connections");
        peer.poll_health();
        peer.last_health.filter(|h| h.last_command_seq == 7)
    });
    assert_eq!(h.mode, algorithm_code(Algorithm::Cog));
    let status = peer.terminate();
    assert_eq!(status.code(), Some(0), "{status:?}");
}
