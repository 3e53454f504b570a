//! `servo compare`: two vision algorithms on the same recorded frames, side by side.
//!
//! Each ROI frame of a recording goes through vision-proc's per-frame worker
//! (`vision_proc::live::Worker`, what `vision-proc run` runs) once per algorithm, in the
//! recorded order; `recorded` stands for the centre sets the run itself published (the
//! set of the instance active for each frame). Each side is scored against the recorded truth of the frame
//! (`collect::score_set`, as `servo run` scores vision), and the two sides against each
//! other as a swap compares two instances (`swap::Agreement`: each cup with the other's
//! nearest within 4 px).

use crate::collect::{score_set_with, CupErrors};
use crate::swap::{measured, Agreement};
use anyhow::{bail, Result};
use serde::Serialize;
use servo_runtime::hist::{Hist, StatsUs};
use servo_runtime::recording::{Kind, Reader};
use shm_schema::{CentreSet, FrameMode, ViewTruth, VisionActive};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::time::Instant;
use vision_proc::live::{Worker, WorkerConfig};
use vision_proc::Algorithm;

/// One side of the comparison.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Side {
    pub algorithm: String,
    pub frames: u64,
    /// Measured cups over all frames.
    pub measured: u64,
    /// Against the recorded truth: per measured cup, px (null without truth).
    pub error_px: Option<ErrorPx>,
    /// Truth cups that should have been measured and were not; measured cups on none.
    pub missed: u64,
    pub false_cups: u64,
    /// Detection time per frame on this machine, µs (the recorded sets' own for
    /// `recorded`).
    pub processing_us: StatsUs,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct ErrorPx {
    pub rms: f64,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

/// The comparison's figures (`--json`).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Comparison {
    pub recording: String,
    pub frames: u64,
    /// Full frames (homing) left out: they are calibration's.
    pub full_frames: u64,
    pub a: Side,
    pub b: Side,
    /// A against B: frames compared, frames where they measured other cups, and the
    /// distance between their centres of the same cup (p99, max), px.
    pub agreement: Agreement2,
    /// The frames listed side by side.
    pub rows: Vec<Row>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Agreement2 {
    pub compared: u32,
    pub differing: u32,
    pub p99_px: f64,
    pub max_px: f64,
}

/// One frame side by side.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Row {
    pub seq: u64,
    /// Measured cups, largest error against the truth (px, null without), time (µs).
    pub a: (u8, Option<f64>, f64),
    pub b: (u8, Option<f64>, f64),
    /// Largest distance from a measured cup of a to the nearest measured cup of b, px
    /// (null when either measured none).
    pub a_to_b_px: Option<f64>,
}

/// How a side measures a frame.
enum Measure {
    Worker(Box<Worker>),
    Recorded(HashMap<u64, CentreSet>),
}

impl Measure {
    fn of(name: &str, recorded: &HashMap<u64, CentreSet>) -> Result<Self> {
        // `recorded`: the set of the instance active for each frame (below).
        if name == "recorded" {
            return Ok(Self::Recorded(recorded.clone()));
        }
        let Some(a) = Algorithm::parse(name) else {
            bail!("unknown algorithm {name:?}: expected bbox, ruler, cog, edgefit or recorded");
        };
        Ok(Self::Worker(Box::new(Worker::new(WorkerConfig::with_algorithm(a)))))
    }

    /// The set of the frame and its time, ns; None when the recording has no set of it.
    fn measure(&mut self, header: &shm_schema::FrameHeader, pixels: &[u8]) -> Option<(CentreSet, u64)> {
        match self {
            Measure::Worker(w) => {
                let mut set = CentreSet::default();
                let t = Instant::now();
                // A refused frame still yields a set (flagged, no cups), as live.
                let _ = w.process(header, pixels, &mut set);
                Some((set, t.elapsed().as_nanos() as u64))
            }
            Measure::Recorded(sets) => sets.get(&header.seq).map(|s| (*s, u64::from(s.processing_ns))),
        }
    }
}

struct Tally {
    side: Side,
    errors: CupErrors,
    samples: Vec<f64>,
    time: Hist,
}

impl Tally {
    fn new(name: &str) -> Self {
        Self {
            side: Side {
                algorithm: name.to_string(),
                ..Default::default()
            },
            errors: CupErrors::default(),
            samples: Vec::new(),
            time: Hist::new(),
        }
    }

