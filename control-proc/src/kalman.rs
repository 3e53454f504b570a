//! The steady-state Kalman filter of one stage axis, and the two-axis estimator that
//! compensates the measurement delay.
//!
//! State x = (position µm, velocity µm/s, disturbance force N): p' = v, v' = k·(u + d + w),
//! d' = w_d, with k = 10⁶/m (µm/s² per N) and w, w_d white (spectral densities
//! `force_noise`², `disturbance_noise`²). The disturbance collects friction, force ripple,
//! floor vibration and the model's mass error; feeding −d̂ forward gives integral action.
//!
//! The measurement is of the position at a frame's mid-exposure, and it arrives after the
//! frame is read out and measured; the force commanded since then is known. So the filter
//! keeps its posterior at the last exposure time, predicts through the *applied* forces
//! (piecewise constant, with the times they took effect) to the next exposure, corrects
//! there, and control predicts from that posterior through the forces since to the time its
//! command will act. The gains are those of the discrete algebraic Riccati equation for a
//! measurement every n frame periods (n = 1…8, precomputed), so a lost frame uses the gain
//! of a two-period interval rather than the one-period gain.

use nalgebra::{Matrix3, RowVector3, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Noise model of the filter (the same for both axes).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterConfig {
    /// 1σ noise of one position measurement (vision over the cups of a frame plus the
    /// cups' own scatter about the grid), µm.
    pub measurement_um: f64,
    /// White force noise on the carriage (unmodelled force ripple, cable forces), N/√Hz.
    pub force_noise_n: f64,
    /// Random walk of the disturbance force (friction changing with the motion, the mass
    /// error times the acceleration), N/√s.
    pub disturbance_noise_n: f64,
}

impl Default for FilterConfig {
    fn default() -> Self {
        // Chosen for the default machine: the disturbance estimate follows a 1.5 N friction
        // reversal within a few ms and a 15 Hz floor vibration with little lag, while one
        // frame's measurement noise moves the position estimate by a fraction of itself.
        Self {
            measurement_um: 0.15,
            force_noise_n: 0.01,
            disturbance_noise_n: 2.0,
        }
    }
}

/// Transition and input of `dt` seconds with a constant force.
fn transition(k: f64, dt: f64) -> (Matrix3<f64>, Vector3<f64>) {
    let a = Matrix3::new(1.0, dt, 0.5 * k * dt * dt, 0.0, 1.0, k * dt, 0.0, 0.0, 1.0);
    let b = Vector3::new(0.5 * k * dt * dt, k * dt, 0.0);
    (a, b)
}

/// Process noise over `dt`: ∫ Φ(τ) G Qc Gᵀ Φ(τ)ᵀ dτ by Simpson's rule.
fn process_noise(k: f64, dt: f64, c: &FilterConfig) -> Matrix3<f64> {
    let qf = c.force_noise_n * c.force_noise_n;
    let qd = c.disturbance_noise_n * c.disturbance_noise_n;
    let integrand = |tau: f64| {
        let (phi, _) = transition(k, tau);
        let g_f = phi * Vector3::new(0.0, k, 0.0);
        let g_d = phi * Vector3::new(0.0, 0.0, 1.0);
        g_f * g_f.transpose() * qf + g_d * g_d.transpose() * qd
    };
    let n = 16;
    let h = dt / n as f64;
    let mut sum = integrand(0.0) + integrand(dt);
    for i in 1..n {
        let w = if i % 2 == 1 { 4.0 } else { 2.0 };
        sum += integrand(i as f64 * h) * w;
    }
    sum * (h / 3.0)
}

/// The steady-state gain and posterior covariance for a measurement every `dt` seconds
/// (the fixed point of the Riccati recursion).
fn steady_gain(k: f64, dt: f64, c: &FilterConfig) -> (Vector3<f64>, Matrix3<f64>) {
    let (a, _) = transition(k, dt);
    let q = process_noise(k, dt, c);
    let h = RowVector3::new(1.0, 0.0, 0.0);
    let r = c.measurement_um * c.measurement_um;
    let mut p = Matrix3::identity() * 1e6;
    let mut gain = Vector3::zeros();
    for _ in 0..100_000 {
        let prior = a * p * a.transpose() + q;
        let s = (h * prior * h.transpose())[0] + r;
        let g = prior * h.transpose() / s;
        let post = (Matrix3::identity() - g * h) * prior;
        let change = (g - gain).norm();
        gain = g;
        p = post;
        if change <= 1e-13 * gain.norm().max(1e-30) {
            break;
        }
    }
    (gain, p)
}

/// One axis: model, gains, posterior.
#[derive(Debug, Clone)]
pub struct AxisFilter {
    /// µm/s² per N (10⁶ / mass).
    k: f64,
    period_s: f64,
    /// Gains and posterior covariances for measurements 1…8 periods apart.
    gains: Vec<(Vector3<f64>, Matrix3<f64>)>,
    /// Posterior at the last measurement.
    pub x: Vector3<f64>,
}

impl AxisFilter {
    pub fn new(mass_kg: f64, period_s: f64, config: &FilterConfig) -> Self {
        let k = 1e6 / mass_kg;
        let gains = (1..=8).map(|n| steady_gain(k, n as f64 * period_s, config)).collect();
        Self {
            k,
            period_s,
            gains,
            x: Vector3::zeros(),
        }
    }

    /// The state `dt` seconds after `x` under the constant force `u`.
    pub fn step(&self, x: &Vector3<f64>, u: f64, dt: f64) -> Vector3<f64> {
        let (a, b) = transition(self.k, dt);
        a * x + b * u
    }

    /// The gain for a measurement `dt` after the last one.
    pub fn gain(&self, dt: f64) -> &Vector3<f64> {
        let n = ((dt / self.period_s).round() as usize).clamp(1, 8);
        &self.gains[n - 1].0
    }

    /// The steady-state posterior position variance for measurements every period, µm².
    pub fn position_variance(&self) -> f64 {
        self.gains[0].1[(0, 0)]
    }

    pub fn k(&self) -> f64 {
        self.k
    }
}

/// The estimate of both axes at one time.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct State {
    pub t_ns: u64,
    pub pos_um: [f64; 2],
    pub vel_um_s: [f64; 2],
    /// Estimated disturbance force, N.
    pub disturbance_n: [f64; 2],
    /// Acceleration under the force in effect at `t_ns` and the disturbance, µm/s².
    pub acc_um_s2: [f64; 2],
}

