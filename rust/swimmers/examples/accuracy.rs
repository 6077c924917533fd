//! Measures the integrator: the error of the per-step displacement of a pair against a much
//! finer integration, for each number of RK4 substeps, over every arm configuration and joint
//! action at several start gaps; then the error of the tabulated step map and its build time.
//!
//! cargo run --release -p swimmers --example accuracy

use std::time::Instant;
use swimmers::{Chain, StepTable, SwimmerParams};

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
                    (Some(d), Some(r)) => {
                        worst = worst.max((d[0] - r[0]).abs()).max((d[1] - r[1]).abs())
                    }
                    _ => contacts += 1,
                }
            }
        }
    }
    (worst, contacts)
}

fn main() {
    let direct = SwimmerParams { tabulate: false, ..Default::default() };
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
        reference.substeps, probe.len(), probe[0], probe[probe.len() - 1]
    );
    let (worst, _) = worst_error(direct, reference, &probe);
    println!("direct RK4 at the default {} substeps on the same gaps: max|error| {worst:.3e}", direct.substeps);
}
