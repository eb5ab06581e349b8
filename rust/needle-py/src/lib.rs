//! Python bindings of needle-core: conversion of arrays, GIL release around long calls, error
//! mapping. No simulation logic lives here.

use needle_core::collision::{Polygon, Target};
use needle_core::fem::Elasticity;
use needle_core::mesh::{Mesh, Vec2};
use needle_core::{CoreError, NeedleConfig, Parameters, SceneConfig, PARAMETER_NAMES};
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::sync::Arc;

mod geometry;

fn to_py(e: CoreError) -> PyErr {
    match e {
        CoreError::InvalidInput { .. } => PyValueError::new_err(e.to_string()),
        CoreError::Numerical(_) => PyRuntimeError::new_err(e.to_string()),
    }
}

fn points(field: &str, a: &PyReadonlyArray2<f64>) -> PyResult<Vec<Vec2>> {
    if a.shape()[1] != 2 {
        return Err(PyValueError::new_err(format!("{field}: expected shape (n, 2), got {:?}", a.shape())));
    }
    Ok(a.as_array().rows().into_iter().map(|r| [r[0], r[1]]).collect())
}

fn points_to_py<'py>(py: Python<'py>, p: &[Vec2]) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((p.len(), 2), |(i, j)| p[i][j]).into_pyarray(py)
}

fn array2<const N: usize>(field: &str, a: &[f64]) -> PyResult<[f64; N]> {
    a.try_into().map_err(|_| PyValueError::new_err(format!("{field}: expected {N} values, got {}", a.len())))
}

enum MeshInput {
    Py(PyErr),
    Core(CoreError),
}

/// A validated core mesh from node (n, 2) and triangle (m, 3) arrays.
fn mesh_from_arrays(nodes: &PyReadonlyArray2<'_, f64>, triangles: &PyReadonlyArray2<'_, i64>) -> Result<Mesh, MeshInput> {
    let nodes = points("nodes", nodes).map_err(MeshInput::Py)?;
    let n = nodes.len() as i64;
    if triangles.shape()[1] != 3 {
        return Err(MeshInput::Py(PyValueError::new_err(format!("triangles: expected shape (m, 3), got {:?}", triangles.shape()))));
    }
    let mut tris = Vec::with_capacity(triangles.shape()[0]);
    for r in triangles.as_array().rows() {
        if r.iter().any(|&v| v < 0 || v >= n) {
            return Err(MeshInput::Py(PyValueError::new_err("triangles: node index out of range")));
        }
        tris.push([r[0] as usize, r[1] as usize, r[2] as usize]);
    }
    Mesh::new(nodes, tris).map_err(MeshInput::Core)
}

/// Meshes a simple polygon: returns (nodes (n, 2), triangles (m, 3)).
#[pyfunction]
fn mesh_polygon<'py>(py: Python<'py>, polygon: PyReadonlyArray2<'py, f64>, element_size: f64) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<i64>>)> {
    let poly = points("polygon", &polygon)?;
    let mesh = py.detach(|| Mesh::from_polygon(&poly, element_size)).map_err(to_py)?;
    let tris = Array2::from_shape_fn((mesh.triangles.len(), 3), |(i, j)| mesh.triangles[i][j] as i64);
    Ok((points_to_py(py, &mesh.nodes), tris.into_pyarray(py)))
}

