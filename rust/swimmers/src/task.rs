//! The learning task of the paper (Eq. 4): reward, termination, truncation, resets and the
//! observations, defined once here and seen through the Python views.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::chain::Chain;
use crate::error::SwimmerError;
use crate::params::SwimmerParams;

/// Per-swimmer observation length: `[arm 1, arm 2, gap behind, gap ahead]`.
pub const AGENT_OBS_DIM: usize = 4;

/// Length of the joint state of `n` swimmers: `2n` arm states then `n - 1` gaps.
pub const fn state_dim(n: usize) -> usize {
    3 * n - 1
}

/// Bounds, penalties, horizon and reset distribution of the task. Defaults are the paper's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskParams {
    /// Gap at or below which the episode terminates (collision). Default 5.
    pub d_lower: f64,
    /// Gap below which the reward is `r_soft` instead of the displacement. Default 6;
    /// `d_soft = d_lower` removes the soft bound (the paper's ablation).
    pub d_soft: f64,
    /// Gap at or above which the episode terminates (separation). Default 70.
    pub d_upper: f64,
    /// Reward while `d_lower < d < d_soft`. Default -0.3.
    pub r_soft: f64,
    /// Reward of a terminating step. Default -1.
    pub r_terminate: f64,
    /// Steps after which the episode is truncated. Default 16,384.
    pub max_steps: u64,
    /// Random resets draw each gap uniformly from `[reset_gap_low, reset_gap_high)`.
    /// Default 6 (= d_soft).
    pub reset_gap_low: f64,
    /// Upper end of the reset gap range. Default 30, which covers the paper's evaluation
    /// start d = 20.
    pub reset_gap_high: f64,
}

impl Default for TaskParams {
    fn default() -> Self {
        Self {
            d_lower: 5.0,
            d_soft: 6.0,
            d_upper: 70.0,
            r_soft: -0.3,
            r_terminate: -1.0,
            max_steps: 16_384,
            reset_gap_low: 6.0,
            reset_gap_high: 30.0,
        }
    }
}

impl TaskParams {
    /// Checks that every value is finite and the bounds are ordered
    /// `0 < d_lower <= d_soft < d_upper` (`d_soft = d_lower`: no soft bound) and `d_lower < reset_gap_low <= reset_gap_high < d_upper`.
    pub fn validate(&self) -> Result<(), SwimmerError> {
        let bad = |msg: String| Err(SwimmerError::Task(msg));
        for (name, v) in [
            ("d_lower", self.d_lower),
            ("d_soft", self.d_soft),
            ("d_upper", self.d_upper),
            ("r_soft", self.r_soft),
            ("r_terminate", self.r_terminate),
            ("reset_gap_low", self.reset_gap_low),
            ("reset_gap_high", self.reset_gap_high),
        ] {
            if !v.is_finite() {
                return bad(format!("{name} = {v}, expected a finite number"));
            }
        }
        if !(self.d_lower > 0.0) {
            return bad(format!("d_lower = {}, expected > 0", self.d_lower));
        }
        if !(self.d_lower <= self.d_soft) {
            return bad(format!(
                "d_soft = {} must be >= d_lower = {} (equal: no soft bound)",
                self.d_soft, self.d_lower
            ));
        }
        if !(self.d_soft < self.d_upper) {
            return bad(format!(
                "d_soft = {} must be smaller than d_upper = {}",
                self.d_soft, self.d_upper
            ));
        }
        if !(self.d_lower < self.reset_gap_low
            && self.reset_gap_low <= self.reset_gap_high
            && self.reset_gap_high < self.d_upper)
        {
            return bad(format!(
                "reset gap range [{}, {}] must satisfy d_lower = {} < reset_gap_low <= reset_gap_high < d_upper = {}",
                self.reset_gap_low, self.reset_gap_high, self.d_lower, self.d_upper
            ));
        }
        if self.max_steps == 0 {
            return bad("max_steps = 0, expected >= 1".to_string());
        }
        Ok(())
    }

    /// The reward of Eq. 4 and whether the episode terminates, from the smallest and largest
    /// gap after the step and the summed centroid displacement.
    #[inline]
    pub fn reward(&self, gap_min: f64, gap_max: f64, displacement: f64) -> (f64, bool) {
        if gap_min <= self.d_lower || gap_max >= self.d_upper {
            (self.r_terminate, true)
        } else if gap_min < self.d_soft {
            (self.r_soft, false)
        } else {
            (displacement, false)
        }
    }

    /// Gap scaled to `[0, 1]` over `[d_lower, d_upper]` (clipped; only a terminal step leaves
    /// that interval).
    #[inline]
    pub fn normalize_gap(&self, gap: f64) -> f64 {
        ((gap - self.d_lower) / (self.d_upper - self.d_lower)).clamp(0.0, 1.0)
    }
}

