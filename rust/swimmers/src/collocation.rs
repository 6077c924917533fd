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
//! factorised (as `linalg::solve_arm_tensions` does for RK4): each evaluation takes one block
//! Gauss-Seidel pass from the tensions of the previous sweep, so the sweeps converge on
//! positions and tensions together.
//!
//! A sweep is a Jacobi sweep across the stages: all six stages are evaluated from the slopes
//! of the previous sweep, and every quantity is stored per stage (`[f64; STAGES]`, structure
//! of arrays), so that the evaluation's loops run across the stages and vectorize; it takes a
//! few more sweeps than a Gauss-Seidel sweep over the stages in turn, each much cheaper
//! (docs/RESULTS.md has the figures, and what was tried and not kept).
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
/// Block Gauss-Seidel passes on the tensions per evaluation.
const TENSION_PASSES: usize = 1;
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
    /// Not served here (too close, not converged, more than [`MAX_COLLOCATED_SWIMMERS`] swimmers, or an
    /// uncalibrated geometry): integrate with RK4. The positions are unchanged.
    Fallback,
}

/// Most swimmers a collocation step serves; longer chains integrate with RK4 (O(N^3) per
/// evaluation, about 100x slower), which the binding says when such a chain is built.
pub const MAX_COLLOCATED_SWIMMERS: usize = 16;

/// Advances `rear` over one step with arm lengths `len0 + t * rate` (`t` in `[0, 1]`; `p` in
/// radius units), or leaves it as it is and asks for the RK4 fallback.
pub(crate) fn step(p: &SwimmerParams, rear: &mut [f64], len0: &[f64], rate: &[f64]) -> CollocationStep {
    let stroke = p.arm_extended - p.arm_contracted;
    if p.arm_contracted < MIN_CONTRACTED_PER_STROKE * stroke {
        return CollocationStep::Fallback;
    }
    // Buffers live on the stack, sized per N at compile time (the loops over swimmers and
    // pairs unroll; 100 kB at 16 swimmers); longer chains integrate with RK4.
    macro_rules! sized {
        ($($n:literal),*) => {
            match rear.len() {
                $($n => Stepper::<$n, { 2 * $n }>::new(p, len0, rate).step(rear),)*
                _ => CollocationStep::Fallback,
            }
        };
    }
    sized!(1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16)
}

/// Values at the `STAGES` stage points of a substep: the stepper keeps every quantity in this
/// form (structure of arrays), so that its loops run across the stages and vectorize.
type Stages = [f64; STAGES];

const ZERO: Stages = [0.0; STAGES];

