//! Typed errors of the core and the task's reward, termination, truncation and resets.

use swimmers::batch::for_each_system;
use swimmers::{Chain, Outcome, SwimmerError, SwimmerParams, Task, TaskParams, TaskSnapshot};

#[test]
fn bad_parameters_are_typed_errors_naming_the_value() {
    let bad = |p: SwimmerParams| Chain::new(p, &[10.0], &[[true, true]; 2]).unwrap_err();
    let d = SwimmerParams::default();
    assert_eq!(bad(SwimmerParams { radius: -1.0, ..d }), SwimmerError::NonPositive { name: "radius", value: -1.0 });
    assert_eq!(bad(SwimmerParams { arm_extended: 0.0, ..d }), SwimmerError::NonPositive { name: "arm_extended", value: 0.0 });
    assert!(matches!(
        bad(SwimmerParams { arm_contracted: 10.0, ..d }),
        SwimmerError::ContractedNotShorter { contracted, extended } if contracted == 10.0 && extended == 10.0
    ));
    assert!(matches!(bad(SwimmerParams { arm_contracted: 1.5, ..d }), SwimmerError::Overlap { .. }));
    assert!(matches!(bad(SwimmerParams { substeps: 0, ..d }), SwimmerError::CountOutOfRange { name: "substeps", value: 0, .. }));
    assert!(matches!(bad(SwimmerParams { substeps: 65536, ..d }), SwimmerError::CountOutOfRange { value: 65536, high: 4096, .. }));
    assert!(matches!(bad(SwimmerParams { radius: 1e-300, ..d }), SwimmerError::OutOfRange { name: "radius", .. }));
    let e = Chain::new(d, &[1.0], &[[true, true]; 2]).unwrap_err();
    assert!(matches!(e, SwimmerError::Overlap { what: "gap", distance, .. } if distance == 1.0));
    assert!(e.to_string().contains("1"), "{e}");
    let e = Chain::new(d, &[f64::NAN], &[[true, true]; 2]).unwrap_err();
    assert!(matches!(e, SwimmerError::NonFiniteGap { index: 0, .. }));
}

#[test]
fn unknown_action_codes_are_refused_without_moving() {
    let mut c = Chain::new(SwimmerParams::default(), &[10.0], &[[true, true]; 2]).unwrap();
    let mut d = [0.0; 2];
    let e = c.step(&[1, 3], &mut d).unwrap_err();
    assert_eq!(e, SwimmerError::UnknownAction { swimmer: 1, value: 3 });
    assert!(e.to_string().contains('3'));
    assert_eq!(c.step(&[-1, 0], &mut d).unwrap_err(), SwimmerError::UnknownAction { swimmer: 0, value: -1 });
    assert!(matches!(c.step(&[1], &mut d).unwrap_err(), SwimmerError::Length { .. }));
    assert_eq!(c.gap(0), 10.0);
}

#[test]
fn inconsistent_task_bounds_are_refused() {
    let d = TaskParams::default();
    let cases: [(TaskParams, &str); 13] = [
        (TaskParams { d_lower: 6.0, ..d }, "d_lower = 6 must be smaller than reset_gap_low = 6"),
        (TaskParams { d_soft: 80.0, ..d }, "d_soft = 80 must be smaller than d_upper = 70"),
        (TaskParams { reset_gap_low: 4.0, ..d }, "d_lower = 5 must be smaller than reset_gap_low = 4"),
        (TaskParams { reset_gap_high: 70.0, ..d }, "reset_gap_high = 70 must be smaller than d_upper = 70"),
        (TaskParams { r_soft: f64::NAN, ..d }, "r_soft must be a finite number, got NaN"),
        (TaskParams { r_terminate: -1e39, ..d }, "r_terminate = -1000000000000000000000000000000000000000 is out of range"),
        (TaskParams { max_steps: 0, ..d }, "max_steps = 0 is out of range"),
        (TaskParams { d_upper: 2e6, reset_gap_high: 1e6, ..d }, "d_upper = 2000000 is out of range"),
        (TaskParams { d_lower: 1.0, reset_gap_low: 1.5, ..d }, "reset_gap_low = 1.5 makes spheres overlap"),
        (TaskParams { reset_start_share: 1.5, ..d }, "reset_start_share = 1.5 is out of range"),
        (TaskParams { reset_start_share: f64::NAN, ..d }, "reset_start_share must be a finite number, got NaN"),
        (TaskParams { reset_start_gap: 70.0, reset_start_share: 0.1, ..d }, "reset_start_gap = 70 must be smaller than d_upper = 70"),
        (
            TaskParams { d_lower: 1.0, reset_gap_low: 6.0, reset_start_gap: 1.5, reset_start_share: 0.5, ..d },
            "reset_start_gap = 1.5 makes spheres overlap",
        ),
    ];
    for (p, message) in cases {
        let e = Task::new(SwimmerParams::default(), p, 2, 0, 0).unwrap_err();
        assert!(e.to_string().starts_with(message), "{p:?}: {e}");
    }
    // Without a share the start gap is unused, so a task at another length scale need not move it.
    assert!(Task::new(SwimmerParams::default(), TaskParams { reset_start_gap: 70.0, ..d }, 2, 0, 0).is_ok());
}

