//! `vision-proc`: the offline CLI around the detection library (`detect`, `eval`). The live
//! process comes with the pipeline.

mod eval;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;
use vision_proc::{Algorithm, Detector, DetectorConfig, Polarity};

#[derive(Parser, Debug)]
#[command(name = "vision-proc", version, about = "Sub-pixel OLED cup centres")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Detect cup centres in 8-bit greyscale PNG images.
    Detect {
        /// bbox, ruler, cog or edgefit.
        #[arg(long, default_value = "edgefit")]
        algo: String,
        /// auto, bright or dark.
        #[arg(long, default_value = "auto")]
        polarity: String,
        /// Run the detection N times over all images and report per-frame timing.
        #[arg(long)]
        repeat: Option<usize>,
        /// Write the JSON here instead of standard output.
        #[arg(long)]
        json: Option<PathBuf>,
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Accuracy report of every method on seeded rendered frames with exact ground truth.
    Eval(eval::EvalArgs),
}

/// Largest image `detect` accepts (bounds memory and time on any input).
const MAX_SIDE: usize = 4096;

#[derive(Serialize)]
struct ImageOut {
    file: String,
    centres: Vec<[f64; 2]>,
    filled: Vec<[f64; 2]>,
    angle_deg: f64,
    time_ns: u64,
}

#[derive(Serialize)]
struct Timing {
    frames: usize,
    median_ns: u64,
    p99_ns: u64,
    max_ns: u64,
}

#[derive(Serialize)]
struct DetectOut {
    algo: &'static str,
    images: Vec<ImageOut>,
    #[serde(skip_serializing_if = "Option::is_none")]
    timing: Option<Timing>,
}

struct Loaded {
    name: String,
    width: usize,
    height: usize,
    pixels: Vec<u8>,
}

fn load_grey(path: &PathBuf) -> Result<Loaded> {
    let img = image::ImageReader::open(path)
        .with_context(|| format!("cannot open {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read {}", path.display()))?
        .decode()
        .with_context(|| format!("{} is not a readable image", path.display()))?;
    let image::DynamicImage::ImageLuma8(grey) = img else {
        bail!(
            "{} is not an 8-bit greyscale image (it is {:?})",
            path.display(),
            img.color()
        );
    };
    let (w, h) = (grey.width() as usize, grey.height() as usize);
    if w == 0 || h == 0 {
        bail!("{} is empty ({w} × {h} px)", path.display());
    }
    if w > MAX_SIDE || h > MAX_SIDE {
        bail!(
            "{} is {w} × {h} px; at most {MAX_SIDE} × {MAX_SIDE} is accepted",
            path.display()
        );
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    Ok(Loaded {
        name,
        width: w,
        height: h,
        pixels: grey.into_raw(),
    })
}

fn percentile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn detect(
    algo: &str,
    polarity: &str,
    repeat: Option<usize>,
    json: Option<PathBuf>,
    images: Vec<PathBuf>,
) -> Result<()> {
    let Some(algorithm) = Algorithm::parse(algo) else {
        bail!("unknown --algo {algo:?}: expected bbox, ruler, cog or edgefit");
    };
    let Some(polarity) = Polarity::parse(polarity) else {
        bail!("unknown --polarity {polarity:?}: expected auto, bright or dark");
    };
    if repeat == Some(0) {
        bail!("--repeat must be at least 1");
    }
    let loaded = images.iter().map(load_grey).collect::<Result<Vec<_>>>()?;
    let config = DetectorConfig {
        algorithm,
        polarity,
        max_width: loaded.iter().map(|l| l.width).max().unwrap_or(1),
        max_height: loaded.iter().map(|l| l.height).max().unwrap_or(1),
        ..Default::default()
    };
    let mut detector = Detector::new(config);
    let mut out = Vec::with_capacity(loaded.len());
    for l in &loaded {
        let t0 = Instant::now();
        let d = detector
            .detect(&l.pixels, l.width, l.height)
            .with_context(|| format!("cannot process {}", l.name))?;
        let time_ns = t0.elapsed().as_nanos() as u64;
        out.push(ImageOut {
            file: l.name.clone(),
            centres: d.measured().map(|c| [c.x, c.y]).collect(),
            filled: d.filled().map(|c| [c.x, c.y]).collect(),
            angle_deg: d.angle_rad.to_degrees(),
            time_ns,
        });
    }
    let timing = repeat.map(|n| {
        let mut per_image: Vec<Vec<u64>> = vec![Vec::with_capacity(n); loaded.len()];
        for _ in 0..n {
            for (k, l) in loaded.iter().enumerate() {
                let t0 = Instant::now();
                let r = detector.detect(&l.pixels, l.width, l.height);
                let dt = t0.elapsed().as_nanos() as u64;
                std::hint::black_box(&r);
                per_image[k].push(dt);
            }
        }
        for (o, t) in out.iter_mut().zip(per_image.iter_mut()) {
            t.sort_unstable();
            o.time_ns = percentile(t, 0.5);
        }
        let mut all: Vec<u64> = per_image.into_iter().flatten().collect();
        all.sort_unstable();
        Timing {
            frames: all.len(),
            median_ns: percentile(&all, 0.5),
            p99_ns: percentile(&all, 0.99),
            max_ns: all.last().copied().unwrap_or(0),
        }
    });
    let doc = DetectOut {
        algo: algorithm.name(),
        images: out,
        timing,
    };
    let text = serde_json::to_string_pretty(&doc)?;
    match json {
        Some(path) => std::fs::write(&path, text + "\n").with_context(|| format!("cannot write {}", path.display()))?,
        None => println!("{text}"),
    }
    Ok(())
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Detect {
            algo,
            polarity,
            repeat,
            json,
            images,
        } => detect(&algo, &polarity, repeat, json, images),
        Command::Eval(args) => eval::run(&args),
    }
}
