//! Calibration and homing on rendered full (VGA) frames with known rotation, view and
//! defocus: the grid angle, the Hough angle, every fully visible cup, the upper-left cup,
//! the focus search, the refusals, the flat field, and homing driven through the simulated
//! stage until the ROI sees nine full cups.

use sim::{render_scene, render_vga, vga_scenario, CupTruth, FrameTruth, Renderer, Rng, Scene, VgaView, View};
use sim::{Focus, VGA_HEIGHT, VGA_WIDTH};
use vision_proc::calib::focus::focus_search;
use vision_proc::calib::homing::{Homing, HomingConfig, HomingError, HomingStep};
use vision_proc::calib::shading::FlatField;
use vision_proc::calib::{CalibConfig, CalibError, Calibration, Calibrator};
use vision_proc::{Detector, DetectorConfig};

const CENTRE: [f64; 2] = [(VGA_WIDTH as f64 - 1.0) / 2.0, (VGA_HEIGHT as f64 - 1.0) / 2.0];

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// The fully visible cups of a frame: rectangle at least 1 px inside.
fn visible(truth: &FrameTruth) -> impl Iterator<Item = &CupTruth> {
    truth.cups.iter().filter(|c| c.inside(1.0))
}

/// The truth of cup (row, col), if in the frame's truth.
fn cup(truth: &FrameTruth, row: i32, col: i32) -> Option<&CupTruth> {
    truth.cups.iter().find(|c| c.row == row && c.col == col)
}

/// Every fully visible cup measured (within 0.5 px), every measured centre a cup; returns
/// the squared errors.
fn check_centres(tag: &str, truth: &FrameTruth, cal: &Calibration) -> Vec<f64> {
    let mut sq = Vec::new();
    for t in visible(truth).filter(|t| t.defect.is_none()) {
        let best = cal
            .centres
            .iter()
            .map(|&c| dist(c, [t.x, t.y]))
            .fold(f64::INFINITY, f64::min);
        assert!(
            best < 0.5,
            "{tag}: fully visible cup (row {}, col {}) at ({:.2}, {:.2}), margin {:.2}, not measured (nearest {best:.2} px)",
            t.row,
            t.col,
            t.x,
            t.y,
            t.margin_px
        );
        sq.push(best * best);
    }
    for &c in &cal.centres {
        let near = truth.cups.iter().any(|t| dist(c, [t.x, t.y]) < 0.5);
        assert!(near, "{tag}: measured centre ({:.2}, {:.2}) is no cup", c[0], c[1]);
    }
    sq
}

/// The truth upper-left cup: the fully visible cup nearest pixel (0, 0).
fn true_upper_left(truth: &FrameTruth) -> &CupTruth {
    visible(truth)
        .min_by(|a, b| a.x.hypot(a.y).total_cmp(&b.x.hypot(b.y)))
        .expect("a visible cup")
}

#[test]
fn vga_frames_within_three_degrees() {
    let mut renderer = Renderer::new();
    let mut cal = Calibrator::new(CalibConfig::default());
    let (mut sq, mut worst_grid, mut worst_hough) = (Vec::new(), 0f64, 0f64);
    for seed in 3000..3016 {
        let (scene, view) = vga_scenario(seed, 3.0);
        let f = render_vga(&mut renderer, &scene, &view, seed);
        let c = cal.calibrate(&f.pixels, f.width, f.height).expect("calibrate");
        let tag = format!("seed {seed} ({:.2}°)", view.angle_rad.to_degrees());
        sq.extend(check_centres(&tag, &f.truth, &c));
        let a = c.angle_rad.expect("grid angle");
        let h = c.angle_hough_rad.expect("hough angle");
        worst_grid = worst_grid.max((a - view.angle_rad).abs().to_degrees());
        worst_hough = worst_hough.max((h - view.angle_rad).abs().to_degrees());
        let ul = c.upper_left.expect("upper-left cup");
        let t = true_upper_left(&f.truth);
        assert!(
            dist(ul, [t.x, t.y]) < 0.1,
            "{tag}: upper-left {ul:?}, truth ({}, {})",
            t.x,
            t.y
        );
        assert_eq!(
            (t.row, t.col),
            (0, 0),
            "{tag}: the scenario shows the substrate's corner"
        );
        // The refusal follows the limit.
        let refused = matches!(cal.check(&c), Err(CalibError::AngleTooLarge { .. }));
        assert_eq!(refused, a.abs() > 1f64.to_radians(), "{tag}");
    }
    let rms = (sq.iter().sum::<f64>() / sq.len() as f64).sqrt();
    println!(
        "{} cups: RMS {rms:.4} px; grid angle worst {worst_grid:.5}°, Hough worst {worst_hough:.3}°",
        sq.len()
    );
    assert!(rms <= 0.03, "centre RMS {rms:.4} px");
    assert!(worst_grid <= 0.01, "grid angle off by {worst_grid:.5}°");
    assert!(worst_hough <= 0.3, "Hough angle off by {worst_hough:.3}°");
}