/// Both axes, with the forces applied since the last measurement.
#[derive(Debug, Clone)]
pub struct Estimator {
    axes: [AxisFilter; 2],
    /// Time of the posterior.
    t_ns: u64,
    /// Time of the last measurement (the posterior may have coasted past it).
    t_meas_ns: u64,
    /// Forces and the times they took effect, oldest first; the first is in effect at
    /// `t_ns`.
    inputs: VecDeque<(u64, [f64; 2])>,
    started: bool,
    /// Last innovation (measurement − prediction), µm.
    pub innovation_um: [f64; 2],
}

impl Estimator {
    pub fn new(mass_kg: [f64; 2], period_s: f64, config: &FilterConfig) -> Self {
        Self {
            axes: [
                AxisFilter::new(mass_kg[0], period_s, config),
                AxisFilter::new(mass_kg[1], period_s, config),
            ],
            t_ns: 0,
            t_meas_ns: 0,
            inputs: VecDeque::from([(0, [0.0; 2])]),
            started: false,
            innovation_um: [0.0; 2],
        }
    }

    pub fn started(&self) -> bool {
        self.started
    }

    /// Starts the estimate at `t_ns` at rest at `pos_um` (lock after homing).
    pub fn reset(&mut self, t_ns: u64, pos_um: [f64; 2], vel_um_s: [f64; 2]) {
        for i in 0..2 {
            self.axes[i].x = Vector3::new(pos_um[i], vel_um_s[i], 0.0);
        }
        let force = self.force_at(t_ns);
        self.inputs.clear();
        self.inputs.push_back((t_ns, force));
        self.t_ns = t_ns;
        self.t_meas_ns = t_ns;
        self.started = true;
    }

    /// Moves the position's origin: the estimate becomes `pos + delta_um` (homing learns
    /// which cup it has counted from).
    pub fn shift(&mut self, delta_um: [f64; 2]) {
        for a in 0..2 {
            self.axes[a].x[0] += delta_um[a];
        }
    }

    /// The force `force_n` takes effect at `t_ns` (not before the last one).
    pub fn apply(&mut self, t_ns: u64, force_n: [f64; 2]) {
        let t = self.inputs.back().map_or(t_ns, |l| l.0.max(t_ns));
        if self.inputs.back().is_some_and(|l| l.0 == t) {
            self.inputs.pop_back();
        }
        self.inputs.push_back((t, force_n));
        // Bounded: without measurements the posterior coasts forward instead of the
        // history growing without end.
        while self.inputs.len() > 256 {
            let t1 = self.inputs[1].0;
            if t1 > self.t_ns {
                self.coast(t1);
            } else {
                // Superseded at the posterior's time already.
                self.inputs.remove(1);
            }
        }
    }

