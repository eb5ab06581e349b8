//! `_core.Simulator3` and `_core.State3`: the 3-D simulator (model §14) behind numpy arrays.
//! Converts, releases the GIL, maps errors; the work is the core's.

use crate::condensed::{Band3, PlannerBand3};
use crate::convert::{field_rows_to_py, index_rows_of, parameter_rows_of, rows_of, Wrap};
use crate::errors::{to_py, value_error};
use crate::results::{Linearization, MonteCarloRuns};
use needle_core::condensed::CondensedSolver;
use needle_core::linearize::Steps;
use needle_core::linearize3::linearize3;
use needle_core::montecarlo::{Controller, NoiseMode, RunRange};
use needle_core::montecarlo3::{
    draw_run3, draw_size3, draws_from_normals3, monte_carlo3, monte_carlo3_on_normals, observation_size3,
    ClosedLoopPlan3, RunDraws3,
};
use needle_core::needle3::Frame;
use needle_core::observation::Sensor;
use needle_core::params::{Parameters3, Uncertainty, PARAMETER_NAMES_3};
use needle_core::sim3::{NeedleConfig3, SceneConfig3, Trajectory3};
use needle_core::state3::Snapshot3;
use needle_core::surface::{Surface, Target3};
use needle_core::tet::{TetMesh, Vec3};
use numpy::ndarray::{Array2, Array3};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use std::sync::Arc;

fn item<'py>(d: &Bound<'py, PyDict>, name: &str, path: &str) -> PyResult<Bound<'py, PyAny>> {
    d.get_item(name)?
        .filter(|v| !v.is_none())
        .ok_or_else(|| value_error(&format!("{path}{name}"), "missing"))
}

fn number(d: &Bound<'_, PyDict>, name: &str, path: &str) -> PyResult<f64> {
    item(d, name, path)?
        .extract::<f64>()
        .map_err(|_| value_error(&format!("{path}{name}"), "expected a number"))
}