#[test]
fn steep_rotations_and_magnification_off_nominal() {
    // At ±2.9° the detector's allowance for the tilted outline matters: with it, centres
    // stay at the clean-frame accuracy (≈ 0.013 px RMS; turned the wrong way it was 0.021).
    let mut renderer = Renderer::new();
    let mut cal = Calibrator::new(CalibConfig::default());
    let mut sq = Vec::new();
    for (seed, deg) in [(3050u64, 2.9f64), (3051, -2.9), (3052, 2.9), (3053, -2.9)] {
        let (scene, mut view) = vga_scenario(seed, 1.0);
        view.angle_rad = deg.to_radians();
        let f = render_vga(&mut renderer, &scene, &view, seed);
        let c = cal.calibrate(&f.pixels, f.width, f.height).expect("calibrate");
        sq.extend(check_centres(&format!("seed {seed} at {deg}°"), &f.truth, &c));
    }
    let rms = (sq.iter().sum::<f64>() / sq.len() as f64).sqrt();
    println!("±2.9°: {} cups, RMS {rms:.4} px", sq.len());
    assert!(rms <= 0.017, "centre RMS {rms:.4} px at ±2.9°");
    // A lens that magnifies 5 % more or less than nominal: the grid's pitch is fitted, so
    // the angle and the home cup stay right. At 8 % the detector's size test (nominal cup
    // size) refuses many cups, yet what is left must not home onto a wrong cup.
    for (seed, mag) in [
        (3060u64, 1.05f64),
        (3061, 0.95),
        (3062, 1.05),
        (3063, 0.95),
        (3064, 1.08),
        (3065, 0.92),
    ] {
        let (mut scene, view) = vga_scenario(seed, 1.0);
        scene.optics.um_per_px /= mag;
        let f = render_vga(&mut renderer, &scene, &view, seed);
        let c = cal.calibrate(&f.pixels, f.width, f.height).expect("calibrate");
        let tag = format!("seed {seed}, magnification {mag}");
        let t = true_upper_left(&f.truth);
        assert_eq!((t.row, t.col), (0, 0), "{tag}");
        let Some(g) = c.grid else {
            assert!((mag - 1.0f64).abs() > 0.06, "{tag}: no grid");
            continue;
        };
        let ul = c.upper_left.expect("upper-left");
        assert!(
            dist(ul, [t.x, t.y]) < 0.5,
            "{tag}: upper-left {ul:?}, truth ({:.2}, {:.2})",
            t.x,
            t.y
        );
        if (mag - 1.0f64).abs() > 0.06 {
            continue;
        }
        assert!(
            g.used as f64 >= 0.95 * c.centres.len() as f64,
            "{tag}: {} of {} cups on the grid",
            g.used,
            c.centres.len()
        );
        let e = (c.angle_rad.expect("angle") - view.angle_rad).abs().to_degrees();
        assert!(e <= 0.01, "{tag}: angle off by {e:.4}°");
        let pitch = g.u[0].hypot(g.u[1]);
        assert!((pitch - 44.0 * mag).abs() < 0.05, "{tag}: pitch {pitch:.3} px");
        assert!(dist(ul, [t.x, t.y]) < 0.1, "{tag}: upper-left {ul:?}");
        let sq = check_centres(&tag, &f.truth, &c);
        let rms = (sq.iter().sum::<f64>() / sq.len() as f64).sqrt();
        assert!(rms <= 0.03, "{tag}: centre RMS {rms:.4}");
    }
}

