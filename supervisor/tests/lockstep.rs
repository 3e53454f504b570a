//! The whole machine on a simulated clock (`servo::lockstep`): deterministic, the job
//! accounted cup by cup, and blind handling.

use servo_runtime::config::Config;
use supervisor::lockstep::{self, Latencies};

fn config(extra: &str) -> Config {
    Config::merged(extra, "test.toml").expect("config")
}

#[test]
fn the_same_seed_gives_the_same_print_twice() {
    let c = config("[job]\nrows = [0, 3]\ncols = [0, 9]\n");
    let a = lockstep::run(&c, Latencies::default(), None, 30.0).expect("run");
    let b = lockstep::run(&c, Latencies::default(), None, 30.0).expect("run");
    assert_eq!(a, b);
    assert!(a.landings.len() > 30, "{} drops", a.landings.len());
    // Another seed is another substrate and other noise.
    let d = lockstep::run(
        &config("[job]\nrows = [0, 3]\ncols = [0, 9]\n[sim]\nseed = 7\n"),
        Latencies::default(),
        None,
        30.0,
    )
    .expect("run");
    assert_ne!(a.landings, d.landings);
}

/// The default job's 200 cups printed or skipped with a reason, at least 190 printed, no
/// cup fired twice, no drop doubled.
fn the_default_job_printed_once_each(o: &lockstep::Outcome) {
    let skipped: usize = o.skipped.values().sum();
    assert_eq!(o.printed + skipped, 200, "{:?}", o.skipped);
    assert!(o.printed >= 190, "{} printed, skipped {:?}", o.printed, o.skipped);
    let mut cups: Vec<_> = o.landings.iter().map(|l| (l.drop.fire.row, l.drop.fire.col)).collect();
    cups.sort();
    let n = cups.len();
    cups.dedup();
    assert_eq!(cups.len(), n, "a cup fired twice");
    assert!(o.landings.iter().all(|l| !l.drop.double));
}

#[test]
fn the_default_job_is_printed_or_accounted_for_and_no_cup_twice() {
    let o = lockstep::run(&config(""), Latencies::default(), None, 60.0).expect("run");
    assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
    assert_eq!(o.cups_total, 200);
    the_default_job_printed_once_each(&o);
    assert!(o.landings.iter().all(|l| !l.drop.fire.late));
    // Every drop inside the 10 µm that makes a good display.
    let (rms, _, max) = lockstep::placement(&o.landings, false);
    assert!(max < 10.0 && rms < 2.0, "aim error rms {rms} max {max} µm");
}

#[test]
fn blind_beyond_the_limit_stops_fires_nothing_blind_and_resumes_the_pass_when_centres_return() {
    // Frames 400–499 lost: 100 ms blind, beyond the 50 ms limit (a camera-proc restarted).
    fn lose(k: u64) -> bool {
        (400..500).contains(&k)
    }
    let o = lockstep::run(&config(""), Latencies::default(), Some(lose), 60.0).expect("run");
    assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
    let t0 = 1_000_000_000u64;
    // No drop fired in the blind spell (but the fires already on their way: at most one
    // lead of 1 ms ahead).
    let (blind_from, blind_to) = (t0 + 400 * 1_000_000, t0 + 500 * 1_000_000);
    let blind_fires: Vec<_> = o
        .landings
        .iter()
        .filter(|l| l.drop.fire.t_scheduled_ns >= blind_from + 2_000_000 && l.drop.fire.t_scheduled_ns < blind_to)
        .collect();
    assert!(blind_fires.is_empty(), "fires in the blind spell: {blind_fires:?}");
    // The stop, the re-lock and the resumed pass: the cups the blind spell passed are
    // printed after it, none twice, every drop within 10 µm.
    let skipped: usize = o.skipped.values().sum();
    assert_eq!(o.printed + skipped, 200, "{:?}", o.skipped);
    assert!(o.printed >= 190, "{} printed, skipped {:?}", o.printed, o.skipped);
    let mut cups: Vec<_> = o.landings.iter().map(|l| (l.drop.fire.row, l.drop.fire.col)).collect();
    cups.sort();
    let n = cups.len();
    cups.dedup();
    assert_eq!(cups.len(), n, "a cup fired twice");
    let (_, _, max) = lockstep::placement(&o.landings, false);
    assert!(max < 10.0, "aim error max {max} µm");

    // Centres that never come back: after the recovery's timeout the job ends on the fault.
    fn lose_all(k: u64) -> bool {
        k >= 400
    }
    let o = lockstep::run(
        &config("[control]\nrecover_timeout_s = 0.5\n"),
        Latencies::default(),
        Some(lose_all),
        60.0,
    )
    .expect("run");
    assert_eq!(o.final_mode, shm_schema::control_mode::FAULT);
    assert_eq!(o.stop_reason, Some("blind too long".to_string()));
    assert!(o
        .landings
        .iter()
        .all(|l| l.drop.fire.t_scheduled_ns < blind_from + 2_000_000));
    let skipped: usize = o.skipped.values().sum();
    assert_eq!(o.printed + skipped, 200, "{:?}", o.skipped);

    // A gap within the limit (30 frames, as this VM's pauses) is bridged: the job
    // completes.
    fn lose_few(k: u64) -> bool {
        (400..430).contains(&k)
    }
    let o = lockstep::run(&config(""), Latencies::default(), Some(lose_few), 60.0).expect("run");
    assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
    assert!(o.printed >= 185, "{} printed {:?}", o.printed, o.skipped);
}