fn vec3(field: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec3> {
    let v: Vec<f64> = obj
        .extract()
        .map_err(|_| value_error(field, "expected 3 numbers"))?;
    v.try_into().map_err(|_| value_error(field, "expected 3 numbers"))
}

/// A surface from (vertices (k, 3) float64, triangles (t, 3) int64), unchecked until the core
/// builds it.
struct SurfaceArrays {
    field: String,
    vertices: Vec<Vec3>,
    triangles: Vec<[usize; 3]>,
}

impl SurfaceArrays {
    fn read(field: String, obj: &Bound<'_, PyAny>) -> PyResult<Self> {
        let (v, t): (PyReadonlyArray2<f64>, PyReadonlyArray2<i64>) = obj.extract().map_err(|_| {
            value_error(
                &field,
                "expected (vertices (k, 3) float64, triangles (t, 3) int64)",
            )
        })?;
        let vertices = rows_of::<3>(&format!("{field}.vertices"), &v)?;
        let triangles = index_rows_of::<3>(&format!("{field}.triangles"), &t, vertices.len())?;
        Ok(Self {
            field,
            vertices,
            triangles,
        })
    }

    fn build(&self) -> needle_core::Result<Surface> {
        Surface::new(&self.vertices, &self.triangles, &self.field)
    }
}

enum TargetArrays {
    Sphere(Vec3, f64),
    Surface(SurfaceArrays),
}

/// What the constructor reads from its `config` dict before the core runs without the GIL.
struct ConfigArrays {
    needle: NeedleConfig3,
    nominal: Parameters3,
    obstacles: Vec<SurfaceArrays>,
    target: TargetArrays,
}

impl ConfigArrays {
    fn read(config: &Bound<'_, PyDict>) -> PyResult<Self> {
        let frame: PyReadonlyArray2<f64> = item(config, "frame", "")?
            .extract()
            .map_err(|_| value_error("frame", "expected a (3, 3) float64 array"))?;
        if frame.shape() != [3, 3] {
            return Err(value_error(
                "frame",
                format!("expected shape (3, 3), got {:?}", frame.shape()),
            ));
        }
        let f = frame.as_array();
        let needle = NeedleConfig3 {
            entry: vec3("entry", &item(config, "entry", "")?)?,
            // Columns e1, e2, e3 as the array's columns.
            frame: Frame::from_fn(|r, c| f[[r, c]]),
            max_curvature: number(config, "max_curvature", "")?,
            insertion_min: number(config, "insertion_min", "")?,
            insertion_max: number(config, "insertion_max", "")?,
            kernel_radius: number(config, "kernel_radius", "")?,
        };
        let nominal_dict = item(config, "nominal", "")?
            .cast_into::<PyDict>()
            .map_err(|_| value_error("nominal", "expected a dict of parameter values"))?;
        let values: Vec<f64> = PARAMETER_NAMES_3
            .iter()
            .map(|n| number(&nominal_dict, n, "nominal."))
            .collect::<PyResult<_>>()?;
        let nominal = Parameters3::from_slice(&values).map_err(to_py)?;
        let obstacles = item(config, "obstacles", "")?
            .try_iter()?
            .enumerate()
            .map(|(i, o)| SurfaceArrays::read(format!("obstacles[{i}]"), &o?))
            .collect::<PyResult<_>>()?;
        let target = item(config, "target", "")?.cast_into::<PyDict>().map_err(|_| {
            value_error(
                "target",
                "expected {'sphere': (center, radius)} or {'surface': (vertices, triangles)}",
            )
        })?;
        let target = if let Some(s) = target.get_item("sphere")? {
            let (c, r): (Bound<'_, PyAny>, f64) = s
                .extract()
                .map_err(|_| value_error("target.sphere", "expected (center (3,), radius)"))?;
            TargetArrays::Sphere(vec3("target.sphere.center", &c)?, r)
        } else if let Some(s) = target.get_item("surface")? {
            TargetArrays::Surface(SurfaceArrays::read("target".into(), &s)?)
        } else {
            return Err(value_error("target", "expected a 'sphere' or a 'surface' entry"));
        };
        Ok(Self {
            needle,
            nominal,
            obstacles,
            target,
        })
    }

    fn build(self) -> needle_core::Result<SceneConfig3> {
        Ok(SceneConfig3 {
            needle: self.needle,
            nominal: self.nominal,
            obstacles: self
                .obstacles
                .iter()
                .map(SurfaceArrays::build)
                .collect::<needle_core::Result<_>>()?,
            target: match self.target {
                TargetArrays::Sphere(center, radius) => Target3::Sphere { center, radius },
                TargetArrays::Surface(s) => Target3::Surface(Box::new(s.build()?)),
            },
        })
    }
}

/// The coupled 3-D tissue–needle simulator of one scene.
#[pyclass(module = "needle_py._core", frozen)]
pub(crate) struct Simulator3 {
    inner: Arc<needle_core::sim3::Simulator3>,
}

impl Simulator3 {
    pub(crate) fn core(&self) -> &Arc<needle_core::sim3::Simulator3> {
        &self.inner
    }

    fn params(&self, s: Option<PyReadonlyArray1<'_, f64>>) -> PyResult<Parameters3> {
        match s {
            None => Ok(self.inner.config().nominal),
            Some(a) => Parameters3::from_slice(a.as_slice()?).map_err(to_py),
        }
    }

    /// Parameter rows (1, 7) for every stage or (T, 7) per stage; the nominal row without.
    fn schedule(&self, s: Option<PyReadonlyArray2<'_, f64>>) -> PyResult<Vec<Parameters3>> {
        match s {
            None => Ok(vec![self.inner.config().nominal]),
            Some(a) => parameter_rows_of(&a, &PARAMETER_NAMES_3, Parameters3::from_slice),
        }
    }

    fn checked(&self, state: &State3) -> PyResult<()> {
        self.inner.check_state(&state.inner.state).map_err(to_py)
    }
}

#[pymethods]
impl Simulator3 {
    /// `nodes` (n, 3) mm, `tetrahedra` (m, 4), `fixed_dofs` (k,) node · 3 + component, `config` a
    /// dict: entry (3,), frame (3, 3) with columns e1 (bevel), e2, e3 (insertion direction),
    /// max_curvature, insertion_min, insertion_max, kernel_radius, nominal {name: value},
    /// obstacles [(vertices, triangles)], target {'sphere': (center, radius)} or
    /// {'surface': (vertices, triangles)}. Meshing checks, surfaces and the factorisation run
    /// without the GIL.
    #[new]
    #[pyo3(signature = (nodes, tetrahedra, fixed_dofs, config, *, rigid=false, domain=None))]
    fn new(
        py: Python<'_>,
        nodes: PyReadonlyArray2<'_, f64>,
        tetrahedra: PyReadonlyArray2<'_, i64>,
        fixed_dofs: PyReadonlyArray1<'_, i64>,
        config: &Bound<'_, PyDict>,
        rigid: bool,
        domain: Option<(PyReadonlyArray2<'_, f64>, PyReadonlyArray2<'_, i64>)>,
    ) -> PyResult<Self> {
        let points = rows_of::<3>("mesh.nodes", &nodes)?;
        let tets = index_rows_of::<4>("mesh.tetrahedra", &tetrahedra, points.len())?;
        let domain = match &domain {
            Some((n, t)) => {
                let n = rows_of::<3>("domain.nodes", n)?;
                let t = index_rows_of::<4>("domain.tetrahedra", t, n.len())?;
                Some((n, t))
            }
            None => None,
        };
        let fixed: Vec<usize> = fixed_dofs
            .as_array()
            .iter()
            .map(|&v| {
                usize::try_from(v).map_err(|_| value_error("fixed_dofs", format!("dof {v} out of range")))
            })
            .collect::<PyResult<_>>()?;
        let config = ConfigArrays::read(config)?;
        let inner = py
            .detach(|| {
                let mesh = TetMesh::new(points, tets).map_err(|e| e.under("mesh"))?;
                let sim = needle_core::sim3::Simulator3::new(config.build()?, mesh, fixed, rigid)?;
                match domain {
                    Some((n, t)) => sim.within(TetMesh::new(n, t).map_err(|e| e.under("domain"))?),
                    None => Ok(sim),
                }
            })
            .map_err(to_py)?;
        Ok(Self {
            inner: Arc::new(inner),
        })
    }

    /// Reference node positions (n, 3), mm.
    #[getter]
    fn nodes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let n = &self.inner.tissue().mesh().nodes;
        Array2::from_shape_fn((n.len(), 3), |(i, j)| n[i][j]).into_pyarray(py)
    }
    /// Tetrahedra (m, 4), positively oriented.
    #[getter]
    fn tetrahedra<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let t = &self.inner.tissue().mesh().tetrahedra;
        Array2::from_shape_fn((t.len(), 4), |(i, j)| t[i][j] as i64).into_pyarray(py)
    }
    /// The held dofs, node · 3 + component, ascending.
    #[getter]
    fn fixed_dofs<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_vec(
            py,
            self.inner
                .tissue()
                .fixed_dofs()
                .iter()
                .map(|&i| i as i64)
                .collect(),
        )
    }
    #[getter]
    fn rigid(&self) -> bool {
        self.inner.is_rigid()
    }
    #[getter]
    fn id(&self) -> u64 {
        self.inner.id()
    }
    #[getter]
    fn parameter_names(&self) -> Vec<&'static str> {
        PARAMETER_NAMES_3.to_vec()
    }
    #[getter]
    fn nominal<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.config().nominal.to_array())
    }

    fn initial_state(&self) -> State3 {
        self.inner.snapshot(self.inner.initial_state(), None).into()
    }

    /// One stage with control u = (δ, c1, c2) and parameters s (7,), None for nominal.
    #[pyo3(signature = (state, u, s=None))]
    fn step(
        &self,
        py: Python<'_>,
        state: &State3,
        u: PyReadonlyArray1<'_, f64>,
        s: Option<PyReadonlyArray1<'_, f64>>,
    ) -> PyResult<State3> {
        let s = self.params(s)?;
        let u: [f64; 3] = u
            .as_slice()?
            .try_into()
            .map_err(|_| value_error("u", "expected 3 values (delta, c1, c2)"))?;
        self.checked(state)?;
        let sim = &self.inner;
        let y0 = &state.inner.state;
        let (y, info) = py.detach(|| sim.step(y0, u, &s)).map_err(to_py)?;
        Ok(sim.snapshot(y, Some(info)).into())
    }

    /// One step from `state` for each of k candidate controls (k, 3), in parallel; k states.
    #[pyo3(signature = (state, controls, s=None))]
    fn expand(
        &self,
        py: Python<'_>,
        state: &State3,
        controls: PyReadonlyArray2<'_, f64>,
        s: Option<PyReadonlyArray1<'_, f64>>,
    ) -> PyResult<Vec<State3>> {
        let s = self.params(s)?;
        let controls = rows_of::<3>("controls", &controls)?;
        self.checked(state)?;
        let sim = &self.inner;
        let y = &state.inner.state;
        let snaps = py
            .detach(|| -> needle_core::Result<Vec<Snapshot3>> {
                Ok(sim
                    .expand_states(y, &controls, &s)?
                    .into_iter()
                    .map(|(y, i)| sim.snapshot(y, Some(i)))
                    .collect())
            })
            .map_err(to_py)?;
        Ok(snaps.into_iter().map(State3::from).collect())
    }

    /// Runs controls (T, 3) with parameters (1, 7) for all stages or (T, 7) per stage; returns
    /// the T + 1 states, `state` itself first.
    #[pyo3(signature = (state, controls, s=None))]
    fn rollout(
        &self,
        py: Python<'_>,
        state: &State3,
        controls: PyReadonlyArray2<'_, f64>,
        s: Option<PyReadonlyArray2<'_, f64>>,
    ) -> PyResult<Vec<State3>> {
        let controls = rows_of::<3>("controls", &controls)?;
        let schedule = self.schedule(s)?;
        self.checked(state)?;
        let sim = &self.inner;
        let y0 = &state.inner.state;
        let snaps = py
            .detach(|| -> needle_core::Result<Vec<Snapshot3>> {
                let (states, infos) = sim.rollout(y0, &controls, &schedule)?;
                Ok(states
                    .into_iter()
                    .skip(1)
                    .zip(infos)
                    .map(|(y, i)| sim.snapshot(y, Some(i)))
                    .collect())
            })
            .map_err(to_py)?;
        Ok(std::iter::once(state.clone())
            .chain(snaps.into_iter().map(State3::from))
            .collect())
    }

    /// The condensed band (model §11, §14) of half-width `width` mm around `path` (k, 3), the
    /// nominal shaft in the material frame, plus the nodes near `extra` (m, 3) points, at the
    /// nominal Poisson ratio: |S| solves, set up once for the runs along one plan.
    fn condensed_band(
        &self,
        py: Python<'_>,
        path: PyReadonlyArray2<'_, f64>,
        extra: PyReadonlyArray2<'_, f64>,
        width: f64,
    ) -> PyResult<Band3> {
        let (path, extra) = (rows_of::<3>("path", &path)?, rows_of::<3>("extra", &extra)?);
        let sim = &*self.inner;
        let nu = sim.config().nominal.common.poisson_ratio;
        let inner = py
            .detach(|| needle_core::condensed::Band::new(sim, &path, &extra, width, nu))
            .map_err(to_py)?;
        Ok(Band3 { inner })
    }

    /// An empty growing band for planning (model §11) with at most `max_bytes` of compliance.
    fn planner_band(&self, max_bytes: usize) -> PyResult<PlannerBand3> {
        let inner = needle_core::growing::GrowingBand::new(&*self.inner, max_bytes).map_err(to_py)?;
        Ok(PlannerBand3 {
            inner: Arc::new(inner),
        })
    }

    /// A rollout on a condensed band: the tips (T + 1, 3) and frames (T + 1, 3, 3) in the
    /// material frame, the start's first, and whether the run left the band (its steps then
    /// solved in full). Equal to `rollout` to round-off; its fields are exact on the band only,
    /// so it returns no states.
    #[pyo3(signature = (state, controls, band, s=None))]
    #[allow(clippy::type_complexity)]
    fn condensed_rollout<'py>(
        &self,
        py: Python<'py>,
        state: &State3,
        controls: PyReadonlyArray2<'py, f64>,
        band: PyRef<'py, Band3>,
        s: Option<PyReadonlyArray2<'py, f64>>,
    ) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray3<f64>>, bool)> {
        let controls = rows_of::<3>("controls", &controls)?;
        let schedule = self.schedule(s)?;
        self.checked(state)?;
        let (sim, band) = (&*self.inner, &band.inner);
        let y0 = &state.inner.state;
        let (tips, frames, fell_back) = py
            .detach(|| -> needle_core::Result<_> {
                let solver = CondensedSolver::new(Some(band), sim, y0.displacements.clone())?;
                let mut traj = Trajectory3::new(solver);
                let (states, _) = sim.rollout_in(y0, &controls, &schedule, &mut traj)?;
                let tips: Vec<Vec3> = states.iter().map(|y| y.tip().pos).collect();
                let frames: Vec<Frame> = states.iter().map(|y| y.frame).collect();
                Ok((tips, frames, traj.fell_back()))
            })
            .map_err(to_py)?;
        let n = tips.len();
        let tips = Array2::from_shape_fn((n, 3), |(i, j)| tips[i][j]).into_pyarray(py);
        let frames = Array3::from_shape_fn((n, 3, 3), |(i, r, c)| frames[i][(r, c)]).into_pyarray(py);
        Ok((tips, frames, fell_back))
    }

    /// Linearisation around a plan's T+1 states and T controls (model §14), ξ against `chart`
    /// (3, 3), at the scene's nominal parameters; on `band` (condensed) or with full solves. GIL
    /// released; parallel.
    #[pyo3(signature = (states, controls, chart, sensor, band=None))]
    fn linearize(
        &self,
        py: Python<'_>,
        states: Vec<PyRef<'_, State3>>,
        controls: PyReadonlyArray2<'_, f64>,
        chart: PyReadonlyArray2<'_, f64>,
        sensor: Wrap<Sensor>,
        band: Option<PyRef<'_, Band3>>,
    ) -> PyResult<Linearization> {
        let controls = rows_of::<3>("controls", &controls)?;
        let chart = frame_of(&chart, "chart")?;
        let states: Vec<needle_core::state3::State3> = states
            .iter()
            .map(|st| self.checked(st).map(|()| st.inner.state.clone()))
            .collect::<PyResult<_>>()?;
        let (sim, band) = (&*self.inner, band.as_ref().map(|b| &b.inner));
        let lin = py
            .detach(|| linearize3(sim, &states, &controls, &chart, sensor.0, &Steps::default(), band))
            .map_err(to_py)?;
        Ok(Linearization::from(lin))
    }

    /// Static displacements (n, 3) under nodal forces (n, 3) with the cached factorisation.
    #[pyo3(signature = (forces, s=None))]
    fn static_displacements<'py>(
        &self,
        py: Python<'py>,
        forces: PyReadonlyArray2<'py, f64>,
        s: Option<PyReadonlyArray1<'py, f64>>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let s = self.params(s)?;
        let f: Vec<f64> = rows_of::<3>("forces", &forces)?.into_iter().flatten().collect();
        let sim = &self.inner;
        let u = py.detach(|| sim.static_displacements(&f, &s)).map_err(to_py)?;
        Ok(field_rows_to_py(py, &u, 3))
    }

    /// φ(X) = X + U(X) at material points (k, 3) under the state's field: where the tissue has
    /// carried them (a point outside the tissue moves with the nearest boundary point).
    fn world_points<'py>(
        &self,
        py: Python<'py>,
        state: &State3,
        points: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.checked(state)?;
        let points = rows_of::<3>("points", &points)?;
        if let Some(i) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(value_error("points", format!("point {i} is not finite")));
        }
        let (sim, u) = (&self.inner, &state.inner.state.displacements);
        let world: Vec<Vec3> = py.detach(|| {
            points
                .iter()
                .map(|&p| sim.world(u, &sim.material_point(p)))
                .collect()
        });
        Ok(points3_to_py(py, &world))
    }

    /// The shaft's world length under the state's field (mm): the inserted length for an
    /// inextensible needle, up to what the next stage takes up.
    fn needle_world_length(&self, state: &State3) -> PyResult<f64> {
        self.checked(state)?;
        Ok(self.inner.needle_world_length(&state.inner.state))
    }

    /// The noise-free observation of `sensor` ("tissue": the tip (3,); "world": the images of the
    /// tip and of the target centre (6,)).
    fn observe<'py>(
        &self,
        py: Python<'py>,
        state: &State3,
        sensor: Wrap<Sensor>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.checked(state)?;
        Ok(PyArray1::from_vec(
            py,
            self.inner.observe(&state.inner.state, sensor.0),
        ))
    }

    /// Closed-loop runs first_run .. first_run + n_runs of a plan (model §8 in 3-D), in parallel,
    /// on a condensed `band` or with full steps: the nominal states (T+1, 7) in the chart of
    /// `chart` (3, 3), observations (T+1, n_z), controls (T, 3), the gains L (T, 3, n), K (T, n,
    /// n_z), A (T, n, n), B (T, n, 3), H (T+1, n_z, n); `uncertainty` (9,) in UNCERTAINTY_NAMES
    /// order, drawn from by the streams keyed by `seed`.
    #[pyo3(signature = (start, x_nominal, z_nominal, controls, L, K, A, B, H, *, chart, uncertainty, mode, sensor, seed, first_run, n_runs, keep_trajectories, band=None))]
    #[allow(clippy::too_many_arguments, non_snake_case)]
    fn monte_carlo(
        &self,
        py: Python<'_>,
        start: &State3,
        x_nominal: PyReadonlyArray2<'_, f64>,
        z_nominal: PyReadonlyArray2<'_, f64>,
        controls: PyReadonlyArray2<'_, f64>,
        L: PyReadonlyArray3<'_, f64>,
        K: PyReadonlyArray3<'_, f64>,
        A: PyReadonlyArray3<'_, f64>,
        B: PyReadonlyArray3<'_, f64>,
        H: PyReadonlyArray3<'_, f64>,
        chart: PyReadonlyArray2<'_, f64>,
        uncertainty: PyReadonlyArray1<'_, f64>,
        mode: Wrap<NoiseMode>,
        sensor: Wrap<Sensor>,
        seed: u64,
        first_run: u64,
        n_runs: usize,
        keep_trajectories: u64,
        band: Option<PyRef<'_, Band3>>,
    ) -> PyResult<MonteCarloRuns> {
        self.checked(start)?;
        let inputs = PlanInputs3::new(&x_nominal, &z_nominal, &controls, [&L, &K, &A, &B, &H], &chart)?;
        let uncertainty = uncertainty_of(&uncertainty)?;
        let plan = inputs.plan(&start.inner.state, sensor.0, band.as_ref().map(|b| &b.inner));
        let runs = RunRange {
            seed,
            first: first_run,
            count: n_runs,
            keep_trajectories,
        };
        let sim = &*self.inner;
        let table = py
            .detach(|| monte_carlo3(sim, &plan, &uncertainty, mode.0, &runs))
            .map_err(to_py)?;
        Ok(MonteCarloRuns::new(table, inputs.controls.len()))
    }

    /// The closed-loop runs of [`monte_carlo`](Self::monte_carlo) driven by chosen standard
    /// normals (n_runs, d), a row per run in the streams' layout (d = 4 + 6 + T (3 + n_z), plus
    /// 4 (T − 1) per stage): row i gives the run `monte_carlo` makes from a stream whose normals
    /// are that row. Keeps the trajectories of the first `keep_trajectories` rows.
    #[pyo3(signature = (start, x_nominal, z_nominal, controls, L, K, A, B, H, *, chart, uncertainty, mode, sensor, normals, keep_trajectories, band=None))]
    #[allow(clippy::too_many_arguments, non_snake_case)]
    fn monte_carlo_on_normals(
        &self,
        py: Python<'_>,
        start: &State3,
        x_nominal: PyReadonlyArray2<'_, f64>,
        z_nominal: PyReadonlyArray2<'_, f64>,
        controls: PyReadonlyArray2<'_, f64>,
        L: PyReadonlyArray3<'_, f64>,
        K: PyReadonlyArray3<'_, f64>,
        A: PyReadonlyArray3<'_, f64>,
        B: PyReadonlyArray3<'_, f64>,
        H: PyReadonlyArray3<'_, f64>,
        chart: PyReadonlyArray2<'_, f64>,
        uncertainty: PyReadonlyArray1<'_, f64>,
        mode: Wrap<NoiseMode>,
        sensor: Wrap<Sensor>,
        normals: PyReadonlyArray2<'_, f64>,
        keep_trajectories: usize,
        band: Option<PyRef<'_, Band3>>,
    ) -> PyResult<MonteCarloRuns> {
        self.checked(start)?;
        let inputs = PlanInputs3::new(&x_nominal, &z_nominal, &controls, [&L, &K, &A, &B, &H], &chart)?;
        let uncertainty = uncertainty_of(&uncertainty)?;
        let size = draw_size3(inputs.controls.len(), mode.0, observation_size3(sensor.0));
        if normals.shape()[1] != size {
            return Err(value_error(
                "normals",
                format!("expected shape (n_runs, {size}), got {:?}", normals.shape()),
            ));
        }
        let xi: Vec<f64> = normals.as_array().iter().copied().collect();
        let plan = inputs.plan(&start.inner.state, sensor.0, band.as_ref().map(|b| &b.inner));
        let sim = &*self.inner;
        let table = py
            .detach(|| monte_carlo3_on_normals(sim, &plan, &uncertainty, mode.0, &xi, keep_trajectories))
            .map_err(to_py)?;
        Ok(MonteCarloRuns::new(table, inputs.controls.len()))
    }

    /// How many standard normals one 3-D run of `n_stages` stages consumes (the `d` of
    /// `monte_carlo_on_normals`): 4 + 6 + T (3 + n_z), plus 4 (T − 1) per stage.
    #[staticmethod]
    fn monte_carlo_draw_size(n_stages: usize, mode: Wrap<NoiseMode>, sensor: Wrap<Sensor>) -> usize {
        draw_size3(n_stages, mode.0, observation_size3(sensor.0))
    }

    /// The random draws of 3-D Monte-Carlo run `run` of the stream keyed by `seed`, exactly as
    /// [`monte_carlo`] makes them: (s (T, 7), initial (6,) error of (P_tip, ξ), imaging (T, n_z)).
    #[pyo3(signature = (*, seed, run, n_stages, mode, sensor, uncertainty))]
    #[allow(clippy::type_complexity, clippy::too_many_arguments)]
    fn monte_carlo_draws<'py>(
        &self,
        py: Python<'py>,
        seed: u64,
        run: u64,
        n_stages: usize,
        mode: Wrap<NoiseMode>,
        sensor: Wrap<Sensor>,
        uncertainty: PyReadonlyArray1<'_, f64>,
    ) -> PyResult<DrawArrays<'py>> {
        let uncertainty = uncertainty_of(&uncertainty)?;
        let n_z = observation_size3(sensor.0);
        let nominal = &self.inner.config().nominal;
        let d = draw_run3(nominal, &uncertainty, seed, run, n_stages, mode.0, n_z);
        Ok(draw_arrays(py, &d, n_stages, n_z))
    }

    /// The draws of [`monte_carlo_on_normals`](Self::monte_carlo_on_normals) from one row of
    /// standard normals (d,), as [`monte_carlo_draws`](Self::monte_carlo_draws) returns them.
    #[pyo3(signature = (normals, *, n_stages, mode, sensor, uncertainty))]
    fn monte_carlo_draws_from_normals<'py>(
        &self,
        py: Python<'py>,
        normals: PyReadonlyArray1<'_, f64>,
        n_stages: usize,
        mode: Wrap<NoiseMode>,
        sensor: Wrap<Sensor>,
        uncertainty: PyReadonlyArray1<'_, f64>,
    ) -> PyResult<DrawArrays<'py>> {
        let uncertainty = uncertainty_of(&uncertainty)?;
        let n_z = observation_size3(sensor.0);
        let nominal = &self.inner.config().nominal;
        let d = draws_from_normals3(nominal, &uncertainty, normals.as_slice()?, n_stages, mode.0, n_z)
            .map_err(to_py)?;
        Ok(draw_arrays(py, &d, n_stages, n_z))
    }

    /// The state with its reduced state replaced by x = (P_tip, ξ, L) (7,) against the frame
    /// `nominal_frame` (3, 3), in tissue with parameters s (7,) or nominal.
    #[pyo3(signature = (state, x, nominal_frame, s=None))]
    fn with_reduced(
        &self,
        py: Python<'_>,
        state: &State3,
        x: PyReadonlyArray1<'_, f64>,
        nominal_frame: PyReadonlyArray2<'_, f64>,
        s: Option<PyReadonlyArray1<'_, f64>>,
    ) -> PyResult<State3> {
        self.checked(state)?;
        let s = self.params(s)?;
        let x: [f64; 7] = x
            .as_slice()?
            .try_into()
            .map_err(|_| value_error("x", "expected 7 values (P_tip, xi, L)"))?;
        let r = frame_of(&nominal_frame, "nominal_frame")?;
        let sim = &self.inner;
        let y0 = &state.inner.state;
        let y = py.detach(|| sim.with_reduced(y0, x, &r, &s)).map_err(to_py)?;
        Ok(sim.snapshot(y, None).into())
    }

    /// Which regions hold material points (k, 3): (tissue (k,), obstacles (k, n_obstacles),
    /// target (k,)), booleans.
    #[allow(clippy::type_complexity)]
    fn regions_at<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<(
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray2<bool>>,
        Bound<'py, PyArray1<bool>>,
    )> {
        let points = rows_of::<3>("points", &points)?;
        if let Some(i) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(value_error("points", format!("point {i} is not finite")));
        }
        let sim = &self.inner;
        let n_obstacles = sim.config().obstacles.len();
        let found: Vec<_> = py.detach(|| points.iter().map(|&p| sim.regions_at(p)).collect());
        let tissue: Vec<bool> = found.iter().map(|f| f.0).collect();
        let target: Vec<bool> = found.iter().map(|f| f.2).collect();
        let obstacles = Array2::from_shape_fn((found.len(), n_obstacles), |(i, j)| found[i].1[j]);
        Ok((
            PyArray1::from_vec(py, tissue),
            obstacles.into_pyarray(py),
            PyArray1::from_vec(py, target),
        ))
    }

    /// The reduced state x = (P_tip, ξ, L) (7,) against the frame `nominal_frame` (3, 3): ξ the
    /// rotation vector with R = R* exp([ξ]×).
    fn reduced<'py>(
        &self,
        py: Python<'py>,
        state: &State3,
        nominal_frame: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.checked(state)?;
        let r = frame_of(&nominal_frame, "nominal_frame")?;
        Ok(PyArray1::from_slice(
            py,
            &self.inner.reduced(&state.inner.state, &r),
        ))
    }
}

