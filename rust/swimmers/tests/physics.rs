//! The physical facts the core must obey, checked on it: symmetries, the scallop theorem, the
//! small-amplitude limit, convergence of the integrators, agreement with the 3-D mobility.

// Numeric checks index several arrays by the same sphere or arm.
#![allow(clippy::needless_range_loop)]

use glam::{DMat3, DVec3};
use swimmers::mobility3d::solve_swimmers;
use swimmers::{Chain, Integrator, Mobility, SwimmerError, SwimmerParams};

/// Integration accuracy expected of the default integrator per step.
const STEP_TOL: f64 = 1e-9;
/// Round-off level of one force-free solve.
const ROUND_OFF: f64 = 1e-12;

/// Every step integrated with the default integrator (collocation, RK4 near contact).
fn direct() -> SwimmerParams {
    SwimmerParams { tabulate: false, ..Default::default() }
}

/// Every step integrated with RK4 at `substeps`.
fn rk4() -> SwimmerParams {
    SwimmerParams { integrator: Integrator::Rk4, ..direct() }
}

fn lone(params: SwimmerParams) -> Chain {
    Chain::new(params, &[], &[[true, true]]).unwrap()
}

/// Centroid displacements of a sequence of steps, one `Vec` per step.
fn run(chain: &mut Chain, actions: &[&[i64]]) -> Vec<Vec<f64>> {
    actions
        .iter()
        .map(|a| {
            let mut d = vec![0.0; chain.n_swimmers()];
            chain.step(a, &mut d).unwrap();
            d
        })
        .collect()
}

#[test]
fn scallop_theorem_reciprocal_strokes_return_to_start() {
    for params in [direct(), rk4(), SwimmerParams::default()] {
        // A lone swimmer toggling one arm twice.
        for arm in [1, 2] {
            let mut c = lone(params);
            let x0 = c.centroid(0);
            let d = run(&mut c, &[&[arm], &[arm]]);
            assert!(d[0][0].abs() > 0.01, "a single stroke moves the swimmer");
            assert!((c.centroid(0) - x0).abs() < STEP_TOL, "net {}", c.centroid(0) - x0);
        }
        // A pair doing any joint action and then undoing it: both swimmers come back.
        for joint in 1..9i64 {
            let a = [joint % 3, joint / 3];
            let mut c = Chain::new(params, &[11.0], &[[true, false], [false, true]]).unwrap();
            let x0 = [c.centroid(0), c.centroid(1)];
            run(&mut c, &[&a, &a]);
            for k in 0..2 {
                assert!((c.centroid(k) - x0[k]).abs() < STEP_TOL, "joint {joint}, swimmer {k}");
            }
        }
    }
}

#[test]
fn ng_stroke_moves_forward_with_mirror_time_reversal_symmetry() {
    for params in [direct(), rk4()] {
        let mut c = lone(params);
        let d: Vec<f64> = run(&mut c, &[&[1], &[2], &[1], &[2]]).iter().map(|v| v[0]).collect();
        assert!(d.iter().sum::<f64>() > 0.0, "N-G stroke swims towards +x: {d:?}");
        assert!((d[0] - d[3]).abs() < STEP_TOL, "step 1 {} vs step 4 {}", d[0], d[3]);
        assert!((d[1] - d[2]).abs() < STEP_TOL, "step 2 {} vs step 3 {}", d[1], d[2]);
        assert!((d[0] - d[1]).abs() > 1e-3, "the symmetry is not trivial");
    }
}

#[test]
fn small_amplitude_limit_matches_golestanian_ajdari() {
    // Arms 200 +- 0.5: R / L = 1/200, loop area A = 1 in the (L1, L2) plane.
    let (l, eps) = (200.0, 0.5);
    for base in [direct(), rk4()] {
        let params = SwimmerParams { arm_extended: l + eps, arm_contracted: l - eps, substeps: 64, ..base };
        let mut c = lone(params);
        let net: f64 = run(&mut c, &[&[1], &[2], &[1], &[2]]).iter().map(|v| v[0]).sum();
        let area = (2.0 * eps) * (2.0 * eps);
        let k = (1.0 / 3.0) * (2.0 / (l * l) - 1.0 / (4.0 * l * l));
        let theory = k * area;
        assert!((net / theory - 1.0).abs() < 0.01, "net {net:e} vs K A = {theory:e}");
    }
}

#[test]
fn force_free_and_arm_rates_hold_to_round_off() {
    for mobility in [Mobility::Oseen, Mobility::RotnePragerYamakawa] {
        let params = SwimmerParams { mobility, ..direct() };
        let mut c = Chain::new(params, &[7.3, 9.1], &[[true, false], [false, false], [true, true]]).unwrap();
        let rates = [-4.0, 0.0, 4.0, 0.0, 0.0, -4.0];
        let e = c.evaluate(&rates).unwrap();
        let scale = e.forces.iter().fold(0.0f64, |m, f| m.max(f.abs()));
        assert!(scale > 1.0, "the arms push: {scale}");
        for k in 0..3 {
            let f: f64 = e.forces[3 * k..3 * k + 3].iter().sum();
            assert!(f.abs() < ROUND_OFF * scale, "swimmer {k} net force {f}");
            for j in 0..2 {
                let s = 3 * k + j;
                let rate = e.velocities[s + 1] - e.velocities[s];
                assert!((rate - rates[2 * k + j]).abs() < ROUND_OFF * 10.0, "arm rate {rate}");
            }
        }
    }
}

