//! Per-frame cost of each calibration and homing step on full 659 × 493 frames (the
//! paper's camera gives 197 fps full frame, 5.1 ms a frame): focus, shading (the paper's
//! background subtraction, the flat field), the DoG segmentation, the Hough transform, the
//! cups with the grid fit (`measure`: homing's per-frame work), and all of it
//! (`calibrate`).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use sim::{render_vga, vga_scenario, Renderer, VgaView};
use std::hint::black_box;
use vision_proc::binary::BitImage;
use vision_proc::calib::focus::sharpness;
use vision_proc::calib::grid_fit::{fit_grid, GridFitConfig};
use vision_proc::calib::hough::{Hough, HoughConfig};
use vision_proc::calib::shading::{subtract_background, FlatField, ShadingScratch};
use vision_proc::calib::{CalibConfig, Calibrator};
use vision_proc::dog::Dog;

const W: usize = sim::VGA_WIDTH;
const H: usize = sim::VGA_HEIGHT;

/// Eight seeded frames (rotations within ±1°) and the truth angle of each.
fn frames() -> Vec<(Vec<u8>, f64)> {
    let mut r = Renderer::new();
    (0..8)
        .map(|s| {
            let (scene, view) = vga_scenario(50_000 + s, 1.0);
            (render_vga(&mut r, &scene, &view, s).pixels, view.angle_rad)
        })
        .collect()
}

fn steps(c: &mut Criterion) {
    let fs = frames();
    let mut g = c.benchmark_group("vga");
    g.throughput(Throughput::Elements(1));
    let mut i = 0;
    let mut next = || {
        i = (i + 1) % fs.len();
        i
    };
    g.bench_function("focus-laplacian", |b| {
        b.iter(|| black_box(sharpness(black_box(&fs[next()].0), W, H)))
    });
    let mut scratch = ShadingScratch::default();
    let (mut bg, mut out) = (Vec::new(), vec![0u8; W * H]);
    g.bench_function("shading-gaussian-9x9", |b| {
        b.iter(|| {
            black_box(subtract_background(
                &fs[next()].0,
                W,
                H,
                &mut scratch,
                &mut bg,
                &mut out,
            ))
        })
    });
    let (scene, view) = vga_scenario(50_100, 1.0);
    let bare = VgaView {
        view_um: [-20_000.0, -20_000.0],
        ..view
    };
    let flat = render_vga(&mut Renderer::new(), &scene, &bare, 1).pixels;
    let ff = FlatField::from_references(&[&flat], W, H, 0.0).expect("flat field");
    g.bench_function("shading-flat-field", |b| {
        b.iter(|| {
            ff.apply(&fs[next()].0, &mut out);
            black_box(out[0])
        })
    });
    let mut dog = Dog::new(1.0, 5.5, W, H);
    let mut bits = BitImage::with_capacity(W, H);
    g.bench_function("dog-threshold", |b| {
        b.iter(|| {
            dog.threshold(&fs[next()].0, W, H, 1.0, 7.0, &mut bits);
            black_box(bits.bits[0])
        })
    });
    let mut hough = Hough::new(HoughConfig::default());
    g.bench_function("hough-sobel-x", |b| {
        b.iter(|| black_box(hough.run(&fs[next()].0, W, H).angle_rad))
    });
    let mut cal = Calibrator::new(CalibConfig::default());
    g.bench_function("cups-and-grid (measure)", |b| {
        b.iter(|| {
            let k = next();
            black_box(cal.measure(&fs[k].0, W, H, fs[k].1).map(|c| c.centres.len()).ok())
        })
    });
    g.bench_function("calibrate", |b| {
        b.iter(|| black_box(cal.calibrate(&fs[next()].0, W, H).map(|c| c.angle_rad).ok()))
    });
    let centres = cal.measure(&fs[0].0, W, H, fs[0].1).expect("frame").centres;
    g.bench_function("grid-fit", |b| {
        b.iter(|| black_box(fit_grid(&centres, 0.0, [329.0, 246.0], &GridFitConfig::default()).map(|g| g.angle_rad)))
    });
    g.finish();
}

criterion_group!(benches, steps);
criterion_main!(benches);