/// At every re-lock check the prediction was truly within the bound it had (with the
/// check's slack, not its margin): the count was judged on a bound that held.
fn the_bound_held(o: &lockstep::Outcome) {
    for (c, truth) in &o.relocks {
        for i in 0..2 {
            assert!(
                truth[i].abs() <= c.bound_um[i] + 5.0,
                "the prediction {truth:?} µm from the stage, bound {:?}",
                c.bound_um
            );
        }
    }
}

/// Rows 0–3 of the default job with the frames `lose` says lost: the job is done, every
/// cup accounted for, at most two not printed, every drop within 10 µm.
fn four_rows_completed_within_10_um(lose: lockstep::DropFrame) -> lockstep::Outcome {
    let o = lockstep::run(
        &config("[job]\nrows = [0, 3]\n"),
        Latencies::default(),
        Some(lose),
        30.0,
    )
    .expect("run");
    the_bound_held(&o);
    assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
    let skipped: usize = o.skipped.values().sum();
    assert_eq!(o.printed + skipped, 80, "{:?}", o.skipped);
    assert!(o.printed >= 78, "{} printed, skipped {:?}", o.printed, o.skipped);
    let (_, _, max) = lockstep::placement(&o.landings, false);
    assert!(max < 10.0, "aim error max {max} µm");
    o
}

/// The first estimate measured from frame `frame` on is within 5 µm of the truth.
fn relocked_where_the_stage_is(o: &lockstep::Outcome, frame: u64) {
    let t_back = 1_000_000_000 + frame * 1_000_000;
    let after = o
        .tracking
        .iter()
        .find(|r| r.0 >= t_back)
        .expect("servoing after the outage");
    assert!(
        after.2[0].hypot(after.2[1]) < 5.0,
        "estimate − truth after the re-lock: {:?}",
        after.2
    );
}

#[test]
fn centres_lost_just_before_a_turn_stop_the_stage_on_the_pass_and_the_job_resumes() {
    // Frames 300–419 lost: the first turn begins at frame 326 of the default job. Driven
    // blind, the turn ended 45 µm (half a row) from the prediction and the job stopped on
    // `lock lost`; a little more, and the rows would have been counted from the wrong one.
    fn lose(k: u64) -> bool {
        (300..420).contains(&k)
    }
    let o = four_rows_completed_within_10_um(lose);
    relocked_where_the_stage_is(&o, 420);
}

#[test]
fn centres_lost_on_the_way_back_to_the_pass_stop_the_stage_at_once() {
    // Frames 400–519 lost stop the stage on row 0's pass; the way back to the pass's
    // start (from frame 562, up to 150 mm/s) loses frames 565–714 too. Driven blind, that
    // move ended 120–165 µm from the prediction, and the job stopped on `lock lost`.
    fn lose(k: u64) -> bool {
        (400..520).contains(&k) || (565..715).contains(&k)
    }
    let o = four_rows_completed_within_10_um(lose);
    relocked_where_the_stage_is(&o, 715);
}