#[test]
fn dark_cups_and_a_missing_corner_cup() {
    let mut renderer = Renderer::new();
    let mut cal = Calibrator::new(CalibConfig::default());
    for seed in [3100u64, 3101, 3102] {
        let (mut scene, view) = vga_scenario(seed, 1.0);
        // Dark polarity, and cup (0, 0) missing: the home position is still its place.
        let l = &mut scene.lighting;
        (l.bank_level, l.cup_level) = (l.cup_level, l.bank_level);
        scene.substrate.cups[0].missing = true;
        let f = render_vga(&mut renderer, &scene, &view, seed);
        let c = cal.calibrate(&f.pixels, f.width, f.height).expect("calibrate");
        let tag = format!("seed {seed}");
        let sq = check_centres(&tag, &f.truth, &c);
        let rms = (sq.iter().sum::<f64>() / sq.len().max(1) as f64).sqrt();
        assert!(sq.len() > 100 && rms <= 0.03, "{tag}: RMS {rms:.4} over {}", sq.len());
        let corner = cup(&f.truth, 0, 0).expect("corner in view");
        let ul = c.upper_left.expect("upper-left");
        assert!(
            dist(ul, [corner.x, corner.y]) < 0.3,
            "{tag}: upper-left {ul:?} is not the missing corner cup's place ({:.2}, {:.2})",
            corner.x,
            corner.y
        );
        assert!(
            !c.centres.iter().any(|&p| dist(p, ul) < 3.0),
            "{tag}: nothing measured there"
        );
    }
}

#[test]
fn focus_search_finds_the_sharpest_plane() {
    let mut renderer = Renderer::new();
    let mut cal = Calibrator::new(CalibConfig::default());
    for (seed, best_z) in [(3200u64, 0.0), (3201, 17.0), (3202, -33.0)] {
        let focus = Focus {
            best_z_um: best_z,
            ..Default::default()
        };
        let (scene, view) = vga_scenario(seed, 1.0);
        let step = 10.0;
        let frames: Vec<(f64, Vec<u8>)> = (-6..=6)
            .map(|k| {
                let z = k as f64 * step;
                let v = VgaView {
                    sigma_px: focus.sigma_px(z),
                    ..view
                };
                (z, render_vga(&mut renderer, &scene, &v, seed * 100 + k as u64).pixels)
            })
            .collect();
        let sweep: Vec<(f64, &[u8])> = frames.iter().map(|(z, f)| (*z, f.as_slice())).collect();
        let p = focus_search(&sweep, VGA_WIDTH, VGA_HEIGHT).expect("a peak");
        assert!(
            (p.z_um - best_z).abs() <= step,
            "best focus at {best_z} µm, the sweep's sharpest at {} µm",
            p.z_um
        );
        assert!(
            (p.z_refined_um - best_z).abs() <= step / 2.0,
            "refined {}",
            p.z_refined_um
        );
        // Far out of focus, calibration refuses.
        let v = VgaView {
            sigma_px: focus.sigma_px(best_z + 40.0),
            ..view
        };
        let f = render_vga(&mut renderer, &scene, &v, seed);
        let c = cal.calibrate(&f.pixels, f.width, f.height).expect("calibrate");
        assert!(
            matches!(cal.check(&c), Err(CalibError::OutOfFocus { .. } | CalibError::NoGrid)),
            "σ {:.2} px: {:?}",
            v.sigma_px,
            cal.check(&c)
        );
    }
}

