//! `vision-proc`: the offline CLI around the detection library (`detect`, `calibrate`,
//! `focus`, `eval`, `annotate`) and the live process (`run`, in `process`).

mod calibrate;
mod eval;
mod eval_calib;
mod process;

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
    /// Detect cup centres in 8-bit greyscale PNG images, or in the ROI frames of a
    /// recording (`servo record`; each frame is named FILE@SEQ).
    Detect {
        /// bbox, ruler, cog or edgefit.
        #[arg(long, default_value = "edgefit")]
        algo: String,
        /// auto, bright or dark.
        #[arg(long, default_value = "auto")]
        polarity: String,
        /// How cups are told from the bank: tiles (Otsu per tile, the on-line step) or dog
        /// (a Difference of Gaussians, for full frames with bare bank or the substrate's edge).
        #[arg(long, default_value = "tiles")]
        segmentation: String,
        /// Run the detection N times over all images and report per-frame timing.
        #[arg(long)]
        repeat: Option<usize>,
        /// Write the JSON here instead of standard output.
        #[arg(long)]
        json: Option<PathBuf>,
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Calibration of full frames (VGA): focus, the grid angle (grid fit and the paper's
    /// Hough transform), the centres of every fully visible cup and the upper-left one.
    /// Exits with an error, after writing the JSON, when a frame has no grid, is out of
    /// focus (edges wider than 1.5 px, 1σ) or is turned beyond `--max-angle-deg`.
    Calibrate {
        /// auto, bright or dark.
        #[arg(long, default_value = "auto")]
        polarity: String,
        /// Largest grid angle that lets servoing start, degrees.
        #[arg(long, default_value_t = 1.0)]
        max_angle_deg: f64,
        /// Flat-field reference frames (bare bank or a blank target, same light), divided
        /// out of every image first.
        #[arg(long)]
        flat: Vec<PathBuf>,
        /// Run the calibration N times over all images and report per-frame timing.
        #[arg(long)]
        repeat: Option<usize>,
        /// Write the JSON here instead of standard output.
        #[arg(long)]
        json: Option<PathBuf>,
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Focus search: the Laplacian sharpness of each image of a sweep and the sharpest
    /// camera height.
    Focus {
        /// Camera height of each image, µm, in the images' order (comma-separated).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true, required = true)]
        z_um: Vec<f64>,
        /// Write the JSON here instead of standard output.
        #[arg(long)]
        json: Option<PathBuf>,
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Accuracy report of every method on seeded rendered frames with exact ground truth.
    Eval(eval::EvalArgs),
    /// Calibration and homing report on seeded rendered full frames: grid-fit and Hough
    /// angle errors, centre errors, the upper-left cup, homing through a simulated stage.
    EvalCalibration(eval_calib::EvalCalibArgs),
    /// Draw the detection onto each image, enlarged: measured centres green, filled
    /// positions red, rejected blobs yellow; writes `<name>.annotated.png` into OUT.
    Annotate {
        #[arg(long, default_value = "edgefit")]
        algo: String,
        #[arg(long, default_value = "auto")]
        polarity: String,
        /// Enlargement factor.
        #[arg(long, default_value_t = 6)]
        scale: u32,
        /// Full frames: draw the calibration's cups instead (measured green, grid-filled
        /// red, the upper-left cup in blue with a box), `--algo` ignored.
        #[arg(long)]
        calibrate: bool,
        /// Output folder (created if missing).
        #[arg(long)]
        out: PathBuf,
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// The live vision process: frames from `servo/<instance>/camera/frames`, centre sets to
    /// `vision/centres`, algorithm switches from `vision/cmd`, heartbeats to `health`. Runs
    /// until SIGTERM or SIGINT (exit 0); a startup error exits 2.
    Run(process::RunArgs),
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
pub(crate) struct Timing {
    pub(crate) frames: usize,
    pub(crate) median_ns: u64,
    pub(crate) p99_ns: u64,
    pub(crate) max_ns: u64,
}

#[derive(Serialize)]
struct DetectOut {
    algo: &'static str,
    images: Vec<ImageOut>,
    #[serde(skip_serializing_if = "Option::is_none")]
    timing: Option<Timing>,
}

pub(crate) struct Loaded {
    pub(crate) name: String,
    pub(crate) width: usize,
    pub(crate) height: usize,
    pub(crate) pixels: Vec<u8>,
}

/// The images of `paths`: a recording (`servo record`) stands for its ROI frames, each
/// named `FILE@SEQ` (its full frames are calibration's: `calibrate` takes them as PNG).
fn load_inputs(paths: &[PathBuf]) -> Result<Vec<Loaded>> {
    use servo_runtime::recording::{Kind, Reader, MAGIC};
    use std::io::Read;
    let mut out = Vec::new();
    for path in paths {
        let mut magic = [0u8; 8];
        let is_recording = std::fs::File::open(path)
            .and_then(|mut f| f.read_exact(&mut magic))
            .is_ok()
            && &magic == MAGIC;
        if !is_recording {
            out.push(load_grey(path)?);
            continue;
        }
        let (mut frames, mut full) = (0usize, 0usize);
        for r in Reader::open(path)? {
            let r = r?;
            if r.kind != Kind::Frame {
                continue;
            }
            let Some((h, px)) = r.frame() else { continue };
            if h.mode != shm_schema::FrameMode::Roi as u32 {
                full += 1;
                continue;
            }
            frames += 1;
            out.push(Loaded {
                name: format!("{}@{}", path.display(), h.seq),
                width: h.width as usize,
                height: h.height as usize,
                pixels: px.to_vec(),
            });
        }
        if frames == 0 {
            bail!(
                "{}: a recording without ROI frames ({full} full frames)",
                path.display()
            );
        }
        if full > 0 {
            eprintln!(
                "vision-proc: {}: {frames} ROI frames, {full} full frames left out",
                path.display()
            );
        }
    }
    Ok(out)
}

pub(crate) fn load_grey(path: &PathBuf) -> Result<Loaded> {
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

/// Runs `run` `n` times over all frames, timing each call; sets each output's time to its
/// frame's median (through `set`) and returns the figures over all calls.
pub(crate) fn time_frames<O>(
    loaded: &[Loaded],
    n: usize,
    out: &mut [O],
    set: impl Fn(&mut O, u64),
    mut run: impl FnMut(&Loaded),
) -> Timing {
    let mut per_image: Vec<Vec<u64>> = vec![Vec::with_capacity(n); loaded.len()];
    for _ in 0..n {
        for (k, l) in loaded.iter().enumerate() {
            let t0 = Instant::now();
            run(l);
            per_image[k].push(t0.elapsed().as_nanos() as u64);
        }
    }
    for (o, t) in out.iter_mut().zip(per_image.iter_mut()) {
        t.sort_unstable();
        set(o, percentile(t, 0.5));
    }
    let mut all: Vec<u64> = per_image.into_iter().flatten().collect();
    all.sort_unstable();
    Timing {
        frames: all.len(),
        median_ns: percentile(&all, 0.5),
        p99_ns: percentile(&all, 0.99),
        max_ns: all.last().copied().unwrap_or(0),
    }
}

pub(crate) fn percentile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn detect(
    algo: &str,
    polarity: &str,
    segmentation: &str,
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
    let segmentation = match segmentation {
        "tiles" => vision_proc::Segmentation::Tiles,
        "dog" => vision_proc::Segmentation::Dog,
        other => bail!("unknown --segmentation {other:?}: expected tiles or dog"),
    };
    if repeat == Some(0) {
        bail!("--repeat must be at least 1");
    }
    let loaded = load_inputs(&images)?;
    let config = DetectorConfig {
        segmentation,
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
        time_frames(
            &loaded,
            n,
            &mut out,
            |o, t| o.time_ns = t,
            |l| {
                let r = detector.detect(&l.pixels, l.width, l.height);
                std::hint::black_box(&r);
            },
        )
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
            segmentation,
            repeat,
            json,
            images,
        } => detect(&algo, &polarity, &segmentation, repeat, json, images),
        Command::Calibrate {
            polarity,
            max_angle_deg,
            flat,
            repeat,
            json,
            images,
        } => calibrate::run(&polarity, max_angle_deg, &flat, repeat, json, &images),
        Command::Focus { z_um, json, images } => calibrate::focus(&z_um, json, &images),
        Command::Eval(args) => eval::run(&args),
        Command::EvalCalibration(args) => eval_calib::run(&args),
        Command::Annotate {
            algo,
            polarity,
            scale,
            calibrate,
            out,
            images,
        } => annotate(&algo, &polarity, scale, calibrate, &out, &images),
        Command::Run(args) => std::process::exit(process::run(&args)),
    }
}

/// A cross of half-length `arm` at image point `c` (px) on an image enlarged `scale` times.
fn cross(img: &mut image::RgbImage, c: [f64; 2], scale: u32, arm: i64, colour: [u8; 3]) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    // Image coordinates have their origin at the centre of the top-left pixel.
    let px = ((c[0] + 0.5) * scale as f64).floor() as i64;
    let py = ((c[1] + 0.5) * scale as f64).floor() as i64;
    for t in -arm..=arm {
        for (x, y) in [(px + t, py), (px, py + t)] {
            if x >= 0 && y >= 0 && x < w && y < h {
                img.put_pixel(x as u32, y as u32, image::Rgb(colour));
            }
        }
    }
}

fn annotate(
    algo: &str,
    polarity: &str,
    scale: u32,
    calibrate: bool,
    out: &std::path::Path,
    images: &[PathBuf],
) -> Result<()> {
    let Some(algorithm) = Algorithm::parse(algo) else {
        bail!("unknown --algo {algo:?}: expected bbox, ruler, cog or edgefit");
    };
    let Some(polarity) = Polarity::parse(polarity) else {
        bail!("unknown --polarity {polarity:?}: expected auto, bright or dark");
    };
    if !(1..=32).contains(&scale) {
        bail!("--scale must be between 1 and 32");
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let loaded = images.iter().map(load_grey).collect::<Result<Vec<_>>>()?;
    let (max_width, max_height) = (
        loaded.iter().map(|l| l.width).max().unwrap_or(1),
        loaded.iter().map(|l| l.height).max().unwrap_or(1),
    );
    let mut detector = Detector::new(DetectorConfig {
        algorithm,
        polarity,
        max_width,
        max_height,
        ..Default::default()
    });
    let mut calibrator = calibrate.then(|| {
        vision_proc::calib::Calibrator::new(vision_proc::calib::CalibConfig {
            max_width,
            max_height,
            polarity,
            ..Default::default()
        })
    });
    for l in &loaded {
        let (w, h) = (l.width as u32 * scale, l.height as u32 * scale);
        let mut img = image::RgbImage::from_fn(w, h, |x, y| {
            let p = l.pixels[(y / scale) as usize * l.width + (x / scale) as usize];
            image::Rgb([p, p, p])
        });
        let arm = 2 * scale as i64;
        if let Some(cal) = calibrator.as_mut() {
            let c = cal
                .calibrate(&l.pixels, l.width, l.height)
                .with_context(|| format!("cannot process {}", l.name))?;
            for &p in &c.centres {
                cross(&mut img, p, scale, arm, [0, 230, 0]);
            }
            for &p in &c.filled {
                cross(&mut img, p, scale, arm, [255, 40, 40]);
            }
            if let Some(ul) = c.upper_left {
                cross(&mut img, ul, scale, 3 * arm, [40, 120, 255]);
                let r = 4 * arm;
                let (px, py) = (
                    ((ul[0] + 0.5) * scale as f64) as i64,
                    ((ul[1] + 0.5) * scale as f64) as i64,
                );
                for t in -r..=r {
                    for (x, y) in [(px + t, py - r), (px + t, py + r), (px - r, py + t), (px + r, py + t)] {
                        if x >= 0 && y >= 0 && x < w as i64 && y < h as i64 {
                            img.put_pixel(x as u32, y as u32, image::Rgb([40, 120, 255]));
                        }
                    }
                }
            }
        } else {
            let d = detector
                .detect(&l.pixels, l.width, l.height)
                .with_context(|| format!("cannot process {}", l.name))?;
            for c in &d.cups {
                let (colour, arm) = match c.status {
                    vision_proc::CupStatus::Measured => ([0, 230, 0], arm),
                    vision_proc::CupStatus::Filled => ([255, 40, 40], arm),
                    vision_proc::CupStatus::Rejected => ([255, 200, 0], scale as i64),
                };
                cross(&mut img, [c.x, c.y], scale, arm, colour);
            }
        }
        let stem = std::path::Path::new(&l.name)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| l.name.clone());
        let path = out.join(format!("{stem}.annotated.png"));
        img.save(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!("{}", path.display());
    }
    Ok(())
}
