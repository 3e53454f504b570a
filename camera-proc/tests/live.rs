//! camera-proc as a process, against the real sim-proc: frames at the configured rate with
//! continuous sequence numbers and ordered stamps, the scene moving with the stage, and a
//! switch to full frames and back on `camera/cmd`.

use servo_runtime::ipc::{self, FrameInlet, Inlet, Outlet};
use servo_runtime::now_ns;
use shm_schema::{service, CameraCommand, FrameMode, ViewTruth};
use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

const CAMERA: &str = env!("CARGO_BIN_EXE_camera-proc");

fn sim_proc() -> PathBuf {
    let p = PathBuf::from(CAMERA).with_file_name("sim-proc");
    assert!(
        p.exists(),
        "{} missing: build the workspace (cargo test --workspace)",
        p.display()
    );
    p
}

/// Kills the children on drop, so a failing test leaves no process behind.
struct Procs(Vec<Child>);

impl Drop for Procs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn terminate(c: &mut Child) -> Option<i32> {
    // SAFETY: sending a signal to our own child.
    unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(3) {
        if let Ok(Some(s)) = c.try_wait() {
            return s.code();
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    None
}

/// `sim-proc run` with `args`.
fn spawn_sim(args: &[&str]) -> Child {
    Command::new(sim_proc())
        .arg("run")
        .args(args)
        .spawn()
        .expect("sim-proc")
}

fn config_file(name: &str, body: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("camera-live-{}-{name}.toml", std::process::id()));
    std::fs::write(&p, body).expect("config");
    p
}

#[test]
fn frames_flow_at_rate_and_switch_to_full_frames_and_back() {
    let instance = format!("t-cam-{}", std::process::id());
    let cfg = config_file("a", "[camera]\nvga_fps = 100.0\n");
    let node = ipc::node(&instance, "test").expect("node");
    let frames = FrameInlet::new(&node, &instance).expect("frames");
    let truths = Inlet::<ViewTruth>::new(&node, &instance, service::FRAME_TRUTH).expect("truth");
    let cmd = Outlet::<CameraCommand>::new(&node, &instance, service::CAMERA_CMD).expect("cmd");
    let args = ["--instance", &instance, "--config", cfg.to_str().expect("utf-8")];
    let mut procs = Procs(vec![spawn_sim(&args)]);
    procs
        .0
        .push(Command::new(CAMERA).args(args).spawn().expect("camera-proc"));

    // Collect ROI frames for about a second after the first one.
    let mut roi: Vec<(u64, u64, u64, usize)> = Vec::new();
    let start = Instant::now();
    let mut first: Option<Instant> = None;
    while first.is_none_or(|f| f.elapsed() < Duration::from_secs(1)) {
        assert!(start.elapsed() < Duration::from_secs(10), "no frames");
        while let Some(f) = frames.recv().expect("recv") {
            let h = *f.user_header();
            assert_eq!((h.width, h.height, h.mode), (132, 45, FrameMode::Roi as u32));
            assert!(h.t_exposure_ns < h.t_published_ns && h.t_published_ns <= now_ns());
            roi.push((h.seq, h.t_exposure_ns, h.t_published_ns, f.payload().len()));
            first.get_or_insert_with(Instant::now);
        }
        std::thread::sleep(Duration::from_micros(300));
    }
    // The rate from the sequence numbers (frames taken), the share received by this
    // subscriber (4 frames of buffer; a shared CI machine holds processes off for several
    // ms at a time): that frames flow is asserted, the loss target itself is measured by
    // `servo bench pipeline`.
    let n = roi.len();
    let taken = roi[n - 1].0 - roi[0].0 + 1;
    assert!((900..=1100).contains(&taken), "{taken} frames taken in a second");
    assert!(2 * n as u64 >= taken, "{n} of {taken} frames received");
    assert!(roi.iter().all(|f| f.3 == 132 * 45));
    // Mid-exposure stamps 1 ms apart on average.
    let span = (roi[n - 1].1 - roi[0].1) as f64 / (roi[n - 1].0 - roi[0].0) as f64;
    assert!((span - 1e6).abs() < 1e3, "period {span} ns");
    // The stage scans: the frame truth's view moves along x at the profile's 10 mm/s.
    let mut views = Vec::new();
    truths
        .drain(|t| views.push((t.t_exposure_ns, t.view_um[0])))
        .expect("truths");
    assert!(views.len() > 100, "{} truths", views.len());
    let moved = views.windows(2).filter(|w| (w[1].1 - w[0].1).abs() > 1e-3).count();
    assert!(moved > views.len() / 2, "the view does not move");

    // Full frames at 100 fps, then the ROI again.
    cmd.send(CameraCommand {
        seq: 1,
        mode: FrameMode::Vga as u32,
        ..Default::default()
    })
    .expect("cmd");
    let t = Instant::now();
    let mut vga = Vec::new();
    while t.elapsed() < Duration::from_secs(3) && vga.len() < 30 {
        while let Some(f) = frames.recv().expect("recv") {
            let h = *f.user_header();
            if h.mode == FrameMode::Vga as u32 {
                assert_eq!((h.width, h.height, f.payload().len()), (659, 493, 659 * 493));
                vga.push((h.seq, h.t_exposure_ns));
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(vga.len() >= 30, "{} full frames in 3 s", vga.len());
    let (a, b) = (vga[0], vga[vga.len() - 1]);
    let period = (b.1 - a.1) as f64 / (b.0 - a.0) as f64;
    assert!((period - 1e7).abs() < 2e5, "full-frame period {period} ns");
    cmd.send(CameraCommand {
        seq: 2,
        mode: FrameMode::Roi as u32,
        ..Default::default()
    })
    .expect("cmd");
    let t = Instant::now();
    let mut back = 0;
    while t.elapsed() < Duration::from_secs(3) && back < 100 {
        while let Some(f) = frames.recv().expect("recv") {
            back += (f.user_header().mode == FrameMode::Roi as u32) as usize;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(back >= 100, "ROI frames after switching back: {back}");

    let codes: Vec<_> = procs.0.iter_mut().rev().map(terminate).collect();
    assert_eq!(codes, vec![Some(0), Some(0)], "camera-proc, sim-proc exit codes");
    drop(frames);
    drop(truths);
    drop(cmd);
    drop(node);
    assert!(
        ipc::services_of(&instance).is_empty(),
        "{:?}",
        ipc::services_of(&instance)
    );
    let _ = std::fs::remove_file(cfg);
}

#[test]
fn two_frame_clocks_take_each_slot_once() {
    // Both clocks on core 0, so that they wake together and one must leave the slot to the
    // other (on a machine without core 0 both run unpinned, with a warning).
    let instance = format!("t-cam2-{}", std::process::id());
    let cfg = config_file("b", "[cores]\ncamera = [0, 0]\n");
    let node = ipc::node(&instance, "test").expect("node");
    let frames = FrameInlet::new(&node, &instance).expect("frames");
    let args = ["--instance", &instance, "--config", cfg.to_str().expect("utf-8")];
    let mut procs = Procs(vec![spawn_sim(&args)]);
    let camera = Command::new(CAMERA)
        .args(args)
        .args(["--frames", "1500"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("camera-proc");
    procs.0.push(camera);

    let mut seqs = Vec::new();
    let start = Instant::now();
    loop {
        assert!(start.elapsed() < Duration::from_secs(20), "camera-proc did not finish");
        while let Some(f) = frames.recv().expect("recv") {
            seqs.push(f.user_header().seq);
        }
        if let Ok(Some(status)) = procs.0[1].try_wait() {
            assert!(status.success(), "camera-proc: {status}");
            while let Some(f) = frames.recv().expect("recv") {
                seqs.push(f.user_header().seq);
            }
            break;
        }
        std::thread::sleep(Duration::from_micros(300));
    }
    // Never the same slot twice, always in order.
    assert!(
        seqs.windows(2).all(|w| w[0] < w[1]),
        "a slot taken twice or out of order"
    );
    // Most of them received (frames flow; loss is the bench's figure).
    assert!(seqs.len() >= 750, "{} of 1500 frames received", seqs.len());
    let mut err = String::new();
    std::io::Read::read_to_string(&mut procs.0[1].stderr.take().expect("stderr"), &mut err).expect("stderr");
    let line = err
        .lines()
        .find(|l| l.contains("frames taken by the frame clocks"))
        .unwrap_or_else(|| panic!("no frame-clock report in: {err}"));
    let taken: u64 = line
        .split(|c: char| !c.is_ascii_digit())
        .filter(|w| !w.is_empty())
        .collect::<Vec<_>>()
        .chunks(2)
        .map(|c| c[0].parse::<u64>().expect("count"))
        .sum();
    assert_eq!(taken, 1500, "{line}");

    assert_eq!(terminate(&mut procs.0[0]), Some(0), "sim-proc exit code");
    drop(frames);
    drop(node);
    let _ = std::fs::remove_file(cfg);
}
