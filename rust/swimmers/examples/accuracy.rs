//! Measures the integrators: the error of the per-step displacement of a pair against a much
//! finer integration, for each number of RK4 substeps, over every arm configuration and joint
//! action at several start gaps; then the error of the tabulated step map and its build time;
//! then, for chains of 2, 3 and 4 swimmers in random states (near contact included), the
//! error of the default integrator (Gauss-Legendre collocation) and of RK4 x 256.
//!
//! cargo run --release -p swimmers --example accuracy

use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swimmers::{Chain, Integrator, StepTable, SwimmerParams};

fn configs() -> impl Iterator<Item = [[bool; 2]; 2]> {
    (0..16).map(|c| [[c & 1 != 0, c & 2 != 0], [c & 4 != 0, c & 8 != 0]])
}

/// Centroid displacements of one step from `gap`, or `None` where spheres touch.
fn step(params: SwimmerParams, gap: f64, ext: &[[bool; 2]; 2], a: [i64; 2]) -> Option<[f64; 2]> {
    let mut chain = Chain::new(params, &[gap], ext).unwrap();
    let mut d = [0.0; 2];
    chain.step(&a, &mut d).ok().map(|_| d)
}

/// Largest error of `params` against `reference` over configurations, actions and `gaps`.
fn worst_error(params: SwimmerParams, reference: SwimmerParams, gaps: &[f64]) -> (f64, usize) {
    let mut worst: f64 = 0.0;
    let mut contacts = 0;
    for ext in configs() {
        for joint in 1..9 {
            let a = [joint % 3, joint / 3];
            for &gap in gaps {
                match (step(params, gap, &ext, a), step(reference, gap, &ext, a)) {
                    (Some(d), Some(r)) => worst = worst.max((d[0] - r[0]).abs()).max((d[1] - r[1]).abs()),
                    _ => contacts += 1,
                }
            }
        }
    }
    (worst, contacts)
}

fn main() {
    let direct = SwimmerParams { tabulate: false, integrator: Integrator::Rk4, ..Default::default() };
    let reference = SwimmerParams { substeps: 4096, ..direct };
    let gaps = [5.0, 5.5, 6.0, 7.0, 8.0, 10.0, 20.0, 70.0];
    println!("direct RK4 against {} substeps, gaps {gaps:?}", reference.substeps);
    println!("substeps  max|error|   (steps ending in contact, skipped)");
    for substeps in [8usize, 16, 32, 64, 128, 256] {
        let (worst, contacts) = worst_error(SwimmerParams { substeps, ..direct }, reference, &gaps);
        println!("{substeps:8}  {worst:.3e}   ({contacts})");
    }

    let params = SwimmerParams::default();
    let t0 = Instant::now();
    let _table = StepTable::build(&params);
    println!("\ntable build (default params, {} threads): {:.2} s", rayon::current_num_threads(), t0.elapsed().as_secs_f64());
    // Gaps off the table's nodes, from near contact to the far field.
    let probe: Vec<f64> = (0..60).map(|i| 2.0 * 1.07f64.powi(i) + 0.0137 * i as f64).collect();
    let reference = SwimmerParams { substeps: 1024, ..direct };
    let (worst, contacts) = worst_error(params, reference, &probe);
    println!(
        "tabulated step map against {} substeps, {} gaps in [{:.1}, {:.0}]: max|error| {worst:.3e} ({contacts} contact steps)",
        reference.substeps,
        probe.len(),
        probe[0],
        probe[probe.len() - 1]
    );
    let (worst, _) = worst_error(direct, reference, &probe);
    println!("direct RK4 at the default {} substeps on the same gaps: max|error| {worst:.3e}", direct.substeps);
    let colloc = SwimmerParams { tabulate: false, ..Default::default() };
    let (worst, _) = worst_error(colloc, reference, &probe);
    println!("direct collocation (the default integrator) on the same gaps: max|error| {worst:.3e}");
    chains();
}

/// Worst error of `params` against `reference` over `count` random steps of chains of `n`:
/// random arms and actions (not all idle), gaps uniform in `[gap_low, gap_high)`, by the
/// smallest gap met (start or end of the step, from the reference) in `bins`.
fn chain_errors(
    params: SwimmerParams,
    reference: SwimmerParams,
    n: usize,
    gap_low: f64,
    gap_high: f64,
    count: usize,
    bins: &[f64],
) -> (Vec<f64>, Vec<usize>, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(n as u64);
    let (mut worst, mut seen) = (vec![0.0f64; bins.len()], vec![0usize; bins.len()]);
    let mut seconds = 0.0;
    let mut done = 0;
    while done < count {
        let arms: Vec<[bool; 2]> = (0..n).map(|_| [rng.random_bool(0.5), rng.random_bool(0.5)]).collect();
        let gaps: Vec<f64> = (0..n - 1).map(|_| gap_low + (gap_high - gap_low) * rng.random::<f64>()).collect();
        let acts: Vec<i64> = (0..n).map(|_| rng.random_range(0..3)).collect();
        if acts.iter().all(|&a| a == 0) {
            continue;
        }
        let mut fine = Chain::new(reference, &gaps, &arms).unwrap();
        let mut d_ref = vec![0.0; n];
        if fine.step(&acts, &mut d_ref).is_err() {
            continue;
        }
        let mut chain = Chain::new(params, &gaps, &arms).unwrap();
        let mut d = vec![0.0; n];
        let t0 = Instant::now();
        let ok = chain.step(&acts, &mut d).is_ok();
        seconds += t0.elapsed().as_secs_f64();
        let met = gaps.iter().chain((0..n - 1).map(|k| fine.gap(k)).collect::<Vec<_>>().iter()).cloned().fold(f64::INFINITY, f64::min);
        let bin = bins.iter().rposition(|&b| met >= b).unwrap_or(0);
        let err = if ok { (0..n).map(|k| (d[k] - d_ref[k]).abs()).fold(0.0, f64::max) } else { f64::INFINITY };
        worst[bin] = worst[bin].max(err);
        seen[bin] += 1;
        done += 1;
    }
    (worst, seen, seconds / count as f64)
}

fn chains() {
    let reference = SwimmerParams { tabulate: false, integrator: Integrator::Rk4, substeps: 4096, ..Default::default() };
    let colloc = SwimmerParams { tabulate: false, ..Default::default() };
    let rk4 = SwimmerParams { integrator: Integrator::Rk4, ..colloc };
    let bins = [2.0, 2.5, 3.0, 4.0, 6.0, 10.0, 20.0];
    println!("\nchains in random states against RK4 x 4096: max|error| of the centroid displacements,");
    println!("by the smallest gap met at the start or end of the step (columns: from that gap up to the next)");
    println!("{:>3} {:>11} {:>14} {}", "N", "integrator", "start gaps", bins.iter().map(|b| format!("{b:>9}")).collect::<String>());
    for n in [2, 3, 4] {
        for (name, p) in [("collocation", colloc), ("rk4 x 256", rk4)] {
            for (lo, hi, count) in [(2.0, 8.0, 1500), (5.0, 45.0, 1500)] {
                let (worst, seen, secs) = chain_errors(p, reference, n, lo, hi, count, &bins);
                let cells: String =
                    worst.iter().zip(&seen).map(|(w, s)| if *s == 0 { format!("{:>9}", "-") } else { format!("{w:>9.1e}") }).collect();
                println!("{n:>3} {name:>11} {:>14} {cells}   {:.1} us/step", format!("[{lo}, {hi})"), secs * 1e6);
            }
        }
    }
}
