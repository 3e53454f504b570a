//! The simulated x-y stage that carries the substrate under the fixed camera, and its drive.
//!
//! Coordinates are those of DESIGN.md §3: the stage position *is* the view position (the
//! substrate point under the image centre, µm); moving the stage by +x moves the view by +x.
//! Velocities are µm/s, accelerations µm/s², forces N, masses kg, times `CLOCK_MONOTONIC`
//! nanoseconds (u64) at the drive's interface and seconds (f64) inside a step. Nothing here
//! reads a clock or does I/O: time is an argument, randomness comes from a seed.
//!
//! - [`Stage`]: the plant. Per axis m·a = F − b·v − F_c·sign(v) + F_dist, with the force
//!   saturated at the motor's limit and a hard end stop at each end of the travel. For a
//!   force held constant over a step the motion has a closed form (the viscous term is
//!   linear), so [`Stage::step`] is exact for any step length: stable at 10 µs as at 500 µs,
//!   and the same for one 500 µs step as for fifty of 10 µs. Coulomb friction is a
//!   stick–slip (Karnopp) model: the step is split where the velocity reaches zero; at zero
//!   velocity the axis stays stuck while the external force is within the static friction,
//!   otherwise it slips in the force's direction. Velocity is never driven through zero by
//!   friction, so nothing chatters.
//! - [`Vibration`]: floor vibration, seeded. The stage's base (and with it the camera and the
//!   drive's encoder) moves with the floor; the carriage rides on the base through its
//!   bearings and the motor, which has no stiffness of its own. In the base's frame, where
//!   position is measured, the carriage feels the inertial force −m·a_base. That disturbance
//!   force is what the model applies; a servo rejects it like any other force.
//! - [`Drive`]: the stage with a drive around it. It integrates in fixed substeps (its own
//!   servo rate), obeys external force commands ([`Drive::command`], the `motor/command`
//!   service) with a watchdog, or follows an open-loop [`Motion`] with its [`InternalServo`]
//!   (as real drives do, on their own encoder, independent of vision). [`Drive::truth`] gives
//!   the true state for `sim/truth`.
//!
//! Everything a substep uses (command, servo force, vibration sample) is decided once at the
//! substep's start, on a fixed time grid, so the trajectory does not depend on how the caller
//! cuts time into [`Drive::advance`] calls: the state at a time between two grid points is
//! the exact continuation of the last one, not committed.

use crate::rng::Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// Index of the x axis in the `[x, y]` arrays.
pub const X: usize = 0;
/// Index of the y axis in the `[x, y]` arrays.
pub const Y: usize = 1;

/// µm per m: forces over masses give m/s², the stage works in µm/s².
const UM_PER_M: f64 = 1e6;

/// The bits of [`StageTruth::flags`] and of the value [`Stage::step`] returns.
pub mod flags {
    /// Drive watchdog: no command for `watchdog_ms` in external-command mode. The drive
    /// brakes to a stop and holds; set until a new command is applied.
    pub const WATCHDOG: u32 = 1 << 0;
    /// With [`WATCHDOG`]: the braking is over, both axes are at rest and held.
    pub const STOPPED: u32 = 1 << 1;
    /// The x force asked for exceeded the force limit in some substep of the interval (the
    /// limit was applied).
    pub const SATURATED_X: u32 = 1 << 2;
    /// As [`SATURATED_X`], for y.
    pub const SATURATED_Y: u32 = 1 << 3;
    /// The x axis was at an end stop (clamped to its travel, velocity zeroed) in some
    /// substep of the interval.
    pub const END_STOP_X: u32 = 1 << 4;
    /// As [`END_STOP_X`], for y.
    pub const END_STOP_Y: u32 = 1 << 5;
    /// The drive follows its own [`Motion`](super::Motion) profile (internal servo), not
    /// external force commands.
    pub const PROFILE: u32 = 1 << 6;
    /// The last command had a non-finite force; that axis got 0 N. Cleared by a good one.
    pub const BAD_COMMAND: u32 = 1 << 7;
    /// [`SATURATED_X`], [`SATURATED_Y`] by axis index.
    pub const SATURATED: [u32; 2] = [SATURATED_X, SATURATED_Y];
    /// [`END_STOP_X`], [`END_STOP_Y`] by axis index.
    pub const END_STOP: [u32; 2] = [END_STOP_X, END_STOP_Y];
}

/// A configuration value out of its range: which field and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("stage config: `{field}` {reason}")]
pub struct StageConfigError {
    pub field: &'static str,
    pub reason: String,
}

fn check(ok: bool, field: &'static str, reason: impl Into<String>) -> Result<(), StageConfigError> {
    if ok {
        Ok(())
    } else {
        Err(StageConfigError {
            field,
            reason: reason.into(),
        })
    }
}

/// Floor vibration: base motion of the stage's frame, per axis. Off by default.
///
/// For scale: a VC-C floor (12.5 µm/s rms velocity in one-third-octave bands) at 15 Hz is
/// about 0.19 µm of amplitude; on pneumatic isolators the base sees a fraction of that above
/// their few-Hz resonance. The motion acts on the carriage as the inertial force −m·a_base.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VibrationConfig {
    /// Amplitude of the sinusoidal base motion, µm, [x, y]; 0 is off. Each axis gets a
    /// phase drawn from the seed.
    pub amplitude_um: [f64; 2],
    /// Its frequency, Hz (building and HVAC modes lie at 10–30 Hz).
    pub frequency_hz: f64,
    /// Broadband base acceleration, µm/s² rms per axis; 0 is off. White noise through a
    /// first-order low-pass (an Ornstein–Uhlenbeck process), sampled once per substep.
    pub noise_um_s2: f64,
    /// Corner frequency of that low-pass, Hz.
    pub noise_bandwidth_hz: f64,
}

impl Default for VibrationConfig {
    fn default() -> Self {
        // Off: the default truth is free of disturbances, so tracking figures are the
        // controller's own; set e.g. 0.05 µm at 15 Hz for an isolated base on a VC-C floor.
        Self {
            amplitude_um: [0.0; 2],
            frequency_hz: 15.0,
            noise_um_s2: 0.0,
            noise_bandwidth_hz: 50.0,
        }
    }
}

/// The drive's internal position servo (PID on its own encoder, with feedforward).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServoConfig {
    /// Closed-loop bandwidth, Hz: all closed-loop poles at −2π·bandwidth (three for PID,
    /// two for PD). 100 Hz is typical of a direct-drive stage: below its first structural
    /// mode (a few hundred Hz, not modelled) and far below the 20 kHz substep rate.
    pub bandwidth_hz: f64,
    /// With an integral term (PID); without, PD. The integral removes the error the
    /// friction feedforward leaves.
    pub integral: bool,
    /// The feedforward's mass as a fraction of the true mass: a drive's tuned model is never
    /// exact (5 % low by default).
    pub ff_mass_fraction: f64,
    /// The feedforward's viscous and Coulomb friction as a fraction of the true values
    /// (10 % low by default).
    pub ff_friction_fraction: f64,
    /// Encoder resolution, µm (0 = exact): the servo's position is quantised to it. 10 nm
    /// is a 20 µm-period optical scale interpolated 2000×. The velocity is taken as exact
    /// (the drive's velocity observer).
    pub encoder_resolution_um: f64,
}

impl Default for ServoConfig {
    fn default() -> Self {
        Self {
            bandwidth_hz: 100.0,
            integral: true,
            ff_mass_fraction: 0.95,
            ff_friction_fraction: 0.9,
            encoder_resolution_um: 0.01,
        }
    }
}

/// The stage and its drive. Per-axis values are `[x, y]`.
///
/// Defaults are a precision linear-motor x-y table with a small substrate chuck: x carries
/// the chuck (2 kg with its motor coil and guide carriages), y carries x (3.5 kg), on
/// preloaded ball guides.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageConfig {
    /// Moving mass, kg.
    pub mass_kg: [f64; 2],
    /// Viscous friction, N·s/m (grease in ball guides and cable drag: 10–20 N·s/m; an
    /// air-bearing stage is near 0). The drive is current controlled, so back-EMF adds none.
    pub viscous_n_s_per_m: [f64; 2],
    /// Coulomb (sliding) friction, N: 1–2 N for preloaded ball guides; y carries more load.
    pub coulomb_n: [f64; 2],
    /// Static (breakaway) friction, N, ≥ `coulomb_n`: about 20 % above sliding friction.
    pub static_n: [f64; 2],
    /// Motor force limit (peak force of a small ironless linear motor), N: 50 N gives
    /// 25 m/s² on x and 14 m/s² on y.
    pub force_limit_n: [f64; 2],
    /// Negative end of the travel (hard stop), µm, in view coordinates.
    pub travel_min_um: [f64; 2],
    /// Positive end of the travel (hard stop), µm. The default 50 × 50 mm travel puts the
    /// substrate's upper-left cup 10 mm from the negative stops; a 15 × 25 mm display fits
    /// with room to turn around.
    pub travel_max_um: [f64; 2],
    pub vibration: VibrationConfig,
    /// Drive watchdog, ms: in external-command mode, no command for this long makes the
    /// drive brake. Five frames at 1 kHz: one or two late commands never trip it, and at
    /// 50 mm/s the stage runs 250 µm before it starts to brake.
    pub watchdog_ms: f64,
    /// Braking deceleration after a watchdog trip, µm/s², on top of friction; the braking
    /// force m·decel is capped at the force limit. 5 m/s² (0.5 g) stops 50 mm/s in 10 ms
    /// within 250 µm, with 10 N on x and 17.5 N on y, well inside the limit.
    pub brake_decel_um_s2: f64,
    /// The drive's integration and servo period, µs: 50 µs (20 kHz, a typical drive
    /// position-loop rate), twenty substeps per 1 ms frame. 1–1000 µs.
    pub substep_us: f64,
    /// Cogging of the linear motor: a force of this amplitude, N, periodic in the position
    /// with `magnet_pitch_um` (an ironless motor cogs little: 0.1–0.3 N).
    pub cogging_n: [f64; 2],
    /// Force ripple: the motor's force constant varies by this fraction of the commanded
    /// force over the magnet pitch (1–3 % for commutated linear motors).
    pub ripple_fraction: f64,
    /// The magnet pitch (north to north), µm.
    pub magnet_pitch_um: f64,
    pub servo: ServoConfig,
}

impl Default for StageConfig {
    fn default() -> Self {
        Self {
            mass_kg: [2.0, 3.5],
            viscous_n_s_per_m: [10.0, 15.0],
            coulomb_n: [1.5, 2.0],
            static_n: [1.8, 2.4],
            force_limit_n: [50.0, 50.0],
            travel_min_um: [-10_000.0, -10_000.0],
            travel_max_um: [40_000.0, 40_000.0],
            vibration: VibrationConfig::default(),
            watchdog_ms: 5.0,
            brake_decel_um_s2: 5.0e6,
            substep_us: 50.0,
            cogging_n: [0.2, 0.2],
            ripple_fraction: 0.02,
            magnet_pitch_um: 30_000.0,
            servo: ServoConfig::default(),
        }
    }
}