#[test]
fn centres_lost_in_the_middle_of_a_turn_stop_the_stage_and_nothing_is_misprinted() {
    // Frames 328–357 lost: two frames into the first turn, where the axis crossing the
    // rows has just broken away from static friction. With the disturbance learnt at rest
    // carried into the slide, the turn ended half a row off and the next row was printed
    // 90 µm off. Now the stage stops as soon as the prediction can have gone 0.15 of a
    // row; with the turn's forces known only to 10 %, the count cannot be trusted after
    // it, and the job ends there with every cup left on record.
    fn lose(k: u64) -> bool {
        (328..358).contains(&k)
    }
    let o = lockstep::run(
        &config("[job]\nrows = [0, 3]\n"),
        Latencies::default(),
        Some(lose),
        30.0,
    )
    .expect("run");
    the_bound_held(&o);
    let skipped: usize = o.skipped.values().sum();
    assert_eq!(o.printed + skipped, 80, "{:?}", o.skipped);
    let (_, _, max) = lockstep::placement(&o.landings, false);
    assert!(max < 10.0, "aim error max {max} µm");
    if o.final_mode != shm_schema::control_mode::DONE {
        let why = o.stop_reason.clone().unwrap_or_default();
        assert!(why.starts_with("re-lock uncertain"), "{why}");
        assert!(o.printed >= 20, "{} printed", o.printed);
    }
}

#[test]
fn a_nozzle_beside_the_camera_prints_where_the_cups_are() {
    // The nozzle 60 µm below the image centre (stage axes): control plans the nozzle over
    // the cups, print-proc aims it, the printhead judges where it pointed.
    let o = lockstep::run(
        &config("[control]\nnozzle_from_view_um = [0.0, 60.0]\n[job]\nrows = [0, 3]\n"),
        Latencies::default(),
        None,
        30.0,
    )
    .expect("run");
    assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
    assert!(o.printed >= 75, "{} of 80 printed, skipped {:?}", o.printed, o.skipped);
    let (rms, _, max) = lockstep::placement(&o.landings, false);
    assert!(max < 10.0 && rms < 2.0, "aim error rms {rms} max {max} µm");
}

#[test]
fn cups_passed_while_print_was_down_are_printed_on_a_pass_over_their_rows_at_the_end() {
    // print-proc down for 200 ms in the middle of the job (about 15 cups pass meanwhile),
    // then started again from its journal.
    let o = default_job_with(lockstep::Outages {
        print_down: Some((900, 1100)),
        ..Default::default()
    });
    assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
    assert!(
        !o.repassed.is_empty(),
        "no row passed over again; skipped {:?}",
        o.skipped
    );
    assert!(
        !o.skipped.contains_key("passed unplanned"),
        "rows passed again {:?}, skipped {:?}",
        o.repassed,
        o.skipped
    );
    the_default_job_printed_once_each(&o);
    let (_, _, max) = lockstep::placement(&o.landings, false);
    eprintln!(
        "printed {}, skipped {:?}, rows passed again {:?}, aim max {max:.2} µm",
        o.printed, o.skipped, o.repassed
    );
    assert!(max < 10.0, "aim error max {max} µm");
}

/// The way back to the pass after a stop (lost frames 400–519; from frame 562, with the
/// approach's speed limit at 150 mm/s), with control held off the CPU for `len` frames
/// from `from`: the drive's watchdog brakes the stage meanwhile.
fn held_on_the_way_back(from: u64, len: u64, blind: bool) -> (lockstep::Outcome, f64) {
    fn lose(k: u64) -> bool {
        (400..520).contains(&k)
    }
    let o = lockstep::run_with(
        &config("[job]\nrows = [0, 3]\napproach_mm_s = 150.0\n"),
        Latencies::default(),
        Some(lose),
        lockstep::Outages {
            control_held: Some((from, from + len)),
            held_blind: blind,
            ..Default::default()
        },
        30.0,
    )
    .expect("run");
    // The estimate against the truth from just before control is back to 20 ms after.
    let t_back = 1_000_000_000 + (from + len) * 1_000_000;
    let worst = o
        .estimates
        .iter()
        .filter(|r| r.0 + 3_000_000 >= t_back && r.0 < t_back + 20_000_000)
        .map(|r| r.2[0].hypot(r.2[1]))
        .fold(0.0, f64::max);
    (o, worst)
}

#[test]
fn control_held_off_past_the_drive_watchdog_follows_the_brake_through_the_sets_measured_meanwhile() {
    // Braked on the model over the whole hold, these holds left the estimate 17–35 µm
    // off (a quarter pitch is 66 µm; in a chaos run one such stop counted the cups from
    // the neighbour); through the sets, within a micrometre.
    let mut blind_worst: f64 = 0.0;
    for (from, len) in [(580, 20), (600, 15), (581, 12)] {
        let (o, worst) = held_on_the_way_back(from, len, false);
        assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
        assert!(
            worst < 3.0,
            "hold {from}+{len}: estimate − truth {worst:.1} µm after it"
        );
        let skipped: usize = o.skipped.values().sum();
        assert_eq!(o.printed + skipped, 80, "{:?}", o.skipped);
        let (_, _, max) = lockstep::placement(&o.landings, false);
        assert!(max < 10.0, "hold {from}+{len}: aim error max {max} µm");
        blind_worst = blind_worst.max(held_on_the_way_back(from, len, true).1);
    }
    // The holds do brake the stage where the model is off (else this test proves nothing).
    assert!(blind_worst > 10.0, "braked on the model: {blind_worst:.1} µm");
}

