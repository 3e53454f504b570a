//! How far the prediction can have gone from the stage since the last reading.
//!
//! Between readings the estimate runs on the model: the force commanded, the modelled
//! friction, and the disturbance as estimated at the last reading. What the model has
//! wrong acts as an unknown force, and the prediction drifts from the stage by its double
//! integral. The unknown force on an axis, `t` after the reading, is bounded by
//!
//! - at the reading, the lag of the disturbance estimate: `lag_ms` times the rate it was
//!   moving at then (a friction reversal at a turn, a mass error showing as an
//!   acceleration changes), and at least `force_n`;
//! - growing since at `rate_gain` times the rate the estimate moved at over the last
//!   `window_ms` of readings (cogging along the magnets, friction changing along the
//!   guides; a turn's friction reversal in the window counts as such a rate too);
//! - plus a fraction of the change of commanded force since the reading (`fraction`: the
//!   mass and force constant are known to a few per cent; a stop's braking, the drive's
//!   brake).
//!
//! An axis parked at rest (no force, friction holds it) drifts only by the speed it may
//! still have had, which friction takes out.
//!
//! The bound decides whether the count can be trusted when the readings come back: a
//! count one pitch from the reading is ruled out only if the prediction cannot have gone
//! that far (`count::candidates`).

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriftConfig {
    /// The unknown force at a reading is at least this, N ...
    pub force_n: [f64; 2],
    /// ... and at least the disturbance estimate's rate then (its mean over the last
    /// `rate_ms` against the `rate_ms` before) times this, ms ...
    pub lag_ms: f64,
    pub rate_ms: f64,
    /// ... and grows at this many times the estimate's rate over the last `window_ms` of
    /// readings (its last third against its first) ...
    pub rate_gain: f64,
    pub window_ms: f64,
    /// ... plus this fraction of the change of commanded force since the reading.
    pub fraction: f64,
    /// The speed error of the estimate at a reading, µm/s.
    pub velocity_um_s: f64,
}

impl Default for DriftConfig {
    fn default() -> Self {
        Self {
            force_n: [0.05, 0.05],
            lag_ms: 10.0,
            rate_gain: 2.0,
            window_ms: 100.0,
            rate_ms: 10.0,
            fraction: 0.1,
            velocity_um_s: 100.0,
        }
    }
}

impl DriftConfig {
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(self.force_n.iter().all(|f| ok(*f))
            && ok(self.lag_ms)
            && ok(self.rate_gain)
            && ok(self.fraction)
            && ok(self.velocity_um_s)
            && pos(self.window_ms)
            && pos(self.rate_ms))
        {
            return Err("control.drift: force_n, lag_ms, rate_gain, fraction, velocity_um_s must be ≥ 0, window_ms and rate_ms > 0".into());
        }
        Ok(())
    }
}

/// The bound, per axis, since the last reading.
#[derive(Debug, Clone, PartialEq)]
pub struct Drift {
    cfg: DriftConfig,
    mass_kg: [f64; 2],
    /// Sliding friction's deceleration of a parked axis, µm/s².
    friction_um_s2: [f64; 2],
    /// The last reading, and the bound's last update.
    t_read_ns: u64,
    t_ns: u64,
    pos_um: [f64; 2],
    vel_um_s: [f64; 2],
    /// The commanded force at the last reading, N.
    force_at_reading: [f64; 2],
    /// The disturbance estimated at recent readings: (t_ns, N per axis).
    disturbance: VecDeque<(u64, [f64; 2])>,
    /// The unknown force at the last reading, N, and its growth since, N/s.
    unknown_n: [f64; 2],
    growth_n_s: [f64; 2],
    /// Per axis: readings count from here (`forget`), with this unknown force until they
    /// give it again.
    since_ns: [u64; 2],
    forgot_n: [f64; 2],
    /// The stopping distance's share is in since the last reading (`braked`).
    braking: bool,
    /// Measured or restarted at least once.
    started: bool,
}

impl Drift {
    pub fn new(cfg: DriftConfig, mass_kg: [f64; 2], coulomb_n: [f64; 2]) -> Self {
        Self {
            cfg,
            mass_kg,
            friction_um_s2: std::array::from_fn(|i| 0.8 * coulomb_n[i] / mass_kg[i] * 1e6),
            t_read_ns: 0,
            t_ns: 0,
            pos_um: [0.0; 2],
            vel_um_s: [cfg.velocity_um_s; 2],
            force_at_reading: [0.0; 2],
            disturbance: VecDeque::new(),
            unknown_n: cfg.force_n,
            growth_n_s: [0.0; 2],
            since_ns: [0; 2],
            forgot_n: [0.0; 2],
            braking: false,
            started: false,
        }
    }

