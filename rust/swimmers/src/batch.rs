//! Many independent systems stepped in one call, spread over rayon's pool.

use rayon::prelude::*;

/// Below this many systems a batch is stepped on the calling thread: handing work to the pool
/// costs more than it saves.
pub const SERIAL_BELOW: usize = 32;

/// Calls `f(index, system, input chunk, output chunk)` for every system, in parallel for
/// large batches. `inputs` and `outputs` hold `in_stride >= 1` and `out_stride >= 1` entries
/// per system. Returns an error of a failed call if any failed.
pub fn for_each_system<S, I, O, E, F>(
    systems: &mut [S],
    inputs: &[I],
    in_stride: usize,
    outputs: &mut [O],
    out_stride: usize,
    f: F,
) -> Result<(), E>
where
    S: Send,
    I: Sync,
    O: Send,
    E: Send,
    F: Fn(usize, &mut S, &[I], &mut [O]) -> Result<(), E> + Sync,
{
    assert!(in_stride >= 1 && out_stride >= 1, "strides must be >= 1");
    assert_eq!(inputs.len(), systems.len() * in_stride, "inputs do not match the batch");
    assert_eq!(outputs.len(), systems.len() * out_stride, "outputs do not match the batch");
    if systems.len() < SERIAL_BELOW {
        let work = systems.iter_mut().zip(inputs.chunks(in_stride));
        return work.zip(outputs.chunks_mut(out_stride)).enumerate().try_for_each(|(i, ((s, x), o))| f(i, s, x, o));
    }
    systems
        .par_iter_mut()
        .zip(inputs.par_chunks(in_stride))
        .zip(outputs.par_chunks_mut(out_stride))
        .enumerate()
        .with_min_len(SERIAL_BELOW / 2)
        .try_for_each(|(i, ((s, x), o))| f(i, s, x, o))
}
