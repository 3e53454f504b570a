//! Where the stage was at a given time, from the recent `sim/truth` samples: the `sim`
//! source renders each exposure at the true view position, as a real camera sees the real
//! substrate.

use shm_schema::StageTruth;

/// A frame is rendered only from stage truth that reaches within this of its exposure's
/// end (two of sim-proc's 500 µs ticks): beyond, the renderer would extrapolate a stage the
/// world may not have. With sim-proc held off the CPU for 3.6 ms in a turn, a frame
/// extrapolated from the last sample showed the stage 33 µm from where it was, control
/// corrected its estimate to it, and the next frame's cups were counted a row off.
/// (camera-proc's `sim` source and gige-sim's sensor.)
pub const FRESH_NS: u64 = 1_000_000;
/// How long a frame waits for that truth (the world running late): then it is not taken,
/// a lost frame, as when sim-proc is gone.
pub const WAIT_NS: u64 = 20_000_000;

/// Samples kept: at the default 2 kHz truth rate, 32 ms.
pub const CAPACITY: usize = 64;

/// The recent stage states, oldest first.
#[derive(Debug, Clone)]
pub struct TruthHistory {
    samples: Vec<StageTruth>,
    /// Position in `samples` of the oldest (a ring once full).
    head: usize,
}

impl Default for TruthHistory {
    fn default() -> Self {
        Self::new()
    }
}

impl TruthHistory {
    pub fn new() -> Self {
        Self {
            samples: Vec::with_capacity(CAPACITY),
            head: 0,
        }
    }

    /// Takes a sample from `sim/truth`: one numbered below the newest comes from a
    /// restarted sim-proc, which numbers its samples from the start again, and the history
    /// starts over with it; otherwise as [`Self::push`].
    pub fn take(&mut self, s: StageTruth) {
        if self.newest().is_some_and(|n| s.seq < n.seq) {
            self.clear();
        }
        self.push(s);
    }

    /// Adds a sample; samples older than the newest are ignored (a restarted sim-proc
    /// starts over, see [`Self::clear`]).
    pub fn push(&mut self, s: StageTruth) {
        if let Some(last) = self.newest() {
            if s.t_ns <= last.t_ns {
                return;
            }
        }
        if self.samples.len() < CAPACITY {
            self.samples.push(s);
        } else {
            self.samples[self.head] = s;
            self.head = (self.head + 1) % CAPACITY;
        }
    }

