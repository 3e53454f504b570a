//! `vision-proc eval`: accuracy of every centre method on seeded rendered frames, against
//! the renderer's exact ground truth.

use anyhow::{bail, Result};
use serde::Serialize;
use sim::{render_preset, CupTruth, Preset, Renderer};
use std::path::PathBuf;
use vision_proc::{Algorithm, Detection, Detector, DetectorConfig, PeakWidth};

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Frames per scene set.
    #[arg(long, default_value_t = 200)]
    pub frames: u64,
    /// Noise realisations of the one reproducibility scene.
    #[arg(long, default_value_t = 100)]
    pub realisations: u64,
    /// First seed (sets are disjoint: set k uses seeds from seed + k·1 000 000).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Methods to evaluate (comma-separated), default all.
    #[arg(long, value_delimiter = ',')]
    pub algo: Vec<String>,
    /// Width of edgefit's gradient peaks: frame (one per frame and direction) or profile.
    #[arg(long, default_value = "frame")]
    pub peak_width: String,
    /// Scene sets to run (comma-separated: clean, low-contrast, dark, defects, repeat), default all.
    #[arg(long, value_delimiter = ',')]
    pub set: Vec<String>,
    /// Also print why intact cups were missed.
    #[arg(long)]
    pub verbose: bool,
    /// Also write the figures as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Figures of one method on one set.
#[derive(Debug, Default, Clone, Serialize)]
pub struct SetFigures {
    pub set: String,
    pub algo: String,
    /// Radial error √(dx² + dy²) of measured cups matched to intact, fully visible cups, px.
    pub rms_px: f64,
    pub max_px: f64,
    /// RMS error per axis, px.
    pub rms_xy_px: [f64; 2],
    /// Mean error per axis (bias), px.
    pub mean_xy_px: [f64; 2],
    pub measured: usize,
    /// Intact, fully visible cups that were not measured.
    pub missed: usize,
    pub intact: usize,
    /// Measured cups that are defective or match no cup.
    pub false_cups: usize,
    /// Largest error of any measured cup matched to a cup (defective ones included), px.
    pub max_any_px: f64,
    pub defective: usize,
    /// Defective cups that were not measured (rejected or not found, then filled).
    pub defective_rejected: usize,
    pub filled_rms_px: f64,
    pub filled: usize,
    /// Reproducibility: mean and worst 3σ per cup and axis over noise realisations, px.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub repro_3sigma_px: Option<[f64; 2]>,
    /// Defective cups that were measured, by defect.
    pub defective_measured: std::collections::BTreeMap<String, usize>,
    /// Why intact, fully visible cups were not measured: reason → count.
    pub missed_because: std::collections::BTreeMap<String, usize>,
}

struct Acc {
    f: SetFigures,
    sq: f64,
    sq_xy: [f64; 2],
    sum_xy: [f64; 2],
    filled_sq: f64,
}

impl Acc {
    fn new(set: &str, algo: Algorithm) -> Self {
        Self {
            f: SetFigures {
                set: set.to_string(),
                algo: algo.name().to_string(),
                ..Default::default()
            },
            sq: 0.0,
            sq_xy: [0.0; 2],
            sum_xy: [0.0; 2],
            filled_sq: 0.0,
        }
    }