/// Static plane-strain solve: displacements (n, 2).
#[pyfunction]
#[pyo3(signature = (nodes, triangles, youngs_modulus, poisson_ratio, fixed_nodes, nodal_forces, fixed_values=None))]
#[allow(clippy::too_many_arguments)]
fn solve_static<'py>(
    py: Python<'py>,
    nodes: PyReadonlyArray2<'py, f64>,
    triangles: PyReadonlyArray2<'py, i64>,
    youngs_modulus: f64,
    poisson_ratio: f64,
    fixed_nodes: PyReadonlyArray1<'py, i64>,
    nodal_forces: PyReadonlyArray2<'py, f64>,
    fixed_values: Option<PyReadonlyArray2<'py, f64>>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let n = nodes.shape()[0] as i64;
    let fixed: Vec<usize> = fixed_nodes
        .as_array()
        .iter()
        .map(|&v| if v < 0 || v >= n { Err(PyValueError::new_err(format!("fixed_nodes: node {v} out of range"))) } else { Ok(v as usize) })
        .collect::<PyResult<_>>()?;
    let forces: Vec<f64> = points("nodal_forces", &nodal_forces)?.into_iter().flatten().collect();
    let prescribed: Option<Vec<f64>> = fixed_values.map(|a| points("fixed_values", &a).map(|p| p.into_iter().flatten().collect())).transpose()?;
    let mesh = Arc::new(mesh_from_arrays(&nodes, &triangles).map_err(|e| match e {
        MeshInput::Py(e) => e,
        MeshInput::Core(e) => to_py(e),
    })?);
    let u = py
        .detach(|| Elasticity::new(mesh, &fixed)?.solve_with_prescribed(youngs_modulus, poisson_ratio, &forces, prescribed.as_deref()))
        .map_err(to_py)?;
    Ok(Array2::from_shape_fn((u.len() / 2, 2), |(i, j)| u[2 * i + j]).into_pyarray(py))
}

/// A full simulator state: immutable; derived world quantities are computed once.
#[pyclass(module = "needle_py._core", frozen)]
#[derive(Clone)]
struct State {
    inner: needle_core::State,
    n_nodes: usize,
    tip_pose: [f64; 3],
    shaft_world: Vec<Vec2>,
    control: Option<[f64; 2]>,
    clamped: bool,
}

impl State {
    fn new(sim: &needle_core::Simulator, inner: needle_core::State, info: Option<needle_core::StepInfo>) -> Self {
        let u = &inner.displacements;
        Self {
            n_nodes: sim.mesh().nodes.len(),
            tip_pose: sim.tip_pose(&inner),
            shaft_world: inner.shaft.iter().map(|p| sim.world(u, p)).collect(),
            control: info.map(|i| i.control),
            clamped: info.is_some_and(|i| i.clamped),
            inner,
        }
    }
}