fn task() -> Task {
    Task::new(SwimmerParams::default(), TaskParams::default(), 2, 1, 0).unwrap()
}

#[test]
fn reward_follows_eq4() {
    let arms = [[true, true], [true, true]];
    let mut t = task();
    // Far from the bounds: the reward is the summed centroid displacement.
    t.reset(None, Some(&[20.0]), Some(&arms)).unwrap();
    let out = t.step(&[1, 1]).unwrap();
    let sum: f64 = t.displacement().iter().sum();
    assert_eq!(out, Outcome { reward: sum, ..Default::default() });
    assert!(sum.abs() > 1e-3, "{sum}");
    // Inside the soft zone: r_soft.
    t.reset(None, Some(&[5.6]), Some(&arms)).unwrap();
    assert_eq!(t.step(&[0, 0]).unwrap().reward, -0.3);
    // Past d_upper: terminate with r_terminate.
    t.reset(None, Some(&[69.9]), Some(&[[true, false], [true, true]])).unwrap();
    let out = t.step(&[2, 0]).unwrap();
    assert!(t.chain().gap(0) < 69.9, "the back swimmer's front sphere moved forward");
    assert!(!out.terminated);
    t.reset(None, Some(&[69.95]), Some(&arms)).unwrap();
    let out = t.step(&[0, 2]).unwrap();
    assert!(t.chain().gap(0) >= 70.0 && out.terminated && out.reward == -1.0, "{out:?}");
    assert_eq!(t.step(&[0, 0]).unwrap_err(), SwimmerError::EpisodeOver);
    // Contact is a collision.
    t.reset(None, Some(&[5.5]), Some(&[[true, false], [false, true]])).unwrap();
    let out = t.step(&[2, 1]).unwrap();
    assert!(out.terminated && out.collided && out.reward == -1.0);
}

#[test]
fn episodes_truncate_at_max_steps() {
    let p = TaskParams { max_steps: 3, ..Default::default() };
    let mut t = Task::new(SwimmerParams::default(), p, 2, 0, 0).unwrap();
    t.reset(None, Some(&[20.0]), None).unwrap();
    let flags: Vec<bool> = (0..3).map(|_| t.step(&[0, 0]).unwrap().truncated).collect();
    assert_eq!(flags, [false, false, true]);
    assert!(t.is_over());
}

#[test]
fn resets_are_seeded_and_explicit_gaps_are_checked() {
    let snapshot = |t: &Task| (t.chain().gap(0), t.chain().arms(0), t.chain().arms(1));
    let (mut a, mut b) = (task(), task());
    let mut seen = Vec::new();
    for _ in 0..20 {
        a.reset(None, None, None).unwrap();
        b.reset(None, None, None).unwrap();
        assert_eq!(snapshot(&a), snapshot(&b));
        let g = a.chain().gap(0);
        assert!((6.0..30.0).contains(&g), "{g}");
        seen.push(snapshot(&a));
    }
    assert!(seen.windows(2).any(|w| w[0] != w[1]));
    a.reset(Some(99), None, None).unwrap();
    let first = snapshot(&a);
    a.reset(Some(99), None, None).unwrap();
    assert_eq!(snapshot(&a), first);
    // Another stream of the same seed gives another draw.
    let mut c = Task::new(SwimmerParams::default(), TaskParams::default(), 2, 1, 5).unwrap();
    c.reset(Some(99), None, None).unwrap();
    assert_ne!(snapshot(&c), first);
    for (gap, want) in [(f64::NAN, "NaN"), (-3.0, "-3"), (1.5, "1.5"), (5.0, "5"), (71.0, "71")] {
        let e = a.reset(None, Some(&[gap]), None).unwrap_err();
        assert!(e.to_string().contains(want), "{e}");
    }
}

#[test]
fn batch_equals_a_loop_over_single_systems() {
    let make = |i: u64| Task::new(SwimmerParams::default(), TaskParams::default(), 2, 3, i).unwrap();
    let b = 100;
    let mut batch: Vec<Task> = (0..b as u64).map(make).collect();
    let mut single: Vec<Task> = (0..b as u64).map(make).collect();
    let mut out = vec![Outcome::default(); b];
    // A grain of 8 cuts the 100 systems into parallel jobs.
    for s in 0..50usize {
        let acts: Vec<i64> = (0..2 * b).map(|i| ((i * 7 + s * 3) % 3) as i64).collect();
        for_each_system(&mut batch, &acts, 2, &mut out, 1, 8, |_, t, a, o| {
            if t.is_over() {
                t.reset(None, None, None)?;
            }
            o[0] = t.step(a)?;
            Ok::<(), SwimmerError>(())
        })
        .unwrap();
        for (i, t) in single.iter_mut().enumerate() {
            if t.is_over() {
                t.reset(None, None, None).unwrap();
            }
            assert_eq!(t.step(&acts[2 * i..2 * i + 2]).unwrap(), out[i]);
            assert_eq!(t.chain().gap(0), batch[i].chain().gap(0));
        }
    }
}

