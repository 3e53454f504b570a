//! What servo collects of a print run: the printhead's drops (`sim/landed`), control's
//! states (`control/state`: tracking error, exposure → command), and at the end the
//! journal's account of every cup.

use crate::summary::{Cups, ErrorUm, Job};
use control_proc::JobConfig;
use print_proc::{CupRecord, Journal};
use servo_runtime::hist::Hist;
use shm_schema::{control_mode, drop_flags, purpose, ControlState, DropReport};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug)]
pub struct PrintCollect {
    pub job: JobConfig,
    pub journal: PathBuf,
    pub drops: Vec<DropReport>,
    pub tracking: Vec<f64>,
    pub exposure_to_command: Hist,
    /// The same, per frame, µs (for the histogram plot).
    pub exposure_to_command_us: Vec<f32>,
    /// (s since the first state, x, y) of control's tracking error while servoing, µm.
    pub tracking_series: Vec<(f64, f32, f32)>,
    t_first_ns: u64,
    last_frame: u64,
    pub control_mode: u8,
    /// Control has servoed the job on the ROI (homing is over).
    pub servoed: bool,
    /// Times control went from recovering back to servoing (the job resumed).
    pub resumed: u64,
    t_home_start_ns: u64,
    t_home_end_ns: u64,
}

impl PrintCollect {
    pub fn new(job: JobConfig, journal: PathBuf) -> Self {
        Self {
            job,
            journal,
            drops: Vec::new(),
            tracking: Vec::new(),
            exposure_to_command: Hist::new(),
            exposure_to_command_us: Vec::new(),
            tracking_series: Vec::new(),
            t_first_ns: 0,
            last_frame: 0,
            servoed: false,
            resumed: 0,
            t_home_start_ns: 0,
            t_home_end_ns: 0,
            control_mode: control_mode::IDLE,
        }
    }

    pub fn on_drop(&mut self, d: DropReport) {
        self.drops.push(d);
    }

    pub fn on_state(&mut self, s: ControlState) {
        if self.control_mode == control_mode::RECOVER && s.mode == control_mode::SERVO {
            self.resumed += 1;
        }
        self.control_mode = s.mode;
        self.servoed |= s.mode == control_mode::SERVO;
        if s.mode == control_mode::HOME {
            // Homing's full frames: their latency is not the servo loop's.
            if self.t_home_start_ns == 0 {
                self.t_home_start_ns = s.t_published_ns;
            }
            self.t_home_end_ns = s.t_published_ns;
            return;
        }
        if s.frame_seq > self.last_frame {
            self.last_frame = s.frame_seq;
            self.exposure_to_command.record_between(s.t_ns, s.t_published_ns);
            self.exposure_to_command_us
                .push(s.t_published_ns.saturating_sub(s.t_ns) as f32 * 1e-3);
            if self.t_first_ns == 0 {
                self.t_first_ns = s.t_ns;
            }
            if matches!(s.mode, control_mode::SERVO | control_mode::BLIND) {
                self.tracking_series.push((
                    s.t_ns.saturating_sub(self.t_first_ns) as f64 * 1e-9,
                    s.tracking_um[0] as f32,
                    s.tracking_um[1] as f32,
                ));
            }
            // Tracking while it matters: servoing along a pass or at a cup.
            if s.mode == control_mode::SERVO && matches!(s.purpose, purpose::PASS | purpose::DWELL) {
                self.tracking.push(s.tracking_um[0].hypot(s.tracking_um[1]));
            }
        }
    }