#[pymethods]
impl State {
    /// Stage index t (number of steps taken).
    #[getter]
    fn stage(&self) -> usize {
        self.inner.stage
    }
    /// Inserted length L, mm.
    #[getter]
    fn inserted_length(&self) -> f64 {
        self.inner.inserted_length
    }
    /// Material-frame heading Θ of the channel at the tip, rad.
    #[getter]
    fn heading(&self) -> f64 {
        self.inner.heading
    }
    /// World tip pose (x, y, heading): φ(P_tip) and the direction of F̄τ.
    #[getter]
    fn tip_pose<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.tip_pose)
    }
    /// Tip position in the tissue's material frame, mm.
    #[getter]
    fn tip_material<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.tip().pos)
    }
    /// Nodal displacements U, (n_nodes, 2), mm (zeros in rigid mode).
    #[getter]
    fn displacements<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let u = &self.inner.displacements;
        Array2::from_shape_fn((self.n_nodes, 2), |(i, j)| if u.is_empty() { 0.0 } else { u[2 * i + j] }).into_pyarray(py)
    }
    /// Shaft points P_0 … P_k in material coordinates, (k+1, 2).
    fn shaft_material<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_to_py(py, &self.inner.shaft.iter().map(|p| p.pos).collect::<Vec<_>>())
    }
    /// Material arc length of each cut (P_{i-1}, P_i), (k,), mm.
    fn cut_lengths<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.cuts)
    }
    /// Shaft points in the world, φ(P_0) … φ(P_k), (k+1, 2).
    fn shaft_world<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_to_py(py, &self.shaft_world)
    }
    #[getter]
    fn collided(&self) -> bool {
        self.inner.collided
    }
    /// Index of the first obstacle hit, or None.
    #[getter]
    fn collision_obstacle(&self) -> Option<usize> {
        self.inner.collision.map(|c| c.0)
    }
    /// Stage whose cut first hit an obstacle (0-based), or None.
    #[getter]
    fn collision_stage(&self) -> Option<usize> {
        self.inner.collision.map(|c| c.1)
    }
    #[getter]
    fn exited(&self) -> bool {
        self.inner.exited
    }
    #[getter]
    fn reached(&self) -> bool {
        self.inner.reached
    }
    /// The control (δ, c) actually applied by the step that made this state, or None.
    #[getter]
    fn control(&self) -> Option<(f64, f64)> {
        self.control.map(|c| (c[0], c[1]))
    }
    /// Whether that step clamped the requested control to its bounds.
    #[getter]
    fn clamped(&self) -> bool {
        self.clamped
    }
    /// Bytes this state holds (displacements, shaft and fields).
    #[getter]
    fn nbytes(&self) -> usize {
        self.inner.nbytes()
    }
    /// Fingerprint of the simulator that made this state.
    #[getter]
    fn simulator_id(&self) -> u64 {
        self.inner.sim_id
    }
    fn __eq__(&self, other: &Self) -> bool {
        self.inner == other.inner
    }
    fn __repr__(&self) -> String {
        let p = self.inner.tip().pos;
        format!(
            "State(stage={}, L={:.3}, tip_material=({:.3}, {:.3}), collided={}, exited={}, reached={})",
            self.inner.stage, self.inner.inserted_length, p[0], p[1], self.inner.collided, self.inner.exited, self.inner.reached
        )
    }
    fn __reduce__<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyAny>, (Bound<'py, PyBytes>,))> {
        let mut bytes = self.inner.to_bytes();
        let mut extra: Vec<f64> = vec![self.n_nodes as f64, self.clamped as u8 as f64];
        let c = self.control.unwrap_or([f64::NAN; 2]);
        extra.extend(c);
        extra.extend(self.tip_pose);
        extra.extend(self.shaft_world.iter().flatten());
        bytes.extend(extra.iter().flat_map(|x| x.to_le_bytes()));
        let extra_len = (extra.len() as u64).to_le_bytes();
        bytes.extend(extra_len);
        let restore = py.import("needle_py._core")?.getattr("State")?.getattr("_from_bytes")?;
        Ok((restore, (PyBytes::new(py, &bytes),)))
    }
    #[staticmethod]
    fn _from_bytes(data: &[u8]) -> PyResult<Self> {
        let bad = || PyValueError::new_err("state: not an encoded needle state");
        if data.len() < 8 {
            return Err(bad());
        }
        let k = u64::from_le_bytes(data[data.len() - 8..].try_into().unwrap()) as usize;
        let split = data.len().checked_sub(8 + 8 * k).ok_or_else(bad)?;
        let extra: Vec<f64> = data[split..data.len() - 8].chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
        let inner = needle_core::State::from_bytes(&data[..split]).map_err(to_py)?;
        if extra.len() != 7 + 2 * inner.shaft.len() {
            return Err(bad());
        }
        Ok(Self {
            n_nodes: extra[0] as usize,
            clamped: extra[1] != 0.0,
            control: if extra[2].is_nan() { None } else { Some([extra[2], extra[3]]) },
            tip_pose: [extra[4], extra[5], extra[6]],
            shaft_world: extra[7..].chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
            inner,
        })
    }
}

/// The coupled tissue–needle simulator.
#[pyclass(module = "needle_py._core", frozen)]
struct Simulator {
    inner: Arc<needle_core::Simulator>,
}

impl Simulator {
    fn params(&self, s: Option<PyReadonlyArray1<'_, f64>>) -> PyResult<Parameters> {
        match s {
            None => Ok(self.inner.config().nominal),
            Some(a) => Parameters::from_slice(a.as_slice()?).map_err(to_py),
        }
    }
}