#[test]
fn flat_field_from_bare_bank() {
    let mut renderer = Renderer::new();
    let (mut scene, view) = vga_scenario(3300, 1.0);
    scene.lighting.shading = [0.15, -0.1, 0.05];
    let f = render_vga(&mut renderer, &scene, &view, 1);
    // References: bare bank beyond the substrate's upper-left, same light, four frames.
    let far = VgaView {
        view_um: [-20_000.0, -20_000.0],
        ..view
    };
    let refs: Vec<Vec<u8>> = (0..4)
        .map(|k| render_vga(&mut renderer, &scene, &far, 50 + k).pixels)
        .collect();
    let views: Vec<&[u8]> = refs.iter().map(|r| r.as_slice()).collect();
    let ff = FlatField::from_references(&views, f.width, f.height, 0.0).expect("flat field");
    let mut out = vec![0u8; f.pixels.len()];
    ff.apply(&f.pixels, &mut out);
    // Against the same frame rendered without shading (the mean level of the bank and
    // cups is the shading's mean, 1 + sr·⟨x̂² + ŷ²⟩ = 1 + 2sr/3, which the flat field keeps).
    let mut flat_scene = scene.clone();
    flat_scene.lighting.shading = [0.0; 3];
    let unshaded = render_vga(&mut renderer, &flat_scene, &view, 1);
    let mean_gain = 1.0 + 2.0 * scene.lighting.shading[2] / 3.0;
    let mad = |img: &[u8]| -> f64 {
        img.iter()
            .zip(&unshaded.pixels)
            .map(|(&a, &b)| (a as f64 - mean_gain * b as f64).abs())
            .sum::<f64>()
            / img.len() as f64
    };
    let (before, after) = (mad(&f.pixels), mad(&out));
    println!("flat field: mean |frame − unshaded| {before:.2} → {after:.2} levels");
    assert!(
        after < 0.2 * before && after < 2.0,
        "mean |frame − unshaded| {before:.2} → {after:.2} levels"
    );
    // The corrected frame measures as well.
    let mut cal = Calibrator::new(CalibConfig::default());
    let c = cal.calibrate(&out, f.width, f.height).expect("calibrate");
    let sq = check_centres("flat-fielded", &f.truth, &c);
    let rms = (sq.iter().sum::<f64>() / sq.len() as f64).sqrt();
    assert!(rms <= 0.03, "RMS {rms:.4} after the flat field");
}

/// Homing through a simulated stage and camera: each move lands within ±1.5 µm of where it
/// was asked to (a stage with its own positioning error) and takes three frames: the first
/// was exposed before the move began (the camera's latency), the second on the way, the
/// third after it settled. The stage reports the last move it has settled on.
fn home(
    seed: u64,
    scene: &Scene,
    start: VgaView,
) -> (VgaView, Result<vision_proc::calib::homing::HomingResult, HomingError>) {
    let mut renderer = Renderer::new();
    let mut cal = Calibrator::new(CalibConfig::default());
    let mut homing = Homing::new(HomingConfig::default());
    let mut stage = Rng::new(seed).fork(9);
    let mut view = start;
    // (target view, its move id, frames until it is reached)
    let mut pending: Option<([f64; 2], u32, u32)> = None;
    let mut settled = 0u32;
    let mut hint = None;
    let mut stale_waits = 0;
    for frame in 0..96u64 {
        if let Some((target, id, left)) = pending.as_mut() {
            match *left {
                2 => {} // exposed before the move began
                1 => {
                    view.view_um = [(view.view_um[0] + target[0]) / 2.0, (view.view_um[1] + target[1]) / 2.0];
                }
                _ => {
                    view.view_um = *target;
                    settled = *id;
                }
            }
            *left = left.saturating_sub(1);
            if settled == *id {
                pending = None;
            }
        }
        let f = render_vga(&mut renderer, scene, &view, seed * 1000 + frame);
        // The first frame is a full calibration; later ones the per-frame measurement.
        let c = match hint {
            None => cal.calibrate(&f.pixels, f.width, f.height),
            Some(a) => cal.measure(&f.pixels, f.width, f.height, a),
        }
        .expect("frame");
        hint = c.angle_rad.or(hint);
        match homing.step(&c, settled) {
            HomingStep::Move { id, delta_view_um } => {
                assert!(
                    pending.is_none(),
                    "seed {seed}: a move asked for while one is under way"
                );
                let target = [
                    view.view_um[0] + delta_view_um[0] + stage.range(-1.5, 1.5),
                    view.view_um[1] + delta_view_um[1] + stage.range(-1.5, 1.5),
                ];
                pending = Some((target, id, 2));
            }
            HomingStep::Wait => stale_waits += 1,
            HomingStep::Done(r) => {
                assert_eq!(
                    stale_waits,
                    2 * r.moves,
                    "seed {seed}: two frames of each move are not used"
                );
                return (view, Ok(r));
            }
            HomingStep::Failed(e) => return (view, Err(e)),
        }
    }
    panic!("seed {seed}: homing did not finish in 96 frames");
}

