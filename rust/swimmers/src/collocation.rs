//! Gauss-Legendre collocation: the fast step map of a chain that is not tabulated.
//!
//! Over one learning step the arm lengths are prescribed (linear in time for a toggled arm),
//! so the velocity of every rear sphere is a known, analytic function of time and a weak
//! function of the gaps (the swimmers couple through the Oseen tensor as `1 / d`). Two
//! consequences make collocation far cheaper than RK4 with fixed substeps:
//! - the time dependence is resolved spectrally: `STAGES`-point Gauss-Legendre collocation
//!   has order `2 STAGES` (12), so one to four substeps per step suffice where RK4 needs 256;
//! - the implicit stage equations converge in a few fixed-point sweeps when started from the
//!   motion each swimmer would have alone (its own arms, no neighbours): only the weak
//!   coupling is left to iterate on.
//!
//! Each evaluation splits into what depends on time only (the intra-swimmer blocks of the
//! tension system and their inverses, computed once per stage time) and what depends on the
//! gaps (the inter-swimmer blocks, recomputed every sweep). The tension system itself is not
//! factorised: each evaluation takes one block Gauss-Seidel pass from the tensions of the
//! previous sweep, so the sweeps converge on positions and tensions together (no Cholesky,
//! about 1.6x faster for N = 3 and 4 than solving it exactly at every evaluation).
//!
//! The substep count is chosen from the smallest gap at the stage points (and at the end of
//! the step), in units of the stroke `S = arm_extended - arm_contracted` (how far one step
//! can close a gap): 1 substep from `1.5 S`, 2 from `0.75 S`, 4 from `0.625 S` (6, 3 and 2.5
//! radii for the default arms). Closer than that, when the sweeps do not converge, or for a
//! geometry whose arms contract to less than `1.5 S` (where the intra-swimmer singularity
//! comes nearer than the default's), [`CollocationStep::Fallback`] asks the caller to
//! integrate with RK4, which also decides contact exactly as before. The thresholds were
//! calibrated with `examples/accuracy.rs` against 4096 RK4 substeps and are checked by
//! `tests/chains.rs`.

use std::sync::OnceLock;

use crate::params::SwimmerParams;

/// Gauss-Legendre points per substep.
pub(crate) const STAGES: usize = 6;
/// Largest number of substeps before falling back to RK4.
const MAX_SUBSTEPS: usize = 4;
/// Fixed-point sweeps allowed per substep before falling back to RK4.
const MAX_SWEEPS: usize = 16;
/// The sweeps stop when the change of the stage positions in a sweep, or the change left
/// after it as estimated from the observed contraction, is below this (radii).
const SWEEP_TOL: f64 = 1e-12;
/// Smallest gap served, as a fraction of the stroke, for 1, 2 and 4 substeps.
const GAP_PER_STROKE: [(f64, usize); 3] = [(1.5, 1), (0.75, 2), (0.625, 4)];
/// Smallest gap served, in radii (contact is at 2).
const MIN_GAP_RADII: f64 = 2.5;
/// Smallest `arm_contracted / S` for which the thresholds above were calibrated.
const MIN_CONTRACTED_PER_STROKE: f64 = 1.5;

/// The collocation rule on `[0, 1]`: nodes `c`, weights `w`, and `a[i][j]` the integral of
/// the `j`-th Lagrange polynomial of the nodes from 0 to `c[i]`.
struct Rule {
    c: [f64; STAGES],
    w: [f64; STAGES],
    a: [[f64; STAGES]; STAGES],
}

fn rule() -> &'static Rule {
    static RULE: OnceLock<Rule> = OnceLock::new();
    RULE.get_or_init(|| {
        let (c, w) = gauss_legendre();
        let mut a = [[0.0; STAGES]; STAGES];
        // Each Lagrange polynomial has degree STAGES - 1: the rule itself integrates it exactly.
        for i in 0..STAGES {
            for j in 0..STAGES {
                let mut acc = 0.0;
                for q in 0..STAGES {
                    let tau = c[i] * c[q];
                    let mut l = 1.0;
                    for m in (0..STAGES).filter(|&m| m != j) {
                        l *= (tau - c[m]) / (c[j] - c[m]);
                    }
                    acc += w[q] * l;
                }
                a[i][j] = acc * c[i];
            }
        }
        Rule { c, w, a }
    })
}