impl StageConfig {
    /// Every value in its range, with the field named when one is not.
    pub fn validate(&self) -> Result<(), StageConfigError> {
        for i in 0..2 {
            check(
                self.mass_kg[i].is_finite() && self.mass_kg[i] > 0.0,
                "mass_kg",
                "must be > 0",
            )?;
            check(
                self.viscous_n_s_per_m[i].is_finite() && self.viscous_n_s_per_m[i] >= 0.0,
                "viscous_n_s_per_m",
                "must be ≥ 0",
            )?;
            check(
                self.coulomb_n[i].is_finite() && self.coulomb_n[i] >= 0.0,
                "coulomb_n",
                "must be ≥ 0",
            )?;
            check(
                self.static_n[i].is_finite() && self.static_n[i] >= self.coulomb_n[i],
                "static_n",
                "must be ≥ coulomb_n",
            )?;
            check(
                self.force_limit_n[i].is_finite() && self.force_limit_n[i] > 0.0,
                "force_limit_n",
                "must be > 0",
            )?;
            check(
                self.travel_min_um[i].is_finite()
                    && self.travel_max_um[i].is_finite()
                    && self.travel_min_um[i] < self.travel_max_um[i],
                "travel_min_um",
                "must be below travel_max_um",
            )?;
            let v = &self.vibration;
            check(
                v.amplitude_um[i].is_finite() && v.amplitude_um[i] >= 0.0,
                "vibration.amplitude_um",
                "must be ≥ 0",
            )?;
        }
        let v = &self.vibration;
        check(
            v.frequency_hz.is_finite() && v.frequency_hz >= 0.0,
            "vibration.frequency_hz",
            "must be ≥ 0",
        )?;
        check(
            v.noise_um_s2.is_finite() && v.noise_um_s2 >= 0.0,
            "vibration.noise_um_s2",
            "must be ≥ 0",
        )?;
        check(
            v.noise_bandwidth_hz.is_finite() && v.noise_bandwidth_hz > 0.0,
            "vibration.noise_bandwidth_hz",
            "must be > 0",
        )?;
        check(
            self.watchdog_ms.is_finite() && self.watchdog_ms > 0.0,
            "watchdog_ms",
            "must be > 0",
        )?;
        check(
            self.brake_decel_um_s2.is_finite() && self.brake_decel_um_s2 > 0.0,
            "brake_decel_um_s2",
            "must be > 0",
        )?;
        check(
            (1.0..=1000.0).contains(&self.substep_us),
            "substep_us",
            "must be within 1–1000 µs",
        )?;
        check(
            self.cogging_n.iter().all(|c| c.is_finite() && *c >= 0.0),
            "cogging_n",
            "must be ≥ 0",
        )?;
        check(
            self.ripple_fraction.is_finite() && (0.0..0.5).contains(&self.ripple_fraction),
            "ripple_fraction",
            "must be within [0, 0.5)",
        )?;
        check(
            self.magnet_pitch_um.is_finite() && self.magnet_pitch_um > 0.0,
            "magnet_pitch_um",
            "must be > 0",
        )?;
        let s = &self.servo;
        check(
            s.bandwidth_hz.is_finite() && s.bandwidth_hz > 0.0,
            "servo.bandwidth_hz",
            "must be > 0",
        )?;
        // The sampled loop keeps its phase margin while the poles are well inside the
        // substep rate: ω·h ≤ 0.5 (100 Hz at up to 800 µs).
        check(
            TAU * s.bandwidth_hz * self.substep_us * 1e-6 <= 0.5,
            "servo.bandwidth_hz",
            "too high for the substep: 2π·bandwidth·substep must be ≤ 0.5",
        )?;
        check(
            s.ff_mass_fraction.is_finite() && s.ff_mass_fraction >= 0.0,
            "servo.ff_mass_fraction",
            "must be ≥ 0",
        )?;
        check(
            s.ff_friction_fraction.is_finite() && s.ff_friction_fraction >= 0.0,
            "servo.ff_friction_fraction",
            "must be ≥ 0",
        )?;
        check(
            s.encoder_resolution_um.is_finite() && s.encoder_resolution_um >= 0.0,
            "servo.encoder_resolution_um",
            "must be ≥ 0",
        )?;
        Ok(())
    }

    /// The braking force per axis after a watchdog trip: m·decel within the force limit, N.
    pub fn brake_force_n(&self) -> [f64; 2] {
        std::array::from_fn(|i| (self.mass_kg[i] * self.brake_decel_um_s2 / UM_PER_M).min(self.force_limit_n[i]))
    }

    /// The substep in nanoseconds (at least 1).
    pub fn substep_ns(&self) -> u64 {
        ((self.substep_us * 1e3).round() as u64).max(1)
    }
}

/// The state of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct AxisState {
    /// Position, µm (view coordinates).
    pub position_um: f64,
    /// Velocity, µm/s.
    pub velocity_um_s: f64,
    /// Acceleration at the end of the last step, µm/s² (0 while stuck or at an end stop).
    pub acceleration_um_s2: f64,
    /// The drive's force in the last step, N: the command within the limit, plus the
    /// braking force while the drive brakes and the axis slides.
    pub force_n: f64,
}

/// One axis's parameters in the integrator's units.
#[derive(Debug, Clone, Copy, PartialEq)]
struct AxisModel {
    /// Acceleration per newton, µm/s² per N (10⁶/m).
    um_s2_per_n: f64,
    /// Viscous rate b/m, 1/s.
    k_per_s: f64,
    coulomb_n: f64,
    static_n: f64,
    limit_n: f64,
    min_um: f64,
    max_um: f64,
}

/// φ₁(z) = (1 − e^(−z))/z and φ₂(z) = (z − 1 + e^(−z))/z², the exact weights of velocity and
/// acceleration in a step of viscous decay z = k·t (series below 10⁻³: no cancellation).
#[inline]
fn phi(z: f64) -> (f64, f64) {
    if z < 1e-3 {
        let p1 = 1.0 - z * (1.0 / 2.0 - z * (1.0 / 6.0 - z * (1.0 / 24.0 - z / 120.0)));
        let p2 = 0.5 - z * (1.0 / 6.0 - z * (1.0 / 24.0 - z * (1.0 / 120.0 - z / 720.0)));
        (p1, p2)
    } else {
        let one_minus_e = -(-z).exp_m1();
        (one_minus_e / z, (z - one_minus_e) / (z * z))
    }
}

/// Displacement and end velocity after `t` s from velocity `v` under the constant
/// acceleration `a` (µm/s², friction and forces) and the viscous rate `k` (1/s): the exact
/// solution of v' = a − k·v.
#[inline]
fn coast(v: f64, a: f64, k: f64, t: f64) -> (f64, f64) {
    let z = k * t;
    let (p1, p2) = phi(z);
    let e = 1.0 - z * p1;
    (v * t * p1 + a * t * t * p2, v * e + a * t * p1)
}

/// Time for speed `u` > 0 to reach zero under the deceleration `w` > 0 (µm/s²) and the
/// viscous rate `k`: ln(1 + k·u/w)/k.
#[inline]
fn time_to_rest(u: f64, w: f64, k: f64) -> f64 {
    let x = k * u / w;
    let r = if x < 1e-6 {
        1.0 - x * (0.5 - x / 3.0)
    } else {
        x.ln_1p() / x
    };
    u / w * r
}

impl AxisModel {
    /// Integrates one axis over `dt` s under the drive's force `force_n` (limited here), the
    /// disturbance `disturbance_n` and the braking friction `brake_n` (an extra Coulomb
    /// friction that only ever opposes motion and holds at rest). Returns (saturated, at end
    /// stop).
    fn step(&self, s: &mut AxisState, dt: f64, force_n: f64, disturbance_n: f64, brake_n: f64) -> (bool, bool) {
        let force_n = if force_n.is_finite() { force_n } else { 0.0 };
        let saturated = force_n.abs() > self.limit_n;
        let f = force_n.clamp(-self.limit_n, self.limit_n);
        let f_ext = f + if disturbance_n.is_finite() { disturbance_n } else { 0.0 };
        let kinetic = self.coulomb_n + brake_n;
        let hold = self.static_n.max(self.coulomb_n) + brake_n;
        let k = self.k_per_s;
        let (mut x, mut v) = (s.position_um, s.velocity_um_s);
        let mut t_left = dt;
        // At most: slide to rest, then slip the other way (which cannot reach zero again).
        for _ in 0..3 {
            if t_left <= 0.0 {
                break;
            }
            let dir = if v != 0.0 {
                v.signum()
            } else if f_ext.abs() > hold {
                f_ext.signum()
            } else {
                break; // stuck for the rest of the step
            };
            let a = (f_ext - dir * kinetic) * self.um_s2_per_n;
            // Friction and viscosity together decelerate by at most |a| + k·|v|: when that
            // cannot stop the axis within the step, skip the exact time to rest.
            if v != 0.0 && dir * a < 0.0 && v.abs() <= (a.abs() + k * v.abs()) * t_left {
                let t_rest = time_to_rest(v.abs(), a.abs(), k);
                if t_rest < t_left {
                    x += coast(v, a, k, t_rest).0;
                    v = 0.0;
                    t_left -= t_rest;
                    continue;
                }
            }
            let (dx, v_end) = coast(v, a, k, t_left);
            x += dx;
            // Rounding at a stop that falls on the step's end must not reverse the motion.
            v = if v != 0.0 && v_end.signum() != v.signum() {
                0.0
            } else {
                v_end
            };
            break;
        }
        // The hard stops: clamp, and the stop takes the velocity into it.
        if x >= self.max_um {
            x = self.max_um;
            v = v.min(0.0);
        } else if x <= self.min_um {
            x = self.min_um;
            v = v.max(0.0);
        }
        let end_stop = x >= self.max_um || x <= self.min_um;
        let acc = if v != 0.0 {
            (f_ext - v.signum() * kinetic) * self.um_s2_per_n - k * v
        } else if f_ext.abs() > hold && !(x >= self.max_um && f_ext > 0.0) && !(x <= self.min_um && f_ext < 0.0) {
            (f_ext - f_ext.signum() * kinetic) * self.um_s2_per_n
        } else {
            0.0
        };
        *s = AxisState {
            position_um: x,
            velocity_um_s: v,
            acceleration_um_s2: acc,
            force_n: f - if v != 0.0 { v.signum() * brake_n } else { 0.0 },
        };
        (saturated, end_stop)
    }
}