/// What one task step gives.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Outcome {
    /// Team reward of Eq. 4.
    pub reward: f64,
    /// The episode ended at a bound (or in contact).
    pub terminated: bool,
    /// The episode reached `max_steps` without terminating.
    pub truncated: bool,
    /// Spheres of neighbouring swimmers would have touched within the step: the step was
    /// refused (positions kept) and counted as a collision.
    pub collided: bool,
}

/// Everything that makes a task's future: restoring it replays the same steps and resets.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskSnapshot {
    /// Rear-sphere x of each swimmer.
    pub rear: Vec<f64>,
    /// Arm states.
    pub extended: Vec<[bool; 2]>,
    /// Centroid displacements of the last step.
    pub displacement: Vec<f64>,
    /// Steps in the episode.
    pub steps: u64,
    /// Whether the episode is over.
    pub over: bool,
    /// ChaCha8 seed, stream and position in the stream.
    pub rng_seed: [u8; 32],
    /// Stream of the generator.
    pub rng_stream: u64,
    /// Word position of the generator.
    pub rng_word_pos: u128,
}

/// One episode's worth of state: the chain, the step count and the seeded generator.
#[derive(Clone, Debug)]
pub struct Task {
    chain: Chain,
    params: TaskParams,
    rng: ChaCha8Rng,
    stream: u64,
    steps: u64,
    over: bool,
    displacement: Vec<f64>,
    gaps: Vec<f64>,
    arms: Vec<[bool; 2]>,
}

impl Task {
    /// A task of `n` swimmers whose random resets draw from ChaCha8 seeded with `seed` on
    /// stream `stream` (systems of a batch use their index). Starts from a random reset.
    pub fn new(
        swimmer: SwimmerParams,
        params: TaskParams,
        n: usize,
        seed: u64,
        stream: u64,
    ) -> Result<Self, SwimmerError> {
        params.validate()?;
        if n == 0 {
            return Err(SwimmerError::NoSwimmers(n));
        }
        // Every random reset must be a valid chain: no gap below two radii.
        if params.reset_gap_low < 2.0 * swimmer.radius {
            return Err(SwimmerError::Task(format!(
                "reset_gap_low = {} is below 2 radius = {}: random resets would place overlapping spheres",
                params.reset_gap_low,
                2.0 * swimmer.radius
            )));
        }
        let gaps = vec![0.5 * (params.reset_gap_low + params.reset_gap_high); n - 1];
        let arms = vec![[true, true]; n];
        let chain = Chain::new(swimmer, &gaps, &arms)?;
        let mut task = Self {
            chain,
            params,
            rng: ChaCha8Rng::seed_from_u64(seed),
            stream,
            steps: 0,
            over: false,
            displacement: vec![0.0; n],
            gaps,
            arms,
        };
        task.reset(Some(seed), None, None)?;
        Ok(task)
    }