#[test]
fn a_stage_stopped_beyond_the_first_column_locks_on_the_one_column_in_view() {
    // Where a turn beyond column 0 parks the stage (x = −232 µm, a chaos run's stop): two
    // thirds of the frame are bare bank. Vision gave no cup there, and the job ended on
    // `blind too long`.
    for x in [-250.0, -232.0, -200.0] {
        let o = lockstep::run(
            &config(&format!("[control]\nstart_um = [{x}, 540.0]\n[job]\nrows = [6, 7]\n")),
            Latencies::default(),
            None,
            10.0,
        )
        .expect("run");
        assert_eq!(
            o.final_mode,
            shm_schema::control_mode::DONE,
            "x {x}: {:?}",
            o.stop_reason
        );
        assert_eq!(o.printed, 40, "x {x}: skipped {:?}", o.skipped);
    }
}

#[test]
fn fires_the_drives_watchdog_dropped_are_printed_on_a_later_pass() {
    use print_proc::journal::{records_of, CupRecord};
    use print_proc::Entry;
    // control-proc held off the CPU for 12 ms on passes: the drive brakes after 5 ms and
    // its fault output disables the printhead, which drops the fires waiting.
    let mut dropped = 0;
    for from in [1000u64, 1500, 2300] {
        let o = default_job_with(lockstep::Outages {
            control_held: Some((from, from + 12)),
            ..Default::default()
        });
        assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
        dropped += o.journal.iter().filter(|e| matches!(e, Entry::Dropped { .. })).count();
        // Every cup on record as fired has its drop: none is lost as `fired, no drop landed`.
        let landed: std::collections::BTreeSet<(i32, i32)> =
            o.landings.iter().map(|l| (l.drop.fire.row, l.drop.fire.col)).collect();
        let records = records_of(o.journal.iter().cloned());
        let lost: Vec<_> = records
            .iter()
            .filter(|(cup, r)| matches!(r, CupRecord::Fired { .. }) && !landed.contains(cup))
            .map(|(cup, _)| *cup)
            .collect();
        assert!(lost.is_empty(), "hold at {from}: fired, no drop landed: {lost:?}");
        the_default_job_printed_once_each(&o);
        let (_, _, max) = lockstep::placement(&o.landings, false);
        assert!(max < 10.0, "hold at {from}: aim error max {max} µm");
    }
    assert!(dropped > 0, "no fire was waiting at a trip: the test shows nothing");
}

#[test]
fn a_tracking_error_stops_the_stage_and_the_job_resumes_from_where_it_stopped() {
    // A machine 30 % heavier than the model and a tracking limit of 10 µm: the first
    // turnarounds go beyond it. The job stopped there on the fault; now it stops, re-locks
    // and resumes (a stop's overshoot beyond the turn, where the resumed plan starts, used
    // to fail the plan's substrate check too: `the job does not fit the substrate`).
    let o = lockstep::run(
        &config("[control]\nmax_tracking_um = 10.0\n[sim]\nmass_scale = 1.3\n"),
        Latencies::default(),
        None,
        60.0,
    )
    .expect("run");
    assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
    assert!(o.resumed > 0, "no stop: the test shows nothing");
    the_default_job_printed_once_each(&o);
    let (_, _, max) = lockstep::placement(&o.landings, false);
    assert!(max < 10.0, "aim error max {max} µm");
}

/// The default job with frames `[from, from + len)` lost (a camera restarting).
fn camera_lost(from: u64, len: u64, extra: &str) -> lockstep::Outcome {
    use std::sync::atomic::{AtomicU64, Ordering};
    // One such run at a time: `lose` is a plain function, its range these statics.
    static RUN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    static FROM: AtomicU64 = AtomicU64::new(0);
    static TO: AtomicU64 = AtomicU64::new(0);
    fn lose(k: u64) -> bool {
        (FROM.load(Ordering::Relaxed)..TO.load(Ordering::Relaxed)).contains(&k)
    }
    let _one = RUN.lock().unwrap_or_else(|e| e.into_inner());
    FROM.store(from, Ordering::Relaxed);
    TO.store(from + len, Ordering::Relaxed);
    lockstep::run(&config(extra), Latencies::default(), Some(lose), 60.0).expect("run")
}

