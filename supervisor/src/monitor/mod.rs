//! `servo monitor`: a terminal view of a running instance (ratatui), attached and detached
//! at any time without effect on it.
//!
//! It is an observer (`tap`): plain subscribers with the services' settings, so safe
//! overflow holds and a monitor held up (a slow terminal, Ctrl-S, a stopped process)
//! loses its own oldest samples and never slows the loop. It wakes 50 times a second
//! (not with each frame: 2000 wake-ups a second cost the loop's p99 on two cores), takes
//! every pending message, and draws at most `--fps` times a second; it lowers its own
//! priority (SCHED_IDLE) first. The swap key asks the supervisor through `servo swap-vision`
//! in a child process, so the view never waits on it.

pub mod model;
pub mod view;

use crate::rundir;
use crate::tap::{Scope, Tap};
use anyhow::{anyhow, Context, Result};
use model::Model;
use ratatui::backend::{Backend, TestBackend};
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::Terminal;
use servo_runtime::config::Config;
use servo_runtime::now_ns;
use shm_schema::CupState;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

#[derive(Debug, Clone)]
pub struct MonitorOptions {
    pub instance: String,
    /// Draws a second.
    pub fps: f64,
    /// Where `s` saves frames.
    pub save_dir: PathBuf,
    /// No terminal: draw into memory at the same rate for `duration_s`, then print the last
    /// screen (`size` columns × rows) as text.
    pub headless: Option<(u16, u16)>,
    pub duration_s: Option<f64>,
    /// Headless: save the last frame on view too (as `s` does).
    pub save_last: bool,
}

/// The algorithms the swap key cycles through.
const ALGORITHMS: [&str; 4] = ["edgefit", "cog", "ruler", "bbox"];

pub fn monitor(o: &MonitorOptions) -> Result<String> {
    let job_cups = std::fs::read_to_string(rundir::config_path(&rundir::run_dir(&o.instance)))
        .ok()
        .and_then(|t| Config::from_toml(&t, "the instance's configuration").ok())
        .and_then(|c| {
            c.run
                .print
                .then(|| control_proc::job::config_of(&c.job).ok().map(|j| j.cups().len()))
                .flatten()
        });
    lower_priority();
    let mut tap = Tap::open(&o.instance, "monitor", Scope::Monitor)?;
    let mut model = Model::new(&o.instance, job_cups);
    if !rundir::is_running(&o.instance) {
        model.status = format!("instance {} is not running: waiting for it", o.instance);
    }
    match o.headless {
        Some((w, h)) => {
            let mut term = Terminal::new(TestBackend::new(w, h)).map_err(|e| anyhow!("{e}"))?;
            run(&mut term, &mut tap, &mut model, o, false)?;
            let mut text = screen_text(term.backend());
            let d = model.draws.stats_us();
            text.push_str(&format!(
                "draws {}: p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs\n",
                d.count, d.p50, d.p99, d.max
            ));
            if o.save_last {
                let p = save_frame(&model, &o.save_dir)?;
                text.push_str(&format!("saved {}\n", p.display()));
            }
            Ok(text)
        }
        None => {
            if !std::io::stdout().is_terminal() {
                anyhow::bail!("servo monitor draws on a terminal; without one, use --headless");
            }
            let mut term = ratatui::init();
            let r = run(&mut term, &mut tap, &mut model, o, true);
            ratatui::restore();
            r.map(|()| String::new())
        }
    }
}

/// Below every process of the machine wherever it shares a core with them: SCHED_IDLE (it
/// runs only when a core has nothing else to run, and any waking process takes the core
/// at once), else nice 19. At nice 19 a draw (0.5-1 ms) still held the loop off: control's
/// p99 latency rose 1.4× with a monitor drawing 10 times a second.
fn lower_priority() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler(2) and setpriority(2) on this process, with a valid
    // parameter; no memory is touched.
    unsafe {
        if libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) != 0 {
            libc::setpriority(libc::PRIO_PROCESS, 0, 19);
        }
    }
}