    /// Starts a new episode. `seed` re-seeds the generator (else it continues). Gaps and arm
    /// states not given are drawn: arms extended with probability 1/2 each (swimmer 0 arm 1,
    /// arm 2, swimmer 1 ...), then gaps uniform in the reset range, in that order.
    pub fn reset(
        &mut self,
        seed: Option<u64>,
        gaps: Option<&[f64]>,
        extended: Option<&[[bool; 2]]>,
    ) -> Result<(), SwimmerError> {
        let n = self.chain.n_swimmers();
        if let Some(g) = gaps {
            self.check_gaps(g)?;
        }
        if let Some(e) = extended {
            if e.len() != n {
                return Err(SwimmerError::Length { what: "extended", got: e.len(), expected: n });
            }
        }
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
            self.rng.set_stream(self.stream);
        }
        for k in 0..n {
            self.arms[k] = [self.rng.random_bool(0.5), self.rng.random_bool(0.5)];
        }
        let (lo, hi) = (self.params.reset_gap_low, self.params.reset_gap_high);
        for g in self.gaps.iter_mut() {
            *g = lo + (hi - lo) * self.rng.random::<f64>();
        }
        if let Some(e) = extended {
            self.arms.copy_from_slice(e);
        }
        if let Some(g) = gaps {
            self.gaps.copy_from_slice(g);
        }
        self.chain.set_state(&self.gaps, &self.arms)?;
        self.displacement.iter_mut().for_each(|d| *d = 0.0);
        self.steps = 0;
        self.over = false;
        Ok(())
    }

    fn check_gaps(&self, gaps: &[f64]) -> Result<(), SwimmerError> {
        let n = self.chain.n_swimmers();
        if gaps.len() != n - 1 {
            return Err(SwimmerError::Length { what: "gaps", got: gaps.len(), expected: n - 1 });
        }
        let min = 2.0 * self.chain.params().radius;
        for (index, &value) in gaps.iter().enumerate() {
            if !value.is_finite() {
                return Err(SwimmerError::NonFiniteGap { index, value });
            }
            if value < min {
                return Err(SwimmerError::Overlap { what: "gap", distance: value, min });
            }
            if !(value > self.params.d_lower && value < self.params.d_upper) {
                return Err(SwimmerError::GapOutOfRange {
                    index,
                    value,
                    low: self.params.d_lower,
                    high: self.params.d_upper,
                });
            }
        }
        Ok(())
    }

    /// One step of the task for the swimmers' action codes.
    pub fn step(&mut self, actions: &[i64]) -> Result<Outcome, SwimmerError> {
        if self.over {
            return Err(SwimmerError::EpisodeOver(self.stream as usize));
        }
        let mut out = Outcome::default();
        match self.chain.step(actions, &mut self.displacement) {
            Ok(()) => {
                let n = self.chain.n_swimmers();
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for k in 0..n - 1 {
                    let g = self.chain.gap(k);
                    lo = lo.min(g);
                    hi = hi.max(g);
                }
                let total = self.displacement.iter().sum();
                (out.reward, out.terminated) = self.params.reward(lo, hi, total);
            }
            Err(SwimmerError::Contact { .. }) => {
                self.displacement.iter_mut().for_each(|d| *d = 0.0);
                out.reward = self.params.r_terminate;
                out.terminated = true;
                out.collided = true;
            }
            Err(e) => return Err(e),
        }
        self.steps += 1;
        out.truncated = !out.terminated && self.steps >= self.params.max_steps;
        self.over = out.terminated || out.truncated;
        Ok(out)
    }

    /// Writes the per-swimmer observations (`N x AGENT_OBS_DIM`) and the joint state
    /// (`state_dim(N)`). Arm states are 1 (extended) or 0; gaps are scaled by
    /// [`TaskParams::normalize_gap`]; a swimmer without a neighbour behind or ahead sees 1
    /// there, as if that neighbour were at `d_upper`.
    pub fn observe(&self, agent_obs: &mut [f32], state: &mut [f32]) {
        let n = self.chain.n_swimmers();
        for k in 0..n {
            let [a, b] = self.chain.arms(k);
            let behind = if k > 0 { self.params.normalize_gap(self.chain.gap(k - 1)) } else { 1.0 };
            let ahead =
                if k + 1 < n { self.params.normalize_gap(self.chain.gap(k)) } else { 1.0 };
            let o = &mut agent_obs[k * AGENT_OBS_DIM..(k + 1) * AGENT_OBS_DIM];
            o.copy_from_slice(&[a as u8 as f32, b as u8 as f32, behind as f32, ahead as f32]);
            state[2 * k] = a as u8 as f32;
            state[2 * k + 1] = b as u8 as f32;
        }
        for k in 0..n - 1 {
            state[2 * n + k] = self.params.normalize_gap(self.chain.gap(k)) as f32;
        }
    }

    /// The state that decides every later step and reset.
    pub fn snapshot(&self) -> TaskSnapshot {
        let n = self.chain.n_swimmers();
        TaskSnapshot {
            rear: self.chain.rear_positions().to_vec(),
            extended: (0..n).map(|k| self.chain.arms(k)).collect(),
            displacement: self.displacement.clone(),
            steps: self.steps,
            over: self.over,
            rng_seed: self.rng.get_seed(),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos(),
        }
    }

    /// Restores a [`Task::snapshot`] of a task with the same number of swimmers.
    pub fn restore(&mut self, s: &TaskSnapshot) -> Result<(), SwimmerError> {
        let n = self.chain.n_swimmers();
        if s.displacement.len() != n || s.extended.len() != n {
            return Err(SwimmerError::Length { what: "snapshot", got: s.extended.len(), expected: n });
        }
        self.chain.set_positions(&s.rear, &s.extended)?;
        self.displacement.copy_from_slice(&s.displacement);
        self.steps = s.steps;
        self.over = s.over;
        self.rng = ChaCha8Rng::from_seed(s.rng_seed);
        self.rng.set_stream(s.rng_stream);
        self.rng.set_word_pos(s.rng_word_pos);
        Ok(())
    }

    /// The chain being stepped.
    pub fn chain(&self) -> &Chain {
        &self.chain
    }

    /// The task parameters.
    pub fn params(&self) -> &TaskParams {
        &self.params
    }

    /// Centroid displacement of each swimmer over the last step.
    pub fn displacement(&self) -> &[f64] {
        &self.displacement
    }

    /// Steps taken in this episode.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Whether the episode has ended (a reset is needed before stepping).
    pub fn is_over(&self) -> bool {
        self.over
    }
}
