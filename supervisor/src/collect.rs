//! What `servo run` measures on the centre sets it receives: pure code (messages and
//! receive times in, counters and histograms out), no iceoryx2 and no clock, so that it is
//! tested without processes.
//!
//! - the hops of the chain ([`Hops`]), each in an hdrhistogram of nanoseconds;
//! - the frames that never produced a centre set ([`SeqSet`]: distinct sequence numbers);
//! - the vision error against the simulator's truth of each frame ([`TruthRing`],
//!   [`score_set`], [`CupErrors`]).

use servo_runtime::hist::Hist;
use shm_schema::{CentreSet, CupState, FrameMode, ViewTruth};
use std::collections::VecDeque;

/// A measured cup farther than this from every truth cup is a false cup, px.
pub const MATCH_RADIUS_PX: f32 = 3.0;

/// Truth cups closer than this to the frame's edge (px) are not scored: the detector may
/// rightly refuse a cup cut by, or touching, the frame.
pub const MIN_MARGIN_PX: f32 = 1.0;

/// Frames whose truth is kept for matching. At 1 kHz that is half a second: centre sets
/// come a few frames after their truth, or, when the truth is late, a few frames before.
pub const TRUTH_RING: usize = 512;

/// Centre sets kept waiting for their truth (the truth of a frame may arrive after its
/// centres: the two come from different publishers).
const PENDING_MAX: usize = 64;

/// Latency histograms of the chain, ns (reported in µs).
#[derive(Debug, Clone, Default)]
pub struct Hops {
    /// Frame published by camera-proc → centre set received here.
    pub published_to_centres: Hist,
    /// Mid-exposure → centre set received here.
    pub exposure_to_centres: Hist,
    /// Frame published → taken by vision-proc: the raw iceoryx2 hop inside the chain.
    pub frame_to_vision: Hist,
    /// Detection time per frame in vision-proc.
    pub vision_processing: Hist,
    /// Centre set published by vision-proc → received here.
    pub centres_to_servo: Hist,
    /// `published_to_centres` less the set's own processing time: what the two hops and
    /// vision-proc's handling around its algorithm cost.
    pub transport: Hist,
}

impl Hops {
    /// Records the hops of `set`, received at `receive_ns`.
    pub fn record(&mut self, set: &CentreSet, receive_ns: u64) {
        self.published_to_centres
            .record_between(set.t_frame_published_ns, receive_ns);
        self.exposure_to_centres.record_between(set.t_exposure_ns, receive_ns);
        self.frame_to_vision
            .record_between(set.t_frame_published_ns, set.t_frame_received_ns);
        if set.processing_ns > 0 {
            self.vision_processing.record(u64::from(set.processing_ns));
        }
        self.centres_to_servo.record_between(set.t_published_ns, receive_ns);
        self.transport
            .record_between(set.t_frame_published_ns + u64::from(set.processing_ns), receive_ns);
    }
}

/// Distinct sequence numbers seen, in constant memory: a bit window of [`SeqSet::WINDOW`]
/// sequence numbers below the highest seen. A number below the window is not counted
/// (`stale`): sets arrive within a few frames of their order, so only a restarted camera
/// (numbers from the start again) lands there.
#[derive(Debug, Clone, Default)]
pub struct SeqSet {
    /// Bit words; word 0 covers `base .. base + 64`.
    words: VecDeque<u64>,
    base: u64,
    started: bool,
    distinct: u64,
    duplicates: u64,
    stale: u64,
}

impl SeqSet {
    /// Sequence numbers remembered below the highest (65 s of frames at 1 kHz; 8 KiB).
    pub const WINDOW: u64 = 1 << 16;

    pub fn new() -> Self {
        Self::default()
    }

    /// Notes `seq`; returns true when it is new.
    pub fn insert(&mut self, seq: u64) -> bool {
        if !self.started {
            self.started = true;
            self.base = seq & !63;
        }
        if seq < self.base {
            self.stale += 1;
            return false;
        }
        let max_words = (Self::WINDOW / 64) as usize;
        let mut word = ((seq - self.base) / 64) as usize;
        if word >= 2 * max_words {
            // A jump beyond the window: nothing remembered is still inside it.
            self.words.clear();
            self.base = seq & !63;
            word = 0;
        }
        while word >= self.words.len() {
            self.words.push_back(0);
        }
        // Keep the window: drop whole words from the front.
        while self.words.len() > max_words {
            self.words.pop_front();
            self.base += 64;
            word -= 1;
        }
        let bit = 1u64 << ((seq - self.base) % 64);
        if self.words[word] & bit != 0 {
            self.duplicates += 1;
            return false;
        }
        self.words[word] |= bit;
        self.distinct += 1;
        true
    }

