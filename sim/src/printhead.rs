//! The printhead: fires drops at commanded times, and what each drop does on the true
//! substrate.
//!
//! A fire command names a cup and a time; a later command with the same id corrects the
//! time or cancels it, until the fire. Each id fires at most once. The drop leaves the
//! nozzle at the commanded time plus the head's timing jitter, flies for the flight time
//! (gap / drop speed) while the substrate moves on, and lands where the nozzle points at
//! that moment, plus the drop's own direction error (an angle times the gap). The *aim*
//! error is where the nozzle pointed at landing against the cup's true centre: what the
//! machine controls; the *landed* error adds the drop's direction.

use crate::rng::Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PrintheadConfig {
    /// 1σ timing jitter of a fire, µs (a piezo driver's trigger: about 1 µs).
    pub jitter_us: f64,
    /// Nozzle to substrate, µm (0.5 mm is usual for display printing).
    pub gap_um: f64,
    /// Drop speed, m/s (5 m/s: a flight of 100 µs over 0.5 mm).
    pub drop_speed_m_s: f64,
    /// 1σ of the drop's direction, mrad per axis (a good nozzle: ~1 mrad, 0.5 µm at 0.5 mm).
    pub direction_mrad: f64,
}

impl Default for PrintheadConfig {
    fn default() -> Self {
        Self {
            jitter_us: 1.0,
            gap_um: 500.0,
            drop_speed_m_s: 5.0,
            direction_mrad: 1.0,
        }
    }
}

impl PrintheadConfig {
    pub fn flight_ns(&self) -> u64 {
        (self.gap_um / self.drop_speed_m_s * 1e3).round() as u64
    }

    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !(ok(self.jitter_us) && ok(self.gap_um) && ok(self.direction_mrad)) {
            return Err("sim.printhead: jitter_us, gap_um and direction_mrad must be ≥ 0".into());
        }
        if !(self.drop_speed_m_s.is_finite() && self.drop_speed_m_s > 0.0) {
            return Err("sim.printhead.drop_speed_m_s: must be > 0".into());
        }
        Ok(())
    }
}

/// A fire command as the printhead receives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Order {
    pub fire_id: u64,
    pub row: i32,
    pub col: i32,
    pub t_fire_ns: u64,
    pub revision: u32,
    pub cancel: bool,
}

/// A fire as the printhead holds it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fire {
    pub fire_id: u64,
    pub row: i32,
    pub col: i32,
    pub t_scheduled_ns: u64,
    pub revision: u32,
    /// The command came after its time: fired on arrival.
    pub late: bool,
}

/// A drop that has landed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drop {
    pub fire: Fire,
    pub t_fired_ns: u64,
    pub t_landed_ns: u64,
    /// Where the drop's direction error moved it, µm (substrate axes, added to the aim).
    pub direction_um: [f64; 2],
    /// A second fire of the same cup.
    pub double: bool,
}

#[derive(Debug)]
pub struct Printhead {
    cfg: PrintheadConfig,
    noise: Rng,
    pending: HashMap<u64, Fire>,
    fired_ids: HashMap<u64, ()>,
    fired_cups: HashMap<(i32, i32), u32>,
}

impl Printhead {
    pub fn new(cfg: PrintheadConfig, seed: u64) -> Self {
        Self {
            cfg,
            noise: Rng::new(seed).fork(41),
            pending: HashMap::new(),
            fired_ids: HashMap::new(),
            fired_cups: HashMap::new(),
        }
    }

    pub fn config(&self) -> &PrintheadConfig {
        &self.cfg
    }

    /// A fire command received at `now_ns`: schedule, correct (a newer revision) or cancel.
    /// One for a time already past fires at once (`late`). An id already fired is ignored.
    pub fn command(&mut self, o: Order, now_ns: u64) {
        if self.fired_ids.contains_key(&o.fire_id) {
            return;
        }
        if let Some(f) = self.pending.get(&o.fire_id) {
            if o.revision < f.revision {
                return;
            }
        }
        if o.cancel {
            self.pending.remove(&o.fire_id);
            return;
        }
        let late = o.t_fire_ns < now_ns;
        self.pending.insert(
            o.fire_id,
            Fire {
                fire_id: o.fire_id,
                row: o.row,
                col: o.col,
                t_scheduled_ns: if late { now_ns } else { o.t_fire_ns },
                revision: o.revision,
                late,
            },
        );
    }

