//! Homing through the controller against a simple plant: full frames of a rotated grid
//! rendered as centre sets from the true stage position, a stage with mass and viscous
//! friction under the controller's forces. The controller must walk to the corner cup,
//! give no force while parked, switch the camera to an ROI, and start the job with its
//! estimate on the true (absolute) position.

use control_proc::{ControlConfig, Controller, Geometry, JobConfig};
use shm_schema::{control_mode, FrameMode};

mod common;

use common::{frame, UM_PER_PX};

/// What can happen to the stage in a homing run.
#[derive(Default, Clone, Copy)]
struct Upset {
    /// The loop held off (no step, no command) from this plant step for this many: the
    /// drive's watchdog brakes the stage after 5 ms, as the drive does.
    stall: Option<(u64, u64)>,
    /// The stage knocked by this much (µm) at this plant step.
    knock: Option<(u64, [f64; 2])>,
}

/// Homes against the plant (the stage 2.5 mm right of and 1.6 mm below the corner, the
/// corner out of view) and servos 100 ms on the ROI: how homing went, the estimate's
/// error when servoing began, and where the stage was then.
fn home(upset: Upset) -> (control_proc::controller::Homed, [f64; 2], [f64; 2]) {
    let angle = 0.4f64.to_radians();
    let cfg = ControlConfig::default();
    let job = JobConfig {
        rows: [0, 1],
        ..JobConfig::default()
    };
    let mut control = Controller::new(cfg, Geometry::default(), &job, 1_000_000).expect("plan");
    let first = control.with_homing(10_000_000).expect("a camera command");
    assert_eq!(first.mode, FrameMode::Vga as u32);
    let mut p = [2_500.0, 1_600.0];
    let mut v = [0.0f64; 2];
    let mass = cfg.model_mass_kg;
    let damping = cfg.model_viscous_n_s_per_m; // N·s/m
    let coulomb = cfg.model_coulomb_n;
    let mut force = [0.0f64; 2];
    let mut roi: Option<[i32; 2]> = None;
    let mut served_at = None;
    let t0 = 1_000_000_000u64;
    control.start(t0);
    let mut seq = 0;
    let mut last_command = t0;
    let mut homed_pos_error = None;
    for k in 1..40_000u64 {
        let t = t0 + k * 100_000; // 100 µs plant steps
                                  // The drive's watchdog: no command for 5 ms and it brakes at 5 m/s² until the next.
        let braking = t > last_command + 5_000_000;
        for i in 0..2 {
            let f = if braking { 0.0 } else { force[i] };
            let brake = if braking { 5.0 * mass[i] } else { 0.0 };
            // Sliding friction as the model has it; stuck while the force is below it.
            let fc = coulomb[i];
            if v[i] == 0.0 && f.abs() <= fc {
                continue;
            }
            let dir = if v[i] != 0.0 { v[i].signum() } else { f.signum() };
            let a = (f - (fc + brake) * dir - damping[i] * v[i] * 1e-6) / mass[i] * 1e6; // µm/s²
            let v1 = v[i] + a * 1e-4;
            // Friction stops the axis, it does not reverse it.
            v[i] = if v[i] != 0.0 && v1.signum() != v[i].signum() {
                0.0
            } else {
                v1
            };
            p[i] += v[i] * 1e-4;
        }
        if let Some((at, d)) = upset.knock {
            if k == at {
                p = [p[0] + d[0], p[1] + d[1]];
            }
        }
        if upset.stall.is_some_and(|(from, n)| k >= from && k < from + n) {
            continue;
        }
        let period = if roi.is_some() { 10 } else { 100 };
        // As control-proc's main: a gap in its commands longer than the watchdog first.
        if k % period == 0 || k % 15 == 0 {
            control.drive_held(last_command, t);
        }
        let out = if k % period == 0 {
            seq += 1;
            control.on_centres(&frame(p, angle, roi, seq, t), t)
        } else if k % 15 == 0 {
            control.on_missed(t)
        } else {
            continue;
        };
        force = out.command.force_n;
        last_command = t;
        if let Some(c) = out.camera {
            assert_eq!(c.mode, FrameMode::Roi as u32);
            roi = Some([c.offset_x, c.offset_y]);
        }
        if out.state.mode == control_mode::HOME && roi.is_some() {
            // Homed and parked until the ROI's frames come: no force.
            assert_eq!(out.command.force_n, [0.0; 2]);
        }
        if out.state.mode == control_mode::FAULT {
            panic!("fault: {:?}", control.stopped_for().map(|s| s.reason()));
        }
        if out.state.mode == control_mode::SERVO && served_at.is_none() {
            served_at = Some(t);
            let e = [out.state.pos_um[0] - p[0], out.state.pos_um[1] - p[1]];
            homed_pos_error = Some((e, p));
        }
        if served_at.is_some_and(|s| t > s + 100_000_000) {
            break;
        }
    }
    let homed = control.homed().expect("homed");
    let (e, at) = homed_pos_error.expect("servoing");
    (homed, e, at)
}