    fn add(&mut self, d: &Detection, truth: &[CupTruth]) {
        // A cup must be measured when it is intact and its rectangle has 1 px of frame
        // around it; cups nearer the edge may be measured or not.
        let nearest = |x: f64, y: f64| -> Option<(usize, f64)> {
            truth
                .iter()
                .enumerate()
                .map(|(i, t)| (i, (t.x - x).hypot(t.y - y)))
                .filter(|&(_, e)| e < 4.0)
                .min_by(|a, b| a.1.total_cmp(&b.1))
        };
        let mut seen = vec![false; truth.len()];
        for c in d.measured() {
            self.f.measured += 1;
            if let Some((_, e)) = nearest(c.x, c.y) {
                self.f.max_any_px = self.f.max_any_px.max(e);
            }
            match nearest(c.x, c.y) {
                Some((i, e)) if truth[i].defect.is_none() && truth[i].inside(0.0) => {
                    seen[i] = true;
                    self.sq += e * e;
                    let d = [c.x - truth[i].x, c.y - truth[i].y];
                    for a in 0..2 {
                        self.sq_xy[a] += d[a] * d[a];
                        self.sum_xy[a] += d[a];
                    }
                    self.f.max_px = self.f.max_px.max(e);
                }
                Some((i, _)) => {
                    seen[i] = true;
                    self.f.false_cups += 1;
                    let kind = match truth[i].defect {
                        Some(k) => format!("{k:?}").to_lowercase(),
                        None => "cut by the frame".into(),
                    };
                    *self.f.defective_measured.entry(kind).or_default() += 1;
                }
                None => self.f.false_cups += 1,
            }
        }
        for (i, t) in truth.iter().enumerate() {
            if !t.inside(1.0) {
                continue;
            }
            if t.defect.is_none() {
                self.f.intact += 1;
                if !seen[i] {
                    self.f.missed += 1;
                    let why = d
                        .rejected()
                        .filter(|c| (c.x - t.x).hypot(c.y - t.y) < 4.0)
                        .map(|c| c.rejection.map_or("?", |r| r.name()))
                        .next()
                        .unwrap_or("not found");
                    *self.f.missed_because.entry(why.to_string()).or_default() += 1;
                }
            } else {
                self.f.defective += 1;
                if !seen[i] {
                    self.f.defective_rejected += 1;
                }
            }
        }
        for c in d.filled() {
            if let Some((i, e)) = nearest(c.x, c.y) {
                if truth[i].inside(0.0) {
                    self.f.filled += 1;
                    self.filled_sq += e * e;
                }
            }
        }
    }

    fn finish(mut self) -> SetFigures {
        let n = (self.f.measured - self.f.false_cups).max(1) as f64;
        self.f.rms_px = (self.sq / n).sqrt();
        self.f.rms_xy_px = [(self.sq_xy[0] / n).sqrt(), (self.sq_xy[1] / n).sqrt()];
        self.f.mean_xy_px = [self.sum_xy[0] / n, self.sum_xy[1] / n];
        self.f.filled_rms_px = (self.filled_sq / self.f.filled.max(1) as f64).sqrt();
        self.f
    }
}

