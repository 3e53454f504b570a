//! When to fire each cup: the pure scheduler of print-proc.
//!
//! Each control state (one per frame) gives the estimated stage position, velocity and
//! acceleration at the last measured exposure. For the next cups of the job:
//!
//! - **the cup itself**: every frame in which vision measured it says where it is against
//!   the estimate (the stage position that centres it, p̂ + d, minus its nominal place);
//!   the running mean of that offset is added to the nominal target, so the substrate's
//!   deformation is followed cup by cup. A cup vision refused for a defect in at least half
//!   the frames that showed it is skipped as defective; one measured in fewer than
//!   `min_views` frames is not fired (no filled or unseen cup is ever printed).
//! - **the time**: on the fly, the time τ at which the predicted nozzle position crosses
//!   the cup along the motion (p̂ + v̂τ + ½âτ²), less the drop's flight time; at rest
//!   (point to point), one `lead` ahead once the estimate has settled within tolerance.
//! - **the checks**: control in servo mode and locked, the predicted miss at the crossing
//!   (across the motion) within `tolerance_um`, the fire at least `lead_ms` ahead when
//!   first scheduled. A scheduled fire is corrected with every new state until
//!   `correct_until_us` before its time, and cancelled if a check fails before then (one
//!   frame without centres keeps it, on the prediction). Within `correct_until_us` of its
//!   time a fire is at the printhead and stands whatever comes: that is the one way a
//!   drop leaves while control has just gone blind, at most 300 µs after the last good
//!   estimate.
//!
//! Cups the stage has passed without a fire stay open: control may come back over them
//! (it resumes the interrupted pass after a stop). Every cup left when the job ends is
//! skipped with the reason of its last failed check. Every decision goes to the journal
//! before it is sent.

use crate::journal::{CupRecord, Entry};
use control_proc::{Geometry, JobConfig, JobMode};
use serde::{Deserialize, Serialize};
use shm_schema::{control_mode, fire_flags, purpose, CentreSet, ControlState, CupState, FireCommand, FrameMode};
use std::collections::{HashMap, VecDeque};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PrintConfig {
    /// The drop's flight time from the nozzle to the substrate, µs (the printhead's data:
    /// nozzle gap over drop speed).
    pub flight_us: f64,
    /// A fire is first scheduled at least this far ahead, ms (one frame).
    pub lead_ms: f64,
    /// Cups whose crossing is predicted within this are scheduled, ms.
    pub horizon_ms: f64,
    /// Largest predicted miss at the fire, µm.
    pub tolerance_um: f64,
    /// Frames in which vision must have measured a cup before it is fired.
    pub min_views: u32,
    /// No correction later than this before the fire time, µs (the command must reach the
    /// printhead).
    pub correct_until_us: f64,
    /// Slower than this the stage is at rest (point to point), µm/s: well above the
    /// velocity estimate's noise at rest (≈ 0.2 mm/s), well below any pass.
    pub rest_speed_um_s: f64,
    /// A cup's measured place is the running mean of its last this many views.
    pub offset_frames: f64,
    /// A scheduled fire stands through this many frames in a row without centres (on the
    /// prediction); beyond, it is cancelled.
    pub blind_frames_kept: u16,
}

impl Default for PrintConfig {
    fn default() -> Self {
        Self {
            flight_us: 100.0,
            lead_ms: 1.0,
            horizon_ms: 30.0,
            tolerance_um: 2.0,
            min_views: 3,
            correct_until_us: 300.0,
            rest_speed_um_s: 1000.0,
            offset_frames: 8.0,
            blind_frames_kept: 1,
        }
    }
}

impl PrintConfig {
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !(ok(self.flight_us)
            && ok(self.lead_ms)
            && ok(self.horizon_ms)
            && ok(self.tolerance_um)
            && ok(self.correct_until_us)
            && ok(self.rest_speed_um_s))
        {
            return Err("print: times, tolerance and speed must be finite and ≥ 0".into());
        }
        if self.horizon_ms <= self.lead_ms {
            return Err("print.horizon_ms: must exceed lead_ms".into());
        }
        Ok(())
    }
}

/// `[print]` of the configuration, typed and checked.
pub fn config_of(table: &toml::Table) -> Result<PrintConfig, String> {
    let c = PrintConfig::deserialize(toml::Value::Table(table.clone())).map_err(|e| format!("print: {e}"))?;
    c.validate()?;
    Ok(c)
}

/// Why a cup is not printed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    Defective,
    NotMeasured,
    Blind,
    Unlocked,
    OutsideTolerance,
    TooLate,
    JobStopped,
    /// Fired before a restart without the fire on record: never fired again.
    UncertainAfterRestart,
    /// The stage passed it before it was planned (print-proc was down, or started late).
    Passed,
}

