//! When a child that crashed is started again: exponential backoff and a restart budget.
//! Pure: exits and times in, decisions out.
//!
//! A child that dies before it was ever ready (a bad configuration, a missing device, a
//! binary that cannot start) is not restarted: starting it again would fail the same way.
//! One that dies after it ran is restarted after a backoff that doubles with each restart
//! in a row (from `backoff_ms`, capped at `backoff_max_ms`; a child that ran for `stable_s`
//! after it got ready starts the doubling over), and at most `budget` times within
//! `window_s`.
//!
//! A child killed from outside (SIGKILL) is started again after `backoff_ms` whatever it
//! had done, within the same budget: a kill says nothing about the child.
//!
//! Stability is counted from ready, not from the spawn: a crash loop is a process that dies
//! on its first frames, and one that did its work for a while and was then killed is not one
//! (under `--chaos`, with kills a few hundred ms apart, counting from the spawn over a
//! second doubled one vision-proc's backoff to 640 ms and its recovery to 720 ms).

use std::collections::VecDeque;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RestartPolicy {
    pub backoff_ms: f64,
    pub backoff_max_ms: f64,
    pub budget: u32,
    pub window_s: f64,
    pub stable_s: f64,
}

impl Default for RestartPolicy {
    fn default() -> Self {
        // The first restart comes quickly (the job is waiting: control's blind limit is
        // 50 ms); a process that keeps dying soon after it got ready waits longer each
        // time, and ten within a minute is a fault, not bad luck. A quarter of a second of
        // work (250 frames) is a stable run: a crash then is a new one.
        Self {
            backoff_ms: 10.0,
            backoff_max_ms: 1_000.0,
            budget: 10,
            window_s: 60.0,
            stable_s: 0.25,
        }
    }
}

/// What to do about a child that exited.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    /// Start it again at this time, ns; the n-th restart.
    RestartAt { t_ns: u64, n: u32 },
    /// Not again: why.
    GiveUp(String),
}

/// One child's restarts.
#[derive(Debug, Clone, Default)]
pub struct Restarts {
    /// Times of the restarts within the window, ns.
    recent: VecDeque<u64>,
    /// Restarts in a row without a stable run between them.
    in_a_row: u32,
    pub total: u32,
}

impl Restarts {
    /// The child exited at `now_ns`; `ready_ns`: when it first reported ready, `None` if it
    /// never did.
    pub fn on_exit(&mut self, p: &RestartPolicy, now_ns: u64, ready_ns: Option<u64>) -> Decision {
        let Some(ready_ns) = ready_ns else {
            return Decision::GiveUp(
                "it exited before it was ready: a configuration or start-up error, not retried".into(),
            );
        };
        if now_ns.saturating_sub(ready_ns) as f64 >= p.stable_s * 1e9 {
            self.in_a_row = 0;
        }
        let delay_ms = (p.backoff_ms * 2f64.powi(self.in_a_row.min(30) as i32)).min(p.backoff_max_ms);
        let d = self.admit(p, now_ns, delay_ms);
        if matches!(d, Decision::RestartAt { .. }) {
            self.in_a_row += 1;
        }
        d
    }

    /// The child was killed from outside at `now_ns` (SIGKILL: an operator, the OOM
    /// killer, chaos mode): started again after `backoff_ms`, within the budget. A kill
    /// is no sign of a crash loop (the doubling is for a process that dies by itself, and
    /// under `--chaos` it put a fifth kill in a row 160 ms from its restart), nor of a
    /// configuration error (one killed before it was ready is started again too). It
    /// leaves the count in a row as it was.
    pub fn on_kill(&mut self, p: &RestartPolicy, now_ns: u64) -> Decision {
        self.admit(p, now_ns, p.backoff_ms.min(p.backoff_max_ms))
    }