#[pymethods]
impl Simulator {
    #[new]
    #[pyo3(signature = (tissue, element_size, fixed_edges, entry, heading, max_curvature, insertion_min, insertion_max, kernel_radius, nominal, obstacles, target_center, target_radius=None, target_polygon=None, rigid=false, mesh_nodes=None, mesh_triangles=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        tissue: PyReadonlyArray2<'_, f64>,
        element_size: f64,
        fixed_edges: Vec<usize>,
        entry: Vec<f64>,
        heading: f64,
        max_curvature: f64,
        insertion_min: f64,
        insertion_max: f64,
        kernel_radius: f64,
        nominal: Vec<f64>,
        obstacles: Vec<PyReadonlyArray2<'_, f64>>,
        target_center: Vec<f64>,
        target_radius: Option<f64>,
        target_polygon: Option<PyReadonlyArray2<'_, f64>>,
        rigid: bool,
        mesh_nodes: Option<PyReadonlyArray2<'_, f64>>,
        mesh_triangles: Option<PyReadonlyArray2<'_, i64>>,
    ) -> PyResult<Self> {
        let mesh = match (mesh_nodes, mesh_triangles) {
            (Some(n), Some(t)) => Some(mesh_from_arrays(&n, &t).map_err(|e| match e {
                MeshInput::Py(e) => e,
                MeshInput::Core(e) => to_py(e.under("mesh")),
            })?),
            (None, None) => None,
            _ => return Err(PyValueError::new_err("mesh: give both nodes and triangles")),
        };
        let obstacles = obstacles
            .iter()
            .enumerate()
            .map(|(i, o)| points(&format!("obstacles[{i}].polygon"), o).map(|p| Polygon::new(&p)))
            .collect::<PyResult<Vec<_>>>()?;
        let target = match (target_radius, target_polygon) {
            (Some(r), None) => Target::Disc { center: array2::<2>("target.center", &target_center)?, radius: r },
            (None, Some(p)) => Target::Polygon(Polygon::new(&points("target.polygon", &p)?)),
            _ => return Err(PyValueError::new_err("target: give exactly one of a radius or a polygon")),
        };
        let config = SceneConfig {
            tissue: points("tissue.polygon", &tissue)?,
            element_size,
            fixed_edges,
            needle: NeedleConfig { entry: array2::<2>("needle.entry", &entry)?, heading, max_curvature, insertion_min, insertion_max, kernel_radius },
            nominal: Parameters::from_slice(&nominal).map_err(to_py)?,
            obstacles,
            target,
        };
        let inner = py.detach(|| needle_core::Simulator::with_mesh(config, mesh, rigid)).map_err(to_py)?;
        Ok(Self { inner: Arc::new(inner) })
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
    /// Fingerprint of mesh, scene and mode; states carry it.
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
        State::new(&self.inner, self.inner.initial_state(), None)
    }

    /// One stage from `state` with control u = (δ, c) and parameters s (6,), None for nominal.
    #[pyo3(signature = (state, u, s=None))]
    fn step(&self, py: Python<'_>, state: &State, u: PyReadonlyArray1<'_, f64>, s: Option<PyReadonlyArray1<'_, f64>>) -> PyResult<State> {
        let s = self.params(s)?;
        let u = array2::<2>("u", u.as_slice()?)?;
        let sim = &self.inner;
        let (y, info) = py.detach(|| sim.step(&state.inner, u, &s)).map_err(to_py)?;
        Ok(State::new(sim, y, Some(info)))
    }

    /// Runs controls (T, 2) from `state` with parameters (6,) for all stages or (T, 6) per stage;
    /// returns the T states after each stage.
    #[pyo3(signature = (state, controls, s=None))]
    fn rollout(&self, py: Python<'_>, state: &State, controls: PyReadonlyArray2<'_, f64>, s: Option<PyReadonlyArray2<'_, f64>>) -> PyResult<Vec<State>> {
        let controls = points("controls", &controls)?;
        let per_stage: Vec<Parameters> = match s {
            None => vec![self.inner.config().nominal; controls.len()],
            Some(a) => {
                let rows: Vec<Parameters> = a
                    .as_array()
                    .rows()
                    .into_iter()
                    .map(|r| Parameters::from_slice(&r.to_vec()))
                    .collect::<Result<_, _>>()
                    .map_err(to_py)?;
                if rows.len() == 1 {
                    vec![rows[0]; controls.len()]
                } else if rows.len() == controls.len() {
                    rows
                } else {
                    return Err(PyValueError::new_err(format!("s: expected 1 or {} rows, got {}", controls.len(), rows.len())));
                }
            }
        };
        let sim = self.inner.clone();
        let start = state.inner.clone();
        let out = py
            .detach(move || {
                let mut out = Vec::with_capacity(controls.len());
                let mut cur = start;
                for (u, s) in controls.iter().zip(&per_stage) {
                    let (next, info) = sim.step(&cur, *u, s)?;
                    out.push(State::new(&sim, next.clone(), Some(info)));
                    cur = next;
                }
                Ok::<_, CoreError>(out)
            })
            .map_err(to_py)?;
        Ok(out)
    }

    /// Static displacements (n, 2) under nodal forces (n, 2) with the cached factorisation.
    #[pyo3(signature = (forces, s=None))]
    fn static_displacements<'py>(&self, py: Python<'py>, forces: PyReadonlyArray2<'py, f64>, s: Option<PyReadonlyArray1<'py, f64>>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let s = self.params(s)?;
        let f: Vec<f64> = points("forces", &forces)?.into_iter().flatten().collect();
        let sim = &self.inner;
        let u = py.detach(|| sim.static_displacements(&f, &s)).map_err(to_py)?;
        Ok(Array2::from_shape_fn((u.len() / 2, 2), |(i, j)| u[2 * i + j]).into_pyarray(py))
    }

    /// One step from `state` for each of k candidate controls (k, 2), in parallel; k states.
    #[pyo3(signature = (state, controls, s=None))]
    fn expand(&self, py: Python<'_>, state: &State, controls: PyReadonlyArray2<'_, f64>, s: Option<PyReadonlyArray1<'_, f64>>) -> PyResult<Vec<State>> {
        let s = self.params(s)?;
        let controls = points("controls", &controls)?;
        let sim = &self.inner;
        let children = py.detach(|| sim.expand(&state.inner, &controls, &s)).map_err(to_py)?;
        Ok(children.into_iter().map(|(y, info)| State::new(sim, y, Some(info))).collect())
    }

    /// Linearisation around a plan (DESIGN §5): dict of A (T,4,4), B (T,4,2), V (T,4,2),
    /// S (T,4,4), Phi (T+1,4,4), H (T+1,n_z,4), Hs (T+1,n_z,4). GIL released; parallel.
    #[pyo3(signature = (states, controls, s=None, world_sensor=false))]
    fn linearize<'py>(
        &self,
        py: Python<'py>,
        states: Vec<PyRef<'py, State>>,
        controls: PyReadonlyArray2<'py, f64>,
        s: Option<PyReadonlyArray1<'py, f64>>,
        world_sensor: bool,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        use needle_core::linearize::{linearize, Steps};
        let s = self.params(s)?;
        let controls = points("controls", &controls)?;
        let states: Vec<needle_core::State> = states.iter().map(|st| st.inner.clone()).collect();
        let sim = &self.inner;
        let lin = py.detach(|| linearize(sim, &states, &controls, &s, world_sensor, &Steps::default())).map_err(to_py)?;
        let t = lin.stages;
        let arr3 = |v: &[f64], a: usize, b: usize, c: usize| numpy::ndarray::Array3::from_shape_vec((a, b, c), v.to_vec()).expect("shape");
        let d = pyo3::types::PyDict::new(py);
        d.set_item("A", arr3(&lin.a, t, 4, 4).into_pyarray(py))?;
        d.set_item("B", arr3(&lin.b, t, 4, 2).into_pyarray(py))?;
        d.set_item("V", arr3(&lin.v, t, 4, 2).into_pyarray(py))?;
        d.set_item("S", arr3(&lin.s, t, 4, 4).into_pyarray(py))?;
        d.set_item("Phi", arr3(&lin.phi, t + 1, 4, 4).into_pyarray(py))?;
        d.set_item("H", arr3(&lin.h, t + 1, lin.n_z, 4).into_pyarray(py))?;
        d.set_item("Hs", arr3(&lin.hs, t + 1, lin.n_z, 4).into_pyarray(py))?;
        d.set_item("Psi", arr3(&lin.psi, t + 1, lin.n_z, 4).into_pyarray(py))?;
        d.set_item("Gamma", arr3(&lin.gamma, t + 1, lin.n_sources, 4).into_pyarray(py))?;
        d.set_item("Omega", arr3(&lin.omega, t + 1, lin.n_sources, lin.n_z).into_pyarray(py))?;
        Ok(d)
    }

    /// Closed-loop Monte Carlo (DESIGN §8): runs first_run .. first_run + n_runs of the streams
    /// keyed by seed. Returns a dict of per-run arrays.
    #[pyo3(signature = (start, x_nominal, z_nominal, controls, l, k, a, b, h, uncertainty, persistent, world_sensor, seed, first_run, n_runs, keep_trajectories))]
    #[allow(clippy::too_many_arguments)]
    fn monte_carlo<'py>(
        &self,
        py: Python<'py>,
        start: &State,
        x_nominal: PyReadonlyArray2<'py, f64>,
        z_nominal: PyReadonlyArray2<'py, f64>,
        controls: PyReadonlyArray2<'py, f64>,
        l: numpy::PyReadonlyArray3<'py, f64>,
        k: numpy::PyReadonlyArray3<'py, f64>,
        a: numpy::PyReadonlyArray3<'py, f64>,
        b: numpy::PyReadonlyArray3<'py, f64>,
        h: numpy::PyReadonlyArray3<'py, f64>,
        uncertainty: Vec<f64>,
        persistent: bool,
        world_sensor: bool,
        seed: u64,
        first_run: u64,
        n_runs: usize,
        keep_trajectories: usize,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        use needle_core::montecarlo::{monte_carlo, Controller, NoiseMode, Uncertainty};
        let u = array2::<9>("uncertainty", &uncertainty)?;
        let unc = Uncertainty {
            log_sigma_youngs_modulus: u[0],
            sigma_poisson_ratio: u[1],
            log_sigma_friction: u[2],
            log_sigma_cutting_force: u[3],
            sigma_insertion: u[4],
            sigma_curvature: u[5],
            imaging_noise: u[6],
            initial_position: u[7],
            initial_heading: u[8],
        };
        if x_nominal.shape()[1] != 4 {
            return Err(PyValueError::new_err("x_nominal: expected shape (T+1, 4)"));
        }
        let xs: Vec<[f64; 4]> = x_nominal.as_array().rows().into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect();
        let zs: Vec<Vec<f64>> = z_nominal.as_array().rows().into_iter().map(|r| r.to_vec()).collect();
        let controls = points("controls", &controls)?;
        let flat = |x: &numpy::PyReadonlyArray3<'py, f64>| x.as_array().iter().copied().collect::<Vec<f64>>();
        let ctrl = Controller { n: a.shape()[1], p: h.shape()[1], l: flat(&l), k: flat(&k), a: flat(&a), b: flat(&b), h: flat(&h) };
        let mode = if persistent { NoiseMode::Persistent } else { NoiseMode::PerStage };
        let sim = &self.inner;
        let y0 = &start.inner;
        let runs = py
            .detach(|| monte_carlo(sim, y0, &xs, &zs, &controls, &ctrl, &unc, mode, world_sensor, seed, first_run, n_runs, keep_trajectories))
            .map_err(to_py)?;
        let d = pyo3::types::PyDict::new(py);
        let n = runs.len();
        let col = |f: &dyn Fn(&needle_core::montecarlo::RunOutcome) -> bool| runs.iter().map(f).collect::<Vec<bool>>();
        d.set_item("success", PyArray1::from_vec(py, col(&|r| r.success)))?;
        d.set_item("collided", PyArray1::from_vec(py, col(&|r| r.collided)))?;
        d.set_item("exited", PyArray1::from_vec(py, col(&|r| r.exited)))?;
        d.set_item("in_target", PyArray1::from_vec(py, col(&|r| r.in_target)))?;
        d.set_item("collision_obstacle", PyArray1::from_vec(py, runs.iter().map(|r| r.collision.map_or(-1, |c| c.0 as i64)).collect()))?;
        d.set_item("collision_stage", PyArray1::from_vec(py, runs.iter().map(|r| r.collision.map_or(-1, |c| c.1 as i64)).collect()))?;
        d.set_item("final_deviation", Array2::from_shape_fn((n, 4), |(i, j)| runs[i].final_deviation[j]).into_pyarray(py))?;
        let kept: Vec<&Vec<[f64; 4]>> = runs.iter().filter_map(|r| r.trajectory.as_ref()).collect();
        let t1 = xs.len();
        let traj = numpy::ndarray::Array3::from_shape_fn((kept.len(), t1, 4), |(i, t, j)| kept[i][t][j]);
        d.set_item("trajectories", traj.into_pyarray(py))?;
        Ok(d)
    }

    /// The state with its reduced state replaced by x (4,) (DESIGN §5 perturbations).
    fn with_reduced(&self, state: &State, x: PyReadonlyArray1<'_, f64>) -> PyResult<State> {
        let x = array2::<4>("x", x.as_slice()?)?;
        let y = self.inner.with_reduced(&state.inner, x).map_err(to_py)?;
        Ok(State::new(&self.inner, y, None))
    }

    /// Reduced tissue-frame state x = (P_tip, Θ, L), (4,).
    fn reduced<'py>(&self, py: Python<'py>, state: &State) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.inner.check_state(&state.inner).map_err(to_py)?;
        Ok(PyArray1::from_slice(py, &self.inner.reduced(&state.inner)))
    }

    /// Noise-free observation: tissue sensor (2,) or world sensor (4,).
    fn observe<'py>(&self, py: Python<'py>, state: &State, world: bool) -> PyResult<Bound<'py, PyArray1<f64>>> {
        self.inner.check_state(&state.inner).map_err(to_py)?;
        Ok(PyArray1::from_vec(py, self.inner.observe(&state.inner, world)))
    }

    /// World positions of the nodes under the state's displacements, (n, 2).
    fn deformed_nodes<'py>(&self, py: Python<'py>, state: &State) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.inner.check_state(&state.inner).map_err(to_py)?;
        Ok(points_to_py(py, &self.inner.deformed_nodes(&state.inner)))
    }

    /// World positions of material points (k, 2) under the state's displacements (points
    /// outside the tissue do not move).
    fn world_points<'py>(&self, py: Python<'py>, state: &State, points_: PyReadonlyArray2<'py, f64>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.inner.check_state(&state.inner).map_err(to_py)?;
        let p = points("points", &points_)?;
        let u = &state.inner.displacements;
        let w: Vec<Vec2> = p.iter().map(|&q| self.inner.world(u, &self.inner.material_point(q))).collect();
        Ok(points_to_py(py, &w))
    }

    /// World length of the shaft under the state's displacements, mm.
    fn needle_world_length(&self, state: &State) -> PyResult<f64> {
        self.inner.check_state(&state.inner).map_err(to_py)?;
        Ok(self.inner.needle_world_length(&state.inner))
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(mesh_polygon, m)?)?;
    m.add_function(wrap_pyfunction!(solve_static, m)?)?;
    m.add_class::<State>()?;
    m.add_class::<Simulator>()?;
    m.add("PARAMETER_NAMES", PARAMETER_NAMES.to_vec())?;
    geometry::register(m)?;
    Ok(())
}
