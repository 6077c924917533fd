//! Stepping throughput: one pair on one thread (tabulated, collocation, RK4), batches of pairs
//! over rayon's pool, and batches of chains of three and four swimmers (one and all threads). Prints the median of several repeats.
//!
//! cargo bench -p swimmers --bench step

use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use swimmers::batch::{for_each_system, grain};
use swimmers::{Chain, Integrator, SwimmerParams, Task, TaskParams};

const REPEATS: usize = 7;

/// Random joint actions of a pair, drawn before timing.
fn actions(len: usize, seed: u64) -> Vec<i64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..2 * len).map(|_| rng.random_range(0..3)).collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Steps one pair through `acts`, putting it back at gap 12 whenever the gap leaves [6, 60]
/// (contact steps are skipped the same way). Returns steps per second.
fn single(params: SwimmerParams, acts: &[i64]) -> f64 {
    let arms = [[true, true]; 2];
    let mut chain = Chain::new(params, &[12.0], &arms).unwrap();
    let mut disp = [0.0; 2];
    let t0 = Instant::now();
    for a in acts.chunks(2) {
        let ok = chain.step(a, &mut disp).is_ok();
        let g = chain.gap(0);
        if !ok || !(6.0..60.0).contains(&g) {
            chain.set_state(&[12.0], &[chain.arms(0), chain.arms(1)]).unwrap();
        }
    }
    std::hint::black_box(disp);
    (acts.len() / 2) as f64 / t0.elapsed().as_secs_f64()
}

/// Steps `b` tasks of `n` swimmers for `steps` steps through the batch helper with random
/// actions; resets finished episodes. Returns system-steps per second.
fn batched(b: usize, n: usize, steps: usize) -> f64 {
    let mut tasks: Vec<Task> =
        (0..b).map(|i| Task::new(SwimmerParams::default(), TaskParams::default(), n, 7, i as u64).unwrap()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let acts: Vec<i64> = (0..n * b * steps).map(|_| rng.random_range(0..3)).collect();
    let tabulated = tasks[0].chain().is_tabulated();
    let mut out = vec![swimmers::Outcome::default(); b];
    let t0 = Instant::now();
    for s in 0..steps {
        let a = &acts[n * b * s..n * b * (s + 1)];
        for_each_system(&mut tasks, a, n, &mut out, 1, grain(tabulated), |_, task, act, o| {
            if task.is_over() {
                task.reset(None, None, None)?;
            }
            o[0] = task.step(act)?;
            Ok::<(), swimmers::SwimmerError>(())
        })
        .unwrap();
    }
    (b * steps) as f64 / t0.elapsed().as_secs_f64()
}

fn main() {
    // Build the shared table before timing.
    let tab = SwimmerParams::default();
    let t0 = Instant::now();
    let _ = Chain::new(tab, &[12.0], &[[true, true]; 2]).unwrap();
    println!("table build: {:.2} s", t0.elapsed().as_secs_f64());

    let acts = actions(200_000, 1);
    let rates: Vec<f64> = (0..REPEATS).map(|_| single(tab, &acts)).collect();
    println!("one pair, tabulated, 1 thread:      {:>12.0} steps/s (median of {REPEATS})", median(rates));

    let direct = SwimmerParams { tabulate: false, ..tab };
    let acts = actions(20_000, 2);
    let rates: Vec<f64> = (0..REPEATS).map(|_| single(direct, &acts)).collect();
    println!("one pair, direct collocation, 1 thread: {:>8.0} steps/s (median of {REPEATS})", median(rates));
    let rk4 = SwimmerParams { integrator: Integrator::Rk4, ..direct };
    let acts = actions(2_000, 2);
    let rates: Vec<f64> = (0..REPEATS).map(|_| single(rk4, &acts)).collect();
    println!("one pair, direct RK4 x{}, 1 thread: {:>12.0} steps/s (median of {REPEATS})", rk4.substeps, median(rates));

    for b in [1024, 4096] {
        let rates: Vec<f64> = (0..REPEATS).map(|_| batched(b, 2, 100)).collect();
        println!(
            "batch of {b} pair tasks, {} threads: {:>12.0} system-steps/s (median of {REPEATS})",
            rayon::current_num_threads(),
            median(rates)
        );
    }
    // Chains of three and four: no table, every step integrated (collocation by default).
    for n in [3, 4] {
        let rk4 = SwimmerParams { integrator: Integrator::Rk4, ..direct };
        let mut chain = Chain::new(rk4, &vec![12.0; n - 1], &vec![[true, true]; n]).unwrap();
        let acts = actions(200 * n, 5);
        let mut d = vec![0.0; n];
        let t0 = Instant::now();
        let mut done = 0;
        for a in acts.chunks(n) {
            if chain.step(a, &mut d).is_err() || (0..n - 1).any(|k| !(6.0..60.0).contains(&chain.gap(k))) {
                chain.set_state(&vec![12.0; n - 1], &vec![[true, true]; n]).unwrap();
            }
            done += 1;
        }
        println!("one chain of {n}, RK4 x{}, 1 thread: {:>12.0} steps/s", rk4.substeps, done as f64 / t0.elapsed().as_secs_f64());
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let rates: Vec<f64> = (0..REPEATS).map(|_| pool.install(|| batched(256, n, 200))).collect();
        println!("batch of 256 tasks of {n} swimmers, 1 thread: {:>12.0} system-steps/s (median of {REPEATS})", median(rates));
        let rates: Vec<f64> = (0..REPEATS).map(|_| batched(256, n, 200)).collect();
        println!(
            "batch of 256 tasks of {n} swimmers, {} threads: {:>12.0} system-steps/s (median of {REPEATS})",
            rayon::current_num_threads(),
            median(rates)
        );
    }
}
