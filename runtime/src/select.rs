//! Which centre set of a frame counts, when several vision instances measure it.
//!
//! Every vision instance publishes a set for each frame on `vision/centres`. servo names
//! the active instance on `vision/active` ([`VisionActive`]); a reader takes the active
//! instance's set of each frame as it comes, in frame order. The other instances stand by:
//! a standby set is held, and taken for its frame only when the active instance has not
//! delivered that frame's within `failover_ns` of it (its deadline), or has delivered a
//! later frame's instead. So a dead or stalled active instance costs the reader at most
//! `failover_ns` per frame and no frame, and a swap (a new active instance running another
//! algorithm) changes the reader's sets at one frame boundary, not back and forth.
//!
//! Pure: the caller passes the time, and waits at most until [`Selector::due_ns`].

use shm_schema::{CentreSet, VisionActive};
use std::collections::VecDeque;

/// Standby sets held at most (one per frame; after a stall of the active instance the
/// oldest is taken when a newer comes).
const HELD_MAX: usize = 8;

/// See the module documentation.
#[derive(Debug)]
pub struct Selector {
    rule: VisionActive,
    failover_ns: u64,
    /// The last frame taken (0 = none).
    last_taken: u64,
    /// Standby sets not yet taken, by frame, with when they came, ns.
    held: VecDeque<(CentreSet, u64)>,
    /// The algorithm of the last active set taken: of two standby sets of a frame the one
    /// measured the same way is held (during a swap the standbys differ).
    active_algorithm: Option<u8>,
    /// Frames taken from a standby instance.
    pub failovers: u64,
}

impl Selector {
    /// Instance 0 active until the first [`VisionActive`]; a standby set is taken
    /// `failover_ns` after it came if the active's has not.
    pub fn new(failover_ns: u64) -> Self {
        Self {
            rule: VisionActive::default(),
            failover_ns,
            last_taken: 0,
            held: VecDeque::with_capacity(HELD_MAX),
            active_algorithm: None,
            failovers: 0,
        }
    }

    /// Frames up to `seq` are behind the reader (a take-over starts after its
    /// predecessor's last frame).
    pub fn skip_to(&mut self, seq: u64) {
        self.last_taken = self.last_taken.max(seq);
        self.held.retain(|(s, _)| s.seq > seq);
    }

    /// The rule servo published.
    pub fn set_rule(&mut self, rule: VisionActive) {
        self.rule = rule;
    }

    pub fn rule(&self) -> VisionActive {
        self.rule
    }

    /// The last frame taken (0 = none).
    pub fn last_taken(&self) -> u64 {
        self.last_taken
    }

    /// A set that came at `now_ns`: `take` is called with the sets to use now, in frame
    /// order (none, the set itself, or held standby sets of earlier frames first).
    pub fn offer(&mut self, set: CentreSet, now_ns: u64, mut take: impl FnMut(CentreSet)) {
        if set.seq <= self.last_taken {
            return;
        }
        if set.instance == self.rule.for_frame(set.seq) {
            // Earlier frames the active instance skipped: their standby sets first.
            self.take_through(set.seq - 1, &mut take);
            self.held.retain(|(h, _)| h.seq != set.seq);
            self.last_taken = set.seq;
            self.active_algorithm = Some(set.algorithm);
            take(set);
            return;
        }
        // A standby set: held in frame order, one per frame.
        if let Some((h, _)) = self.held.iter_mut().find(|(h, _)| h.seq == set.seq) {
            let same = |a: u8| self.active_algorithm == Some(a);
            if same(set.algorithm) && !same(h.algorithm) {
                *h = set;
            }
            return;
        }
        if self.held.len() == HELD_MAX {
            if let Some((h, _)) = self.held.pop_front() {
                self.take_standby(h, &mut take);
            }
            if set.seq <= self.last_taken {
                return;
            }
        }
        let at = self
            .held
            .iter()
            .position(|(h, _)| h.seq > set.seq)
            .unwrap_or(self.held.len());
        self.held.insert(at, (set, now_ns));
    }