/// The default job on the lockstep machine with `outages`, every frame delivered.
fn default_job_with(outages: lockstep::Outages) -> lockstep::Outcome {
    lockstep::run_with(&config(""), Latencies::default(), None, outages, 60.0).expect("run")
}

fn misprinted(o: &lockstep::Outcome) -> usize {
    o.landings
        .iter()
        .filter(|l| l.aim_error_um[0].hypot(l.aim_error_um[1]) > 10.0)
        .count()
}

#[test]
fn a_camera_lost_as_a_pass_begins_misprints_nothing_where_the_count_would_have_slipped() {
    // 100 frames lost just after a turn, while the disturbance estimate still follows the
    // friction's reversal: blind, the prediction ran 208–277 µm (a pitch) from the stage,
    // the first frame back read its cups from the neighbour within a quarter pitch, and a
    // whole pass was printed a pitch off (frames 618–717: 160 drops; 2015–2114: 20).
    for from in [618, 2015] {
        let o = camera_lost(from, 100, "");
        the_bound_held(&o);
        assert_eq!(misprinted(&o), 0, "frames {from}+100: {:?}", o.stop_reason);
        let skipped: usize = o.skipped.values().sum();
        assert_eq!(o.printed + skipped, 200, "{:?}", o.skipped);
        assert!(!o.relocks.is_empty());
        // Without the bound (the prediction taken as exact) the same outages misprint:
        // the test can fail.
        let blind = camera_lost(
            from,
            100,
            "[control.drift]\nforce_n = [0.0, 0.0]\nlag_ms = 0.0\nrate_gain = 0.0\nfraction = 0.0\nvelocity_um_s = 0.0\n",
        );
        assert!(
            misprinted(&blind) > 0,
            "frames {from}+100 without the bound: none misprinted"
        );
    }
}

#[test]
fn a_camera_lost_on_the_way_to_the_end_leaves_the_prediction_where_the_stage_is() {
    // Lost as the last pass ends: the way to the job's end starts blind, its y axis
    // leaving the crawl it was parked in. Its disturbance, dropped at an old posterior,
    // pushed the whole blind stretch again and jumped the prediction 487 µm (five rows);
    // the first frame back was then read rows off and three drops went 450–630 µm wide.
    for from in [2796, 2807] {
        let o = camera_lost(from, 100, "");
        the_bound_held(&o);
        assert_eq!(misprinted(&o), 0, "frames {from}+100");
        assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
        for (c, truth) in &o.relocks {
            assert!(
                truth[0].hypot(truth[1]) < 60.0,
                "{c:?}: the prediction {truth:?} µm off"
            );
        }
    }
}

#[test]
fn a_camera_lost_through_the_final_stop_leaves_the_prediction_with_the_stage() {
    // Lost 20 frames before the last pass ends: the job's final stop (20 mm/s to rest in
    // 2.5 ms) runs blind. The reference is at rest before the stage is; parked at once,
    // the axis was pinned at 12 mm/s while the stage, under the same force, bounced 46 µm
    // back beyond a bound of 27 µm, and the job ended blind, two cups passed unprinted
    // (live, with the loop held off the CPU a few ms under that force, a re-lock counted
    // two columns off and three drops went 530 µm wide). Driven to rest on the model
    // before it is parked, the prediction stays with the stage: the stop is for the
    // centres, the re-lock within the bound, and the two cups are printed.
    let o = camera_lost(2820, 57, "");
    the_bound_held(&o);
    assert_eq!(misprinted(&o), 0);
    assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
    assert!(!o.relocks.is_empty(), "no re-lock after the outage");
    for (c, truth) in &o.relocks {
        assert!(
            truth[0].hypot(truth[1]) < 15.0,
            "{c:?}: the prediction {truth:?} µm off"
        );
    }
    assert_eq!(o.printed, 200, "skipped {:?}", o.skipped);
}

#[test]
fn control_killed_on_a_pass_is_taken_over_and_the_job_resumes() {
    // control-proc killed at frame 500 (row 1's pass at 20 mm/s), its successor live 100
    // frames later: the drive's watchdog braked the stage meanwhile; the successor takes
    // the job over from the last state, follows the stage through vision's history, and
    // resumes the pass.
    let o = default_job_with(lockstep::Outages {
        control_killed: Some((500, 600)),
        ..Default::default()
    });
    the_bound_held(&o);
    assert_eq!(o.final_mode, shm_schema::control_mode::DONE, "{:?}", o.stop_reason);
    assert_eq!(misprinted(&o), 0);
    the_default_job_printed_once_each(&o);
    assert!(o.resumed >= 1);
}