impl Reason {
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::Defective => "defective",
            Reason::NotMeasured => "not measured",
            Reason::Blind => "blind",
            Reason::Unlocked => "unlocked",
            Reason::OutsideTolerance => "outside tolerance",
            Reason::TooLate => "too late",
            Reason::JobStopped => "job stopped",
            Reason::UncertainAfterRestart => "uncertain after restart",
            Reason::Passed => "passed unplanned",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Status {
    Pending,
    Scheduled { t_fire_ns: u64, revision: u32 },
    Fired { t_fire_ns: u64 },
    Skipped,
}

#[derive(Debug, Clone)]
struct Cup {
    row: i32,
    col: i32,
    /// Index of its pass (on the fly) or its own index (point to point).
    pass: usize,
    status: Status,
    views: u32,
    defect_views: u32,
    /// Running mean of the cup's measured place against the nominal, µm.
    offset_sum: [f64; 2],
    last_reason: Reason,
    /// A check has failed for it at least once (then `last_reason` says which).
    tried: bool,
    skipped_for: Option<String>,
}

/// What the process does next, in order: journal entries before the fires they announce.
impl Cup {
    /// Its fire went off at `t_fire_ns`: so recorded.
    fn fired(&mut self, t_fire_ns: u64, out: &mut Vec<Action>) {
        self.status = Status::Fired { t_fire_ns };
        out.push(Action::Journal(Entry::Fired {
            fire_id: fire_id(self.row, self.col),
            row: self.row,
            col: self.col,
            t_fire_ns,
        }));
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    Journal(Entry),
    Fire(FireCommand),
}

/// The cups' outcome.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tally {
    pub total: usize,
    pub printed: usize,
    pub scheduled: usize,
    pub pending: usize,
    pub skipped: HashMap<String, usize>,
}

/// The fire id of cup (row, col): one per cup, so the printhead's own at-most-once per id
/// is at most once per cup.
pub fn fire_id(row: i32, col: i32) -> u64 {
    ((row as u32 as u64) << 32) | col as u32 as u64
}

fn is_defect_code(code: u8) -> bool {
    // vision_proc::message::rejection_code: size, shape, edge outliers, edge residual,
    // intensity, edge contrast, size anomaly. Cut by the border, duplicates and edges not
    // found are not the cup's fault.
    matches!(code, 2 | 3 | 6 | 7 | 8 | 10 | 11)
}

#[derive(Debug)]
pub struct Scheduler {
    cfg: PrintConfig,
    geometry: Geometry,
    mode: JobMode,
    cups: Vec<Cup>,
    index: HashMap<(i32, i32), usize>,
    pass_of_row: HashMap<i32, usize>,
    sets: VecDeque<CentreSet>,
    /// First cup (in job order) not yet resolved.
    first_open: usize,
    /// A cup was passed before any check since [`Self::requeue_rows`] last looked.
    requeue_changed: bool,
    current_pass: usize,
    /// The farthest pass control has been on.
    reached_pass: usize,
    finished: bool,
    /// The ROI's size, px (the frames the centres come from).
    frame_px: [u32; 2],
    /// The drive's watchdog plus control's command delay, ns (0: not known, no fire is
    /// ever taken as dropped); see [`Self::set_drive_watchdog`].
    watchdog_ns: u64,
    /// Control's last state's publication time, ns.
    last_published_ns: u64,
    /// Fires found dropped by the drive's fault (for the report).
    dropped_fires: usize,
}

impl Scheduler {
    /// The job's cups, resuming at `now_ns` from what the journal holds.
    ///
    /// A fire on record as scheduled (its firing not on record) that is still more than
    /// `correct_until_us` ahead is at the printhead as it was last sent: it is taken over,
    /// to be corrected (or cancelled in time) like one of this process's own, aimed at the
    /// cup's place it was timed for until this process has seen the cup itself. Left as
    /// sent, a fire timed at the start of a pass, its corrections cut off by a kill, landed
    /// 10.5 µm off. One nearer or past has gone or goes off as sent: the cup counts as
    /// fired (never fired again) and is skipped as uncertain. So does one more than the
    /// horizon ahead, which no fire is sent: a journal from another clock (the monotonic
    /// clock starts over at a boot).
    pub fn new(
        cfg: PrintConfig,
        geometry: Geometry,
        job: &JobConfig,
        records: &HashMap<(i32, i32), CupRecord>,
        now_ns: u64,
        out: &mut Vec<Action>,
    ) -> Self {
        let adopt_after_ns = now_ns + (cfg.correct_until_us * 1e3) as u64;
        let adopt_until_ns = now_ns + (cfg.horizon_ms * 1e6) as u64 + (cfg.lead_ms * 1e6) as u64;
        let mut cups = Vec::new();
        let mut pass_of_row = HashMap::new();
        for (p, (row, cols)) in job.passes().into_iter().enumerate() {
            pass_of_row.insert(row, p);
            for col in cols {
                let pass = match job.mode {
                    JobMode::OnTheFly => p,
                    JobMode::PointToPoint => cups.len(),
                };
                let mut cup = Cup {
                    row,
                    col,
                    pass,
                    status: Status::Pending,
                    views: 0,
                    defect_views: 0,
                    offset_sum: [0.0; 2],
                    last_reason: Reason::NotMeasured,
                    tried: false,
                    skipped_for: None,
                };
                match records.get(&(row, col)) {
                    Some(CupRecord::Fired { t_fire_ns, .. }) => cup.status = Status::Fired { t_fire_ns: *t_fire_ns },
                    Some(CupRecord::Skipped { reason }) => {
                        cup.status = Status::Skipped;
                        cup.skipped_for = Some(reason.clone());
                    }
                    Some(&CupRecord::Uncertain {
                        t_fire_ns,
                        revision,
                        offset_um,
                        ..
                    }) if t_fire_ns > adopt_after_ns && t_fire_ns <= adopt_until_ns => {
                        cup.status = Status::Scheduled { t_fire_ns, revision };
                        // Measured by the process that timed it: its place stands in for
                        // the views this one has not had (a journal without it leaves the
                        // cup unseen: the fire is cancelled in time and planned afresh).
                        if let Some(o) = offset_um {
                            cup.views = cfg.min_views;
                            cup.offset_sum = o;
                        }
                    }
                    Some(CupRecord::Uncertain { .. }) => {
                        cup.status = Status::Skipped;
                        cup.skipped_for = Some(Reason::UncertainAfterRestart.as_str().into());
                        out.push(Action::Journal(Entry::Skipped {
                            row,
                            col,
                            reason: Reason::UncertainAfterRestart.as_str().into(),
                        }));
                    }
                    None => {}
                }
                cups.push(cup);
            }
        }
        let index = cups.iter().enumerate().map(|(i, c)| ((c.row, c.col), i)).collect();
        let mut s = Self {
            cfg,
            geometry,
            mode: job.mode,
            cups,
            index,
            pass_of_row,
            sets: VecDeque::with_capacity(16),
            first_open: 0,
            requeue_changed: false,
            current_pass: 0,
            reached_pass: 0,
            finished: false,
            frame_px: [132, 45],
            watchdog_ns: 0,
            last_published_ns: 0,
            dropped_fires: 0,
        };
        s.advance_first_open();
        s
    }

    fn advance_first_open(&mut self) {
        while self.first_open < self.cups.len()
            && matches!(
                self.cups[self.first_open].status,
                Status::Fired { .. } | Status::Skipped
            )
        {
            self.first_open += 1;
        }
    }