/// The two-axis plant: masses, friction, force limits and end stops (no drive behaviour).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stage {
    model: [AxisModel; 2],
    axes: [AxisState; 2],
}

impl Stage {
    /// A stage at rest at `position_um`. The config should have passed
    /// [`StageConfig::validate`]; the position is clamped to the travel.
    pub fn new(config: &StageConfig, position_um: [f64; 2]) -> Self {
        let model = std::array::from_fn(|i| AxisModel {
            um_s2_per_n: UM_PER_M / config.mass_kg[i],
            k_per_s: config.viscous_n_s_per_m[i] / config.mass_kg[i],
            coulomb_n: config.coulomb_n[i],
            static_n: config.static_n[i],
            limit_n: config.force_limit_n[i],
            min_um: config.travel_min_um[i],
            max_um: config.travel_max_um[i],
        });
        let mut s = Self {
            model,
            axes: [AxisState::default(); 2],
        };
        s.set(position_um, [0.0; 2]);
        s
    }

    /// Puts the stage at `position_um` (clamped to the travel) moving at `velocity_um_s`.
    pub fn set(&mut self, position_um: [f64; 2], velocity_um_s: [f64; 2]) {
        for i in 0..2 {
            let m = &self.model[i];
            self.axes[i] = AxisState {
                position_um: position_um[i].clamp(m.min_um, m.max_um),
                velocity_um_s: velocity_um_s[i],
                acceleration_um_s2: 0.0,
                force_n: 0.0,
            };
        }
    }

    /// Both axes' state, `[x, y]`.
    pub fn axes(&self) -> &[AxisState; 2] {
        &self.axes
    }

    pub fn position_um(&self) -> [f64; 2] {
        [self.axes[X].position_um, self.axes[Y].position_um]
    }

    pub fn velocity_um_s(&self) -> [f64; 2] {
        [self.axes[X].velocity_um_s, self.axes[Y].velocity_um_s]
    }

    pub fn acceleration_um_s2(&self) -> [f64; 2] {
        [self.axes[X].acceleration_um_s2, self.axes[Y].acceleration_um_s2]
    }

    pub fn force_n(&self) -> [f64; 2] {
        [self.axes[X].force_n, self.axes[Y].force_n]
    }

    /// Integrates `dt_s` seconds under the motor forces `force_n` (N, held over the step;
    /// limited to the force limit, a non-finite force counts as 0). Returns
    /// [`flags::SATURATED_X`] … [`flags::END_STOP_Y`] bits for this step.
    pub fn step(&mut self, dt_s: f64, force_n: [f64; 2]) -> u32 {
        self.step_with(dt_s, force_n, [0.0; 2], [0.0; 2])
    }

    /// As [`step`](Self::step), with a disturbance force `disturbance_n` (N, e.g. floor
    /// vibration) and a braking friction `brake_n` (N ≥ 0: opposes motion like Coulomb
    /// friction and holds at rest up to that force more, so braking never reverses motion).
    pub fn step_with(&mut self, dt_s: f64, force_n: [f64; 2], disturbance_n: [f64; 2], brake_n: [f64; 2]) -> u32 {
        if dt_s.is_nan() || dt_s <= 0.0 {
            return 0;
        }
        let mut bits = 0;
        for i in 0..2 {
            let (sat, end) = self.model[i].step(
                &mut self.axes[i],
                dt_s,
                force_n[i],
                disturbance_n[i],
                brake_n[i].max(0.0),
            );
            if sat {
                bits |= flags::SATURATED[i];
            }
            if end {
                bits |= flags::END_STOP[i];
            }
        }
        bits
    }
}

/// The floor's base motion (see [`VibrationConfig`]), seeded.
#[derive(Debug, Clone)]
pub struct Vibration {
    amplitude_um: [f64; 2],
    omega_rad_s: f64,
    phase_rad: [f64; 2],
    noise_um_s2: f64,
    noise_rate_per_s: f64,
    noise_state_um_s2: [f64; 2],
    rng: Rng,
    /// (cos φ, sin φ) per axis.
    phase_cos_sin: [(f64, f64); 2],
    /// The step the noise's decay and kick were computed for, s.
    noise_dt_s: f64,
    noise_rho_kick: (f64, f64),
}

impl Vibration {
    /// The vibration drawn from `seed`: a phase per axis, the noise's start and its stream.
    pub fn new(config: &VibrationConfig, seed: u64) -> Self {
        let mut rng = Rng::new(seed).fork(0x5747_4745);
        let phase_rad = [rng.range(0.0, TAU), rng.range(0.0, TAU)];
        let noise_state_um_s2 = [rng.normal() * config.noise_um_s2, rng.normal() * config.noise_um_s2];
        Self {
            amplitude_um: config.amplitude_um,
            omega_rad_s: TAU * config.frequency_hz,
            phase_rad,
            noise_um_s2: config.noise_um_s2,
            noise_rate_per_s: TAU * config.noise_bandwidth_hz,
            noise_state_um_s2,
            rng,
            phase_cos_sin: phase_rad.map(|p| (p.cos(), p.sin())),
            noise_dt_s: f64::NAN,
            noise_rho_kick: (0.0, 0.0),
        }
    }

    /// The phases of the sinusoid, rad, [x, y].
    pub fn phase_rad(&self) -> [f64; 2] {
        self.phase_rad
    }

    /// The sinusoidal part of the base displacement at `t_s`, µm:
    /// A·sin(ω·t + φ).
    pub fn sine_position_um(&self, t_s: f64) -> [f64; 2] {
        std::array::from_fn(|i| self.amplitude_um[i] * (self.omega_rad_s * t_s + self.phase_rad[i]).sin())
    }

    /// The base acceleration for the interval [t_s, t_s + dt_s], µm/s²: the sinusoid at the
    /// interval's middle plus the noise process, which this call advances by `dt_s`.
    pub fn base_acceleration_um_s2(&mut self, t_s: f64, dt_s: f64) -> [f64; 2] {
        let mut a = [0.0; 2];
        if self.amplitude_um != [0.0; 2] {
            // One sin_cos for both axes: sin(θ + φ) = sin θ·cos φ + cos θ·sin φ.
            let (sn, cs) = (self.omega_rad_s * (t_s + 0.5 * dt_s)).sin_cos();
            let w2 = self.omega_rad_s * self.omega_rad_s;
            for i in 0..2 {
                a[i] = -w2 * self.amplitude_um[i] * (sn * self.phase_cos_sin[i].0 + cs * self.phase_cos_sin[i].1);
            }
        }
        if self.noise_um_s2 > 0.0 {
            if dt_s != self.noise_dt_s {
                let rho = (-self.noise_rate_per_s * dt_s).exp();
                self.noise_dt_s = dt_s;
                self.noise_rho_kick = (rho, self.noise_um_s2 * (1.0 - rho * rho).sqrt());
            }
            let (rho, kick) = self.noise_rho_kick;
            for i in 0..2 {
                a[i] += self.noise_state_um_s2[i];
                self.noise_state_um_s2[i] = rho * self.noise_state_um_s2[i] + kick * self.rng.normal();
            }
        }
        a
    }
}

/// A position reference with its derivatives.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Reference {
    /// µm, view coordinates.
    pub position_um: [f64; 2],
    /// µm/s.
    pub velocity_um_s: [f64; 2],
    /// µm/s².
    pub acceleration_um_s2: [f64; 2],
}

/// A boustrophedon raster: constant-velocity passes along x, acceleration-limited
/// turnarounds outside them, a step in y between passes.
///
/// The profile starts at rest one run-up distance (v²/2a) before `start_um`
/// ([`Scan::initial_um`]) and reaches `velocity_um_s` exactly at `start_um`. Pass p runs at
/// constant velocity over `length_um`, from `start_um` (even p) or its far end (odd p), its
/// direction alternating. Between passes x brakes at `accel_um_s2`, stops beyond the pass's
/// end, and comes back up to speed in the other direction (reaching the pass's end at full
/// speed), waiting at rest if the y step needs longer; y moves by `row_pitch_um` in a
/// rest-to-rest bang-bang move that takes the whole turnaround, so it is on its row before
/// the next pass begins. After the last row the profile either brakes to rest and holds or
/// (`repeat`) goes back to the first row and carries on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scan {
    /// Where the first pass's constant-velocity part begins, µm.
    pub start_um: [f64; 2],
    /// Pass speed along x, µm/s; its sign is the first pass's direction.
    pub velocity_um_s: f64,
    /// Length of the constant-velocity part of each pass, µm.
    pub length_um: f64,
    /// Step in y from one pass to the next, µm (signed; one cup row is 90 µm).
    pub row_pitch_um: f64,
    /// Number of passes (rows) per raster, ≥ 1.
    pub rows: u32,
    /// Acceleration limit of the turnarounds, µm/s² (both axes).
    pub accel_um_s2: f64,
    /// Start over at the first row after the last instead of stopping.
    pub repeat: bool,
}

impl Default for Scan {
    fn default() -> Self {
        // 10 mm/s is 10 µm (1.7 px) per 1 kHz frame; 56 pitches of 264 µm are a 57-cup row
        // of the default display; 1 m/s² turns around in 20 ms with 50 µm of overrun, and
        // steps 90 µm in y in the same 20 ms (0.9 m/s²).
        Self {
            start_um: [0.0, 0.0],
            velocity_um_s: 10_000.0,
            length_um: 56.0 * 264.0,
            row_pitch_um: 90.0,
            rows: 4,
            accel_um_s2: 1.0e6,
            repeat: false,
        }
    }
}

/// Where in a [`Scan`] a time falls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ScanPhase {
    /// Before the profile's start (held at [`Scan::initial_um`]).
    Before,
    /// Accelerating to the first pass.
    RunUp,
    /// On the constant-velocity part of pass `index` (counting from 0 over repeats) on
    /// row `row`.
    Pass { index: u64, row: u32 },
    /// Turning around after pass `after`.
    Turn { after: u64 },
    /// Braking after the last pass.
    Stopping,
    /// At rest after the last pass.
    Done,
}

/// Position, velocity and acceleration of a constant-acceleration piece from (x0, v0).
#[inline]
fn ramp(x0: f64, v0: f64, a: f64, t: f64) -> (f64, f64, f64) {
    (x0 + v0 * t + 0.5 * a * t * t, v0 + a * t, a)
}

impl Scan {
    /// Speed and direction of the first pass.
    fn speed_dir(&self) -> (f64, f64) {
        (self.velocity_um_s.abs(), self.velocity_um_s.signum())
    }