#[test]
fn homing_centres_the_corner_cup_and_the_roi_sees_nine() {
    let mut renderer = Renderer::new();
    let mut roi_detector = Detector::new(DetectorConfig::default());
    for seed in 3400..3408u64 {
        let (scene, mut start) = vga_scenario(seed, 1.0);
        if seed % 2 == 1 {
            // Start deep inside the substrate: the corner is out of sight at first.
            start.view_um = [5.5 * 264.0 + 37.0, 21.0 * 90.0 - 11.0];
        }
        let (view, r) = home(seed, &scene, start);
        let r = r.unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        let tag = format!("seed {seed} ({:.2}°, {} moves)", view.angle_rad.to_degrees(), r.moves);
        assert!(r.moves <= 8, "{tag}");
        // The corner cup is at the image centre.
        let f = render_vga(&mut renderer, &scene, &view, 7);
        let corner = cup(&f.truth, 0, 0).expect("corner cup in view");
        let e = dist([corner.x, corner.y], CENTRE);
        assert!(e <= 1.0 + 0.3, "{tag}: corner cup {e:.2} px from the centre");
        // The ROI at the chosen offset sees cups (0..3, 0..3), all fully, and the on-line
        // detector measures each of them.
        let [ox, oy] = r.roi_offset;
        let roi_view = View {
            centre_um: view.view_um,
            at_px: Some([CENTRE[0] - ox as f64, CENTRE[1] - oy as f64]),
            angle_rad: view.angle_rad,
            motion_px: [0.0; 2],
        };
        let roi = render_scene(&mut renderer, &scene, &roi_view, 132, 45, 8);
        let d = roi_detector.detect(&roi.pixels, roi.width, roi.height).expect("ROI");
        for row in 0..3 {
            for col in 0..3 {
                let t = cup(&roi.truth, row, col).unwrap_or_else(|| panic!("{tag}: cup ({row}, {col}) not in the ROI"));
                assert!(t.inside(0.25), "{tag}: cup ({row}, {col}) margin {:.2}", t.margin_px);
                let k = (row * 3 + col) as usize;
                assert!(
                    dist(r.roi_cups[k], [t.x, t.y]) < 1.5,
                    "{tag}: expected ROI position of ({row}, {col})"
                );
                let m = d.measured().any(|c| dist([c.x, c.y], [t.x, t.y]) < 0.1);
                assert!(m, "{tag}: ROI cup ({row}, {col}) not measured");
            }
        }
    }
}

#[test]
fn homing_refuses_what_it_cannot_do() {
    // Bare bank: no cup.
    let (scene, mut view) = vga_scenario(3500, 1.0);
    view.view_um = [-20_000.0, -20_000.0];
    let (_, r) = home(3500, &scene, view);
    assert_eq!(r, Err(HomingError::NoCups));
    // Turned 2.5°: nine full cups do not fit 45 rows.
    let (scene, mut view) = vga_scenario(3501, 1.0);
    view.angle_rad = 2.5f64.to_radians();
    let (_, r) = home(3501, &scene, view);
    assert!(matches!(r, Err(HomingError::RoiDoesNotFit { .. })), "{r:?}");
}

#[test]
fn frame_errors_are_reported() {
    let mut cal = Calibrator::new(CalibConfig::default());
    assert!(cal.calibrate(&[0u8; 10], 5, 3).is_err());
    assert!(cal.calibrate(&[], 0, 0).is_err());
    let big = vec![0u8; 700 * 500];
    assert!(
        cal.calibrate(&big, 700, 500).is_err(),
        "larger than the configured sensor"
    );
    // A blank frame: no grid, no angle, refused.
    let blank = vec![128u8; VGA_WIDTH * VGA_HEIGHT];
    let c = cal
        .calibrate(&blank, VGA_WIDTH, VGA_HEIGHT)
        .expect("a blank frame is a frame");
    assert!(c.centres.is_empty() && c.upper_left.is_none() && c.angle_rad.is_none());
    assert_eq!(cal.check(&c), Err(CalibError::NoGrid));
}

