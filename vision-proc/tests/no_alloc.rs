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

#[test]
fn detect_never_allocates() {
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
