//! `_core.Simulator`: the core simulator behind numpy arrays. Converts, releases the GIL, maps
//! errors; the work is the core's.

use crate::condensed::{Band, PlannerBand};
use crate::convert::{field_to_py, fixed, parameter_rows, points_of, points_to_py, Wrap};
use crate::errors::to_py;
use crate::results::{Linearization, MonteCarloRuns};
use crate::state::State;
use needle_core::condensed::CondensedSolver;
use needle_core::linearize::{linearize, Steps};
use needle_core::mesh::Mesh;
use needle_core::montecarlo::{
    draw_run, draw_size, monte_carlo, monte_carlo_on_normals, normals_of_runs, ClosedLoopPlan, Controller,
    NoiseMode, RunRange,
};
use needle_core::observation::Sensor;
use needle_core::{Parameters, SceneConfig, Trajectory, PARAMETER_NAMES};
use numpy::ndarray::Array2;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use std::borrow::Cow;
use std::sync::Arc;

/// The coupled tissue–needle simulator of one scene.
#[pyclass(module = "needle_py._core", frozen)]
pub(crate) struct Simulator {
    inner: Arc<needle_core::Simulator>,
}

impl Simulator {
    pub(crate) fn core(&self) -> &Arc<needle_core::Simulator> {
        &self.inner
    }

    fn params(&self, s: Option<PyReadonlyArray1<'_, f64>>) -> PyResult<Parameters> {
        match s {
            None => Ok(self.inner.config().nominal),
            Some(a) => Parameters::from_slice(a.as_slice()?).map_err(to_py),
        }
    }

    /// The state with its field exact everywhere (a planner's partial state rebuilt with one
    /// solve), checked against this simulator.
    fn checked<'a>(&self, state: &'a State) -> PyResult<Cow<'a, needle_core::State>> {
        let y = self.inner.exact_state(state.core()).map_err(to_py)?;
        self.inner.check_state(&y).map_err(to_py)?;
        Ok(y)
    }
}

/// A closed-loop plan's arrays, converted once: x* (T+1, 4), z* (T+1, n_z), u* (T, 2) and the
/// controller (L, K, A, B, H).
struct PlanInputs {
    x_nominal: Vec<[f64; 4]>,
    z_nominal: Vec<Vec<f64>>,
    controls: Vec<[f64; 2]>,
    controller: Controller,
}

impl PlanInputs {
    fn new(
        x_nominal: &PyReadonlyArray2<'_, f64>,
        z_nominal: &PyReadonlyArray2<'_, f64>,
        controls: &PyReadonlyArray2<'_, f64>,
        [l, k, a, b, h]: [&PyReadonlyArray3<'_, f64>; 5],
    ) -> PyResult<Self> {
        if x_nominal.shape()[1] != 4 {
            return Err(crate::errors::value_error("x_nominal", "expected shape (T+1, 4)"));
        }
        Ok(PlanInputs {
            x_nominal: x_nominal
                .as_array()
                .rows()
                .into_iter()
                .map(|r| [r[0], r[1], r[2], r[3]])
                .collect(),
            z_nominal: z_nominal
                .as_array()
                .rows()
                .into_iter()
                .map(|r| r.to_vec())
                .collect(),
            controls: points_of("controls", controls)?,
            controller: Controller {
                n: a.shape()[1],
                p: h.shape()[1],
                l: flat(l),
                k: flat(k),
                a: flat(a),
                b: flat(b),
                h: flat(h),
            },
        })
    }

    fn plan<'a>(
        &'a self,
        start: &'a needle_core::State,
        sensor: Sensor,
        band: Option<&'a needle_core::condensed::Band>,
    ) -> ClosedLoopPlan<'a> {
        ClosedLoopPlan {
            start,
            x_nominal: &self.x_nominal,
            z_nominal: &self.z_nominal,
            controls: &self.controls,
            controller: &self.controller,
            sensor,
            band,
        }
    }
}

/// Row-major copy of a (T, r, c) array.
fn flat(a: &PyReadonlyArray3<'_, f64>) -> Vec<f64> {
    a.as_array().iter().copied().collect()
}

#[pymethods]
impl Simulator {
    /// `scene`: a `needle_py.Scene` or its `to_dict()`; `mesh`: (nodes, triangles) to use instead
    /// of meshing the tissue polygon.
    #[new]
    #[pyo3(signature = (scene, *, rigid=false, mesh=None))]
    fn new(
        py: Python<'_>,
        scene: Wrap<SceneConfig>,
        rigid: bool,
        mesh: Option<Wrap<Mesh>>,
    ) -> PyResult<Self> {
        let inner = py
            .detach(|| needle_core::Simulator::with_mesh(scene.0, mesh.map(|m| m.0), rigid))
            .map_err(to_py)?;
        Ok(Self {
            inner: Arc::new(inner),
        })
    }