    /// How many distinct numbers were inserted.
    pub fn distinct(&self) -> u64 {
        self.distinct
    }

    /// Numbers seen twice (two vision instances on the same frame, say).
    pub fn duplicates(&self) -> u64 {
        self.duplicates
    }

    /// Numbers below the window, not counted.
    pub fn stale(&self) -> u64 {
        self.stale
    }
}

/// The recent frame truths by sequence number.
#[derive(Debug, Clone)]
pub struct TruthRing {
    slots: Vec<Option<ViewTruth>>,
    newest: u64,
}

impl Default for TruthRing {
    fn default() -> Self {
        Self::new()
    }
}

impl TruthRing {
    pub fn new() -> Self {
        Self {
            slots: vec![None; TRUTH_RING],
            newest: 0,
        }
    }

    pub fn insert(&mut self, truth: ViewTruth) {
        self.newest = self.newest.max(truth.seq);
        let i = (truth.seq % TRUTH_RING as u64) as usize;
        self.slots[i] = Some(truth);
    }

    /// The truth of frame `seq`, if still kept.
    pub fn get(&self, seq: u64) -> Option<&ViewTruth> {
        self.slots[(seq % TRUTH_RING as u64) as usize]
            .as_ref()
            .filter(|t| t.seq == seq)
    }

    /// The highest sequence number inserted.
    pub fn newest(&self) -> u64 {
        self.newest
    }
}

/// The vision error against the truth, over every scored centre set.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CupErrors {
    /// Measured cups matched to an eligible truth cup.
    pub matched: u64,
    /// Σ of squared errors, px².
    pub sum_sq_px2: f64,
    /// Σ of errors, px.
    pub sum_px: f64,
    /// Largest error, px.
    pub max_px: f64,
    /// Measured cups with no truth cup within [`MATCH_RADIUS_PX`], or a second one on the
    /// same truth cup.
    pub false_cups: u64,
    /// Eligible truth cups (margin ≥ [`MIN_MARGIN_PX`], not defective) with no measured cup.
    pub missed_cups: u64,
    /// Measured cups nearest an ineligible truth cup (cut by the frame or defective): not
    /// scored either way.
    pub ignored_cups: u64,
    /// Centre sets scored.
    pub sets: u64,
}

impl CupErrors {
    /// Root mean square error, px; `None` before any match.
    pub fn rms_px(&self) -> Option<f64> {
        (self.matched > 0).then(|| (self.sum_sq_px2 / self.matched as f64).sqrt())
    }

    pub fn mean_px(&self) -> Option<f64> {
        (self.matched > 0).then(|| self.sum_px / self.matched as f64)
    }

    pub fn max_px(&self) -> Option<f64> {
        (self.matched > 0).then_some(self.max_px)
    }
}

/// Scores the measured cups of `set` against `truth` (the same frame).
///
/// Each measured cup takes the nearest truth cup of the frame; within
/// [`MATCH_RADIUS_PX`] and eligible, its Euclidean distance is an error sample; nearest an
/// ineligible truth cup it is ignored; else (or when that truth cup already has its
/// measurement) it is a false cup. Eligible truth cups left without a measurement are
/// missed. Filled and rejected cups are not measurements and are not scored.
pub fn score_set(set: &CentreSet, truth: &ViewTruth, acc: &mut CupErrors) {
    score_set_with(set, truth, acc, |_| {});
}

/// [`score_set`], handing each error sample (px) to `on_error` too.
pub fn score_set_with(set: &CentreSet, truth: &ViewTruth, acc: &mut CupErrors, mut on_error: impl FnMut(f64)) {
    let cups = truth.cups();
    let eligible = |i: usize| cups[i].margin_px >= MIN_MARGIN_PX && truth.defective & (1 << i) == 0;
    let mut taken = [false; shm_schema::MAX_CUPS];
    for m in set.cups() {
        if CupState::from_u8(m.state) != Some(CupState::Measured) {
            continue;
        }
        let nearest = cups
            .iter()
            .enumerate()
            .map(|(i, t)| (i, (m.x_px - t.x_px).hypot(m.y_px - t.y_px)))
            .filter(|(_, d)| d.is_finite())
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match nearest {
            Some((i, d)) if d <= MATCH_RADIUS_PX && !taken[i] => {
                taken[i] = true;
                if eligible(i) {
                    let d = f64::from(d);
                    acc.matched += 1;
                    acc.sum_sq_px2 += d * d;
                    acc.sum_px += d;
                    acc.max_px = acc.max_px.max(d);
                    on_error(d);
                } else {
                    acc.ignored_cups += 1;
                }
            }
            _ => acc.false_cups += 1,
        }
    }
    acc.missed_cups += (0..cups.len()).filter(|&i| eligible(i) && !taken[i]).count() as u64;
    acc.sets += 1;
}

