//! A chain of colinear three-sphere swimmers and its step map.
//!
//! All spheres lie on the x axis, so the pair mobility reduces to its axial entry and the
//! force-free problem to a symmetric `2N x 2N` system for the arm tensions. The rear-sphere
//! positions are integrated over a learning step with classical RK4; the arm lengths are
//! prescribed (linear in time for a toggled arm), so they are not integrated.

use crate::collocation::{self, CollocationStep};
use crate::error::SwimmerError;
use crate::params::{Integrator, SwimmerParams};
use crate::table::{Lookup, StepTable};
use std::sync::Arc;

/// Action code: keep both arms as they are.
pub const IDLE: i64 = 0;
/// Action code: toggle arm 1 (the rear arm, spheres 1-2).
pub const TOGGLE_ARM_1: i64 = 1;
/// Action code: toggle arm 2 (the front arm, spheres 2-3).
pub const TOGGLE_ARM_2: i64 = 2;

/// Checks one swimmer's action code.
#[inline]
pub fn check_action(swimmer: usize, value: i64) -> Result<(), SwimmerError> {
    if (IDLE..=TOGGLE_ARM_2).contains(&value) {
        Ok(())
    } else {
        Err(SwimmerError::UnknownAction { swimmer, value })
    }
}

/// The state of every sphere and arm of a chain, plus the buffers its step map reuses.
///
/// Swimmer `k` owns spheres `3k, 3k+1, 3k+2` (rear to front) and arms `2k` (arm 1, rear)
/// and `2k+1` (arm 2, front). Gap `k` is the centre distance between the front sphere of
/// swimmer `k` and the rear sphere of swimmer `k+1`.
#[derive(Clone, Debug)]
pub struct Chain {
    params: SwimmerParams,
    /// x of the rear sphere of each swimmer.
    rear: Vec<f64>,
    /// Arm states, `true` = extended, two per swimmer.
    extended: Vec<bool>,
    eval: EvalBuffers,
    rk: RkBuffers,
    /// The pair's step map, when `params.tabulate` and N = 2.
    table: Option<Arc<StepTable>>,
}

/// Buffers of one velocity evaluation, sized once per chain.
#[derive(Clone, Debug)]
struct EvalBuffers {
    /// Sphere positions, 3N.
    x: Vec<f64>,
    /// Axial mobility matrix, 3N x 3N, row-major.
    h: Vec<f64>,
    /// Tension system matrix and then its Cholesky factor, 2N x 2N, row-major.
    m: Vec<f64>,
    /// Arm lengths at the start of the step, 2N.
    len0: Vec<f64>,
    /// Arm rates over the step, 2N.
    rate: Vec<f64>,
    /// Arm tensions, 2N.
    tension: Vec<f64>,
}

impl EvalBuffers {
    fn new(n: usize) -> Self {
        Self {
            x: vec![0.0; 3 * n],
            h: vec![0.0; 9 * n * n],
            m: vec![0.0; 4 * n * n],
            len0: vec![0.0; 2 * n],
            rate: vec![0.0; 2 * n],
            tension: vec![0.0; 2 * n],
        }
    }
}

/// Buffers of the RK4 integrator: stage slopes (4 x N), trial and running state (N each).
#[derive(Clone, Debug)]
struct RkBuffers {
    k: Vec<f64>,
    trial: Vec<f64>,
    state: Vec<f64>,
}

impl RkBuffers {
    fn new(n: usize) -> Self {
        Self { k: vec![0.0; 4 * n], trial: vec![0.0; n], state: vec![0.0; n] }
    }
}

/// Everything one velocity evaluation gives, for diagnostics and tests.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    /// Sphere positions, 3N.
    pub positions: Vec<f64>,
    /// Sphere velocities, 3N.
    pub velocities: Vec<f64>,
    /// Forces the fluid must balance on each sphere (the arm tensions' action), 3N.
    pub forces: Vec<f64>,
    /// Arm tensions, 2N (positive pulls the two spheres of an arm together).
    pub tensions: Vec<f64>,
}

