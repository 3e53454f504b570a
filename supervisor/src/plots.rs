//! The run folder's plots (plotters into an RGB buffer, written as PNG by `image`):
//! the placement error over the substrate and as a scatter, the tracking error over time,
//! and the exposure → command latency histogram. The font is DejaVu Sans, embedded
//! (`assets/`, its licence beside it), so no system font is needed.

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use plotters::style::FontStyle;
use shm_schema::DropReport;
use std::path::Path;
use std::sync::OnceLock;

const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
const W: u32 = 900;
const H: u32 = 600;

fn font() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err(anyhow!("the embedded font does not load"))
    }
}

fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing: {e:?}")
}

/// Draws with `f` on a white W × H canvas and writes it to `path` as PNG.
fn png(
    path: &Path,
    f: impl FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<()>,
) -> Result<()> {
    font()?;
    let mut buf = vec![0u8; (W * H * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (W, H)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        f(&root)?;
        root.present().map_err(err)?;
    }
    let img = image::RgbImage::from_raw(W, H, buf).ok_or_else(|| anyhow!("plot buffer"))?;
    img.save(path).map_err(|e| anyhow!("writing {}: {e}", path.display()))
}

fn colour(e: f64) -> RGBColor {
    if e < 1.0 {
        RGBColor(0, 150, 60)
    } else if e < 3.0 {
        RGBColor(230, 140, 0)
    } else {
        RGBColor(210, 0, 0)
    }
}

/// The aim error of each drop at its cup: a dot coloured by the error's length (green
/// below 1 µm, orange below 3, red beyond) and a line along the error, 0.1 pitch per µm.
pub fn placement_map(path: &Path, drops: &[DropReport]) -> Result<()> {
    let (mut c0, mut c1, mut r0, mut r1) = (0, 1, 0, 1);
    for d in drops {
        c0 = c0.min(d.col);
        c1 = c1.max(d.col);
        r0 = r0.min(d.row);
        r1 = r1.max(d.row);
    }
    png(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                "aim error over the substrate (line: 0.1 pitch per µm)",
                ("sans-serif", 22),
            )
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(c0 as f64 - 1.0..c1 as f64 + 1.0, r1 as f64 + 1.0..r0 as f64 - 1.0)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("column")
            .y_desc("row")
            .disable_mesh()
            .draw()
            .map_err(err)?;
        for d in drops {
            let e = d.aim_error_um;
            if !(e[0].is_finite() && e[1].is_finite()) {
                continue;
            }
            let (x, y) = (f64::from(d.col), f64::from(d.row));
            let c = colour(e[0].hypot(e[1]));
            chart
                .draw_series(LineSeries::new(
                    [(x, y), (x + 0.1 * e[0], y + 0.1 * e[1])],
                    c.stroke_width(2),
                ))
                .map_err(err)?;
            chart
                .draw_series(std::iter::once(Circle::new((x, y), 3, c.filled())))
                .map_err(err)?;
        }
        Ok(())
    })
}

/// The aim errors as points in µm, with the 1 µm and 10 µm circles.
pub fn placement_scatter(path: &Path, drops: &[DropReport]) -> Result<()> {
    let pts: Vec<(f64, f64)> = drops
        .iter()
        .map(|d| (d.aim_error_um[0], d.aim_error_um[1]))
        .filter(|p| p.0.is_finite() && p.1.is_finite())
        .collect();
    let lim = pts.iter().fold(3.0f64, |m, p| m.max(p.0.abs()).max(p.1.abs())) * 1.15;
    png(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(format!("aim error of {} drops, µm", pts.len()), ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(-lim..lim, lim..-lim)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("x (along the row), µm")
            .y_desc("y, µm")
            .draw()
            .map_err(err)?;
        for r in [1.0, 10.0] {
            if r <= lim {
                let circle = (0..=90).map(|i| {
                    let a = i as f64 / 90.0 * std::f64::consts::TAU;
                    (r * a.cos(), r * a.sin())
                });
                chart
                    .draw_series(LineSeries::new(circle, BLACK.mix(0.4)))
                    .map_err(err)?;
            }
        }
        chart
            .draw_series(
                pts.iter()
                    .map(|&(x, y)| Circle::new((x, y), 3, colour(x.hypot(y)).filled())),
            )
            .map_err(err)?;
        Ok(())
    })
}

/// Control's tracking error (reference − estimate) over the run, x and y, µm.
pub fn tracking(path: &Path, series: &[(f64, f32, f32)]) -> Result<()> {
    let t_max = series.last().map_or(1.0, |s| s.0.max(1e-3));
    let lim = series
        .iter()
        .fold(1.0f64, |m, s| m.max(f64::from(s.1.abs())).max(f64::from(s.2.abs())))
        .min(100.0)
        * 1.1;
    png(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("tracking error (reference − estimate), µm", ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..t_max, -lim..lim)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("time since the loop closed, s")
            .y_desc("µm")
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(series.iter().map(|s| (s.0, f64::from(s.1))), BLUE))
            .map_err(err)?
            .label("x")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
        chart
            .draw_series(LineSeries::new(series.iter().map(|s| (s.0, f64::from(s.2))), RED))
            .map_err(err)?
            .label("y")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        Ok(())
    })
}

/// A histogram of latencies, µs; bins of `bin_us`, counts on a log scale.
pub fn latency(path: &Path, title: &str, samples_us: &[f32], bin_us: f64) -> Result<()> {
    let max = samples_us.iter().fold(0.0f64, |m, &v| m.max(f64::from(v)));
    let n_bins = ((max / bin_us).ceil() as usize + 1).clamp(1, 2000);
    let mut bins = vec![0u64; n_bins];
    for &v in samples_us {
        let i = ((f64::from(v) / bin_us) as usize).min(n_bins - 1);
        bins[i] += 1;
    }
    let top = bins.iter().copied().max().unwrap_or(1).max(1) as f64;
    png(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(format!("{title} ({} samples)", samples_us.len()), ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..n_bins as f64 * bin_us, (0.5..top * 2.0).log_scale())
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("µs")
            .y_desc("frames")
            .draw()
            .map_err(err)?;
        chart
            .draw_series(bins.iter().enumerate().filter(|(_, &c)| c > 0).map(|(i, &c)| {
                let x0 = i as f64 * bin_us;
                Rectangle::new([(x0, 0.5), (x0 + bin_us, c as f64)], BLUE.mix(0.7).filled())
            }))
            .map_err(err)?;
        Ok(())
    })
}
