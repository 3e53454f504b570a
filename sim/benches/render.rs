//! Rendering cost of one 132 × 45 frame (the simulated camera must keep up with 1 kHz) and
//! of a full 659 × 493 frame (up to 200 Hz), exact (`render/…`) and live (`live/…`).

use criterion::{criterion_group, criterion_main, Criterion};
use sim::{
    render_scene, scenario, vga_scenario, FastNormal, FrameTruth, LiveRenderer, LiveScene, Noise, Preset, Renderer,
    Scene, Substrate, SubstrateConfig, View, ROI_HEIGHT, ROI_WIDTH, VGA_HEIGHT, VGA_WIDTH,
};
use std::hint::black_box;

fn render(c: &mut Criterion) {
    let mut r = Renderer::new();
    let mut g = c.benchmark_group("render");
    for preset in [Preset::Clean, Preset::Defects] {
        let (scene, view) = scenario(preset, 7);
        let mut n = 0;
        g.bench_function(preset.name(), |b| {
            b.iter(|| {
                n += 1;
                black_box(render_scene(&mut r, &scene, &view, ROI_WIDTH, ROI_HEIGHT, n).pixels[0])
            })
        });
        let mut moving = view;
        moving.motion_px = [1.5, 0.0];
        g.bench_function(format!("{}-motion-1.5px", preset.name()), |b| {
            b.iter(|| {
                n += 1;
                black_box(render_scene(&mut r, &scene, &moving, ROI_WIDTH, ROI_HEIGHT, n).pixels[0])
            })
        });
    }
    let (scene, view) = large_substrate_roi();
    let mut n = 0;
    g.bench_function("large-substrate-motion-1.5px", |b| {
        b.iter(|| {
            n += 1;
            black_box(render_scene(&mut r, &scene, &view, ROI_WIDTH, ROI_HEIGHT, n).pixels[0])
        })
    });
    let (scene, view) = vga();
    g.sample_size(20);
    g.bench_function("vga", |b| {
        b.iter(|| {
            n += 1;
            black_box(render_scene(&mut r, &scene, &view, VGA_WIDTH, VGA_HEIGHT, n).pixels[0])
        })
    });
    g.finish();
}

fn live(c: &mut Criterion) {
    let mut r = LiveRenderer::new();
    let mut noise = FastNormal::new(1);
    let mut truth = FrameTruth::default();
    let mut out = vec![0u8; VGA_WIDTH * VGA_HEIGHT];
    let mut g = c.benchmark_group("live");
    let mut frame = |g: &mut criterion::BenchmarkGroup<_>, name: &str, scene: &LiveScene, view: View, w, h| {
        g.bench_function(name, |b| {
            b.iter(|| {
                r.render_into(scene, &view, w, h, &mut noise, &mut out, &mut truth);
                black_box(out[0])
            })
        });
    };
    for preset in [Preset::Clean, Preset::Defects] {
        let (scene, view) = scenario(preset, 7);
        let scene = LiveScene::new(scene);
        frame(&mut g, preset.name(), &scene, view, ROI_WIDTH, ROI_HEIGHT);
        let moving = View {
            motion_px: [1.5, 0.0],
            ..view
        };
        frame(
            &mut g,
            &format!("{}-motion-1.5px", preset.name()),
            &scene,
            moving,
            ROI_WIDTH,
            ROI_HEIGHT,
        );
    }
    // The parts of a frame's cost: without noise, and with σ changing every frame (the
    // edge tables rebuilt).
    let (scene, view) = scenario(Preset::Clean, 7);
    let moving = View {
        motion_px: [1.5, 0.0],
        ..view
    };
    let mut quiet = LiveScene::new(scene.clone());
    *quiet.noise_mut() = Noise { read: 0.0, shot: 0.0 };
    frame(
        &mut g,
        "clean-motion-1.5px-no-noise",
        &quiet,
        moving,
        ROI_WIDTH,
        ROI_HEIGHT,
    );
    let mut refocused = LiveScene::new(scene);
    let sigma = refocused.scene().optics.sigma_px;
    let mut flip = false;
    g.bench_function("clean-motion-1.5px-new-sigma", |b| {
        b.iter(|| {
            flip = !flip;
            refocused.optics_mut().sigma_px = if flip { sigma } else { sigma + 0.01 };
            r.render_into(
                &refocused, &moving, ROI_WIDTH, ROI_HEIGHT, &mut noise, &mut out, &mut truth,
            );
            black_box(out[0])
        })
    });
    let mut frame = |g: &mut criterion::BenchmarkGroup<_>, name: &str, scene: &LiveScene, view: View, w, h| {
        g.bench_function(name, |b| {
            b.iter(|| {
                r.render_into(scene, &view, w, h, &mut noise, &mut out, &mut truth);
                black_box(out[0])
            })
        });
    };
    let (scene, view) = large_substrate_roi();
    frame(
        &mut g,
        "large-substrate-motion-1.5px",
        &LiveScene::new(scene),
        view,
        ROI_WIDTH,
        ROI_HEIGHT,
    );
    let (scene, view) = vga();
    frame(&mut g, "vga", &LiveScene::new(scene), view, VGA_WIDTH, VGA_HEIGHT);
    g.finish();
}

/// A ROI in the middle of a 57-column × 277-row substrate (15 789 cups), moving 1.5 px
/// along the row.
fn large_substrate_roi() -> (Scene, View) {
    let (mut scene, view) = scenario(Preset::Clean, 7);
    let config = SubstrateConfig {
        rows: 277,
        cols: 57,
        ..scene.substrate.config
    };
    scene.substrate = Substrate::random(&config, 11);
    let g = config.geometry;
    let d = [
        view.centre_um[0] - 2.0 * g.pitch_x_um,
        view.centre_um[1] - 2.0 * g.pitch_y_um,
    ];
    let view = View {
        centre_um: [28.0 * g.pitch_x_um + d[0], 138.0 * g.pitch_y_um + d[1]],
        motion_px: [1.5, 0.0],
        ..view
    };
    (scene, view)
}

/// A full frame of the 32 × 64-cup calibration substrate, as `sim::render_vga` renders it.
fn vga() -> (Scene, View) {
    let (mut scene, v) = vga_scenario(1, 3.0);
    scene.optics.sigma_px = v.sigma_px;
    let view = View {
        centre_um: v.view_um,
        at_px: None,
        angle_rad: v.angle_rad,
        motion_px: [0.0; 2],
    };
    (scene, view)
}

criterion_group!(benches, render, live);
criterion_main!(benches);