    /// A reading at `t_ns`, with the disturbance estimated there and the force commanded
    /// (N): the prediction is where the stage is.
    pub fn measured(&mut self, t_ns: u64, disturbance_n: [f64; 2], force_n: [f64; 2]) {
        // From the exposure (a step may have taken the bound past it already).
        self.start_at(t_ns, force_n);
        if disturbance_n.iter().all(|d| d.is_finite()) {
            self.disturbance.push_back((t_ns, disturbance_n));
        }
        let window_ns = (self.cfg.window_ms * 1e6) as u64;
        while self
            .disturbance
            .front()
            .is_some_and(|(t, _)| t_ns.saturating_sub(*t) > window_ns)
        {
            self.disturbance.pop_front();
        }
        // The estimate's rates per axis, from means over blocks of readings (one
        // reading's estimate is noisy): now, the last `rate_ms` against the `rate_ms`
        // before (halves of what there is, with less); over the window, its last third
        // against its first. An axis whose estimate was dropped (`forget`) counts from
        // then, with the unknown force given there until it has `rate_ms` twice over.
        let rate_ns = (self.cfg.rate_ms * 1e6) as u64;
        let end = t_ns + 1;
        for i in 0..2 {
            let from = self.since_ns[i];
            let block = |a: u64, b: u64| -> Option<(f64, f64)> {
                let (mut n, mut t, mut d) = (0.0, 0.0, 0.0);
                for (tk, dk) in self.disturbance.iter().filter(|(tk, _)| *tk >= a.max(from) && *tk < b) {
                    n += 1.0;
                    t += *tk as f64;
                    d += dk[i];
                }
                (n > 0.0).then(|| (t / n, d / n))
            };
            let rate = |a: Option<(f64, f64)>, b: Option<(f64, f64)>| match (a, b) {
                (Some(a), Some(b)) if b.0 > a.0 => (b.1 - a.1).abs() / ((b.0 - a.0) * 1e-9),
                _ => 0.0,
            };
            let first = self.disturbance.iter().find(|(tk, _)| *tk >= from).map_or(end, |f| f.0);
            let span = end - first.min(end);
            let w = rate_ns.min(span / 2);
            let now = if w >= 2_000_000 {
                rate(block(end - 2 * w, end - w), block(end - w, end))
            } else {
                0.0
            };
            let third = span / 3;
            let trend = if third >= rate_ns / 2 {
                rate(block(first, first + third), block(end - third, end))
            } else {
                0.0
            };
            let fresh = if span < 2 * rate_ns { self.forgot_n[i] } else { 0.0 };
            self.unknown_n[i] = self.cfg.force_n[i].max(self.cfg.lag_ms * 1e-3 * now).max(fresh);
            self.growth_n_s[i] = self.cfg.rate_gain * trend;
        }
    }

    /// The bound starts over at `t_ns` (a reading, or a restart), the force then `force_n`.
    fn start_at(&mut self, t_ns: u64, force_n: [f64; 2]) {
        self.t_ns = t_ns;
        self.t_read_ns = t_ns;
        self.started = true;
        self.braking = false;
        self.pos_um = [0.0; 2];
        self.vel_um_s = [self.cfg.velocity_um_s; 2];
        self.force_at_reading = force_n;
    }

    /// Axis `axis`'s disturbance estimate was dropped at `t_ns` (its reaction to static
    /// friction, gone once the axis slides): its history before counts no more, and until
    /// readings give it again the unknown force is `unknown_n`.
    pub fn forget(&mut self, axis: usize, t_ns: u64, unknown_n: f64) {
        self.since_ns[axis] = t_ns;
        self.forgot_n[axis] = unknown_n;
        self.unknown_n[axis] = self.unknown_n[axis].max(unknown_n);
    }

    /// Axis `axis` was parked with the estimate moving at `speed_um_s` (its velocity is
    /// set to zero there): the stage may still have that speed, for friction to take out.
    pub fn parked(&mut self, axis: usize, speed_um_s: f64) {
        self.vel_um_s[axis] += speed_um_s.abs();
    }

    /// Starts over without a history (a controller taking over, a new estimator): until
    /// readings give the disturbance's behaviour again, `unknown_n` stands for it.
    pub fn restart(&mut self, t_ns: u64, force_n: [f64; 2], unknown_n: [f64; 2]) {
        self.disturbance.clear();
        self.since_ns = [t_ns; 2];
        self.start_at(t_ns, force_n);
        self.unknown_n = std::array::from_fn(|i| unknown_n[i].max(self.cfg.force_n[i]));
        self.forgot_n = self.unknown_n;
        self.growth_n_s = [0.0; 2];
    }