    /// The drive brakes when no motor command comes for `watchdog_ns` (its watchdog, plus
    /// control's command delay: each control state goes out with a command), and its fault
    /// output disables the printhead until the next: the fires due after the trip never go
    /// off. Known, a gap that long between two control states makes those cups open again
    /// (their rows are passed again), instead of lost as `fired, no drop landed`.
    pub fn set_drive_watchdog(&mut self, watchdog_ns: u64) {
        self.watchdog_ns = watchdog_ns;
    }

    /// Fires found dropped by the drive's fault so far.
    pub fn dropped_fires(&self) -> usize {
        self.dropped_fires
    }

    /// Control's state `st` came after a gap in its commands longer than the drive's
    /// watchdog: the drive tripped at the last command plus the watchdog, and every fire
    /// due after that (the trip time plus a margin for the command's transport) was
    /// dropped by the disabled printhead. Fired cups among them are open again (on
    /// record), scheduled ones cancelled (the printhead's queue is empty anyway).
    fn fires_dropped_by_the_drive(&mut self, st: &ControlState, now_ns: u64, out: &mut Vec<Action>) {
        // Half a millisecond: the command's stamp against the state's, the transport.
        const MARGIN_NS: u64 = 500_000;
        let last = self.last_published_ns;
        self.last_published_ns = last.max(st.t_published_ns);
        if self.watchdog_ns == 0 || last == 0 || st.t_published_ns <= last + self.watchdog_ns + MARGIN_NS {
            return;
        }
        let trip_ns = last + self.watchdog_ns + MARGIN_NS;
        let mut first = None;
        for i in 0..self.cups.len() {
            let c = &mut self.cups[i];
            match c.status {
                Status::Fired { t_fire_ns } if t_fire_ns > trip_ns => {
                    c.status = Status::Pending;
                    c.tried = false;
                    c.last_reason = Reason::NotMeasured;
                    out.push(Action::Journal(Entry::Dropped {
                        fire_id: fire_id(c.row, c.col),
                        row: c.row,
                        col: c.col,
                    }));
                }
                Status::Scheduled { t_fire_ns, .. } if t_fire_ns > trip_ns => {
                    self.cancel(i, now_ns, Reason::NotMeasured, out);
                    self.cups[i].tried = false;
                }
                _ => continue,
            }
            self.dropped_fires += 1;
            first.get_or_insert(i);
        }
        if let Some(i) = first {
            self.first_open = self.first_open.min(i);
        }
    }

    /// The size of the frames the centres come from, px (default 132 × 45).
    pub fn set_frame_size(&mut self, width: u32, height: u32) {
        self.frame_px = [width, height];
    }

    /// A centre set: kept until the control state of its frame arrives.
    pub fn on_centres(&mut self, set: &CentreSet) {
        if self.sets.len() == 16 {
            self.sets.pop_front();
        }
        self.sets.push_back(*set);
    }

    /// What the frame `set` says about the job's cups, against the estimate `st` of the
    /// same exposure.
    fn observe(&mut self, set: &CentreSet, st: &ControlState) {
        let g = &self.geometry;
        for cup in set.cups() {
            let state = CupState::from_u8(cup.state);
            if state == Some(CupState::Filled) {
                continue;
            }
            let d = g.offset_um(set.sensor_px(cup.x_px, cup.y_px));
            let centred = [st.pos_um[0] + d[0], st.pos_um[1] + d[1]];
            let ((row, col), rem) = g.nearest_cup(g.substrate_of(centred));
            // Only cups clearly on a grid point (a blob between two is not a cup's view).
            if rem[0].abs() > 0.25 * g.pitch_um[0] || rem[1].abs() > 0.25 * g.pitch_um[1] {
                continue;
            }
            let Some(&i) = self.index.get(&(row, col)) else {
                continue;
            };
            // A refusal only says the cup is defective when the whole cup was in the frame
            // (one cut by the frame's edge is refused for that).
            let half = [
                0.5 * g.cup_size_um[0] / g.um_per_px + 1.5,
                0.5 * g.cup_size_um[1] / g.um_per_px + 1.5,
            ];
            let inside = f64::from(cup.x_px) >= half[0]
                && f64::from(cup.y_px) >= half[1]
                && f64::from(cup.x_px) <= f64::from(self.frame_px[0]) - 1.0 - half[0]
                && f64::from(cup.y_px) <= f64::from(self.frame_px[1]) - 1.0 - half[1];
            let c = &mut self.cups[i];
            match state {
                Some(CupState::Measured) => {
                    let nominal = g.stage_of(g.cup_um(row, col));
                    c.views += 1;
                    // A running mean over the last `offset_frames` views: the estimate's own
                    // error moves as cups enter and leave the frame, and the views nearest
                    // the fire share the fire's.
                    let w = 1.0 / f64::from(c.views).min(self.cfg.offset_frames.max(1.0));
                    c.offset_sum[0] += w * (centred[0] - nominal[0] - c.offset_sum[0]);
                    c.offset_sum[1] += w * (centred[1] - nominal[1] - c.offset_sum[1]);
                }
                Some(CupState::Rejected) if inside && is_defect_code(cup.reason) => c.defect_views += 1,
                _ => {}
            }
        }
    }