/// A (3, 3) frame array as a matrix, finite; `field` names it in errors.
/// A 3-D run's draws as numpy arrays: (s (T, 7), initial (6,), imaging (T, n_z)).
type DrawArrays<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray2<f64>>,
);

fn draw_arrays<'py>(py: Python<'py>, d: &RunDraws3, n_stages: usize, n_z: usize) -> DrawArrays<'py> {
    let s = Array2::from_shape_fn((n_stages, 7), |(t, j)| d.parameters[t].to_array()[j]);
    let imaging = Array2::from_shape_fn((n_stages, n_z), |(t, j)| d.imaging[t][j]);
    (
        s.into_pyarray(py),
        PyArray1::from_slice(py, &d.initial),
        imaging.into_pyarray(py),
    )
}

/// A 3-D plan's arrays for the closed loop, converted once.
struct PlanInputs3 {
    x_nominal: Vec<[f64; 7]>,
    z_nominal: Vec<Vec<f64>>,
    controls: Vec<[f64; 3]>,
    controller: Controller,
    chart: Frame,
}

impl PlanInputs3 {
    fn new(
        x_nominal: &PyReadonlyArray2<'_, f64>,
        z_nominal: &PyReadonlyArray2<'_, f64>,
        controls: &PyReadonlyArray2<'_, f64>,
        [l, k, a, b, h]: [&PyReadonlyArray3<'_, f64>; 5],
        chart: &PyReadonlyArray2<'_, f64>,
    ) -> PyResult<Self> {
        let flat = |m: &PyReadonlyArray3<'_, f64>| -> Vec<f64> { m.as_array().iter().copied().collect() };
        Ok(PlanInputs3 {
            x_nominal: rows_of::<7>("x_nominal", x_nominal)?,
            z_nominal: z_nominal
                .as_array()
                .rows()
                .into_iter()
                .map(|r| r.to_vec())
                .collect(),
            controls: rows_of::<3>("controls", controls)?,
            controller: Controller {
                n: a.shape()[1],
                p: h.shape()[1],
                l: flat(l),
                k: flat(k),
                a: flat(a),
                b: flat(b),
                h: flat(h),
            },
            chart: frame_of(chart, "chart")?,
        })
    }

    fn plan<'a>(
        &'a self,
        start: &'a needle_core::state3::State3,
        sensor: Sensor,
        band: Option<&'a needle_core::condensed::Band<3>>,
    ) -> ClosedLoopPlan3<'a> {
        ClosedLoopPlan3 {
            start,
            chart: &self.chart,
            x_nominal: &self.x_nominal,
            z_nominal: &self.z_nominal,
            controls: &self.controls,
            controller: &self.controller,
            sensor,
            band,
        }
    }
}