    /// The drive braked from the last update to `t_ns` (its watchdog: no command came),
    /// at `decel_um_s2` per axis (its brake and friction), from the estimated `speed_um_s`:
    /// the estimate brakes on the model, the stage with the drive, so their stops differ
    /// by up to `fraction` of the stopping distance (counted once per stretch), and the
    /// speed the estimate may have had wrong slides out at the brake's deceleration.
    pub fn braked(&mut self, t_ns: u64, decel_um_s2: [f64; 2], speed_um_s: [f64; 2]) {
        if t_ns <= self.t_ns || !self.started {
            self.t_ns = self.t_ns.max(t_ns);
            return;
        }
        let dt = (t_ns - self.t_ns) as f64 * 1e-9;
        for i in 0..2 {
            let a = decel_um_s2[i].max(1.0);
            if !self.braking {
                self.pos_um[i] += self.cfg.fraction * speed_um_s[i] * speed_um_s[i] / (2.0 * a);
            }
            let v = self.vel_um_s[i];
            let t = dt.min(v / a);
            self.pos_um[i] += v * t - 0.5 * a * t * t;
            self.vel_um_s[i] = (v - a * dt).max(0.0);
        }
        self.braking = true;
        self.t_ns = t_ns;
    }

    /// The axes ran from the last update to `t_ns` with forces `force_n` (as commanded),
    /// each parked or not.
    pub fn advance(&mut self, t_ns: u64, force_n: [f64; 2], parked: [bool; 2]) {
        if !self.started {
            // Not started (homing runs before the job's first reading): from here.
            self.started = true;
            self.t_ns = t_ns;
            self.t_read_ns = t_ns;
            return;
        }
        // In steps of a millisecond (the unknown force grows with time), at most a
        // thousand of them.
        let step_ns = (t_ns.saturating_sub(self.t_ns) / 1000).max(1_000_000);
        while self.t_ns < t_ns {
            let next = t_ns.min(self.t_ns + step_ns);
            let dt = (next - self.t_ns) as f64 * 1e-9;
            let since = (next - self.t_read_ns) as f64 * 1e-9;
            for i in 0..2 {
                if parked[i] {
                    // Friction takes the speed it may have out: it slides v²/2a at most.
                    let v = self.vel_um_s[i];
                    let a = self.friction_um_s2[i];
                    let t = dt.min(v / a);
                    self.pos_um[i] += v * t - 0.5 * a * t * t;
                    self.vel_um_s[i] = (v - a * dt).max(0.0);
                } else {
                    let f = self.unknown_n[i]
                        + self.growth_n_s[i] * since
                        + self.cfg.fraction * (force_n[i] - self.force_at_reading[i]).abs();
                    let a = f / self.mass_kg[i] * 1e6;
                    self.pos_um[i] += self.vel_um_s[i] * dt + 0.5 * a * dt * dt;
                    self.vel_um_s[i] += a * dt;
                }
            }
            self.t_ns = next;
        }
    }

    /// How far the prediction can be from the stage, per axis, µm (as of the last update).
    pub fn bound_um(&self) -> [f64; 2] {
        self.pos_um
    }