    /// A control state at `now_ns`: observe its frame, commit fires whose time has come,
    /// schedule, correct or cancel the next cups, skip the passed ones.
    pub fn on_state(&mut self, st: &ControlState, now_ns: u64, out: &mut Vec<Action>) {
        if self.finished {
            return;
        }
        // The substrate's rotation as control measures it.
        if st.angle_rad.is_finite() {
            self.geometry.angle_rad = f64::from(st.angle_rad);
        }
        if let Some(pos) = self.sets.iter().position(|s| s.seq == st.frame_seq) {
            let set = self.sets[pos];
            // Homing's full frames count cups from a provisional origin: not the job's.
            let servoing = !matches!(
                st.mode,
                control_mode::HOME | control_mode::CALIBRATE | control_mode::IDLE
            );
            if set.t_exposure_ns == st.t_ns && set.mode == FrameMode::Roi as u8 && servoing {
                self.observe(&set, st);
            }
            self.sets.drain(..=pos);
        }
        self.commit(now_ns, out);
        self.fires_dropped_by_the_drive(st, now_ns, out);
        // Where control is in the job.
        match st.purpose {
            // Control's pass, also when it goes back to one (resumed after a stop).
            purpose::PASS => {
                if let Some(&p) = self.pass_of_row.get(&st.target_row) {
                    self.current_pass = p;
                }
            }
            purpose::MOVE | purpose::DWELL => {
                if let Some(&i) = self.index.get(&(st.target_row, st.target_col)) {
                    self.current_pass = self.cups[i].pass;
                }
            }
            _ => {}
        }
        self.reached_pass = self.reached_pass.max(self.current_pass);
        if matches!(st.mode, control_mode::DONE | control_mode::FAULT) {
            self.finish(now_ns, Reason::JobStopped, out);
            return;
        }
        // Not yet at the job (calibrating, homing).
        if matches!(
            st.mode,
            control_mode::HOME | control_mode::CALIBRATE | control_mode::IDLE
        ) {
            return;
        }
        let horizon_ns = (self.cfg.horizon_ms * 1e6) as u64;
        let mut i = self.first_open;
        let mut looked = 0;
        while i < self.cups.len() && looked < 6 {
            match self.cups[i].status {
                // Behind control's pass: open, not planned (not counted either).
                Status::Pending if self.cups[i].pass < self.current_pass => self.passed(i),
                // The next cups ahead of the stage (those it has passed on its pass do
                // not take a place: after a restart they can be many).
                Status::Pending | Status::Scheduled { .. } => {
                    let ahead = self.plan_cup(i, st, now_ns, horizon_ns, out);
                    looked += usize::from(ahead);
                }
                _ => {}
            }
            i += 1;
        }
        self.advance_first_open();
    }

    /// Fires whose time has come are fired.
    fn commit(&mut self, now_ns: u64, out: &mut Vec<Action>) {
        for c in self.cups[self.first_open..].iter_mut() {
            if let Status::Scheduled { t_fire_ns, .. } = c.status {
                if t_fire_ns <= now_ns {
                    c.fired(t_fire_ns, out);
                }
            }
        }
        self.advance_first_open();
    }

    /// The stage passed cup `i` without its fire: it stays open for a later pass over it
    /// and keeps why it was not fired (passed before any check, it says so).
    fn passed(&mut self, i: usize) {
        let c = &mut self.cups[i];
        if !c.tried {
            c.tried = true;
            c.last_reason = Reason::Passed;
            self.requeue_changed = true;
        }
    }

    /// The rows with cups the stage passed before any check (print-proc was down, or not
    /// yet running), when they have changed since the last call: control passes over them
    /// again at the end of the job.
    pub fn requeue_rows(&mut self) -> Option<Vec<i32>> {
        if !std::mem::take(&mut self.requeue_changed) {
            return None;
        }
        let mut rows: Vec<i32> = self.cups[self.first_open..]
            .iter()
            .filter(|c| c.status == Status::Pending && c.last_reason == Reason::Passed)
            .map(|c| c.row)
            .collect();
        rows.sort_unstable();
        rows.dedup();
        Some(rows)
    }

    fn skip(&mut self, i: usize, reason: Reason, out: &mut Vec<Action>) {
        let c = &mut self.cups[i];
        c.status = Status::Skipped;
        c.skipped_for = Some(reason.as_str().into());
        out.push(Action::Journal(Entry::Skipped {
            row: c.row,
            col: c.col,
            reason: reason.as_str().into(),
        }));
    }

    fn cancel(&mut self, i: usize, now_ns: u64, reason: Reason, out: &mut Vec<Action>) {
        let c = &mut self.cups[i];
        let Status::Scheduled { t_fire_ns, revision } = c.status else {
            return;
        };
        c.status = Status::Pending;
        c.last_reason = reason;
        let id = fire_id(c.row, c.col);
        // The cancel goes out before it is on record: a crash between the two leaves the
        // fire on record as scheduled (never fired again), never a cup on record as free
        // whose fire is still at the printhead.
        out.push(Action::Fire(FireCommand {
            fire_id: id,
            t_fire_ns,
            t_sent_ns: now_ns,
            row: c.row,
            col: c.col,
            flags: fire_flags::CANCEL,
            revision: revision + 1,
            reserved: 0.0,
        }));
        out.push(Action::Journal(Entry::Cancelled {
            fire_id: id,
            row: c.row,
            col: c.col,
        }));
    }

    /// Cup `i`'s scheduled fire, if any, is cancelled; the cup keeps why it was last
    /// refused (a withdrawal is not a failed check).
    fn withdraw(&mut self, i: usize, now_ns: u64, out: &mut Vec<Action>) {
        let reason = self.cups[i].last_reason;
        self.cancel(i, now_ns, reason, out);
    }

    /// Schedules (or corrects, a later `revision`) cup `i`'s fire at `t_fire_ns`: on
    /// record before it is sent.
    fn schedule(&mut self, i: usize, t_fire_ns: u64, revision: u32, now_ns: u64, out: &mut Vec<Action>) {
        let c = &mut self.cups[i];
        c.status = Status::Scheduled { t_fire_ns, revision };
        let fire_id = fire_id(c.row, c.col);
        out.push(Action::Journal(Entry::Scheduled {
            fire_id,
            row: c.row,
            col: c.col,
            t_fire_ns,
            offset_um: Some(c.offset_sum),
        }));
        out.push(Action::Fire(FireCommand {
            fire_id,
            t_fire_ns,
            t_sent_ns: now_ns,
            row: c.row,
            col: c.col,
            flags: 0,
            revision,
            reserved: 0.0,
        }));
    }

