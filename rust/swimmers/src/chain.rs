//! A chain of colinear three-sphere swimmers and its step map.
//!
//! All spheres lie on the x axis, so the pair mobility reduces to its axial entry and the
//! force-free problem to a symmetric `2N x 2N` system for the arm tensions. A pair steps
//! through its tabulated step map ([`StepTable`]); everything else, and a pair outside the
//! table, through the integrators of `integrate`.

use crate::error::SwimmerError;
use crate::integrate::{self, rear_velocity, Refusal, Workspace};
use crate::joint::{self, check_action, IDLE};
use crate::linalg::{sphere_of_arm, try_vec};
use crate::params::{SwimmerParams, MAX_SWIMMERS};
use crate::table::{Lookup, StepTable};
use std::sync::Arc;

/// The state of every sphere and arm of a chain, plus the buffers its step map reuses.
///
/// Swimmer `k` owns spheres `3k, 3k+1, 3k+2` (rear to front) and arms `2k` (arm 1, rear)
/// and `2k+1` (arm 2, front). Gap `k` is the centre distance between the front sphere of
/// swimmer `k` and the rear sphere of swimmer `k+1`.
///
/// Positions are kept in the user's units; every step is computed in units of the radius
/// (`SwimmerParams::in_radius_units`) from the positions relative to swimmer 0, so the
/// viscosity and the length scale change neither the cost nor the motion (scaled).
#[derive(Clone, Debug)]
pub struct Chain {
    params: SwimmerParams,
    /// The same physics in radius units: what the integrators and the step table see.
    unit: SwimmerParams,
    /// x of the rear sphere of each swimmer.
    rear: Vec<f64>,
    /// Rear positions relative to swimmer 0 in radius units, the integrators' input (N).
    scaled: Vec<f64>,
    /// Centroid displacements of the step being taken (N): copied out only if it succeeds.
    moved: Vec<f64>,
    /// Arm states, `true` = extended, two per swimmer.
    extended: Vec<bool>,
    ws: Workspace,
    /// The pair's step map, when `params.tabulate` and N = 2.
    table: Option<Arc<StepTable>>,
}

