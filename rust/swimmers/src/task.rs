//! The learning task of the paper (Eq. 4): reward, termination, truncation, resets and the
//! observations, defined once here and seen through the Python views.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::chain::{check_swimmer_count, Chain};
use crate::error::SwimmerError;
use crate::linalg::try_vec;
use crate::params::SwimmerParams;

/// Length of the joint state of `n` swimmers: `2n` arm states then `n - 1` gaps.
pub const fn state_dim(n: usize) -> usize {
    3 * n - 1
}

/// Largest gap bound (`d_upper`, the reset range) in radii: positions then stay within a
/// few million radii of the origin over any episode, where floating point still resolves a
/// step's motion to 1e-9 radii (the coupling at such gaps is nil: it falls as 1 / d^2).
pub const MAX_GAP_RADII: f64 = 1e6;

/// Largest distance of a restored position from the origin, in radii: beyond it the float
/// spacing of a position (1e-7 radii at 1e9) swamps a step's motion.
pub const MAX_POSITION_RADII: f64 = 1e9;

/// What each swimmer senses besides its own arms and the gaps to its neighbours.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Sensing {
    /// The arm states of the neighbour behind and of the one ahead (0, 0 where there is
    /// none): what a swimmer could sense of its neighbours' shape through the flow.
    pub neighbour_arms: bool,
    /// Whether there is a neighbour behind and one ahead (1 / 0): the swimmer's place in the
    /// chain, a code that exists at every chain length (unlike a swimmer index).
    pub chain_ends: bool,
    /// Which swimmers sense their neighbour behind ([`SenseBehind`]); the others read the
    /// gap, arms and presence of the one behind as where there is none (1, 0, 0).
    pub behind: SenseBehind,
}

/// Which swimmers sense their neighbour behind (each always senses the one ahead).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SenseBehind {
    /// Every swimmer ("all").
    #[default]
    All,
    /// Only the chain's head, which has no neighbour ahead ("head"): every follower senses
    /// its leader only, as a pair's rear swimmer does, and the head its follower, as a pair's
    /// front swimmer does. A pair senses as with "all"; a pair's policy meets in a chain of
    /// any length only inputs it was trained on.
    Head,
    /// No swimmer ("none"): followers sense their leader only, the head its own arms only.
    None,
}

impl SenseBehind {
    /// Parses the names used on the Python side (`"all"`, `"head"`, `"none"`).
    pub fn from_name(name: &str) -> Result<Self, SwimmerError> {
        match name {
            "all" => Ok(Self::All),
            "head" => Ok(Self::Head),
            "none" => Ok(Self::None),
            other => Err(SwimmerError::UnknownSenseBehind(other.to_string())),
        }
    }

    /// The name accepted by [`SenseBehind::from_name`].
    pub fn name(self) -> &'static str {
        match self {
            Self::All => "all",
            Self::Head => "head",
            Self::None => "none",
        }
    }

    /// Whether a swimmer that has a neighbour behind senses it, given whether it has one ahead.
    pub fn senses(self, has_ahead: bool) -> bool {
        match self {
            Self::All => true,
            Self::Head => !has_ahead,
            Self::None => false,
        }
    }
}

/// What a field of an observation holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FieldKind {
    /// An arm state: 1 extended, 0 contracted.
    Arm,
    /// A gap scaled by [`TaskParams::normalize_gap`] to `[0, 1]`.
    Gap,
    /// 1 or 0.
    Flag,
}

/// One named column of a swimmer's observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObsField {
    /// Its name: `arm_1`, `arm_2`, `gap_behind`, `gap_ahead`, then with the sensing options
    /// `behind_arm_1`, `behind_arm_2`, `ahead_arm_1`, `ahead_arm_2`, `has_behind`, `has_ahead`.
    pub name: &'static str,
    /// What it holds; every field lies in `[0, 1]`.
    pub kind: FieldKind,
    /// The value it takes where the swimmer has no neighbour on that side (None for the
    /// swimmer's own arms).
    pub absent: Option<f32>,
}

