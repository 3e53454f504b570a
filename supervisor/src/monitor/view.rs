//! Drawing the monitor (ratatui): the frame in half-block characters with its cups, the
//! processes, the tracking and placement sparklines, the print progress.

use super::model::{Mark, Model};
use ratatui::buffer::Buffer;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Gauge, Paragraph, Row, Sparkline, Table, Widget};
use ratatui::Frame;
use shm_schema::{control_mode, process_state, CupState, FrameHeader};

/// The keys, as the title line shows them.
pub const KEYS: &str = "p pause  s save PNG  a swap algorithm  q quit";

pub fn draw(f: &mut Frame, m: &Model, now_ns: u64) {
    let area = f.area();
    // The frame at one pixel a cell where the screen allows (a ROI, 132 × 45 px, takes
    // 134 × 25 cells with its border), scaled down where not; full frames are fitted.
    let procs_rows = (m.procs.len() as u16 + 3).max(5);
    let spare = area.height.saturating_sub(1 + procs_rows + 7 + 3);
    let frame_rows = m
        .frame
        .as_ref()
        .map_or(12, |(h, _, _)| (h.height as u16).div_ceil(2) + 2)
        .min(spare.max(6));
    let [title, top, procs, sparks, bottom] = Layout::vertical([
        Constraint::Length(1),
        Constraint::Length(frame_rows),
        Constraint::Length(procs_rows),
        Constraint::Min(5),
        Constraint::Length(3),
    ])
    .areas(area);
    f.render_widget(Paragraph::new(title_line(m, now_ns)), title);
    let want = m.frame.as_ref().map_or(60, |(h, _, _)| h.width as u16 + 2);
    let [image, info] = Layout::horizontal([
        Constraint::Length(want.min(area.width.saturating_sub(24))),
        Constraint::Min(24),
    ])
    .areas(top);
    draw_frame(f, m, image);
    draw_info(f, m, info);
    draw_procs(f, m, procs, now_ns);
    draw_sparks(f, m, sparks);
    draw_progress(f, m, bottom);
}

/// Control's state beside the frame.
fn draw_info(f: &mut Frame, m: &Model, area: Rect) {
    let mut lines: Vec<Line> = Vec::new();
    match &m.control {
        Some(c) => {
            lines.push(Line::from(format!(
                "mode {}{}",
                control_mode::name(c.mode),
                if c.locked != 0 { ", locked" } else { "" }
            )));
            lines.push(Line::from(format!("cup row {} col {}", c.cup_row, c.cup_col)));
            lines.push(Line::from(format!("to row {} col {}", c.target_row, c.target_col)));
            lines.push(Line::from(format!("segment {} {}", c.segment, purpose_name(c.purpose))));
            lines.push(Line::from(format!(
                "x {:>9.1}µm {:>5.1}mm/s",
                c.pos_um[0],
                c.vel_um_s[0] / 1e3
            )));
            lines.push(Line::from(format!(
                "y {:>9.1}µm {:>5.1}mm/s",
                c.pos_um[1],
                c.vel_um_s[1] / 1e3
            )));
            lines.push(Line::from(format!("σ {:.2} {:.2} µm", c.sigma_um[0], c.sigma_um[1])));
            lines.push(Line::from(format!(
                "error {:+.2} {:+.2} µm",
                c.tracking_um[0], c.tracking_um[1]
            )));
            lines.push(Line::from(format!("blind frames {}", c.blind_frames)));
            lines.push(Line::from(format!(
                "exposure→cmd {:.0} µs",
                c.t_published_ns.saturating_sub(c.t_ns) as f64 / 1e3
            )));
        }
        None => lines.push(Line::from("no control state yet")),
    }
    lines.push(Line::from(format!("active vision-proc-{}", m.active.active)));

    f.render_widget(
        Paragraph::new(lines).block(Block::default().borders(Borders::ALL).title(" control ")),
        area,
    );
}