/// The loop: take everything pending, draw when due, read keys.
fn run<B: Backend>(
    term: &mut Terminal<B>,
    tap: &mut Tap,
    model: &mut Model,
    o: &MonitorOptions,
    keys: bool,
) -> Result<()>
where
    B::Error: Send + Sync + 'static,
{
    let period_ns = (1e9 / o.fps.clamp(0.5, 60.0)) as u64;
    let end_ns = o.duration_s.map(|s| now_ns() + (s.max(0.0) * 1e9) as u64);
    let mut next_draw = 0u64;
    let mut swap_child: Option<(Child, String)> = None;
    let mut algo = 0usize;
    loop {
        // 50 rounds a second: each takes what is pending (the latest frames, every
        // state and set, which have deeper buffers); the machine never waits for it.
        if !tap.sleep(Duration::from_millis(20)) {
            return Ok(());
        }
        tap.poll(|t, m| model.on(t, m))?;
        let now = now_ns();
        // A process gone for 10 s leaves the table (shown `exited` or `silent` before).
        model.forget_silent(now, 10_000_000_000);
        if end_ns.is_some_and(|e| now >= e) {
            term.draw(|f| view::draw(f, model, now)).map_err(|e| anyhow!("{e}"))?;
            return Ok(());
        }
        if let Some((child, what)) = &mut swap_child {
            if let Ok(Some(status)) = child.try_wait() {
                let mut out = String::new();
                if let Some(s) = child.stdout.as_mut() {
                    use std::io::Read;
                    let _ = s.read_to_string(&mut out);
                }
                let last = out.lines().last().unwrap_or("").trim().to_string();
                model.status = format!("swap to {what}: {}", if status.success() { "done" } else { "not done" })
                    + &if last.is_empty() {
                        String::new()
                    } else {
                        format!(" ({last})")
                    };
                swap_child = None;
            }
        }
        if now >= next_draw {
            term.draw(|f| view::draw(f, model, now)).map_err(|e| anyhow!("{e}"))?;
            model.draws.record(now_ns() - now);
            next_draw = now + period_ns;
        }
        if !keys {
            continue;
        }
        while event::poll(Duration::ZERO).unwrap_or(false) {
            let Ok(Event::Key(k)) = event::read() else { continue };
            if k.kind != KeyEventKind::Press {
                continue;
            }
            match k.code {
                KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                KeyCode::Char('c') if k.modifiers.contains(KeyModifiers::CONTROL) => return Ok(()),
                KeyCode::Char('p') | KeyCode::Char(' ') => {
                    model.paused = !model.paused;
                }
                KeyCode::Char('s') => {
                    model.status = match save_frame(model, &o.save_dir) {
                        Ok(p) => format!("saved {}", p.display()),
                        Err(e) => format!("not saved: {e:#}"),
                    };
                }
                KeyCode::Char('a') if swap_child.is_none() => {
                    algo = (algo + 1) % ALGORITHMS.len();
                    let name = ALGORITHMS[algo];
                    match start_swap(&o.instance, name) {
                        Ok(c) => {
                            model.status = format!("swapping vision to {name}…");
                            swap_child = Some((c, name.to_string()));
                        }
                        Err(e) => model.status = format!("swap: {e:#}"),
                    }
                }
                _ => {}
            }
        }
    }
}

/// `servo swap-vision --algo NAME` for the instance, in the background (the supervisor
/// does the swap; `crate::swap::request` is the client it runs).
fn start_swap(instance: &str, algorithm: &str) -> Result<Child> {
    let exe = std::env::current_exe().context("finding servo")?;
    Command::new(exe)
        .args(["--instance", instance, "swap-vision", "--algo", algorithm])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .context("starting servo swap-vision")
}

/// The frame on view as a PNG (ROI frames enlarged 4×) with its cups drawn: measured green
/// crosses, filled yellow, rejected red; returns the file.
pub fn save_frame(m: &Model, dir: &Path) -> Result<PathBuf> {
    let Some((h, px, _)) = &m.frame else {
        anyhow::bail!("no frame yet");
    };
    let (w, ht) = (h.width, h.height);
    let scale: u32 = if w <= 200 { 4 } else { 1 };
    let mut img = image::RgbImage::from_fn(w * scale, ht * scale, |x, y| {
        let p = px[(y / scale) as usize * w as usize + (x / scale) as usize];
        image::Rgb([p, p, p])
    });
    let arm = 2 * scale as i64 + 1;
    for mark in &m.marks {
        let colour = match mark.state {
            CupState::Measured => [0, 230, 0],
            CupState::Filled => [255, 210, 0],
            CupState::Rejected => [255, 40, 40],
        };
        let cx = ((f64::from(mark.x_px) + 0.5) * f64::from(scale)).floor() as i64;
        let cy = ((f64::from(mark.y_px) + 0.5) * f64::from(scale)).floor() as i64;
        for t in -arm..=arm {
            for (x, y) in [(cx + t, cy), (cx, cy + t)] {
                if x >= 0 && y >= 0 && x < img.width() as i64 && y < img.height() as i64 {
                    img.put_pixel(x as u32, y as u32, image::Rgb(colour));
                }
            }
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join(format!("frame-{}-{}.png", m.instance, h.seq));
    img.save(&path).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// The screen of a headless monitor as text, one line per row (trailing blanks cut).
pub fn screen_text(b: &TestBackend) -> String {
    let buf = b.buffer();
    let mut out = String::new();
    for y in 0..buf.area.height {
        let mut line = String::new();
        for x in 0..buf.area.width {
            line.push_str(buf.cell((x, y)).map_or(" ", |c| c.symbol()));
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    out
}
