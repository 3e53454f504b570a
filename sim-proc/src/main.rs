//! `sim-proc`: the simulated world. `run` is the real-time process (the stage and its
//! drive, published on `sim/truth`); `render` and `vga` write frames with ground truth.

mod run;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use sim::{io::write_frame, render_preset, render_vga, vga_scenario, Focus, Preset, Renderer, VgaView};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(name = "sim-proc", version, about = "The simulated world of the servo machine")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The real-time simulated stage: advances the drive in real time, publishes its true
    /// state on `sim/truth` every tick, takes force commands from `motor/command` (with the
    /// drive's watchdog) and, until then, follows the configured open-loop motion profile.
    Run(run::RunArgs),
    /// Render seeded ROI frames as PNG, each with a JSON ground-truth file beside it.
    Render {
        /// clean, low-contrast, dark, defects or scan.
        #[arg(long, default_value = "clean")]
        preset: String,
        /// First scene seed; frame n uses seed + n.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 1)]
        count: u64,
        /// Output folder (created if missing).
        #[arg(long)]
        out: PathBuf,
    },
    /// Render seeded full frames (659 × 493 px) of a large substrate for calibration and
    /// homing, each with its JSON ground truth: by default a random rotation within
    /// ±`--max-angle-deg`, PSF σ 0.5–1 px and a view with cup (0, 0) in the frame's
    /// upper-left half; the options below fix any of these.
    Vga {
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 1)]
        count: u64,
        #[arg(long, default_value_t = 3.0)]
        max_angle_deg: f64,
        /// Substrate rotation, degrees (positive = clockwise on screen).
        #[arg(long, allow_hyphen_values = true)]
        angle_deg: Option<f64>,
        /// Substrate point under the image centre, µm, as X,Y.
        #[arg(long, value_parser = parse_pair, allow_hyphen_values = true)]
        view_um: Option<[f64; 2]>,
        /// PSF width, px.
        #[arg(long)]
        sigma_px: Option<f64>,
        /// A focus sweep FROM,TO,STEP in µm of camera height (best focus at 0, σ₀ 0.7 px,
        /// +0.05 px per µm): one frame per height, named `…-STEP-zHEIGHT.png`.
        #[arg(long, value_parser = parse_sweep, allow_hyphen_values = true)]
        z_sweep: Option<[f64; 3]>,
        #[arg(long)]
        out: PathBuf,
    },
}

fn parse_pair(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>().map_err(|e| format!("{t:?}: {e}")))
        .collect::<Result<_, _>>()?;
    <[f64; 2]>::try_from(v).map_err(|_| "expected two numbers X,Y".to_string())
}

fn parse_sweep(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>().map_err(|e| format!("{t:?}: {e}")))
        .collect::<Result<_, _>>()?;
    let v = <[f64; 3]>::try_from(v).map_err(|_| "expected FROM,TO,STEP".to_string())?;
    if v.iter().any(|x| !x.is_finite()) || v[2] <= 0.0 || v[1] < v[0] || (v[1] - v[0]) / v[2] > 1000.0 {
        return Err("expected FROM ≤ TO and 0 < STEP, at most 1000 steps".to_string());
    }
    Ok(v)
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => {
            if let Err(e) = run::run(&args) {
                eprintln!("sim-proc: {e:#}");
                std::process::exit(2);
            }
        }
        Command::Render {
            preset,
            seed,
            count,
            out,
        } => {
            let Some(preset) = Preset::parse(&preset) else {
                bail!("unknown preset {preset:?}: expected clean, low-contrast, dark, defects or scan");
            };
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            let mut renderer = Renderer::new();
            for n in 0..count {
                let s = seed + n;
                let f = render_preset(&mut renderer, preset, s, s);
                let path = out.join(format!("{}-{s:05}.png", preset.name()));
                write_frame(&path, f.width, f.height, &f.pixels, &f.truth)?;
            }
            println!("wrote {count} {} frames to {}", preset.name(), out.display());
        }
        Command::Vga {
            seed,
            count,
            max_angle_deg,
            angle_deg,
            view_um,
            sigma_px,
            z_sweep,
            out,
        } => {
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            let mut renderer = Renderer::new();
            let mut n_written = 0;
            for n in 0..count {
                let s = seed + n;
                let (scene, random) = vga_scenario(s, max_angle_deg);
                let view = VgaView {
                    view_um: view_um.unwrap_or(random.view_um),
                    angle_rad: angle_deg.map_or(random.angle_rad, f64::to_radians),
                    sigma_px: sigma_px.unwrap_or(random.sigma_px),
                };
                match z_sweep {
                    None => {
                        let f = render_vga(&mut renderer, &scene, &view, s);
                        write_frame(
                            &out.join(format!("vga-{s:05}.png")),
                            f.width,
                            f.height,
                            &f.pixels,
                            &f.truth,
                        )?;
                        n_written += 1;
                    }
                    Some([from, to, step]) => {
                        let focus = Focus::default();
                        let steps = ((to - from) / step + 1e-9).floor() as i64;
                        for k in 0..=steps {
                            let z = from + k as f64 * step;
                            let v = VgaView {
                                sigma_px: focus.sigma_px(z),
                                ..view
                            };
                            let f = render_vga(&mut renderer, &scene, &v, s.wrapping_mul(1000) + k as u64);
                            // (The step first, so that the names sort by height.)
                            let name = format!("vga-{s:05}-{k:03}-z{:+04}.png", z.round() as i64);
                            write_frame(&out.join(name), f.width, f.height, &f.pixels, &f.truth)?;
                            n_written += 1;
                        }
                    }
                }
            }
            println!("wrote {n_written} VGA frames to {}", out.display());
        }
    }
    Ok(())
}