    pub fn clear(&mut self) {
        self.samples.clear();
        self.head = 0;
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    fn get(&self, i: usize) -> &StageTruth {
        &self.samples[(self.head + i) % self.samples.len()]
    }

    pub fn newest(&self) -> Option<&StageTruth> {
        (!self.samples.is_empty()).then(|| self.get(self.samples.len() - 1))
    }

    /// Whether the samples reach to within `slack_ns` of `t_ns`: a frame ending at `t_ns`
    /// is rendered from the world's truth, not from an extrapolation beyond it.
    pub fn reaches(&self, t_ns: u64, slack_ns: u64) -> bool {
        self.newest().is_some_and(|n| t_ns <= n.t_ns.saturating_add(slack_ns))
    }

    /// The view position at `t_ns`, µm: cubic Hermite between the samples around it (their
    /// positions and velocities), or constant-acceleration extrapolation from the nearest
    /// sample beyond either end (the frame's end usually lies a fraction of a tick past the
    /// newest sample). `None` without samples.
    pub fn position_at(&self, t_ns: u64) -> Option<[f64; 2]> {
        let n = self.samples.len();
        if n == 0 {
            return None;
        }
        let extrapolate = |s: &StageTruth| {
            let dt = (t_ns as f64 - s.t_ns as f64) * 1e-9;
            [0, 1].map(|k| s.pos_um[k] + s.vel_um_s[k] * dt + 0.5 * s.acc_um_s2[k] * dt * dt)
        };
        if t_ns <= self.get(0).t_ns {
            return Some(extrapolate(self.get(0)));
        }
        if t_ns >= self.get(n - 1).t_ns {
            return Some(extrapolate(self.get(n - 1)));
        }
        // The last sample at or before t (binary search over the ring's order).
        let (mut lo, mut hi) = (0, n - 1);
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            if self.get(mid).t_ns <= t_ns {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let (a, b) = (self.get(lo), self.get(hi));
        let h = (b.t_ns - a.t_ns) as f64 * 1e-9;
        let u = (t_ns - a.t_ns) as f64 * 1e-9 / h;
        let (u2, u3) = (u * u, u * u * u);
        let (h00, h10, h01, h11) = (
            2.0 * u3 - 3.0 * u2 + 1.0,
            u3 - 2.0 * u2 + u,
            -2.0 * u3 + 3.0 * u2,
            u3 - u2,
        );
        Some([0, 1].map(|k| h00 * a.pos_um[k] + h10 * h * a.vel_um_s[k] + h01 * b.pos_um[k] + h11 * h * b.vel_um_s[k]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_truth_reaches_an_exposure_only_up_to_the_slack() {
        let mut h = TruthHistory::new();
        assert!(!h.reaches(0, 1_000_000), "no samples: no truth");
        h.push(StageTruth {
            seq: 1,
            t_ns: 10_000_000,
            ..Default::default()
        });
        assert!(h.reaches(10_500_000, 1_000_000));
        assert!(h.reaches(11_000_000, 1_000_000));
        assert!(!h.reaches(11_000_001, 1_000_000), "beyond the slack: the world is late");
    }

    fn sample(t_ns: u64, f: impl Fn(f64) -> (f64, f64, f64)) -> StageTruth {
        let t = t_ns as f64 * 1e-9;
        let (p, v, a) = f(t);
        StageTruth {
            t_ns,
            pos_um: [p, -p],
            vel_um_s: [v, -v],
            acc_um_s2: [a, -a],
            ..Default::default()
        }
    }

    #[test]
    fn constant_acceleration_is_exact_inside_and_beyond() {
        let f = |t: f64| {
            (
                100.0 + 2000.0 * t + 0.5 * 50_000.0 * t * t,
                2000.0 + 50_000.0 * t,
                50_000.0,
            )
        };
        let mut h = TruthHistory::new();
        for k in 0..10 {
            h.push(sample(1_000_000_000 + k * 250_000, f));
        }
        for t in [
            1_000_100_000u64,
            1_001_230_000,
            1_002_400_000,
            1_002_600_000,
            999_900_000,
        ] {
            let p = h.position_at(t).expect("samples");
            let want = f(t as f64 * 1e-9).0;
            assert!(
                (p[0] - want).abs() < 1e-6 && (p[1] + want).abs() < 1e-6,
                "{t}: {p:?} vs {want}"
            );
        }
    }

    #[test]
    fn a_sine_is_followed_to_well_below_a_nanometre() {
        // 50 Hz, 100 µm: far faster than any scan, sampled at 4 kHz.
        let w = 2.0 * std::f64::consts::PI * 50.0;
        let f = |t: f64| {
            (
                100.0 * (w * t).sin(),
                100.0 * w * (w * t).cos(),
                -100.0 * w * w * (w * t).sin(),
            )
        };
        let mut h = TruthHistory::new();
        for k in 0..200 {
            h.push(sample(k * 250_000, f));
        }
        let mut worst: f64 = 0.0;
        for k in 0..400 {
            let t = 36_000_000 + k * 30_000; // inside the 16 ms the ring keeps
            let p = h.position_at(t).expect("samples");
            worst = worst.max((p[0] - f(t as f64 * 1e-9).0).abs());
        }
        assert!(worst < 0.01, "worst {worst} µm");
    }

    #[test]
    fn the_ring_keeps_the_newest_and_ignores_stale_samples() {
        let mut h = TruthHistory::new();
        assert!(h.position_at(5).is_none());
        for k in 1..=(CAPACITY as u64 * 2) {
            h.push(sample(k * 1000, |_| (k as f64, 0.0, 0.0)));
        }
        h.push(sample(5, |_| (-1.0, 0.0, 0.0)));
        assert_eq!(h.newest().map(|s| s.t_ns), Some(CAPACITY as u64 * 2000));
        assert_eq!(
            h.position_at(CAPACITY as u64 * 2000).map(|p| p[0]),
            Some(CAPACITY as f64 * 2.0)
        );
    }
}