/// Everything measured on the centres and truth streams.
#[derive(Debug, Clone, Default)]
pub struct Collector {
    pub hops: Hops,
    pub seqs: SeqSet,
    pub truth: TruthRing,
    pub errors: CupErrors,
    /// Centre sets received.
    pub received: u64,
    /// ROI sets whose truth never came (or was already overwritten).
    pub sets_without_truth: u64,
    /// Non-ROI sets (not scored).
    pub sets_not_roi: u64,
    /// Centre sets received per second of the run, from `t0_ns`.
    pub per_second: Vec<u64>,
    /// Receive time of the last centre set, ns (0 = none yet).
    pub last_receive_ns: u64,
    t0_ns: u64,
    pending: VecDeque<CentreSet>,
}

impl Collector {
    /// A collector whose per-second counts start at `t0_ns`.
    pub fn new(t0_ns: u64) -> Self {
        Self {
            t0_ns,
            ..Default::default()
        }
    }

    pub fn on_truth(&mut self, truth: ViewTruth) {
        self.truth.insert(truth);
    }

    /// A centre set received at `receive_ns`.
    pub fn on_centres(&mut self, set: CentreSet, receive_ns: u64) {
        self.received += 1;
        self.last_receive_ns = receive_ns;
        let second = (receive_ns.saturating_sub(self.t0_ns) / 1_000_000_000) as usize;
        if self.per_second.len() <= second {
            self.per_second.resize(second + 1, 0);
        }
        self.per_second[second] += 1;
        self.seqs.insert(set.seq);
        if set.mode != FrameMode::Roi as u8 {
            // Homing's full frames: their hops are not the 1 kHz loop's.
            self.sets_not_roi += 1;
            return;
        }
        self.hops.record(&set, receive_ns);
        match self.truth.get(set.seq) {
            Some(t) => score_set(&set, t, &mut self.errors),
            None => {
                if self.pending.len() >= PENDING_MAX {
                    self.pending.pop_front();
                    self.sets_without_truth += 1;
                }
                self.pending.push_back(set);
            }
        }
    }

