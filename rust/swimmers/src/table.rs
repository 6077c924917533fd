//! The tabulated step map of a pair of swimmers.
//!
//! By translation invariance the step of two swimmers depends only on their four arm states,
//! their two actions and the gap `d` at the start of the step. For each of the 16 x 8 moving
//! combinations this module tabulates the rear-sphere displacements of both swimmers as
//! piecewise Chebyshev series in `u = 1 / d` on `[0, 1 / d_min]`, so every gap up to infinity
//! is covered. The node values come from the untabulated step map (`integrate`: the
//! parameters' integrator, collocation by default); the interpolation error is far below that
//! integration error (`tabulated_step_map_matches_fine_integration` in `tests/physics.rs`
//! compares the table with a finer direct integration). The table is built in radius units
//! ([`SwimmerParams::in_radius_units`]): geometries equal up to a length scale share it, and
//! its size does not depend on the scale.
//!
//! Each combination whose step can bring two spheres into contact also stores the contact
//! threshold of the start gap (found by bisection with the same integrator): below it the
//! step is a contact without any integration; within 1e-6 above it the chain integrates.

use std::sync::{Arc, Mutex, OnceLock};

use rayon::prelude::*;

use crate::error::SwimmerError;
use crate::integrate::{self, Workspace};
use crate::params::SwimmerParams;

/// Width of one Chebyshev piece in `u = 1 / d`.
const PIECE_WIDTH: f64 = 0.02;
/// Nodes (and coefficients) per piece.
const NODES: usize = 12;
/// Start gaps within this distance above a contact threshold are integrated directly: the
/// bisection that finds the threshold stops at 1e-9, well inside it.
const CONTACT_MARGIN: f64 = 1e-6;
/// Bisection steps for a contact threshold: 200 halvings reach the float spacing from any
/// bracket of finite width.
const BISECTION_MAX: usize = 200;
/// Smallest start gap considered at all (spheres touch at 2 R).
const MIN_GAP_RADII: f64 = 2.0;

/// One moving combination: Chebyshev coefficients of the two rear-sphere displacements.
#[derive(Debug)]
struct Series {
    /// Start gaps below this end in contact (`-inf` if none does).
    d_contact: f64,
    /// Smallest start gap served by the table.
    d_min: f64,
    /// Upper end in `u` of the last piece, `1 / d_min`; the others are `PIECE_WIDTH` wide.
    u_max: f64,
    /// `pieces x NODES x 2` coefficients.
    coef: Vec<[f64; 2]>,
}

/// What the table knows of one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Lookup {
    /// Rear-sphere displacements `[swimmer 0, swimmer 1]`.
    Step([f64; 2]),
    /// The step brings two spheres into contact.
    Contact,
    /// The start gap lies just above the contact threshold: integrate directly.
    Outside,
}

/// The step map of a pair for one set of physical parameters.
#[derive(Debug)]
pub struct StepTable {
    /// Indexed by `config * 8 + joint - 1`, see [`StepTable::index`].
    series: Vec<Series>,
}

impl StepTable {
    /// Index of a moving combination: `config = a1 + 2 b1 + 4 a2 + 8 b2` (bits of the arm
    /// states of swimmer 0 then 1), `joint = a_0 + 3 a_1` in `1..9`.
    #[inline]
    fn index(config: usize, joint: usize) -> usize {
        config * 8 + joint - 1
    }

    /// Builds the table for `params` in radius units (`radius = 1`); the work is spread over
    /// rayon's pool. A contact inside the tabulated range (which would mean the contact
    /// threshold search went wrong) is an error, not a table with a hole.
    pub fn build(params: &SwimmerParams) -> Result<Self, SwimmerError> {
        debug_assert_eq!(params.radius, 1.0, "the table is built in radius units");
        let series = (0..16 * 8).into_par_iter().map(|i| build_series(params, i / 8, i % 8 + 1)).collect::<Result<Vec<_>, _>>()?;
        Ok(Self { series })
    }

    /// The shared table for `params` (in radius units), built on first use and kept for the
    /// process.
    pub fn shared(params: &SwimmerParams) -> Result<Arc<StepTable>, SwimmerError> {
        type Cache = Mutex<Vec<(SwimmerParams, Arc<StepTable>)>>;
        static CACHE: OnceLock<Cache> = OnceLock::new();
        let cache = CACHE.get_or_init(|| Mutex::new(Vec::new()));
        let mut guard = cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, t)) = guard.iter().find(|(p, _)| p == params) {
            return Ok(t.clone());
        }
        let table = Arc::new(Self::build(params)?);
        guard.push((*params, table.clone()));
        Ok(table)
    }

    /// One step of combination (`config`, `joint`) from start gap `gap`.
    #[inline]
    pub fn lookup(&self, config: usize, joint: usize, gap: f64) -> Lookup {
        let s = &self.series[Self::index(config, joint)];
        if gap < s.d_contact {
            return Lookup::Contact;
        }
        if !(gap >= s.d_min) {
            return Lookup::Outside;
        }
        let u = 1.0 / gap;
        let last = s.coef.len() / NODES - 1;
        let piece = ((u / PIECE_WIDTH) as usize).min(last);
        let lo = piece as f64 * PIECE_WIDTH;
        let hi = if piece == last { s.u_max } else { lo + PIECE_WIDTH };
        let t = (2.0 * (u - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0);
        Lookup::Step(clenshaw(&s.coef[piece * NODES..(piece + 1) * NODES], t))
    }
}

