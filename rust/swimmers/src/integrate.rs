//! The untabulated step map of a chain: the rear-sphere positions integrated over one learning
//! step, the arm lengths prescribed (linear in time for a toggled arm, so not integrated).
//!
//! Everything here is in units of the sphere radius and viscosity
//! ([`SwimmerParams::in_radius_units`]): radius 1, viscosity 1, positions measured from the
//! chain's rear sphere. [`crate::Chain`] converts to and from the user's units.
//!
//! Two integrators: 6-point Gauss-Legendre collocation (`collocation`, the default) and
//! classical RK4 with `substeps` substeps, which is also the collocation's fallback near
//! contact. Both [`crate::Chain`] and the pair's [`crate::StepTable`] (which tabulates this
//! map) step through here.

use crate::collocation::{self, CollocationStep};
use crate::error::SwimmerError;
use crate::linalg::{solve_arm_tensions, sphere_of_arm, try_vec};
use crate::params::{Integrator, SwimmerParams};

/// Why an integrated step was refused; the chain turns it into a [`SwimmerError`] with the
/// state it refers to.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Refusal {
    /// Gap `0` fell below two radii at a stage point or at the end of the step.
    Contact(usize),
    /// The tension system lost positive definiteness.
    Singular(SwimmerError),
}

/// Everything a step of N swimmers reuses: the evaluation buffers (which also carry the arm
/// lengths and rates of the step) and RK4's stage buffers (collocation's live on the stack).
/// Allocated once per chain: a step allocates nothing.
#[derive(Clone, Debug)]
pub(crate) struct Workspace {
    pub(crate) eval: EvalBuffers,
    rk: RkBuffers,
}

impl Workspace {
    pub(crate) fn new(n: usize) -> Result<Self, SwimmerError> {
        Ok(Self { eval: EvalBuffers::new(n)?, rk: RkBuffers::new(n)? })
    }

    /// Bytes a workspace of `n` swimmers holds (what a batch of chains will ask for).
    pub(crate) fn bytes(n: usize) -> u128 {
        let n = n as u128;
        8 * (EvalBuffers::floats(n) + RkBuffers::floats(n))
    }

    /// Sets the arm lengths and rates of a step: swimmer `k`'s arms `extended[2k]`,
    /// `extended[2k + 1]`; `actions[k]` 0 idle, 1 / 2 toggle arm 1 / 2 at constant rate over
    /// the unit step. Returns whether any arm moves.
    pub(crate) fn set_stroke(&mut self, p: &SwimmerParams, extended: &[bool], actions: &[i64]) -> bool {
        let stroke = p.arm_extended - p.arm_contracted;
        let mut moving = false;
        for (arm, &ext) in extended.iter().enumerate() {
            self.eval.len0[arm] = p.arm_length(ext);
            let toggled = actions[arm / 2] == (arm % 2) as i64 + 1;
            moving |= toggled;
            self.eval.rate[arm] = if !toggled {
                0.0
            } else if ext {
                -stroke
            } else {
                stroke
            };
        }
        moving
    }
}

/// Integrates the unit step of rear-sphere positions `rear` with `p`'s integrator (`p` in
/// radius units), the arm lengths and rates set in `ws` ([`Workspace::set_stroke`]). Writes
/// `rear` only if it succeeded; contact (a gap below 2 at a stage point or at the end) is
/// refused.
pub(crate) fn step(p: &SwimmerParams, ws: &mut Workspace, rear: &mut [f64]) -> Result<(), Refusal> {
    if p.integrator == Integrator::Collocation && collocation::step(p, rear, &ws.eval.len0, &ws.eval.rate) == CollocationStep::Done {
        return Ok(());
    }
    rk4(p, ws, rear)
}

