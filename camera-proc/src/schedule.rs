//! The frame clock: slot k's exposure ends at t0 + k·period (absolute times, so no drift
//! accumulates from late wake-ups). A slot whose exposure ended more than one period ago
//! when the source gets to it is not taken: a real camera overwrites a buffer the host did
//! not fetch in time. Such frames are *lost* and counted; a frame published later than the
//! tolerance after its exposure ended is *late* and counted. Neither is ever silent.

/// Slot timing and the loss/lateness counters of one mode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schedule {
    t0_ns: u64,
    period_ns: u64,
    exposure_ns: u64,
    late_after_ns: u64,
    /// The next slot to take.
    next: u64,
    /// Frames never taken (their slot had passed).
    pub lost: u64,
    /// Frames published later than the tolerance after their exposure ended.
    pub late: u64,
}

/// One frame to take.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Slot {
    /// Slot number since the schedule started.
    pub index: u64,
    pub t_start_ns: u64,
    pub t_end_ns: u64,
    /// Mid-exposure: the frame's time (DESIGN.md §3).
    pub t_mid_ns: u64,
}

impl Schedule {
    /// Slots from `t0_ns` (the first exposure ends one period later).
    pub fn new(t0_ns: u64, period_ns: u64, exposure_ns: u64, late_after_ns: u64) -> Self {
        assert!(
            period_ns > 0 && exposure_ns <= period_ns,
            "exposure longer than the period"
        );
        Self {
            t0_ns,
            period_ns,
            exposure_ns,
            late_after_ns,
            next: 1,
            lost: 0,
            late: 0,
        }
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    fn slot(&self, index: u64) -> Slot {
        let t_end_ns = self.t0_ns + index * self.period_ns;
        Slot {
            index,
            t_start_ns: t_end_ns - self.exposure_ns,
            t_end_ns,
            t_mid_ns: t_end_ns - self.exposure_ns / 2,
        }
    }

    /// When the next slot's exposure ends: sleep until then.
    pub fn next_end_ns(&self) -> u64 {
        self.slot(self.next).t_end_ns
    }

    /// The slot to take at `now_ns` (after sleeping until [`Self::next_end_ns`]). Slots
    /// whose successor has also ended are skipped and counted as lost: the newest ended
    /// slot is taken.
    pub fn take(&mut self, now_ns: u64) -> Slot {
        let mut index = self.next;
        if now_ns > self.t0_ns {
            let newest_ended = (now_ns - self.t0_ns) / self.period_ns;
            if newest_ended > index {
                self.lost += newest_ended - index;
                index = newest_ended;
            }
        }
        self.next = index + 1;
        self.slot(index)
    }

    /// Records that a taken slot's frame could not be made (no stage truth, a source error):
    /// it is lost like a skipped one.
    pub fn failed(&mut self, _slot: &Slot) {
        self.lost += 1;
    }

    /// Records when slot's frame was published; returns whether it was late.
    pub fn published(&mut self, slot: &Slot, t_published_ns: u64) -> bool {
        let late = t_published_ns > slot.t_end_ns + self.late_after_ns;
        self.late += late as u64;
        late
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn on_time_slots_follow_each_other() {
        let mut s = Schedule::new(10 * MS, MS, 200_000, 500_000);
        for k in 1..=5 {
            assert_eq!(s.next_end_ns(), 10 * MS + k * MS);
            let slot = s.take(s.next_end_ns() + 30_000);
            assert_eq!(slot.index, k);
            assert_eq!(slot.t_mid_ns, slot.t_end_ns - 100_000);
            assert!(!s.published(&slot, slot.t_end_ns + 80_000));
        }
        assert_eq!((s.lost, s.late), (0, 0));
    }

    #[test]
    fn a_stall_loses_the_passed_slots_and_counts_them() {
        let mut s = Schedule::new(0, MS, 200_000, 500_000);
        let a = s.take(MS + 10);
        assert!(!s.published(&a, MS + 100_000));
        // Stalled 3.5 periods: slots 2, 3 ended unseen; slot 4 is the newest ended.
        let b = s.take(4 * MS + 500_000);
        assert_eq!(b.index, 4);
        assert_eq!(s.lost, 2);
        assert!(s.published(&b, 4 * MS + 600_000));
        assert_eq!(s.late, 1);
        assert_eq!(s.next_end_ns(), 5 * MS);
    }

    #[test]
    fn a_slightly_late_wake_takes_the_due_slot() {
        let mut s = Schedule::new(0, MS, 200_000, 500_000);
        let a = s.take(MS + 900_000);
        assert_eq!((a.index, s.lost), (1, 0));
    }
}
