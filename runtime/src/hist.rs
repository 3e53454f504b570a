//! Latency and processing-time histograms (hdrhistogram: 3 significant digits from 1 ns
//! to 10 s, so percentiles are within 0.1 % at any scale and recording never allocates).

use serde::{Deserialize, Serialize};
use shm_schema::Percentiles;

/// Longest value recorded, ns; longer ones are recorded as this.
pub const MAX_NS: u64 = 10_000_000_000;

/// A histogram of durations in nanoseconds.
#[derive(Debug, Clone)]
pub struct Hist {
    h: hdrhistogram::Histogram<u64>,
}

impl Default for Hist {
    fn default() -> Self {
        Self::new()
    }
}

/// Percentiles in microseconds, the form of the summaries (`latency_us`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct StatsUs {
    pub count: u64,
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

impl Hist {
    pub fn new() -> Self {
        #[allow(clippy::unwrap_used)] // constant, valid bounds
        let h = hdrhistogram::Histogram::new_with_bounds(1, MAX_NS, 3).unwrap();
        Self { h }
    }

    /// Records `ns` (clamped to 1 ns … [`MAX_NS`]).
    pub fn record(&mut self, ns: u64) {
        self.h.saturating_record(ns.clamp(1, MAX_NS));
    }

    /// Records `later − earlier`, or nothing if the clock order is wrong (a stamp from
    /// before a restart, say).
    pub fn record_between(&mut self, earlier_ns: u64, later_ns: u64) {
        if later_ns >= earlier_ns && earlier_ns != 0 {
            self.record(later_ns - earlier_ns);
        }
    }

    pub fn len(&self) -> u64 {
        self.h.len()
    }

    pub fn is_empty(&self) -> bool {
        self.h.is_empty()
    }

    pub fn add(&mut self, other: &Hist) {
        // Same bounds on both sides: adding cannot fail.
        let _ = self.h.add(&other.h);
    }

    pub fn reset(&mut self) {
        self.h.reset();
    }

    /// The value at quantile `q` (0..1), ns.
    pub fn quantile_ns(&self, q: f64) -> u64 {
        if self.h.is_empty() {
            0
        } else {
            self.h.value_at_quantile(q)
        }
    }

    pub fn max_ns(&self) -> u64 {
        if self.h.is_empty() {
            0
        } else {
            self.h.max()
        }
    }

    /// For [`shm_schema::Health`].
    pub fn percentiles(&self) -> Percentiles {
        let c = |v: u64| v.min(u32::MAX as u64) as u32;
        Percentiles {
            count: self.h.len(),
            p50_ns: c(self.quantile_ns(0.5)),
            p99_ns: c(self.quantile_ns(0.99)),
            p999_ns: c(self.quantile_ns(0.999)),
            max_ns: c(self.max_ns()),
            reserved: 0,
        }
    }

    /// For the summaries, µs.
    pub fn stats_us(&self) -> StatsUs {
        let us = |v: u64| v as f64 / 1000.0;
        StatsUs {
            count: self.h.len(),
            p50: us(self.quantile_ns(0.5)),
            p99: us(self.quantile_ns(0.99)),
            p999: us(self.quantile_ns(0.999)),
            max: us(self.max_ns()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_known_distribution() {
        let mut h = Hist::new();
        for v in 1..=1000u64 {
            h.record(v * 1000); // 1 µs … 1 ms
        }
        let s = h.stats_us();
        assert_eq!(s.count, 1000);
        assert!((s.p50 - 500.0).abs() <= 1.0, "{s:?}");
        assert!((s.p99 - 990.0).abs() <= 1.5, "{s:?}");
        assert!((s.max - 1000.0).abs() <= 1.0, "{s:?}");
        let p = h.percentiles();
        assert!(p.p50_ns.abs_diff(500_000) <= 1000 && p.count == 1000);
    }

    #[test]
    fn wrong_clock_order_is_not_recorded() {
        let mut h = Hist::new();
        h.record_between(10, 5);
        h.record_between(0, 5);
        assert!(h.is_empty());
        h.record_between(5, 10);
        assert_eq!(h.len(), 1);
        h.record(u64::MAX);
        assert!(h.max_ns() >= MAX_NS - MAX_NS / 1000);
    }
}