    /// Every value in its range.
    pub fn validate(&self) -> Result<(), StageConfigError> {
        check(
            self.start_um.iter().all(|v| v.is_finite()),
            "scan.start_um",
            "must be finite",
        )?;
        check(
            self.velocity_um_s.is_finite() && self.velocity_um_s != 0.0,
            "scan.velocity_um_s",
            "must be non-zero",
        )?;
        check(
            self.length_um.is_finite() && self.length_um > 0.0,
            "scan.length_um",
            "must be > 0",
        )?;
        check(self.row_pitch_um.is_finite(), "scan.row_pitch_um", "must be finite")?;
        check(self.rows >= 1, "scan.rows", "must be ≥ 1")?;
        check(
            self.accel_um_s2.is_finite() && self.accel_um_s2 > 0.0,
            "scan.accel_um_s2",
            "must be > 0",
        )
    }

    /// Where the profile starts, at rest: one run-up distance before `start_um`.
    pub fn initial_um(&self) -> [f64; 2] {
        let (v, d) = self.speed_dir();
        [
            self.start_um[X] - d * v * v / (2.0 * self.accel_um_s2),
            self.start_um[Y],
        ]
    }

    /// Duration of the run-up (and of the final stop), s.
    pub fn run_up_s(&self) -> f64 {
        self.velocity_um_s.abs() / self.accel_um_s2
    }

    /// Duration of a pass's constant-velocity part, s.
    pub fn pass_s(&self) -> f64 {
        self.length_um / self.velocity_um_s.abs()
    }

    /// Duration of a turnaround with a y step of `dy_um`: the x reversal (2v/a) or the y
    /// move (2√(|dy|/a)), whichever is longer, s.
    pub fn turn_s(&self, dy_um: f64) -> f64 {
        (2.0 * self.run_up_s()).max(2.0 * (dy_um.abs() / self.accel_um_s2).sqrt())
    }

    /// The y step back to the first row after the last one (repeat).
    fn wrap_dy(&self) -> f64 {
        -(self.rows.saturating_sub(1) as f64) * self.row_pitch_um
    }

    /// Duration of one raster with `repeat` (from the first pass's start to the next
    /// raster's), s.
    pub fn cycle_s(&self) -> f64 {
        let rows = self.rows.max(1) as f64;
        rows * self.pass_s() + (rows - 1.0) * self.turn_s(self.row_pitch_um) + self.turn_s(self.wrap_dy())
    }

    /// Start and end of pass `index`'s constant-velocity part, s from the profile's start;
    /// `None` past the last pass of a raster that does not repeat.
    pub fn pass_window(&self, index: u64) -> Option<(f64, f64)> {
        let rows = self.rows.max(1) as u64;
        if !self.repeat && index >= rows {
            return None;
        }
        let (c, k) = (index / rows, index % rows);
        let t0 =
            self.run_up_s() + c as f64 * self.cycle_s() + k as f64 * (self.pass_s() + self.turn_s(self.row_pitch_um));
        Some((t0, t0 + self.pass_s()))
    }

    /// The phase and, for every phase, the reference at `t_s` s from the profile's start.
    pub fn locate(&self, t_s: f64) -> (ScanPhase, Reference) {
        let (v, s) = self.speed_dir();
        let a = self.accel_um_s2;
        let d_run = v * v / (2.0 * a);
        let [xs, ys] = self.start_um;
        let at = |x: (f64, f64, f64), y: (f64, f64, f64)| Reference {
            position_um: [x.0, y.0],
            velocity_um_s: [x.1, y.1],
            acceleration_um_s2: [x.2, y.2],
        };
        let rest = |p: f64| (p, 0.0, 0.0);
        if t_s.is_nan() || t_s <= 0.0 {
            return (ScanPhase::Before, at(rest(xs - s * d_run), rest(ys)));
        }
        let t_run = v / a;
        if t_s < t_run {
            return (ScanPhase::RunUp, at(ramp(xs - s * d_run, 0.0, s * a, t_s), rest(ys)));
        }
        let rows = self.rows.max(1);
        let (t_pass, t_turn) = (self.pass_s(), self.turn_s(self.row_pitch_um));
        let period = t_pass + t_turn;
        let mut tau = t_s - t_run;
        let mut cycle = 0u64;
        if self.repeat {
            let cycle_s = self.cycle_s();
            let c = (tau / cycle_s).floor();
            cycle = c as u64;
            tau -= c * cycle_s;
        }
        let k = ((tau / period).floor() as u64).min(rows as u64 - 1) as u32;
        let tk = (tau - k as f64 * period).max(0.0);
        let index = cycle * rows as u64 + k as u64;
        let d = if index.is_multiple_of(2) { s } else { -s };
        let x0 = if index.is_multiple_of(2) {
            xs
        } else {
            xs + s * self.length_um
        };
        let y0 = ys + k as f64 * self.row_pitch_um;
        if tk < t_pass {
            return (
                ScanPhase::Pass { index, row: k },
                at((x0 + d * v * tk, d * v, 0.0), rest(y0)),
            );
        }
        let x_end = x0 + d * self.length_um;
        let tt = tk - t_pass;
        let (dy, t_turn) = if k + 1 < rows {
            (self.row_pitch_um, t_turn)
        } else if self.repeat {
            (self.wrap_dy(), self.turn_s(self.wrap_dy()))
        } else if tt < t_run {
            return (ScanPhase::Stopping, at(ramp(x_end, d * v, -d * a, tt), rest(y0)));
        } else {
            return (ScanPhase::Done, at(rest(x_end + d * d_run), rest(y0)));
        };
        let tt = tt.min(t_turn);
        let dwell = t_turn - 2.0 * t_run;
        let x = if tt < t_run {
            ramp(x_end, d * v, -d * a, tt)
        } else if tt < t_run + dwell {
            rest(x_end + d * d_run)
        } else {
            ramp(x_end + d * d_run, 0.0, -d * a, tt - t_run - dwell)
        };
        let ay = 4.0 * dy.abs() / (t_turn * t_turn);
        let sy = dy.signum();
        let y = if tt < 0.5 * t_turn {
            ramp(y0, 0.0, sy * ay, tt)
        } else {
            let r = t_turn - tt;
            (y0 + dy - 0.5 * sy * ay * r * r, sy * ay * r, -sy * ay)
        };
        (ScanPhase::Turn { after: index }, at(x, y))
    }

    /// The reference at `t_s` s from the profile's start.
    pub fn reference(&self, t_s: f64) -> Reference {
        self.locate(t_s).1
    }
}

/// An open-loop motion profile for the drive's internal servo, until a vision-closed loop
/// exists.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Motion {
    /// Hold at a position, µm.
    Hold { at_um: [f64; 2] },
    /// A boustrophedon raster.
    Scan(Scan),
}

impl Default for Motion {
    fn default() -> Self {
        Motion::Hold { at_um: [0.0; 2] }
    }
}

impl Motion {
    /// Every value in its range.
    pub fn validate(&self) -> Result<(), StageConfigError> {
        match self {
            Motion::Hold { at_um } => check(at_um.iter().all(|v| v.is_finite()), "hold.at_um", "must be finite"),
            Motion::Scan(s) => s.validate(),
        }
    }

    /// Where the profile starts, at rest, µm.
    pub fn initial_um(&self) -> [f64; 2] {
        match self {
            Motion::Hold { at_um } => *at_um,
            Motion::Scan(s) => s.initial_um(),
        }
    }

    /// The reference at `t_s` s from the profile's start.
    pub fn reference(&self, t_s: f64) -> Reference {
        match self {
            Motion::Hold { at_um } => Reference {
                position_um: *at_um,
                ..Reference::default()
            },
            Motion::Scan(s) => s.reference(t_s),
        }
    }
}

/// The drive's own position servo: PID (or PD) on its encoder with mass and friction
/// feedforward, the integral frozen while the output saturates towards the error.
///
/// Gains place the closed-loop poles of the double integrator 1/(m·s²) at −ω, ω = 2π·
/// bandwidth: PID (s + ω)³ gives K_d = 3mω, K_p = 3mω², K_i = mω³; PD (s + ω)² gives
/// K_d = 2mω, K_p = mω². The force is computed at a substep's start and held (zero-order
/// hold), which at 100 Hz and 200 µs costs about 11° of phase at the crossover.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InternalServo {
    /// N per µm.
    kp: [f64; 2],
    /// N per µm/s.
    kd: [f64; 2],
    /// N per µm·s.
    ki: [f64; 2],
    /// Feedforward mass, N per µm/s².
    ff_mass: [f64; 2],
    /// Feedforward viscous friction, N per µm/s.
    ff_viscous: [f64; 2],
    /// Feedforward Coulomb friction, N.
    ff_coulomb: [f64; 2],
    limit_n: [f64; 2],
    resolution_um: f64,
    integral_um_s: [f64; 2],
}

impl InternalServo {
    pub fn new(config: &StageConfig) -> Self {
        let s = &config.servo;
        let w = TAU * s.bandwidth_hz;
        let m = config.mass_kg;
        let per_um = 1.0 / UM_PER_M;
        let (cp, cd, ci) = if s.integral { (3.0, 3.0, 1.0) } else { (1.0, 2.0, 0.0) };
        Self {
            kp: std::array::from_fn(|i| cp * m[i] * w * w * per_um),
            kd: std::array::from_fn(|i| cd * m[i] * w * per_um),
            ki: std::array::from_fn(|i| ci * m[i] * w * w * w * per_um),
            ff_mass: std::array::from_fn(|i| s.ff_mass_fraction * m[i] * per_um),
            ff_viscous: std::array::from_fn(|i| s.ff_friction_fraction * config.viscous_n_s_per_m[i] * per_um),
            ff_coulomb: std::array::from_fn(|i| s.ff_friction_fraction * config.coulomb_n[i]),
            limit_n: config.force_limit_n,
            resolution_um: s.encoder_resolution_um,
            integral_um_s: [0.0; 2],
        }
    }

    /// Clears the integral (on a change of mode).
    pub fn reset(&mut self) {
        self.integral_um_s = [0.0; 2];
    }

    /// The position the encoder reads for a true position, µm.
    pub fn encoder_um(&self, position_um: f64) -> f64 {
        if self.resolution_um > 0.0 {
            (position_um / self.resolution_um).round() * self.resolution_um
        } else {
            position_um
        }
    }