impl Sensing {
    /// The observation's fields in column order.
    pub fn fields(&self) -> Vec<ObsField> {
        let f = |name, kind, absent| ObsField { name, kind, absent };
        let mut v = vec![
            f("arm_1", FieldKind::Arm, None),
            f("arm_2", FieldKind::Arm, None),
            // As if the missing neighbour were at d_upper.
            f("gap_behind", FieldKind::Gap, Some(1.0)),
            f("gap_ahead", FieldKind::Gap, Some(1.0)),
        ];
        if self.neighbour_arms {
            for name in ["behind_arm_1", "behind_arm_2", "ahead_arm_1", "ahead_arm_2"] {
                v.push(f(name, FieldKind::Arm, Some(0.0)));
            }
        }
        if self.chain_ends {
            v.push(f("has_behind", FieldKind::Flag, Some(0.0)));
            v.push(f("has_ahead", FieldKind::Flag, Some(0.0)));
        }
        v
    }

    /// Length of one swimmer's observation.
    pub fn obs_dim(&self) -> usize {
        4 + 4 * self.neighbour_arms as usize + 2 * self.chain_ends as usize
    }
}

/// Bounds, penalties, horizon, reset distribution and sensing of the task. Defaults are the
/// paper's.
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
    /// Share of random resets that are the evaluation start instead of a draw: every arm
    /// extended, every gap `reset_start_gap`. Default 0 (every reset drawn); in [0, 1].
    pub reset_start_share: f64,
    /// The gap of the evaluation start that `reset_start_share` resets to. Default 20, the
    /// paper's; in (d_lower, d_upper) when the share is above 0 (unchecked and unused at 0).
    pub reset_start_gap: f64,
    /// What each swimmer senses besides its own arms and gaps. Default: nothing (the paper's
    /// observation).
    pub sensing: Sensing,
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
            reset_start_share: 0.0,
            reset_start_gap: 20.0,
            sensing: Sensing::default(),
        }
    }
}

/// Largest reward magnitude: the learning views hold rewards as float32.
const MAX_REWARD: f64 = f32::MAX as f64;

impl TaskParams {
    /// Checks that every value is finite, the rewards fit a float32 and the bounds are ordered
    /// `0 < d_lower <= d_soft < d_upper` (`d_soft = d_lower`: no soft bound) and
    /// `d_lower < reset_gap_low <= reset_gap_high < d_upper`.
    pub fn validate(&self) -> Result<(), SwimmerError> {
        for (name, value) in [
            ("d_lower", self.d_lower),
            ("d_soft", self.d_soft),
            ("d_upper", self.d_upper),
            ("r_soft", self.r_soft),
            ("r_terminate", self.r_terminate),
            ("reset_gap_low", self.reset_gap_low),
            ("reset_gap_high", self.reset_gap_high),
            ("reset_start_share", self.reset_start_share),
            ("reset_start_gap", self.reset_start_gap),
        ] {
            if !value.is_finite() {
                return Err(SwimmerError::NotFinite { name, value });
            }
        }
        for (name, value) in [("r_soft", self.r_soft), ("r_terminate", self.r_terminate)] {
            if !(value.abs() <= MAX_REWARD) {
                return Err(SwimmerError::OutOfRange { name, value, low: -MAX_REWARD, high: MAX_REWARD });
            }
        }
        if !(self.d_lower > 0.0) {
            return Err(SwimmerError::NonPositive { name: "d_lower", value: self.d_lower });
        }
        let order = |low_name, low: f64, high_name, high: f64, strict: bool| {
            let ok = if strict { low < high } else { low <= high };
            if ok {
                Ok(())
            } else {
                Err(SwimmerError::Unordered { low_name, low, high_name, high, strict })
            }
        };
        order("d_lower", self.d_lower, "d_soft", self.d_soft, false)?;
        order("d_soft", self.d_soft, "d_upper", self.d_upper, true)?;
        order("d_lower", self.d_lower, "reset_gap_low", self.reset_gap_low, true)?;
        order("reset_gap_low", self.reset_gap_low, "reset_gap_high", self.reset_gap_high, false)?;
        order("reset_gap_high", self.reset_gap_high, "d_upper", self.d_upper, true)?;
        if !(0.0..=1.0).contains(&self.reset_start_share) {
            return Err(SwimmerError::OutOfRange { name: "reset_start_share", value: self.reset_start_share, low: 0.0, high: 1.0 });
        }
        if self.reset_start_share > 0.0 {
            // Only resets with a share take the start gap: other tasks need not scale it.
            order("d_lower", self.d_lower, "reset_start_gap", self.reset_start_gap, true)?;
            order("reset_start_gap", self.reset_start_gap, "d_upper", self.d_upper, true)?;
        }
        if self.max_steps == 0 {
            return Err(SwimmerError::CountOutOfRange { name: "max_steps", value: 0, low: 1, high: u64::MAX, hint: "" });
        }
        Ok(())
    }