    /// The cups as the journal tells them (read once the processes have stopped).
    pub fn cups(&self) -> Cups {
        let records = Journal::read(&self.journal).unwrap_or_default();
        let mut c = Cups::default();
        let mut skipped: BTreeMap<String, u64> = BTreeMap::new();
        let dropped: std::collections::BTreeSet<(i32, i32)> = self.drops.iter().map(|d| (d.row, d.col)).collect();
        for (row, col) in self.job.cups() {
            c.total += 1;
            match records.get(&(row, col)) {
                Some(CupRecord::Fired { .. }) if dropped.contains(&(row, col)) => c.printed += 1,
                // Fired, but the printhead reports no drop: it was disabled (the drive's
                // watchdog braked the stage).
                Some(CupRecord::Fired { .. }) => *skipped.entry("fired, no drop landed".into()).or_insert(0) += 1,
                // Scheduled and not cancelled, its firing not on record (print-proc stopped
                // first): printed if the printhead reports the drop.
                Some(CupRecord::Uncertain { .. }) if dropped.contains(&(row, col)) => c.printed += 1,
                Some(CupRecord::Uncertain { .. }) => {
                    *skipped.entry("uncertain (no drop reported)".into()).or_insert(0) += 1
                }
                Some(CupRecord::Skipped { reason }) => *skipped.entry(reason.clone()).or_insert(0) += 1,
                None => *skipped.entry("not reached".into()).or_insert(0) += 1,
            }
        }
        let excluded = self.job.skipped().len() as u64;
        if excluded > 0 {
            c.total += excluded;
            skipped.insert("excluded by the job".into(), excluded);
        }
        c.skipped = skipped;
        let mut per_cup: BTreeMap<(i32, i32), u32> = BTreeMap::new();
        for d in &self.drops {
            *per_cup.entry((d.row, d.col)).or_insert(0) += 1;
        }
        // Cups with more than one drop (the printhead also flags the second).
        c.double_fired = per_cup.values().filter(|&&n| n > 1).count() as u64;
        debug_assert!(c.double_fired > 0 || self.drops.iter().all(|d| d.flags & drop_flags::DOUBLE == 0));
        c
    }

    pub fn placement(&self, landed: bool) -> ErrorUm {
        ErrorUm::of(
            self.drops
                .iter()
                .map(|d| {
                    let e = if landed { d.landed_error_um } else { d.aim_error_um };
                    e[0].hypot(e[1])
                })
                .collect(),
        )
    }

    pub fn job_summary(&self, folder: &Path) -> Job {
        Job {
            mode: match self.job.mode {
                control_proc::JobMode::OnTheFly => "on-the-fly".into(),
                control_proc::JobMode::PointToPoint => "point-to-point".into(),
            },
            speed_mm_s: self.job.speed_mm_s,
            control_mode: control_mode::name(self.control_mode).into(),
            drops: self.drops.len() as u64,
            homing_s: (self.t_home_start_ns > 0)
                .then(|| self.t_home_end_ns.saturating_sub(self.t_home_start_ns) as f64 * 1e-9),
            folder: folder.display().to_string(),
        }
    }
}

/// Every drop the printhead fired, one line each (the placement map's data): which cup,
/// when, and its aim and landed errors against the true cup, µm.
fn write_drops(path: &Path, drops: &[DropReport]) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let mut text = String::from("fire_id,row,col,t_fired_ns,aim_x_um,aim_y_um,landed_x_um,landed_y_um,late,double\n");
    for d in drops {
        let _ = writeln!(
            text,
            "{},{},{},{},{:.3},{:.3},{:.3},{:.3},{},{}",
            d.fire_id,
            d.row,
            d.col,
            d.t_fired_ns,
            d.aim_error_um[0],
            d.aim_error_um[1],
            d.landed_error_um[0],
            d.landed_error_um[1],
            u8::from(d.flags & drop_flags::LATE != 0),
            u8::from(d.flags & drop_flags::DOUBLE != 0),
        );
    }
    std::fs::write(path, text)?;
    Ok(())
}

/// The run folder's plots and the drops' table; one that fails is reported and the others
/// still written.
pub fn write_plots(folder: &Path, p: &PrintCollect) -> Vec<String> {
    let mut failed = Vec::new();
    let mut run = |name: &str, r: anyhow::Result<()>| {
        if let Err(e) = r {
            failed.push(format!("{name}: {e:#}"));
        }
    };
    run("drops.csv", write_drops(&folder.join("drops.csv"), &p.drops));
    run(
        "placement-map.png",
        crate::plots::placement_map(&folder.join("placement-map.png"), &p.drops),
    );
    run(
        "placement.png",
        crate::plots::placement_scatter(&folder.join("placement.png"), &p.drops),
    );
    run(
        "tracking.png",
        crate::plots::tracking(&folder.join("tracking.png"), &p.tracking_series),
    );
    run(
        "latency.png",
        crate::plots::latency(
            &folder.join("latency.png"),
            "mid-exposure → motor command",
            &p.exposure_to_command_us,
            20.0,
        ),
    );
    failed
}
