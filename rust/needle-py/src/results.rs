//! Typed results of the long core calls, as numpy arrays on demand.

use crate::convert::matrices_to_py;
use needle_core::linearize::{Linearization as CoreLinearization, N_U, N_X};
use needle_core::montecarlo::RunTable;
use needle_core::observation::Sensor;
use needle_core::params::{N_ACTUATION, N_PERSISTENT};
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3};
use pyo3::prelude::*;

/// The linear model of one plan (model §5); stage t = 1 … T at index t − 1, times t at t.
#[pyclass(module = "needle_py._core", frozen)]
pub(crate) struct Linearization {
    inner: CoreLinearization,
}

impl From<CoreLinearization> for Linearization {
    fn from(inner: CoreLinearization) -> Self {
        Self { inner }
    }
}

#[pymethods]
#[allow(non_snake_case)]
impl Linearization {
    #[getter]
    fn sensor(&self) -> &'static str {
        match self.inner.sensor {
            Sensor::Tissue => "tissue",
            Sensor::World => "world",
        }
    }
    /// T.
    #[getter]
    fn stages(&self) -> usize {
        self.inner.stages()
    }
    /// (T, 4, 4).
    #[getter]
    fn A<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        matrices_to_py(py, &self.inner.a, N_X, N_X)
    }
    /// (T, 4, 2).
    #[getter]
    fn B<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        matrices_to_py(py, &self.inner.b, N_X, N_U)
    }
    /// (T, 4, 2): response to the stage's (e_δ, e_κ).
    #[getter]
    fn V<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        matrices_to_py(py, &self.inner.v, N_X, N_ACTUATION)
    }
    /// (T, 4, 4): response to s_p = (ln E, ν, ln μ_f, ln F_c).
    #[getter]
    fn S<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        matrices_to_py(py, &self.inner.s, N_X, N_PERSISTENT)
    }
    /// (T+1, 4, 4): ∂x_t/∂s_p from whole rollouts.
    #[getter]
    fn Phi<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        matrices_to_py(py, &self.inner.phi, N_X, N_PERSISTENT)
    }
    /// (T+1, n_z, 4).
    #[getter]
    fn H<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        matrices_to_py(py, &self.inner.h, self.inner.sensor.dimension(), N_X)
    }
    /// (T+1, n_z, 4): Ψ − HΦ.
    #[getter]
    fn Hs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        matrices_to_py(py, &self.inner.hs, self.inner.sensor.dimension(), N_PERSISTENT)
    }
    /// (T+1, n_z, 4): ∂z_t/∂s_p from whole rollouts.
    #[getter]
    fn Psi<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        matrices_to_py(py, &self.inner.psi, self.inner.sensor.dimension(), N_PERSISTENT)
    }
    /// World sensor: (T+1, 4 + 2T, 4), ∂x_t/∂w for every noise source; None for the tissue sensor.
    #[getter]
    fn Gamma<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray3<f64>>> {
        (!self.inner.gamma.is_empty())
            .then(|| matrices_to_py(py, &self.inner.gamma, self.inner.n_sources(), N_X))
    }
    /// World sensor: (T+1, 4 + 2T, n_z), ∂z_t/∂w; None for the tissue sensor.
    #[getter]
    fn Omega<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray3<f64>>> {
        (!self.inner.omega.is_empty()).then(|| {
            matrices_to_py(
                py,
                &self.inner.omega,
                self.inner.n_sources(),
                self.inner.sensor.dimension(),
            )
        })
    }
}

/// Outcomes of a range of Monte-Carlo runs, one entry per run, of a reduced state of n_x entries
/// (4 in 2-D, 7 in 3-D).
#[pyclass(module = "needle_py._core", frozen)]
pub(crate) struct MonteCarloRuns {
    success: Vec<bool>,
    collided: Vec<bool>,
    exited: Vec<bool>,
    in_target: Vec<bool>,
    collision_obstacle: Vec<i64>,
    collision_stage: Vec<i64>,
    fell_back: Vec<bool>,
    final_deviation: Array2<f64>,
    trajectories: Array3<f64>,
}

impl MonteCarloRuns {
    pub(crate) fn new<const N: usize>(table: RunTable<N>, stages: usize) -> Self {
        let d = &table.final_deviation;
        let tr = &table.trajectories;
        Self {
            final_deviation: Array2::from_shape_fn((d.len(), N), |(i, j)| d[i][j]),
            trajectories: Array3::from_shape_fn((tr.len(), stages + 1, N), |(i, t, j)| tr[i][t][j]),
            success: table.success,
            collided: table.collided,
            exited: table.exited,
            in_target: table.in_target,
            collision_obstacle: table.collision_obstacle,
            collision_stage: table.collision_stage,
            fell_back: table.fell_back,
        }
    }
}

#[pymethods]
impl MonteCarloRuns {
    #[getter]
    fn success<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.success)
    }
    #[getter]
    fn collided<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.collided)
    }
    #[getter]
    fn exited<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.exited)
    }
    #[getter]
    fn in_target<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.in_target)
    }
    /// First obstacle hit, −1 without a collision.
    #[getter]
    fn collision_obstacle<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_slice(py, &self.collision_obstacle)
    }
    /// Stage of the first collision, −1 without one.
    #[getter]
    fn collision_stage<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_slice(py, &self.collision_stage)
    }
    /// (n, n_x): x_T − x*_T.
    #[getter]
    fn final_deviation<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.final_deviation.clone().into_pyarray(py)
    }
    /// Runs that left the condensed band and finished with full steps.
    #[getter]
    fn fell_back<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        PyArray1::from_slice(py, &self.fell_back)
    }
    /// (k, T+1, n_x): the kept runs' reduced states.
    #[getter]
    fn trajectories<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        self.trajectories.clone().into_pyarray(py)
    }
}