    /// Reference node positions (n, 2), mm.
    #[getter]
    fn nodes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_to_py(py, &self.inner.mesh().nodes)
    }
    /// Triangles (m, 3), counter-clockwise node indices.
    #[getter]
    fn triangles<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let t = &self.inner.mesh().triangles;
        Array2::from_shape_fn((t.len(), 3), |(i, j)| t[i][j] as i64).into_pyarray(py)
    }
    /// Indices of the fixed (Dirichlet) nodes.
    #[getter]
    fn fixed_nodes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_vec(py, self.inner.fixed_nodes().iter().map(|&i| i as i64).collect())
    }
    #[getter]
    fn rigid(&self) -> bool {
        self.inner.is_rigid()
    }
    /// Fingerprint of the whole scene, the mesh and the mode; states carry it.
    #[getter]
    fn id(&self) -> u64 {
        self.inner.id()
    }
    #[getter]
    fn parameter_names(&self) -> Vec<&'static str> {
        PARAMETER_NAMES.to_vec()
    }
    #[getter]
    fn nominal<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.config().nominal.to_array())
    }

    fn initial_state(&self) -> State {
        self.inner.snapshot(self.inner.initial_state(), None).into()
    }

    /// One stage from `state` with control u = (δ, c) and parameters s (6,), None for nominal.
    #[pyo3(signature = (state, u, s=None))]
    fn step(
        &self,
        py: Python<'_>,
        state: &State,
        u: PyReadonlyArray1<'_, f64>,
        s: Option<PyReadonlyArray1<'_, f64>>,
    ) -> PyResult<State> {
        let s = self.params(s)?;
        let u = fixed::<2>("u", u.as_slice()?)?;
        let sim = &self.inner;
        let y0 = self.checked(state)?;
        let (y, info) = py.detach(|| sim.step(&y0, u, &s)).map_err(to_py)?;
        Ok(sim.snapshot(y, Some(info)).into())
    }

    /// Runs controls (T, 2) from `state` with parameters (1, 6) for all stages or (T, 6) per stage;
    /// returns the T + 1 states, `state` itself first.
    #[pyo3(signature = (state, controls, s=None))]
    fn rollout(
        &self,
        py: Python<'_>,
        state: &State,
        controls: PyReadonlyArray2<'_, f64>,
        s: Option<PyReadonlyArray2<'_, f64>>,
    ) -> PyResult<Vec<State>> {
        let controls = points_of("controls", &controls)?;
        let schedule = match s {
            None => vec![self.inner.config().nominal],
            Some(a) => parameter_rows(&a)?,
        };
        let sim = &self.inner;
        let y0 = self.checked(state)?;
        let snaps = py
            .detach(|| sim.rollout_snapshots(&y0, &controls, &schedule))
            .map_err(to_py)?;
        // The start as given (with the step that made it), not rebuilt from its core state.
        let after = snaps.into_iter().skip(1).map(State::from);
        Ok(std::iter::once(state.clone()).chain(after).collect())
    }

    /// The reduced states (T + 1, 4), the start's first, of a rollout on a condensed band, and
    /// whether it fell back to full steps. GIL released.
    #[pyo3(signature = (state, controls, band, s=None))]
    fn reduced_rollout<'py>(
        &self,
        py: Python<'py>,
        state: &State,
        controls: PyReadonlyArray2<'py, f64>,
        band: PyRef<'py, Band>,
        s: Option<PyReadonlyArray2<'py, f64>>,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, bool)> {
        let controls = points_of("controls", &controls)?;
        let schedule = match s {
            None => vec![self.inner.config().nominal],
            Some(a) => parameter_rows(&a)?,
        };
        let (sim, band) = (&*self.inner, &band.inner);
        let y = self.checked(state)?;
        let (xs, fell_back) = py
            .detach(|| -> needle_core::error::Result<_> {
                let mut tissue =
                    Trajectory::new(CondensedSolver::new(Some(band), sim, y.displacements.clone())?);
                let xs = sim.reduced_rollout_in(&y, &controls, &schedule, &mut tissue)?;
                Ok((xs, tissue.fell_back()))
            })
            .map_err(to_py)?;
        let flat: Vec<f64> = xs.iter().flatten().copied().collect();
        let xs = Array2::from_shape_vec((xs.len(), 4), flat).expect("T + 1 rows of 4");
        Ok((xs.into_pyarray(py), fell_back))
    }

    /// Static displacements (n, 2) under nodal forces (n, 2) with the cached factorisation.
    #[pyo3(signature = (forces, s=None))]
    fn static_displacements<'py>(
        &self,
        py: Python<'py>,
        forces: PyReadonlyArray2<'py, f64>,
        s: Option<PyReadonlyArray1<'py, f64>>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let s = self.params(s)?;
        let f: Vec<f64> = points_of("forces", &forces)?.into_iter().flatten().collect();
        let sim = &self.inner;
        let u = py.detach(|| sim.static_displacements(&f, &s)).map_err(to_py)?;
        Ok(field_to_py(py, &u))
    }

    /// One step from `state` for each of k candidate controls (k, 2), in parallel; k states.
    /// With a planner `band` the children step on it and come out partial states (model §11).
    #[pyo3(signature = (state, controls, s=None, band=None))]
    fn expand(
        &self,
        py: Python<'_>,
        state: &State,
        controls: PyReadonlyArray2<'_, f64>,
        s: Option<PyReadonlyArray1<'_, f64>>,
        band: Option<PyRef<'_, PlannerBand>>,
    ) -> PyResult<Vec<State>> {
        let s = self.params(s)?;
        let controls = points_of("controls", &controls)?;
        let sim = &self.inner;
        let children = match band {
            Some(b) => {
                let band = b.inner.clone();
                py.detach(|| band.expand(sim, state.core(), &controls, &s))
                    .map_err(to_py)?
            }
            None => {
                let y = self.checked(state)?;
                py.detach(|| sim.expand(&y, &controls, &s)).map_err(to_py)?
            }
        };
        Ok(children.into_iter().map(State::from).collect())
    }

    /// Linearisation around a plan's T+1 states and T controls (model §5). GIL released; parallel.
    #[pyo3(signature = (states, controls, sensor, band=None))]
    fn linearize(
        &self,
        py: Python<'_>,
        states: Vec<PyRef<'_, State>>,
        controls: PyReadonlyArray2<'_, f64>,
        sensor: Wrap<Sensor>,
        band: Option<PyRef<'_, Band>>,
    ) -> PyResult<Linearization> {
        let controls = points_of("controls", &controls)?;
        let states: Vec<needle_core::State> = states
            .iter()
            .map(|st| self.checked(st).map(Cow::into_owned))
            .collect::<PyResult<_>>()?;
        let sim = &self.inner;
        let nominal = sim.config().nominal;
        let band = band.as_ref().map(|b| &b.inner);
        let lin = py
            .detach(|| {
                linearize(
                    sim,
                    &states,
                    &controls,
                    &nominal,
                    sensor.0,
                    &Steps::default(),
                    band,
                )
            })
            .map_err(to_py)?;
        Ok(Linearization::from(lin))
    }

    /// Closed-loop Monte Carlo (model §8) of a plan (start state, x* (T+1, 4), z* (T+1, n_z),
    /// u* (T, 2)) with LQR gains L (T, 2, n), Kalman gains K (T, n, n_z) and the filter's model
    /// A (T, n, n), B (T, n, 2), H (T+1, n_z, n): runs first_run .. first_run + n_runs of the
    /// streams keyed by seed, drawing from the scene's uncertainty model.
    #[pyo3(signature = (start, x_nominal, z_nominal, controls, L, K, A, B, H, *, mode, sensor, seed, first_run, n_runs, keep_trajectories, band=None))]
    #[allow(clippy::too_many_arguments, non_snake_case)]
    fn monte_carlo(
        &self,
        py: Python<'_>,
        start: &State,
        x_nominal: PyReadonlyArray2<'_, f64>,
        z_nominal: PyReadonlyArray2<'_, f64>,
        controls: PyReadonlyArray2<'_, f64>,
        L: PyReadonlyArray3<'_, f64>,
        K: PyReadonlyArray3<'_, f64>,
        A: PyReadonlyArray3<'_, f64>,
        B: PyReadonlyArray3<'_, f64>,
        H: PyReadonlyArray3<'_, f64>,
        mode: Wrap<NoiseMode>,
        sensor: Wrap<Sensor>,
        seed: u64,
        first_run: u64,
        n_runs: usize,
        keep_trajectories: u64,
        band: Option<PyRef<'_, Band>>,
    ) -> PyResult<MonteCarloRuns> {
        let inputs = PlanInputs::new(&x_nominal, &z_nominal, &controls, [&L, &K, &A, &B, &H])?;
        let start = self.checked(start)?;
        let plan = inputs.plan(&start, sensor.0, band.as_ref().map(|b| &b.inner));
        let runs = RunRange {
            seed,
            first: first_run,
            count: n_runs,
            keep_trajectories,
        };
        let sim = &self.inner;
        let table = py
            .detach(|| monte_carlo(sim, &plan, mode.0, &runs))
            .map_err(to_py)?;
        Ok(MonteCarloRuns::new(table, inputs.controls.len()))
    }

    /// The closed-loop runs of [`monte_carlo`](Self::monte_carlo) driven by chosen standard
    /// normals (n_runs, d), a row per run in the layout of `monte_carlo_normals` (d of
    /// `monte_carlo_draw_size`): row i gives the run `monte_carlo` makes from a stream whose
    /// normals are that row. Keeps the trajectories of the first `keep_trajectories` rows.
    #[pyo3(signature = (start, x_nominal, z_nominal, controls, L, K, A, B, H, *, mode, sensor, normals, keep_trajectories, band=None))]
    #[allow(clippy::too_many_arguments, non_snake_case)]
    fn monte_carlo_on_normals(
        &self,
        py: Python<'_>,
        start: &State,
        x_nominal: PyReadonlyArray2<'_, f64>,
        z_nominal: PyReadonlyArray2<'_, f64>,
        controls: PyReadonlyArray2<'_, f64>,
        L: PyReadonlyArray3<'_, f64>,
        K: PyReadonlyArray3<'_, f64>,
        A: PyReadonlyArray3<'_, f64>,
        B: PyReadonlyArray3<'_, f64>,
        H: PyReadonlyArray3<'_, f64>,
        mode: Wrap<NoiseMode>,
        sensor: Wrap<Sensor>,
        normals: PyReadonlyArray2<'_, f64>,
        keep_trajectories: usize,
        band: Option<PyRef<'_, Band>>,
    ) -> PyResult<MonteCarloRuns> {
        let inputs = PlanInputs::new(&x_nominal, &z_nominal, &controls, [&L, &K, &A, &B, &H])?;
        let size = draw_size(inputs.controls.len(), mode.0, sensor.0.dimension());
        if normals.shape()[1] != size {
            return Err(crate::errors::value_error(
                "normals",
                format!("expected shape (n_runs, {size}), got {:?}", normals.shape()),
            ));
        }
        let xi: Vec<f64> = normals.as_array().iter().copied().collect();
        let start = self.checked(start)?;
        let plan = inputs.plan(&start, sensor.0, band.as_ref().map(|b| &b.inner));
        let sim = &self.inner;
        let table = py
            .detach(|| monte_carlo_on_normals(sim, &plan, mode.0, &xi, keep_trajectories))
            .map_err(to_py)?;
        Ok(MonteCarloRuns::new(table, inputs.controls.len()))
    }

    /// The standard normals of runs first_run .. first_run + n_runs of the streams keyed by
    /// `seed`, (n_runs, d): the rows `monte_carlo` maps to its runs' draws. GIL released.
    #[pyo3(signature = (*, seed, first_run, n_runs, n_stages, mode, sensor))]
    #[allow(clippy::too_many_arguments)]
    fn monte_carlo_normals<'py>(
        &self,
        py: Python<'py>,
        seed: u64,
        first_run: u64,
        n_runs: usize,
        n_stages: usize,
        mode: Wrap<NoiseMode>,
        sensor: Wrap<Sensor>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let n_z = sensor.0.dimension();
        let size = draw_size(n_stages, mode.0, n_z);
        let flat = py.detach(|| normals_of_runs(seed, first_run, n_runs, n_stages, mode.0, n_z));
        let rows = Array2::from_shape_vec((n_runs, size), flat)
            .map_err(|e| crate::errors::value_error("n_runs", e))?;
        Ok(rows.into_pyarray(py))
    }

    /// How many standard normals one run of `n_stages` stages consumes (the `d` of
    /// `monte_carlo_normals`): 4 + 3 + T (2 + n_z), plus 4 (T − 1) per stage.
    #[staticmethod]
    fn monte_carlo_draw_size(n_stages: usize, mode: Wrap<NoiseMode>, sensor: Wrap<Sensor>) -> usize {
        draw_size(n_stages, mode.0, sensor.0.dimension())
    }

    /// The random draws of Monte-Carlo run `run` of the stream keyed by `seed` over `n_stages`
    /// stages, exactly as [`monte_carlo`] makes them: (s (T, 6) parameter values per stage,
    /// initial (3,) tip-pose error, imaging (T, n_z) noise added to each stage's observation).
    #[pyo3(signature = (*, seed, run, n_stages, mode, sensor))]
    #[allow(clippy::type_complexity)]
    fn monte_carlo_draws<'py>(
        &self,
        py: Python<'py>,
        seed: u64,
        run: u64,
        n_stages: usize,
        mode: Wrap<NoiseMode>,
        sensor: Wrap<Sensor>,
    ) -> PyResult<(
        Bound<'py, PyArray2<f64>>,
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray2<f64>>,
    )> {
        let config = self.inner.config();
        let n_z = sensor.0.dimension();
        let d = draw_run(
            &config.nominal,
            &config.uncertainty,
            seed,
            run,
            n_stages,
            mode.0,
            n_z,
        );
        let s = Array2::from_shape_fn((n_stages, 6), |(t, j)| d.parameters[t].to_array()[j]);
        let imaging = Array2::from_shape_fn((n_stages, n_z), |(t, j)| d.imaging[t][j]);
        Ok((
            s.into_pyarray(py),
            PyArray1::from_slice(py, &d.initial),
            imaging.into_pyarray(py),
        ))
    }

    /// The condensed tissue around a nominal shaft `path` (k, 2) and the `extra` points (m, 2) an
    /// observation reads, for tips within `width` mm of the path (model §11). GIL released.
    fn condensed_band(
        &self,
        py: Python<'_>,
        path: PyReadonlyArray2<'_, f64>,
        extra: PyReadonlyArray2<'_, f64>,
        width: f64,
    ) -> PyResult<Band> {
        let (path, extra) = (points_of("path", &path)?, points_of("extra", &extra)?);
        let sim = &*self.inner;
        let nu = sim.config().nominal.poisson_ratio;
        let inner = py
            .detach(|| needle_core::condensed::Band::new(sim, &path, &extra, width, nu))
            .map_err(to_py)?;
        Ok(Band { inner })
    }

    /// An empty growing band for planning (model §11) with at most `max_bytes` of compliance.
    fn planner_band(&self, max_bytes: usize) -> PyResult<PlannerBand> {
        let inner = needle_core::growing::GrowingBand::new(&*self.inner, max_bytes).map_err(to_py)?;
        Ok(PlannerBand {
            inner: Arc::new(inner),
        })
    }

    /// The state with its reduced state replaced by x (4,) (model §5 perturbations).
    fn with_reduced(&self, state: &State, x: PyReadonlyArray1<'_, f64>) -> PyResult<State> {
        let x = fixed::<4>("x", x.as_slice()?)?;
        let y = self
            .inner
            .with_reduced(&*self.checked(state)?, x)
            .map_err(to_py)?;
        Ok(self.inner.snapshot(y, None).into())
    }

    /// Reduced tissue-frame state x = (P_tip, Θ, L), (4,).
    fn reduced<'py>(&self, py: Python<'py>, state: &State) -> PyResult<Bound<'py, PyArray1<f64>>> {
        // The reduced state reads the shaft only: a partial state serves as it is.
        self.inner.check_fits(state.core()).map_err(to_py)?;
        Ok(PyArray1::from_slice(py, &self.inner.reduced(state.core())))
    }

    /// Noise-free observation: tissue sensor (2,) or world sensor (4,).
    fn observe<'py>(
        &self,
        py: Python<'py>,
        state: &State,
        sensor: Wrap<Sensor>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        Ok(PyArray1::from_vec(
            py,
            self.inner.observe(&*self.checked(state)?, sensor.0),
        ))
    }

    /// World positions of the nodes under the state's displacements, (n, 2).
    fn deformed_nodes<'py>(&self, py: Python<'py>, state: &State) -> PyResult<Bound<'py, PyArray2<f64>>> {
        Ok(points_to_py(
            py,
            &self.inner.deformed_nodes(&*self.checked(state)?),
        ))
    }

    /// World positions of material points (k, 2) under the state's displacements.
    fn world_points<'py>(
        &self,
        py: Python<'py>,
        state: &State,
        points: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let p = points_of("points", &points)?;
        Ok(points_to_py(
            py,
            &self.inner.world_points(&*self.checked(state)?, &p),
        ))
    }

    /// World length of the shaft under the state's displacements, mm.
    fn needle_world_length(&self, state: &State) -> PyResult<f64> {
        Ok(self.inner.needle_world_length(&*self.checked(state)?))
    }
}
