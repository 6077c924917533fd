//! Chains of three and four swimmers (and five and eight for the accuracy): the default integrator (Gauss-Legendre collocation)
//! against a fine RK4 integration, mirror symmetry, the far-apart limit and contact.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swimmers::{Chain, Integrator, SwimmerError, SwimmerParams};

/// Accuracy asked of every step's displacements.
const STEP_TOL: f64 = 1e-9;

fn direct() -> SwimmerParams {
    SwimmerParams { tabulate: false, ..Default::default() }
}

/// RK4 at 4096 substeps: its own error is below 1e-13 per step (fourth order from 3.9e-11
/// at 256 substeps).
fn fine() -> SwimmerParams {
    SwimmerParams { integrator: Integrator::Rk4, substeps: 4096, ..direct() }
}

/// Random action sequences from random states (gaps 2.2 to 14, so that near-contact steps
/// come up); a system that touches or leaves [2.2, 40] is placed anew. Returns the worst
/// error and how many steps ended within 1 of contact.
fn compare_with_fine(n: usize, steps: usize, seed: u64) -> (f64, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let draw = |rng: &mut ChaCha8Rng| -> (Vec<f64>, Vec<[bool; 2]>) {
        ((0..n - 1).map(|_| rng.random_range(2.2..14.0)).collect(), (0..n).map(|_| [rng.random_bool(0.5), rng.random_bool(0.5)]).collect())
    };
    let (gaps, arms) = draw(&mut rng);
    let mut a = Chain::new(direct(), &gaps, &arms).unwrap();
    let mut b = Chain::new(fine(), &gaps, &arms).unwrap();
    let (mut worst, mut near) = (0.0f64, 0);
    let (mut da, mut db) = (vec![0.0; n], vec![0.0; n]);
    for _ in 0..steps {
        let acts: Vec<i64> = (0..n).map(|_| rng.random_range(0..3)).collect();
        match (a.step(&acts, &mut da), b.step(&acts, &mut db)) {
            (Ok(()), Ok(())) => {
                for k in 0..n {
                    worst = worst.max((da[k] - db[k]).abs());
                    assert!((a.rear_positions()[k] - b.rear_positions()[k]).abs() < 10.0 * STEP_TOL);
                }
                near += (0..n - 1).any(|k| b.gap(k) < 3.0) as usize;
            }
            (Err(SwimmerError::Contact { .. }), Err(SwimmerError::Contact { .. })) => {}
            other => panic!("N = {n}: {other:?} from gaps {:?}", (0..n - 1).map(|k| b.gap(k)).collect::<Vec<_>>()),
        }
        if (0..n - 1).any(|k| !(2.2..40.0).contains(&b.gap(k))) || da.iter().all(|&d| d == 0.0) {
            let (gaps, arms) = draw(&mut rng);
            a.set_state(&gaps, &arms).unwrap();
            b.set_state(&gaps, &arms).unwrap();
        } else {
            // Keep both on exactly the same state, so each step is compared on its own.
            let arms: Vec<[bool; 2]> = (0..n).map(|k| b.arms(k)).collect();
            a.set_positions(b.rear_positions(), &arms).unwrap();
        }
    }
    (worst, near)
}

#[test]
fn three_and_four_swimmers_match_fine_integration() {
    for (n, seed) in [(3, 1), (4, 2)] {
        let (worst, near) = compare_with_fine(n, 400, seed);
        assert!(worst < STEP_TOL, "N = {n}: worst error {worst:e}");
        assert!(near > 5, "N = {n}: only {near} steps came near contact");
    }
}

#[test]
fn chains_of_five_eight_and_sixteen_match_fine_integration() {
    // Collocation serves chains of up to MAX_COLLOCATED_SWIMMERS (its buffers are sized per N
    // at compile time); these sizes run the same generic code as 3 and 4 with far more pairs.
    assert_eq!(swimmers::MAX_COLLOCATED_SWIMMERS, 16);
    for (n, seed, steps) in [(5, 3, 60), (8, 4, 60), (16, 6, 12)] {
        let (worst, _) = compare_with_fine(n, steps, seed);
        assert!(worst < STEP_TOL, "N = {n}: worst error {worst:e}");
    }
}

