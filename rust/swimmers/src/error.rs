//! Typed errors of the core; every message carries the offending value.

use thiserror::Error;

/// Everything that can go wrong when building or stepping swimmers or the task.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SwimmerError {
    /// A length, radius or viscosity that must be a positive finite number is not.
    #[error("{name} must be a positive finite number, got {value}")]
    NonPositive {
        /// Parameter name.
        name: &'static str,
        /// The rejected value.
        value: f64,
    },
    /// The contracted arm is not shorter than the extended arm.
    #[error("arm_contracted ({contracted}) must be smaller than arm_extended ({extended})")]
    ContractedNotShorter {
        /// Contracted length.
        contracted: f64,
        /// Extended length.
        extended: f64,
    },
    /// Two spheres would overlap (centre distance below two radii).
    #[error("{what} = {distance} makes spheres overlap: expected a centre distance >= {min}")]
    Overlap {
        /// What length is too short.
        what: &'static str,
        /// The rejected centre distance.
        distance: f64,
        /// The smallest allowed distance.
        min: f64,
    },
    /// A gap that is not a finite number.
    #[error("gap {index} is {value}: expected a finite number")]
    NonFiniteGap {
        /// Index of the gap (0 is between swimmer 0 and swimmer 1).
        index: usize,
        /// The rejected value.
        value: f64,
    },
    /// Integrator substeps outside 1..=2^20.
    #[error("substeps must be in 1..=1048576, got {0}")]
    BadSubsteps(usize),
    /// A mobility name other than "oseen" or "rpy".
    #[error("unknown mobility {0:?}: expected \"oseen\" or \"rpy\"")]
    UnknownMobility(String),
    /// An integrator name other than "collocation" or "rk4".
    #[error("unknown integrator {0:?}: expected \"collocation\" or \"rk4\"")]
    UnknownIntegrator(String),
    /// Zero swimmers.
    #[error("n_swimmers must be >= 1, got {0}")]
    NoSwimmers(usize),
    /// An action code other than 0 (idle), 1 (toggle arm 1), 2 (toggle arm 2).
    #[error("action {value} for swimmer {swimmer} is not a valid action: expected 0 (idle), 1 (toggle arm 1) or 2 (toggle arm 2)")]
    UnknownAction {
        /// Which swimmer.
        swimmer: usize,
        /// The rejected code.
        value: i64,
    },
    /// A joint action index outside `0..3^N - 1`.
    #[error("joint action {value} is out of range: expected 0 <= a < {n_actions}")]
    UnknownJointAction {
        /// The rejected index.
        value: i64,
        /// The number of joint actions.
        n_actions: usize,
    },
    /// A slice of the wrong length.
    #[error("{what} has length {got}, expected {expected}")]
    Length {
        /// What was passed.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length expected.
        expected: usize,
    },
    /// The linear system for the arm tensions is not positive definite (spheres too close).
    #[error("the mobility matrix is not positive definite (pivot {pivot} at arm {arm}); spheres are too close")]
    Singular {
        /// Arm index at which the Cholesky factorisation failed.
        arm: usize,
        /// The non-positive pivot.
        pivot: f64,
    },
    /// Spheres of neighbouring swimmers touched during a step: the point-force model has no
    /// meaning past contact, so the step is refused and the chain left as it was.
    #[error("spheres touched during the step: gap {gap}, {start} at the start of the step, fell below 2 R = {min}")]
    Contact {
        /// Index of the gap that closed.
        gap: usize,
        /// That gap at the start of the step.
        start: f64,
        /// Two radii.
        min: f64,
    },
    /// Arms too long for the sphere radius (the step table's cost grows as 1 / radius).
    #[error("arm_extended = {arm} is {ratio} radii (radius = {radius}): expected at most {max} radii{hint}")]
    ArmPerRadius {
        /// The extended arm length.
        arm: f64,
        /// The radius.
        radius: f64,
        /// Their ratio.
        ratio: f64,
        /// The largest ratio allowed.
        max: f64,
        /// What allows a larger one.
        hint: &'static str,
    },
    /// Inconsistent task bounds or penalties.
    #[error("invalid task parameters: {0}")]
    Task(String),
    /// An initial gap outside the open interval allowed by the task.
    #[error("initial gap {index} is {value}: expected {low} < gap < {high}")]
    GapOutOfRange {
        /// Index of the gap.
        index: usize,
        /// The rejected value.
        value: f64,
        /// Exclusive lower bound.
        low: f64,
        /// Exclusive upper bound.
        high: f64,
    },
    /// Stepping an episode that has terminated or been truncated.
    #[error("episode of system {0} is over (terminated or truncated): call reset before stepping")]
    EpisodeOver(usize),
}
