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
    /// A value that must be a finite number is not.
    #[error("{name} must be a finite number, got {value}")]
    NotFinite {
        /// What the value is.
        name: &'static str,
        /// The rejected value.
        value: f64,
    },
    /// A number outside the range it must lie in.
    #[error("{name} = {value} is out of range: expected {low} <= {name} <= {high}")]
    OutOfRange {
        /// What the value is.
        name: &'static str,
        /// The rejected value.
        value: f64,
        /// Smallest allowed value.
        low: f64,
        /// Largest allowed value.
        high: f64,
    },
    /// A count (swimmers, substeps, steps) outside the range it must lie in.
    #[error("{name} = {value} is out of range: expected {low} <= {name} <= {high}{hint}")]
    CountOutOfRange {
        /// What is counted.
        name: &'static str,
        /// The rejected count.
        value: u64,
        /// Smallest allowed count.
        low: u64,
        /// Largest allowed count.
        high: u64,
        /// Why the bound is where it is, or "".
        hint: &'static str,
    },
    /// Two settings out of their order (the task's bounds and reset range).
    #[error("{low_name} = {low} must be {} {high_name} = {high}", if *strict { "smaller than" } else { "at most" })]
    Unordered {
        /// The setting that must be the smaller.
        low_name: &'static str,
        /// Its value.
        low: f64,
        /// The setting that must be the larger.
        high_name: &'static str,
        /// Its value.
        high: f64,
        /// Whether they may not be equal.
        strict: bool,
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
    /// A setting given a value of the wrong kind.
    #[error("{name} must be {expected}, got {got}")]
    WrongKind {
        /// The setting.
        name: &'static str,
        /// What it takes.
        expected: &'static str,
        /// What it was given.
        got: String,
    },
    /// A mobility name other than "oseen" or "rpy".
    #[error("unknown mobility {0:?}: expected \"oseen\" or \"rpy\"")]
    UnknownMobility(String),
    /// An integrator name other than "collocation" or "rk4".
    #[error("unknown integrator {0:?}: expected \"collocation\" or \"rk4\"")]
    UnknownIntegrator(String),
    /// A sense_behind name other than "all", "head" or "none".
    #[error("unknown sense_behind {0:?}: expected \"all\", \"head\" or \"none\"")]
    UnknownSenseBehind(String),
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
        n_actions: u64,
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
    /// Arms too long for the sphere radius (the step table's cost grows with the ratio).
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
    #[error("the episode is over (terminated or truncated): call reset before stepping")]
    EpisodeOver,
    /// An allocation the size of the request failed.
    #[error("could not allocate {bytes} bytes for {what}: not enough memory (fewer systems or swimmers)")]
    OutOfMemory {
        /// What the memory was for.
        what: &'static str,
        /// The size asked for.
        bytes: u128,
    },
}