    /// The unknown force assumed at the last reading (N) and its growth since (N/s).
    pub fn unknown(&self) -> ([f64; 2], [f64; 2]) {
        (self.unknown_n, self.growth_n_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drift() -> Drift {
        Drift::new(DriftConfig::default(), [2.0, 3.5], [1.5, 2.0])
    }

    /// 100 readings a millisecond apart, the disturbance on x from `d`.
    fn pass(d: impl Fn(u64) -> f64) -> Drift {
        let mut v = drift();
        for k in 0..100u64 {
            v.measured(k * 1_000_000, [d(k), 0.0], [1.5, 0.0]);
        }
        v
    }

    #[test]
    fn on_a_steady_pass_the_floor_and_the_speed_error_bound_it() {
        let mut d = pass(|_| 1.0);
        d.advance(149_000_000, [1.5, 0.0], [false; 2]);
        // 0.05 N on 2 kg over 50 ms: 15.6 µm, and 5 µm of the speed error.
        let b = d.bound_um()[0];
        assert!(
            (b - (0.5 * 0.025e6 * 0.05f64.powi(2) + 100.0 * 0.05)).abs() < 0.1,
            "{b}"
        );
        // A reading starts it over.
        d.measured(150_000_000, [1.0, 0.0], [1.5, 0.0]);
        assert_eq!(d.bound_um(), [0.0; 2]);
    }

    #[test]
    fn a_disturbance_still_moving_bounds_it_far_wider() {
        // Cogging: the estimate moving by 2 N/s; the unknown force grows at 4 N/s (the
        // lag, 0.02 N, is within the floor).
        let steady = {
            let mut d = pass(|_| 1.0);
            d.advance(149_000_000, [1.5, 0.0], [false; 2]);
            d.bound_um()[0]
        };
        let mut d = pass(|k| 1.0 + 0.002 * k as f64);
        d.advance(149_000_000, [1.5, 0.0], [false; 2]);
        let (f0, g) = d.unknown();
        assert!((g[0] - 4.0).abs() < 1e-6 && f0[0] == 0.05, "{f0:?} {g:?}");
        assert!(d.bound_um()[0] > steady + 5.0, "{:?} {steady}", d.bound_um());
        // Just after a turn, the estimate converging on a reversed friction at 100 N/s:
        // a lag of 1 N, which alone moves the prediction by 312 µm in 50 ms.
        let mut t = pass(|k| if k < 90 { -1.5 } else { 1.5 - 0.1 * (99 - k) as f64 });
        t.advance(149_000_000, [1.5, 0.0], [false; 2]);
        assert!(t.bound_um()[0] > 312.0, "{:?}", t.bound_um());
    }

    #[test]
    fn a_change_of_force_adds_a_tenth_of_itself() {
        let mut d = pass(|_| 1.0);
        let mut e = d.clone();
        d.advance(109_000_000, [1.5, 0.0], [false; 2]);
        e.advance(109_000_000, [-8.5, 0.0], [false; 2]);
        // 1 N more on 2 kg over 10 ms: 25 µm.
        let extra = e.bound_um()[0] - d.bound_um()[0];
        assert!((extra - 25.0).abs() < 0.1, "{extra}");
    }

    #[test]
    fn braked_the_stops_differ_by_a_tenth_of_the_stopping_distance() {
        let mut d = drift();
        d.measured(0, [0.0; 2], [0.0; 2]);
        // From 50 mm/s at 5.75 m/s² (217 µm to stop); the other axis at rest.
        d.braked(100_000_000, [5.75e6, 5.57e6], [50_000.0, 0.0]);
        let b = d.bound_um();
        let expect = 0.1 * 50_000f64.powi(2) / (2.0 * 5.75e6) + 100f64.powi(2) / (2.0 * 5.75e6);
        assert!((b[0] - expect).abs() < 0.01, "{b:?} {expect}");
        assert!(b[1] < 0.01, "{b:?}");
        // Once per stretch.
        d.braked(200_000_000, [5.75e6, 5.57e6], [50_000.0, 0.0]);
        assert!((d.bound_um()[0] - expect).abs() < 0.01);
    }

    #[test]
    fn a_restart_keeps_its_unknown_force_until_readings_give_it() {
        let mut d = drift();
        d.restart(0, [0.0; 2], [3.0, 4.0]);
        for k in 1..=10u64 {
            d.measured(k * 1_000_000, [0.0; 2], [0.0; 2]);
        }
        assert_eq!(d.unknown().0, [3.0, 4.0]);
        for k in 11..=30u64 {
            d.measured(k * 1_000_000, [0.0; 2], [0.0; 2]);
        }
        assert_eq!(d.unknown().0, [0.05, 0.05]);
    }

    #[test]
    fn a_bound_never_started_starts_where_it_is_first_advanced() {
        // Homing: the first step comes at the wall clock's nanoseconds since 1970.
        let mut d = drift();
        let t = 1_798_107_452_000_000_000u64;
        d.advance(t, [1.0; 2], [false; 2]);
        assert_eq!(d.bound_um(), [0.0; 2]);
        // A long stretch after, in a thousand steps at most.
        d.advance(t + 3_600_000_000_000, [1.0; 2], [false; 2]);
        assert!(d.bound_um()[0].is_finite() && d.bound_um()[0] > 1e6);
    }

    #[test]
    fn a_parked_axis_drifts_only_by_the_speed_friction_takes_out() {
        let mut d = drift();
        d.measured(0, [0.0; 2], [0.0; 2]);
        d.advance(500_000_000, [0.0; 2], [true; 2]);
        // 100 µm/s against 0.6 m/s²: 0.01 µm.
        assert!(d.bound_um()[0] < 0.02 && d.bound_um()[0] > 0.0, "{:?}", d.bound_um());
    }

    #[test]
    fn parking_a_moving_estimate_leaves_its_speed_to_slide_out() {
        let mut d = drift();
        d.measured(0, [0.0; 2], [0.0; 2]);
        // x parked with the estimate at 400 µm/s: besides the 100 µm/s it may have had
        // wrong, the 400 its velocity was set to zero from (against 80 % of 1.5 N on
        // 2 kg).
        d.parked(0, -400.0);
        d.advance(500_000_000, [0.0; 2], [true; 2]);
        let a = 0.8 * 1.5 / 2.0 * 1e6;
        let slide = 500.0f64.powi(2) / (2.0 * a);
        let b = d.bound_um();
        assert!((b[0] - slide).abs() < 0.01, "{b:?} against {slide}");
        assert!(b[1] < 0.02, "{b:?}");
    }
}