/// Gauss-Legendre nodes and weights on `[0, 1]` (Newton on the Legendre polynomial).
fn gauss_legendre() -> ([f64; STAGES], [f64; STAGES]) {
    let (mut c, mut w) = ([0.0; STAGES], [0.0; STAGES]);
    let s = STAGES as f64;
    for i in 0..STAGES {
        let mut z = (std::f64::consts::PI * (i as f64 + 0.75) / (s + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (mut p1, mut p2) = (1.0, 0.0);
            for j in 0..STAGES {
                let p3 = p2;
                p2 = p1;
                p1 = ((2 * j + 1) as f64 * z * p2 - j as f64 * p3) / (j + 1) as f64;
            }
            dp = s * (z * p1 - p2) / (z * z - 1.0);
            let dz = p1 / dp;
            z -= dz;
            if dz.abs() < 1e-16 {
                break;
            }
        }
        c[i] = 0.5 * (1.0 - z);
        w[i] = 1.0 / ((1.0 - z * z) * dp * dp);
    }
    (c, w)
}

/// What a collocation step did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum CollocationStep {
    /// The rear positions were advanced.
    Done,
    /// Not served here (too close, not converged, more than 8 swimmers, or an
    /// uncalibrated geometry): integrate with RK4. The positions are unchanged.
    Fallback,
}

/// Advances `rear` over one step with arm lengths `len0 + t * rate` (`t` in `[0, 1]`), or
/// leaves it as it is and asks for the RK4 fallback.
pub(crate) fn step(p: &SwimmerParams, rear: &mut [f64], len0: &[f64], rate: &[f64]) -> CollocationStep {
    let stroke = p.arm_extended - p.arm_contracted;
    if p.arm_contracted < MIN_CONTRACTED_PER_STROKE * stroke {
        return CollocationStep::Fallback;
    }
    // Buffers live on the stack, sized per N; longer chains integrate with RK4.
    match rear.len() {
        1 => Stepper::<1, 2>::new(p, len0, rate).step(rear),
        2 => Stepper::<2, 4>::new(p, len0, rate).step(rear),
        3 => Stepper::<3, 6>::new(p, len0, rate).step(rear),
        4 => Stepper::<4, 8>::new(p, len0, rate).step(rear),
        5 => Stepper::<5, 10>::new(p, len0, rate).step(rear),
        6 => Stepper::<6, 12>::new(p, len0, rate).step(rear),
        7 => Stepper::<7, 14>::new(p, len0, rate).step(rear),
        8 => Stepper::<8, 16>::new(p, len0, rate).step(rear),
        _ => CollocationStep::Fallback,
    }
}

/// One step of a chain of `N` swimmers (`NA = 2N` arms), all buffers on the stack.
struct Stepper<'a, const N: usize, const NA: usize> {
    p: &'a SwimmerParams,
    /// Arm lengths at the start of the step and their rates.
    len0: [f64; NA],
    rate: [f64; NA],
    /// Sphere offsets from the rear sphere, `[L1, L1 + L2]`, per stage and swimmer.
    offset: [[[f64; 2]; N]; STAGES],
    /// Intra-swimmer tension blocks `[M00, M01, M11]`, per stage and swimmer.
    intra: [[[f64; 3]; N]; STAGES],
    /// Intra-swimmer rows of the rear-sphere velocity `[H_r0 - H_r1, H_r1 - H_r2]`.
    own: [[[f64; 2]; N]; STAGES],
    /// Inverses `[A00, A01, A11]` of the intra-swimmer blocks, per stage and swimmer.
    inverse: [[[f64; 3]; N]; STAGES],
    /// Arm tensions of the last evaluation at each stage (the next one starts from them).
    tension: [[f64; NA]; STAGES],
    /// Scratch of `velocity` (kept here so that it is not cleared at every evaluation):
    /// g[q][pp][i][j], the mobility of sphere i of swimmer pp and sphere j of swimmer q > pp;
    /// e[q][pp][bq][ap], the tension-system entry of arm bq of q and arm ap of pp.
    g: [[[[f64; 3]; 3]; N]; N],
    e: [[[[f64; 2]; 2]; N]; N],
    /// Stage slopes of the rear spheres, per stage and swimmer.
    k: [[f64; N]; STAGES],
    /// Stage positions of the rear spheres.
    x: [[f64; N]; STAGES],
    /// Rear positions at the end of the substeps done so far.
    end: [f64; N],
    /// `prepare` last ran for the whole step `[0, 1]` and the slopes are still the lone ones.
    prepared_whole_step: bool,
}

