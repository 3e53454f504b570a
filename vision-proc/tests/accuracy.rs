//! Accuracy of the centre methods on rendered frames, against the simulator's exact ground
//! truth. The limits are looser than the measured figures (edgefit RMS ≈ 0.02 px on clean
//! frames) so that they hold on every seed, yet tight enough that a centre off by a pixel, a
//! missed cup or a wrong angle fails.

use sim::{render_preset, CupTruth, FrameTruth, Preset, RenderedFrame, Renderer};
use std::collections::BTreeSet;
use vision_proc::{Algorithm, CupStatus, Detection, Detector, DetectorConfig, Polarity};

/// Scene seeds of the clean, dark and defect sets (noise seed = scene seed).
const SEEDS: std::ops::RangeInclusive<u64> = 1..=30;

/// A measured centre belongs to the nearest truth cup within this distance.
const MATCH_PX: f64 = 2.0;

fn frame(renderer: &mut Renderer, preset: Preset, seed: u64) -> RenderedFrame {
    render_preset(renderer, preset, seed, seed)
}

fn detector(algorithm: Algorithm) -> Detector {
    Detector::new(DetectorConfig {
        algorithm,
        ..Default::default()
    })
}

/// The index of the truth cup nearest to (x, y) within `MATCH_PX`, and the radial distance.
fn nearest_index(truth: &FrameTruth, x: f64, y: f64) -> Option<(usize, f64)> {
    truth
        .cups
        .iter()
        .enumerate()
        .map(|(i, t)| (i, (t.x - x).hypot(t.y - y)))
        .filter(|&(_, e)| e < MATCH_PX)
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// The truth cup nearest to (x, y) within `MATCH_PX`, and the radial distance to it.
fn nearest(truth: &FrameTruth, x: f64, y: f64) -> Option<(&CupTruth, f64)> {
    nearest_index(truth, x, y).map(|(i, e)| (&truth.cups[i], e))
}

#[derive(Debug, Default)]
struct Report {
    failures: Vec<String>,
    sq: f64,
    n: usize,
    max: f64,
}

impl Report {
    fn rms(&self) -> f64 {
        (self.sq / self.n.max(1) as f64).sqrt()
    }

    fn assert_ok(&self, what: &str) {
        println!(
            "{what}: {} measured cups, RMS {:.4} px, max {:.4} px",
            self.n,
            self.rms(),
            self.max
        );
        assert!(
            self.failures.is_empty(),
            "{what}: {} failures:\n{}",
            self.failures.len(),
            self.failures.join("\n")
        );
    }
}

/// Measured cups: each matched to a truth cup with a radial error below `limit`. With
/// `require_all`, every intact truth cup with 1 px of frame around it must be measured.
fn check_measured(d: &Detection, truth: &FrameTruth, limit: f64, require_all: bool, tag: &str, r: &mut Report) {
    let mut seen = vec![false; truth.cups.len()];
    for c in d.measured() {
        match nearest_index(truth, c.x, c.y) {
            Some((i, e)) => {
                let t = &truth.cups[i];
                if seen[i] {
                    r.failures
                        .push(format!("{tag}: cup (row {}, col {}) measured twice", t.row, t.col));
                }
                seen[i] = true;
                r.n += 1;
                r.sq += e * e;
                r.max = r.max.max(e);
                if e >= limit {
                    r.failures.push(format!(
                        "{tag}: cup (row {}, col {}) defect {:?}: measured ({:.3}, {:.3}), truth ({:.3}, {:.3}), error {e:.3} px ≥ {limit}",
                        t.row, t.col, t.defect, c.x, c.y, t.x, t.y
                    ));
                }
            }
            None => r.failures.push(format!(
                "{tag}: measured centre ({:.3}, {:.3}) is not within {MATCH_PX} px of any cup",
                c.x, c.y
            )),
        }
    }
    if require_all {
        for (i, t) in truth.cups.iter().enumerate() {
            if t.defect.is_none() && t.inside(1.0) && !seen[i] {
                let why = d
                    .rejected()
                    .find(|c| (c.x - t.x).hypot(c.y - t.y) < 4.0)
                    .and_then(|c| c.rejection)
                    .map_or("not found".to_string(), |r| format!("rejected: {}", r.name()));
                r.failures.push(format!(
                    "{tag}: intact cup (row {}, col {}) at ({:.3}, {:.3}), margin {:.2} px, not measured ({why})",
                    t.row, t.col, t.x, t.y, t.margin_px
                ));
            }
        }
    }
}

#[test]
fn edgefit_clean_frames() {
    let mut renderer = Renderer::new();
    let mut det = detector(Algorithm::EdgeFit);
    let mut r = Report::default();
    for seed in SEEDS {
        let f = frame(&mut renderer, Preset::Clean, seed);
        let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
        check_measured(d, &f.truth, 0.1, true, &format!("clean seed {seed}"), &mut r);
    }
    r.assert_ok("edgefit clean");
    assert!(r.n >= 9 * (SEEDS.count() - 1), "too few cups measured: {}", r.n);
}

#[test]
fn edgefit_dark_frames_with_auto_polarity() {
    let mut renderer = Renderer::new();
    let mut det = Detector::new(DetectorConfig {
        polarity: Polarity::Auto,
        ..Default::default()
    });
    let mut r = Report::default();
    for seed in SEEDS {
        let f = frame(&mut renderer, Preset::Dark, seed);
        assert_eq!(f.truth.polarity, "dark");
        let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
        if d.polarity != Some(Polarity::Dark) {
            r.failures
                .push(format!("dark seed {seed}: polarity {:?}, expected Dark", d.polarity));
        }
        check_measured(d, &f.truth, 0.1, true, &format!("dark seed {seed}"), &mut r);
    }
    r.assert_ok("edgefit dark (auto)");
    assert!(r.n >= 9 * (SEEDS.count() - 1), "too few cups measured: {}", r.n);
}

#[test]
fn auto_polarity_follows_alternating_frames() {
    let mut renderer = Renderer::new();
    let mut det = detector(Algorithm::EdgeFit);
    let mut r = Report::default();
    for seed in 1..=6u64 {
        for preset in [Preset::Dark, Preset::Clean] {
            let f = frame(&mut renderer, preset, seed);
            let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
            let want = if preset == Preset::Dark {
                Polarity::Dark
            } else {
                Polarity::Bright
            };
            if d.polarity != Some(want) {
                r.failures
                    .push(format!("{} seed {seed}: polarity {:?}", preset.name(), d.polarity));
            }
            check_measured(
                d,
                &f.truth,
                0.1,
                true,
                &format!("{} seed {seed}", preset.name()),
                &mut r,
            );
        }
    }
    r.assert_ok("edgefit alternating polarity");
}

#[test]
fn edgefit_defect_frames_never_measure_badly() {
    let mut renderer = Renderer::new();
    let mut det = detector(Algorithm::EdgeFit);
    let mut r = Report::default();
    let (mut defective, mut defective_measured) = (0, 0);
    for seed in SEEDS {
        let f = frame(&mut renderer, Preset::Defects, seed);
        let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
        check_measured(d, &f.truth, 0.3, false, &format!("defects seed {seed}"), &mut r);
        for t in f.truth.cups.iter().filter(|t| t.defect.is_some() && t.inside(1.0)) {
            defective += 1;
            if d.measured().any(|c| (c.x - t.x).hypot(c.y - t.y) < MATCH_PX) {
                defective_measured += 1;
            }
        }
    }
    println!("defects: {defective_measured} of {defective} defective cups measured");
    r.assert_ok("edgefit defects");
    assert!(defective > 0, "the defect set has defects");
}

#[test]
fn filled_positions_lie_on_truth_cups() {
    let mut renderer = Renderer::new();
    let mut det = detector(Algorithm::EdgeFit);
    let (mut failures, mut n, mut max) = (Vec::new(), 0, 0.0f64);
    for (preset, seeds) in [(Preset::Defects, SEEDS), (Preset::LowContrast, 1..=10)] {
        for seed in seeds {
            let f = frame(&mut renderer, preset, seed);
            let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
            for c in d.filled() {
                n += 1;
                match nearest(&f.truth, c.x, c.y) {
                    Some((t, e)) => {
                        max = max.max(e);
                        if e >= 0.6 {
                            failures.push(format!(
                                "{} seed {seed}: filled ({:.3}, {:.3}) cell {:?} is {e:.3} px from cup (row {}, col {})",
                                preset.name(),
                                c.x,
                                c.y,
                                c.cell,
                                t.row,
                                t.col
                            ));
                        }
                    }
                    None => failures.push(format!(
                        "{} seed {seed}: filled ({:.3}, {:.3}) cell {:?} is on no cup",
                        preset.name(),
                        c.x,
                        c.y,
                        c.cell
                    )),
                }
            }
        }
    }
    println!("{n} filled positions, max error {max:.3} px");
    assert!(n > 0, "the defect frames need some filling");
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Measured + filled positions cover the 3 × 3 window once each, and the cells follow the
/// truth grid: cell (col, row) holds truth cup (col + c0, row + r0) for one offset per frame.
fn check_grid(d: &Detection, truth: &FrameTruth, tag: &str, failures: &mut Vec<String>) {
    let placed: Vec<_> = d
        .cups
        .iter()
        .filter(|c| matches!(c.status, CupStatus::Measured | CupStatus::Filled))
        .collect();
    let in_window: Vec<_> = placed.iter().filter(|c| c.cell.is_some()).collect();
    let cells: BTreeSet<(u8, u8)> = in_window.iter().filter_map(|c| c.cell).collect();
    let all: BTreeSet<(u8, u8)> = (0..3).flat_map(|c| (0..3).map(move |r| (c, r))).collect();
    if in_window.len() != 9 || cells != all {
        failures.push(format!(
            "{tag}: {} positions in the window, cells {cells:?}",
            in_window.len()
        ));
        return;
    }
    let mut offset = None;
    for c in &in_window {
        let (col, row) = c.cell.expect("in the window");
        let Some((t, _)) = nearest(truth, c.x, c.y) else {
            failures.push(format!(
                "{tag}: cell ({col}, {row}) at ({:.2}, {:.2}) is on no cup",
                c.x, c.y
            ));
            continue;
        };
        let o = (t.col - col as i32, t.row - row as i32);
        if *offset.get_or_insert(o) != o {
            failures.push(format!(
                "{tag}: cell ({col}, {row}) holds cup (row {}, col {}), inconsistent with the other cells",
                t.row, t.col
            ));
        }
    }
}

#[test]
fn grid_completes_to_nine_cells() {
    let mut renderer = Renderer::new();
    let mut failures = Vec::new();
    for algorithm in Algorithm::ALL {
        let mut det = detector(algorithm);
        for seed in SEEDS {
            let f = frame(&mut renderer, Preset::Clean, seed);
            let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
            check_grid(
                d,
                &f.truth,
                &format!("{} clean seed {seed}", algorithm.name()),
                &mut failures,
            );
        }
    }
    // With defects, filled positions take the place of the refused cups.
    let mut det = detector(Algorithm::EdgeFit);
    for seed in SEEDS {
        let f = frame(&mut renderer, Preset::Defects, seed);
        let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
        check_grid(d, &f.truth, &format!("edgefit defects seed {seed}"), &mut failures);
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn angle_matches_truth_on_clean_frames() {
    let mut renderer = Renderer::new();
    let mut det = detector(Algorithm::EdgeFit);
    let (mut failures, mut max) = (Vec::new(), 0.0f64);
    for seed in SEEDS {
        let f = frame(&mut renderer, Preset::Clean, seed);
        let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
        let e = (d.angle_rad - f.truth.angle_rad).to_degrees().abs();
        max = max.max(e);
        if !d.angle_measured || e >= 0.05 {
            failures.push(format!(
                "clean seed {seed}: angle {:.4}° (measured: {}), truth {:.4}°, error {e:.4}°",
                d.angle_rad.to_degrees(),
                d.angle_measured,
                f.truth.angle_rad.to_degrees()
            ));
        }
    }
    println!("angle: max error {max:.4}°");
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn baseline_methods_measure_all_cups_of_clean_frames() {
    let mut renderer = Renderer::new();
    for algorithm in [Algorithm::BBox, Algorithm::Ruler, Algorithm::Cog] {
        let mut det = detector(algorithm);
        let mut r = Report::default();
        for seed in SEEDS {
            let f = frame(&mut renderer, Preset::Clean, seed);
            let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
            // Every cup with a pixel of frame around it (check_measured), and at most the
            // nine of the window: a cup whose blurred edge reaches the border may be
            // rejected as cut by these binary-shape methods.
            let n = d.measured().count();
            let inside = f.truth.cups.iter().filter(|c| c.margin_px >= 1.0).count();
            if n > 9 || n < inside.min(9) {
                r.failures
                    .push(format!("clean seed {seed}: {n} cups measured, {inside} fully inside"));
            }
            check_measured(d, &f.truth, 1.2, true, &format!("clean seed {seed}"), &mut r);
        }
        r.assert_ok(algorithm.name());
    }
}

#[test]
fn edgefit_beats_the_baselines_on_clean_frames() {
    // The point of the method: on the same frames its RMS error is well below the others'.
    let mut renderer = Renderer::new();
    let frames: Vec<RenderedFrame> = (1..=10).map(|s| frame(&mut renderer, Preset::Clean, s)).collect();
    let rms = |algorithm: Algorithm| {
        let mut det = detector(algorithm);
        let mut r = Report::default();
        for f in &frames {
            let d = det.detect(&f.pixels, f.width, f.height).expect("detect");
            check_measured(d, &f.truth, f64::INFINITY, false, "", &mut r);
        }
        r.rms()
    };
    let edgefit = rms(Algorithm::EdgeFit);
    assert!(edgefit < 0.05, "edgefit RMS {edgefit:.4} px");
    for algorithm in [Algorithm::BBox, Algorithm::Ruler, Algorithm::Cog] {
        let other = rms(algorithm);
        println!("RMS: edgefit {edgefit:.4} px, {} {other:.4} px", algorithm.name());
        assert!(
            edgefit < other,
            "edgefit {edgefit:.4} px vs {} {other:.4} px",
            algorithm.name()
        );
    }
}

fn assert_same_detection(a: &Detection, b: &Detection, what: &str) {
    assert_eq!(a.cups, b.cups, "{what}: cups");
    assert_eq!(a.angle_rad.to_bits(), b.angle_rad.to_bits(), "{what}: angle");
    assert_eq!(a.angle_measured, b.angle_measured, "{what}: angle measured");
    assert_eq!(a.polarity, b.polarity, "{what}: polarity");
    assert_eq!(a.contrast.to_bits(), b.contrast.to_bits(), "{what}: contrast");
    assert_eq!(a.overflow, b.overflow, "{what}: overflow");
}

#[test]
fn rendering_and_detection_are_deterministic() {
    let mut r1 = Renderer::new();
    let mut r2 = Renderer::new();
    for preset in Preset::ALL {
        for seed in [1u64, 17, 123_456_789] {
            let a = frame(&mut r1, preset, seed);
            // The same renderer after other frames, and a fresh one.
            let _ = frame(&mut r1, Preset::Defects, seed + 1);
            let b = frame(&mut r1, preset, seed);
            let c = frame(&mut r2, preset, seed);
            let what = format!("{} seed {seed}", preset.name());
            assert!(a.pixels == b.pixels && a.pixels == c.pixels, "{what}: pixels differ");
            assert_eq!(a.truth, b.truth, "{what}: truth");
            assert_eq!(a.truth, c.truth, "{what}: truth");
            assert_eq!((a.width, a.height), (c.width, c.height));
            for algorithm in Algorithm::ALL {
                let mut det = detector(algorithm);
                let first = det.detect(&a.pixels, a.width, a.height).expect("detect").clone();
                let second = det.detect(&a.pixels, a.width, a.height).expect("detect").clone();
                let what = format!("{what} {}", algorithm.name());
                assert_same_detection(&first, &second, &format!("{what}: twice"));
                // A detector that has seen frames of the other polarity and other sizes first.
                let mut used = detector(algorithm);
                let other = if preset == Preset::Dark {
                    Preset::Clean
                } else {
                    Preset::Dark
                };
                let o = frame(&mut r2, other, seed + 7);
                used.detect(&o.pixels, o.width, o.height).expect("detect");
                used.detect(&[0; 64 * 20], 64, 20).expect("detect");
                let third = used.detect(&a.pixels, a.width, a.height).expect("detect");
                assert_same_detection(&first, third, &format!("{what}: after other frames"));
            }
        }
    }
    // Different seeds give different frames.
    let a = frame(&mut r1, Preset::Clean, 1);
    let b = frame(&mut r1, Preset::Clean, 2);
    assert_ne!(a.pixels, b.pixels);
    let n1 = render_preset(&mut r1, Preset::Clean, 1, 2);
    assert_ne!(a.pixels, n1.pixels, "the noise seed changes the pixels");
    assert_eq!(a.truth, n1.truth, "but not the truth");
}

#[test]
fn a_one_pixel_shift_is_caught() {
    // The limits above can fail: a frame shifted by one pixel against its truth breaks them.
    let mut renderer = Renderer::new();
    let f = frame(&mut renderer, Preset::Clean, 5);
    let (w, h) = (f.width, f.height);
    let mut shifted = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            shifted[y * w + x] = f.pixels[y * w + x.saturating_sub(1)];
        }
    }
    let mut det = detector(Algorithm::EdgeFit);
    let d = det.detect(&shifted, w, h).expect("detect");
    let mut r = Report::default();
    check_measured(d, &f.truth, 0.1, true, "shifted", &mut r);
    assert!(
        r.failures.len() >= 5,
        "a 1 px shift should fail the 0.1 px check: {:?}",
        r.failures
    );
    let mut r = Report::default();
    check_measured(d, &f.truth, 1.2, true, "shifted", &mut r);
    assert!(r.max > 0.9, "errors of about 1 px: max {}", r.max);
}

/// Seen anywhere along the grid while moving (the scan preset), cups cut by the frame's
/// edge are never measured by any method (up to 3 px wrong if they were), and edgefit stays
/// accurate under the motion blur.
#[test]
fn cups_cut_by_the_frame_are_never_measured() {
    let mut renderer = Renderer::new();
    let mut edgefit = Report::default();
    for algorithm in Algorithm::ALL {
        let mut d = detector(algorithm);
        let mut cut_measured = Vec::new();
        let mut cut_seen = 0;
        for seed in 1..=60 {
            let f = frame(&mut renderer, Preset::Scan, 7_000 + seed);
            let det = d.detect(&f.pixels, f.width, f.height).expect("detect");
            cut_seen += f
                .truth
                .cups
                .iter()
                .filter(|t| t.margin_px < -0.5 && t.margin_px > -10.0)
                .count();
            for c in det.measured() {
                match nearest(&f.truth, c.x, c.y) {
                    Some((t, e)) if t.margin_px < 0.0 => cut_measured.push(format!(
                        "seed {seed}: ({:.2}, {:.2}) margin {:.2} error {e:.2}",
                        c.x, c.y, t.margin_px
                    )),
                    Some((t, e)) if algorithm == Algorithm::EdgeFit && t.defect.is_none() => {
                        edgefit.n += 1;
                        edgefit.sq += e * e;
                        edgefit.max = edgefit.max.max(e);
                        if e > 0.1 {
                            edgefit.failures.push(format!("seed {seed}: error {e:.3} px"));
                        }
                    }
                    _ => {}
                }
            }
        }
        assert!(cut_seen > 100, "the scan frames cut cups ({cut_seen})");
        assert!(
            cut_measured.is_empty(),
            "{}: {} cut cups measured:\n{}",
            algorithm.name(),
            cut_measured.len(),
            cut_measured.join("\n")
        );
    }
    edgefit.assert_ok("edgefit scan");
    assert!(edgefit.n > 200, "edgefit measured {} cups", edgefit.n);
}

/// A view beyond the array's first column (where a stop in a turn parks the stage): one
/// column of cups beside bare bank fills two thirds of the frame. Every method measures
/// the whole cups there (at low contrast, at least one of them). (The tiles of bank noise
/// used to set the threshold test, their noise blobs joined the cups into one blob cut by
/// the frame: before that was changed, 17 of these 144 frames and methods gave no cup at
/// all, clean and dark ones among them.)
#[test]
fn one_column_of_cups_beside_bare_bank_is_measured() {
    let mut renderer = Renderer::new();
    let mut checked = 0;
    let mut missed = Vec::new();
    for seed in 1..=12u64 {
        for preset in [Preset::Clean, Preset::Dark, Preset::LowContrast] {
            let (scene, mut view) = sim::scenario(preset, seed);
            let g = scene.substrate.config.geometry;
            // The view centre 0.75–0.95 pitch left of column 0, on row 2.
            let beyond = 0.75 + 0.2 * (seed as f64 / 12.0);
            view.centre_um = [-beyond * g.pitch_x_um, 2.0 * g.pitch_y_um];
            view.at_px = None;
            let f = sim::render_scene(&mut renderer, &scene, &view, 132, 45, seed);
            let whole: Vec<&CupTruth> = f
                .truth
                .cups
                .iter()
                .filter(|c| c.margin_px >= 1.0 && c.defect.is_none())
                .collect();
            assert!(
                !whole.is_empty() && whole.iter().all(|c| c.col == 0),
                "{preset:?} seed {seed}: the view should hold column 0 only: {:?}",
                f.truth
                    .cups
                    .iter()
                    .map(|c| (c.row, c.col, c.margin_px))
                    .collect::<Vec<_>>()
            );
            for algorithm in [Algorithm::EdgeFit, Algorithm::Ruler, Algorithm::BBox, Algorithm::Cog] {
                let mut d = detector(algorithm);
                let det = d.detect(&f.pixels, 132, 45).expect("detect");
                let mut measured = 0;
                for t in &whole {
                    let got = det
                        .cups
                        .iter()
                        .filter(|c| c.status == CupStatus::Measured)
                        .map(|c| (c.x - t.x).hypot(c.y - t.y))
                        .fold(f64::INFINITY, f64::min);
                    let tol = if matches!(algorithm, Algorithm::EdgeFit | Algorithm::Ruler) {
                        0.6
                    } else {
                        2.0
                    };
                    if got < tol {
                        measured += 1;
                    } else if preset != Preset::LowContrast {
                        missed.push(format!(
                            "{preset:?} seed {seed} {algorithm:?}: cup ({}, {}) at ({:.1}, {:.1}) not measured (nearest {got:.2} px)",
                            t.row, t.col, t.x, t.y
                        ));
                    }
                }
                // At low contrast a whole cup is refused now and then (an edge off its
                // line in the noise), as everywhere: the frame still gives a reading.
                if measured == 0 {
                    missed.push(format!("{preset:?} seed {seed} {algorithm:?}: no cup measured"));
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 12 * 3 * 4);
    eprintln!("{}", missed.join("\n"));
    assert!(missed.is_empty());
}
