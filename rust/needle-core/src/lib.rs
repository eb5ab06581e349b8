//! needle-core: a finite-element tissue simulator coupled with a steerable bevel-tip needle.
//! Pure Rust; the Python bindings live in the `needle-py` crate. See docs/model.md for the model (cited as "model §N").
//!
//! A file per concept, and the modules import in one direction only:
//!
//! ```text
//! mesh, tet, fem → fem3 → tissue, kernel, loads → solver (the TissueSolver trait) → sim → condensed, growing
//!   → linearize, montecarlo, planner
//! tet, fem3, surface, needle3 → tissue3 → kernel3, loads3 → solver → state3 → sim3 → planner3,
//!   montecarlo3 → linearize3
//! ```
//!
//! `mesh`, `fem` (the triangulation, and the elasticity operator of any P1 mesh: plane strain for
//! triangles); `tet`, `fem3` (the tetrahedral mesh and its 3-D elasticity, model §13); `tissue` (the two together,
//! and what is read of a displacement field), `kernel` and `loads` (functions of the tissue);
//! `solver` (how a trajectory solves for its increments, and the full solve); `sim` (the step),
//! with `perturbation` and `observation`; `condensed` (a plan's band) and `growing` (the planner's
//! band), the condensed solvers; `linearize`, `montecarlo` (work along a plan) and `planner` (the
//! search). Beside them: `params`, `scene` (inputs), `state` (the full state, its outcome and
//! codec), `needle` (the arc), `collision`, `convexify` (geometry).
//!
//! The 3-D simulator (model §14) has its own tissue, kernel, loads, state and step (`tissue3`,
//! `kernel3`, `loads3`, `state3`, `sim3`), the tip in SO(3) (`needle3`) and closed material
//! surfaces for its obstacles and target (`surface`, parry3d); it shares the elasticity operator,
//! the load vector and the [`TissueSolver`] seam with the 2-D one, and the planner's search
//! (`planner3`: the 3-D simulator as a `planner::SearchSpace`).

pub mod collision;
pub mod condensed;
pub mod convexify;
pub mod error;
pub mod fem;
pub mod fem3;
pub mod growing;
pub mod kernel;
pub mod kernel3;
pub mod linearize;
pub mod linearize3;
pub mod loads;
pub mod loads3;
pub mod mesh;
pub mod montecarlo;
pub mod montecarlo3;
pub mod needle;
pub mod needle3;
pub mod observation;
pub mod params;
pub mod perturbation;
pub mod perturbation3;
pub mod planner;
pub mod planner3;
pub mod scene;
pub mod sim;
pub mod sim3;
pub mod solver;
pub mod state;
pub mod state3;
pub mod surface;
pub mod tet;
pub mod tissue;
pub mod tissue3;

pub use error::{CoreError, Result};
pub use mesh::{MAX_NODES, MAX_TRIANGLES};
pub use tet::MAX_TETRAHEDRA;

/// Most worker threads a caller may ask for (`needle-plan --jobs`): the work is CPU-bound, so
/// more threads than cores only cost memory, and thousands make the machine unusable.
pub const MAX_THREADS: usize = 256;
pub use linearize::FD_STEPS;
/// The matrix types of the core's results.
pub use nalgebra;
pub use params::{
    Parameters, Uncertainty, ACTUATION_NAMES, PARAMETER_NAMES, PERSISTENT_NAMES, UNCERTAINTY_NAMES,
};
pub use scene::{NeedleConfig, SceneConfig};
pub use sim::{Simulator, Trajectory};
pub use solver::{FullSolver, TissueSolver};
pub use state::{MaterialPoint, Outcome, Snapshot, State, StepInfo};