impl<'a, const N: usize, const NA: usize> Stepper<'a, N, NA> {
    fn new(p: &'a SwimmerParams, len0: &[f64], rate: &[f64]) -> Self {
        debug_assert_eq!(NA, 2 * N);
        let mut s = Self {
            p,
            len0: [0.0; NA],
            rate: [0.0; NA],
            offset: [[[0.0; 2]; N]; STAGES],
            intra: [[[0.0; 3]; N]; STAGES],
            own: [[[0.0; 2]; N]; STAGES],
            inverse: [[[0.0; 3]; N]; STAGES],
            tension: [[0.0; NA]; STAGES],
            g: [[[[0.0; 3]; 3]; N]; N],
            e: [[[[0.0; 2]; 2]; N]; N],
            k: [[0.0; N]; STAGES],
            x: [[0.0; N]; STAGES],
            end: [0.0; N],
            prepared_whole_step: false,
        };
        s.len0.copy_from_slice(len0);
        s.rate.copy_from_slice(rate);
        s
    }

    fn step(&mut self, rear: &mut [f64]) -> CollocationStep {
        // The smallest gap the swimmers would meet if each moved alone picks the first count.
        let Some(mut substeps) = substeps_for(self.p, self.predicted_min_gap(rear)) else {
            return CollocationStep::Fallback;
        };
        loop {
            match self.integrate(rear, substeps) {
                // Converged: accept if the gaps actually met stay within what this count serves.
                Some(min_gap) => match substeps_for(self.p, min_gap) {
                    Some(m) if m <= substeps => {
                        rear.copy_from_slice(&self.end);
                        return CollocationStep::Done;
                    }
                    Some(m) => substeps = m,
                    None => return CollocationStep::Fallback,
                },
                None if substeps < MAX_SUBSTEPS => substeps *= 2,
                None => return CollocationStep::Fallback,
            }
        }
    }

    /// The smallest gap at the stage points and the end of a single substep if every swimmer
    /// moved as if alone.
    fn predicted_min_gap(&mut self, rear: &[f64]) -> f64 {
        if N < 2 {
            return f64::INFINITY;
        }
        self.prepare(0.0, 1.0);
        self.end.copy_from_slice(rear);
        let mut min = f64::INFINITY;
        for i in 0..STAGES {
            self.place(i, 1.0);
            min = min.min(self.stage_min_gap(i));
        }
        self.advance(1.0);
        self.prepared_whole_step = true;
        min.min(self.end_min_gap(1.0))
    }