    /// The drops that have landed by `now_ns` (fired at their time plus jitter, flight
    /// added), oldest first.
    pub fn land(&mut self, now_ns: u64, out: &mut Vec<Drop>) {
        let flight = self.cfg.flight_ns();
        let mut due: Vec<Fire> = self
            .pending
            .values()
            .filter(|f| f.t_scheduled_ns + flight + 10_000 <= now_ns)
            .copied()
            .collect();
        due.sort_by_key(|f| (f.t_scheduled_ns, f.fire_id));
        for f in due {
            self.pending.remove(&f.fire_id);
            self.fired_ids.insert(f.fire_id, ());
            let jitter = self.noise.normal() * self.cfg.jitter_us * 1e3;
            let t_fired = (f.t_scheduled_ns as f64 + jitter).max(0.0) as u64;
            let sigma = self.cfg.direction_mrad * 1e-3 * self.cfg.gap_um;
            let direction_um = [self.noise.normal() * sigma, self.noise.normal() * sigma];
            let n = self.fired_cups.entry((f.row, f.col)).or_insert(0);
            *n += 1;
            out.push(Drop {
                fire: f,
                t_fired_ns: t_fired,
                t_landed_ns: t_fired + flight,
                direction_um,
                double: *n > 1,
            });
        }
    }

    /// The printhead's enable went off (the drive's fault output, wired to it): the
    /// trigger's queue is cleared. Every fire waiting was planned on a path the stage has
    /// left (the drive braked it), whenever it was due; fires commanded after the enable is
    /// back are taken. Returns how many were dropped.
    pub fn disable(&mut self) -> usize {
        let n = self.pending.len();
        self.pending.clear();
        n
    }

    /// Fires waiting for their time.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_enable_going_off_drops_every_fire_waiting_and_takes_the_ones_commanded_after() {
        let mut h = Printhead::new(PrintheadConfig::default(), 1);
        let ms = 1_000_000;
        let order = |fire_id, t_fire_ns| Order {
            fire_id,
            row: 0,
            col: fire_id as i32,
            t_fire_ns,
            revision: 0,
            cancel: false,
        };
        // Due in 1 ms and in 30 ms (scheduled ahead on the path): both dropped.
        h.command(order(1, 2 * ms), ms);
        h.command(order(2, 31 * ms), ms);
        assert_eq!(h.disable(), 2);
        assert_eq!(h.pending(), 0);
        // Commanded once the enable is back: fired.
        h.command(order(3, 40 * ms), 35 * ms);
        let mut out = Vec::new();
        h.land(50 * ms, &mut out);
        assert_eq!(out.iter().map(|d| d.fire.fire_id).collect::<Vec<_>>(), [3]);
    }

    #[test]
    fn fires_once_per_id_at_the_corrected_time_and_not_when_cancelled() {
        let mut h = Printhead::new(PrintheadConfig::default(), 1);
        let ms = 1_000_000;
        h.command(
            Order {
                fire_id: 1,
                row: 0,
                col: 0,
                t_fire_ns: 10 * ms,
                revision: 0,
                cancel: false,
            },
            ms,
        );
        h.command(
            Order {
                fire_id: 1,
                row: 0,
                col: 0,
                t_fire_ns: 11 * ms,
                revision: 1,
                cancel: false,
            },
            2 * ms,
        ); // corrected
        h.command(
            Order {
                fire_id: 1,
                row: 0,
                col: 0,
                t_fire_ns: 9 * ms,
                revision: 0,
                cancel: false,
            },
            3 * ms,
        ); // an older revision: ignored
        h.command(
            Order {
                fire_id: 2,
                row: 0,
                col: 1,
                t_fire_ns: 12 * ms,
                revision: 0,
                cancel: false,
            },
            ms,
        );
        h.command(
            Order {
                fire_id: 2,
                row: 0,
                col: 1,
                t_fire_ns: 12 * ms,
                revision: 1,
                cancel: true,
            },
            5 * ms,
        ); // cancelled
        let mut out = Vec::new();
        h.land(20 * ms, &mut out);
        assert_eq!(out.len(), 1);
        let d = out[0];
        assert_eq!(d.fire.t_scheduled_ns, 11 * ms);
        assert!((d.t_fired_ns as i64 - 11 * ms as i64).abs() < 10_000, "jitter of µs");
        assert_eq!(d.t_landed_ns - d.t_fired_ns, 100_000);
        // Re-sending the fired id does nothing.
        h.command(
            Order {
                fire_id: 1,
                row: 0,
                col: 0,
                t_fire_ns: 30 * ms,
                revision: 2,
                cancel: false,
            },
            21 * ms,
        );
        out.clear();
        h.land(40 * ms, &mut out);
        assert!(out.is_empty());
        // A late command fires on arrival, flagged; a second id for the same cup is a
        // double fire.
        h.command(
            Order {
                fire_id: 3,
                row: 0,
                col: 0,
                t_fire_ns: 41 * ms,
                revision: 0,
                cancel: false,
            },
            42 * ms,
        );
        h.land(50 * ms, &mut out);
        assert!(out[0].fire.late && out[0].double);
    }
}