    /// Scores one frame's set; returns its measured cups and largest error.
    fn add(&mut self, set: &CentreSet, truth: Option<&ViewTruth>, ns: u64) -> (u8, Option<f64>) {
        self.side.frames += 1;
        let cups = measured(set).len() as u8;
        self.side.measured += u64::from(cups);
        self.time.record(ns);
        let mut worst = None::<f64>;
        if let Some(t) = truth {
            let samples = &mut self.samples;
            score_set_with(set, t, &mut self.errors, |d| {
                samples.push(d);
                worst = Some(worst.map_or(d, |w| w.max(d)));
            });
        }
        (cups, worst)
    }

    fn finish(mut self) -> Side {
        self.samples.sort_by(f64::total_cmp);
        let q = |p: f64| {
            let n = self.samples.len();
            self.samples[((n as f64 * p).ceil() as usize).clamp(1, n) - 1]
        };
        if !self.samples.is_empty() {
            self.side.error_px = Some(ErrorPx {
                rms: self.errors.rms_px().unwrap_or(0.0),
                p50: q(0.5),
                p99: q(0.99),
                max: q(1.0),
            });
        }
        self.side.missed = self.errors.missed_cups;
        self.side.false_cups = self.errors.false_cups;
        self.side.processing_us = self.time.stats_us();
        self.side
    }
}

/// Runs `a` and `b` over the ROI frames of `path` (at most `max_frames`), keeping `rows`
/// frames side by side: the first ones, then those where the two differ most.
pub fn compare(path: &Path, a: &str, b: &str, max_frames: Option<u64>, rows: usize) -> Result<Comparison> {
    // The truth and the recorded sets first (a pass over the file).
    let mut truth = HashMap::new();
    let mut sets: HashMap<u64, Vec<CentreSet>> = HashMap::new();
    let mut actives: Vec<VisionActive> = Vec::new();
    let mut roi_frames = 0u32;
    for r in Reader::open(path)? {
        let r = r?;
        match r.kind {
            Kind::Frame => {
                roi_frames += u32::from(r.frame().is_some_and(|(h, _)| h.mode == FrameMode::Roi as u32));
            }
            Kind::FrameTruth => {
                if let Some(t) = r.message::<ViewTruth>() {
                    truth.insert(t.seq, t);
                }
            }
            Kind::Centres => {
                if let Some(s) = r.message::<CentreSet>() {
                    sets.entry(s.seq).or_default().push(s);
                }
            }
            Kind::VisionActive => actives.extend(r.message::<VisionActive>()),
            _ => {}
        }
    }
    // The recorded set of each frame is the one of the instance control took it from:
    // the active one (by the last `vision/active` naming a frame at or before it), else
    // any instance's.
    let active_for = |seq: u64| -> u32 {
        actives
            .iter()
            .rev()
            .find(|v| v.from_frame <= seq)
            .map(|v| v.active)
            .or_else(|| actives.first().map(|v| v.previous))
            .unwrap_or(0)
    };
    let recorded: HashMap<u64, CentreSet> = sets
        .iter()
        .filter_map(|(&seq, v)| {
            let want = active_for(seq);
            v.iter().find(|s| s.instance == want).or(v.first()).map(|s| (seq, *s))
        })
        .collect();
    let (mut ma, mut mb) = (Measure::of(a, &recorded)?, Measure::of(b, &recorded)?);
    let (mut ta, mut tb) = (Tally::new(a), Tally::new(b));
    let mut agreement = Agreement::new(roi_frames, f64::INFINITY);
    let mut out = Comparison {
        recording: path.display().to_string(),
        ..Default::default()
    };
    let mut all_rows: Vec<Row> = Vec::new();
    for r in Reader::open(path)? {
        let r = r?;
        let Some((h, px)) = r.frame() else { continue };
        if h.mode != FrameMode::Roi as u32 {
            out.full_frames += 1;
            continue;
        }
        if max_frames.is_some_and(|m| out.frames >= m) {
            break;
        }
        let (Some((sa, na)), Some((sb, nb))) = (ma.measure(&h, px), mb.measure(&h, px)) else {
            continue;
        };
        out.frames += 1;
        let t = truth.get(&h.seq);
        let (ca, ea) = ta.add(&sa, t, na);
        let (cb, eb) = tb.add(&sb, t, nb);
        agreement.offer(&sa, true);
        agreement.offer(&sb, false);
        all_rows.push(Row {
            seq: h.seq,
            a: (ca, ea, na as f64 / 1e3),
            b: (cb, eb, nb as f64 / 1e3),
            a_to_b_px: farthest(&sa, &sb),
        });
    }
    if out.frames == 0 {
        bail!(
            "{}: no ROI frame to compare ({} full frames)",
            path.display(),
            out.full_frames
        );
    }
    let f = agreement.figures();
    out.agreement = Agreement2 {
        compared: f.compared,
        differing: f.differing,
        p99_px: f.p99_px,
        max_px: f.max_px,
    };
    out.a = ta.finish();
    out.b = tb.finish();
    // The first frames, then the most different of the rest.
    let first = rows / 2;
    let mut rest: Vec<Row> = all_rows.split_off(first.min(all_rows.len()));
    // Most different first: a side that measured nothing against one that did first of all.
    let key = |r: &Row| r.a_to_b_px.unwrap_or(if r.a.0 != r.b.0 { f64::INFINITY } else { 0.0 });
    rest.sort_by(|x, y| key(y).total_cmp(&key(x)));
    rest.truncate(rows - first.min(rows));
    let mut picked: BTreeMap<u64, Row> = all_rows.into_iter().map(|r| (r.seq, r)).collect();
    picked.extend(rest.into_iter().map(|r| (r.seq, r)));
    out.rows = picked.into_values().collect();
    Ok(out)
}