/// The estimate is absolute (within a micrometre of the true stage position) and the stage
/// rested at the corner (cup (0, 0) centred within homing's 2 px).
fn assert_homed_at_the_corner(e: [f64; 2], at: [f64; 2]) {
    assert!(e[0].abs() < 1.0 && e[1].abs() < 1.0, "{e:?}");
    assert!(at[0].hypot(at[1]) < 2.5 * UM_PER_PX, "{at:?}");
}

#[test]
fn the_controller_homes_to_the_corner_and_starts_the_job_counted_from_it() {
    let (homed, e, at) = home(Upset::default());
    assert!(homed.moves >= 2, "{homed:?}");
    assert_eq!(homed.aborted, 0, "{homed:?}");
    // Counted from the cup the first frame saw up-left, which was not the corner.
    // The count moved by whole cups: R(a)·(c·264, r·90) µm with c, r ≥ 1.
    let g = Geometry {
        angle_rad: 0.4f64.to_radians(),
        ..Geometry::default()
    };
    let cells = g.to_substrate_axes(homed.origin_shift_um);
    let (c, r) = (cells[0] / 264.0, cells[1] / 90.0);
    assert!(c.round() >= 1.0 && r.round() >= 1.0, "{homed:?}");
    assert!(
        (c - c.round()).abs() < 0.01 && (r - r.round()).abs() < 0.01,
        "{homed:?}"
    );
    assert_homed_at_the_corner(e, at);
}

#[test]
fn a_loop_held_off_in_a_move_brakes_the_stage_and_homing_asks_for_the_move_again() {
    // 15 ms without a step at points of the first move (it starts at the first frame,
    // plant step 100, and lasts about 0.2 s): the drive brakes for 10 ms, off the path.
    for from in (300..2_100).step_by(150) {
        let (homed, e, at) = home(Upset {
            stall: Some((from, 150)),
            ..Upset::default()
        });
        assert!(homed.aborted >= 1, "stalled from step {from}: {homed:?}");
        assert_homed_at_the_corner(e, at);
    }
}

#[test]
fn a_knock_in_a_move_beyond_the_cups_count_abandons_the_move_and_homing_still_ends_at_the_corner() {
    // 40 µm across the rows in a move, between two full frames: beyond what the frame can
    // be counted by (a third of the 90 µm pitch).
    let (homed, e, at) = home(Upset {
        knock: Some((1_050, [0.0, 40.0])),
        ..Upset::default()
    });
    assert!(homed.aborted >= 1, "{homed:?}");
    assert_homed_at_the_corner(e, at);
}

#[test]
fn a_frame_calibration_refuses_stops_homing_with_the_reason_and_no_force() {
    let cfg = ControlConfig::default();
    let mut control = Controller::new(cfg, Geometry::default(), &JobConfig::default(), 1_000_000).expect("plan");
    control.with_homing(10_000_000).expect("a camera command");
    let t0 = 1_000_000_000u64;
    control.start(t0);
    let p = [600.0, 300.0];
    let mut last = None;
    for k in 1..40u64 {
        let t = t0 + k * 10_000_000;
        let mut set = frame(p, 0.002, None, k, t);
        set.calib = shm_schema::calib_refusal::OUT_OF_FOCUS;
        last = Some(control.on_centres(&set, t));
    }
    let out = last.expect("outputs");
    assert_eq!(out.state.mode, control_mode::FAULT);
    let why = control.stopped_for().expect("a reason").reason();
    assert!(why.contains("out of focus"), "{why}");
    assert_eq!(out.command.force_n, [0.0; 2]);
    assert!(control.homed().is_none());
}