    /// Integrates `substeps` substeps from `rear` into `self.end`. Returns the smallest gap
    /// met at a stage point or substep end, or `None` if the sweeps did not converge or two
    /// spheres touched.
    fn integrate(&mut self, rear: &[f64], substeps: usize) -> Option<f64> {
        let h = 1.0 / substeps as f64;
        let tol = SWEEP_TOL * self.p.radius;
        self.end.copy_from_slice(rear);
        let mut min_gap = f64::INFINITY;
        for sub in 0..substeps {
            // A single substep starts from what `predicted_min_gap` prepared for [0, 1].
            if substeps > 1 || !self.prepared_whole_step {
                self.prepare(sub as f64 * h, h);
            }
            self.prepared_whole_step = false;
            let mut converged = false;
            let mut previous = f64::INFINITY;
            for _ in 0..MAX_SWEEPS {
                // Gauss-Seidel: each stage sees the slopes already updated in this sweep.
                let mut change: f64 = 0.0;
                for i in 0..STAGES {
                    self.place(i, h);
                    let v = self.velocity(i)?;
                    for k in 0..N {
                        change = change.max((v[k] - self.k[i][k]).abs());
                    }
                    self.k[i] = v;
                }
                // The sweeps contract by q = change / previous; what is left after this one is
                // about change * q / (1 - q).
                let q = if previous.is_finite() { change / previous } else { f64::NAN };
                previous = change;
                if change * h < tol || (q.is_finite() && q > 0.0 && q < 0.5 && change * h * q < 0.5 * tol) {
                    converged = true;
                    break;
                }
            }
            if !converged {
                return None;
            }
            for i in 0..STAGES {
                min_gap = min_gap.min(self.stage_min_gap(i));
            }
            self.advance(h);
            min_gap = min_gap.min(self.end_min_gap((sub + 1) as f64 * h));
        }
        Some(min_gap)
    }

    /// The time-only part of the stage evaluations of the substep `[t0, t0 + h]`, and the
    /// starting slopes of the sweeps: each swimmer's lone motion (a 2 x 2 tension system).
    fn prepare(&mut self, t0: f64, h: f64) {
        let r = rule();
        let p = self.p;
        let self_mob = p.self_mobility();
        for i in 0..STAGES {
            let t = t0 + r.c[i] * h;
            for k in 0..N {
                let (r1, r2) = (self.rate[2 * k], self.rate[2 * k + 1]);
                let l1 = self.len0[2 * k] + t * r1;
                let l2 = self.len0[2 * k + 1] + t * r2;
                let [h01, h12, h02] = p.axial_mobilities([l1, l2, l1 + l2]);
                let (m00, m01, m11) = (2.0 * (self_mob - h01), h01 - h02 - self_mob + h12, 2.0 * (self_mob - h12));
                let (o0, o1) = (self_mob - h01, h01 - h02);
                self.offset[i][k] = [l1, l1 + l2];
                self.intra[i][k] = [m00, m01, m11];
                self.own[i][k] = [o0, o1];
                // M T = -rate for the lone swimmer: the sweeps start from its tensions.
                let det = m00 * m11 - m01 * m01;
                let inv = [m11 / det, -m01 / det, m00 / det];
                let t1 = -(inv[0] * r1 + inv[1] * r2);
                let t2 = -(inv[1] * r1 + inv[2] * r2);
                self.inverse[i][k] = inv;
                self.tension[i][2 * k] = t1;
                self.tension[i][2 * k + 1] = t2;
                self.k[i][k] = o0 * t1 + o1 * t2;
            }
        }
    }

    /// Positions at stage `i` from the current slopes over a substep of length `h`.
    #[inline]
    fn place(&mut self, i: usize, h: f64) {
        let a = &rule().a[i];
        for k in 0..N {
            let v: f64 = (0..STAGES).map(|j| a[j] * self.k[j][k]).sum();
            self.x[i][k] = self.end[k] + h * v;
        }
    }

    /// Moves `end` over a substep of length `h` with the current slopes.
    fn advance(&mut self, h: f64) {
        let r = rule();
        for k in 0..N {
            self.end[k] += h * (0..STAGES).map(|i| r.w[i] * self.k[i][k]).sum::<f64>();
        }
    }

