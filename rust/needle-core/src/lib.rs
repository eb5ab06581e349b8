//! needle-core: a finite-element tissue simulator coupled with a steerable bevel-tip needle.
//! Pure Rust; the Python bindings live in the `needle-py` crate. See docs/model.md for the model (cited as "model §N").
//!
//! A file per concept: `mesh`, `fem` (tissue); `params`, `scene` (inputs); `state` (the full state,
//! its outcome and codec); `sim` (the step), `kernel`, `loads`, `perturbation`, `observation`;
//! `collision`, `convexify` (geometry); `linearize`, `montecarlo` (work along a plan); `growing`,
//! `planner` (the planner's band and search).

pub mod collision;
pub mod condensed;
pub mod convexify;
pub mod error;
pub mod fem;
pub mod growing;
pub mod kernel;
pub mod linearize;
pub mod loads;
pub mod mesh;
pub mod montecarlo;
pub mod needle;
pub mod observation;
pub mod params;
pub mod perturbation;
pub mod planner;
pub mod scene;
pub mod sim;
pub mod state;

pub use error::{CoreError, Result};
pub use mesh::{MAX_NODES, MAX_TRIANGLES};

/// Most worker threads a caller may ask for (`needle-plan --jobs`): the work is CPU-bound, so
/// more threads than cores only cost memory, and thousands make the machine unusable.
pub const MAX_THREADS: usize = 256;
/// The matrix types of the core's results.
pub use nalgebra;
pub use params::{
    Parameters, Uncertainty, ACTUATION_NAMES, PARAMETER_NAMES, PERSISTENT_NAMES, UNCERTAINTY_NAMES,
};
pub use scene::{NeedleConfig, SceneConfig};
pub use sim::Simulator;
pub use state::{MaterialPoint, Outcome, Snapshot, State, StepInfo};
