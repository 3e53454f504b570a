//! camera-proc's `aravis` source against GigE Vision cameras on loopback: aravis's stock
//! fake camera (`arv-fake-gv-camera-0.8`, from aravis-tools) and ours (`gige-sim`, the
//! simulated substrate). Frames arrive, their ids are continuous, no buffer is incomplete,
//! window and mode switches take effect, and (ours) the pixels are those rendered.
//!
//! One camera per address: the tests take a lock on 127.0.0.1 in turn (also against the
//! supervisor's gige test). Nothing here depends on the stock camera's timing, which
//! pauses for ~100 ms now and then.
#![cfg(feature = "gige")]

use servo_runtime::ipc::{self, FrameInlet, Inlet, Outlet};
use shm_schema::{service, CameraCommand, FrameMode, ViewTruth};
use std::collections::HashMap;
use std::net::UdpSocket;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const CAMERA: &str = env!("CARGO_BIN_EXE_camera-proc");
const GIGE_SIM: &str = env!("CARGO_BIN_EXE_gige-sim");
const STOCK: &str = "arv-fake-gv-camera-0.8";
const ADDRESS: &str = "127.0.0.1";

/// The address's lock (an open file with `flock` on it), held for a test's life.
fn lock_address() -> std::fs::File {
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(std::env::temp_dir().join(format!("servo-gige-{ADDRESS}.lock")))
        .expect("lock file");
    // SAFETY: a valid descriptor; blocks until the other holder lets go.
    assert_eq!(unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) }, 0);
    f
}

/// Kills the children on drop, so a failing test leaves no process behind.
struct Procs(Vec<Child>);