    /// Rear-sphere velocities at stage `i` for the stage positions; `None` if two spheres
    /// touch. The tension system `M T = -rate` is not solved exactly: one block Gauss-Seidel
    /// pass (the intra-swimmer 2 x 2 blocks inverted, the weak inter-swimmer blocks moved to
    /// the right) updates the tensions this stage had at the previous sweep. The sweeps then
    /// converge on the positions and the tensions together.
    #[inline]
    fn velocity(&mut self, i: usize) -> Option<[f64; N]> {
        let p = self.p;
        let min = 2.0 * p.radius;
        let (x, offset) = (&self.x[i], &self.offset[i]);
        let spheres: [[f64; 3]; N] = std::array::from_fn(|k| [x[k], x[k] + offset[k][0], x[k] + offset[k][1]]);
        for k in 1..N {
            if !(spheres[k][0] - spheres[k - 1][2] >= min) {
                return None;
            }
        }
        let (g, e) = (&mut self.g, &mut self.e);
        for q in 0..N {
            for pp in 0..q {
                let (sp, sq) = (spheres[pp], spheres[q]);
                let r: [f64; 9] = std::array::from_fn(|m| sq[m % 3] - sp[m / 3]);
                let flat = p.axial_mobilities(r);
                let gq = &mut g[q][pp];
                *gq = std::array::from_fn(|a| std::array::from_fn(|b| flat[3 * a + b]));
                for ap in 0..2 {
                    for bq in 0..2 {
                        e[q][pp][bq][ap] = gq[ap][bq] - gq[ap][bq + 1] - gq[ap + 1][bq] + gq[ap + 1][bq + 1];
                    }
                }
            }
        }
        let t = &mut self.tension[i];
        for q in 0..N {
            let (mut r0, mut r1) = (-self.rate[2 * q], -self.rate[2 * q + 1]);
            for pp in 0..N {
                let (tp0, tp1) = (t[2 * pp], t[2 * pp + 1]);
                if pp < q {
                    let b = &e[q][pp];
                    r0 -= b[0][0] * tp0 + b[0][1] * tp1;
                    r1 -= b[1][0] * tp0 + b[1][1] * tp1;
                } else if pp > q {
                    let b = &e[pp][q];
                    r0 -= b[0][0] * tp0 + b[1][0] * tp1;
                    r1 -= b[0][1] * tp0 + b[1][1] * tp1;
                }
            }
            let [a00, a01, a11] = self.inverse[i][q];
            t[2 * q] = a00 * r0 + a01 * r1;
            t[2 * q + 1] = a01 * r0 + a11 * r1;
        }
        let own = &self.own[i];
        let mut v: [f64; N] = std::array::from_fn(|k| own[k][0] * t[2 * k] + own[k][1] * t[2 * k + 1]);
        for q in 0..N {
            for pp in 0..q {
                let gq = &g[q][pp];
                // The rear sphere of q feels the arms of pp, the rear sphere of pp those of q.
                v[q] += (gq[0][0] - gq[1][0]) * t[2 * pp] + (gq[1][0] - gq[2][0]) * t[2 * pp + 1];
                v[pp] += (gq[0][0] - gq[0][1]) * t[2 * q] + (gq[0][1] - gq[0][2]) * t[2 * q + 1];
            }
        }
        Some(v)
    }

    /// Smallest gap of the stage positions at stage `i`.
    fn stage_min_gap(&self, i: usize) -> f64 {
        (1..N).map(|k| self.x[i][k] - self.x[i][k - 1] - self.offset[i][k - 1][1]).fold(f64::INFINITY, f64::min)
    }

    /// Smallest gap of the positions in `end` with the arm lengths at time `t` of the step.
    fn end_min_gap(&self, t: f64) -> f64 {
        let len = |arm: usize| self.len0[arm] + t * self.rate[arm];
        (1..N).map(|k| self.end[k] - self.end[k - 1] - len(2 * k - 2) - len(2 * k - 1)).fold(f64::INFINITY, f64::min)
    }
}

/// Substeps needed for a smallest gap `gap`, `None` if collocation does not serve it.
fn substeps_for(p: &SwimmerParams, gap: f64) -> Option<usize> {
    if !(gap >= MIN_GAP_RADII * p.radius) {
        return None;
    }
    let stroke = p.arm_extended - p.arm_contracted;
    GAP_PER_STROKE.iter().find(|(f, _)| gap >= f * stroke).map(|&(_, m)| m)
}
