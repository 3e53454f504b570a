//! `Detector::detect` does not allocate: every buffer is sized in `Detector::new`.

use sim::{render_preset, Preset, Renderer};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use vision_proc::{Algorithm, Detector, DetectorConfig, Polarity};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The count is global: one test at a time counts.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn detect_never_allocates() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut r = Renderer::new();
    // Clean, dark (auto polarity retries the other one), defects, low contrast, and junk.
    let mut frames: Vec<Vec<u8>> = [Preset::Clean, Preset::Dark, Preset::Defects, Preset::LowContrast]
        .into_iter()
        .flat_map(|p| (0..6).map(move |s| (p, s)))
        .map(|(p, s)| render_preset(&mut r, p, 500 + s, 500 + s).pixels)
        .collect();
    frames.push(vec![0; 132 * 45]);
    frames.push(
        (0..132 * 45)
            .map(|i| if (i % 132 + i / 132) % 2 == 0 { 0 } else { 255 })
            .collect(),
    );
    for algorithm in Algorithm::ALL {
        let mut d = Detector::new(DetectorConfig {
            algorithm,
            polarity: Polarity::Auto,
            ..Default::default()
        });
        ALLOCATIONS.store(0, Ordering::Relaxed);
        COUNTING.store(true, Ordering::Relaxed);
        let mut measured = 0;
        for f in &frames {
            measured += d.detect(f, 132, 45).map(|d| d.measured().count()).unwrap_or(0);
        }
        COUNTING.store(false, Ordering::Relaxed);
        let n = ALLOCATIONS.load(Ordering::Relaxed);
        assert!(
            measured > 100,
            "{}: the frames have cups ({measured})",
            algorithm.name()
        );
        assert_eq!(n, 0, "{}: {n} allocations in {} frames", algorithm.name(), frames.len());
    }
}

#[test]
fn homing_measurement_never_allocates_once_warm() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    use vision_proc::calib::{CalibConfig, Calibration, Calibrator};
    let mut r = Renderer::new();
    let frames: Vec<(Vec<u8>, f64)> = (0..4)
        .map(|s| {
            let (scene, view) = sim::vga_scenario(600 + s, 1.0);
            (sim::render_vga(&mut r, &scene, &view, s).pixels, view.angle_rad)
        })
        .collect();
    let (w, h) = (sim::VGA_WIDTH, sim::VGA_HEIGHT);
    let mut cal = Calibrator::new(CalibConfig::default());
    let mut out = Calibration::default();
    // A first round sizes the result's and the calibrator's lists.
    for (f, a) in &frames {
        cal.measure_into(f, w, h, *a, &mut out).expect("frame");
    }
    ALLOCATIONS.store(0, Ordering::Relaxed);
    COUNTING.store(true, Ordering::Relaxed);
    let mut measured = 0;
    for (f, a) in &frames {
        cal.measure_into(f, w, h, *a, &mut out).expect("frame");
        measured += out.centres.len();
    }
    COUNTING.store(false, Ordering::Relaxed);
    let n = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(measured > 400, "the frames have cups ({measured})");
    assert_eq!(n, 0, "{n} allocations in {} full frames", frames.len());
}

#[test]
fn live_worker_never_allocates_once_warm() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    use shm_schema::{centre_flags, CentreSet, FrameHeader, FrameMode};
    use vision_proc::live::{Worker, WorkerConfig};
    use vision_proc::message::algorithm_code;
    let mut r = Renderer::new();
    let roi = |seq: u64, width: u32, height: u32| FrameHeader {
        seq,
        width,
        height,
        mode: FrameMode::Roi as u32,
        ..Default::default()
    };
    let (vw, vh) = (sim::VGA_WIDTH as u32, sim::VGA_HEIGHT as u32);
    let vga = FrameHeader {
        mode: FrameMode::Vga as u32,
        ..roi(0, vw, vh)
    };
    // ROI frames of every kind, full frames, blank and saturated ones, and bad input.
    let mut frames: Vec<(FrameHeader, Vec<u8>)> = [Preset::Clean, Preset::Dark, Preset::Defects, Preset::Scan]
        .into_iter()
        .flat_map(|p| (0..3).map(move |s| (p, s)))
        .map(|(p, s)| (roi(s, 132, 45), render_preset(&mut r, p, 800 + s, 800 + s).pixels))
        .collect();
    for s in 0..2 {
        let (scene, view) = sim::vga_scenario(610 + s, 1.0);
        frames.push((vga, sim::render_vga(&mut r, &scene, &view, s).pixels));
    }
    frames.push((roi(1, 132, 45), vec![0; 132 * 45]));
    frames.push((roi(2, 132, 45), vec![255; 132 * 45]));
    frames.push((vga, vec![0; (vw * vh) as usize]));
    frames.push((roi(3, 132, 45), vec![0; 100]));
    frames.push((
        FrameHeader {
            mode: 9,
            ..roi(4, 132, 45)
        },
        vec![0; 132 * 45],
    ));
    let mut worker = Worker::new(WorkerConfig::default());
    let mut set = CentreSet::default();
    // A first round sizes the full frames' lists.
    for (h, f) in &frames {
        let _ = worker.process(h, f, &mut set);
    }
    ALLOCATIONS.store(0, Ordering::Relaxed);
    COUNTING.store(true, Ordering::Relaxed);
    let (mut roi_cups, mut vga_cups, mut bad) = (0, 0, 0);
    for algorithm in Algorithm::ALL {
        worker.set_algorithm(algorithm_code(algorithm)).expect("a known code");
        for (h, f) in &frames {
            let ok = worker.process(h, f, &mut set).is_ok();
            bad += usize::from(!ok && set.flags == centre_flags::BAD_FRAME);
            match h.mode {
                0 => roi_cups += set.count as usize,
                _ => vga_cups += set.count as usize,
            }
        }
    }
    COUNTING.store(false, Ordering::Relaxed);
    let n = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(
        roi_cups > 300 && vga_cups >= 4 * 2 * 16,
        "the frames have cups ({roi_cups}, {vga_cups})"
    );
    assert_eq!(bad, 4 * 2, "the bad frames are flagged");
    assert_eq!(n, 0, "{n} allocations in {} frames", 4 * frames.len());
}
