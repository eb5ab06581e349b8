//! Typed results of the long core calls, as numpy arrays on demand.

use crate::convert::matrices_to_py;
use needle_core::linearize::Linearization as CoreLinearization;
use needle_core::linearize3::Linearization3;
use needle_core::montecarlo::RunTable;
use needle_core::nalgebra::{DMatrix, Dim, Matrix, RawStorage};
use needle_core::observation::Sensor;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3};
use pyo3::prelude::*;

/// The linear model of one plan (model §5; §14 in 3-D); stage t = 1 … T at index t − 1, times t
/// at t. Held as dynamic matrices so that one class serves both dimensions.
#[pyclass(module = "needle_py._core", frozen)]
pub(crate) struct Linearization {
    sensor: Sensor,
    a: Vec<DMatrix<f64>>,
    b: Vec<DMatrix<f64>>,
    v: Vec<DMatrix<f64>>,
    s: Vec<DMatrix<f64>>,
    phi: Vec<DMatrix<f64>>,
    h: Vec<DMatrix<f64>>,
    hs: Vec<DMatrix<f64>>,
    psi: Vec<DMatrix<f64>>,
    gamma: Vec<DMatrix<f64>>,
    omega: Vec<DMatrix<f64>>,
}

/// Fixed-size matrices as dynamic ones.
fn dynamic<R: Dim, C: Dim, S: RawStorage<f64, R, C>>(ms: &[Matrix<f64, R, C, S>]) -> Vec<DMatrix<f64>> {
    ms.iter()
        .map(|m| DMatrix::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)]))
        .collect()
}

impl From<CoreLinearization> for Linearization {
    fn from(l: CoreLinearization) -> Self {
        Self {
            sensor: l.sensor,
            a: dynamic(&l.a),
            b: dynamic(&l.b),
            v: dynamic(&l.v),
            s: dynamic(&l.s),
            phi: dynamic(&l.phi),
            h: l.h,
            hs: l.hs,
            psi: l.psi,
            gamma: l.gamma,
            omega: l.omega,
        }
    }
}

impl From<Linearization3> for Linearization {
    fn from(l: Linearization3) -> Self {
        Self {
            sensor: l.sensor,
            a: l.a,
            b: l.b,
            v: l.v,
            s: l.s,
            phi: l.phi,
            h: l.h,
            hs: l.hs,
            psi: l.psi,
            gamma: l.gamma,
            omega: l.omega,
        }
    }
}

/// A (T, rows, cols) array of equally shaped matrices.
fn stacked<'py>(py: Python<'py>, ms: &[DMatrix<f64>]) -> Bound<'py, PyArray3<f64>> {
    let (r, c) = ms.first().map_or((0, 0), |m| m.shape());
    matrices_to_py(py, ms, r, c)
}

#[pymethods]
#[allow(non_snake_case)]
impl Linearization {
    #[getter]
    fn sensor(&self) -> &'static str {
        match self.sensor {
            Sensor::Tissue => "tissue",
            Sensor::World => "world",
        }
    }
    /// T.
    #[getter]
    fn stages(&self) -> usize {
        self.a.len()
    }
    /// (T, n_x, n_x).
    #[getter]
    fn A<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        stacked(py, &self.a)
    }
    /// (T, n_x, n_u).
    #[getter]
    fn B<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        stacked(py, &self.b)
    }
    /// (T, n_x, n_a): response to the stage's actuation errors.
    #[getter]
    fn V<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        stacked(py, &self.v)
    }
    /// (T, n_x, 4): response to s_p = (ln E, ν, ln μ_f, ln F_c).
    #[getter]
    fn S<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        stacked(py, &self.s)
    }
    /// (T+1, n_x, 4): ∂x_t/∂s_p from whole rollouts.
    #[getter]
    fn Phi<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        stacked(py, &self.phi)
    }
    /// (T+1, n_z, n_x).
    #[getter]
    fn H<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        stacked(py, &self.h)
    }
    /// (T+1, n_z, 4): Ψ − HΦ.
    #[getter]
    fn Hs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        stacked(py, &self.hs)
    }
    /// (T+1, n_z, 4): ∂z_t/∂s_p from whole rollouts.
    #[getter]
    fn Psi<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f64>> {
        stacked(py, &self.psi)
    }
    /// World sensor: (T+1, n_x + n_a T, n_x), ∂x_t/∂w for every noise source; None for the tissue
    /// sensor.
    #[getter]
    fn Gamma<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray3<f64>>> {
        (!self.gamma.is_empty()).then(|| stacked(py, &self.gamma))
    }
    /// World sensor: (T+1, n_x + n_a T, n_z), ∂z_t/∂w; None for the tissue sensor.
    #[getter]
    fn Omega<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray3<f64>>> {
        (!self.omega.is_empty()).then(|| stacked(py, &self.omega))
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
