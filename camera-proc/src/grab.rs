//! What a GigE Vision stream delivered, counted by camera-proc itself: frames received,
//! buffers that came incomplete, frame ids that never came (aravis undercounts missing
//! frames, so their ids are checked here), and the intervals between arrivals; and the
//! mapping of the camera's timestamps onto the host's monotonic clock.
//!
//! Pure: the `aravis` source feeds it, `--stats-json` writes it.

use hdrhistogram::Histogram;
use serde::Serialize;

/// GVSP 1.x block ids are 16 bits and wrap from 65535 to 1 (0 is not a frame id), or to 0
/// on some cameras; GVSP 2.0's extended ids are 64 bits and do not wrap.
const ID16_MAX: u64 = 0xffff;

/// How an id follows the one before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// The next frame, after `missing` ids that never came.
    Next { missing: u64 },
    /// Not after the last: the camera started over (reopened, or its counter reset). No
    /// frame is counted missing.
    Restart,
}

/// The step from id `prev` to id `next`.
pub fn step(prev: u64, next: u64) -> Step {
    if next > prev {
        return Step::Next {
            missing: next - prev - 1,
        };
    }
    // A 16-bit id wrapping: from near the top to near the bottom. Anything else going
    // backwards is a counter that started over.
    let near_top = prev <= ID16_MAX && prev > ID16_MAX - 4096;
    if near_top && next < 4096 {
        // 65535 → 1 (0 skipped) or 65535 → 0: no frame missing either way.
        let to_top = ID16_MAX - prev;
        let from_bottom = next.saturating_sub(1);
        return Step::Next {
            missing: to_top + from_bottom,
        };
    }
    Step::Restart
}

/// Counts of one stream (`--stats-json`).
#[derive(Debug)]
pub struct GrabStats {
    pub received: u64,
    pub incomplete: u64,
    /// Frame ids that never came between ids that did.
    pub id_gaps: u64,
    /// The camera's counter starting over (not counted as gaps).
    pub restarts: u64,
    last_id: Option<u64>,
    first_arrival_ns: Option<u64>,
    last_arrival_ns: Option<u64>,
    /// Between consecutive received frames, ns.
    intervals: Histogram<u64>,
}

impl Default for GrabStats {
    fn default() -> Self {
        Self::new()
    }
}

