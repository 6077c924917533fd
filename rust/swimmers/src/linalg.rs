//! Small dense helpers shared by the colinear step map and the 3-D reference mobility.

use crate::error::SwimmerError;

/// The rear sphere of an arm: arm `2k + j` joins spheres `3k + j` and `3k + j + 1`.
#[inline]
pub(crate) fn sphere_of_arm(arm: usize) -> usize {
    3 * (arm / 2) + arm % 2
}

/// Solves `M x = b` in place for a symmetric positive definite `M` of which only the lower
/// triangle (row-major, `n x n`) is read; `b` becomes `x`.
pub(crate) fn cholesky_solve(m: &mut [f64], b: &mut [f64], n: usize) -> Result<(), SwimmerError> {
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