    /// Held standby sets whose deadline has passed by `now_ns`, in frame order.
    pub fn poll(&mut self, now_ns: u64, mut take: impl FnMut(CentreSet)) {
        while let Some(&(h, t)) = self.held.front() {
            if now_ns < t.saturating_add(self.failover_ns) {
                break;
            }
            self.held.pop_front();
            self.take_standby(h, &mut take);
        }
    }

    /// Held standby sets up to frame `seq`, whatever their deadline (a reader that learns
    /// that frame `seq` was used elsewhere: print-proc, from control's state).
    pub fn take_through(&mut self, seq: u64, mut take: impl FnMut(CentreSet)) {
        while let Some(&(h, _)) = self.held.front() {
            if h.seq > seq {
                break;
            }
            self.held.pop_front();
            self.take_standby(h, &mut take);
        }
    }

    /// When the oldest held standby set is due (None: nothing held).
    pub fn due_ns(&self) -> Option<u64> {
        self.held.front().map(|&(_, t)| t.saturating_add(self.failover_ns))
    }

    fn take_standby(&mut self, set: CentreSet, take: &mut impl FnMut(CentreSet)) {
        if set.seq <= self.last_taken {
            return;
        }
        self.last_taken = set.seq;
        self.failovers += 1;
        take(set);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FAILOVER: u64 = 300_000;

    fn set(seq: u64, instance: u32) -> CentreSet {
        CentreSet {
            seq,
            instance,
            ..Default::default()
        }
    }

    fn offer(s: &mut Selector, seq: u64, instance: u32, now: u64) -> Vec<(u64, u32)> {
        let mut out = Vec::new();
        s.offer(set(seq, instance), now, |c| out.push((c.seq, c.instance)));
        out
    }

    fn poll(s: &mut Selector, now: u64) -> Vec<(u64, u32)> {
        let mut out = Vec::new();
        s.poll(now, |c| out.push((c.seq, c.instance)));
        out
    }

    #[test]
    fn the_active_instance_counts_and_the_standby_waits_for_its_deadline() {
        let mut s = Selector::new(FAILOVER);
        // The standby's set comes first: held, not taken.
        assert_eq!(offer(&mut s, 1, 1, 1_000), vec![]);
        assert_eq!(s.due_ns(), Some(1_000 + FAILOVER));
        assert_eq!(offer(&mut s, 1, 0, 50_000), vec![(1, 0)]);
        assert_eq!(s.due_ns(), None);
        assert_eq!(poll(&mut s, 10_000_000), vec![]);
        // The active's first, then the standby's of the same frame: dropped.
        assert_eq!(offer(&mut s, 2, 0, 1_001_000), vec![(2, 0)]);
        assert_eq!(offer(&mut s, 2, 1, 1_002_000), vec![]);
        assert_eq!(s.due_ns(), None);
        assert_eq!(s.failovers, 0);
    }

    #[test]
    fn a_dead_active_instance_costs_no_frame_only_the_deadline() {
        let mut s = Selector::new(FAILOVER);
        assert_eq!(offer(&mut s, 1, 0, 0), vec![(1, 0)]);
        // Instance 0 dies: each frame's standby set is taken at its deadline.
        for seq in 2..6u64 {
            let t = seq * 1_000_000;
            assert_eq!(offer(&mut s, seq, 1, t), vec![]);
            assert_eq!(poll(&mut s, t + FAILOVER - 1), vec![]);
            assert_eq!(poll(&mut s, t + FAILOVER), vec![(seq, 1)]);
        }
        assert_eq!(s.failovers, 4);
        // servo names instance 1 active from frame 6: no wait any more.
        s.set_rule(VisionActive {
            seq: 1,
            from_frame: 6,
            active: 1,
            previous: 0,
        });
        assert_eq!(offer(&mut s, 6, 1, 6_000_000), vec![(6, 1)]);
        // The restarted instance 0 now stands by.
        assert_eq!(offer(&mut s, 7, 0, 7_000_000), vec![]);
        assert_eq!(offer(&mut s, 7, 1, 7_000_100), vec![(7, 1)]);
        assert_eq!(s.failovers, 4);
    }

    #[test]
    fn of_two_standby_sets_the_one_measured_like_the_active_is_held() {
        let mut s = Selector::new(FAILOVER);
        let with = |seq, instance, algorithm| CentreSet {
            algorithm,
            ..set(seq, instance)
        };
        let mut out = Vec::new();
        s.offer(with(1, 0, 3), 0, |c| out.push(c));
        s.offer(with(2, 2, 2), 1_000_000, |c| out.push(c));
        s.offer(with(2, 1, 3), 1_001_000, |c| out.push(c));
        s.offer(with(2, 3, 2), 1_002_000, |c| out.push(c));
        assert_eq!(s.due_ns(), Some(1_000_000 + FAILOVER));
        s.poll(u64::MAX, |c| out.push(c));
        let got: Vec<_> = out.iter().map(|c| (c.seq, c.instance, c.algorithm)).collect();
        assert_eq!(got, vec![(1, 0, 3), (2, 1, 3)]);
    }

    #[test]
    fn a_frame_the_active_instance_skipped_is_taken_from_the_standby_before_its_next() {
        let mut s = Selector::new(FAILOVER);
        assert_eq!(offer(&mut s, 3, 1, 0), vec![]);
        assert_eq!(offer(&mut s, 4, 1, 10), vec![]);
        // The active's frame 4 comes (it skipped 3): 3 from the standby, then its own 4.
        assert_eq!(offer(&mut s, 4, 0, 20), vec![(3, 1), (4, 0)]);
        assert_eq!(s.due_ns(), None);
        assert_eq!(poll(&mut s, u64::MAX), vec![]);
        // A reader told that frames up to 6 were used takes the held ones at once.
        assert_eq!(offer(&mut s, 5, 1, 30), vec![]);
        assert_eq!(offer(&mut s, 6, 1, 40), vec![]);
        assert_eq!(offer(&mut s, 7, 1, 50), vec![]);
        let mut out = Vec::new();
        s.take_through(6, |c| out.push(c.seq));
        assert_eq!(out, vec![5, 6]);
        assert_eq!(s.due_ns(), Some(50 + FAILOVER));
    }

    #[test]
    fn a_swap_changes_the_sets_at_one_frame_boundary() {
        let mut s = Selector::new(FAILOVER);
        s.set_rule(VisionActive {
            seq: 1,
            from_frame: 10,
            active: 2,
            previous: 0,
        });
        let mut taken = Vec::new();
        for seq in 8..13u64 {
            let t = seq * 1_000_000;
            // Every instance publishes every frame, in changing order.
            let order: [u32; 3] = if seq % 2 == 0 { [2, 1, 0] } else { [0, 1, 2] };
            for (k, inst) in order.into_iter().enumerate() {
                taken.extend(offer(&mut s, seq, inst, t + k as u64 * 1_000));
            }
            taken.extend(poll(&mut s, t + 900_000));
        }
        assert_eq!(taken, vec![(8, 0), (9, 0), (10, 2), (11, 2), (12, 2)]);
        assert_eq!(s.failovers, 0);
    }

    #[test]
    fn after_a_stall_the_held_sets_are_taken_in_order_and_never_twice() {
        let mut s = Selector::new(FAILOVER);
        s.skip_to(100);
        assert_eq!(offer(&mut s, 100, 1, 0), vec![]);
        assert_eq!(s.due_ns(), None);
        // The standby delivers a backlog at once: more than can be held.
        let mut taken = Vec::new();
        for seq in 101..=112u64 {
            taken.extend(offer(&mut s, seq, 1, 1_000));
        }
        assert_eq!(taken, (101..=104).map(|q| (q, 1)).collect::<Vec<_>>());
        // The active comes back at frame 108: 105..107 from the standby first.
        assert_eq!(
            offer(&mut s, 108, 0, 2_000),
            vec![(105, 1), (106, 1), (107, 1), (108, 0)]
        );
        assert_eq!(offer(&mut s, 106, 0, 2_100), vec![]);
        assert_eq!(
            poll(&mut s, 1_000 + FAILOVER),
            (109..=112).map(|q| (q, 1)).collect::<Vec<_>>()
        );
        assert_eq!(s.last_taken(), 112);
    }
}
