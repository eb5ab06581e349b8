//! needle-core: a finite-element tissue simulator coupled with a steerable bevel-tip needle.
//! Pure Rust; the Python bindings live in the `needle-py` crate. See DESIGN.md for the model.

pub mod collision;
pub mod convexify;
pub mod error;
pub mod fem;
pub mod linearize;
pub mod mesh;
pub mod montecarlo;
pub mod needle;
pub mod sim;

pub use error::{CoreError, Result};
pub use sim::{MaterialPoint, NeedleConfig, Parameters, SceneConfig, Simulator, State, StepInfo, PARAMETER_NAMES};
