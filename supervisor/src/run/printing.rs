//! What servo collects of a print run: the printhead's drops (`sim/landed`), control's
//! states (`control/state`: tracking error, exposure → command), and at the end the
//! journal's account of every cup.

use crate::summary::{Cups, ErrorUm, Job};
use control_proc::JobConfig;
use print_proc::{CupRecord, Journal};
use servo_runtime::hist::Hist;
use shm_schema::{control_mode, drop_flags, purpose, ControlState, DropReport, MotorCommand, StageTruth, ViewTruth};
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

/// One row of `estimate.csv`: a control state and the truth of the frame it was measured
/// on.
#[derive(Debug, Clone, Copy)]
pub struct TraceRow {
    state: ControlState,
    /// The frame's exposure and the true view (stage) position then, µm.
    truth: Option<(u64, [f64; 2])>,
}

impl TraceRow {
    pub fn new(state: &ControlState, truth: Option<&ViewTruth>) -> Self {
        Self {
            state: *state,
            truth: truth.map(|t| (t.t_exposure_ns, t.view_um)),
        }
    }
}

/// `estimate.csv`: per control state, its frame, mode, purpose and estimate (the
/// acceleration is the reference's, as print-proc extrapolates with it), and the true
/// view of that frame (empty when the frame's truth was not kept). The estimate is for the
/// state's time `t_ns`; `est_at_exposure` takes it back to the frame's exposure along the
/// estimated velocity, so `est − true` is (up to a constant offset between the job's and
/// the substrate's frames) the estimate's error.
pub fn write_trace(path: &Path, rows: &[TraceRow]) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let mut text = String::with_capacity(rows.len() * 120);
    text.push_str(
        "state_seq,frame_seq,t_ns,mode,purpose,locked,blind_frames,cup_row,cup_col,\
         est_x_um,est_y_um,vel_x_um_s,vel_y_um_s,acc_x_um_s2,acc_y_um_s2,t_exposure_ns,\
         est_at_exposure_x_um,est_at_exposure_y_um,true_x_um,true_y_um\n",
    );
    for r in rows {
        let s = &r.state;
        let _ = write!(
            text,
            "{},{},{},{},{},{},{},{},{},{:.3},{:.3},{:.1},{:.1},{:.0},{:.0}",
            s.seq,
            s.frame_seq,
            s.t_ns,
            control_mode::name(s.mode),
            s.purpose,
            s.locked,
            s.blind_frames,
            s.cup_row,
            s.cup_col,
            s.pos_um[0],
            s.pos_um[1],
            s.vel_um_s[0],
            s.vel_um_s[1],
            s.acc_um_s2[0],
            s.acc_um_s2[1],
        );
        match r.truth {
            Some((t_exp, view)) => {
                let dt = (t_exp as f64 - s.t_ns as f64) / 1e9;
                let _ = writeln!(
                    text,
                    ",{t_exp},{:.3},{:.3},{:.3},{:.3}",
                    s.pos_um[0] + s.vel_um_s[0] * dt,
                    s.pos_um[1] + s.vel_um_s[1] * dt,
                    view[0],
                    view[1]
                );
            }
            None => text.push_str(",,,,,\n"),
        }
    }
    std::fs::write(path, text)?;
    Ok(())
}

/// One row of `stage.csv`: a truth sample of the stage (sim-proc, every tick) or a command
/// control sent, in the order servo took them.
#[derive(Debug, Clone, Copy)]
pub enum StageRow {
    Truth(StageTruth),
    Command(MotorCommand),
}

/// `stage.csv`, in time order: `kind` T (truth: position, velocity and the force the drive
/// applied, its flags, the last command it had taken) or C (a command: its time and force).
pub fn write_stage(path: &Path, rows: &[StageRow]) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let t = |r: &StageRow| match r {
        StageRow::Truth(t) => t.t_ns,
        StageRow::Command(c) => c.t_ns,
    };
    let mut rows = rows.to_vec();
    rows.sort_by_key(t);
    let mut text = String::with_capacity(rows.len() * 100);
    text.push_str("kind,seq,t_ns,pos_x_um,pos_y_um,vel_x_um_s,vel_y_um_s,force_x_n,force_y_n,flags,last_command_seq\n");
    for r in &rows {
        let _ = match r {
            StageRow::Truth(t) => writeln!(
                text,
                "T,{},{},{:.3},{:.3},{:.1},{:.1},{:.4},{:.4},{},{}",
                t.seq,
                t.t_ns,
                t.pos_um[0],
                t.pos_um[1],
                t.vel_um_s[0],
                t.vel_um_s[1],
                t.force_n[0],
                t.force_n[1],
                t.flags,
                t.last_command_seq
            ),
            StageRow::Command(c) => writeln!(
                text,
                "C,{},{},,,,,{:.4},{:.4},{},",
                c.seq, c.t_ns, c.force_n[0], c.force_n[1], c.flags
            ),
        };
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
