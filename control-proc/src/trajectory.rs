//! Trajectories through the job's cups, planned in substrate coordinates and turned into
//! stage axes by the substrate's rotation.
//!
//! A trajectory is a list of segments; each gives every axis a polynomial over its own
//! duration (quintic moves with zero jerk at both ends are jerk-limited and have
//! continuous acceleration; a pass along a row is linear), continued at its end velocity
//! until the segment ends.
//!
//! - **On the fly**: per row a pass at constant speed from a run-up before the first cup
//!   (speed × settle time, shortened where the turnaround would leave the substrate) to a
//!   quarter pitch after the last, the rows in boustrophedon order; between rows a
//!   turnaround reverses x at the acceleration limit while y steps to the next row within
//!   the first half of it, so y has settled when the next pass reaches its first cup (where
//!   the substrate's edge leaves no room, the run-up is shortened, then the step takes more
//!   of the turn).
//! - **Point to point**: a rest-to-rest quintic to each cup, then a dwell.

use crate::geometry::Geometry;
use crate::job::{JobConfig, JobMode};
use thiserror::Error;

/// Reference of both axes: position µm, velocity µm/s, acceleration µm/s².
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Reference {
    pub pos_um: [f64; 2],
    pub vel_um_s: [f64; 2],
    pub acc_um_s2: [f64; 2],
}

/// One axis of a segment: p(τ) = Σ c_i τ^i for τ ≤ dur, then linear.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Piece {
    dur_s: f64,
    c: [f64; 6],
}

impl Piece {
    fn eval(&self, t: f64) -> (f64, f64, f64) {
        let tau = t.clamp(0.0, self.dur_s);
        let c = &self.c;
        let p = c[0] + tau * (c[1] + tau * (c[2] + tau * (c[3] + tau * (c[4] + tau * c[5]))));
        let v = c[1] + tau * (2.0 * c[2] + tau * (3.0 * c[3] + tau * (4.0 * c[4] + tau * 5.0 * c[5])));
        let a = 2.0 * c[2] + tau * (6.0 * c[3] + tau * (12.0 * c[4] + tau * 20.0 * c[5]));
        if t > self.dur_s {
            (p + v * (t - self.dur_s), v, 0.0)
        } else {
            (p, v, a)
        }
    }

    /// Quintic from (p0, v0, 0) to (p1, v1, 0) over `dur` (dur > 0).
    fn quintic(p0: f64, v0: f64, p1: f64, v1: f64, dur: f64) -> Self {
        let t = dur;
        let dp = p1 - p0 - v0 * t;
        let dv = v1 - v0;
        // Solve for c3, c4, c5 with a0 = a1 = 0.
        let c3 = (10.0 * dp - 4.0 * dv * t) / t.powi(3);
        let c4 = (-15.0 * dp + 7.0 * dv * t) / t.powi(4);
        let c5 = (6.0 * dp - 3.0 * dv * t) / t.powi(5);
        Self {
            dur_s: dur,
            c: [p0, v0, 0.0, c3, c4, c5],
        }
    }

    fn line(p0: f64, v: f64, dur: f64) -> Self {
        Self {
            dur_s: dur,
            c: [p0, v, 0.0, 0.0, 0.0, 0.0],
        }
    }

    fn peak_accel(&self) -> f64 {
        (0..=64)
            .map(|i| self.eval(self.dur_s * i as f64 / 64.0).2.abs())
            .fold(0.0, f64::max)
    }
}

/// What a segment is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Purpose {
    /// From the start to the job.
    Approach,
    /// A constant-velocity pass along `row`.
    Pass { row: i32 },
    /// Between two passes.
    Turn,
    /// Point to point: a move to cup (row, col).
    Move { row: i32, col: i32 },
    /// Point to point: resting at cup (row, col).
    Dwell { row: i32, col: i32 },
    /// Stopped at the end.
    End,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub t0_s: f64,
    pub dur_s: f64,
    pub purpose: Purpose,
    /// The index in [`Trajectory::passes`] of the pass this segment is on or leads to
    /// (the passes' count after the last).
    pub pass: usize,
    axes: [Piece; 2],
}

