//! The general 3-D mobility over arbitrary sphere positions, with glam.
//!
//! This is the reference the fast colinear path of [`crate::Chain`] is checked against: it
//! knows nothing of the common axis. It allocates and is not meant for the step loop.

use glam::{DMat3, DVec3};

use crate::error::SwimmerError;
use crate::linalg::{solve_arm_tensions, sphere_of_arm};
use crate::params::{Mobility, SwimmerParams};

/// The 3 x 3 mobility block coupling two spheres at separation `r` (`r = 0` gives the self
/// block `I / (6 pi mu R)`).
pub fn pair_tensor(p: &SwimmerParams, r: DVec3) -> DMat3 {
    let d = r.length();
    if d == 0.0 {
        return DMat3::from_diagonal(DVec3::splat(p.self_mobility()));
    }
    let rr = DMat3::from_cols(r * r.x, r * r.y, r * r.z) / (d * d);
    let c = 1.0 / (8.0 * std::f64::consts::PI * p.viscosity * d);
    match p.mobility {
        Mobility::Oseen => (DMat3::IDENTITY + rr) * c,
        Mobility::RotnePragerYamakawa => {
            let q = p.radius * p.radius / (d * d);
            (DMat3::IDENTITY * (1.0 + 2.0 * q / 3.0) + rr * (1.0 - 2.0 * q)) * c
        }
    }
}

/// The full mobility over `positions`: block `(i, j)` at index `i * n + j` maps the force on
/// sphere `j` to the velocity of sphere `i`.
pub fn assemble(p: &SwimmerParams, positions: &[DVec3]) -> Vec<DMat3> {
    let n = positions.len();
    let mut blocks = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            blocks.push(pair_tensor(p, positions[i] - positions[j]));
        }
    }
    blocks
}

/// Sphere velocities and arm tensions of force-free three-sphere swimmers anywhere in space.
///
/// `positions` holds 3 spheres per swimmer (rear, middle, front); arm `2k + j` joins spheres
/// `3k + j` and `3k + j + 1` and changes length at `rates[2k + j]`. Each arm carries a tension
/// along its own direction, so each swimmer is force-free by construction.
pub fn solve_swimmers(p: &SwimmerParams, positions: &[DVec3], rates: &[f64]) -> Result<(Vec<DVec3>, Vec<f64>), SwimmerError> {
    let na = rates.len();
    if positions.len() * 2 != na * 3 {
        return Err(SwimmerError::Length { what: "rates", got: na, expected: positions.len() * 2 / 3 });
    }
    let ns = positions.len();
    let h = assemble(p, positions);
    let dir: Vec<DVec3> = (0..na)
        .map(|a| {
            let s = sphere_of_arm(a);
            (positions[s + 1] - positions[s]).normalize()
        })
        .collect();
    // Arm a's tension acts along its own direction: project the sphere-pair mobilities on the
    // arms' directions, then the system is the colinear one's.
    let coupling = |a: usize, b: usize| {
        let (sa, sb) = (sphere_of_arm(a), sphere_of_arm(b));
        let block = h[sa * ns + sb] - h[sa * ns + sb + 1] - h[(sa + 1) * ns + sb] + h[(sa + 1) * ns + sb + 1];
        dir[a].dot(block * dir[b])
    };
    let mut m = vec![0.0; na * na];
    let mut tension: Vec<f64> = rates.iter().map(|r| -r).collect();
    solve_arm_tensions(na, coupling, &mut m, &mut tension)?;
    let mut force = vec![DVec3::ZERO; ns];
    for a in 0..na {
        let s = sphere_of_arm(a);
        force[s] += dir[a] * tension[a];
        force[s + 1] -= dir[a] * tension[a];
    }
    let velocity = (0..ns).map(|i| (0..ns).map(|j| h[i * ns + j] * force[j]).sum()).collect();
    Ok((velocity, tension))
}