    /// The force for the next `dt_s` seconds, N, from the reference and the measured state
    /// (true position, read through the encoder, and velocity); advances the integral.
    pub fn force_n(
        &mut self,
        dt_s: f64,
        reference: &Reference,
        position_um: [f64; 2],
        velocity_um_s: [f64; 2],
    ) -> [f64; 2] {
        let mut out = [0.0; 2];
        for i in 0..2 {
            let e = reference.position_um[i] - self.encoder_um(position_um[i]);
            let ev = reference.velocity_um_s[i] - velocity_um_s[i];
            let vr = reference.velocity_um_s[i];
            let ff = self.ff_mass[i] * reference.acceleration_um_s2[i]
                + self.ff_viscous[i] * vr
                + if vr != 0.0 {
                    self.ff_coulomb[i] * vr.signum()
                } else {
                    0.0
                };
            let u = ff + self.kp[i] * e + self.kd[i] * ev + self.ki[i] * self.integral_um_s[i];
            // Anti-windup: no integration while saturated in the error's direction.
            if !(u.abs() >= self.limit_n[i] && u.signum() == e.signum()) {
                self.integral_um_s[i] += e * dt_s;
            }
            out[i] = u;
        }
        out
    }
}

/// The true state for `sim/truth`: the world at `t_ns`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StageTruth {
    /// `CLOCK_MONOTONIC` ns.
    pub t_ns: u64,
    /// Stage (view) position, µm.
    pub position_um: [f64; 2],
    /// µm/s.
    pub velocity_um_s: [f64; 2],
    /// µm/s².
    pub acceleration_um_s2: [f64; 2],
    /// The drive's force acting at `t_ns`, N (see [`AxisState::force_n`]).
    pub force_n: [f64; 2],
    /// [`flags`] bits: watchdog and profile state at `t_ns`; saturation and end stops over
    /// the interval of the last [`Drive::advance`].
    pub flags: u32,
}

/// What the drive obeys.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DriveMode {
    /// Force commands (the `motor/command` service), watched by the watchdog.
    External,
    /// Its own [`Motion`] profile through the [`InternalServo`], started at `t0_ns`.
    Profile { motion: Motion, t0_ns: u64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Event {
    Force([f64; 2]),
    Follow(Motion),
}

/// What a substep applies, decided at its start.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Tick {
    force_n: [f64; 2],
    disturbance_n: [f64; 2],
    brake_n: [f64; 2],
}

/// The stage with its drive: substeps, force commands and the watchdog, the internal servo
/// and profiles, floor vibration, and the true state.
///
/// Time runs on the grid t₀ + k·substep. Everything a substep applies (the latest command
/// received at or before its start, the watchdog's verdict, the servo's force, the
/// vibration sample) is decided at its start and held; the command latency is thus under
/// one substep, as on a drive that samples its fieldbus at the servo rate.
#[derive(Debug, Clone)]
pub struct Drive {
    config: StageConfig,
    stage: Stage,
    servo: InternalServo,
    vibration: Vibration,
    substep_ns: u64,
    watchdog_ns: u64,
    brake_n: [f64; 2],
    /// Time origin of the vibration.
    t0_ns: u64,
    /// Time of `stage`'s state: a grid point.
    tick_ns: u64,
    /// The substep starting at `tick_ns`, once decided.
    latched: Option<Tick>,
    /// Commands and profiles not yet applied, with their times, in the order received.
    /// Each takes effect at the first substep starting at or after its time (of several
    /// before one substep, the last). Kept as a queue: a sim-proc held off the CPU drains
    /// the commands of the hold at once, and with one slot only the last of them acted
    /// (the force of the others never applied, and a gap over the watchdog braked the
    /// stage under a controller whose commands had all come in time).
    pending: std::collections::VecDeque<(u64, Event)>,
    mode: DriveMode,
    force_cmd_n: [f64; 2],
    last_command_ns: u64,
    watchdog: bool,
    /// Times the watchdog has tripped.
    trips: u64,
    bad_command: bool,
    truth: StageTruth,
}

impl Drive {
    /// A drive at `t_ns` with the stage at rest at `position_um`, in external-command mode
    /// with 0 N (the watchdog trips `watchdog_ms` later unless a command or a profile comes).
    /// `seed` draws the vibration.
    pub fn new(config: StageConfig, seed: u64, t_ns: u64, position_um: [f64; 2]) -> Result<Self, StageConfigError> {
        config.validate()?;
        check(
            position_um.iter().all(|p| p.is_finite()),
            "position_um",
            "must be finite",
        )?;
        let stage = Stage::new(&config, position_um);
        let mut d = Self {
            config,
            stage,
            servo: InternalServo::new(&config),
            vibration: Vibration::new(&config.vibration, seed),
            substep_ns: config.substep_ns(),
            watchdog_ns: (config.watchdog_ms * 1e6).round() as u64,
            brake_n: config.brake_force_n(),
            t0_ns: t_ns,
            tick_ns: t_ns,
            latched: None,
            pending: std::collections::VecDeque::new(),
            mode: DriveMode::External,
            force_cmd_n: [0.0; 2],
            last_command_ns: t_ns,
            watchdog: false,
            trips: 0,
            bad_command: false,
            truth: StageTruth::default(),
        };
        d.truth = d.truth_of(t_ns, &stage, 0);
        Ok(d)
    }

    pub fn config(&self) -> &StageConfig {
        &self.config
    }

    /// The stage at the last grid point at or before [`StageTruth::t_ns`].
    pub fn stage(&self) -> &Stage {
        &self.stage
    }

    pub fn mode(&self) -> DriveMode {
        self.mode
    }

    /// Time of the last [`advance`](Self::advance), ns.
    pub fn now_ns(&self) -> u64 {
        self.truth.t_ns
    }

    /// A force command (N, `[x, y]`) sent at `t_ns`: the drive applies it from the first
    /// substep that starts at or after `t_ns` and has not been decided yet, and switches to
    /// external-command mode. A later command replaces one not yet applied. A non-finite
    /// component is applied as 0 N and flagged ([`flags::BAD_COMMAND`]).
    pub fn command(&mut self, t_ns: u64, force_n: [f64; 2]) {
        self.pending.push_back((t_ns, Event::Force(force_n)));
    }

    /// Follow `motion` with the internal servo, its time zero at `t_ns` (applied like a
    /// command). The servo pulls towards the profile from wherever the stage is; start the
    /// stage at [`Motion::initial_um`] for a smooth start.
    pub fn follow(&mut self, t_ns: u64, motion: Motion) -> Result<(), StageConfigError> {
        motion.validate()?;
        self.pending.push_back((t_ns, Event::Follow(motion)));
        Ok(())
    }

    /// The profile's reference at [`StageTruth::t_ns`], in profile mode.
    pub fn reference(&self) -> Option<Reference> {
        match self.mode {
            DriveMode::Profile { motion, t0_ns } => {
                Some(motion.reference(self.truth.t_ns.saturating_sub(t0_ns) as f64 * 1e-9))
            }
            DriveMode::External => None,
        }
    }

    /// When the watchdog tripped, while it holds (a new command clears it).
    pub fn watchdog_trip_ns(&self) -> Option<u64> {
        self.watchdog.then_some(self.last_command_ns + self.watchdog_ns)
    }

    /// Times the watchdog has tripped so far (one that tripped and was cleared between two
    /// looks counts too).
    pub fn watchdog_trips(&self) -> u64 {
        self.trips
    }

    /// The true state at the last [`advance`](Self::advance).
    pub fn truth(&self) -> StageTruth {
        self.truth
    }

    /// Decides the substep that starts at `tick_ns`.
    fn latch(&mut self) -> Tick {
        if let Some(t) = self.latched {
            return t;
        }
        let t = self.tick_ns;
        let h_s = self.substep_ns as f64 * 1e-9;
        // Every event due by this substep's start, in order (the last force wins).
        while let Some(i) = self.pending.iter().position(|(te, _)| *te <= t) {
            if let Some((te, ev)) = self.pending.remove(i) {
                self.watchdog = false;
                match ev {
                    Event::Force(f) => {
                        if !matches!(self.mode, DriveMode::External) {
                            self.servo.reset();
                        }
                        self.mode = DriveMode::External;
                        self.bad_command = !f.iter().all(|v| v.is_finite());
                        self.force_cmd_n = f.map(|v| if v.is_finite() { v } else { 0.0 });
                        self.last_command_ns = self.last_command_ns.max(te);
                    }
                    Event::Follow(motion) => {
                        self.servo.reset();
                        self.mode = DriveMode::Profile { motion, t0_ns: te };
                    }
                }
            }
        }
        let mut brake_n = [0.0; 2];
        let force_n = match self.mode {
            DriveMode::External => {
                if !self.watchdog && t.saturating_sub(self.last_command_ns) >= self.watchdog_ns {
                    self.watchdog = true;
                    self.trips += 1;
                }
                if self.watchdog {
                    brake_n = self.brake_n;
                    [0.0; 2]
                } else {
                    self.force_cmd_n
                }
            }
            DriveMode::Profile { motion, t0_ns } => {
                let r = motion.reference(t.saturating_sub(t0_ns) as f64 * 1e-9);
                self.servo
                    .force_n(h_s, &r, self.stage.position_um(), self.stage.velocity_um_s())
            }
        };
        let t_s = (t - self.t0_ns) as f64 * 1e-9;
        let a_base = self.vibration.base_acceleration_um_s2(t_s, h_s);
        // The motor's cogging and force ripple over the magnet pitch (each axis its own
        // phase: the magnets are not aligned with the substrate).
        let c = &self.config;
        let pos = self.stage.position_um();
        let disturbance_n = std::array::from_fn(|i| {
            let phase = TAU * pos[i] / c.magnet_pitch_um + 1.3 * i as f64;
            -c.mass_kg[i] * a_base[i] / UM_PER_M
                + c.cogging_n[i] * (2.0 * phase).sin()
                + c.ripple_fraction * force_n[i] * phase.sin()
        });
        let tick = Tick {
            force_n,
            disturbance_n,
            brake_n,
        };
        self.latched = Some(tick);
        tick
    }

    /// Integrates up to `t_to_ns` (whole substeps; the state at a time between grid points is
    /// the exact continuation of the last one with that substep's force, not committed) and
    /// updates [`truth`](Self::truth). Times before the last advance are ignored.
    pub fn advance(&mut self, t_to_ns: u64) {
        if t_to_ns < self.truth.t_ns {
            return;
        }
        let h = self.substep_ns;
        let h_s = h as f64 * 1e-9;
        let mut bits = 0;
        while self.tick_ns + h <= t_to_ns {
            let tick = self.latch();
            bits |= self
                .stage
                .step_with(h_s, tick.force_n, tick.disturbance_n, tick.brake_n);
            self.tick_ns += h;
            self.latched = None;
        }
        let rem = t_to_ns - self.tick_ns;
        let mut now = self.stage;
        if rem > 0 {
            let tick = self.latch();
            bits |= now.step_with(rem as f64 * 1e-9, tick.force_n, tick.disturbance_n, tick.brake_n);
        } else {
            // Resting against a stop is still at it.
            for i in 0..2 {
                let (a, m) = (now.axes[i], now.model[i]);
                if a.position_um == m.max_um || a.position_um == m.min_um {
                    bits |= flags::END_STOP[i];
                }
            }
        }
        self.truth = self.truth_of(t_to_ns, &now, bits);
    }