#[test]
fn defective_substrate() {
    // Missing (6 %) and broken (12 %) cups all over the substrate, the corner cup among
    // them on some seeds: the angle, the home position and the intact cups hold.
    let mut renderer = Renderer::new();
    let mut cal = Calibrator::new(CalibConfig::default());
    let (mut intact, mut missed, mut defective_measured) = (0, 0, 0);
    for seed in 3600..3610u64 {
        let (mut scene, view) = vga_scenario(seed, 1.0);
        let cfg = sim::SubstrateConfig {
            p_missing: 0.06,
            p_broken: 0.12,
            ..scene.substrate.config
        };
        scene.substrate = sim::Substrate::random(&cfg, seed);
        if seed % 3 == 0 {
            scene.substrate.cups[0].missing = true;
        }
        let f = render_vga(&mut renderer, &scene, &view, seed);
        let c = cal.calibrate(&f.pixels, f.width, f.height).expect("calibrate");
        let tag = format!("seed {seed}");
        let e = (c.angle_rad.expect("angle") - view.angle_rad).abs().to_degrees();
        assert!(e <= 0.01, "{tag}: angle off by {e:.4}°");
        let corner = cup(&f.truth, 0, 0).expect("corner");
        let ul = c.upper_left.expect("upper-left");
        assert!(
            dist(ul, [corner.x, corner.y]) < 0.5,
            "{tag}: upper-left {ul:?}, corner ({:.2}, {:.2})",
            corner.x,
            corner.y
        );
        for t in visible(&f.truth) {
            let found = c.centres.iter().any(|&p| dist(p, [t.x, t.y]) < 0.5);
            match t.defect {
                None => {
                    intact += 1;
                    missed += !found as usize;
                }
                Some(_) => defective_measured += found as usize,
            }
        }
        for &p in &c.centres {
            assert!(
                f.truth.cups.iter().any(|t| dist(p, [t.x, t.y]) < 0.5),
                "{tag}: ({:.1}, {:.1}) is no cup",
                p[0],
                p[1]
            );
        }
    }
    println!("defective substrate: {missed} of {intact} intact cups missed, {defective_measured} defective measured");
    assert!(missed * 100 <= intact, "{missed} of {intact} intact cups missed");
}

#[test]
fn low_contrast_frames() {
    // The ROI's low-contrast case on full frames: 40 levels of contrast, noise σ 4. Centres
    // are as good as the ROI's there (edgefit 0.084 px RMS), the angle and home cup as in
    // clean frames.
    let mut renderer = Renderer::new();
    let mut cal = Calibrator::new(CalibConfig::default());
    let (mut sq, mut missed, mut visible_n) = (Vec::new(), 0, 0);
    for seed in 3700..3706u64 {
        let (mut scene, view) = vga_scenario(seed, 3.0);
        scene.lighting.bank_level = 100.0;
        scene.lighting.cup_level = 140.0;
        scene.noise = sim::Noise { read: 4.0, shot: 0.0 };
        let f = render_vga(&mut renderer, &scene, &view, seed);
        let c = cal.calibrate(&f.pixels, f.width, f.height).expect("calibrate");
        let tag = format!("seed {seed}");
        let e = (c.angle_rad.expect("angle") - view.angle_rad).abs().to_degrees();
        assert!(e <= 0.01, "{tag}: angle off by {e:.4}°");
        let t = true_upper_left(&f.truth);
        let ul = c.upper_left.expect("upper-left");
        assert!(dist(ul, [t.x, t.y]) < 0.5, "{tag}: upper-left {ul:?}");
        for t in visible(&f.truth) {
            visible_n += 1;
            let e = c
                .centres
                .iter()
                .map(|&p| dist(p, [t.x, t.y]))
                .fold(f64::INFINITY, f64::min);
            if e < 0.5 {
                sq.push(e * e);
            } else {
                missed += 1;
            }
        }
    }
    let rms = (sq.iter().sum::<f64>() / sq.len() as f64).sqrt();
    println!("low contrast: {missed} of {visible_n} cups missed, RMS {rms:.4} px");
    assert!(missed * 20 <= visible_n, "{missed} of {visible_n} missed");
    assert!(rms <= 0.12, "RMS {rms:.4} px");
}