impl Drop for Procs {
    fn drop(&mut self) {
        for c in self.0.iter_mut().rev() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn terminate(c: &mut Child) -> Option<i32> {
    // SAFETY: a signal to our own child.
    unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(5) {
        if let Ok(Some(s)) = c.try_wait() {
            return s.code();
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    None
}

/// Waits until a camera answers on GVCP at the address (its port is taken).
fn wait_for_camera(procs: &mut Procs) {
    let t = Instant::now();
    while UdpSocket::bind((ADDRESS, 3956)).is_ok() {
        assert!(t.elapsed() < Duration::from_secs(10), "no camera bound {ADDRESS}:3956");
        if let Some(Ok(Some(s))) = procs.0.last_mut().map(|c| c.try_wait()) {
            panic!("the camera exited: {s}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// No service of the instance is left once its processes and the test's ports are gone.
fn assert_left_nothing(instance: &str) {
    let left = ipc::services_of(instance);
    assert!(left.is_empty(), "{left:?}");
}

fn sibling(name: &str) -> PathBuf {
    let p = PathBuf::from(CAMERA).with_file_name(name);
    assert!(
        p.exists(),
        "{} missing: build the workspace (cargo test --workspace)",
        p.display()
    );
    p
}

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("camera-gige-{}-{name}", std::process::id()))
}

fn read_stats(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("stats file")).expect("stats JSON")
}

/// Frames (header, FNV-1a of the pixels) until `enough` says so, or `secs`.
fn collect(
    frames: &FrameInlet,
    secs: u64,
    mut enough: impl FnMut(&[(shm_schema::FrameHeader, u64)]) -> bool,
) -> Vec<(shm_schema::FrameHeader, u64)> {
    let mut got = Vec::new();
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(secs) && !enough(&got) {
        while let Some(f) = frames.recv().expect("recv") {
            got.push((*f.user_header(), camera_proc::gige_sim::fnv1a(f.payload())));
        }
        std::thread::sleep(Duration::from_micros(300));
    }
    got
}

fn command(cmd: &Outlet<CameraCommand>, seq: u64, mode: FrameMode, window: Option<[u32; 4]>) {
    let [offset_x, offset_y, width, height] = window.unwrap_or_default();
    cmd.send(CameraCommand {
        seq,
        mode: mode as u32,
        width,
        height,
        offset_x: offset_x as i32,
        offset_y: offset_y as i32,
        ..Default::default()
    })
    .expect("camera/cmd");
}

#[test]
fn the_stock_fake_camera_streams_and_switches_windows() {
    let _lock = lock_address();
    let instance = format!("t-gige-stock-{}", std::process::id());
    let mut procs = Procs(vec![Command::new(STOCK)
        .args(["-i", ADDRESS])
        .stdout(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{STOCK} (Debian's aravis-tools): {e}"))]);
    wait_for_camera(&mut procs);
    let node = ipc::node(&instance, "test").expect("node");
    let frames = FrameInlet::new(&node, &instance).expect("frames");
    let cmd = Outlet::<CameraCommand>::new(&node, &instance, service::CAMERA_CMD).expect("cmd");
    let stats = temp("stock.json");
    let stats_s = stats.to_str().expect("utf-8");
    // The stock camera scales its ramp by 1 + log10(exposure / 10 ms): black below 1 ms,
    // so 4 ms at 200 fps (its frame rate is capped at 1000 fps anyway).
    let cfg = temp("stock.toml");
    std::fs::write(
        &cfg,
        "[camera]\nroi_fps = 200.0\nvga_fps = 100.0\nexposure_us = 4000.0\n",
    )
    .expect("config");
    procs.0.push(
        Command::new(CAMERA)
            .args(["--instance", &instance, "--source", "aravis", "--device", ADDRESS])
            .args(["--config", cfg.to_str().expect("utf-8"), "--stats-json", stats_s])
            .spawn()
            .expect("camera-proc"),
    );

    // The configured ROI, 132 × 45 at (263, 224).
    let roi = collect(&frames, 20, |g| g.len() >= 200);
    assert!(roi.len() >= 200, "{} ROI frames in 20 s", roi.len());
    for (h, _) in &roi {
        assert_eq!(
            (h.width, h.height, h.offset_x, h.offset_y, h.mode),
            (132, 45, 263, 224, FrameMode::Roi as u32)
        );
        assert!(h.t_exposure_ns < h.t_published_ns);
    }
    assert!(
        roi.windows(2).all(|w| w[1].0.seq > w[0].0.seq),
        "frame numbers increase"
    );
    // The stock camera draws a ramp that moves with the frame id: frames differ.
    assert!(
        roi.windows(2).all(|w| w[0].1 != w[1].1),
        "the ramp moves from frame to frame"
    );

    // Full frames, then a window of our own.
    command(&cmd, 1, FrameMode::Vga, None);
    let vga = collect(&frames, 20, |g| {
        g.iter().filter(|f| f.0.mode == FrameMode::Vga as u32).count() >= 10
    });
    let vga: Vec<_> = vga.iter().filter(|f| f.0.mode == FrameMode::Vga as u32).collect();
    assert!(vga.len() >= 10, "{} full frames", vga.len());
    assert!(vga
        .iter()
        .all(|f| (f.0.width, f.0.height, f.0.offset_x, f.0.offset_y) == (659, 493, 0, 0)));
    command(&cmd, 2, FrameMode::Roi, Some([40, 60, 100, 32]));
    let own = collect(&frames, 20, |g| g.iter().filter(|f| f.0.width == 100).count() >= 50);
    let own: Vec<_> = own.iter().filter(|f| f.0.width == 100).collect();
    assert!(own.len() >= 50, "{} frames of the commanded window", own.len());
    assert!(own
        .iter()
        .all(|f| (f.0.height, f.0.offset_x, f.0.offset_y) == (32, 40, 60)));

    assert_eq!(terminate(&mut procs.0[1]), Some(0), "camera-proc's exit");
    let s = read_stats(&stats);
    let received = s["received"].as_u64().expect("received");
    assert!(received >= 260, "{s}");
    assert_eq!(s["incomplete"], 0, "{s}");
    assert_eq!(s["id_gaps"], 0, "{s}");
    assert!(s["fps"].as_f64().expect("fps") > 0.0);
    assert!(s["interval_us"]["p50"].as_f64().expect("p50") > 0.0);
    drop((frames, cmd, node));
    assert_left_nothing(&instance);
    let _ = std::fs::remove_file(stats);
    let _ = std::fs::remove_file(cfg);
}

/// sim-proc (the world), gige-sim (its camera) and camera-proc through aravis, opening the
/// camera by its address.
fn start_world(instance: &str, hash_log: &Path, camera_args: &[&str]) -> Procs {
    start_world_with(instance, hash_log, ADDRESS, camera_args)
}

/// The same, opening the camera by `device` (an address, an id or a serial number).
fn start_world_with(instance: &str, hash_log: &Path, device: &str, camera_args: &[&str]) -> Procs {
    let args = ["--instance", instance];
    let mut procs = Procs(vec![Command::new(sibling("sim-proc"))
        .arg("run")
        .args(args)
        .spawn()
        .expect("sim-proc")]);
    procs.0.push(
        Command::new(GIGE_SIM)
            .args(args)
            .args(["--address", ADDRESS, "--hash-log", hash_log.to_str().expect("utf-8")])
            .spawn()
            .expect("gige-sim"),
    );
    wait_for_camera(&mut procs);
    procs.0.push(
        Command::new(CAMERA)
            .args(args)
            .args(["--source", "aravis", "--device", device])
            .args(camera_args)
            .spawn()
            .expect("camera-proc"),
    );
    procs
}

/// The hash log: block ids and hashes in the order sent.
fn hash_log(path: &Path) -> Vec<(u16, u64)> {
    std::fs::read_to_string(path)
        .expect("hash log")
        .lines()
        .map(|l| {
            let (id, h) = l.split_once(' ').expect("id hash");
            (id.parse().expect("id"), u64::from_str_radix(h, 16).expect("hash"))
        })
        .collect()
}

#[test]
fn our_simulated_camera_delivers_the_rendered_pixels() {
    let _lock = lock_address();
    let instance = format!("t-gige-sim-{}", std::process::id());
    let log = temp("hashes.txt");
    let stats = temp("sim.json");
    let node = ipc::node(&instance, "test").expect("node");
    let frames = FrameInlet::new(&node, &instance).expect("frames");
    let truths = Inlet::<ViewTruth>::new(&node, &instance, service::FRAME_TRUTH).expect("truth");
    let cmd = Outlet::<CameraCommand>::new(&node, &instance, service::CAMERA_CMD).expect("cmd");
    let mut procs = start_world(&instance, &log, &["--stats-json", stats.to_str().expect("utf-8")]);

    // ROI frames across the 16-bit wrap of the block ids (gige-sim starts at 65000).
    let roi = collect(&frames, 30, |g| {
        g.len() >= 300 && g.last().is_some_and(|f| f.0.seq - g[0].0.seq > 700)
    });
    assert!(roi.len() >= 300, "{} ROI frames", roi.len());
    assert!(roi
        .iter()
        .all(|f| (f.0.width, f.0.height, f.0.mode) == (132, 45, FrameMode::Roi as u32)));
    command(&cmd, 1, FrameMode::Vga, None);
    let after = collect(&frames, 20, |g| {
        g.iter().filter(|f| f.0.mode == FrameMode::Vga as u32).count() >= 20
    });
    let vga: Vec<_> = after.iter().filter(|f| f.0.mode == FrameMode::Vga as u32).collect();
    assert!(vga.len() >= 20, "{} full frames", vga.len());
    assert!(vga.iter().all(|f| (f.0.width, f.0.height) == (659, 493)));
    command(&cmd, 2, FrameMode::Roi, None);
    let back = collect(&frames, 20, |g| {
        g.iter().filter(|f| f.0.mode == FrameMode::Roi as u32).count() >= 50
    });
    assert!(back.iter().filter(|f| f.0.mode == FrameMode::Roi as u32).count() >= 50);

    // The truths while their publisher lives (the newest 256).
    let mut truth_of: HashMap<u64, ViewTruth> = HashMap::new();
    truths
        .drain(|t| {
            truth_of.insert(t.seq, t);
        })
        .expect("truths");
    assert_eq!(terminate(&mut procs.0[2]), Some(0), "camera-proc's exit");
    assert_eq!(terminate(&mut procs.0[1]), Some(0), "gige-sim's exit");
    assert_eq!(terminate(&mut procs.0[0]), Some(0), "sim-proc's exit");

    // Every frame received is the frame rendered: frame numbers advance with the block
    // ids, so a frame's place in the log is the first received frame's plus the
    // difference of their numbers.
    let sent = hash_log(&log);
    let all: Vec<_> = roi.iter().chain(&after).chain(&back).collect();
    let first = sent
        .iter()
        .position(|&(_, h)| h == all[0].1)
        .expect("the first frame received was sent");
    let mut checked = 0;
    for (h, hash) in &all {
        let at = first + (h.seq - all[0].0.seq) as usize;
        assert!(at < sent.len(), "frame {} beyond the log", h.seq);
        assert_eq!(
            sent[at].1, *hash,
            "frame {} (block id {}): pixels differ",
            h.seq, sent[at].0
        );
        checked += 1;
    }
    assert!(sent.iter().any(|&(id, _)| id == 65535) && sent.iter().any(|&(id, _)| id == 1));
    assert!(checked > 370, "{checked} frames checked");
    // Each frame's truth came back under the frame's number.
    let last_back: Vec<_> = back.iter().rev().take(20).collect();
    let matched = last_back.iter().filter(|f| truth_of.contains_key(&f.0.seq)).count();
    assert!(
        matched >= 10,
        "{matched} of the last 20 frames have their truth under their number"
    );
    // The truth is the frame's: its mode, and its exposure where camera-proc placed it
    // (the camera's timestamps are the host's clock: to the µs).
    for (h, _) in last_back.iter().filter(|f| truth_of.contains_key(&f.0.seq)) {
        let t = &truth_of[&h.seq];
        assert_eq!(u32::from(t.mode), h.mode);
        assert!(
            t.t_exposure_ns.abs_diff(h.t_exposure_ns) < 2_000,
            "{} vs {}",
            t.t_exposure_ns,
            h.t_exposure_ns
        );
    }

    let s = read_stats(&stats);
    assert_eq!(s["incomplete"], 0, "{s}");
    assert_eq!(s["id_gaps"], 0, "{s}");
    assert!(s["received"].as_u64().expect("received") as usize >= all.len(), "{s}");
    drop((frames, truths, cmd, node));
    assert_left_nothing(&instance);
    let _ = std::fs::remove_file(log);
    let _ = std::fs::remove_file(stats);
}

#[test]
fn a_camera_check_grabs_n_frames_and_writes_the_stats() {
    let _lock = lock_address();
    let instance = format!("t-gige-check-{}", std::process::id());
    let log = temp("check-hashes.txt");
    let stats = temp("check.json");
    // By its serial number (aravis alone finds it by id or address).
    let mut procs = start_world_with(
        &instance,
        &log,
        "SERVO-SIM-0",
        &["--frames", "800", "--stats-json", stats.to_str().expect("utf-8")],
    );
    let t = Instant::now();
    let status = loop {
        if let Ok(Some(s)) = procs.0[2].try_wait() {
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "camera-proc --frames 800 did not end"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "camera-proc: {status}");
    let s = read_stats(&stats);
    let keys: Vec<&str> = s.as_object().expect("object").keys().map(|k| k.as_str()).collect();
    assert_eq!(keys, ["fps", "id_gaps", "incomplete", "interval_us", "received"]);
    assert_eq!(s["received"], 800, "{s}");
    assert_eq!(s["incomplete"], 0, "{s}");
    // Across the wrap 65535 → 1.
    assert_eq!(s["id_gaps"], 0, "{s}");
    let (p50, p99, max) = (
        s["interval_us"]["p50"].as_f64().expect("p50"),
        s["interval_us"]["p99"].as_f64().expect("p99"),
        s["interval_us"]["max"].as_f64().expect("max"),
    );
    assert!(p50 > 0.0 && p50 <= p99 && p99 <= max, "{s}");
    assert_eq!(terminate(&mut procs.0[1]), Some(0), "gige-sim's exit");
    assert_eq!(terminate(&mut procs.0[0]), Some(0), "sim-proc's exit");
    assert_left_nothing(&instance);
    let _ = std::fs::remove_file(log);
    let _ = std::fs::remove_file(stats);
}

#[test]
fn the_camera_is_reopened_when_it_comes_back() {
    let _lock = lock_address();
    let instance = format!("t-gige-back-{}", std::process::id());
    let log = temp("back-hashes.txt");
    let node = ipc::node(&instance, "test").expect("node");
    let frames = FrameInlet::new(&node, &instance).expect("frames");
    // A short timeout: the camera is reopened 0.3 s after its last frame.
    let cfg = temp("back.toml");
    std::fs::write(&cfg, "[camera.gige]\nframe_timeout_ms = 300\n").expect("config");
    let mut procs = start_world(&instance, &log, &["--config", cfg.to_str().expect("utf-8")]);
    let before = collect(&frames, 20, |g| g.len() >= 100);
    assert!(before.len() >= 100, "{} frames", before.len());

    // The camera goes (its host ends), and comes back at the same address.
    assert_eq!(terminate(&mut procs.0[1]), Some(0), "gige-sim's exit");
    // What it sent before it went reaches us within a few ms.
    std::thread::sleep(Duration::from_millis(100));
    let mut gone = Vec::new();
    while let Some(f) = frames.recv().expect("recv") {
        gone.push(f.user_header().seq);
    }
    std::thread::sleep(Duration::from_millis(700));
    let mut late = 0;
    while let Some(f) = frames.recv().expect("recv") {
        gone.push(f.user_header().seq);
        late += 1;
    }
    assert_eq!(late, 0, "frames from a camera that is gone");
    procs.0[1] = Command::new(GIGE_SIM)
        .args(["--instance", &instance, "--address", ADDRESS])
        .spawn()
        .expect("gige-sim again");
    let after = collect(&frames, 30, |g| g.len() >= 100);
    assert!(after.len() >= 100, "{} frames after the camera came back", after.len());
    let last_before = before.iter().map(|f| f.0.seq).chain(gone).max().expect("frames");
    assert!(
        after.iter().all(|f| f.0.seq > last_before),
        "frame numbers go on past the last"
    );
    assert!(
        after.iter().all(|f| (f.0.width, f.0.height) == (132, 45)),
        "the window set again"
    );

    assert_eq!(terminate(&mut procs.0[2]), Some(0), "camera-proc's exit");
    assert_eq!(terminate(&mut procs.0[1]), Some(0), "gige-sim's exit");
    assert_eq!(terminate(&mut procs.0[0]), Some(0), "sim-proc's exit");
    drop((frames, node));
    assert_left_nothing(&instance);
    let _ = std::fs::remove_file(log);
    let _ = std::fs::remove_file(cfg);
}