    fn truth_of(&self, t_ns: u64, s: &Stage, bits: u32) -> StageTruth {
        let mut flags = bits;
        if self.watchdog {
            flags |= flags::WATCHDOG;
            if s.velocity_um_s() == [0.0; 2] {
                flags |= flags::STOPPED;
            }
        }
        if matches!(self.mode, DriveMode::Profile { .. }) {
            flags |= flags::PROFILE;
        }
        if self.bad_command {
            flags |= flags::BAD_COMMAND;
        }
        StageTruth {
            t_ns,
            position_um: s.position_um(),
            velocity_um_s: s.velocity_um_s(),
            acceleration_um_s2: s.acceleration_um_s2(),
            force_n: s.force_n(),
            flags,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const T0: u64 = 1_000_000_000_000;

    /// The analytic free deceleration of one axis under viscous and Coulomb friction from
    /// speed `u` (µm/s): (distance, speed) after `t` s, and the time to rest.
    fn free_decel(cfg: &StageConfig, i: usize, u: f64, t: f64) -> (f64, f64, f64) {
        let k = cfg.viscous_n_s_per_m[i] / cfg.mass_kg[i];
        let c = cfg.coulomb_n[i] / cfg.mass_kg[i] * 1e6;
        let t_stop = (1.0 + k * u / c).ln() / k;
        let t = t.min(t_stop);
        let e = (-k * t).exp();
        let speed = (u + c / k) * e - c / k;
        let dist = (u + c / k) * (1.0 - e) / k - c / k * t;
        (dist, if t >= t_stop { 0.0 } else { speed }, t_stop)
    }

    #[test]
    fn free_deceleration_matches_the_analytic_solution() {
        let cfg = StageConfig::default();
        let v0 = [50_000.0, -30_000.0];
        for dt in [10e-6_f64, 50e-6, 500e-6] {
            let mut s = Stage::new(&cfg, [100.0, 200.0]);
            s.set([100.0, 200.0], v0);
            let n = (0.2 / dt).round() as usize;
            let mut stopped = [false; 2];
            for step in 1..=n {
                s.step(dt, [0.0; 2]);
                let t = step as f64 * dt;
                for i in 0..2 {
                    let sign = v0[i].signum();
                    let (dist, speed, t_stop) = free_decel(&cfg, i, v0[i].abs(), t);
                    let a = s.axes()[i];
                    let x0 = [100.0, 200.0][i];
                    assert!(
                        (a.position_um - (x0 + sign * dist)).abs() < 1e-6,
                        "dt {dt} axis {i} t {t}: x {} expected {}",
                        a.position_um,
                        x0 + sign * dist
                    );
                    assert!(
                        (a.velocity_um_s - sign * speed).abs() < 1e-6,
                        "dt {dt} axis {i} t {t}: v {} expected {}",
                        a.velocity_um_s,
                        sign * speed
                    );
                    if t >= t_stop {
                        // At rest exactly, no chatter about zero, no acceleration.
                        assert_eq!(a.velocity_um_s, 0.0);
                        assert_eq!(a.acceleration_um_s2, 0.0);
                        stopped[i] = true;
                    } else {
                        assert_eq!(a.velocity_um_s.signum(), sign, "reversed before the stop");
                        let k = cfg.viscous_n_s_per_m[i] / cfg.mass_kg[i];
                        let c = cfg.coulomb_n[i] / cfg.mass_kg[i] * 1e6;
                        let acc = -sign * (c + k * a.velocity_um_s.abs());
                        assert!((a.acceleration_um_s2 - acc).abs() < 1e-6 * c);
                    }
                }
            }
            assert_eq!(stopped, [true; 2]);
        }
    }

    #[test]
    fn below_static_friction_nothing_moves() {
        let cfg = StageConfig::default();
        let at = [123.456, -78.9];
        let mut s = Stage::new(&cfg, at);
        // Below Coulomb, between Coulomb and static, alternating in sign every step.
        let forces = [[1.0, -1.5], [-1.7, 2.3], [1.79, -2.39]];
        for f in forces {
            for step in 0..2000u32 {
                let sign = if step.is_multiple_of(2) { 1.0 } else { -1.0 };
                let bits = s.step(100e-6, [f[0] * sign, f[1] * sign]);
                assert_eq!(bits, 0);
                assert_eq!(s.position_um(), at);
                assert_eq!(s.velocity_um_s(), [0.0; 2]);
                assert_eq!(s.acceleration_um_s2(), [0.0; 2]);
            }
        }
        // Above the breakaway force x slides with Coulomb friction: v = (a/k)(1 − e^(−kt)).
        let f = 2.0;
        for _ in 0..100 {
            s.step(100e-6, [f, 0.0]);
        }
        let k = cfg.viscous_n_s_per_m[X] / cfg.mass_kg[X];
        let a = (f - cfg.coulomb_n[X]) / cfg.mass_kg[X] * 1e6;
        let v = a / k * (1.0 - (-k * 0.01_f64).exp());
        assert!(
            (s.velocity_um_s()[X] - v).abs() < 1e-6,
            "{} vs {v}",
            s.velocity_um_s()[X]
        );
        assert_eq!(s.position_um()[Y], at[Y]);
    }

    #[test]
    fn the_step_is_exact_through_a_stop_and_reversal() {
        // Moving at +20 mm/s against −4 N (above breakaway): the stage stops and reverses.
        // The exact step gives the same motion in one step as in thousands.
        let cfg = StageConfig::default();
        let run = |dt: f64| {
            let mut s = Stage::new(&cfg, [0.0; 2]);
            s.set([0.0; 2], [20_000.0, -5_000.0]);
            let n = (0.1 / dt).round() as usize;
            let mut signs = vec![];
            for _ in 0..n {
                s.step(dt, [-4.0, 3.0]);
                let v = s.velocity_um_s()[X];
                if signs.last() != Some(&v.signum()) && v != 0.0 {
                    signs.push(v.signum());
                }
            }
            (s, signs)
        };
        let (one, _) = run(0.1);
        for dt in [10e-6_f64, 50e-6, 500e-6] {
            let (s, signs) = run(dt);
            assert_eq!(signs, vec![1.0, -1.0], "x must reverse once, dt {dt}");
            for i in 0..2 {
                assert!((s.position_um()[i] - one.position_um()[i]).abs() < 1e-6, "dt {dt}");
                assert!((s.velocity_um_s()[i] - one.velocity_um_s()[i]).abs() < 1e-6, "dt {dt}");
            }
        }
        assert!(one.velocity_um_s()[X] < 0.0 && one.velocity_um_s()[Y] > 0.0);
    }

    #[test]
    fn the_force_saturates_at_the_limit() {
        let cfg = StageConfig::default();
        let mut s = Stage::new(&cfg, [0.0; 2]);
        let bits = s.step(50e-6, [80.0, -120.0]);
        assert_eq!(bits, flags::SATURATED_X | flags::SATURATED_Y);
        assert_eq!(s.force_n(), [50.0, -50.0]);
        for i in 0..2 {
            let sign = [1.0, -1.0][i];
            let a = s.axes()[i];
            let k = cfg.viscous_n_s_per_m[i] / cfg.mass_kg[i];
            let expected = sign * (50.0 - cfg.coulomb_n[i]) / cfg.mass_kg[i] * 1e6 - k * a.velocity_um_s;
            assert!((a.acceleration_um_s2 - expected).abs() < 1e-9 * expected.abs());
        }
        assert_eq!(s.step(50e-6, [49.9, -50.0]), 0);

        // Through the drive, the flag reaches the truth.
        let mut d = Drive::new(cfg, 1, T0, [0.0; 2]).expect("config");
        d.command(T0, [0.0, 75.0]);
        d.advance(T0 + MS);
        assert_eq!(d.truth().flags, flags::SATURATED_Y);
        assert_eq!(d.truth().force_n, [0.0, 50.0]);
    }

    #[test]
    fn end_stops_clamp_and_flag() {
        let cfg = StageConfig::default();
        let mut s = Stage::new(&cfg, [39_990.0, -9_990.0]);
        let mut hit = false;
        for _ in 0..2000 {
            let bits = s.step(50e-6, [20.0, -20.0]);
            if s.position_um()[X] == cfg.travel_max_um[X] {
                hit = true;
                assert_ne!(bits & flags::END_STOP_X, 0);
                assert_eq!(s.velocity_um_s()[X], 0.0);
                assert_eq!(s.acceleration_um_s2()[X], 0.0);
            }
            assert!(s.position_um()[X] <= cfg.travel_max_um[X]);
            assert!(s.position_um()[Y] >= cfg.travel_min_um[Y]);
        }
        assert!(hit);
        assert_eq!(s.position_um(), [cfg.travel_max_um[X], cfg.travel_min_um[Y]]);
        assert_eq!(s.velocity_um_s(), [0.0; 2]);
        // Pulling away leaves the stops.
        let mut bits = 0;
        for _ in 0..20 {
            bits = s.step(50e-6, [-20.0, 20.0]);
        }
        assert_eq!(bits, 0);
        assert!(s.velocity_um_s()[X] < 0.0 && s.velocity_um_s()[Y] > 0.0);
        assert!(s.position_um()[X] < cfg.travel_max_um[X]);

        // The drive reports the stop while the stage rests against it.
        let mut d = Drive::new(cfg, 1, T0, [39_999.0, 0.0]).expect("config");
        for ms in 0..20 {
            d.command(T0 + ms * MS, [10.0, 0.0]);
            d.advance(T0 + (ms + 1) * MS);
        }
        assert_eq!(d.truth().flags, flags::END_STOP_X);
        assert_eq!(d.truth().position_um[X], 40_000.0);
    }

    #[test]
    fn commands_taken_in_one_batch_each_act_at_their_own_time() {
        // A sim-proc held off the CPU for 12 ms drains that many commands at once: each
        // must act at its time, as on a drive that got them one by one (with one slot only
        // the last acted, and the gap braked the stage on its watchdog).
        let cfg = StageConfig {
            cogging_n: [0.0; 2],
            ripple_fraction: 0.0,
            ..StageConfig::default()
        };
        let mut one_by_one = Drive::new(cfg, 1, T0, [0.0; 2]).expect("config");
        let mut batched = Drive::new(cfg, 1, T0, [0.0; 2]).expect("config");
        let force = |ms: u64| [20.0 + ms as f64, -30.0];
        for ms in 0..3 {
            for d in [&mut one_by_one, &mut batched] {
                d.command(T0 + ms * MS, force(ms));
                d.advance(T0 + (ms + 1) * MS);
            }
        }
        for ms in 3..15 {
            one_by_one.command(T0 + ms * MS, force(ms));
            one_by_one.advance(T0 + (ms + 1) * MS);
            batched.command(T0 + ms * MS, force(ms));
        }
        batched.advance(T0 + 15 * MS);
        let (a, b) = (one_by_one.truth(), batched.truth());
        assert_eq!(b.flags & flags::WATCHDOG, 0, "a batch of commands tripped the watchdog");
        assert_eq!(batched.watchdog_trips(), 0);
        for i in 0..2 {
            assert!((a.position_um[i] - b.position_um[i]).abs() < 1e-6, "{a:?} vs {b:?}");
            assert!((a.velocity_um_s[i] - b.velocity_um_s[i]).abs() < 1e-6);
        }
    }

    #[test]
    fn the_watchdog_brakes_to_a_stop_without_reversal_and_releases_on_a_command() {
        // Without the motor's cogging: held still, the carriage must not creep.
        let cfg = StageConfig {
            cogging_n: [0.0; 2],
            ripple_fraction: 0.0,
            ..StageConfig::default()
        };
        let mut d = Drive::new(cfg, 1, T0, [0.0; 2]).expect("config");
        for ms in 0..20 {
            d.command(T0 + ms * MS, [20.0, -30.0]);
            d.advance(T0 + (ms + 1) * MS);
            assert_eq!(d.truth().flags & flags::WATCHDOG, 0);
        }
        // The last command was at 19 ms: the force holds until the trip at 24 ms.
        let t_trip = T0 + 24 * MS;
        d.advance(t_trip);
        assert_eq!(d.truth().flags & flags::WATCHDOG, 0);
        let at_trip = d.truth();
        let brake = cfg.brake_force_n();
        let t_stop: [f64; 2] = std::array::from_fn(|i| {
            let u = at_trip.velocity_um_s[i].abs();
            let k = cfg.viscous_n_s_per_m[i] / cfg.mass_kg[i];
            let w = (brake[i] + cfg.coulomb_n[i]) / cfg.mass_kg[i] * 1e6;
            (1.0 + k * u / w).ln() / k
        });
        // Not slower than the braking deceleration alone.
        for i in 0..2 {
            assert!(t_stop[i] <= at_trip.velocity_um_s[i].abs() / cfg.brake_decel_um_s2);
        }
        let h = cfg.substep_ns();
        let mut first_rest = [None; 2];
        let mut rest_at = [0.0; 2];
        let mut t = t_trip;
        while t < T0 + 150 * MS {
            t += h;
            d.advance(t);
            let tr = d.truth();
            assert_ne!(tr.flags & flags::WATCHDOG, 0);
            for i in 0..2 {
                let v = tr.velocity_um_s[i];
                assert!(v == 0.0 || v.signum() == at_trip.velocity_um_s[i].signum(), "reversed");
                if v == 0.0 && first_rest[i].is_none() {
                    first_rest[i] = Some((t - t_trip) as f64 * 1e-9);
                    rest_at[i] = tr.position_um[i];
                }
                if first_rest[i].is_some() {
                    assert_eq!(v, 0.0);
                    assert_eq!(tr.position_um[i], rest_at[i], "held");
                }
            }
            let all = first_rest.iter().all(|r| r.is_some());
            assert_eq!(tr.flags & flags::STOPPED != 0, all);
        }
        for i in 0..2 {
            let r = first_rest[i].expect("stopped");
            assert!(
                r >= t_stop[i] && r <= t_stop[i] + h as f64 * 1e-9,
                "axis {i}: {r} vs {}",
                t_stop[i]
            );
        }
        // A new command releases the brake.
        d.command(T0 + 150 * MS, [-10.0, 5.0]);
        d.advance(T0 + 151 * MS);
        let tr = d.truth();
        assert_eq!(tr.flags, 0);
        assert!(tr.velocity_um_s[X] < 0.0 && tr.velocity_um_s[Y] > 0.0);
        assert_eq!(tr.force_n, [-10.0, 5.0]);
        assert_eq!(d.watchdog_trips(), 1);
        // A trip cleared before anyone looks is still counted (the printhead's enable).
        d.command(T0 + 157 * MS, [0.0; 2]);
        d.advance(T0 + 158 * MS);
        assert!(d.watchdog_trip_ns().is_none());
        assert_eq!(d.watchdog_trips(), 2);
    }

    #[test]
    fn the_watchdog_trips_after_exactly_watchdog_ms() {
        let cfg = StageConfig::default();
        let mut d = Drive::new(cfg, 1, T0, [0.0; 2]).expect("config");
        // Irregular commands, gaps up to 4.95 ms, never trip it.
        let mut rng = Rng::new(5);
        let mut t = T0;
        while t < T0 + 300 * MS {
            d.command(t, [0.5, 0.0]);
            t += 50_000 * (1 + rng.below(99) as u64);
            d.advance(t);
            assert_eq!(d.truth().flags & flags::WATCHDOG, 0);
        }
        let last = t;
        d.command(last, [0.0; 2]);
        d.advance(last + 5 * MS);
        assert_eq!(d.truth().flags & flags::WATCHDOG, 0);
        d.advance(last + 5 * MS + 1);
        assert_ne!(d.truth().flags & flags::WATCHDOG, 0);
    }

    #[test]
    fn a_command_applies_from_the_next_substep() {
        let cfg = StageConfig::default();
        let mut d = Drive::new(cfg, 1, T0, [0.0; 2]).expect("config");
        d.command(T0 + 20_000, [10.0, 0.0]);
        d.advance(T0 + 50_000);
        assert_eq!(d.truth().force_n, [0.0; 2]);
        assert_eq!(d.truth().position_um, [0.0; 2]);
        d.advance(T0 + 60_000);
        assert_eq!(d.truth().force_n, [10.0, 0.0]);
        assert!(d.truth().velocity_um_s[X] > 0.0);
        // A non-finite force is applied as 0 and flagged.
        d.command(T0 + 60_000, [f64::NAN, 1.0]);
        d.advance(T0 + 200_000);
        assert_eq!(d.truth().force_n[X], 0.0);
        assert_ne!(d.truth().flags & flags::BAD_COMMAND, 0);
        assert!(d.truth().position_um.iter().all(|p| p.is_finite()));
    }

    fn short_scan() -> Scan {
        Scan {
            start_um: [1_000.0, 2_000.0],
            velocity_um_s: 10_000.0,
            length_um: 3_000.0,
            row_pitch_um: 90.0,
            rows: 3,
            accel_um_s2: 1.0e6,
            repeat: false,
        }
    }

    #[test]
    fn the_scan_profile_is_a_boustrophedon() {
        for scan in [
            short_scan(),
            Scan {
                velocity_um_s: -20_000.0,
                row_pitch_um: -270.0,
                repeat: true,
                ..short_scan()
            },
        ] {
            let (v, s) = (scan.velocity_um_s.abs(), scan.velocity_um_s.signum());
            let a_max = scan.accel_um_s2;
            let r0 = scan.reference(0.0);
            assert_eq!(r0.position_um, scan.initial_um());
            assert_eq!(r0.velocity_um_s, [0.0; 2]);
            let end = if scan.repeat {
                scan.pass_window(7).expect("repeats").1
            } else {
                scan.pass_window(2).expect("3 rows").1 + 0.1
            };
            let dt = 20e-6;
            let mut prev = r0;
            let mut t = 0.0;
            let mut passes = std::collections::BTreeMap::new();
            while t < end {
                t += dt;
                let (phase, r) = scan.locate(t);
                for i in 0..2 {
                    // Acceleration limited: position and velocity continuous, |a| ≤ a_max.
                    assert!(r.acceleration_um_s2[i].abs() <= a_max * (1.0 + 1e-12));
                    assert!((r.velocity_um_s[i] - prev.velocity_um_s[i]).abs() <= a_max * dt * (1.0 + 1e-9) + 1e-9);
                    let trapezoid = 0.5 * (r.velocity_um_s[i] + prev.velocity_um_s[i]) * dt;
                    let dx = r.position_um[i] - prev.position_um[i];
                    assert!((dx - trapezoid).abs() <= a_max * dt * dt + 1e-9, "t {t} axis {i}");
                }
                if let ScanPhase::Pass { index, row } = phase {
                    let d = if index.is_multiple_of(2) { s } else { -s };
                    assert_eq!(r.velocity_um_s, [d * v, 0.0]);
                    assert_eq!(r.acceleration_um_s2, [0.0; 2]);
                    let y = scan.start_um[Y] + row as f64 * scan.row_pitch_um;
                    assert!((r.position_um[Y] - y).abs() < 1e-9);
                    assert_eq!(row as u64, index % scan.rows as u64);
                    let lo = scan.start_um[X].min(scan.start_um[X] + s * scan.length_um);
                    assert!(r.position_um[X] >= lo - 1e-6 && r.position_um[X] <= lo + scan.length_um + 1e-6);
                    passes.entry(index).or_insert((t, r)).1 = r;
                }
                prev = r;
            }
            let n = if scan.repeat { 8 } else { 3 };
            assert_eq!(passes.len(), n);
            for (&p, &(t_first, last)) in &passes {
                let (w0, w1) = scan.pass_window(p).expect("window");
                assert!(t_first >= w0 && t_first < w0 + dt + 1e-12);
                // Passes start at alternate ends and cover the length.
                let d = if p.is_multiple_of(2) { s } else { -s };
                let x0 = if p.is_multiple_of(2) {
                    scan.start_um[X]
                } else {
                    scan.start_um[X] + s * scan.length_um
                };
                let first = scan.reference(w0 + 1e-9);
                assert!((first.position_um[X] - x0).abs() < 1e-3);
                assert!((scan.reference(w1 - 1e-9).position_um[X] - (x0 + d * scan.length_um)).abs() < 1e-3);
                assert!((last.position_um[X] - (x0 + d * scan.length_um)).abs() <= v * dt + 1e-6);
            }
            if scan.repeat {
                // Pass 3 is row 0 again; direction alternates on.
                let r = scan.reference(scan.pass_window(3).expect("3").0 + 1e-3);
                assert!((r.position_um[Y] - scan.start_um[Y]).abs() < 1e-9);
                assert_eq!(r.velocity_um_s[X], -s * v);
            } else {
                let (phase, r) = scan.locate(end + 1.0);
                assert_eq!(phase, ScanPhase::Done);
                assert_eq!(r.velocity_um_s, [0.0; 2]);
                let x_end = scan.start_um[X] + s * scan.length_um; // pass 2 ends at the far end
                let overrun = v * v / (2.0 * a_max);
                assert!((r.position_um[X] - (x_end + s * overrun)).abs() < 1e-9);
                assert!((r.position_um[Y] - (scan.start_um[Y] + 2.0 * scan.row_pitch_um)).abs() < 1e-9);
                assert_eq!(prev.velocity_um_s, [0.0; 2]);
            }
        }
    }

    /// Follows `scan` with the internal servo; (max |error| on the passes, max |error|
    /// anywhere, final |error|) in µm.
    fn track(cfg: StageConfig, scan: Scan, seed: u64) -> ([f64; 2], [f64; 2], [f64; 2]) {
        let mut d = Drive::new(cfg, seed, T0, scan.initial_um()).expect("config");
        d.follow(T0, Motion::Scan(scan)).expect("scan");
        let end = scan.pass_window(scan.rows as u64 - 1).expect("rows").1 + 0.2;
        let (mut pass, mut all, mut last) = ([0.0f64; 2], [0.0f64; 2], [0.0; 2]);
        let mut t = T0;
        while ((t - T0) as f64) * 1e-9 < end {
            t += MS;
            d.advance(t);
            let tr = d.truth();
            assert_ne!(tr.flags & flags::PROFILE, 0);
            let r = d.reference().expect("profile");
            let on_pass = matches!(scan.locate((t - T0) as f64 * 1e-9).0, ScanPhase::Pass { .. });
            for i in 0..2 {
                let e = (tr.position_um[i] - r.position_um[i]).abs();
                assert!(e.is_finite());
                all[i] = all[i].max(e);
                if on_pass {
                    pass[i] = pass[i].max(e);
                }
                last[i] = e;
            }
        }
        (pass, all, last)
    }

    #[test]
    fn the_internal_servo_tracks_a_scan_at_every_substep() {
        for substep_us in [10.0, 50.0, 100.0, 200.0] {
            let cfg = StageConfig {
                substep_us,
                ..Default::default()
            };
            let (pass, all, last) = track(cfg, short_scan(), 3);
            println!("substep {substep_us} µs: pass {pass:?} µm, all {all:?} µm, final {last:?} µm");
            for i in 0..2 {
                assert!(pass[i] < 1.0, "substep {substep_us}: pass error {pass:?}");
                assert!(all[i] < 10.0, "substep {substep_us}: error {all:?}");
                assert!(last[i] < 0.5, "substep {substep_us}: final error {last:?}");
            }
        }
        // PD only, with the friction feedforward's 10 % error left to the proportional gain.
        let cfg = StageConfig {
            servo: ServoConfig {
                integral: false,
                ..Default::default()
            },
            ..Default::default()
        };
        let (pass, _, _) = track(cfg, short_scan(), 3);
        println!("PD: pass {pass:?} µm");
        assert!(pass[X] < 3.0 && pass[Y] < 3.0, "PD pass error {pass:?}");
    }

    #[test]
    fn the_internal_servo_settles_a_step_at_every_substep() {
        for substep_us in [10.0, 50.0, 100.0, 200.0] {
            let cfg = StageConfig {
                substep_us,
                ..Default::default()
            };
            let mut d = Drive::new(cfg, 1, T0, [0.0; 2]).expect("config");
            let target = [100.0, -50.0];
            d.follow(T0, Motion::Hold { at_um: target }).expect("hold");
            let mut overshoot = [0.0f64; 2];
            for ms in 1..=300 {
                d.advance(T0 + ms * MS);
                let tr = d.truth();
                for i in 0..2 {
                    let past = (tr.position_um[i] - target[i]) * target[i].signum();
                    overshoot[i] = overshoot[i].max(past);
                }
            }
            let tr = d.truth();
            println!(
                "substep {substep_us} µs: overshoot {overshoot:?} µm, final {:?}",
                tr.position_um
            );
            for i in 0..2 {
                assert!(
                    (tr.position_um[i] - target[i]).abs() < 0.1,
                    "substep {substep_us}: {tr:?}"
                );
                assert!(tr.velocity_um_s[i].abs() < 10.0, "substep {substep_us}: {tr:?}");
                assert!(
                    overshoot[i] < 0.25 * target[i].abs(),
                    "substep {substep_us}: overshoot {overshoot:?}"
                );
            }
        }
    }

    fn shaky() -> StageConfig {
        StageConfig {
            vibration: VibrationConfig {
                amplitude_um: [0.2, 0.1],
                frequency_hz: 15.0,
                noise_um_s2: 2_000.0,
                noise_bandwidth_hz: 50.0,
            },
            ..Default::default()
        }
    }

    /// The truth every ms over `ms` ms following a scan; `chunks` cuts each ms into advances.
    fn run_scan(cfg: StageConfig, seed: u64, ms: u64, chunks: &[u64]) -> Vec<StageTruth> {
        let scan = short_scan();
        let mut d = Drive::new(cfg, seed, T0, scan.initial_um()).expect("config");
        d.follow(T0, Motion::Scan(scan)).expect("scan");
        let mut out = vec![];
        for k in 0..ms {
            for &c in chunks {
                d.advance(T0 + k * MS + c);
            }
            d.advance(T0 + (k + 1) * MS);
            out.push(d.truth());
        }
        out
    }

    #[test]
    fn the_vibration_is_determined_by_the_seed() {
        let a = run_scan(shaky(), 11, 400, &[]);
        assert_eq!(a, run_scan(shaky(), 11, 400, &[]));
        // Cutting time differently changes nothing at the common times.
        assert_eq!(a, run_scan(shaky(), 11, 400, &[370_000, 810_000, 810_001]));
        let b = run_scan(shaky(), 12, 400, &[]);
        assert_ne!(a, b);
        // It is a disturbance the servo sees: without vibration the truth differs too, and
        // the seed no longer matters.
        let quiet = run_scan(StageConfig::default(), 11, 400, &[]);
        assert_ne!(a, quiet);
        assert_eq!(quiet, run_scan(StageConfig::default(), 12, 400, &[]));
        assert_ne!(
            Vibration::new(&shaky().vibration, 11).phase_rad(),
            Vibration::new(&shaky().vibration, 12).phase_rad()
        );
    }

    #[test]
    fn a_free_carriage_stays_put_while_the_base_moves() {
        // No friction, no force: in the base's frame the carriage moves by minus the base's
        // motion since the start (it keeps its inertial velocity, the base's at t = 0).
        let cfg = StageConfig {
            viscous_n_s_per_m: [0.0; 2],
            coulomb_n: [0.0; 2],
            static_n: [0.0; 2],
            watchdog_ms: 1e9,
            cogging_n: [0.0; 2],
            ripple_fraction: 0.0,
            vibration: VibrationConfig {
                amplitude_um: [1.0, 0.5],
                frequency_hz: 20.0,
                ..Default::default()
            },
            ..Default::default()
        };
        let seed = 4;
        let mut d = Drive::new(cfg, seed, T0, [0.0; 2]).expect("config");
        let vib = Vibration::new(&cfg.vibration, seed);
        let w = TAU * cfg.vibration.frequency_hz;
        let mut worst = 0.0f64;
        for ms in 1..=200 {
            d.advance(T0 + ms * MS);
            let t = ms as f64 * 1e-3;
            for i in 0..2 {
                let (amp, ph) = (cfg.vibration.amplitude_um[i], vib.phase_rad()[i]);
                let base = vib.sine_position_um(t)[i] - amp * ph.sin() - amp * w * ph.cos() * t;
                worst = worst.max((d.truth().position_um[i] + base).abs());
            }
        }
        assert!(worst < 0.01, "{worst} µm");
        // With friction the base's 1 µm at 20 Hz (32 mN on x, 28 mN on y) never breaks the carriage free.
        let cfg = StageConfig {
            watchdog_ms: 1e9,
            ..cfg
        };
        let cfg = StageConfig {
            coulomb_n: StageConfig::default().coulomb_n,
            static_n: StageConfig::default().static_n,
            ..cfg
        };
        let mut d = Drive::new(cfg, seed, T0, [5.0, 6.0]).expect("config");
        d.advance(T0 + 200 * MS);
        assert_eq!(d.truth().position_um, [5.0, 6.0]);
    }

    #[test]
    fn configs_read_with_defaults_and_clear_errors() {
        let c: StageConfig = serde_json::from_str("{}").expect("empty");
        assert_eq!(c, StageConfig::default());
        let c: StageConfig =
            serde_json::from_str(r#"{"mass_kg": [1.0, 2.0], "servo": {"bandwidth_hz": 80}}"#).expect("partial");
        assert_eq!(c.mass_kg, [1.0, 2.0]);
        assert_eq!(c.servo.bandwidth_hz, 80.0);
        assert_eq!(c.coulomb_n, StageConfig::default().coulomb_n);
        let text = serde_json::to_string(&StageConfig::default()).expect("json");
        assert_eq!(
            serde_json::from_str::<StageConfig>(&text).expect("round trip"),
            StageConfig::default()
        );
        let e = serde_json::from_str::<StageConfig>(r#"{"mass": [1, 2]}"#).expect_err("unknown");
        assert!(e.to_string().contains("mass"), "{e}");

        let m: Motion = serde_json::from_str(r#"{"scan": {"rows": 2, "velocity_um_s": -5000}}"#).expect("scan");
        assert_eq!(
            m,
            Motion::Scan(Scan {
                rows: 2,
                velocity_um_s: -5000.0,
                ..Scan::default()
            })
        );
        let m: Motion = serde_json::from_str(r#"{"hold": {"at_um": [1, 2]}}"#).expect("hold");
        assert_eq!(m, Motion::Hold { at_um: [1.0, 2.0] });
        assert!(serde_json::from_str::<Motion>(r#"{"scan": {"speed": 1}}"#).is_err());

        assert!(StageConfig::default().validate().is_ok());
        let bad = |c: StageConfig, field: &str| {
            let e = c.validate().expect_err(field);
            assert_eq!(e.field, field);
            assert!(e.to_string().contains(field));
        };
        bad(
            StageConfig {
                static_n: [1.0, 2.4],
                ..Default::default()
            },
            "static_n",
        );
        bad(
            StageConfig {
                substep_us: 0.0,
                ..Default::default()
            },
            "substep_us",
        );
        bad(
            StageConfig {
                mass_kg: [0.0, 1.0],
                ..Default::default()
            },
            "mass_kg",
        );
        bad(
            StageConfig {
                servo: ServoConfig {
                    bandwidth_hz: 2000.0,
                    ..Default::default()
                },
                ..Default::default()
            },
            "servo.bandwidth_hz",
        );
        let mut d = Drive::new(StageConfig::default(), 1, T0, [0.0; 2]).expect("config");
        let e = d
            .follow(
                T0,
                Motion::Scan(Scan {
                    velocity_um_s: 0.0,
                    ..Scan::default()
                }),
            )
            .expect_err("zero speed");
        assert_eq!(e.field, "scan.velocity_um_s");
    }
}
