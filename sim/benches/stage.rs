//! Cost of `Drive::advance` over 1 ms of simulated time at the default 50 µs substep (the
//! stage runs in real time beside a 1 kHz camera on two cores, so a few µs per ms at most).

use criterion::{criterion_group, criterion_main, Criterion};
use sim::stage::{Drive, Motion, Scan, StageConfig, VibrationConfig};
use std::hint::black_box;

const MS: u64 = 1_000_000;
const T0: u64 = 1_000_000_000_000;

fn advance(c: &mut Criterion) {
    let mut g = c.benchmark_group("stage-advance-1ms");
    let quiet = StageConfig::default();
    let shaky = StageConfig {
        vibration: VibrationConfig {
            amplitude_um: [0.2, 0.1],
            noise_um_s2: 2_000.0,
            ..Default::default()
        },
        ..Default::default()
    };
    for (name, cfg) in [("external", quiet), ("external-vibration", shaky)] {
        let mut d = Drive::new(cfg, 7, T0, [0.0; 2]).expect("config");
        let mut t = T0;
        let mut n = 0u64;
        g.bench_function(name, |b| {
            b.iter(|| {
                // ±5 N, reversing every 50 ms: the stage shuttles within its travel.
                let f = if (n / 50).is_multiple_of(2) { 5.0 } else { -5.0 };
                d.command(t, [f, -f]);
                t += MS;
                n += 1;
                d.advance(t);
                black_box(d.truth().position_um[0])
            })
        });
    }
    for (name, cfg) in [("profile-scan", quiet), ("profile-scan-vibration", shaky)] {
        let scan = Scan {
            repeat: true,
            ..Scan::default()
        };
        let mut d = Drive::new(cfg, 7, T0, scan.initial_um()).expect("config");
        d.follow(T0, Motion::Scan(scan)).expect("scan");
        let mut t = T0;
        g.bench_function(name, |b| {
            b.iter(|| {
                t += MS;
                d.advance(t);
                black_box(d.truth().position_um[0])
            })
        });
    }
    g.finish();
}

criterion_group!(benches, advance);
criterion_main!(benches);