/// The largest distance from a measured cup of `a` to the nearest measured cup of `b`, px.
fn farthest(a: &CentreSet, b: &CentreSet) -> Option<f64> {
    let (ma, mb) = (measured(a), measured(b));
    if ma.is_empty() || mb.is_empty() {
        return None;
    }
    ma.iter()
        .map(|&(x, y)| {
            mb.iter()
                .map(|&(u, v)| (x - u).hypot(y - v))
                .fold(f64::INFINITY, f64::min)
        })
        .reduce(f64::max)
}

impl Comparison {
    /// The side-by-side text `servo compare` prints.
    pub fn text(&self) -> String {
        let (a, b) = (&self.a.algorithm, &self.b.algorithm);
        let opt = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |v| format!("{v:.d$}"));
        let mut s = format!(
            "{a} and {b} on {}: {} ROI frames ({} full frames left out)\n\n",
            self.recording, self.frames, self.full_frames
        );
        s.push_str(&format!(
            "{:>14}  {:>22}  {:>22}  {:>8}\n",
            "frame",
            format!("{a}: cups err µs"),
            format!("{b}: cups err µs"),
            "a–b px"
        ));
        for r in &self.rows {
            let side = |x: &(u8, Option<f64>, f64)| format!("{:>4} {:>7} {:>7.1}", x.0, opt(x.1, 3), x.2);
            s.push_str(&format!(
                "{:>14}  {:>22}  {:>22}  {:>8}\n",
                r.seq,
                side(&r.a),
                side(&r.b),
                opt(r.a_to_b_px, 3)
            ));
        }
        s.push_str(&format!("\n{:<26}{:>14}{:>14}\n", "", a, b));
        let line = |name: &str, x: String, y: String| format!("{name:<26}{x:>14}{y:>14}\n");
        let (sa, sb) = (&self.a, &self.b);
        s.push_str(&line("cups measured", sa.measured.to_string(), sb.measured.to_string()));
        let e = |x: &Side, f: fn(&ErrorPx) -> f64| opt(x.error_px.as_ref().map(f), 3);
        s.push_str(&line("error vs truth rms px", e(sa, |e| e.rms), e(sb, |e| e.rms)));
        s.push_str(&line("error vs truth p99 px", e(sa, |e| e.p99), e(sb, |e| e.p99)));
        s.push_str(&line("error vs truth max px", e(sa, |e| e.max), e(sb, |e| e.max)));
        s.push_str(&line(
            "missed / false cups",
            format!("{} / {}", sa.missed, sa.false_cups),
            format!("{} / {}", sb.missed, sb.false_cups),
        ));
        s.push_str(&line(
            "time p50 µs",
            format!("{:.1}", sa.processing_us.p50),
            format!("{:.1}", sb.processing_us.p50),
        ));
        s.push_str(&line(
            "time p99 µs",
            format!("{:.1}", sa.processing_us.p99),
            format!("{:.1}", sb.processing_us.p99),
        ));
        s.push_str(&format!(
            "\n{a} against {b}: {} frames, {} measured other cups; same cups p99 {:.3} px, max {:.3} px\n",
            self.agreement.compared, self.agreement.differing, self.agreement.p99_px, self.agreement.max_px
        ));
        s
    }
}