    /// Schedules, corrects, withdraws or refuses cup `i`'s fire on state `st`. False when
    /// the cup is behind the stage (passed), true when it is still ahead.
    fn plan_cup(&mut self, i: usize, st: &ControlState, now_ns: u64, horizon_ns: u64, out: &mut Vec<Action>) -> bool {
        let cfg = self.cfg;
        let g = self.geometry;
        let (row, col, pass) = (self.cups[i].row, self.cups[i].col, self.cups[i].pass);
        let correct_until = (cfg.correct_until_us * 1e3) as u64;
        // A scheduled fire this close to its time stands.
        if let Status::Scheduled { t_fire_ns, .. } = self.cups[i].status {
            if t_fire_ns <= now_ns + correct_until {
                return true;
            }
        }
        // Passed cups: an earlier pass (or point-to-point cup) than control's. They stay
        // open: control may come back over them (a pass resumed after a stop).
        if pass < self.current_pass && !matches!(self.cups[i].status, Status::Scheduled { .. }) {
            self.passed(i);
            return false;
        }
        // Behind the stage on its own pass (whatever the mode): passed, unless its fire is
        // already on its way.
        {
            let c = &self.cups[i];
            let speed = st.vel_um_s[0].hypot(st.vel_um_s[1]);
            let on_its_pass = st.purpose == purpose::PASS && self.pass_of_row.get(&st.target_row) == Some(&pass);
            if on_its_pass && speed >= cfg.rest_speed_um_s && !matches!(c.status, Status::Scheduled { .. }) {
                let nominal = g.nozzle_stage_of(g.cup_um(row, col));
                let target = [nominal[0] + c.offset_sum[0], nominal[1] + c.offset_sum[1]];
                let along =
                    ((target[0] - st.pos_um[0]) * st.vel_um_s[0] + (target[1] - st.pos_um[1]) * st.vel_um_s[1]) / speed;
                if along < 0.0 {
                    self.passed(i);
                    return false;
                }
            }
        }
        let fail = |s: &mut Self, reason: Reason, out: &mut Vec<Action>| {
            s.cups[i].last_reason = reason;
            s.cups[i].tried = true;
            s.cancel(i, now_ns, reason, out);
            true
        };
        let c = &self.cups[i];
        if c.defect_views >= 2 && c.defect_views >= c.views {
            let was_scheduled = matches!(c.status, Status::Scheduled { .. });
            fail(self, Reason::Defective, out);
            if !was_scheduled {
                self.skip(i, Reason::Defective, out);
            }
            return true;
        }
        if st.mode == control_mode::BLIND
            && st.blind_frames <= cfg.blind_frames_kept
            && matches!(c.status, Status::Scheduled { .. })
        {
            // One frame without centres: the fire stands on the prediction (cancelled it
            // could not be scheduled again a frame ahead).
            return true;
        }
        if st.mode != control_mode::SERVO {
            let reason = match st.mode {
                control_mode::BLIND => Reason::Blind,
                control_mode::IDLE => Reason::NotMeasured,
                _ => Reason::JobStopped,
            };
            return fail(self, reason, out);
        }
        if st.locked == 0 {
            return fail(self, Reason::Unlocked, out);
        }
        if c.views < cfg.min_views {
            return fail(self, Reason::NotMeasured, out);
        }
        // The target: the nozzle over the cup as measured.
        let nominal = g.nozzle_stage_of(g.cup_um(row, col));
        let target = [nominal[0] + c.offset_sum[0], nominal[1] + c.offset_sum[1]];
        let p = st.pos_um;
        let v = st.vel_um_s;
        let a = st.acc_um_s2;
        let speed = v[0].hypot(v[1]);
        let flight_ns = (cfg.flight_us * 1e3) as u64;
        let lead_ns = (cfg.lead_ms * 1e6) as u64;
        let t_fire = if speed < cfg.rest_speed_um_s {
            // At rest: only point to point, and only while dwelling at this cup.
            if !(self.mode == JobMode::PointToPoint
                && st.purpose == purpose::DWELL
                && st.target_row == row
                && st.target_col == col)
            {
                return fail(self, Reason::OutsideTolerance, out);
            }
            let miss = (target[0] - p[0]).hypot(target[1] - p[1]);
            if miss > cfg.tolerance_um {
                return fail(self, Reason::OutsideTolerance, out);
            }
            match self.cups[i].status {
                Status::Scheduled { t_fire_ns, .. } => t_fire_ns,
                _ => now_ns + lead_ns,
            }
        } else {
            // Crossing time along the motion, by Newton on the predicted path.
            let u = [v[0] / speed, v[1] / speed];
            let along = |tau: f64| {
                let q = [
                    p[0] + v[0] * tau + 0.5 * a[0] * tau * tau,
                    p[1] + v[1] * tau + 0.5 * a[1] * tau * tau,
                ];
                ((target[0] - q[0]) * u[0] + (target[1] - q[1]) * u[1], q)
            };
            let s_lin = (target[0] - p[0]) * u[0] + (target[1] - p[1]) * u[1];
            if s_lin < 0.0 {
                // Behind the stage: a fire still due later than `correct_until` was timed
                // on a path the stage did not take, and is withdrawn; the cup is passed.
                self.withdraw(i, now_ns, out);
                let row_pass = self.pass_of_row.get(&st.target_row).copied();
                if st.purpose == purpose::PASS && row_pass == Some(pass) {
                    self.passed(i);
                }
                return false;
            }
            let tau_lin = s_lin / speed;
            let mut tau = tau_lin;
            for _ in 0..3 {
                let (s, _) = along(tau);
                let vel = [v[0] + a[0] * tau, v[1] + a[1] * tau];
                let rate = vel[0] * u[0] + vel[1] * u[1];
                if rate.abs() < 1e-6 {
                    break;
                }
                tau += s / rate;
            }
            // The acceleration only refines the linear crossing (the root near it).
            if !(tau.is_finite() && (tau - tau_lin).abs() <= 0.5 * tau_lin + 1e-3) {
                tau = tau_lin;
            }
            let (_, q) = along(tau);
            let miss = (target[0] - q[0]).hypot(target[1] - q[1]);
            let t_cross = st.t_ns as f64 + tau * 1e9;
            if !(t_cross > now_ns as f64 && t_cross < (now_ns + horizon_ns) as f64) {
                // Not within the horizon yet (or its time has just passed: the state is
                // older than now). A fire scheduled on an earlier prediction no longer
                // holds: a wrong estimate (a turn's acceleration, a frame after a
                // take-over) put a far cup within the horizon, tens of ms early, and the
                // next states put it beyond. Withdrawn, it is scheduled again once in the
                // horizon.
                self.withdraw(i, now_ns, out);
                return true;
            }
            // On a pass, or at the end of the turn into one (the predicted path, with the
            // reference's acceleration, must then cross the cup within tolerance too; only
            // a fire already scheduled is corrected there, below).
            if miss > cfg.tolerance_um || !matches!(st.purpose, purpose::PASS | purpose::TURN | purpose::APPROACH) {
                return fail(self, Reason::OutsideTolerance, out);
            }
            (t_cross as u64).saturating_sub(flight_ns)
        };
        match self.cups[i].status {
            Status::Scheduled { t_fire_ns, revision } => {
                if t_fire <= now_ns + correct_until {
                    // The correction would come too late to reach the printhead: the fire
                    // stands rather than go off at a fresh time, if it still lands within
                    // tolerance; else it is withdrawn (it is still due later than
                    // `correct_until`, so the cancel is in time).
                    let off_um = (t_fire_ns as f64 - t_fire as f64).abs() * 1e-9 * speed;
                    if off_um > cfg.tolerance_um {
                        return fail(self, Reason::TooLate, out);
                    }
                    return true;
                }
                if t_fire != t_fire_ns {
                    self.schedule(i, t_fire, revision + 1, now_ns, out);
                }
            }
            Status::Pending => {
                // First scheduled only on the pass, on its constant-velocity prediction: a
                // fire goes to the printhead up to the horizon ahead, and if print-proc dies
                // it goes off as sent. Timed on a turn's accelerating prediction, two fires
                // sent just before a kill landed 73 and 230 µm off. (The run-up before a
                // pass's first cup leaves ample time.) Corrections go on in the turn.
                // Nor on a pass while the prediction still accelerates more than the
                // tolerance by the crossing: a pass's first state still carried the
                // turn's acceleration, put three cups within the horizon 25–45 ms early,
                // and with print-proc killed then they landed 16, 58 and 121 µm off.
                let tau_s = (t_fire + flight_ns).saturating_sub(st.t_ns) as f64 * 1e-9;
                let bend_um = 0.5 * a[0].hypot(a[1]) * tau_s * tau_s;
                if speed >= cfg.rest_speed_um_s && (st.purpose != purpose::PASS || bend_um > cfg.tolerance_um) {
                    return true;
                }
                if t_fire < now_ns + lead_ns {
                    self.cups[i].last_reason = Reason::TooLate;
                    self.cups[i].tried = true;
                    return true;
                }
                self.schedule(i, t_fire, 0, now_ns, out);
            }
            _ => {}
        }
        true
    }