#[test]
fn chains_longer_than_collocation_serves_step_with_rk4_and_the_longest_are_refused() {
    // Past MAX_COLLOCATED_SWIMMERS every step is RK4 (the same as integrator = "rk4").
    let n = swimmers::MAX_COLLOCATED_SWIMMERS + 1;
    let arms = vec![[true, false]; n];
    let gaps = vec![9.0; n - 1];
    let acts: Vec<i64> = (0..n).map(|k| (k % 3) as i64).collect();
    let mut a = Chain::new(direct(), &gaps, &arms).unwrap();
    let mut b = Chain::new(SwimmerParams { integrator: Integrator::Rk4, ..direct() }, &gaps, &arms).unwrap();
    let (mut da, mut db) = (vec![0.0; n], vec![0.0; n]);
    a.step(&acts, &mut da).unwrap();
    b.step(&acts, &mut db).unwrap();
    assert_eq!(da, db);
    assert!(da.iter().any(|d| d.abs() > 1e-3));
    let e = Chain::new(direct(), &vec![9.0; swimmers::MAX_SWIMMERS], &[[true, true]; swimmers::MAX_SWIMMERS + 1]).unwrap_err();
    assert!(matches!(e, SwimmerError::CountOutOfRange { name: "n_swimmers", value: 65, high: 64, .. }), "{e}");
}

#[test]
fn mirrored_chain_of_three_moves_mirrored() {
    // Reflect x -> -x: the swimmers' order and each swimmer's arms reverse, actions 1 and 2
    // swap, the gaps reverse, and every displacement changes sign.
    let swap = |a: i64| if a == 0 { 0 } else { 3 - a };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..60 {
        let gaps = [rng.random_range(4.0..20.0), rng.random_range(4.0..20.0)];
        let arms: Vec<[bool; 2]> = (0..3).map(|_| [rng.random_bool(0.5), rng.random_bool(0.5)]).collect();
        let acts: Vec<i64> = (0..3).map(|_| rng.random_range(0..3)).collect();
        let mirror_arms: Vec<[bool; 2]> = arms.iter().rev().map(|a| [a[1], a[0]]).collect();
        let mirror_acts: Vec<i64> = acts.iter().rev().map(|&a| swap(a)).collect();
        let mut c = Chain::new(direct(), &gaps, &arms).unwrap();
        let mut m = Chain::new(direct(), &[gaps[1], gaps[0]], &mirror_arms).unwrap();
        let (mut d, mut dm) = ([0.0; 3], [0.0; 3]);
        match (c.step(&acts, &mut d), m.step(&mirror_acts, &mut dm)) {
            (Ok(()), Ok(())) => {
                for k in 0..3 {
                    assert!((d[k] + dm[2 - k]).abs() < STEP_TOL, "gaps {gaps:?} arms {arms:?} acts {acts:?}: {d:?} vs {dm:?}");
                }
            }
            (Err(_), Err(_)) => {}
            other => panic!("only one of a mirrored pair touched: {other:?}"),
        }
    }
}

#[test]
fn three_swimmers_far_apart_move_as_lone_swimmers() {
    // Each swimmer's displacement tends to a lone swimmer's as the gaps grow. The Oseen
    // tensor couples spheres as 1 / d, but each swimmer is force-free: the Stokeslets of its
    // three spheres cancel and its far field is a force dipole, so the coupling of the
    // displacements falls as 1 / d^2.
    let arms = [[true, false], [false, true], [true, true]];
    let acts = [1, 2, 2];
    let lone: Vec<f64> = (0..3)
        .map(|k| {
            let mut c = Chain::new(direct(), &[], &[arms[k]]).unwrap();
            let mut d = [0.0];
            c.step(&[acts[k]], &mut d).unwrap();
            d[0]
        })
        .collect();
    let coupling = |gap: f64| {
        let mut c = Chain::new(direct(), &[gap, gap], &arms).unwrap();
        let mut d = [0.0; 3];
        c.step(&acts, &mut d).unwrap();
        (0..3).map(|k| (d[k] - lone[k]).abs()).fold(0.0, f64::max)
    };
    let (near, far) = (coupling(300.0), coupling(3000.0));
    assert!(near > 1e-5, "the swimmers do couple at d = 300: {near:e}");
    let exponent = (near / far).log10();
    assert!((1.9..2.1).contains(&exponent), "coupling falls as d^-{exponent}: {near:e} at 300, {far:e} at 3000");
}

#[test]
fn contact_in_a_chain_of_three_is_refused_and_leaves_it_unchanged() {
    // The middle swimmer extends its rear arm towards the back one, which extends its front arm.
    let arms = [[true, false], [false, true], [true, true]];
    let mut c = Chain::new(direct(), &[5.5, 12.0], &arms).unwrap();
    let before = c.rear_positions().to_vec();
    let mut d = [0.0; 3];
    let err = c.step(&[2, 1, 0], &mut d).unwrap_err();
    assert!(matches!(err, SwimmerError::Contact { gap: 0, .. }), "{err:?}");
    assert_eq!(c.rear_positions(), &before[..]);
    assert_eq!(c.arms(1), [false, true]);
}