    /// A restart `delay_ms` from `now_ns`, if the budget has room.
    fn admit(&mut self, p: &RestartPolicy, now_ns: u64, delay_ms: f64) -> Decision {
        let window_ns = (p.window_s * 1e9) as u64;
        while self
            .recent
            .front()
            .is_some_and(|&t| now_ns.saturating_sub(t) >= window_ns)
        {
            self.recent.pop_front();
        }
        if self.recent.len() as u32 >= p.budget {
            return Decision::GiveUp(format!(
                "{} restarts within {} s: the restart budget is spent",
                self.recent.len(),
                p.window_s
            ));
        }
        self.total += 1;
        self.recent.push_back(now_ns);
        Decision::RestartAt {
            t_ns: now_ns + (delay_ms * 1e6) as u64,
            n: self.total,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;
    const MS: u64 = 1_000_000;

    /// A policy with round figures (the defaults may change).
    fn policy() -> RestartPolicy {
        RestartPolicy {
            backoff_ms: 20.0,
            backoff_max_ms: 2_000.0,
            budget: 5,
            window_s: 60.0,
            stable_s: 10.0,
        }
    }

    #[test]
    fn backoff_doubles_in_a_row_and_starts_over_after_a_stable_run() {
        let p = policy();
        let mut r = Restarts::default();
        let mut t = 100 * S;
        let mut delays = Vec::new();
        for _ in 0..4 {
            match r.on_exit(&p, t, Some(t - S)) {
                Decision::RestartAt { t_ns, .. } => delays.push((t_ns - t) / MS),
                d => panic!("{d:?}"),
            }
            t += 2 * S;
        }
        assert_eq!(delays, [20, 40, 80, 160]);
        // A run of 10 s: the doubling starts over.
        t += 30 * S;
        assert_eq!(
            r.on_exit(&p, t, Some(t - 11 * S)),
            Decision::RestartAt {
                t_ns: t + 20 * MS,
                n: 5
            }
        );
        // The cap.
        let mut r = Restarts::default();
        let p = RestartPolicy { budget: 100, ..p };
        let mut last = 0;
        for k in 0..12 {
            if let Decision::RestartAt { t_ns, .. } = r.on_exit(&p, k * S, Some(k * S)) {
                last = t_ns - k * S;
            }
        }
        assert_eq!(last, 2_000 * MS);
    }

    #[test]
    fn stability_counts_from_ready_not_from_the_spawn() {
        let p = RestartPolicy {
            stable_s: 0.25,
            budget: 100,
            ..policy()
        };
        let mut r = Restarts::default();
        let mut delays = Vec::new();
        // Killed 0.3 s after ready each time (the spawn 0.5 s before that): no doubling.
        for k in 1..=4 {
            let t = k * S;
            if let Decision::RestartAt { t_ns, .. } = r.on_exit(&p, t, Some(t - 300 * MS)) {
                delays.push((t_ns - t) / MS);
            }
        }
        assert_eq!(delays, [20, 20, 20, 20]);
        // Dying 50 ms after ready, again and again, is a crash loop (the restart before the
        // first of them counts: it did not give a stable run).
        delays.clear();
        for k in 5..=8 {
            let t = k * S;
            if let Decision::RestartAt { t_ns, .. } = r.on_exit(&p, t, Some(t - 50 * MS)) {
                delays.push((t_ns - t) / MS);
            }
        }
        assert_eq!(delays, [40, 80, 160, 320]);
    }

    #[test]
    fn a_kill_restarts_at_the_base_backoff_within_the_budget_and_leaves_the_doubling() {
        let p = policy();
        let mut r = Restarts::default();
        // Two crashes soon after ready: 20, then 40 ms.
        for (k, want) in [(1, 20), (2, 40)] {
            match r.on_exit(&p, k * S, Some(k * S - 10 * MS)) {
                Decision::RestartAt { t_ns, .. } => assert_eq!((t_ns - k * S) / MS, want),
                d => panic!("{d:?}"),
            }
        }
        // Kills, even soon after ready or before it: the base backoff each time.
        for k in 3..=4 {
            match r.on_kill(&p, k * S) {
                Decision::RestartAt { t_ns, .. } => assert_eq!((t_ns - k * S) / MS, 20),
                d => panic!("{d:?}"),
            }
        }
        // The next crash doubles on from where the crashes left it.
        match r.on_exit(&p, 5 * S, Some(5 * S - 10 * MS)) {
            Decision::RestartAt { t_ns, n } => assert_eq!(((t_ns - 5 * S) / MS, n), (80, 5)),
            d => panic!("{d:?}"),
        }
        // The budget (5 within the window) counts kills too.
        assert!(matches!(r.on_kill(&p, 6 * S), Decision::GiveUp(_)));
    }

    #[test]
    fn the_budget_bounds_restarts_within_the_window_and_a_start_failure_is_not_retried() {
        let p = policy();
        let mut r = Restarts::default();
        for k in 0..5 {
            assert!(matches!(
                r.on_exit(&p, (k + 1) * S, Some(k * S)),
                Decision::RestartAt { .. }
            ));
        }
        assert!(matches!(r.on_exit(&p, 6 * S, Some(5 * S)), Decision::GiveUp(_)));
        // A minute after the first restarts the budget is back.
        assert!(matches!(
            r.on_exit(&p, 62 * S, Some(61 * S)),
            Decision::RestartAt { .. }
        ));
        let mut r = Restarts::default();
        match r.on_exit(&p, S, None) {
            Decision::GiveUp(why) => assert!(why.contains("before it was ready"), "{why}"),
            d => panic!("{d:?}"),
        }
        assert_eq!(r.total, 0);
    }
}