    /// The job is over at `now_ns`: fires whose time has come are fired, scheduled ones
    /// still ahead are cancelled, and every open cup is skipped.
    pub fn finish(&mut self, now_ns: u64, reason: Reason, out: &mut Vec<Action>) {
        if self.finished {
            return;
        }
        self.commit(now_ns, out);
        for i in self.first_open..self.cups.len() {
            match self.cups[i].status {
                // A fire this close to its time is at the printhead and goes off: a
                // cancel would come too late, so it is on record as fired.
                Status::Scheduled { t_fire_ns, .. }
                    if t_fire_ns <= now_ns + (self.cfg.correct_until_us * 1e3) as u64 =>
                {
                    self.cups[i].fired(t_fire_ns, out)
                }
                Status::Scheduled { .. } => {
                    self.cancel(i, now_ns, reason, out);
                    self.skip(i, reason, out);
                }
                Status::Pending => {
                    // A cup of a pass control reached, tried and refused, keeps why it
                    // was not fired; the rest were not reached.
                    let r = if self.cups[i].tried && self.cups[i].pass <= self.reached_pass {
                        self.cups[i].last_reason
                    } else {
                        reason
                    };
                    self.skip(i, r, out);
                }
                _ => {}
            }
        }
        self.finished = true;
        self.first_open = self.cups.len();
    }

    /// Every cup fired or skipped.
    pub fn done(&self) -> bool {
        self.first_open >= self.cups.len()
    }

