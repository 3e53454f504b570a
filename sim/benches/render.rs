//! Rendering cost of one 132 × 45 frame (the simulated camera must keep up with 1 kHz).

use criterion::{criterion_group, criterion_main, Criterion};
use sim::{render_scene, scenario, Preset, Renderer, ROI_HEIGHT, ROI_WIDTH};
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
    g.finish();
}

criterion_group!(benches, render);
criterion_main!(benches);