impl Chain {
    /// A chain of `extended.len()` swimmers with the given gaps; swimmer 0's rear sphere at x = 0.
    ///
    /// `gaps` has `N - 1` entries and `extended` one `[arm 1, arm 2]` pair per swimmer.
    pub fn new(
        params: SwimmerParams,
        gaps: &[f64],
        extended: &[[bool; 2]],
    ) -> Result<Self, SwimmerError> {
        params.validate()?;
        let n = extended.len();
        if n == 0 {
            return Err(SwimmerError::NoSwimmers(0));
        }
        let mut chain = Self {
            params,
            rear: vec![0.0; n],
            extended: vec![true; 2 * n],
            eval: EvalBuffers::new(n),
            rk: RkBuffers::new(n),
            table: (params.tabulate && n == 2).then(|| StepTable::shared(&params)),
        };
        chain.set_state(gaps, extended)?;
        Ok(chain)
    }

    /// Places the swimmers anew (swimmer 0's rear sphere at x = 0) without allocating.
    pub fn set_state(&mut self, gaps: &[f64], extended: &[[bool; 2]]) -> Result<(), SwimmerError> {
        let n = self.n_swimmers();
        if extended.len() != n {
            return Err(SwimmerError::Length { what: "extended", got: extended.len(), expected: n });
        }
        if gaps.len() != n - 1 {
            return Err(SwimmerError::Length { what: "gaps", got: gaps.len(), expected: n - 1 });
        }
        let min = 2.0 * self.params.radius;
        for (index, &value) in gaps.iter().enumerate() {
            if !value.is_finite() {
                return Err(SwimmerError::NonFiniteGap { index, value });
            }
            if value < min {
                return Err(SwimmerError::Overlap { what: "gap", distance: value, min });
            }
        }
        let mut x = 0.0;
        for k in 0..n {
            if k > 0 {
                x += gaps[k - 1];
            }
            self.rear[k] = x;
            self.extended[2 * k] = extended[k][0];
            self.extended[2 * k + 1] = extended[k][1];
            x += self.params.arm_length(extended[k][0]) + self.params.arm_length(extended[k][1]);
        }
        Ok(())
    }

    /// x of the rear sphere of each swimmer (the chain's configuration with the arm states).
    pub fn rear_positions(&self) -> &[f64] {
        &self.rear
    }

    /// Restores a configuration saved with [`Chain::rear_positions`] and [`Chain::arms`].
    pub fn set_positions(&mut self, rear: &[f64], extended: &[[bool; 2]]) -> Result<(), SwimmerError> {
        let n = self.n_swimmers();
        if rear.len() != n {
            return Err(SwimmerError::Length { what: "rear positions", got: rear.len(), expected: n });
        }
        let mut gaps = vec![0.0; n - 1];
        for k in 0..n - 1 {
            let [l1, l2] = extended[k];
            gaps[k] = rear[k + 1] - rear[k] - self.params.arm_length(l1) - self.params.arm_length(l2);
        }
        self.set_state(&gaps, extended)?;
        self.rear.copy_from_slice(rear);
        Ok(())
    }

    /// The parameters this chain was built with.
    pub fn params(&self) -> &SwimmerParams {
        &self.params
    }

    /// Whether steps go through the pair's step table (`params.tabulate` and N = 2).
    pub fn is_tabulated(&self) -> bool {
        self.table.is_some()
    }

    /// Number of swimmers N.
    pub fn n_swimmers(&self) -> usize {
        self.rear.len()
    }

    /// Arm states, `[arm 1, arm 2]` of swimmer `k`, `true` = extended.
    pub fn arms(&self, k: usize) -> [bool; 2] {
        [self.extended[2 * k], self.extended[2 * k + 1]]
    }