    pub fn tally(&self) -> Tally {
        let mut t = Tally {
            total: self.cups.len(),
            ..Tally::default()
        };
        for c in &self.cups {
            match c.status {
                Status::Fired { .. } => t.printed += 1,
                Status::Scheduled { .. } => t.scheduled += 1,
                Status::Pending => t.pending += 1,
                Status::Skipped => {
                    let r = c.skipped_for.clone().unwrap_or_else(|| "unknown".into());
                    *t.skipped.entry(r).or_insert(0) += 1;
                }
            }
        }
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::CupCentre;

    /// A pass along row 0 at 20 mm/s, one frame per ms (160 frames, cups 0–11): the frame's centres (the cups
    /// within the ROI at their nominal places) and control's state for it.
    fn pass(s: &mut Scheduler, records_fired: &[(i32, i32)]) -> Vec<FireCommand> {
        pass_with(s, records_fired, |_, _| true).0
    }

    /// `pass`, with each frame's state changed by `edit` (frame index, state) first, and
    /// the frame left out where it says false (print-proc down); also the fires that went
    /// off, (row, col, time), as the journal has them.
    fn pass_with(
        s: &mut Scheduler,
        records_fired: &[(i32, i32)],
        edit: impl Fn(u64, &mut ControlState) -> bool,
    ) -> (Vec<FireCommand>, Vec<(i32, i32, u64)>) {
        let g = Geometry::default();
        let mut fired = Vec::new();
        let mut fires = Vec::new();
        let v = 20_000.0;
        let mut out = Vec::new();
        for k in 0..160u64 {
            let t = 1_000_000_000 + k * 1_000_000;
            let x = -100.0 + v * (k as f64 * 1e-3);
            let mut set = CentreSet {
                seq: k + 1,
                t_exposure_ns: t,
                offset_x: 263,
                offset_y: 224,
                ..CentreSet::default()
            };
            for col in 0..12 {
                for row in 0..2 {
                    let c = g.cup_um(row, col);
                    let d = [c[0] - x, c[1]];
                    let px = [d[0] / 6.0 + 329.0 - 263.0, d[1] / 6.0 + 246.0 - 224.0];
                    if px[0] > 19.0 && px[0] < 112.0 {
                        set.push(CupCentre {
                            x_px: px[0] as f32,
                            y_px: px[1] as f32,
                            state: CupState::Measured as u8,
                            ..CupCentre::default()
                        });
                    }
                }
            }
            let mut st = ControlState {
                frame_seq: k + 1,
                t_ns: t,
                pos_um: [x, 0.0],
                vel_um_s: [v, 0.0],
                mode: control_mode::SERVO,
                locked: 1,
                purpose: purpose::PASS,
                target_row: 0,
                ..ControlState::default()
            };
            if !edit(k, &mut st) {
                continue;
            }
            s.on_centres(&set);
            out.clear();
            s.on_state(&st, t + 150_000, &mut out);
            for a in &out {
                match a {
                    Action::Fire(f) => {
                        assert!(!records_fired.contains(&(f.row, f.col)), "fired a cup the journal has");
                        fires.push(*f);
                    }
                    Action::Journal(Entry::Fired {
                        row, col, t_fire_ns, ..
                    }) => fired.push((*row, *col, *t_fire_ns)),
                    _ => {}
                }
            }
        }
        (fires, fired)
    }

    /// Cup (0, col)'s crossing in `pass` by a nozzle `nozzle_x` µm from the view's
    /// centre, less the drop's flight, ns.
    fn fire_time_of(col: i32, nozzle_x: f64) -> f64 {
        1e9 + (f64::from(col) * 264.0 - nozzle_x + 100.0) / 20_000.0 * 1e9 - 100_000.0
    }

    #[test]
    fn a_fire_timed_on_a_path_the_stage_did_not_take_is_withdrawn_not_left_standing() {
        // One state with a wrong estimate (velocity across the rows, acceleration bending
        // the path) predicts the nozzle over cup 0 in 10 ms; the stage, at cruising speed
        // along the row, takes 42 ms. The next states put the cup beyond the horizon until
        // after the early fire's time: that fire must not stand. (On the machine: a
        // restarted print-proc scheduled a cup from such a state in a turn, 2.5 pitches
        // off; fires are now first scheduled only on a pass, but an estimate can be wrong
        // there too, for a frame after a take-over.)
        let job = JobConfig {
            rows: [0, 0],
            cols: [0, 5],
            ..JobConfig::default()
        };
        // The nozzle 800 µm behind the view: cups are seen long before their fire.
        let nozzle_x = -800.0;
        let geometry = Geometry {
            nozzle_um: [nozzle_x, 0.0],
            ..Geometry::default()
        };
        // (the state's purpose, whether the wrong estimate accelerates)
        for (wrong_on, accelerating) in [(purpose::PASS, false), (purpose::PASS, true), (purpose::TURN, true)] {
            let mut s = Scheduler::new(
                PrintConfig::default(),
                geometry,
                &job,
                &HashMap::new(),
                0,
                &mut Vec::new(),
            );
            let wrong = |k: u64, st: &mut ControlState| {
                if k == 3 {
                    let tau: f64 = 10e-3;
                    let d = [-nozzle_x - st.pos_um[0], 0.0];
                    if accelerating {
                        let v = [st.vel_um_s[0], 2.0 * st.vel_um_s[0]];
                        st.vel_um_s = v;
                        st.acc_um_s2 = [
                            2.0 * (d[0] - v[0] * tau) / (tau * tau),
                            2.0 * (d[1] - v[1] * tau) / (tau * tau),
                        ];
                    } else {
                        st.vel_um_s = [d[0] / tau, 0.0];
                    }
                    st.purpose = wrong_on;
                }
                true
            };
            let (fires, fired) = pass_with(&mut s, &[], wrong);
            let early = fires.iter().any(|f| {
                f.flags & fire_flags::CANCEL == 0 && (f.t_fire_ns as f64) < fire_time_of(f.col, nozzle_x) - 30e6
            });
            if !accelerating {
                // It did schedule cup 0 more than a horizon early (the case under test).
                assert!(early, "no early fire: the test does not reach the case: {fires:?}");
            } else {
                // Nothing is first scheduled on an accelerating prediction (in a turn, or
                // a pass's first state still carrying the turn's acceleration): a fire sent
                // there goes off as sent if print-proc dies.
                assert!(
                    !early,
                    "a fire first scheduled on an acceleration ({wrong_on}): {fires:?}"
                );
            }
            for col in 0..6 {
                let shots: Vec<_> = fired.iter().filter(|f| f.1 == col).collect();
                assert_eq!(shots.len(), 1, "cup (0, {col}): {shots:?}");
                let want = fire_time_of(col, nozzle_x);
                assert!(
                    (shots[0].2 as f64 - want).abs() < 1_000.0,
                    "cup (0, {col}) fired at {} for {want}",
                    shots[0].2
                );
            }
        }
    }

    #[test]
    fn a_restart_takes_over_a_fire_still_ahead_and_leaves_one_gone_off_as_fired() {
        // The journal of a print-proc killed 50 ms into the pass: cup 5's fire sent 0.3 ms
        // late (6 µm) and corrected three times, 21 ms ahead; cup 4's 8 ms ahead, from a
        // journal that did not keep the cup's place; cup 2's due 19 ms ago; cup 9's 10 s
        // ahead (a journal from another clock).
        let job = JobConfig {
            rows: [0, 0],
            cols: [0, 11],
            ..JobConfig::default()
        };
        let now = 1_000_000_000 + 50_000_000;
        let uncertain = |col: i32, t_fire_ns: u64, revision: u32, offset_um: Option<[f64; 2]>| {
            (
                (0, col),
                CupRecord::Uncertain {
                    fire_id: fire_id(0, col),
                    t_fire_ns,
                    revision,
                    offset_um,
                },
            )
        };
        let records = HashMap::from([
            uncertain(5, fire_time_of(5, 0.0) as u64 + 300_000, 3, Some([0.0; 2])),
            uncertain(4, fire_time_of(4, 0.0) as u64 + 300_000, 1, None),
            uncertain(2, fire_time_of(2, 0.0) as u64, 0, Some([0.0; 2])),
            uncertain(9, now + 10_000_000_000, 0, Some([0.0; 2])),
        ]);
        let mut out = Vec::new();
        let mut s = Scheduler::new(
            PrintConfig::default(),
            Geometry::default(),
            &job,
            &records,
            now,
            &mut out,
        );
        let skipped = |col: i32| {
            out.iter()
                .any(|a| matches!(a, Action::Journal(Entry::Skipped { col: c, .. }) if *c == col))
        };
        assert!(skipped(2) && skipped(9) && !skipped(4) && !skipped(5), "{out:?}");
        let (fires, fired) = pass_with(&mut s, &[(0, 2), (0, 9)], |k, _| k >= 50);
        // Each taken over: its first command under its own id at a later revision than
        // the one at the printhead (an older one is ignored there). Cup 5, whose place the
        // journal kept, is corrected; cup 4 is cancelled in time (this process has not
        // seen it) and scheduled afresh once seen. Each fired once, on time.
        for (col, rev, cancel) in [(5, 4, false), (4, 2, true)] {
            let cmds: Vec<_> = fires.iter().filter(|f| f.col == col).collect();
            assert!(!cmds.is_empty(), "cup {col} left as sent: {fires:?}");
            assert_eq!(cmds[0].fire_id, fire_id(0, col));
            assert!(cmds[0].revision >= rev, "{cmds:?}");
            assert_eq!(cmds[0].flags & fire_flags::CANCEL != 0, cancel, "{cmds:?}");
            let shots: Vec<_> = fired.iter().filter(|f| f.1 == col).collect();
            assert_eq!(shots.len(), 1, "{fired:?}");
            let want = fire_time_of(col, 0.0);
            assert!((shots[0].2 as f64 - want).abs() < 1_000.0, "{:?} for {want}", shots[0]);
        }
        assert!(!fired.iter().any(|f| f.1 == 2 || f.1 == 9), "{fired:?}");
    }

    #[test]
    fn after_a_restart_the_cups_passed_on_the_current_pass_do_not_hide_the_next_ones() {
        // print-proc comes back after the stage has passed cups 0–6 of the pass: those are
        // open (for a later pass) and must not fill the window of cups planned ahead.
        let job = JobConfig {
            rows: [0, 0],
            cols: [0, 11],
            ..JobConfig::default()
        };
        let mut s = Scheduler::new(
            PrintConfig::default(),
            Geometry::default(),
            &job,
            &HashMap::new(),
            0,
            &mut Vec::new(),
        );
        let (_, fired) = pass_with(&mut s, &[], |k, _| k >= 90);
        for col in 0..12 {
            let n = fired.iter().filter(|f| f.1 == col).count();
            assert_eq!(n, usize::from(col >= 7), "cup (0, {col}) fired {n} times: {fired:?}");
        }
        for f in &fired {
            let want = fire_time_of(f.1, 0.0);
            assert!((f.2 as f64 - want).abs() < 1_000.0, "{f:?} for {want}");
        }
        assert_eq!(s.tally().pending, 7, "{:?}", s.tally());
    }

    #[test]
    fn a_blind_controller_gets_no_fire_and_a_passed_cup_is_skipped_with_the_reason() {
        let job = JobConfig {
            rows: [0, 0],
            cols: [0, 3],
            ..JobConfig::default()
        };
        let mut out = Vec::new();
        let mut s = Scheduler::new(
            PrintConfig::default(),
            Geometry::default(),
            &job,
            &HashMap::new(),
            0,
            &mut out,
        );
        s.finish(1, Reason::JobStopped, &mut out);
        assert_eq!(s.tally().skipped.get("job stopped"), Some(&4));
        // Blind all along a pass: nothing fired, each cup skipped as blind.
        let mut s = Scheduler::new(
            PrintConfig::default(),
            Geometry::default(),
            &job,
            &HashMap::new(),
            0,
            &mut out,
        );
        let g = Geometry::default();
        let _ = g;
        for k in 0..120u64 {
            let t = 1_000_000_000 + k * 1_000_000;
            let x = -100.0 + 20.0 * k as f64;
            let st = ControlState {
                t_ns: t,
                pos_um: [x, 0.0],
                vel_um_s: [20_000.0, 0.0],
                mode: control_mode::BLIND,
                locked: 1,
                purpose: purpose::PASS,
                target_row: 0,
                ..ControlState::default()
            };
            out.clear();
            s.on_state(&st, t + 150_000, &mut out);
            assert!(!out
                .iter()
                .any(|a| matches!(a, Action::Fire(f) if f.flags & fire_flags::CANCEL == 0)));
        }
        // Passed, the cups stay open for a later pass; at the end they are skipped as blind.
        assert_eq!(s.tally().pending, 4, "{:?}", s.tally());
        out.clear();
        s.finish(2_000_000_000, Reason::JobStopped, &mut out);
        assert_eq!(s.tally().skipped.get("blind"), Some(&4), "{:?}", s.tally());
    }

    #[test]
    fn cups_passed_blind_are_printed_when_control_comes_back_over_their_pass() {
        let job = JobConfig {
            rows: [0, 1],
            cols: [0, 3],
            ..JobConfig::default()
        };
        let mut out = Vec::new();
        let mut s = Scheduler::new(
            PrintConfig::default(),
            Geometry::default(),
            &job,
            &HashMap::new(),
            0,
            &mut out,
        );
        // Row 0 blind, then control on row 1's pass (it went on after a stop) ...
        for (k, row) in [(0u64, 0), (1, 1)] {
            let t = 1_000_000_000 + k * 1_000_000;
            let st = ControlState {
                t_ns: t,
                pos_um: [-100.0, 0.0],
                vel_um_s: [20_000.0, 0.0],
                mode: control_mode::BLIND,
                locked: 1,
                purpose: purpose::PASS,
                target_row: row,
                ..ControlState::default()
            };
            s.on_state(&st, t + 150_000, &mut out);
        }
        assert_eq!(s.tally().pending, 8);
        // ... and back over row 0, measured: all four are fired.
        let fires = pass(&mut s, &[]);
        for col in 0..4 {
            assert!(
                fires
                    .iter()
                    .any(|f| f.row == 0 && f.col == col && f.flags & fire_flags::CANCEL == 0),
                "cup (0, {col}) not fired on the second pass"
            );
        }
        assert_eq!(s.tally().printed, 4, "{:?}", s.tally());
    }
}
