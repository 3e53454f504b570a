//! A controller that dies in a turn, across the rows at speed, and its successor taking the
//! job over: the successor follows vision's sets from the predecessor's last state through
//! the drive's hold and braking, so that its first reading lands where it predicted (a
//! prior predicted over the whole hold was tens of µm off in a turn, a third of the rows'
//! pitch).

mod common;

use common::frame;
use control_proc::{ControlConfig, Controller, Geometry, JobConfig};
use shm_schema::{control_mode, purpose, CentreSet, ControlState};

/// The plant of the homing test with the drive's watchdog: the last force held for 5 ms
/// after the last command, then braking at 5 m/s² on top of friction, to rest.
struct Plant {
    p: [f64; 2],
    v: [f64; 2],
    force: [f64; 2],
    last_command_ns: u64,
}

impl Plant {
    fn step(&mut self, cfg: &ControlConfig, t_ns: u64, dt_s: f64) {
        let braking = t_ns > self.last_command_ns + 5_000_000;
        for i in 0..2 {
            let m = cfg.model_mass_kg[i];
            let f = if braking { 0.0 } else { self.force[i] };
            let brake = if braking { 5.0 * m } else { 0.0 };
            let fc = cfg.model_coulomb_n[i];
            if self.v[i] == 0.0 && f.abs() <= fc {
                continue;
            }
            let dir = if self.v[i] != 0.0 {
                self.v[i].signum()
            } else {
                f.signum()
            };
            let a = (f - (fc + brake) * dir - cfg.model_viscous_n_s_per_m[i] * self.v[i] * 1e-6) / m * 1e6;
            let v1 = self.v[i] + a * dt_s;
            self.v[i] = if self.v[i] != 0.0 && v1.signum() != self.v[i].signum() {
                0.0
            } else {
                v1
            };
            self.p[i] += self.v[i] * dt_s;
        }
    }
}

#[test]
fn a_successor_taking_over_in_a_turn_reads_its_first_frame_where_it_predicted() {
    let cfg = ControlConfig::default();
    let job = JobConfig {
        rows: [0, 3],
        cols: [0, 9],
        ..JobConfig::default()
    };
    let g = Geometry::default();
    let roi = [g.roi_offset_px[0] as i32, g.roi_offset_px[1] as i32];
    let angle = g.angle_rad;
    let mut control = Controller::new(cfg, g, &job, 1_000_000).expect("plan");
    let t0 = 1_000_000_000u64;
    control.start(t0);
    let mut plant = Plant {
        p: cfg.start_um,
        v: [0.0; 2],
        force: [0.0; 2],
        last_command_ns: t0,
    };
    let mut sets: Vec<(CentreSet, [f64; 2])> = Vec::new();
    let mut last: Option<ControlState> = None;
    let mut seq = 0;
    let mut died_at = None;
    for k in 1..60_000u64 {
        let t = t0 + k * 100_000;
        plant.step(&cfg, t, 1e-4);
        if k % 10 != 0 {
            continue;
        }
        seq += 1;
        let set = frame(plant.p, angle, Some(roi), seq, t);
        sets.push((set, plant.p));
        if let Some(d) = died_at {
            // Dead: vision measures on for 30 ms, nothing is commanded.
            if t > d + 30_000_000 {
                break;
            }
            continue;
        }
        let out = control.on_centres(&set, t);
        assert_ne!(out.state.mode, control_mode::FAULT, "{:?}", control.stopped_for());
        plant.force = out.command.force_n;
        plant.last_command_ns = t;
        let mut st = out.state;
        st.t_published_ns = t;
        // Dies in a turn with the stage moving across the rows at speed.
        if st.purpose == purpose::TURN && st.vel_um_s[1].abs() > 5_000.0 {
            died_at = Some(t);
        }
        last = Some(st);
    }
    let last = last.expect("states");
    assert!(died_at.is_some(), "no turn across the rows at speed: {last:?}");
    let mut successor =
        Controller::take_over(cfg, Geometry::default(), &job, 1_000_000, &last, g.roi_offset_px).expect("plan");
    let mut truth = None;
    for (set, p) in sets.iter().filter(|(s, _)| s.t_exposure_ns > last.t_ns) {
        // Each set measured: through the hold, the braking and at rest.
        let predicted = successor.estimator().predict(set.t_exposure_ns).pos_um;
        assert!(successor.catch_up(set), "set {} not measured", set.seq);
        assert!(
            (predicted[0] - p[0]).abs() < 10.0 && (predicted[1] - p[1]).abs() < 10.0,
            "{:.1} ms after the last state: predicted {predicted:?}, the stage at {p:?}",
            (set.t_exposure_ns - last.t_ns) as f64 * 1e-6
        );
        truth = Some((*p, set.t_exposure_ns));
    }
    let checks = successor.relock_checks();
    assert!(!checks.is_empty(), "no reading");
    let e = checks[0].read_um;
    assert!(
        e[0].abs() < 5.0 && e[1].abs() < 5.0,
        "first reading {e:?} µm from the prediction"
    );
    // The count taken: the prediction could not have gone a pitch.
    assert_eq!(checks[0].verdict.shift(), Some((0, 0)), "{:?}", checks[0]);
    // And it follows the stage to rest: the estimate where the stage is.
    let (p, t) = truth.expect("sets");
    let post = successor.estimator().posterior();
    assert_eq!(post.t_ns, t);
    assert!(
        (post.pos_um[0] - p[0]).abs() < 2.0 && (post.pos_um[1] - p[1]).abs() < 2.0,
        "{:?} vs {p:?}",
        post.pos_um
    );
}