fn title_line(m: &Model, now_ns: u64) -> Line<'static> {
    let control = m.control.map_or("control: -".to_string(), |c| {
        format!(
            "control {}{}  row {} col {}",
            control_mode::name(c.mode),
            if c.locked != 0 { " locked" } else { "" },
            c.cup_row,
            c.cup_col
        )
    });
    let stale = now_ns.saturating_sub(m.last_message_ns) > 1_000_000_000;
    let mut spans = vec![
        Span::styled(
            format!(" servo monitor: {} ", m.instance),
            Style::default().add_modifier(Modifier::BOLD),
        ),
        Span::raw(format!(
            " {control}  camera {} fps ",
            m.fps(now_ns).map_or("-".to_string(), |f| format!("{f:.0}"))
        )),
    ];
    if stale {
        spans.push(Span::styled(
            " no messages: instance stopped? ",
            Style::default().fg(Color::Red),
        ));
    }
    if m.paused {
        spans.push(Span::styled(
            " PAUSED ",
            Style::default().fg(Color::Black).bg(Color::Yellow),
        ));
    }
    spans.push(Span::styled(format!("  {KEYS}"), Style::default().fg(Color::DarkGray)));
    Line::from(spans)
}

fn draw_frame(f: &mut Frame, m: &Model, area: Rect) {
    let title = match &m.frame {
        Some((h, _, _)) => format!(
            " frame {} {}×{} at ({}, {}), cups from vision-proc-{} ",
            h.seq,
            h.width,
            h.height,
            h.offset_x,
            h.offset_y,
            m.marks_from.map_or("-".into(), |i| i.to_string())
        ),
        None => " no frame yet ".to_string(),
    };
    let block = Block::default().borders(Borders::ALL).title(title);
    let inner = block.inner(area);
    f.render_widget(block, area);
    if let Some((h, px, _)) = &m.frame {
        f.render_widget(
            FrameView {
                header: h,
                pixels: px,
                marks: &m.marks,
            },
            inner,
        );
    }
}

/// A grey frame in half blocks (each cell two pixel rows: the upper as foreground of `▀`,
/// the lower as background), scaled down to fit; cups as `+` (measured, green), `x`
/// (filled from the grid, yellow), `o` (rejected, red).
#[derive(Debug)]
pub struct FrameView<'a> {
    pub header: &'a FrameHeader,
    pub pixels: &'a [u8],
    pub marks: &'a [Mark],
}

impl FrameView<'_> {
    /// Pixels per cell column (and per half row): the smallest whole step that fits.
    pub fn step(&self, area: Rect) -> usize {
        let (w, h) = (self.header.width as usize, self.header.height as usize);
        let sx = w.div_ceil(area.width.max(1) as usize);
        let sy = h.div_ceil(2 * area.height.max(1) as usize);
        sx.max(sy).max(1)
    }
}

impl Widget for FrameView<'_> {
    fn render(self, area: Rect, buf: &mut Buffer) {
        let (w, h) = (self.header.width as usize, self.header.height as usize);
        if w * h != self.pixels.len() || w == 0 || h == 0 {
            return;
        }
        let step = self.step(area);
        let grey = |x: usize, y: usize| -> u8 {
            // The mean of the step × step block (nearest pixels at the edge).
            let (mut sum, mut n) = (0u32, 0u32);
            for yy in y..(y + step).min(h) {
                for xx in x..(x + step).min(w) {
                    sum += u32::from(self.pixels[yy * w + xx]);
                    n += 1;
                }
            }
            (sum / n.max(1)) as u8
        };
        let cols = w.div_ceil(step).min(area.width as usize);
        let rows = h.div_ceil(2 * step).min(area.height as usize);
        for r in 0..rows {
            for c in 0..cols {
                let (x, y0) = (c * step, 2 * r * step);
                let top = grey(x, y0);
                let bottom = if y0 + step < h { grey(x, y0 + step) } else { top };
                if let Some(cell) = buf.cell_mut((area.x + c as u16, area.y + r as u16)) {
                    cell.set_char('▀').set_fg(grey_of(top)).set_bg(grey_of(bottom));
                }
            }
        }
        for mark in self.marks {
            if !(mark.x_px.is_finite() && mark.y_px.is_finite()) {
                continue;
            }
            // Image coordinates have their origin at the centre of the top-left pixel.
            let (x, y) = ((mark.x_px + 0.5).floor(), (mark.y_px + 0.5).floor());
            if x < 0.0 || y < 0.0 || x >= w as f32 || y >= h as f32 {
                continue;
            }
            let (c, r) = (x as usize / step, y as usize / (2 * step));
            if c >= cols || r >= rows {
                continue;
            }
            let (ch, colour) = match mark.state {
                CupState::Measured => ('+', Color::LightGreen),
                CupState::Filled => ('x', Color::Yellow),
                CupState::Rejected => ('o', Color::LightRed),
            };
            if let Some(cell) = buf.cell_mut((area.x + c as u16, area.y + r as u16)) {
                let g = grey(c * step, 2 * r * step);
                cell.set_char(ch)
                    .set_fg(colour)
                    .set_bg(grey_of(g / 2))
                    .set_style(Style::default().add_modifier(Modifier::BOLD));
            }
        }
    }
}