/// A landed drop judged against the true substrate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landing {
    pub drop: Drop,
    /// Where the nozzle pointed at landing minus the cup's true centre, substrate µm
    /// (NaN when the stage's position at that time is unknown or the cup does not exist).
    pub aim_error_um: [f64; 2],
    /// Where the drop landed minus the cup's true centre, µm.
    pub landed_error_um: [f64; 2],
}

/// The printhead over the true substrate: the cups' true centres (deformation included),
/// the substrate's rotation on the chuck and the nozzle's place beside the camera.
#[derive(Debug)]
pub struct PrintWorld {
    pub head: Printhead,
    cups: HashMap<(i32, i32), [f64; 2]>,
    angle_rad: f64,
    nozzle_um: [f64; 2],
    drops: Vec<Drop>,
}

impl PrintWorld {
    /// `nozzle_um`: the nozzle's offset from the image centre, stage axes.
    pub fn new(head: Printhead, substrate: &crate::substrate::Substrate, angle_rad: f64, nozzle_um: [f64; 2]) -> Self {
        Self {
            head,
            cups: substrate.cups.iter().map(|c| ((c.row, c.col), c.centre_um)).collect(),
            angle_rad,
            nozzle_um,
            drops: Vec::new(),
        }
    }

    /// The drops landed by `now_ns`, judged with the stage's true position at their
    /// landing (`position_at`: stage axes, µm).
    pub fn land(&mut self, now_ns: u64, position_at: impl Fn(u64) -> Option<[f64; 2]>, out: &mut Vec<Landing>) {
        self.drops.clear();
        self.head.land(now_ns, &mut self.drops);
        let (s, c) = self.angle_rad.sin_cos();
        for d in &self.drops {
            let cup = self.cups.get(&(d.fire.row, d.fire.col));
            let aim = match (position_at(d.t_landed_ns), cup) {
                (Some(p), Some(cup)) => {
                    let q = [p[0] + self.nozzle_um[0], p[1] + self.nozzle_um[1]];
                    // R(−a)·q: the substrate point under the nozzle.
                    let sub = [c * q[0] + s * q[1], -s * q[0] + c * q[1]];
                    [sub[0] - cup[0], sub[1] - cup[1]]
                }
                _ => [f64::NAN; 2],
            };
            out.push(Landing {
                drop: *d,
                aim_error_um: aim,
                landed_error_um: [aim[0] + d.direction_um[0], aim[1] + d.direction_um[1]],
            });
        }
    }
}
