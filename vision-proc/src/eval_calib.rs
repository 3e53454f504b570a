//! `vision-proc eval-calibration`: calibration and homing on seeded rendered full frames,
//! against the renderer's exact truth.

use anyhow::{bail, Result};
use sim::{render_scene, render_vga, vga_scenario, Renderer, Rng, View, VGA_HEIGHT, VGA_WIDTH};
use vision_proc::calib::homing::{Homing, HomingConfig, HomingStep};
use vision_proc::calib::{CalibConfig, Calibrator};
use vision_proc::{Detector, DetectorConfig};

#[derive(clap::Args, Debug)]
pub struct EvalCalibArgs {
    /// Full frames for the angle and centre figures.
    #[arg(long, default_value_t = 60)]
    pub frames: u64,
    /// Rotations drawn within ±this, degrees.
    #[arg(long, default_value_t = 3.0)]
    pub max_angle_deg: f64,
    /// Homing runs (rotations within ±1°; every other one starts deep inside the substrate).
    #[arg(long, default_value_t = 20)]
    pub homing: u64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

fn max(v: &[f64]) -> f64 {
    v.iter().cloned().fold(0.0, f64::max)
}

pub fn run(args: &EvalCalibArgs) -> Result<()> {
    if !(args.max_angle_deg.is_finite() && args.max_angle_deg >= 0.0 && args.max_angle_deg <= 5.0) {
        bail!("--max-angle-deg must be between 0 and 5");
    }
    let mut renderer = Renderer::new();
    let mut cal = Calibrator::new(CalibConfig::default());
    let (mut errs, mut grid, mut hough, mut predicted) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut missed, mut visible, mut false_cups, mut ul_right, mut no_hough) = (0, 0, 0, 0, 0);
    // Intact cups whose rectangle is inside but less than a pixel from the frame's edge.
    let (mut edge_cups, mut edge_measured, mut edge_errs) = (0, 0, Vec::new());
    for n in 0..args.frames {
        let seed = args.seed + 20_000_000 + n;
        let (scene, view) = vga_scenario(seed, args.max_angle_deg);
        let f = render_vga(&mut renderer, &scene, &view, seed);
        let c = cal.calibrate(&f.pixels, f.width, f.height)?;
        // Distance from a truth cup to the nearest measured centre.
        let nearest = |t: &sim::CupTruth| {
            c.centres
                .iter()
                .map(|p| (p[0] - t.x).hypot(p[1] - t.y))
                .fold(f64::INFINITY, f64::min)
        };
        for t in f.truth.cups.iter().filter(|t| t.inside(1.0) && t.defect.is_none()) {
            visible += 1;
            let e = nearest(t);
            if e < 0.5 {
                errs.push(e);
            } else {
                missed += 1;
            }
        }
        for t in f
            .truth
            .cups
            .iter()
            .filter(|t| t.margin_px >= 0.0 && t.margin_px < 1.0 && t.defect.is_none())
        {
            edge_cups += 1;
            let e = nearest(t);
            if e < 0.5 {
                edge_measured += 1;
                edge_errs.push(e);
            }
        }
        false_cups += c
            .centres
            .iter()
            .filter(|p| !f.truth.cups.iter().any(|t| (p[0] - t.x).hypot(p[1] - t.y) < 0.5))
            .count();
        if let Some(a) = c.angle_rad {
            grid.push((a - view.angle_rad).to_degrees());
        }
        if let Some(g) = c.grid {
            predicted.push(g.angle_sigma_rad.to_degrees());
        }
        match c.angle_hough_rad {
            Some(a) => hough.push((a - view.angle_rad).to_degrees()),
            None => no_hough += 1,
        }
        let truth_ul = f
            .truth
            .cups
            .iter()
            .filter(|t| t.inside(1.0))
            .min_by(|a, b| a.x.hypot(a.y).total_cmp(&b.x.hypot(b.y)));
        if let (Some(u), Some(t)) = (c.upper_left, truth_ul) {
            if (u[0] - t.x).hypot(u[1] - t.y) < 0.5 {
                ul_right += 1;
            }
        }
    }
    println!(
        "## Calibration on {} full frames ({VGA_WIDTH} × {VGA_HEIGHT}, rotation within ±{}°, PSF σ 0.5–1 px)\n",
        args.frames, args.max_angle_deg
    );
    println!("| | RMS | max |\n|---|---:|---:|");
    println!(
        "| grid-fit angle error | {:.5}° | {:.5}° |",
        rms(&grid),
        max(&grid.iter().map(|e| e.abs()).collect::<Vec<_>>())
    );
    println!(
        "| Hough angle error (paper: 0.15°) | {:.4}° | {:.4}° |",
        rms(&hough),
        max(&hough.iter().map(|e| e.abs()).collect::<Vec<_>>())
    );
    println!(
        "| centre error (radial) | {:.4} px | {:.4} px |",
        rms(&errs),
        max(&errs)
    );
    println!(
        "| the grid fit's own standard error of the angle | {:.5}° (RMS) | {:.5}° |",
        rms(&predicted),
        max(&predicted)
    );
    println!(
        "\nfully visible intact cups: {visible}, missed {missed}; measured centres that are no cup: {false_cups}; \
         upper-left cup right: {ul_right}/{}; frames without a Hough angle: {no_hough}; grids fitted: {}; \
         cups within a pixel of the frame's edge (rectangle inside): {edge_measured} of {edge_cups} measured, \
         RMS {:.4} px / max {:.4} px",
        args.frames,
        grid.len(),
        rms(&edge_errs),
        max(&edge_errs)
    );
    if args.homing == 0 {
        return Ok(());
    }
    // Homing through a simulated stage that lands each move within ±1.5 µm.
    let mut roi_detector = Detector::new(DetectorConfig::default());
    let centre = [(VGA_WIDTH as f64 - 1.0) / 2.0, (VGA_HEIGHT as f64 - 1.0) / 2.0];
    let (mut moves, mut finals, mut roi_ok, mut failed) = (Vec::new(), Vec::new(), 0, Vec::new());
    for n in 0..args.homing {
        let seed = args.seed + 21_000_000 + n;
        let (scene, mut view) = vga_scenario(seed, 1.0);
        if n % 2 == 1 {
            view.view_um = [5.5 * 264.0 + 37.0, 21.0 * 90.0 - 11.0];
        }
        let mut homing = Homing::new(HomingConfig::default());
        let mut stage = Rng::new(seed).fork(9);
        let (mut settled, mut hint) = (0u32, None);
        let mut result = None;
        for frame in 0..64u64 {
            let f = render_vga(&mut renderer, &scene, &view, seed * 1000 + frame);
            let c = match hint {
                None => cal.calibrate(&f.pixels, f.width, f.height)?,
                Some(a) => cal.measure(&f.pixels, f.width, f.height, a)?,
            };
            hint = c.angle_rad.or(hint);
            match homing.step(&c, settled) {
                HomingStep::Move { id, delta_view_um } => {
                    // (This stage arrives and settles before the next frame.)
                    view.view_um[0] += delta_view_um[0] + stage.range(-1.5, 1.5);
                    view.view_um[1] += delta_view_um[1] + stage.range(-1.5, 1.5);
                    settled = id;
                }
                HomingStep::Wait => {}
                HomingStep::Done(r) => {
                    result = Some(Ok(r));
                    break;
                }
                HomingStep::Failed(e) => {
                    result = Some(Err(e));
                    break;
                }
            }
        }
        match result {
            Some(Ok(r)) => {
                moves.push(r.moves as f64);
                let f = render_vga(&mut renderer, &scene, &view, 7);
                if let Some(t) = f.truth.cups.iter().find(|t| (t.row, t.col) == (0, 0)) {
                    finals.push((t.x - centre[0]).hypot(t.y - centre[1]));
                }
                let roi_view = View {
                    centre_um: view.view_um,
                    at_px: Some([centre[0] - r.roi_offset[0] as f64, centre[1] - r.roi_offset[1] as f64]),
                    angle_rad: view.angle_rad,
                    motion_px: [0.0; 2],
                };
                let roi = render_scene(&mut renderer, &scene, &roi_view, 132, 45, 8);
                let d = roi_detector.detect(&roi.pixels, roi.width, roi.height)?;
                let nine = (0..3).all(|row| {
                    (0..3).all(|col| {
                        roi.truth.cups.iter().any(|t| {
                            (t.row, t.col) == (row, col)
                                && t.inside(0.25)
                                && d.measured().any(|c| (c.x - t.x).hypot(c.y - t.y) < 0.1)
                        })
                    })
                });
                roi_ok += nine as usize;
                if !nine {
                    let mut why = Vec::new();
                    for row in 0..3 {
                        for col in 0..3 {
                            match roi.truth.cups.iter().find(|t| (t.row, t.col) == (row, col)) {
                                None => why.push(format!("({row}, {col}) not in the ROI")),
                                Some(t) if !t.inside(0.25) => why.push(format!(
                                    "({row}, {col}) margin {:.2} px (expected {:.2}; at ({:.2}, {:.2}), expected {:?}, size {:.2} × {:.2})",
                                    t.margin_px,
                                    r.roi_margin_px,
                                    t.x,
                                    t.y,
                                    r.roi_cups[(row * 3 + col) as usize],
                                    t.w,
                                    t.h
                                )),
                                Some(t) => {
                                    if !d.measured().any(|c| (c.x - t.x).hypot(c.y - t.y) < 0.1) {
                                        why.push(format!("({row}, {col}) not measured, margin {:.2} px", t.margin_px))
                                    }
                                }
                            }
                        }
                    }
                    failed.push(format!(
                        "seed {seed} ({:.2}°): ROI at {:?}: {}",
                        view.angle_rad.to_degrees(),
                        r.roi_offset,
                        why.join(", ")
                    ));
                }
            }
            Some(Err(e)) => failed.push(format!("seed {seed}: {e}")),
            None => failed.push(format!("seed {seed}: not finished in 64 frames")),
        }
    }
    let mut sorted = moves.clone();
    sorted.sort_by(f64::total_cmp);
    println!(
        "\n## Homing: {} runs (rotation within ±1°; half start deep inside the substrate)\n\n\
         finished {}, moves median {} / max {}, corner cup from the image centre at the end: max {:.2} px, \
         ROI with the nine cups (0..3, 0..3) all inside by ≥ 0.25 px and measured: {roi_ok}",
        args.homing,
        moves.len(),
        sorted.get(sorted.len() / 2).copied().unwrap_or(0.0),
        max(&moves),
        max(&finals)
    );
    for f in &failed {
        println!("  failed: {f}");
    }
    Ok(())
}