fn frame_of(a: &PyReadonlyArray2<'_, f64>, field: &str) -> PyResult<Frame> {
    if a.shape() != [3, 3] {
        return Err(value_error(field, "expected shape (3, 3)"));
    }
    let f = a.as_array();
    if f.iter().any(|v| !v.is_finite()) {
        return Err(value_error(field, "not finite"));
    }
    Ok(Frame::from_fn(|i, j| f[[i, j]]))
}

/// The uncertainty (9,) in `UNCERTAINTY_NAMES` order, each spread finite and >= 0.
fn uncertainty_of(a: &PyReadonlyArray1<'_, f64>) -> PyResult<Uncertainty> {
    let v: [f64; 9] = a
        .as_slice()?
        .try_into()
        .map_err(|_| value_error("uncertainty", "expected 9 values in UNCERTAINTY_NAMES order"))?;
    Uncertainty::from_array(v).map_err(to_py)
}

/// A 3-D simulator state: immutable; its world quantities were computed when it was made.
#[pyclass(module = "needle_py._core", frozen)]
#[derive(Clone)]
pub(crate) struct State3 {
    inner: Snapshot3,
}

impl From<Snapshot3> for State3 {
    fn from(inner: Snapshot3) -> Self {
        Self { inner }
    }
}

fn points3_to_py<'py>(py: Python<'py>, p: &[Vec3]) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((p.len(), 3), |(i, j)| p[i][j]).into_pyarray(py)
}

