//! Many independent systems stepped in one call, spread over rayon's pool.
//!
//! Handing a job to another thread costs some microseconds, and tens of them when the pool's
//! threads have gone to sleep between calls (as they do while Python works between two steps
//! of an environment). A batch is therefore cut into jobs of at least `grain` systems, and
//! run on the calling thread when it holds fewer than two jobs' worth.

use rayon::prelude::*;

/// Systems per job when a step costs about 0.1 us (a pair through its step table): 1024 of
/// them are ~0.1 ms of work, worth a hand-over.
pub const TABULATED_GRAIN: usize = 1024;

/// Systems per job when a step is integrated directly (~0.1 ms each).
pub const INTEGRATED_GRAIN: usize = 1;

/// The grain for systems stepped through the table (`tabulated`) or integrated.
pub fn grain(tabulated: bool) -> usize {
    if tabulated {
        TABULATED_GRAIN
    } else {
        INTEGRATED_GRAIN
    }
}

/// Calls `f(index, system, input chunk, output chunk)` for every system, in parallel jobs of
/// at least `grain >= 1` systems. `inputs` and `outputs` hold `in_stride >= 1` and
/// `out_stride >= 1` entries per system. Returns an error of a failed call if any failed.
pub fn for_each_system<S, I, O, E, F>(
    systems: &mut [S],
    inputs: &[I],
    in_stride: usize,
    outputs: &mut [O],
    out_stride: usize,
    grain: usize,
    f: F,
) -> Result<(), E>
where
    S: Send,
    I: Sync,
    O: Send,
    E: Send,
    F: Fn(usize, &mut S, &[I], &mut [O]) -> Result<(), E> + Sync,
{
    assert!(in_stride >= 1 && out_stride >= 1 && grain >= 1, "strides and grain must be >= 1");
    assert_eq!(inputs.len(), systems.len() * in_stride, "inputs do not match the batch");
    assert_eq!(outputs.len(), systems.len() * out_stride, "outputs do not match the batch");
    if systems.len() < 2 * grain || rayon::current_num_threads() < 2 {
        let work = systems.iter_mut().zip(inputs.chunks(in_stride));
        return work.zip(outputs.chunks_mut(out_stride)).enumerate().try_for_each(|(i, ((s, x), o))| f(i, s, x, o));
    }
    systems
        .par_iter_mut()
        .zip(inputs.par_chunks(in_stride))
        .zip(outputs.par_chunks_mut(out_stride))
        .enumerate()
        .with_min_len(grain)
        .try_for_each(|(i, ((s, x), o))| f(i, s, x, o))
}