pub fn run(args: &EvalArgs) -> Result<()> {
    let algos: Vec<Algorithm> = if args.algo.is_empty() {
        Algorithm::ALL.to_vec()
    } else {
        args.algo
            .iter()
            .map(|a| Algorithm::parse(a).ok_or_else(|| anyhow::anyhow!("unknown method {a:?}")))
            .collect::<Result<_>>()?
    };
    let peak_width = match args.peak_width.as_str() {
        "frame" => PeakWidth::PerFrame,
        "profile" => PeakWidth::PerProfile,
        other => bail!("unknown --peak-width {other:?}: expected frame or profile"),
    };
    let mut renderer = Renderer::new();
    let mut detectors: Vec<Detector> = algos
        .iter()
        .map(|&algorithm| {
            Detector::new(DetectorConfig {
                algorithm,
                peak_width,
                ..Default::default()
            })
        })
        .collect();
    let mut all = Vec::new();
    let wanted = |name: &str| args.set.is_empty() || args.set.iter().any(|s| s == name);
    for (k, preset) in Preset::ALL.into_iter().enumerate() {
        if !wanted(preset.name()) {
            continue;
        }
        let mut accs: Vec<Acc> = algos.iter().map(|&a| Acc::new(preset.name(), a)).collect();
        for n in 0..args.frames {
            let seed = args.seed + k as u64 * 1_000_000 + n;
            let frame = render_preset(&mut renderer, preset, seed, seed);
            for (det, acc) in detectors.iter_mut().zip(accs.iter_mut()) {
                let d = det.detect(&frame.pixels, frame.width, frame.height)?;
                acc.add(d, &frame.truth.cups);
            }
        }
        all.extend(accs.into_iter().map(Acc::finish));
    }
    // Reproducibility: one clean scene, many noise draws.
    if !wanted("repeat") {
        print_table(&all, args);
        return write_json(&all, args);
    }
    let seed = args.seed + 9_000_000;
    let mut accs: Vec<Acc> = algos.iter().map(|&a| Acc::new("repeat", a)).collect();
    let mut tracks: Vec<Vec<Vec<[f64; 2]>>> = vec![Vec::new(); algos.len()];
    let mut truth_cups = Vec::new();
    for r in 0..args.realisations {
        let frame = render_preset(&mut renderer, Preset::Clean, seed, seed + 1 + r);
        truth_cups.clone_from(&frame.truth.cups);
        for (i, det) in detectors.iter_mut().enumerate() {
            let d = det.detect(&frame.pixels, frame.width, frame.height)?;
            accs[i].add(d, &frame.truth.cups);
            if tracks[i].is_empty() {
                tracks[i] = vec![Vec::new(); truth_cups.len()];
            }
            for c in d.measured() {
                if let Some((j, _)) = truth_cups
                    .iter()
                    .enumerate()
                    .map(|(j, t)| (j, (t.x - c.x).hypot(t.y - c.y)))
                    .filter(|&(_, e)| e < 4.0)
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                {
                    tracks[i][j].push([c.x, c.y]);
                }
            }
        }
    }
    for (i, acc) in accs.into_iter().enumerate() {
        let mut f = acc.finish();
        let sig: Vec<[f64; 2]> = tracks[i]
            .iter()
            .filter(|t| t.len() as u64 * 2 > args.realisations)
            .map(|t| {
                let n = t.len() as f64;
                let m = [
                    t.iter().map(|p| p[0]).sum::<f64>() / n,
                    t.iter().map(|p| p[1]).sum::<f64>() / n,
                ];
                let v = [
                    t.iter().map(|p| (p[0] - m[0]).powi(2)).sum::<f64>() / (n - 1.0),
                    t.iter().map(|p| (p[1] - m[1]).powi(2)).sum::<f64>() / (n - 1.0),
                ];
                [3.0 * v[0].sqrt(), 3.0 * v[1].sqrt()]
            })
            .collect();
        if !sig.is_empty() {
            let mean = sig.iter().map(|s| s[0].max(s[1])).sum::<f64>() / sig.len() as f64;
            let worst = sig.iter().map(|s| s[0].max(s[1])).fold(0.0, f64::max);
            f.repro_3sigma_px = Some([mean, worst]);
        }
        all.push(f);
    }
    print_table(&all, args);
    write_json(&all, args)
}

fn write_json(all: &[SetFigures], args: &EvalArgs) -> Result<()> {
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(all)? + "\n")?;
    }
    Ok(())
}

fn print_table(all: &[SetFigures], args: &EvalArgs) {
    println!(
        "{} frames per set, {} noise realisations of one clean scene; errors are radial (√(dx²+dy²)), px",
        args.frames, args.realisations
    );
    println!();
    println!("| set | method | RMS | max | measured | missed / intact | false | defective rejected | filled RMS | 3σ mean / worst |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    for f in all {
        let repro = f
            .repro_3sigma_px
            .map(|r| format!("{:.3} / {:.3}", r[0], r[1]))
            .unwrap_or_else(|| "–".into());
        let defective = if f.defective > 0 {
            format!("{} / {}", f.defective_rejected, f.defective)
        } else {
            "–".into()
        };
        println!(
            "| {} | {} | {:.3} | {:.3} | {} | {} / {} | {} | {} | {:.3} | {} |",
            f.set,
            f.algo,
            f.rms_px,
            f.max_px,
            f.measured,
            f.missed,
            f.intact,
            f.false_cups,
            defective,
            f.filled_rms_px,
            repro
        );
        if args.verbose {
            println!(
                "|   per axis | RMS x {:.3} y {:.3}, mean x {:+.4} y {:+.4}; worst measured cup {:.3} |",
                f.rms_xy_px[0], f.rms_xy_px[1], f.mean_xy_px[0], f.mean_xy_px[1], f.max_any_px
            );
        }
        if args.verbose && !f.missed_because.is_empty() {
            println!("|   missed because | {:?} |", f.missed_because);
        }
        if args.verbose && !f.defective_measured.is_empty() {
            println!("|   measured although | {:?} |", f.defective_measured);
        }
    }
}