#[pymethods]
impl State3 {
    #[getter]
    fn stage(&self) -> usize {
        self.inner.state.stage
    }
    /// Inserted length L, mm.
    #[getter]
    fn inserted_length(&self) -> f64 {
        self.inner.state.inserted_length
    }
    /// The tip frame R (3, 3) in the material frame: columns e1 (bevel), e2, τ.
    #[getter]
    fn frame<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let r = &self.inner.state.frame;
        Array2::from_shape_fn((3, 3), |(i, j)| r[(i, j)]).into_pyarray(py)
    }
    #[getter]
    fn tip_material<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.state.tip().pos)
    }
    /// φ(P_tip), mm.
    #[getter]
    fn tip_world<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.tip_world)
    }
    /// The channel's world direction at the tip, F̄τ normalised to unit length.
    #[getter]
    fn direction_world<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.direction_world)
    }
    /// U (n, 3), mm; zeros in rigid mode.
    #[getter]
    fn displacements<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let u = &self.inner.state.displacements;
        if u.is_empty() {
            return Array2::<f64>::zeros((self.inner.n_nodes, 3)).into_pyarray(py);
        }
        field_rows_to_py(py, u, 3)
    }
    /// Shaft points P_0 … P_k in material coordinates, (k+1, 3).
    fn shaft_material<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let p: Vec<Vec3> = self.inner.state.shaft.iter().map(|p| p.pos).collect();
        points3_to_py(py, &p)
    }
    /// φ(P_0) … φ(P_k), (k+1, 3).
    fn shaft_world<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points3_to_py(py, &self.inner.shaft_world)
    }
    /// Material arc length of each cut, (k,), mm.
    fn cut_lengths<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.state.cuts)
    }
    #[getter]
    fn collided(&self) -> bool {
        self.inner.outcome.collided
    }
    #[getter]
    fn collision_obstacle(&self) -> Option<usize> {
        self.inner.outcome.collision.map(|c| c.0)
    }
    #[getter]
    fn collision_stage(&self) -> Option<usize> {
        self.inner.outcome.collision.map(|c| c.1)
    }
    #[getter]
    fn exited(&self) -> bool {
        self.inner.outcome.exited
    }
    #[getter]
    fn reached(&self) -> bool {
        self.inner.outcome.reached
    }
    #[getter]
    fn in_target(&self) -> bool {
        self.inner.outcome.in_target
    }
    #[getter]
    fn success(&self) -> bool {
        self.inner.outcome.success()
    }
    /// The control (δ, c1, c2) the step that made this state applied, None for a start.
    #[getter]
    fn control(&self) -> Option<(f64, f64, f64)> {
        self.inner
            .step
            .map(|s| (s.control[0], s.control[1], s.control[2]))
    }
    #[getter]
    fn clamped(&self) -> bool {
        self.inner.step.is_some_and(|s| s.clamped)
    }
    #[getter]
    fn simulator_id(&self) -> u64 {
        self.inner.state.sim_id
    }
    fn __eq__(&self, other: &Self) -> bool {
        self.inner.state == other.inner.state
    }
    fn __repr__(&self) -> String {
        let (y, o) = (&self.inner.state, &self.inner.outcome);
        let p = y.tip().pos;
        format!(
            "State3(stage={}, L={:.3}, tip_material=({:.3}, {:.3}, {:.3}), collided={}, exited={}, reached={})",
            y.stage, y.inserted_length, p[0], p[1], p[2], o.collided, o.exited, o.reached
        )
    }
    fn __reduce__<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyAny>, (Bound<'py, PyBytes>,))> {
        let restore = py
            .import("needle_py._core")?
            .getattr("State3")?
            .getattr("_from_bytes")?;
        Ok((restore, (PyBytes::new(py, &self.inner.encode()),)))
    }
    /// Decodes a pickled state; a corrupted one is a `ValueError`.
    #[staticmethod]
    fn _from_bytes(data: &[u8]) -> PyResult<Self> {
        Snapshot3::decode(data).map(Self::from).map_err(to_py)
    }
}