    /// Scores the sets whose truth has arrived since; gives up on those whose truth can no
    /// longer come (the ring has moved past them), or on all of them when `last`.
    pub fn settle(&mut self, last: bool) {
        let Self {
            pending,
            truth,
            errors,
            sets_without_truth,
            ..
        } = self;
        pending.retain(|set| {
            if let Some(t) = truth.get(set.seq) {
                score_set(set, t, errors);
                false
            } else if last || truth.newest() >= set.seq + TRUTH_RING as u64 / 2 {
                *sets_without_truth += 1;
                false
            } else {
                true
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::{CupCentre, TrueCup};

    fn truth(seq: u64, cups: &[(f32, f32, f32)], defective: u16) -> ViewTruth {
        let mut t = ViewTruth {
            seq,
            defective,
            count: cups.len() as u8,
            ..Default::default()
        };
        for (i, &(x, y, m)) in cups.iter().enumerate() {
            t.cups[i] = TrueCup {
                x_px: x,
                y_px: y,
                margin_px: m,
                row: 0,
                col: i as i16,
            };
        }
        t
    }

    fn set(seq: u64, cups: &[(f32, f32, CupState)]) -> CentreSet {
        let mut s = CentreSet {
            seq,
            mode: FrameMode::Roi as u8,
            ..Default::default()
        };
        for &(x, y, st) in cups {
            s.push(CupCentre {
                x_px: x,
                y_px: y,
                state: st as u8,
                ..Default::default()
            });
        }
        s
    }

    #[test]
    fn errors_false_missed_and_ignored_cups() {
        use CupState::*;
        // Truth: A eligible, B eligible, C cut by the frame (margin 0.5), D defective.
        let t = truth(
            7,
            &[
                (10.0, 10.0, 5.0),
                (50.0, 10.0, 5.0),
                (90.0, 10.0, 0.5),
                (10.0, 30.0, 5.0),
            ],
            0b1000,
        );
        let s = set(
            7,
            &[
                (10.3, 10.4, Measured), // A, 0.5 px
                (90.1, 10.0, Measured), // C: ignored
                (10.0, 30.0, Measured), // D: ignored
                (70.0, 10.0, Measured), // nothing within 3 px: false
                (50.0, 10.0, Filled),   // not a measurement: B stays missed
                (10.1, 10.0, Measured), // A again: false
            ],
        );
        let mut e = CupErrors::default();
        score_set(&s, &t, &mut e);
        assert_eq!(
            (e.matched, e.false_cups, e.missed_cups, e.ignored_cups, e.sets),
            (1, 2, 1, 2, 1)
        );
        assert!((e.rms_px().expect("rms") - 0.5).abs() < 1e-6);
        assert!((e.max_px().expect("max") - 0.5).abs() < 1e-6);
        assert_eq!(CupErrors::default().rms_px(), None);
    }

    #[test]
    fn rms_over_several_cups() {
        let t = truth(1, &[(10.0, 10.0, 5.0), (50.0, 10.0, 5.0)], 0);
        let s = set(1, &[(10.3, 10.0, CupState::Measured), (50.0, 10.4, CupState::Measured)]);
        let mut e = CupErrors::default();
        score_set(&s, &t, &mut e);
        let rms = e.rms_px().expect("rms");
        assert!((rms - ((0.09 + 0.16) / 2.0f64).sqrt()).abs() < 1e-6, "{rms}");
        assert_eq!(e.missed_cups, 0);
    }

    #[test]
    fn seq_set_counts_distinct_in_a_window() {
        let mut s = SeqSet::new();
        for q in [5, 6, 6, 8, 7, 5] {
            s.insert(q);
        }
        assert_eq!((s.distinct(), s.duplicates()), (4, 2));
        // Far ahead: the window moves, old numbers become stale.
        assert!(s.insert(5 + 3 * SeqSet::WINDOW));
        assert!(!s.insert(6));
        assert_eq!((s.distinct(), s.stale()), (5, 1));
        // A long steady stream stays in constant memory and counts exactly.
        let mut s = SeqSet::new();
        for q in 0..300_000u64 {
            s.insert(q);
        }
        assert_eq!(s.distinct(), 300_000);
        assert!(s.words.len() <= (SeqSet::WINDOW / 64) as usize);
    }

    #[test]
    fn a_set_waits_for_its_late_truth() {
        let mut c = Collector::new(0);
        let t = truth(3, &[(10.0, 10.0, 5.0)], 0);
        c.on_centres(set(3, &[(10.0, 10.2, CupState::Measured)]), 2_500_000_000);
        assert_eq!(c.errors.sets, 0);
        c.on_truth(t);
        c.settle(false);
        assert_eq!((c.errors.sets, c.errors.matched, c.sets_without_truth), (1, 1, 0));
        assert_eq!(c.per_second, vec![0, 0, 1]);
        // A set whose truth never comes is given up at the end.
        c.on_centres(set(9, &[]), 2_600_000_000);
        c.settle(false);
        assert_eq!(c.sets_without_truth, 0);
        c.settle(true);
        assert_eq!(c.sets_without_truth, 1);
        assert_eq!(c.seqs.distinct(), 2);
    }

    #[test]
    fn hops_from_the_stamps() {
        let mut h = Hops::default();
        let s = CentreSet {
            t_exposure_ns: 1_000_000,
            t_frame_published_ns: 1_300_000,
            t_frame_received_ns: 1_320_000,
            t_published_ns: 1_340_000,
            processing_ns: 15_000,
            ..Default::default()
        };
        h.record(&s, 1_350_000);
        let us = |x: &Hist| x.stats_us().p50;
        assert!((us(&h.published_to_centres) - 50.0).abs() < 0.1);
        assert!((us(&h.exposure_to_centres) - 350.0).abs() < 0.5);
        assert!((us(&h.frame_to_vision) - 20.0).abs() < 0.1);
        assert!((us(&h.vision_processing) - 15.0).abs() < 0.1);
        assert!((us(&h.centres_to_servo) - 10.0).abs() < 0.1);
    }
}