/// Bytes one chain of `n` swimmers holds (positions and the buffers its steps reuse).
pub fn chain_bytes(n: usize) -> u128 {
    Workspace::bytes(n) + 32 * n as u128 + 256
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
    pub fn new(params: SwimmerParams, gaps: &[f64], extended: &[[bool; 2]]) -> Result<Self, SwimmerError> {
        params.validate()?;
        let n = extended.len();
        check_swimmer_count(n)?;
        let unit = params.in_radius_units();
        let mut chain = Self {
            params,
            unit,
            rear: try_vec(n, 0.0, "a chain's positions")?,
            scaled: try_vec(n, 0.0, "a chain's positions")?,
            moved: try_vec(n, 0.0, "a chain's positions")?,
            extended: try_vec(2 * n, true, "a chain's arms")?,
            ws: Workspace::new(n)?,
            table: None,
        };
        chain.set_state(gaps, extended)?;
        // Only a valid chain pays for the table (built once per process and geometry).
        chain.table = if params.tabulate && n == 2 { Some(StepTable::shared(&unit)?) } else { None };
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
        if extended.len() != n {
            return Err(SwimmerError::Length { what: "extended", got: extended.len(), expected: n });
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
    /// changes, `displacement` included.
    pub fn step(&mut self, actions: &[i64], displacement: &mut [f64]) -> Result<(), SwimmerError> {
        let n = self.n_swimmers();
        if actions.len() != n {
            return Err(SwimmerError::Length { what: "actions", got: actions.len(), expected: n });
        }
        if displacement.len() != n {
            return Err(SwimmerError::Length { what: "displacement", got: displacement.len(), expected: n });
        }
        for (k, &a) in actions.iter().enumerate() {
            check_action(k, a)?;
        }
        for k in 0..n {
            self.moved[k] = -self.centroid(k);
        }
        if self.ws.set_stroke(&self.unit, &self.extended, actions) {
            let r = self.params.radius;
            let tabulated = self.table.as_ref().map_or(Lookup::Outside, |t| {
                let config = (0..4).map(|i| (self.extended[i] as usize) << i).sum();
                t.lookup(config, joint::code(actions) as usize, self.gap(0) / r)
            });
            match tabulated {
                Lookup::Step([d0, d1]) => {
                    self.rear[0] += r * d0;
                    self.rear[1] += r * d1;
                }
                Lookup::Contact => return Err(self.contact(0)),
                Lookup::Outside => {
                    let origin = self.rear[0];
                    for k in 0..n {
                        self.scaled[k] = (self.rear[k] - origin) / r;
                    }
                    if let Err(e) = integrate::step(&self.unit, &mut self.ws, &mut self.scaled) {
                        return Err(self.refused(e));
                    }
                    for k in 0..n {
                        let before = (self.rear[k] - origin) / r;
                        self.rear[k] += r * (self.scaled[k] - before);
                    }
                }
            }
            for k in 0..n {
                if actions[k] != IDLE {
                    let arm = 2 * k + actions[k] as usize - 1;
                    self.extended[arm] = !self.extended[arm];
                }
            }
        }
        for k in 0..n {
            displacement[k] = self.moved[k] + self.centroid(k);
        }
        Ok(())
    }

    /// The error of a refused step, with the state it refers to.
    fn refused(&self, refusal: Refusal) -> SwimmerError {
        match refusal {
            Refusal::Contact(gap) => self.contact(gap),
            Refusal::Singular(e) => e,
        }
    }

    fn contact(&self, gap: usize) -> SwimmerError {
        SwimmerError::Contact { gap, start: self.gap(gap), min: 2.0 * self.params.radius }
    }

    /// Solves the force-free problem at the current positions for arm rates `rates` (2N,
    /// length per unit time) and returns positions, velocities, forces and tensions.
    pub fn evaluate(&mut self, rates: &[f64]) -> Result<Evaluation, SwimmerError> {
        let n = self.n_swimmers();
        if rates.len() != 2 * n {
            return Err(SwimmerError::Length { what: "rates", got: rates.len(), expected: 2 * n });
        }
        // In radius units (lengths / R, rates / R per unit time), then back: positions and
        // velocities scale with R, forces and tensions with mu R^2.
        let (r, mu) = (self.params.radius, self.params.viscosity);
        for arm in 0..2 * n {
            self.ws.eval.len0[arm] = self.unit.arm_length(self.extended[arm]);
            self.ws.eval.rate[arm] = rates[arm] / r;
        }
        let origin = self.rear[0];
        for k in 0..n {
            self.scaled[k] = (self.rear[k] - origin) / r;
        }
        let mut rear_v = vec![0.0; n];
        rear_velocity(&self.unit, &mut self.ws.eval, &self.scaled, 0.0, &mut rear_v).map_err(|e| self.refused(e))?;
        let e = &self.ws.eval;
        let mut forces = vec![0.0; 3 * n];
        for arm in 0..2 * n {
            let s = sphere_of_arm(arm);
            forces[s] += e.tension[arm];
            forces[s + 1] -= e.tension[arm];
        }
        let velocities = (0..3 * n).map(|i| r * (0..3 * n).map(|j| e.h[i * 3 * n + j] * forces[j]).sum::<f64>()).collect();
        let force_unit = mu * r * r;
        Ok(Evaluation {
            positions: e.x.iter().map(|&x| origin + r * x).collect(),
            velocities,
            forces: forces.iter().map(|f| force_unit * f).collect(),
            tensions: e.tension.iter().map(|t| force_unit * t).collect(),
        })
    }
}

/// Refuses chain lengths outside `1..=MAX_SWIMMERS`.
pub(crate) fn check_swimmer_count(n: usize) -> Result<(), SwimmerError> {
    if (1..=MAX_SWIMMERS).contains(&n) {
        return Ok(());
    }
    Err(SwimmerError::CountOutOfRange {
        name: "n_swimmers",
        value: n as u64,
        low: 1,
        high: MAX_SWIMMERS as u64,
        hint: " (a step near contact costs O(N^3): about a second at 64)",
    })
}