/// Evaluates a Chebyshev series with two outputs at `t` in `[-1, 1]`.
#[inline]
fn clenshaw(c: &[[f64; 2]], t: f64) -> [f64; 2] {
    let mut b1 = [0.0; 2];
    let mut b2 = [0.0; 2];
    for cj in c[1..].iter().rev() {
        for o in 0..2 {
            let b = 2.0 * t * b1[o] - b2[o] + cj[o];
            b2[o] = b1[o];
            b1[o] = b;
        }
    }
    [c[0][0] + t * b1[0] - b2[0], c[0][1] + t * b1[1] - b2[1]]
}

/// Arm states of a pair from its configuration bits.
pub(crate) fn config_arms(config: usize) -> [[bool; 2]; 2] {
    [[config & 1 != 0, config & 2 != 0], [config & 4 != 0, config & 8 != 0]]
}

/// Direct rear-sphere displacements of one step from gap `gap`, `None` on contact.
fn direct(params: &SwimmerParams, config: usize, joint: usize, gap: f64) -> Option<[f64; 2]> {
    if !(gap >= 2.0 * params.radius) {
        return None;
    }
    let [a, b] = config_arms(config);
    let extended = [a[0], a[1], b[0], b[1]];
    let before = [0.0, params.arm_length(a[0]) + params.arm_length(a[1]) + gap];
    let mut rear = before;
    let mut ws = Workspace::new(2).ok()?;
    ws.set_stroke(params, &extended, &[(joint % 3) as i64, (joint / 3) as i64]);
    integrate::step(params, &mut ws, &mut rear).ok()?;
    Some([rear[0] - before[0], rear[1] - before[1]])
}

fn build_series(params: &SwimmerParams, config: usize, joint: usize) -> Result<Series, SwimmerError> {
    // Contact happens for start gaps below a threshold; find it by bisection.
    let floor = MIN_GAP_RADII * params.radius;
    let (mut d_contact, mut d_min) = (f64::NEG_INFINITY, floor);
    if direct(params, config, joint, floor).is_none() {
        let (mut lo, mut hi) = (floor, floor + 4.0 * params.arm_extended);
        // 1e-9 radii, or a few float spacings where that is finer than the float grid at
        // the threshold (huge arms, tiny spheres): never an endless loop.
        for _ in 0..BISECTION_MAX {
            if hi - lo <= (1e-9 * params.radius).max(8.0 * f64::EPSILON * hi) {
                break;
            }
            let mid = 0.5 * (lo + hi);
            if direct(params, config, joint, mid).is_some() {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        d_contact = lo;
        d_min = hi + CONTACT_MARGIN * params.radius;
    }
    // Pieces PIECE_WIDTH wide from u = 0; the last one ends at 1 / d_min and is merged with
    // its neighbour when it would be narrower than a quarter piece.
    let u_max = 1.0 / d_min;
    let mut pieces = (u_max / PIECE_WIDTH).ceil().max(1.0) as usize;
    if pieces > 1 && u_max - (pieces - 1) as f64 * PIECE_WIDTH < 0.25 * PIECE_WIDTH {
        pieces -= 1;
    }
    let mut coef = vec![[0.0; 2]; pieces * NODES];
    for piece in 0..pieces {
        let lo = piece as f64 * PIECE_WIDTH;
        let hi = if piece + 1 == pieces { u_max } else { lo + PIECE_WIDTH };
        let values: Vec<[f64; 2]> = (0..NODES)
            .map(|k| {
                let theta = std::f64::consts::PI * (k as f64 + 0.5) / NODES as f64;
                let u = lo + (hi - lo) * 0.5 * (1.0 + theta.cos());
                direct(params, config, joint, 1.0 / u).ok_or(SwimmerError::Contact { gap: 0, start: 1.0 / u, min: floor })
            })
            .collect::<Result<_, _>>()?;
        for j in 0..NODES {
            let mut c = [0.0; 2];
            for (k, v) in values.iter().enumerate() {
                let w = (std::f64::consts::PI * j as f64 * (k as f64 + 0.5) / NODES as f64).cos();
                c[0] += v[0] * w;
                c[1] += v[1] * w;
            }
            let scale = if j == 0 { 1.0 } else { 2.0 } / NODES as f64;
            coef[piece * NODES + j] = [c[0] * scale, c[1] * scale];
        }
    }
    Ok(Series { d_contact, d_min, u_max, coef })
}