#[derive(Debug, Error, PartialEq)]
pub enum PlanError {
    #[error("the trajectory leaves the substrate: {what} at substrate ({x:.0}, {y:.0}) µm")]
    OffSubstrate { what: &'static str, x: f64, y: f64 },
    #[error("the job has no cups")]
    Empty,
}

/// The planned motion, substrate coordinates, times from the trajectory's start.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub segments: Vec<Segment>,
    /// The rows it passes, with their cups in order (point to point: the cups it visits).
    pub passes: Vec<(i32, Vec<i32>)>,
    mode: JobMode,
    geometry: Geometry,
}

/// Shortest duration ≥ `min` for which the quintic of every axis stays within its
/// acceleration limit `a_max[axis]`.
fn quintic_duration(from: [(f64, f64); 2], to: [(f64, f64); 2], a_max: [f64; 2], min: f64) -> f64 {
    let ok =
        |d: f64| (0..2).all(|i| Piece::quintic(from[i].0, from[i].1, to[i].0, to[i].1, d).peak_accel() <= a_max[i]);
    let mut hi = min.max(1e-3);
    while !ok(hi) {
        hi *= 1.5;
        if hi > 60.0 {
            return hi;
        }
    }
    let mut lo = min.max(1e-4);
    if ok(lo) {
        return lo;
    }
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if ok(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

impl Trajectory {
    /// Plans `job` from `start` (substrate µm, at rest). On the fly, the run-up before a
    /// row's first cup is the speed times `settle_ms`; where that would take a turnaround
    /// off the substrate (the first and last columns), the run-up is shortened step by step
    /// down to a quarter pitch.
    pub fn plan(job: &JobConfig, geometry: &Geometry, start_um: [f64; 2]) -> Result<Self, PlanError> {
        Self::plan_limited(job, geometry, start_um, [job.accel_m_s2; 2])
    }

    /// [`plan`](Self::plan) with an acceleration limit per axis (substrate x, y), m/s²,
    /// each at most `job.accel_m_s2`: the drive's force over the moving mass allows less
    /// on the heavier axis.
    pub fn plan_limited(
        job: &JobConfig,
        geometry: &Geometry,
        start_um: [f64; 2],
        accel_m_s2: [f64; 2],
    ) -> Result<Self, PlanError> {
        Self::plan_passes(job, geometry, start_um, accel_m_s2, job.passes())
    }

    /// [`plan_limited`](Self::plan_limited) over `passes` (rows with their cups in order,
    /// as [`JobConfig::passes`] gives them, or the rest of a job after a stop).
    pub fn plan_passes(
        job: &JobConfig,
        geometry: &Geometry,
        start_um: [f64; 2],
        accel_m_s2: [f64; 2],
        passes: Vec<(i32, Vec<i32>)>,
    ) -> Result<Self, PlanError> {
        let a_max = accel_m_s2.map(|a| a.min(job.accel_m_s2) * 1e6);
        let v = job.speed_mm_s * 1e3;
        let quarter = 0.25 * geometry.pitch_um[0];
        let mut run_up = (v * job.settle_ms * 1e-3).max(quarter);
        // Then, if a turnaround still leaves the substrate, the row step takes more of
        // the turn (a shorter turn overshoots less; y then settles over the run-up).
        let mut y_share = 0.5;
        loop {
            match Self::plan_with(job, geometry, start_um, run_up, a_max, y_share, &passes) {
                Err(PlanError::OffSubstrate { .. }) if run_up > quarter && job.mode == JobMode::OnTheFly => {
                    run_up = (run_up * 0.8).max(quarter);
                }
                Err(PlanError::OffSubstrate { .. }) if y_share < 1.0 && job.mode == JobMode::OnTheFly => {
                    y_share = (y_share + 0.25).min(1.0);
                }
                other => return other,
            }
        }
    }

    fn plan_with(
        job: &JobConfig,
        geometry: &Geometry,
        start_um: [f64; 2],
        run_up: f64,
        a_max: [f64; 2],
        y_share: f64,
        passes: &[(i32, Vec<i32>)],
    ) -> Result<Self, PlanError> {
        if passes.is_empty() || passes.iter().any(|(_, c)| c.is_empty()) {
            return Err(PlanError::Empty);
        }
        let g = geometry;
        // The view positions that put the nozzle over cup (row, col).
        let nozzle = g.to_substrate_axes(g.nozzle_um);
        let aim = |row: i32, col: i32| {
            let c = g.cup_um(row, col);
            [c[0] - nozzle[0], c[1] - nozzle[1]]
        };
        let v = job.speed_mm_s * 1e3;
        let mut segs: Vec<Segment> = Vec::new();
        let mut t = 0.0;
        let push = |segs: &mut Vec<Segment>, t: &mut f64, dur: f64, purpose: Purpose, axes: [Piece; 2]| {
            segs.push(Segment {
                t0_s: *t,
                dur_s: dur,
                purpose,
                pass: 0,
                axes,
            });
            *t += dur;
        };
        let mut at = [(start_um[0], 0.0), (start_um[1], 0.0)];
        match job.mode {
            JobMode::OnTheFly => {
                // The run-out after a row's last cup: a quarter pitch, the turnaround
                // does the rest.
                let run_out = 0.25 * g.pitch_um[0];
                for (i, (row, cols)) in passes.iter().enumerate() {
                    let dir = if cols.len() > 1 && cols[cols.len() - 1] < cols[0] {
                        -1.0
                    } else if cols.len() > 1 || i % 2 == 0 {
                        1.0
                    } else {
                        -1.0
                    };
                    let y = aim(*row, 0)[1];
                    let xa = aim(*row, cols[0])[0] - dir * run_up;
                    let xb = aim(*row, cols[cols.len() - 1])[0] + dir * run_out;
                    if i == 0 {
                        // From rest to rest behind the pass's start (at half the
                        // acceleration: the first move, before the disturbance estimate
                        // knows the machine), a settle, then the run-up's acceleration.
                        // A quintic from rest to speed v over d peaks at 1.875·v/d and
                        // covers v·d/2.
                        let d_acc = (1.875 * v / a_max[0]).max(1e-3);
                        let x0 = xa - dir * v * d_acc * 0.5;
                        let mut d = quintic_duration(at, [(x0, 0.0), (y, 0.0)], a_max.map(|a| 0.5 * a), 2e-3);
                        // The speed limit (a rest-to-rest quintic peaks at 1.875 × the
                        // mean): unlimited, the way back after a stop ran at up to
                        // 150 mm/s, and a stop from there for lost centres, driven on the
                        // prediction, ended half a pitch off (the cups ambiguous: `lock
                        // lost`, chaos seed 4).
                        let dist = (x0 - at[0].0).hypot(y - at[1].0);
                        d = d.max(1.875 * dist / (job.approach_mm_s * 1e3));
                        let axes = [
                            Piece::quintic(at[0].0, 0.0, x0, 0.0, d),
                            Piece::quintic(at[1].0, 0.0, y, 0.0, d),
                        ];
                        push(&mut segs, &mut t, d, Purpose::Approach, axes);
                        let hold = job.settle_ms * 1e-3;
                        push(
                            &mut segs,
                            &mut t,
                            hold,
                            Purpose::Approach,
                            [Piece::line(x0, 0.0, hold), Piece::line(y, 0.0, hold)],
                        );
                        push(
                            &mut segs,
                            &mut t,
                            d_acc,
                            Purpose::Approach,
                            [Piece::quintic(x0, 0.0, xa, dir * v, d_acc), Piece::line(y, 0.0, d_acc)],
                        );
                    } else {
                        // x reverses at the limit; y steps within the first half of the
                        // turn, so it settles over the rest and the run-up.
                        let dx = quintic_duration([at[0], (0.0, 0.0)], [(xa, dir * v), (0.0, 0.0)], a_max, 2e-3);
                        let dy = quintic_duration([(0.0, 0.0), (at[1].0, 0.0)], [(0.0, 0.0), (y, 0.0)], a_max, 1e-3);
                        let d = dx.max(dy / y_share);
                        let axes = [
                            Piece::quintic(at[0].0, at[0].1, xa, dir * v, d),
                            Piece::quintic(at[1].0, 0.0, y, 0.0, d * y_share),
                        ];
                        push(&mut segs, &mut t, d, Purpose::Turn, axes);
                    }
                    let dur = (xb - xa).abs() / v;
                    push(
                        &mut segs,
                        &mut t,
                        dur,
                        Purpose::Pass { row: *row },
                        [Piece::line(xa, dir * v, dur), Piece::line(y, 0.0, dur)],
                    );
                    at = [(xb, dir * v), (y, 0.0)];
                }
                // Stop after the last pass.
                let stop = at[0].0 + at[0].1 * 0.5 * (at[0].1.abs() / a_max[0]) * 1.9;
                let d = quintic_duration(at, [(stop, 0.0), (at[1].0, 0.0)], a_max, 2e-3);
                push(
                    &mut segs,
                    &mut t,
                    d,
                    Purpose::End,
                    [
                        Piece::quintic(at[0].0, at[0].1, stop, 0.0, d),
                        Piece::line(at[1].0, 0.0, d),
                    ],
                );
            }
            JobMode::PointToPoint => {
                for (row, cols) in passes {
                    for &col in cols {
                        let c = aim(*row, col);
                        let to = [(c[0], 0.0), (c[1], 0.0)];
                        let mut d = quintic_duration(at, to, a_max, 2e-3);
                        // The speed limit: a rest-to-rest quintic peaks at 1.875 × the mean.
                        let dist = (c[0] - at[0].0).hypot(c[1] - at[1].0);
                        d = d.max(1.875 * dist / v);
                        let axes = [
                            Piece::quintic(at[0].0, 0.0, c[0], 0.0, d),
                            Piece::quintic(at[1].0, 0.0, c[1], 0.0, d),
                        ];
                        push(&mut segs, &mut t, d, Purpose::Move { row: *row, col }, axes);
                        let dwell = job.dwell_ms * 1e-3;
                        push(
                            &mut segs,
                            &mut t,
                            dwell,
                            Purpose::Dwell { row: *row, col },
                            [Piece::line(c[0], 0.0, dwell), Piece::line(c[1], 0.0, dwell)],
                        );
                        at = to;
                    }
                }
                push(
                    &mut segs,
                    &mut t,
                    0.01,
                    Purpose::End,
                    [Piece::line(at[0].0, 0.0, 0.01), Piece::line(at[1].0, 0.0, 0.01)],
                );
            }
        }
        // Each segment's pass: on the fly the one it is on or turns into; point to point
        // the row of the cup it moves to or rests at.
        let mut k = 0;
        for seg in &mut segs {
            match seg.purpose {
                Purpose::Pass { .. } => {
                    seg.pass = k;
                    k += 1;
                }
                Purpose::Move { row, .. } | Purpose::Dwell { row, .. } => {
                    seg.pass = passes.iter().position(|(r, _)| *r == row).unwrap_or(0);
                }
                Purpose::End => seg.pass = passes.len(),
                Purpose::Approach | Purpose::Turn => seg.pass = k,
            }
        }
        let traj = Self {
            passes: passes.to_vec(),
            mode: job.mode,
            segments: segs,
            geometry: *g,
        };
        traj.check_limits(job)?;
        Ok(traj)
    }

    /// The view must stay where the camera sees cups: no farther beyond the substrate's
    /// outer cups than leaves a whole column or row of them in the ROI.
    fn check_limits(&self, job: &JobConfig) -> Result<(), PlanError> {
        let g = &self.geometry;
        // 20 µm inside what the ROI allows: room for the tracking error of a turnaround.
        let [lo, hi] = g.view_margin_um().map(|s| s.map(|m| (m - 20.0).max(0.0)));
        let max = g.cup_um(job.substrate_cups[0] - 1, job.substrate_cups[1] - 1);
        // The approach starts where the stage is, which may be beyond the limit already (a
        // stop's overshoot beyond a turnaround, re-locked there): from there it moves in,
        // and may go as far out as it starts. (Refused, the job ended on `the job does not
        // fit the substrate` after such a stop.)
        let p0 = self.substrate_reference(0.0).1.pos_um;
        let out_lo = [(-lo[0] - p0[0]).max(0.0), (-lo[1] - p0[1]).max(0.0)];
        let out_hi = [(p0[0] - max[0] - hi[0]).max(0.0), (p0[1] - max[1] - hi[1]).max(0.0)];
        let mut t = 0.0;
        while t <= self.duration_s() {
            let (seg, r) = self.substrate_reference(t);
            let p = r.pos_um;
            let (slo, shi) = match seg.purpose {
                Purpose::Approach => (out_lo, out_hi),
                _ => ([0.0; 2], [0.0; 2]),
            };
            if p[0] < -lo[0] - slo[0]
                || p[1] < -lo[1] - slo[1]
                || p[0] > max[0] + hi[0] + shi[0]
                || p[1] > max[1] + hi[1] + shi[1]
            {
                let what = match seg.purpose {
                    Purpose::Approach => "the approach",
                    Purpose::Pass { .. } => "a pass",
                    Purpose::Turn => "a turnaround",
                    Purpose::Move { .. } | Purpose::Dwell { .. } => "a move",
                    Purpose::End => "the final stop",
                };
                return Err(PlanError::OffSubstrate { what, x: p[0], y: p[1] });
            }
            t += 5e-4;
        }
        Ok(())
    }

    /// What is left of the job from segment `seg` on: on the fly its pass and the ones
    /// after (the pass again from its start: the cups already printed are not fired
    /// twice); point to point from the cup it moves to or rests at.
    pub fn remaining_from(&self, seg: usize) -> Vec<(i32, Vec<i32>)> {
        let Some(s) = self.segments.get(seg) else {
            return Vec::new();
        };
        let mut rest: Vec<(i32, Vec<i32>)> = self.passes.iter().skip(s.pass).cloned().collect();
        if let (JobMode::PointToPoint, Purpose::Move { col, .. } | Purpose::Dwell { col, .. }, Some(first)) =
            (self.mode, s.purpose, rest.first_mut())
        {
            if let Some(i) = first.1.iter().position(|c| *c == col) {
                first.1.drain(..i);
            }
        }
        rest
    }

    pub fn duration_s(&self) -> f64 {
        self.segments.last().map_or(0.0, |s| s.t0_s + s.dur_s)
    }

    /// The index of the segment at `t_s` (clamped to the trajectory).
    pub fn segment_index_at(&self, t_s: f64) -> usize {
        let i = self.segments.partition_point(|s| s.t0_s <= t_s).saturating_sub(1);
        i.min(self.segments.len() - 1)
    }

    /// The segment at `t_s` (clamped to the trajectory).
    pub fn segment_at(&self, t_s: f64) -> &Segment {
        &self.segments[self.segment_index_at(t_s)]
    }

    /// The reference in substrate coordinates.
    pub fn substrate_reference(&self, t_s: f64) -> (&Segment, Reference) {
        let seg = self.segment_at(t_s);
        let local = (t_s - seg.t0_s).clamp(0.0, seg.dur_s);
        let x = seg.axes[0].eval(local);
        let y = seg.axes[1].eval(local);
        (
            seg,
            Reference {
                pos_um: [x.0, y.0],
                vel_um_s: [x.1, y.1],
                acc_um_s2: [x.2, y.2],
            },
        )
    }

    /// The reference in stage axes.
    pub fn reference(&self, t_s: f64) -> (&Segment, Reference) {
        let (seg, r) = self.substrate_reference(t_s);
        let g = &self.geometry;
        (
            seg,
            Reference {
                pos_um: g.stage_of(r.pos_um),
                vel_um_s: g.stage_of(r.vel_um_s),
                acc_um_s2: g.stage_of(r.acc_um_s2),
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn continuous(t: &Trajectory) {
        let mut last = t.substrate_reference(0.0).1;
        let dt = 1e-5;
        let mut time = dt;
        while time < t.duration_s() {
            let r = t.substrate_reference(time).1;
            for i in 0..2 {
                assert!((r.pos_um[i] - last.pos_um[i]).abs() < 1.0, "position jumps at {time}");
                assert!(
                    (r.vel_um_s[i] - last.vel_um_s[i]).abs() < 500.0,
                    "velocity jumps at {time}"
                );
            }
            last = r;
            time += dt;
        }
    }

    #[test]
    fn on_the_fly_passes_cross_every_cup_at_speed() {
        let job = JobConfig::default();
        let g = Geometry::default();
        let t = Trajectory::plan(&job, &g, [0.0, 0.0]).expect("plan");
        continuous(&t);
        let passes: Vec<_> = t
            .segments
            .iter()
            .filter(|s| matches!(s.purpose, Purpose::Pass { .. }))
            .collect();
        assert_eq!(passes.len(), 10);
        for s in passes {
            let Purpose::Pass { row } = s.purpose else {
                unreachable!()
            };
            let r = t.substrate_reference(s.t0_s + 0.5 * s.dur_s).1;
            assert!((r.vel_um_s[0].abs() - 20_000.0).abs() < 1e-6);
            assert!((r.pos_um[1] - row as f64 * 90.0).abs() < 1e-9);
            assert_eq!(r.vel_um_s[1], 0.0);
        }
        // Accelerations within the limit (sampled), and a stop at the end.
        let mut time = 0.0;
        while time < t.duration_s() {
            let r = t.substrate_reference(time).1;
            let a = job.accel_m_s2 * 1e6 * 1.01;
            assert!(r.acc_um_s2[0].abs() <= a && r.acc_um_s2[1].abs() <= a);
            time += 1e-4;
        }
        let end = t.substrate_reference(t.duration_s()).1;
        assert!(end.vel_um_s[0].abs() < 1e-6);
    }

    #[test]
    fn point_to_point_rests_at_each_cup() {
        let job = JobConfig {
            mode: JobMode::PointToPoint,
            rows: [2, 3],
            cols: [4, 6],
            ..JobConfig::default()
        };
        let g = Geometry {
            angle_rad: 0.01,
            ..Geometry::default()
        };
        let t = Trajectory::plan(&job, &g, [100.0, 100.0]).expect("plan");
        continuous(&t);
        let dwells: Vec<_> = t
            .segments
            .iter()
            .filter(|s| matches!(s.purpose, Purpose::Dwell { .. }))
            .collect();
        assert_eq!(dwells.len(), 6);
        for s in dwells {
            let Purpose::Dwell { row, col } = s.purpose else {
                unreachable!()
            };
            let r = t.reference(s.t0_s + 0.5 * s.dur_s).1;
            let want = g.stage_of(g.cup_um(row, col));
            assert!((r.pos_um[0] - want[0]).abs() < 1e-9 && (r.pos_um[1] - want[1]).abs() < 1e-9);
        }
    }

    #[test]
    fn a_job_that_would_leave_the_substrate_is_refused() {
        let job = JobConfig {
            speed_mm_s: 200.0,
            accel_m_s2: 1.0,
            ..JobConfig::default()
        };
        assert!(matches!(
            Trajectory::plan(&job, &Geometry::default(), [0.0, 0.0]),
            Err(PlanError::OffSubstrate { .. })
        ));
    }
}
