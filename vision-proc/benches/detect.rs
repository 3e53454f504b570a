//! Per-frame cost of each centre method on 132 × 45 frames, the worst inputs, and the
//! hand-written kernels (histogram + Otsu, connected components) beside the `imageproc`
//! crate's versions on the same frames.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use sim::{render_preset, Preset, Renderer};
use std::hint::black_box;
use vision_proc::binary::{threshold, BitImage};
use vision_proc::components::Labeler;
use vision_proc::otsu::{histogram, otsu};
use vision_proc::{Algorithm, Detector, DetectorConfig};

const W: usize = 132;
const H: usize = 45;

fn frames(preset: Preset, n: u64) -> Vec<Vec<u8>> {
    let mut r = Renderer::new();
    (0..n)
        .map(|s| render_preset(&mut r, preset, 40_000 + s, 40_000 + s).pixels)
        .collect()
}

fn methods(c: &mut Criterion) {
    let mut g = c.benchmark_group("detect");
    g.throughput(Throughput::Elements(1));
    for (set, preset) in [
        ("clean", Preset::Clean),
        ("low-contrast", Preset::LowContrast),
        ("dark", Preset::Dark),
    ] {
        let fs = frames(preset, 64);
        for algo in Algorithm::ALL {
            let mut d = Detector::new(DetectorConfig {
                algorithm: algo,
                ..Default::default()
            });
            let mut i = 0;
            g.bench_with_input(BenchmarkId::new(algo.name(), set), &fs, |b, fs| {
                b.iter(|| {
                    i = (i + 1) % fs.len();
                    black_box(d.detect(black_box(&fs[i]), W, H).map(|d| d.cups.len()).ok())
                })
            });
        }
    }
    g.finish();
}

/// Inputs a vision step must survive in bounded time.
fn worst_inputs() -> Vec<(&'static str, Vec<u8>)> {
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut noise = vec![0u8; W * H];
    for p in &mut noise {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        *p = state as u8;
    }
    let checker: Vec<u8> = (0..W * H)
        .map(|i| if (i % W + i / W).is_multiple_of(2) { 0 } else { 255 })
        .collect();
    let checker3: Vec<u8> = (0..W * H)
        .map(|i| {
            if ((i % W) / 3 + (i / W) / 3).is_multiple_of(2) {
                0
            } else {
                255
            }
        })
        .collect();
    let stripes: Vec<u8> = (0..W * H).map(|i| if (i / W) % 4 < 2 { 30 } else { 220 }).collect();
    vec![
        ("blank", vec![0u8; W * H]),
        ("saturated", vec![255u8; W * H]),
        ("noise", noise),
        ("checkerboard-1px", checker),
        ("checkerboard-3px", checker3),
        ("stripes", stripes),
    ]
}

fn worst_case(c: &mut Criterion) {
    let mut g = c.benchmark_group("worst");
    for (name, px) in worst_inputs() {
        for algo in [Algorithm::EdgeFit, Algorithm::Cog] {
            let mut d = Detector::new(DetectorConfig {
                algorithm: algo,
                ..Default::default()
            });
            g.bench_function(BenchmarkId::new(algo.name(), name), |b| {
                b.iter(|| black_box(d.detect(black_box(&px), W, H).map(|d| d.cups.len()).ok()))
            });
        }
    }
    g.finish();
}

fn kernels(c: &mut Criterion) {
    let fs = frames(Preset::Clean, 64);
    let imgs: Vec<image::GrayImage> = fs
        .iter()
        .map(|f| image::GrayImage::from_raw(W as u32, H as u32, f.clone()).expect("frame"))
        .collect();
    let mut g = c.benchmark_group("kernels");
    let mut i = 0;
    g.bench_function("otsu/ours", |b| {
        let mut h = [0u32; 256];
        b.iter(|| {
            i = (i + 1) % fs.len();
            histogram(black_box(&fs[i]), &mut h);
            black_box(otsu(&h).map(|s| s.threshold))
        })
    });
    g.bench_function("otsu/imageproc", |b| {
        b.iter(|| {
            i = (i + 1) % imgs.len();
            black_box(imageproc::contrast::otsu_level(black_box(&imgs[i])))
        })
    });
    let t = otsu(&{
        let mut h = [0u32; 256];
        histogram(&fs[0], &mut h);
        h
    })
    .map_or(128, |s| s.threshold);
    g.bench_function("components/ours", |b| {
        let mut bits = BitImage::with_capacity(W, H);
        let mut l = Labeler::new(8192, 256);
        b.iter(|| {
            i = (i + 1) % fs.len();
            threshold(black_box(&fs[i]), W, H, t, true, &mut bits);
            l.label(&bits);
            black_box(l.blobs.len())
        })
    });
    g.bench_function("components/imageproc", |b| {
        b.iter(|| {
            i = (i + 1) % imgs.len();
            let bin = imageproc::contrast::threshold(&imgs[i], t, imageproc::contrast::ThresholdType::Binary);
            let labels = imageproc::region_labelling::connected_components(
                &bin,
                imageproc::region_labelling::Connectivity::Eight,
                image::Luma([0u8]),
            );
            // Bounding boxes and areas, which ours yields in the same pass.
            let mut boxes = [[u32::MAX, u32::MAX, 0, 0, 0]; 64];
            for (x, y, p) in labels.enumerate_pixels() {
                let l = p[0] as usize;
                if l > 0 && l < 64 {
                    let b = &mut boxes[l];
                    b[0] = b[0].min(x);
                    b[1] = b[1].min(y);
                    b[2] = b[2].max(x);
                    b[3] = b[3].max(y);
                    b[4] += 1;
                }
            }
            black_box(boxes[1])
        })
    });
    g.finish();
}

criterion_group!(benches, methods, worst_case, kernels);
criterion_main!(benches);
