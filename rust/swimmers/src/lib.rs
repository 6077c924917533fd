//! Physics and task core for Najafi-Golestanian three-sphere swimmers in Stokes flow.
//!
//! N colinear swimmers (swimmer 0 at the back, swimming towards +x) interact through the
//! Oseen tensor (or, optionally, Rotne-Prager-Yamakawa). Each learning step every swimmer
//! idles or toggles one arm; [`Chain::step`] integrates the sphere positions over the step.
//! [`mobility3d`] assembles the general 3-D mobility over arbitrary sphere positions with
//! glam; the tests use it to check the fast colinear path. No Python here: the binding crate
//! wraps this one.
#![warn(missing_docs)]
// `!(a >= b)` is true when either is NaN: the checks of this crate refuse NaN with it.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Numeric loops index several arrays by the same swimmer, arm or stage.
#![allow(clippy::needless_range_loop)]

pub mod batch;
mod chain;
mod collocation;
mod error;
mod integrate;
pub mod joint;
mod linalg;
pub mod mobility3d;
mod params;
pub mod settings;
mod table;
mod task;

pub use chain::{chain_bytes, Chain, Evaluation};
pub use collocation::MAX_COLLOCATED_SWIMMERS;
pub use error::SwimmerError;
pub use joint::{check_action, IDLE, TOGGLE_ARM_1, TOGGLE_ARM_2};
pub use params::{Integrator, Mobility, SwimmerParams, MAX_SUBSTEPS, MAX_SWIMMERS, RADIUS_RANGE};
pub use table::{Lookup, StepTable};
pub use task::{
    state_dim, FieldKind, ObsField, Outcome, SenseBehind, Sensing, Task, TaskParams, TaskSnapshot, MAX_GAP_RADII, MAX_POSITION_RADII,
};