    /// Arm lengths `[L1, L2]` of swimmer `k`.
    pub fn arm_lengths(&self, k: usize) -> [f64; 2] {
        let [a, b] = self.arms(k);
        [self.params.arm_length(a), self.params.arm_length(b)]
    }

    /// x of the three spheres of swimmer `k`, rear to front.
    pub fn sphere_x(&self, k: usize) -> [f64; 3] {
        let [l1, l2] = self.arm_lengths(k);
        let x = self.rear[k];
        [x, x + l1, x + l1 + l2]
    }

    /// Centroid (mean of the three sphere centres) of swimmer `k`.
    pub fn centroid(&self, k: usize) -> f64 {
        let [a, b, c] = self.sphere_x(k);
        (a + b + c) / 3.0
    }

    /// Gap `k`: front sphere of swimmer `k` to rear sphere of swimmer `k + 1`.
    pub fn gap(&self, k: usize) -> f64 {
        self.rear[k + 1] - self.sphere_x(k)[2]
    }

    /// Advances one learning step. `actions[k]` is swimmer `k`'s code (0 idle, 1 toggle arm 1,
    /// 2 toggle arm 2); every toggled arm moves at constant rate over the unit step. Writes the
    /// centroid displacement of each swimmer into `displacement` (length N). On error nothing
    /// changes.
    pub fn step(&mut self, actions: &[i64], displacement: &mut [f64]) -> Result<(), SwimmerError> {
        let n = self.n_swimmers();
        if actions.len() != n {
            return Err(SwimmerError::Length { what: "actions", got: actions.len(), expected: n });
        }
        if displacement.len() != n {
            return Err(SwimmerError::Length {
                what: "displacement",
                got: displacement.len(),
                expected: n,
            });
        }
        for (k, &a) in actions.iter().enumerate() {
            check_action(k, a)?;
        }
        for k in 0..n {
            displacement[k] = -self.centroid(k);
        }
        let stroke = self.params.arm_extended - self.params.arm_contracted;
        let mut moving = false;
        for k in 0..n {
            for j in 0..2 {
                let arm = 2 * k + j;
                let ext = self.extended[arm];
                self.eval.len0[arm] = self.params.arm_length(ext);
                let toggled = actions[k] == j as i64 + 1;
                moving |= toggled;
                self.eval.rate[arm] = if !toggled {
                    0.0
                } else if ext {
                    -stroke
                } else {
                    stroke
                };
            }
        }
        if moving {
            let tabulated = self.table.as_ref().map_or(Lookup::Outside, |t| {
                let config = (0..4).map(|i| (self.extended[i] as usize) << i).sum();
                t.lookup(config, (actions[0] + 3 * actions[1]) as usize, self.gap(0))
            });
            let min = 2.0 * self.params.radius;
            match tabulated {
                Lookup::Step([d0, d1]) => {
                    self.rear[0] += d0;
                    self.rear[1] += d1;
                }
                Lookup::Contact => return Err(SwimmerError::Contact { gap: 0, start: self.gap(0), min }),
                Lookup::Outside => self.integrate().map_err(|e| match e {
                    SwimmerError::Contact { gap, min, .. } => {
                        SwimmerError::Contact { gap, start: self.gap(gap), min }
                    }
                    other => other,
                })?,
            }
            for k in 0..n {
                if actions[k] != IDLE {
                    let arm = 2 * k + actions[k] as usize - 1;
                    self.extended[arm] = !self.extended[arm];
                }
            }
        }
        for k in 0..n {
            displacement[k] += self.centroid(k);
        }
        Ok(())
    }

    /// Integrates the unit step with the chain's integrator, the arm lengths and rates set in
    /// the evaluation buffers. Commits the result only if it succeeded.
    fn integrate(&mut self) -> Result<(), SwimmerError> {
        if self.params.integrator == Integrator::Collocation {
            let e = &self.eval;
            if collocation::step(&self.params, &mut self.rear, &e.len0, &e.rate) == CollocationStep::Done {
                return Ok(());
            }
        }
        self.integrate_rk4()
    }