/// One step of a chain of `N` swimmers (`NA = 2N` arms), all buffers on the stack.
struct Stepper<'a, const N: usize, const NA: usize> {
    p: &'a SwimmerParams,
    /// Arm lengths at the start of the step and their rates.
    len0: [f64; NA],
    rate: [f64; NA],
    /// Sphere offsets from the rear sphere, `[L1, L1 + L2]`, per swimmer, at the stages.
    offset: [[Stages; 2]; N],
    /// Intra-swimmer rows of the rear-sphere velocity `[H_r0 - H_r1, H_r1 - H_r2]`.
    own: [[Stages; 2]; N],
    /// Inverses `[A00, A01, A11]` of the intra-swimmer 2 x 2 blocks of the tension system.
    inverse: [[Stages; 3]; N],
    /// Arm tensions of the last evaluation (the next one starts from them), per arm.
    tension: [Stages; NA],
    /// Scratch of `velocities`, per pair `pp < q` (kept here so that it is not cleared at
    /// every evaluation): `e[q][pp][bq][ap]` the tension-system entry of arm `bq` of `q` and
    /// arm `ap` of `pp`; `c[q][pp]` the rows of the rear-sphere velocities: `[0..2]` how the
    /// rear sphere of `q` moves under the tensions of `pp`'s arms, `[2..4]` the converse.
    e: [[[[Stages; 2]; 2]; N]; N],
    c: [[[Stages; 4]; N]; N],
    /// Stage slopes of the rear spheres, per swimmer.
    k: [Stages; N],
    /// Stage positions of the rear spheres, per swimmer.
    x: [Stages; N],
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
            offset: [[ZERO; 2]; N],
            own: [[ZERO; 2]; N],
            inverse: [[ZERO; 3]; N],
            tension: [ZERO; NA],
            e: [[[[ZERO; 2]; 2]; N]; N],
            c: [[[ZERO; 4]; N]; N],
            k: [ZERO; N],
            x: [ZERO; N],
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
        self.place(1.0);
        let min = self.stage_min_gap();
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
                // Jacobi across the stages: every stage is evaluated from the same slopes, so
                // that the evaluation runs across the stages at once.
                self.place(h);
                let v = self.velocities()?;
                let mut change: f64 = 0.0;
                for (vk, kk) in v.iter().zip(&self.k) {
                    for (a, b) in vk.iter().zip(kk) {
                        let d = (a - b).abs();
                        change = if d > change { d } else { change };
                    }
                }
                if !change.is_finite() || v.iter().flatten().any(|x| !x.is_finite()) {
                    return None;
                }
                self.k = v;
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
            min_gap = min_gap.min(self.stage_min_gap());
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
        for k in 0..N {
            let (r1, r2) = (self.rate[2 * k], self.rate[2 * k + 1]);
            let (l10, l20) = (self.len0[2 * k], self.len0[2 * k + 1]);
            for i in 0..STAGES {
                let t = t0 + r.c[i] * h;
                let l1 = l10 + t * r1;
                let l2 = l20 + t * r2;
                let [h01, h12, h02] = p.axial_mobilities([l1, l2, l1 + l2]);
                let (m00, m01, m11) = (2.0 * (self_mob - h01), h01 - h02 - self_mob + h12, 2.0 * (self_mob - h12));
                let (o0, o1) = (self_mob - h01, h01 - h02);
                self.offset[k][0][i] = l1;
                self.offset[k][1][i] = l1 + l2;
                self.own[k][0][i] = o0;
                self.own[k][1][i] = o1;
                // M T = -rate for the lone swimmer: the sweeps start from its tensions.
                let det = m00 * m11 - m01 * m01;
                let (a00, a01, a11) = (m11 / det, -m01 / det, m00 / det);
                let t1 = -(a00 * r1 + a01 * r2);
                let t2 = -(a01 * r1 + a11 * r2);
                self.inverse[k][0][i] = a00;
                self.inverse[k][1][i] = a01;
                self.inverse[k][2][i] = a11;
                self.tension[2 * k][i] = t1;
                self.tension[2 * k + 1][i] = t2;
                self.k[k][i] = o0 * t1 + o1 * t2;
            }
        }
    }

    /// Stage positions from the current slopes over a substep of length `h`.
    #[inline]
    fn place(&mut self, h: f64) {
        let a = &rule().a;
        for k in 0..N {
            let kk = &self.k[k];
            let x = &mut self.x[k];
            for i in 0..STAGES {
                let v: f64 = (0..STAGES).map(|j| a[i][j] * kk[j]).sum();
                x[i] = self.end[k] + h * v;
            }
        }
    }

    /// Moves `end` over a substep of length `h` with the current slopes.
    fn advance(&mut self, h: f64) {
        let r = rule();
        for k in 0..N {
            self.end[k] += h * (0..STAGES).map(|i| r.w[i] * self.k[k][i]).sum::<f64>();
        }
    }

    /// Rear-sphere velocities at every stage for the stage positions; `None` if two spheres
    /// touch. The tension system `M T = -rate` is not solved exactly: `TENSION_PASSES` block
    /// Gauss-Seidel passes (the intra-swimmer 2 x 2 blocks inverted, the weak inter-swimmer
    /// blocks moved to the right) update the tensions of the previous sweep. The sweeps then
    /// converge on the positions and the tensions together.
    #[inline]
    fn velocities(&mut self) -> Option<[Stages; N]> {
        let p = self.p;
        let min = 2.0 * p.radius;
        let (x, offset) = (&self.x, &self.offset);
        let spheres: [[Stages; 3]; N] = std::array::from_fn(|k| {
            [x[k], std::array::from_fn(|i| x[k][i] + offset[k][0][i]), std::array::from_fn(|i| x[k][i] + offset[k][1][i])]
        });
        for k in 1..N {
            let mut touching = false;
            for i in 0..STAGES {
                touching |= !(spheres[k][0][i] - spheres[k - 1][2][i] >= min);
            }
            if touching {
                return None;
            }
        }
        for q in 0..N {
            for pp in 0..q {
                let (sp, sq) = (&spheres[pp], &spheres[q]);
                // g[a][b]: the mobility of sphere a of pp and sphere b of q.
                let g: [[Stages; 3]; 3] =
                    std::array::from_fn(|a| std::array::from_fn(|b| p.axial_mobilities(std::array::from_fn(|i| sq[b][i] - sp[a][i]))));
                let e = &mut self.e[q][pp];
                for ap in 0..2 {
                    for bq in 0..2 {
                        for i in 0..STAGES {
                            e[bq][ap][i] = g[ap][bq][i] - g[ap][bq + 1][i] - g[ap + 1][bq][i] + g[ap + 1][bq + 1][i];
                        }
                    }
                }
                // The rear sphere of q feels the arms of pp, the rear sphere of pp those of q.
                let c = &mut self.c[q][pp];
                for i in 0..STAGES {
                    c[0][i] = g[0][0][i] - g[1][0][i];
                    c[1][i] = g[1][0][i] - g[2][0][i];
                    c[2][i] = g[0][0][i] - g[0][1][i];
                    c[3][i] = g[0][1][i] - g[0][2][i];
                }
            }
        }
        let t = &mut self.tension;
        for _ in 0..TENSION_PASSES {
            for q in 0..N {
                let (mut r0, mut r1) = ([-self.rate[2 * q]; STAGES], [-self.rate[2 * q + 1]; STAGES]);
                for pp in 0..N {
                    let (tp0, tp1) = (&t[2 * pp], &t[2 * pp + 1]);
                    if pp < q {
                        let b = &self.e[q][pp];
                        for i in 0..STAGES {
                            r0[i] -= b[0][0][i] * tp0[i] + b[0][1][i] * tp1[i];
                            r1[i] -= b[1][0][i] * tp0[i] + b[1][1][i] * tp1[i];
                        }
                    } else if pp > q {
                        let b = &self.e[pp][q];
                        for i in 0..STAGES {
                            r0[i] -= b[0][0][i] * tp0[i] + b[1][0][i] * tp1[i];
                            r1[i] -= b[0][1][i] * tp0[i] + b[1][1][i] * tp1[i];
                        }
                    }
                }
                let [a00, a01, a11] = &self.inverse[q];
                for i in 0..STAGES {
                    t[2 * q][i] = a00[i] * r0[i] + a01[i] * r1[i];
                    t[2 * q + 1][i] = a01[i] * r0[i] + a11[i] * r1[i];
                }
            }
        }
        let mut v: [Stages; N] = std::array::from_fn(|k| {
            let own = &self.own[k];
            std::array::from_fn(|i| own[0][i] * t[2 * k][i] + own[1][i] * t[2 * k + 1][i])
        });
        for q in 0..N {
            for pp in 0..q {
                let c = &self.c[q][pp];
                for i in 0..STAGES {
                    v[q][i] += c[0][i] * t[2 * pp][i] + c[1][i] * t[2 * pp + 1][i];
                    v[pp][i] += c[2][i] * t[2 * q][i] + c[3][i] * t[2 * q + 1][i];
                }
            }
        }
        Some(v)
    }

    /// Smallest gap of the stage positions.
    fn stage_min_gap(&self) -> f64 {
        let mut min = f64::INFINITY;
        for k in 1..N {
            for i in 0..STAGES {
                min = min.min(self.x[k][i] - self.x[k - 1][i] - self.offset[k - 1][1][i]);
            }
        }
        min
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