#[test]
fn integrator_converges_at_fourth_order() {
    let at = |substeps| {
        let p = SwimmerParams { substeps, ..rk4() };
        let mut c = Chain::new(p, &[6.5], &[[true, false], [false, true]]).unwrap();
        let mut d = [0.0; 2];
        c.step(&[2, 1], &mut d).unwrap();
        d[0]
    };
    let reference = at(2048);
    let errors: Vec<f64> = [8, 16, 32].iter().map(|&n| (at(n) - reference).abs()).collect();
    for w in errors.windows(2) {
        let order = (w[0] / w[1]).log2();
        assert!((3.7..4.3).contains(&order), "observed order {order}, errors {errors:?}");
    }
    assert!((at(rk4().substeps) - reference).abs() < STEP_TOL, "default RK4 accuracy");
    let mut c = Chain::new(direct(), &[6.5], &[[true, false], [false, true]]).unwrap();
    let mut d = [0.0; 2];
    c.step(&[2, 1], &mut d).unwrap();
    assert!((d[0] - reference).abs() < STEP_TOL, "collocation {} vs {reference}", d[0]);
}

#[test]
fn colinear_path_agrees_with_general_3d_assembly() {
    for mobility in [Mobility::Oseen, Mobility::RotnePragerYamakawa] {
        let params = SwimmerParams { mobility, ..direct() };
        let mut c = Chain::new(params, &[6.2, 13.0], &[[false, true], [true, true], [false, false]]).unwrap();
        let rates = [4.0, -4.0, 0.0, 4.0, -4.0, 0.0];
        let e = c.evaluate(&rates).unwrap();
        let pos: Vec<DVec3> = e.positions.iter().map(|&x| DVec3::new(x, 0.0, 0.0)).collect();
        let (v3, t3) = solve_swimmers(&params, &pos, &rates).unwrap();
        for i in 0..9 {
            assert!((v3[i].x - e.velocities[i]).abs() < ROUND_OFF, "sphere {i}");
            assert!(v3[i].y.abs() < ROUND_OFF && v3[i].z.abs() < ROUND_OFF);
        }
        for a in 0..6 {
            assert!((t3[a] - e.tensions[a]).abs() < ROUND_OFF * 1e3, "tension {a}");
        }
        // The 3-D solve is frame independent: rotate everything, the velocities rotate.
        let rot = DMat3::from_axis_angle(DVec3::new(1.0, 2.0, -0.5).normalize(), 0.7);
        let rotated: Vec<DVec3> = pos.iter().map(|&p| rot * p).collect();
        let (vr, _) = solve_swimmers(&params, &rotated, &rates).unwrap();
        for i in 0..9 {
            assert!((vr[i] - rot * v3[i]).length() < ROUND_OFF);
        }
    }
}

#[test]
fn mirrored_pair_moves_mirrored() {
    // Reflect x -> -x: the order of swimmers and of each swimmer's arms reverses, arm 1 and
    // arm 2 swap roles, and every displacement changes sign.
    for params in [direct(), rk4(), SwimmerParams::default()] {
        for config in 0..16usize {
            let arms = [[config & 1 != 0, config & 2 != 0], [config & 4 != 0, config & 8 != 0]];
            let mirror = [[arms[1][1], arms[1][0]], [arms[0][1], arms[0][0]]];
            let swap = |a: i64| if a == 0 { 0 } else { 3 - a };
            for joint in 1..9i64 {
                let a = [joint % 3, joint / 3];
                let mut c = Chain::new(params, &[8.5], &arms).unwrap();
                let mut m = Chain::new(params, &[8.5], &mirror).unwrap();
                let (mut d, mut dm) = ([0.0; 2], [0.0; 2]);
                c.step(&a, &mut d).unwrap();
                m.step(&[swap(a[1]), swap(a[0])], &mut dm).unwrap();
                assert!((d[0] + dm[1]).abs() < STEP_TOL, "config {config} joint {joint}");
                assert!((d[1] + dm[0]).abs() < STEP_TOL, "config {config} joint {joint}");
            }
        }
    }
}

