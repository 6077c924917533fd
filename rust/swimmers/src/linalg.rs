//! The force-free tension system of three-sphere swimmers, shared by the colinear RK4 step and
//! the 3-D reference mobility, and the fallible allocation of the buffers that hold it.

use crate::error::SwimmerError;

/// The rear sphere of an arm: arm `2k + j` joins spheres `3k + j` and `3k + j + 1`.
#[inline]
pub(crate) fn sphere_of_arm(arm: usize) -> usize {
    3 * (arm / 2) + arm % 2
}

/// Solves the arm-tension system of force-free swimmers, `M T = -rate`, in place.
///
/// Arm `a` pulls its two spheres together with tension `T_a` (force `+T` on its rear sphere,
/// `-T` on its front one), so every swimmer is force-free by construction; the arm rates fix
/// the tensions through `M = B^T H B`, the mobility between the arms' sphere pairs.
/// `coupling(a, b)` gives `M[a][b]` for `b <= a` (M is symmetric positive definite while no
/// spheres overlap); `m` is `na x na` scratch (row-major, its lower triangle is overwritten by
/// the Cholesky factor) and `tension` holds `-rate` on entry and `T` on return.
///
/// Collocation (`collocation.rs`) solves the same system iteratively, one block Gauss-Seidel
/// pass per evaluation, inside its fixed-point sweeps.
pub(crate) fn solve_arm_tensions(
    na: usize,
    coupling: impl Fn(usize, usize) -> f64,
    m: &mut [f64],
    tension: &mut [f64],
) -> Result<(), SwimmerError> {
    for a in 0..na {
        for b in 0..=a {
            m[a * na + b] = coupling(a, b);
        }
    }
    cholesky_solve(m, tension, na)
}

/// Solves `M x = b` in place for a symmetric positive definite `M` of which only the lower
/// triangle (row-major, `n x n`) is read; `b` becomes `x`.
fn cholesky_solve(m: &mut [f64], b: &mut [f64], n: usize) -> Result<(), SwimmerError> {
    for j in 0..n {
        let mut d = m[j * n + j];
        for k in 0..j {
            d -= m[j * n + k] * m[j * n + k];
        }
        if !(d > 0.0) {
            return Err(SwimmerError::Singular { arm: j, pivot: d });
        }
        let d = d.sqrt();
        m[j * n + j] = d;
        for i in j + 1..n {
            let mut s = m[i * n + j];
            for k in 0..j {
                s -= m[i * n + k] * m[j * n + k];
            }
            m[i * n + j] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= m[i * n + k] * b[k];
        }
        b[i] = s / m[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= m[k * n + i] * b[k];
        }
        b[i] = s / m[i * n + i];
    }
    Ok(())
}

/// A vector of `len` copies of `value`, or [`SwimmerError::OutOfMemory`] where the allocation
/// fails (a process under a memory limit gets an error, not an abort).
pub(crate) fn try_vec<T: Clone>(len: usize, value: T, what: &'static str) -> Result<Vec<T>, SwimmerError> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| SwimmerError::OutOfMemory { what, bytes: len as u128 * std::mem::size_of::<T>() as u128 })?;
    v.resize(len, value);
    Ok(v)
}