/// `--stats-json`'s document: these keys, exactly.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StatsJson {
    pub received: u64,
    pub incomplete: u64,
    pub id_gaps: u64,
    pub fps: f64,
    pub interval_us: IntervalsJson,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct IntervalsJson {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl GrabStats {
    pub fn new() -> Self {
        Self {
            received: 0,
            incomplete: 0,
            id_gaps: 0,
            restarts: 0,
            last_id: None,
            first_arrival_ns: None,
            last_arrival_ns: None,
            // 1 µs to 100 s at 3 significant digits.
            intervals: Histogram::new_with_bounds(1_000, 100_000_000_000, 3).expect("valid bounds"),
        }
    }

    /// A frame with id `id` arrived whole at `arrival_ns` (monotonic). Returns the ids
    /// missing before it.
    pub fn on_frame(&mut self, id: u64, arrival_ns: u64) -> u64 {
        let missing = match self.last_id.map(|prev| step(prev, id)) {
            Some(Step::Next { missing }) => missing,
            Some(Step::Restart) => {
                self.restarts += 1;
                0
            }
            None => 0,
        };
        self.id_gaps += missing;
        self.last_id = Some(id);
        self.received += 1;
        if let Some(last) = self.last_arrival_ns {
            let _ = self.intervals.record(arrival_ns.saturating_sub(last).max(1_000));
        }
        self.first_arrival_ns.get_or_insert(arrival_ns);
        self.last_arrival_ns = Some(arrival_ns);
        missing
    }

    /// A buffer that came incomplete (missing packets, timeout, wrong size): its id, if it
    /// has one, still counts as come, so that it is not also counted as a gap. Returns the
    /// ids missing before it.
    pub fn on_incomplete(&mut self, id: Option<u64>) -> u64 {
        self.incomplete += 1;
        let mut missing = 0;
        if let Some(id) = id.filter(|&i| i != 0) {
            if let Some(Step::Next { missing: m }) = self.last_id.map(|prev| step(prev, id)) {
                missing = m;
            }
            self.id_gaps += missing;
            self.last_id = Some(id);
        }
        missing
    }

    /// The camera was reopened: its ids start over.
    pub fn on_reopen(&mut self) {
        self.last_id = None;
    }

    /// Intervals between arrivals of at least `ns`: the stream's pauses.
    pub fn pauses_over(&self, ns: u64) -> u64 {
        if self.intervals.is_empty() || self.intervals.max() < ns {
            return 0;
        }
        self.intervals.count_between(ns, self.intervals.max())
    }

    /// Frames a second between the first and the last arrival.
    pub fn fps(&self) -> f64 {
        match (self.first_arrival_ns, self.last_arrival_ns) {
            (Some(a), Some(b)) if b > a && self.received > 1 => (self.received - 1) as f64 * 1e9 / (b - a) as f64,
            _ => 0.0,
        }
    }

    pub fn json(&self) -> StatsJson {
        let us = |q: f64| {
            if self.intervals.is_empty() {
                0.0
            } else {
                self.intervals.value_at_quantile(q) as f64 / 1e3
            }
        };
        StatsJson {
            received: self.received,
            incomplete: self.incomplete,
            id_gaps: self.id_gaps,
            fps: self.fps(),
            interval_us: IntervalsJson {
                p50: us(0.5),
                p99: us(0.99),
                max: if self.intervals.is_empty() {
                    0.0
                } else {
                    self.intervals.max() as f64 / 1e3
                },
            },
        }
    }
}

/// The camera's clock on the host's: from a camera's own clock the offset is the smallest
/// (arrival − timestamp) seen over the last two windows of `window` frames (the frame that
/// came fastest), so one frame held up in the network does not move it, and a drifting
/// camera clock is followed within two windows.
#[derive(Debug, Clone)]
pub struct MinOffset {
    window: u32,
    seen: u32,
    current: Option<i64>,
    previous: Option<i64>,
}

impl MinOffset {
    pub fn new(window: u32) -> Self {
        Self {
            window: window.max(1),
            seen: 0,
            current: None,
            previous: None,
        }
    }

    /// Takes one frame's (arrival − timestamp), ns; returns the offset to use for it.
    pub fn offset(&mut self, arrival_minus_stamp_ns: i64) -> i64 {
        self.current = Some(
            self.current
                .map_or(arrival_minus_stamp_ns, |c| c.min(arrival_minus_stamp_ns)),
        );
        self.seen += 1;
        let best = match (self.current, self.previous) {
            (Some(c), Some(p)) => c.min(p),
            (Some(c), None) => c,
            (None, p) => p.unwrap_or(arrival_minus_stamp_ns),
        };
        if self.seen >= self.window {
            self.previous = self.current.take();
            self.seen = 0;
        }
        best
    }
}

/// CLOCK_MONOTONIC − CLOCK_REALTIME, ns, read as the tightest of a few back-to-back pairs.
pub fn monotonic_minus_realtime_ns() -> i64 {
    let read = |clock| {
        let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: `ts` is a valid timespec; both clocks exist on Linux.
        unsafe { libc::clock_gettime(clock, &mut ts) };
        ts.tv_sec * 1_000_000_000 + ts.tv_nsec
    };
    let mut best: Option<(i64, i64)> = None; // (width of the pair, offset)
    for _ in 0..5 {
        let m0 = read(libc::CLOCK_MONOTONIC);
        let r = read(libc::CLOCK_REALTIME);
        let m1 = read(libc::CLOCK_MONOTONIC);
        let width = m1 - m0;
        let offset = (m0 + m1) / 2 - r;
        if best.is_none_or(|(w, _)| width < w) {
            best = Some((width, offset));
        }
    }
    best.map_or(0, |(_, o)| o)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_in_order_have_no_gaps() {
        let mut s = GrabStats::new();
        for (i, id) in (100..200).enumerate() {
            assert_eq!(s.on_frame(id, 1_000_000 * i as u64), 0);
        }
        assert_eq!((s.received, s.id_gaps, s.restarts), (100, 0, 0));
        let j = s.json();
        assert!((j.fps - 1000.0).abs() < 1e-6, "{}", j.fps);
        assert!((j.interval_us.p50 - 1000.0).abs() <= 1.0, "{:?}", j.interval_us);
        assert!((j.interval_us.max - 1000.0).abs() <= 1.0);
        assert_eq!(s.pauses_over(50_000_000), 0);
        s.on_frame(200, 99_000_000 + 100_000_000);
        assert_eq!(s.pauses_over(50_000_000), 1, "a 100 ms pause");
    }

    #[test]
    fn missing_ids_are_counted_across_the_16_bit_wrap() {
        assert_eq!(step(10, 11), Step::Next { missing: 0 });
        assert_eq!(step(10, 14), Step::Next { missing: 3 });
        // 65535 → 1, the GVSP 1.x wrap (0 is not an id).
        assert_eq!(step(65535, 1), Step::Next { missing: 0 });
        // 65535 → 0, a camera that uses 0.
        assert_eq!(step(65535, 0), Step::Next { missing: 0 });
        // 65533 → 2: 65534, 65535 and 1 missing.
        assert_eq!(step(65533, 2), Step::Next { missing: 3 });
        // Extended (64-bit) ids do not wrap.
        assert_eq!(step(1 << 40, (1 << 40) + 2), Step::Next { missing: 1 });
        // Backwards from the middle: the camera started over.
        assert_eq!(step(30_000, 5), Step::Restart);
        assert_eq!(step(5, 5), Step::Restart);
    }

    #[test]
    fn gaps_incomplete_and_restarts_are_told_apart() {
        let mut s = GrabStats::new();
        s.on_frame(65534, 0);
        s.on_frame(65535, 1_000_000);
        assert_eq!(s.on_frame(2, 2_000_000), 1, "1 missing across the wrap");
        // An incomplete buffer's id has come: not also a gap.
        assert_eq!(s.on_incomplete(Some(3)), 0);
        assert_eq!(s.on_frame(4, 4_000_000), 0);
        s.on_reopen();
        assert_eq!(s.on_frame(1, 5_000_000), 0, "a reopened camera starts over");
        s.on_frame(2, 6_000_000);
        assert_eq!(s.on_frame(1, 7_000_000), 0);
        assert_eq!((s.received, s.incomplete, s.id_gaps, s.restarts), (7, 1, 1, 1));
    }

    #[test]
    fn the_json_has_the_contract_keys() {
        let mut s = GrabStats::new();
        s.on_frame(1, 0);
        s.on_frame(2, 2_000_000);
        let v = serde_json::to_value(s.json()).expect("json");
        let keys: Vec<&str> = v.as_object().expect("object").keys().map(|k| k.as_str()).collect();
        assert_eq!(keys, ["fps", "id_gaps", "incomplete", "interval_us", "received"]);
        let iv: Vec<&str> = v["interval_us"]
            .as_object()
            .expect("object")
            .keys()
            .map(|k| k.as_str())
            .collect();
        assert_eq!(iv, ["max", "p50", "p99"]);
        assert_eq!(v["received"], 2);
        assert!((v["interval_us"]["p99"].as_f64().expect("p99") - 2000.0).abs() <= 2.0);
    }

    #[test]
    fn the_offset_is_the_fastest_frame_of_the_last_windows() {
        let mut m = MinOffset::new(4);
        // True offset 1000 ns; transfer 50..250 ns on top.
        let d = [250, 50, 120, 90, 300, 200, 180, 260, 240, 230];
        let got: Vec<i64> = d.iter().map(|x| m.offset(1000 + x)).collect();
        assert_eq!(got[0], 1250);
        assert_eq!(got[1], 1050);
        // The 50 ns frame stays the best through the next window…
        assert_eq!(got[7], 1050);
        // …and is forgotten after it (a drifting clock is followed).
        assert_eq!(got[9], 1180);
    }

    #[test]
    fn realtime_and_monotonic_are_read_together() {
        let a = monotonic_minus_realtime_ns();
        let b = monotonic_minus_realtime_ns();
        assert!((a - b).abs() < 1_000_000, "{a} {b}");
    }
}