/// A grey level as one of the terminal's 24 greys (xterm's 232–255, levels 8 to 238) or
/// black: neighbouring cells of the bank or of a cup share a colour, so the terminal gets a
/// colour change only at edges. In 24-bit colour every cell carried two colours, about
/// 120 kB a draw, and a terminal (tmux) parsing that 5 times a second took enough of a
/// 2-core machine that control stopped twice on "blind too long" in a 600-cup job.
pub fn grey_of(v: u8) -> Color {
    if v < 4 {
        Color::Indexed(16)
    } else {
        Color::Indexed(232 + ((u16::from(v.max(8)) - 8) * 23 / 230).min(23) as u8)
    }
}

fn draw_sparks(f: &mut Frame, m: &Model, area: Rect) {
    let [a, b] = Layout::horizontal([Constraint::Percentage(50), Constraint::Percentage(50)]).areas(area);
    let spark = |data: &std::collections::VecDeque<f64>, title: String, colour: Color, area: Rect, f: &mut Frame| {
        let n = area.width.saturating_sub(2) as usize;
        // Tenths of a µm, the last n samples.
        let v: Vec<u64> = data
            .iter()
            .skip(data.len().saturating_sub(n))
            .map(|x| (x * 10.0).round() as u64)
            .collect();
        f.render_widget(
            Sparkline::default()
                .block(Block::default().borders(Borders::ALL).title(title))
                .data(&v)
                .style(Style::default().fg(colour)),
            area,
        );
    };
    let last = |d: &std::collections::VecDeque<f64>| d.back().copied();
    let max = |d: &std::collections::VecDeque<f64>| {
        d.iter()
            .copied()
            .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))))
    };
    let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    spark(
        &m.tracking_um,
        format!(
            " tracking error µm (worst of 10 ms): now {} max {} ",
            fmt(last(&m.tracking_um)),
            fmt(max(&m.tracking_um))
        ),
        Color::Cyan,
        a,
        f,
    );
    spark(
        &m.placement_um,
        format!(
            " placement error µm per drop: last {} max {} ",
            fmt(last(&m.placement_um)),
            fmt(max(&m.placement_um))
        ),
        if m.worst_drop_um > 10.0 {
            Color::Red
        } else {
            Color::Green
        },
        b,
        f,
    );
}

fn draw_procs(f: &mut Frame, m: &Model, area: Rect, now_ns: u64) {
    let header = Row::new(
        [
            "process",
            "pid",
            "state",
            "core",
            "rate/s",
            "p50 µs",
            "p99 µs",
            "lost",
            "late",
            "miss",
            "cpu",
            "last error",
        ]
        .map(|h| Cell::from(h).style(Style::default().add_modifier(Modifier::BOLD))),
    );
    let rows: Vec<Row> = m
        .procs
        .values()
        .map(|p| {
            let h = &p.health;
            let silent = now_ns.saturating_sub(p.seen_ns) > 1_000_000_000;
            let state = if silent && !crate::status::pid_alive(h.pid) {
                "exited".to_string()
            } else if silent {
                "silent".to_string()
            } else {
                process_state::name(h.state).to_string()
            };
            let style = match (silent, h.state) {
                (true, _) | (_, process_state::FAULT) => Style::default().fg(Color::Red),
                (_, process_state::RUNNING) => Style::default(),
                _ => Style::default().fg(Color::Yellow),
            };
            let us = |ns: u32| format!("{:.1}", f64::from(ns) / 1e3);
            Row::new(vec![
                Cell::from(p.name()),
                Cell::from(h.pid.to_string()),
                Cell::from(state),
                Cell::from(if h.core < 0 {
                    "-".to_string()
                } else {
                    h.core.to_string()
                }),
                Cell::from(format!("{:.0}", p.rate_hz)),
                Cell::from(us(h.processing.p50_ns)),
                Cell::from(us(h.processing.p99_ns)),
                Cell::from(h.lost.to_string()),
                Cell::from(h.late.to_string()),
                Cell::from(h.deadline_misses.to_string()),
                Cell::from(format!("{:.0}%", 100.0 * p.cpu)),
                Cell::from(h.error().to_string()),
            ])
            .style(style)
        })
        .collect();
    let widths = [
        Constraint::Length(14),
        Constraint::Length(7),
        Constraint::Length(8),
        Constraint::Length(4),
        Constraint::Length(6),
        Constraint::Length(7),
        Constraint::Length(7),
        Constraint::Length(5),
        Constraint::Length(5),
        Constraint::Length(5),
        Constraint::Length(4),
        Constraint::Min(10),
    ];
    let title = " processes (rate: items a second; p50, p99: processing time per item) ";
    f.render_widget(
        Table::new(rows, widths)
            .header(header)
            .block(Block::default().borders(Borders::ALL).title(title)),
        area,
    );
}