    /// Checks the task against the swimmers' length scale: no random reset overlaps spheres,
    /// and the gap bounds stay within [`MAX_GAP_RADII`].
    pub fn validate_with(&self, swimmer: &SwimmerParams) -> Result<(), SwimmerError> {
        self.validate()?;
        // Every random reset must be a valid chain: no gap below two radii.
        let min = 2.0 * swimmer.radius;
        if self.reset_gap_low < min {
            return Err(SwimmerError::Overlap { what: "reset_gap_low", distance: self.reset_gap_low, min });
        }
        if self.reset_start_share > 0.0 && self.reset_start_gap < min {
            return Err(SwimmerError::Overlap { what: "reset_start_gap", distance: self.reset_start_gap, min });
        }
        let max = MAX_GAP_RADII * swimmer.radius;
        if !(self.d_upper <= max) {
            return Err(SwimmerError::OutOfRange { name: "d_upper", value: self.d_upper, low: self.d_soft, high: max });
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
    pub fn new(swimmer: SwimmerParams, params: TaskParams, n: usize, seed: u64, stream: u64) -> Result<Self, SwimmerError> {
        swimmer.validate()?;
        params.validate_with(&swimmer)?;
        check_swimmer_count(n)?;
        let gaps = try_vec(n - 1, 0.5 * (params.reset_gap_low + params.reset_gap_high), "a task's gaps")?;
        let arms = try_vec(n, [true, true], "a task's arms")?;
        let chain = Chain::new(swimmer, &gaps, &arms)?;
        let mut task = Self {
            chain,
            params,
            rng: ChaCha8Rng::seed_from_u64(seed),
            stream,
            steps: 0,
            over: false,
            displacement: try_vec(n, 0.0, "a task's displacements")?,
            gaps,
            arms,
        };
        task.reset(Some(seed), None, None)?;
        Ok(task)
    }

    /// Starts a new episode. `seed` re-seeds the generator (else it continues). Gaps and arm
    /// states not given are drawn: arms extended with probability 1/2 each (swimmer 0 arm 1,
    /// arm 2, swimmer 1 ...), then gaps uniform in the reset range, in that order; then, when
    /// `reset_start_share` > 0, one more draw makes the reset the evaluation start (every arm
    /// extended, every gap `reset_start_gap`) with that probability (with a share of 0 the
    /// stream is the same as without the setting).
    pub fn reset(&mut self, seed: Option<u64>, gaps: Option<&[f64]>, extended: Option<&[[bool; 2]]>) -> Result<(), SwimmerError> {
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
        let share = self.params.reset_start_share;
        if share > 0.0 && self.rng.random_bool(share) {
            self.arms.fill([true, true]);
            self.gaps.fill(self.params.reset_start_gap);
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
                return Err(SwimmerError::GapOutOfRange { index, value, low: self.params.d_lower, high: self.params.d_upper });
            }
        }
        Ok(())
    }

    /// One step of the task for the swimmers' action codes.
    pub fn step(&mut self, actions: &[i64]) -> Result<Outcome, SwimmerError> {
        if self.over {
            return Err(SwimmerError::EpisodeOver);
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
        self.steps = self.steps.saturating_add(1);
        out.truncated = !out.terminated && self.steps >= self.params.max_steps;
        self.over = out.terminated || out.truncated;
        Ok(out)
    }

    /// Writes the per-swimmer observations (`N x obs_dim`, the fields of
    /// [`Sensing::fields`] in order) and the joint state (`state_dim(N)`). Arm states are 1
    /// (extended) or 0; gaps are scaled by [`TaskParams::normalize_gap`]; a swimmer without a
    /// neighbour behind or ahead sees 1 there, as if that neighbour were at `d_upper`, 0 for
    /// that neighbour's arms and 0 for its presence (so does a swimmer that
    /// [`Sensing::behind`] keeps from sensing the one behind).
    pub fn observe(&self, agent_obs: &mut [f32], state: &mut [f32]) {
        let n = self.chain.n_swimmers();
        let sensing = self.params.sensing;
        let dim = sensing.obs_dim();
        let arms = |k: usize| self.chain.arms(k).map(|a| a as u8 as f32);
        for k in 0..n {
            let ahead = k + 1 < n;
            let behind = k > 0 && sensing.behind.senses(ahead);
            let gap_behind = if behind { self.params.normalize_gap(self.chain.gap(k - 1)) } else { 1.0 };
            let gap_ahead = if ahead { self.params.normalize_gap(self.chain.gap(k)) } else { 1.0 };
            let o = &mut agent_obs[k * dim..(k + 1) * dim];
            let own = arms(k);
            o[..4].copy_from_slice(&[own[0], own[1], gap_behind as f32, gap_ahead as f32]);
            let mut c = 4;
            if sensing.neighbour_arms {
                let none = [0.0; 2];
                o[c..c + 2].copy_from_slice(&if behind { arms(k - 1) } else { none });
                o[c + 2..c + 4].copy_from_slice(&if ahead { arms(k + 1) } else { none });
                c += 4;
            }
            if sensing.chain_ends {
                o[c] = behind as u8 as f32;
                o[c + 1] = ahead as u8 as f32;
            }
            state[2 * k..2 * k + 2].copy_from_slice(&own);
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

    /// Restores a [`Task::snapshot`] of a task with the same number of swimmers. A snapshot
    /// this task could not have reached is refused (non-finite or far-away positions, a step
    /// count past `max_steps`), and then nothing changes.
    pub fn restore(&mut self, s: &TaskSnapshot) -> Result<(), SwimmerError> {
        let n = self.chain.n_swimmers();
        if s.displacement.len() != n || s.extended.len() != n {
            return Err(SwimmerError::Length { what: "snapshot", got: s.extended.len(), expected: n });
        }
        for &value in &s.displacement {
            if !value.is_finite() {
                return Err(SwimmerError::NotFinite { name: "displacement", value });
            }
        }
        let far = MAX_POSITION_RADII * self.chain.params().radius;
        for &value in &s.rear {
            if !(value.abs() <= far) {
                return Err(SwimmerError::OutOfRange { name: "rear position", value, low: -far, high: far });
            }
        }
        if s.steps > self.params.max_steps {
            let max = self.params.max_steps;
            return Err(SwimmerError::CountOutOfRange { name: "steps", value: s.steps, low: 0, high: max, hint: " (max_steps)" });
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

    /// The motion of the episode so far, without the generator: what a batch step saves to put
    /// back if another system of the batch fails (writes `rear`, `extended` and
    /// `displacement`, N each; returns the step count and whether the episode is over).
    pub fn save_motion(&self, rear: &mut [f64], extended: &mut [[bool; 2]], displacement: &mut [f64]) -> (u64, bool) {
        rear.copy_from_slice(self.chain.rear_positions());
        for (k, e) in extended.iter_mut().enumerate() {
            *e = self.chain.arms(k);
        }
        displacement.copy_from_slice(&self.displacement);
        (self.steps, self.over)
    }

    /// Puts back what [`Task::save_motion`] saved of this task.
    pub fn restore_motion(
        &mut self,
        rear: &[f64],
        extended: &[[bool; 2]],
        displacement: &[f64],
        steps: u64,
        over: bool,
    ) -> Result<(), SwimmerError> {
        self.chain.set_positions(rear, extended)?;
        self.displacement.copy_from_slice(displacement);
        self.steps = steps;
        self.over = over;
        Ok(())
    }

    /// The stream of the generator (within its seed).
    pub fn stream(&self) -> u64 {
        self.stream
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
