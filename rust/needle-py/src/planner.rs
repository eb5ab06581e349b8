//! `_core.TreeSearch` / `_core.TreeSearch3`: the planner's search (needle-core `planner`,
//! `planner3`), resumable, GIL released.

use crate::condensed::{PlannerBand, PlannerBand3};
use crate::convert::rows_to_py;
use crate::errors::to_py;
use crate::simulator::Simulator;
use crate::simulator3::Simulator3;
use needle_core::planner::SearchSettings;
use numpy::PyArray2;
use pyo3::prelude::*;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// A search's Python class: `TreeSearch` in the plane, `TreeSearch3` in space; the constructor
/// given, the rest shared.
macro_rules! search_class {
    ($name:ident, $core:ty, $what:literal, { $($new:tt)* }) => {
        #[pyclass(module = "needle_py._core", frozen)]
        pub(crate) struct $name {
            inner: Mutex<$core>,
        }

        #[pymethods]
        impl $name {
            $($new)*

            #[doc = concat!("Iterates until a plan (its controls ", $what, "), `max_iterations` iterations in all, or `seconds` from now. GIL released.")]
            #[allow(clippy::type_complexity)]
            fn run<'py>(
                &self,
                py: Python<'py>,
                max_iterations: u64,
                seconds: f64,
            ) -> PyResult<Option<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>)>> {
                let deadline = deadline_in(seconds)?;
                let found = py
                    .detach(|| self.lock().run(max_iterations, deadline))
                    .map_err(to_py)?;
                Ok(found.map(|plan| (rows_to_py(py, &plan.controls), rows_to_py(py, &plan.path))))
            }

            /// The next iteration starts a fresh tree.
            fn new_tree(&self) {
                self.lock().new_tree();
            }

            /// Iterations attempted so far.
            #[getter]
            fn iterations(&self) -> u64 {
                self.lock().iterations()
            }

            /// Trees grown so far.
            #[getter]
            fn trees(&self) -> u64 {
                self.lock().trees()
            }

            /// Simulator steps taken so far.
            #[getter]
            fn steps(&self) -> u64 {
                self.lock().steps()
            }

            /// Nodes in all trees grown so far.
            #[getter]
            fn tree_size(&self) -> u64 {
                self.lock().tree_size()
            }
        }

        impl $name {
            fn lock(&self) -> std::sync::MutexGuard<'_, $core> {
                self.inner.lock().unwrap_or_else(|e| e.into_inner())
            }
        }
    };
}

/// The instant `seconds` from now, `seconds` checked.
fn deadline_in(seconds: f64) -> PyResult<Instant> {
    if !(seconds >= 0.0 && seconds.is_finite()) {
        return Err(crate::errors::value_error(
            "seconds",
            format!("must be a finite number >= 0, got {seconds}"),
        ));
    }
    Ok(Instant::now() + Duration::from_secs_f64(seconds))
}

search_class!(
    TreeSearch,
    needle_core::planner::TreeSearch,
    "(T, 2) and nominal tip path (T+1, 2)",
    {
        #[new]
        #[pyo3(signature = (simulator, seed, *, n_controls, goal_bias, n_candidates, max_tree_iterations, insertion_range, max_command, max_stages, band=None))]
        #[allow(clippy::too_many_arguments)]
        fn new(
            simulator: PyRef<'_, Simulator>,
            seed: u64,
            n_controls: usize,
            goal_bias: f64,
            n_candidates: usize,
            max_tree_iterations: u64,
            insertion_range: [f64; 2],
            max_command: f64,
            max_stages: usize,
            band: Option<PyRef<'_, PlannerBand>>,
        ) -> PyResult<Self> {
            let settings = SearchSettings {
                n_controls,
                goal_bias,
                n_candidates,
                max_tree_iterations,
                insertion_range,
                max_command,
                max_stages,
            };
            let band = band.map(|b| b.inner.clone());
            let inner = needle_core::planner::TreeSearch::new(simulator.core().clone(), band, settings, seed)
                .map_err(to_py)?;
            Ok(Self {
                inner: Mutex::new(inner),
            })
        }
    }
);

search_class!(
    TreeSearch3,
    needle_core::planner3::TreeSearch3,
    "(T, 3) as (δ, c1, c2) and nominal tip path (T+1, 3)",
    {
        /// The 3-D search, on a growing `band` or with full steps; the same settings as
        /// `TreeSearch`, `max_command` the radius of the disc |c| the plans use.
        #[new]
        #[pyo3(signature = (simulator, seed, *, n_controls, goal_bias, n_candidates, max_tree_iterations, insertion_range, max_command, max_stages, band=None))]
        #[allow(clippy::too_many_arguments)]
        fn new(
            simulator: PyRef<'_, Simulator3>,
            seed: u64,
            n_controls: usize,
            goal_bias: f64,
            n_candidates: usize,
            max_tree_iterations: u64,
            insertion_range: [f64; 2],
            max_command: f64,
            max_stages: usize,
            band: Option<PyRef<'_, PlannerBand3>>,
        ) -> PyResult<Self> {
            let settings = SearchSettings {
                n_controls,
                goal_bias,
                n_candidates,
                max_tree_iterations,
                insertion_range,
                max_command,
                max_stages,
            };
            let band = band.map(|b| b.inner.clone());
            let inner =
                needle_core::planner3::TreeSearch3::new(simulator.core().clone(), band, settings, seed)
                    .map_err(to_py)?;
            Ok(Self {
                inner: Mutex::new(inner),
            })
        }
    }
);

/// Distances (k,) and curvatures (k,), as numpy arrays.
type ReachArrays<'py> = (Bound<'py, numpy::PyArray1<f64>>, Bound<'py, numpy::PyArray1<f64>>);

/// Distance and curvature of the arc from tips at `positions` (k, 2) with `headings` (k,) through
/// `sample` (2,) (needle-core `planner::reachability`).
#[pyfunction]
pub(crate) fn reachability<'py>(
    py: Python<'py>,
    positions: numpy::PyReadonlyArray2<'py, f64>,
    headings: numpy::PyReadonlyArray1<'py, f64>,
    sample: [f64; 2],
) -> PyResult<ReachArrays<'py>> {
    let positions = crate::convert::points_of("positions", &positions)?;
    let headings = headings.as_slice()?;
    if headings.len() != positions.len() {
        return Err(crate::errors::value_error(
            "headings",
            format!("expected {} headings, got {}", positions.len(), headings.len()),
        ));
    }
    let (d, k): (Vec<f64>, Vec<f64>) = positions
        .iter()
        .zip(headings)
        .map(|(&p, &h)| needle_core::planner::reachability(p, h, sample))
        .unzip();
    Ok((numpy::PyArray1::from_vec(py, d), numpy::PyArray1::from_vec(py, k)))
}