/// RK4 over the unit step on the rear-sphere positions. Contact is checked at every stage
/// point and at the end of the step.
fn rk4(p: &SwimmerParams, ws: &mut Workspace, rear: &mut [f64]) -> Result<(), Refusal> {
    let n = rear.len();
    let steps = p.substeps;
    let h = 1.0 / steps as f64;
    let RkBuffers { k, trial, state } = &mut ws.rk;
    let (k1, rest) = k.split_at_mut(n);
    let (k2, rest) = rest.split_at_mut(n);
    let (k3, k4) = rest.split_at_mut(n);
    state.copy_from_slice(rear);
    let e = &mut ws.eval;
    for s in 0..steps {
        let t = s as f64 * h;
        rear_velocity(p, e, state, t, k1)?;
        for i in 0..n {
            trial[i] = state[i] + 0.5 * h * k1[i];
        }
        rear_velocity(p, e, trial, t + 0.5 * h, k2)?;
        for i in 0..n {
            trial[i] = state[i] + 0.5 * h * k2[i];
        }
        rear_velocity(p, e, trial, t + 0.5 * h, k3)?;
        for i in 0..n {
            trial[i] = state[i] + h * k3[i];
        }
        rear_velocity(p, e, trial, t + h, k4)?;
        for i in 0..n {
            state[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
    }
    // The last stage point is the end of the step only up to the RK4 error: check the
    // end state itself, so that an accepted step never ends with spheres overlapping.
    let min = 2.0 * p.radius;
    for k in 1..n {
        let arm = |a: usize| e.len0[a] + e.rate[a];
        if !(state[k] - state[k - 1] - arm(2 * k - 2) - arm(2 * k - 1) >= min) {
            return Err(Refusal::Contact(k - 1));
        }
    }
    rear.copy_from_slice(state);
    Ok(())
}

/// Velocity of every swimmer's rear sphere at time `t` of the step, for rear-sphere
/// positions `rear` and the arm lengths `len0 + t * rate` of the buffers. Leaves the sphere
/// positions, mobility matrix and tensions of this evaluation in the buffers.
pub(crate) fn rear_velocity(p: &SwimmerParams, e: &mut EvalBuffers, rear: &[f64], t: f64, out: &mut [f64]) -> Result<(), Refusal> {
    let n = rear.len();
    let ns = 3 * n;
    let na = 2 * n;
    for k in 0..n {
        let l1 = e.len0[2 * k] + t * e.rate[2 * k];
        let l2 = e.len0[2 * k + 1] + t * e.rate[2 * k + 1];
        e.x[3 * k] = rear[k];
        e.x[3 * k + 1] = rear[k] + l1;
        e.x[3 * k + 2] = rear[k] + l1 + l2;
    }
    let min = 2.0 * p.radius;
    for k in 1..n {
        let gap = e.x[3 * k] - e.x[3 * k - 1];
        if !(gap >= min) {
            return Err(Refusal::Contact(k - 1));
        }
    }
    let self_mob = p.self_mobility();
    for i in 0..ns {
        e.h[i * ns + i] = self_mob;
        for j in i + 1..ns {
            let v = p.axial_mobility(e.x[j] - e.x[i]);
            e.h[i * ns + j] = v;
            e.h[j * ns + i] = v;
        }
    }
    for a in 0..na {
        e.tension[a] = -e.rate[a];
    }
    let h = &e.h;
    let coupling = |a: usize, b: usize| {
        let (sa, sb) = (sphere_of_arm(a), sphere_of_arm(b));
        h[sa * ns + sb] - h[sa * ns + sb + 1] - h[(sa + 1) * ns + sb] + h[(sa + 1) * ns + sb + 1]
    };
    solve_arm_tensions(na, coupling, &mut e.m, &mut e.tension).map_err(Refusal::Singular)?;
    for k in 0..n {
        let i = 3 * k;
        let mut v = 0.0;
        for a in 0..na {
            let sa = sphere_of_arm(a);
            v += (e.h[i * ns + sa] - e.h[i * ns + sa + 1]) * e.tension[a];
        }
        out[k] = v;
    }
    Ok(())
}

/// Buffers of one velocity evaluation, sized once per chain.
#[derive(Clone, Debug)]
pub(crate) struct EvalBuffers {
    /// Sphere positions, 3N.
    pub(crate) x: Vec<f64>,
    /// Axial mobility matrix, 3N x 3N, row-major.
    pub(crate) h: Vec<f64>,
    /// Tension system matrix and then its Cholesky factor, 2N x 2N, row-major.
    pub(crate) m: Vec<f64>,
    /// Arm lengths at the start of the step, 2N.
    pub(crate) len0: Vec<f64>,
    /// Arm rates over the step, 2N.
    pub(crate) rate: Vec<f64>,
    /// Arm tensions, 2N.
    pub(crate) tension: Vec<f64>,
}

impl EvalBuffers {
    fn new(n: usize) -> Result<Self, SwimmerError> {
        let what = "a chain's mobility matrix";
        Ok(Self {
            x: try_vec(3 * n, 0.0, what)?,
            h: try_vec(9 * n * n, 0.0, what)?,
            m: try_vec(4 * n * n, 0.0, what)?,
            len0: try_vec(2 * n, 0.0, what)?,
            rate: try_vec(2 * n, 0.0, what)?,
            tension: try_vec(2 * n, 0.0, what)?,
        })
    }

    fn floats(n: u128) -> u128 {
        13 * n * n + 9 * n
    }
}

/// Buffers of the RK4 integrator: stage slopes (4 x N), trial and running state (N each).
#[derive(Clone, Debug)]
pub(crate) struct RkBuffers {
    k: Vec<f64>,
    trial: Vec<f64>,
    state: Vec<f64>,
}

impl RkBuffers {
    fn new(n: usize) -> Result<Self, SwimmerError> {
        let what = "a chain's RK4 stages";
        Ok(Self { k: try_vec(4 * n, 0.0, what)?, trial: try_vec(n, 0.0, what)?, state: try_vec(n, 0.0, what)? })
    }

    fn floats(n: u128) -> u128 {
        6 * n
    }
}