    fn force_at(&self, t_ns: u64) -> [f64; 2] {
        self.inputs
            .iter()
            .rev()
            .find(|(t, _)| *t <= t_ns)
            .or(self.inputs.front())
            .map_or([0.0; 2], |i| i.1)
    }

    /// The posterior propagated through the applied forces to `t_ns` (≥ the posterior's
    /// time; earlier times give the posterior).
    fn propagate(&self, t_ns: u64) -> [Vector3<f64>; 2] {
        let mut x = [self.axes[0].x, self.axes[1].x];
        let mut t = self.t_ns;
        if t_ns <= t {
            return x;
        }
        let n = self.inputs.len();
        for (i, &(t_in, force)) in self.inputs.iter().enumerate() {
            let end = if i + 1 < n { self.inputs[i + 1].0 } else { u64::MAX };
            if end <= t {
                continue;
            }
            let from = t.max(t_in);
            let to = end.min(t_ns);
            if to > from {
                let dt = (to - from) as f64 * 1e-9;
                for a in 0..2 {
                    x[a] = self.axes[a].step(&x[a], force[a], dt);
                }
                t = to;
            }
            if t >= t_ns {
                break;
            }
        }
        x
    }

    /// The estimate at `t_ns`, predicted through the applied forces.
    pub fn predict(&self, t_ns: u64) -> State {
        let x = self.propagate(t_ns);
        let f = self.force_at(t_ns.max(self.t_ns));
        State {
            t_ns: t_ns.max(self.t_ns),
            pos_um: [x[0][0], x[1][0]],
            vel_um_s: [x[0][1], x[1][1]],
            disturbance_n: [x[0][2], x[1][2]],
            acc_um_s2: [self.axes[0].k() * (f[0] + x[0][2]), self.axes[1].k() * (f[1] + x[1][2])],
        }
    }

    /// The posterior at the last measurement.
    pub fn posterior(&self) -> State {
        self.predict(self.t_ns)
    }

    /// A position measurement of the exposure at `t_ns`; one not after the last is ignored
    /// (returns false).
    pub fn correct(&mut self, t_ns: u64, pos_um: [f64; 2]) -> bool {
        if !self.started || t_ns <= self.t_ns {
            return false;
        }
        // The gain for the interval since the last measurement (not since a coast).
        let dt = (t_ns - self.t_meas_ns.min(self.t_ns)) as f64 * 1e-9;
        let prior = self.propagate(t_ns);
        for a in 0..2 {
            let innovation = pos_um[a] - prior[a][0];
            self.innovation_um[a] = innovation;
            let g = *self.axes[a].gain(dt);
            self.axes[a].x = prior[a] + g * innovation;
        }
        // Keep the force in effect at the new posterior time and everything after.
        let force = self.force_at(t_ns);
        while self.inputs.len() > 1 && self.inputs[1].0 <= t_ns {
            self.inputs.pop_front();
        }
        if let Some(first) = self.inputs.front_mut() {
            *first = (t_ns, force);
        }
        self.t_ns = t_ns;
        self.t_meas_ns = t_ns;
        true
    }

    /// Moves the posterior forward without a measurement (blind), so that the input
    /// history stays short.
    pub fn coast(&mut self, t_ns: u64) {
        if t_ns <= self.t_ns {
            return;
        }
        let x = self.propagate(t_ns);
        let force = self.force_at(t_ns);
        for a in 0..2 {
            self.axes[a].x = x[a];
        }
        while self.inputs.len() > 1 && self.inputs[1].0 <= t_ns {
            self.inputs.pop_front();
        }
        if let Some(first) = self.inputs.front_mut() {
            *first = (t_ns, force);
        }
        self.t_ns = t_ns;
    }

    /// The drive braked from `t_from_ns` to `t_to_ns` (its watchdog: no command came): the
    /// posterior coasts to `t_from_ns`, then each axis decelerates at its `decel_um_s2` (the
    /// drive's braking and friction) to rest, where the drive holds it; the posterior is at
    /// `t_to_ns`, with no force in effect from then and no disturbance (the braking model
    /// stands for every force while the drive brakes and holds).
    pub fn brake(&mut self, t_from_ns: u64, t_to_ns: u64, decel_um_s2: [f64; 2]) {
        self.coast(t_from_ns.max(self.t_ns));
        let dt_s = t_to_ns.saturating_sub(self.t_ns) as f64 * 1e-9;
        for a in 0..2 {
            let v0 = self.axes[a].x[1];
            let decel = decel_um_s2[a].max(1e-9);
            let d = dt_s.min(v0.abs() / decel);
            self.axes[a].x[0] += v0 * d - v0.signum() * 0.5 * decel * d * d;
            self.axes[a].x[1] = if d < dt_s { 0.0 } else { v0 - v0.signum() * decel * d };
            self.axes[a].x[2] = 0.0;
        }
        let t = t_to_ns.max(self.t_ns);
        self.inputs.clear();
        self.inputs.push_back((t, [0.0; 2]));
        self.t_ns = t;
    }