#[test]
fn tabulated_step_map_matches_fine_integration() {
    let fine = SwimmerParams { substeps: 1024, ..rk4() };
    let mut worst: f64 = 0.0;
    for config in 0..16usize {
        let arms = [[config & 1 != 0, config & 2 != 0], [config & 4 != 0, config & 8 != 0]];
        for joint in 1..9i64 {
            let a = [joint % 3, joint / 3];
            for gap in [2.3, 3.1, 4.4, 5.05, 5.4, 5.71, 6.02, 6.33, 6.9, 7.25, 7.9, 11.4, 23.7, 68.2, 450.0] {
                let mut t = Chain::new(SwimmerParams::default(), &[gap], &arms).unwrap();
                let mut f = Chain::new(fine, &[gap], &arms).unwrap();
                let (mut dt, mut df) = ([0.0; 2], [0.0; 2]);
                match (t.step(&a, &mut dt), f.step(&a, &mut df)) {
                    (Ok(()), Ok(())) => {
                        worst = worst.max((dt[0] - df[0]).abs()).max((dt[1] - df[1]).abs());
                    }
                    (Err(SwimmerError::Contact { .. }), Err(SwimmerError::Contact { .. })) => {}
                    other => panic!("config {config} joint {joint} gap {gap}: {other:?}"),
                }
            }
        }
    }
    assert!(worst < STEP_TOL, "worst table error {worst:e}");
}

#[test]
fn contact_is_refused_and_leaves_the_chain_unchanged() {
    // Back swimmer extends its front arm, front swimmer extends its rear arm, from gap 5.5.
    let arms = [[true, false], [false, true]];
    for params in [direct(), rk4(), SwimmerParams::default()] {
        let mut c = Chain::new(params, &[5.5], &arms).unwrap();
        let mut d = [0.0; 2];
        let err = c.step(&[2, 1], &mut d).unwrap_err();
        assert!(matches!(err, SwimmerError::Contact { gap: 0, .. }), "{err:?}");
        assert_eq!(c.gap(0), 5.5);
        assert_eq!(c.arms(0), [true, false]);
    }
}

#[test]
fn no_accepted_step_ends_with_spheres_overlapping() {
    // RK4 checks contact at its stage points; this step's last stage point is just above
    // 2 R while the end of the step is 5e-11 below it. It must be refused.
    let arms = [[true, true], [false, false]];
    for params in [direct(), rk4(), SwimmerParams::default()] {
        let mut c = Chain::new(params, &[2.06734375951627], &arms).unwrap();
        let mut d = [0.0; 2];
        match c.step(&[1, 2], &mut d) {
            Ok(()) => assert!(c.gap(0) >= 2.0 * params.radius, "ended at gap {}", c.gap(0)),
            Err(SwimmerError::Contact { .. }) => assert!((c.gap(0) - 2.06734375951627).abs() < 1e-12),
            Err(e) => panic!("{e:?}"),
        }
        // Whatever the step did, the state it left can be set again (a checkpoint resumes).
        let (rear, ext) = (c.rear_positions().to_vec(), [c.arms(0), c.arms(1)]);
        c.set_positions(&rear, &ext).unwrap();
    }
}

#[test]
fn the_motion_is_the_same_at_any_length_scale_and_viscosity() {
    // Stokes flow is linear and the arms are prescribed: scaling every length by s scales
    // every displacement by s, and the viscosity drops out. The kernel computes in radius
    // units, so a scaled geometry also shares the step table (same cost to build and step).
    let gaps = [7.3, 11.0];
    let arms = [[true, false], [false, true], [true, true]];
    let acts = [1, 2, 1];
    let run = |p: SwimmerParams, n: usize| {
        let s = p.radius;
        let g: Vec<f64> = gaps[..n - 1].iter().map(|g| g * s).collect();
        let mut c = Chain::new(p, &g, &arms[..n]).unwrap();
        let mut d = vec![0.0; n];
        c.step(&acts[..n], &mut d).unwrap();
        (d, c.gap(0) / s)
    };
    for base in [SwimmerParams::default(), direct()] {
        for n in [2, 3] {
            let (unit, gap) = run(base, n);
            for (s, mu) in [(1e-250, 1.0), (1e-3, 5e-324), (7.3, 1e308), (1e250, 3.0)] {
                let p = SwimmerParams { radius: s, arm_extended: 10.0 * s, arm_contracted: 6.0 * s, viscosity: mu, ..base };
                let (d, g) = run(p, n);
                for k in 0..n {
                    assert!((d[k] / s - unit[k]).abs() < 1e-12, "scale {s:e}, viscosity {mu:e}, N = {n}: {} vs {}", d[k] / s, unit[k]);
                }
                assert!((g - gap).abs() < 1e-12 * gap);
            }
        }
    }
    let scaled = SwimmerParams { radius: 0.01, arm_extended: 0.1, arm_contracted: 0.06, ..SwimmerParams::default() };
    let a = swimmers::StepTable::shared(&scaled.in_radius_units()).unwrap();
    let b = swimmers::StepTable::shared(&SwimmerParams::default().in_radius_units()).unwrap();
    assert!(std::sync::Arc::ptr_eq(&a, &b), "a geometry equal up to scale builds no second table");
}

#[test]
fn a_refused_step_leaves_the_displacement_buffer_as_it_was() {
    let mut c = Chain::new(direct(), &[5.5], &[[true, false], [false, true]]).unwrap();
    let mut d = [123.0, 456.0];
    assert!(matches!(c.step(&[2, 1], &mut d), Err(SwimmerError::Contact { gap: 0, start, .. }) if start == 5.5));
    assert_eq!(d, [123.0, 456.0]);
}