#[test]
fn a_restored_snapshot_replays_steps_and_resets() {
    let mut a = task();
    for s in 0..37 {
        if a.is_over() {
            a.reset(None, None, None).unwrap();
        }
        a.step(&[(s % 3) as i64, ((s / 3) % 3) as i64]).unwrap();
    }
    let snap = a.snapshot();
    let mut b = Task::new(SwimmerParams::default(), TaskParams::default(), 2, 777, 3).unwrap();
    b.restore(&snap).unwrap();
    assert_eq!(b.snapshot(), snap);
    for s in 0..3000usize {
        if a.is_over() {
            a.reset(None, None, None).unwrap();
            b.reset(None, None, None).unwrap();
        }
        let act = [(s * 7 % 3) as i64, (s * 5 / 3 % 3) as i64];
        assert_eq!(a.step(&act).unwrap(), b.step(&act).unwrap());
        assert_eq!(a.chain().rear_positions(), b.chain().rear_positions());
    }
}

#[test]
fn a_soft_bound_equal_to_the_lower_one_removes_the_soft_band() {
    // The paper's ablation: d_soft = d_lower. Between the bounds every reward is the
    // displacement, never r_soft; at d_lower the episode still terminates.
    let p = TaskParams { d_soft: 5.0, ..TaskParams::default() };
    p.validate().unwrap();
    let (r, done) = p.reward(5.2, 5.2, 0.01);
    assert_eq!((r, done), (0.01, false));
    assert_eq!(p.reward(5.0, 5.0, 0.01), (p.r_terminate, true));
    let soft = TaskParams::default();
    assert_eq!(soft.reward(5.2, 5.2, 0.01), (soft.r_soft, false));
}

#[test]
fn snapshots_a_task_could_not_reach_are_refused_and_change_nothing() {
    let mut t = task();
    t.step(&[1, 0]).unwrap();
    let good = t.snapshot();
    let cases: [(TaskSnapshot, &str); 5] = [
        (TaskSnapshot { displacement: vec![f64::NAN, 0.0], ..good.clone() }, "displacement must be a finite number"),
        (TaskSnapshot { displacement: vec![0.0, f64::INFINITY], ..good.clone() }, "displacement must be a finite number"),
        (TaskSnapshot { steps: u64::MAX, ..good.clone() }, "steps = 18446744073709551615 is out of range"),
        (TaskSnapshot { rear: vec![1e17, 1e17 + 40.0], ..good.clone() }, "rear position = 100000000000000000 is out of range"),
        (TaskSnapshot { rear: vec![f64::NAN, 30.0], ..good.clone() }, "rear position = NaN is out of range"),
    ];
    for (bad, message) in cases {
        let e = t.restore(&bad).unwrap_err();
        assert!(e.to_string().starts_with(message), "{e}");
        assert_eq!(t.snapshot(), good, "a refused restore changed the task");
    }
}

#[test]
fn a_share_of_resets_is_the_evaluation_start_and_a_share_of_zero_keeps_the_stream() {
    let start = |share: f64| TaskParams { reset_start_share: share, reset_start_gap: 20.0, ..Default::default() };
    let draws = |p: TaskParams, n: usize| {
        let mut t = Task::new(SwimmerParams::default(), p, n, 7, 3).unwrap();
        (0..400)
            .map(|_| {
                t.reset(None, None, None).unwrap();
                ((0..n - 1).map(|k| t.chain().gap(k)).collect::<Vec<_>>(), (0..n).map(|k| t.chain().arms(k)).collect::<Vec<_>>())
            })
            .collect::<Vec<_>>()
    };
    let is_start = |(gaps, arms): &(Vec<f64>, Vec<[bool; 2]>)| {
        gaps.iter().all(|&g| (g - 20.0).abs() < 1e-9) && arms.iter().all(|a| *a == [true, true])
    };
    // A share of 0 draws exactly what the task without the setting draws.
    assert_eq!(draws(start(0.0), 3), draws(TaskParams::default(), 3));
    assert!(draws(start(1.0), 3).iter().all(is_start));
    let half = draws(start(0.5), 3);
    let starts = half.iter().filter(|d| is_start(d)).count();
    assert!((150..=250).contains(&starts), "{starts} of 400 resets at the start with a share of 0.5");
    // The others are draws from the reset range.
    for (gaps, _) in half.iter().filter(|d| !is_start(d)) {
        assert!(gaps.iter().all(|g| (6.0..30.0).contains(g)), "{gaps:?}");
    }
    // Explicit initial conditions still win.
    let mut t = Task::new(SwimmerParams::default(), start(1.0), 2, 7, 3).unwrap();
    t.reset(None, Some(&[9.0]), Some(&[[false, true], [true, false]])).unwrap();
    assert_eq!((t.chain().gap(0), t.chain().arms(0), t.chain().arms(1)), (9.0, [false, true], [true, false]));
}