    /// Axis `axis` brought to rest at `t_ns` (parked: no force, friction holds it): the
    /// posterior coasts there and that axis's velocity becomes zero; an input of −d̂ on it
    /// from then on keeps its prediction in place.
    pub fn park(&mut self, axis: usize, t_ns: u64) {
        self.coast(t_ns);
        self.axes[axis].x[1] = 0.0;
    }

    /// Axis `axis`'s disturbance estimate is dropped (set to zero at the posterior).
    pub fn clear_disturbance(&mut self, axis: usize) {
        self.axes[axis].x[2] = 0.0;
    }

    /// Steady-state 1σ of the position estimate, µm, per axis.
    pub fn position_sigma_um(&self) -> [f64; 2] {
        [
            self.axes[0].position_variance().sqrt(),
            self.axes[1].position_variance().sqrt(),
        ]
    }

    pub fn time_ns(&self) -> u64 {
        self.t_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A double integrator with a constant unknown force, measured with noise: the
    /// estimate converges to the truth and finds the force.
    #[test]
    fn the_filter_tracks_a_plant_and_finds_its_disturbance() {
        let m = 2.0;
        let cfg = FilterConfig::default();
        let mut est = Estimator::new([m, m], 1e-3, &cfg);
        let period = 1_000_000u64;
        est.reset(0, [0.0; 2], [0.0; 2]);
        // Truth: a 1.5 N friction-like disturbance against a 2 N command on x, none on y.
        let (mut p, mut v) = (0.0f64, 0.0f64);
        let mut rng = 12345u64;
        let mut noise = || {
            // Uniform ±0.35 µm (σ 0.2 µm), deterministic.
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.7
        };
        let force = 2.0;
        let dist = -1.5;
        let k = 1e6 / m;
        // The command acts from 200 µs after each exposure (the delay).
        let mut mean_d = [0.0; 2];
        for i in 1..=400u64 {
            let t_cmd = (i - 1) * period + 200_000;
            est.apply(t_cmd, [force, 0.0]);
            // Integrate the truth over the period in two pieces (before/after the command).
            let u_before = if i == 1 { 0.0 } else { force };
            for (dt, u) in [(200e-6, u_before), (800e-6, force)] {
                let a = k * (u + dist);
                p += v * dt + 0.5 * a * dt * dt;
                v += a * dt;
            }
            est.correct(i * period, [p + noise(), noise()]);
            if i > 300 {
                let d = est.posterior().disturbance_n;
                mean_d[0] += d[0] / 100.0;
                mean_d[1] += d[1] / 100.0;
            }
        }
        let s = est.posterior();
        // The disturbance estimate is noisy frame to frame (it must follow a friction
        // reversal within milliseconds); its mean is the force.
        assert!((mean_d[0] - dist).abs() < 0.05 && mean_d[1].abs() < 0.05, "{mean_d:?}");
        assert!((s.pos_um[0] - p).abs() < 0.3, "{} vs {p}", s.pos_um[0]);
        assert!((s.vel_um_s[0] - v).abs() < 500.0, "{} vs {v}", s.vel_um_s[0]);
        assert!(s.pos_um[1].abs() < 0.3, "{s:?}");
        // Prediction forward through the applied force matches the truth's continuation.
        let ahead = est.predict(400 * period + 500_000);
        let a = k * (force + dist);
        let p_true = p + v * 5e-4 + 0.5 * a * 25e-8;
        assert!(
            (ahead.pos_um[0] - p_true).abs() < 0.5,
            "{} vs {p_true}",
            ahead.pos_um[0]
        );
        assert!(est.position_sigma_um()[0] < cfg.measurement_um);
    }

    #[test]
    fn a_measurement_not_after_the_last_is_ignored() {
        let mut est = Estimator::new([2.0, 3.5], 1e-3, &FilterConfig::default());
        est.reset(1_000, [5.0, 6.0], [0.0; 2]);
        assert!(!est.correct(1_000, [9.0, 9.0]));
        assert!(!est.correct(500, [9.0, 9.0]));
        assert!(est.correct(1_001_000, [5.0, 6.0]));
    }
}
