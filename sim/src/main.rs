//! `sim-proc`: the simulated world. For now it renders frames with ground truth; the
//! real-time stage process comes with the live pipeline.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use sim::{io::write_frame, render_preset, Preset, Renderer};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(name = "sim-proc", version, about = "The simulated world of the servo machine")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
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
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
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
    }
    Ok(())
}