    /// RK4 over the unit step on the rear-sphere positions. Contact is checked at every stage
    /// point and at the end of the step.
    fn integrate_rk4(&mut self) -> Result<(), SwimmerError> {
        let n = self.n_swimmers();
        let steps = self.params.substeps;
        let h = 1.0 / steps as f64;
        let RkBuffers { k, trial, state } = &mut self.rk;
        let (k1, rest) = k.split_at_mut(n);
        let (k2, rest) = rest.split_at_mut(n);
        let (k3, k4) = rest.split_at_mut(n);
        state.copy_from_slice(&self.rear);
        let p = &self.params;
        let e = &mut self.eval;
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
                return Err(SwimmerError::Contact { gap: k - 1, start: f64::NAN, min });
            }
        }
        self.rear.copy_from_slice(state);
        Ok(())
    }

    /// Solves the force-free problem at the current positions for arm rates `rates` (2N,
    /// length per unit time) and returns positions, velocities, forces and tensions.
    pub fn evaluate(&mut self, rates: &[f64]) -> Result<Evaluation, SwimmerError> {
        let n = self.n_swimmers();
        if rates.len() != 2 * n {
            return Err(SwimmerError::Length { what: "rates", got: rates.len(), expected: 2 * n });
        }
        for arm in 0..2 * n {
            self.eval.len0[arm] = self.params.arm_length(self.extended[arm]);
        }
        self.eval.rate.copy_from_slice(rates);
        let mut rear_v = vec![0.0; n];
        rear_velocity(&self.params, &mut self.eval, &self.rear, 0.0, &mut rear_v)?;
        let e = &self.eval;
        let mut forces = vec![0.0; 3 * n];
        for arm in 0..2 * n {
            let s = sphere_of_arm(arm);
            forces[s] += e.tension[arm];
            forces[s + 1] -= e.tension[arm];
        }
        let velocities = (0..3 * n)
            .map(|i| (0..3 * n).map(|j| e.h[i * 3 * n + j] * forces[j]).sum())
            .collect();
        Ok(Evaluation {
            positions: e.x.clone(),
            velocities,
            forces,
            tensions: e.tension.clone(),
        })
    }
}

/// The rear sphere of an arm: arm `2k + j` joins spheres `3k + j` and `3k + j + 1`.
#[inline]
pub(crate) fn sphere_of_arm(arm: usize) -> usize {
    3 * (arm / 2) + arm % 2
}

/// Velocity of every swimmer's rear sphere at time `t` of the step, for rear-sphere
/// positions `rear` and the arm lengths `len0 + t * rate` of the buffers. Leaves the sphere
/// positions, mobility matrix and tensions of this evaluation in the buffers.
fn rear_velocity(
    p: &SwimmerParams,
    e: &mut EvalBuffers,
    rear: &[f64],
    t: f64,
    out: &mut [f64],
) -> Result<(), SwimmerError> {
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
            return Err(SwimmerError::Contact { gap: k - 1, start: f64::NAN, min });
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
    // M = B^T H B with B the tension-to-force map: arm a pushes +T on its rear sphere and
    // -T on its front sphere. The arm rate is -(B^T V)_a, so M T = -rate.
    for a in 0..na {
        let sa = sphere_of_arm(a);
        for b in 0..=a {
            let sb = sphere_of_arm(b);
            let v = e.h[sa * ns + sb] - e.h[sa * ns + sb + 1] - e.h[(sa + 1) * ns + sb]
                + e.h[(sa + 1) * ns + sb + 1];
            e.m[a * na + b] = v;
        }
        e.tension[a] = -e.rate[a];
    }
    cholesky_solve(&mut e.m, &mut e.tension, na)?;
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
