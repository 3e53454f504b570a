//! `vision-proc calibrate` and `vision-proc focus`: the calibration library over image files.

use crate::{load_grey, time_frames, Timing};
use anyhow::{bail, Context, Result};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;
use vision_proc::calib::focus::{focus_peak, sharpness};
use vision_proc::calib::shading::FlatField;
use vision_proc::calib::{CalibConfig, Calibration, Calibrator};
use vision_proc::Polarity;

#[derive(Serialize)]
struct ImageOut {
    file: String,
    focus: f64,
    angle_deg: Option<f64>,
    angle_hough_deg: Option<f64>,
    upper_left: Option<[f64; 2]>,
    centres: Vec<[f64; 2]>,
    time_ns: u64,
}

#[derive(Serialize)]
struct CalibrateOut {
    images: Vec<ImageOut>,
    #[serde(skip_serializing_if = "Option::is_none")]
    timing: Option<Timing>,
}

fn write_json<T: Serialize>(doc: &T, json: Option<PathBuf>) -> Result<()> {
    let text = serde_json::to_string_pretty(doc)?;
    match json {
        Some(path) => std::fs::write(&path, text + "\n").with_context(|| format!("cannot write {}", path.display())),
        None => {
            println!("{text}");
            Ok(())
        }
    }
}

pub(crate) fn run(
    polarity: &str,
    max_angle_deg: f64,
    flat: &[PathBuf],
    repeat: Option<usize>,
    json: Option<PathBuf>,
    images: &[PathBuf],
) -> Result<()> {
    let Some(polarity) = Polarity::parse(polarity) else {
        bail!("unknown --polarity {polarity:?}: expected auto, bright or dark");
    };
    if !(max_angle_deg.is_finite() && max_angle_deg >= 0.0) {
        bail!("--max-angle-deg must be a non-negative number of degrees");
    }
    if repeat == Some(0) {
        bail!("--repeat must be at least 1");
    }
    let mut loaded = images.iter().map(load_grey).collect::<Result<Vec<_>>>()?;
    if !flat.is_empty() {
        let refs = flat.iter().map(load_grey).collect::<Result<Vec<_>>>()?;
        let (w, h) = (refs[0].width, refs[0].height);
        if let Some(r) = refs.iter().find(|r| (r.width, r.height) != (w, h)) {
            bail!(
                "flat-field reference {} is {} × {} px, the first is {w} × {h}",
                r.name,
                r.width,
                r.height
            );
        }
        let views: Vec<&[u8]> = refs.iter().map(|r| r.pixels.as_slice()).collect();
        let ff = FlatField::from_references(&views, w, h, 0.0).context("cannot make the flat field")?;
        for l in &mut loaded {
            if (l.width, l.height) != (w, h) {
                bail!(
                    "{} is {} × {} px but the flat-field reference is {w} × {h}",
                    l.name,
                    l.width,
                    l.height
                );
            }
            let mut out = vec![0u8; w * h];
            ff.apply(&l.pixels, &mut out);
            l.pixels = out;
        }
    }
    let mut cal = Calibrator::new(CalibConfig {
        max_width: loaded.iter().map(|l| l.width).max().unwrap_or(1),
        max_height: loaded.iter().map(|l| l.height).max().unwrap_or(1),
        polarity,
        max_angle_rad: max_angle_deg.to_radians(),
        ..Default::default()
    });
    let mut out = Vec::with_capacity(loaded.len());
    let mut refused = Vec::new();
    for l in &loaded {
        let t0 = Instant::now();
        let c: Calibration = cal
            .calibrate(&l.pixels, l.width, l.height)
            .with_context(|| format!("cannot process {}", l.name))?;
        let time_ns = t0.elapsed().as_nanos() as u64;
        if let Err(e) = cal.check(&c) {
            refused.push(format!("{}: {e}", l.name));
        }
        out.push(ImageOut {
            file: l.name.clone(),
            focus: c.focus,
            angle_deg: c.angle_rad.map(f64::to_degrees),
            angle_hough_deg: c.angle_hough_rad.map(f64::to_degrees),
            upper_left: c.upper_left,
            centres: c.centres,
            time_ns,
        });
    }
    let timing = repeat.map(|n| {
        time_frames(
            &loaded,
            n,
            &mut out,
            |o, t| o.time_ns = t,
            |l| {
                let r = cal.calibrate(&l.pixels, l.width, l.height);
                std::hint::black_box(&r);
            },
        )
    });
    write_json(&CalibrateOut { images: out, timing }, json)?;
    if !refused.is_empty() {
        bail!("calibration refuses to start servoing:\n  {}", refused.join("\n  "));
    }
    Ok(())
}

#[derive(Serialize)]
struct FocusFrame {
    file: String,
    z_um: f64,
    focus: f64,
}

#[derive(Serialize)]
struct FocusBest {
    file: String,
    z_um: f64,
    z_refined_um: f64,
    focus: f64,
}

#[derive(Serialize)]
struct FocusOut {
    frames: Vec<FocusFrame>,
    best: FocusBest,
}

pub(crate) fn focus(z_um: &[f64], json: Option<PathBuf>, images: &[PathBuf]) -> Result<()> {
    if z_um.len() != images.len() {
        bail!("--z-um gives {} heights for {} images", z_um.len(), images.len());
    }
    if let Some(z) = z_um.iter().find(|z| !z.is_finite()) {
        bail!("--z-um: {z} is not a height");
    }
    let mut frames = Vec::with_capacity(images.len());
    for (path, &z) in images.iter().zip(z_um) {
        let l = load_grey(path)?;
        frames.push(FocusFrame {
            file: l.name,
            z_um: z,
            focus: sharpness(&l.pixels, l.width, l.height),
        });
    }
    let sweep: Vec<(f64, f64)> = frames.iter().map(|f| (f.z_um, f.focus)).collect();
    let Some(p) = focus_peak(&sweep) else {
        bail!("no focus peak in the sweep");
    };
    let best = FocusBest {
        file: frames[p.index].file.clone(),
        z_um: p.z_um,
        z_refined_um: p.z_refined_um,
        focus: p.sharpness,
    };
    write_json(&FocusOut { frames, best }, json)
}