fn draw_progress(f: &mut Frame, m: &Model, area: Rect) {
    let printed = m.printed().unwrap_or(0);
    let (ratio, label) = match m.job_cups {
        Some(total) if total > 0 => (
            (printed as f64 / total as f64).clamp(0.0, 1.0),
            format!("{printed} of {total} cups printed"),
        ),
        _ => (0.0, format!("{printed} cups printed")),
    };
    let title = format!(
        " print: {} drops, {} fired twice, worst placement {:.2} µm {}",
        m.drops,
        m.doubles,
        m.worst_drop_um,
        if m.status.is_empty() {
            String::new()
        } else {
            format!("| {} ", m.status)
        }
    );
    f.render_widget(
        Gauge::default()
            .block(Block::default().borders(Borders::ALL).title(title))
            .gauge_style(Style::default().fg(Color::Green))
            .ratio(ratio)
            .label(label),
        area,
    );
}

fn purpose_name(p: u32) -> &'static str {
    use shm_schema::purpose::*;
    match p {
        APPROACH => "approach",
        PASS => "pass",
        TURN => "turn",
        MOVE => "move",
        DWELL => "dwell",
        END => "end",
        _ => "-",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::backend::TestBackend;
    use ratatui::Terminal;

    #[test]
    fn a_frame_is_two_pixel_rows_a_cell_with_its_cups_marked() {
        // 6 × 4 px: the top half dark, the bottom bright; a measured cup at (1, 2), a
        // filled one at (4.4, 0.6) (image coordinates: pixel centres are whole numbers).
        let header = FrameHeader {
            width: 6,
            height: 4,
            ..Default::default()
        };
        let mut pixels = vec![20u8; 12];
        pixels.extend([200u8; 12]);
        let marks = [
            Mark {
                x_px: 1.0,
                y_px: 2.0,
                state: CupState::Measured,
            },
            Mark {
                x_px: 4.4,
                y_px: 0.6,
                state: CupState::Filled,
            },
        ];
        let mut term = Terminal::new(TestBackend::new(6, 2)).expect("terminal");
        term.draw(|f| {
            f.render_widget(
                FrameView {
                    header: &header,
                    pixels: &pixels,
                    marks: &marks,
                },
                f.area(),
            )
        })
        .expect("draw");
        let buf = term.backend().buffer();
        let at = |x, y| buf.cell((x, y)).expect("cell");
        assert_eq!(
            (at(0, 0).symbol(), at(0, 0).fg, at(0, 0).bg),
            ("▀", grey_of(20), grey_of(20))
        );
        assert_eq!((at(0, 1).symbol(), at(0, 1).fg), ("▀", grey_of(200)));
        // The terminal's grey ramp: 8 → 232, 238 → 255, 20 and 200 between.
        assert_eq!(
            (grey_of(0), grey_of(8), grey_of(20), grey_of(200), grey_of(255)),
            (
                Color::Indexed(16),
                Color::Indexed(232),
                Color::Indexed(233),
                Color::Indexed(251),
                Color::Indexed(255)
            )
        );
        assert_eq!((at(1, 1).symbol(), at(1, 1).fg), ("+", Color::LightGreen));
        // (4.4, 0.6) lies in pixel (4, 1): the first cell row.
        assert_eq!((at(4, 0).symbol(), at(4, 0).fg), ("x", Color::Yellow));
        // Halved to fit 3 columns: each cell the mean of 2 × 2 pixels.
        let view = FrameView {
            header: &header,
            pixels: &pixels,
            marks: &[],
        };
        assert_eq!(view.step(Rect::new(0, 0, 3, 1)), 2);
    }
}
