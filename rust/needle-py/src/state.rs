//! `_core.State`: a read-only view of a core [`Snapshot`], and its pickle (the core codec).

use crate::convert::{field_to_py, points_to_py};
use crate::errors::to_py;
use needle_core::Snapshot;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

/// A full simulator state: immutable; its world quantities were computed when it was made.
#[pyclass(module = "needle_py._core", frozen)]
#[derive(Clone)]
pub(crate) struct State {
    pub(crate) inner: Snapshot,
}

impl State {
    pub(crate) fn core(&self) -> &needle_core::State {
        &self.inner.state
    }

    /// A partial state's field is not all there: what reads it without the simulator refuses.
    fn exact_field(&self) -> PyResult<()> {
        if self.core().partial.is_some() {
            return Err(crate::errors::value_error(
                "state",
                "is a planner's partial state: replay its plan (Simulator.rollout) for the full field",
            ));
        }
        Ok(())
    }
}

impl From<Snapshot> for State {
    fn from(inner: Snapshot) -> Self {
        Self { inner }
    }
}

#[pymethods]
impl State {
    /// Stage index t (number of steps taken).
    #[getter]
    fn stage(&self) -> usize {
        self.core().stage
    }
    /// Inserted length L, mm.
    #[getter]
    fn inserted_length(&self) -> f64 {
        self.core().inserted_length
    }
    /// Material-frame heading Θ of the channel at the tip, rad.
    #[getter]
    fn heading(&self) -> f64 {
        self.core().heading
    }
    /// World tip pose (x, y, heading): φ(P_tip) and the direction of F̄τ.
    #[getter]
    fn tip_pose<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.inner.tip_pose)
    }
    /// Tip position in the tissue's material frame, mm.
    #[getter]
    fn tip_material<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.core().tip().pos)
    }
    /// Nodal displacements U, (n_nodes, 2), mm (zeros in rigid mode).
    #[getter]
    fn displacements<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        self.exact_field()?;
        let u = &self.core().displacements;
        if u.is_empty() {
            return Ok(field_to_py(py, &vec![0.0; 2 * self.inner.n_nodes]));
        }
        Ok(field_to_py(py, u))
    }
    /// Whether this is a planner's state on a growing band, whose field is exact only near the
    /// explored region (the simulator rebuilds it, one solve, wherever the whole field is read).
    #[getter]
    fn is_partial(&self) -> bool {
        self.core().partial.is_some()
    }
    /// Shaft points P_0 … P_k in material coordinates, (k+1, 2).
    fn shaft_material<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_to_py(py, &self.core().shaft.iter().map(|p| p.pos).collect::<Vec<_>>())
    }
    /// Material arc length of each cut (P_{i-1}, P_i), (k,), mm.
    fn cut_lengths<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, &self.core().cuts)
    }
    /// Shaft points in the world, φ(P_0) … φ(P_k), (k+1, 2).
    fn shaft_world<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_to_py(py, &self.inner.shaft_world)
    }
    #[getter]
    fn collided(&self) -> bool {
        self.inner.outcome.collided
    }
    /// Index of the first obstacle hit, or None.
    #[getter]
    fn collision_obstacle(&self) -> Option<usize> {
        self.inner.outcome.collision.map(|c| c.0)
    }
    /// Stage whose cut first hit an obstacle (0-based), or None.
    #[getter]
    fn collision_stage(&self) -> Option<usize> {
        self.inner.outcome.collision.map(|c| c.1)
    }
    #[getter]
    fn exited(&self) -> bool {
        self.inner.outcome.exited
    }
    /// The tip ended some stage in the target (sticky).
    #[getter]
    fn reached(&self) -> bool {
        self.inner.outcome.reached
    }
    /// The tip lies in the target now.
    #[getter]
    fn in_target(&self) -> bool {
        self.inner.outcome.in_target
    }
    /// The success rule (model §7): no collision, never out of the tissue, the tip in the target.
    #[getter]
    fn success(&self) -> bool {
        self.inner.outcome.success()
    }
    /// The control (δ, c) actually applied by the step that made this state, or None.
    #[getter]
    fn control(&self) -> Option<(f64, f64)> {
        self.inner.step.map(|s| (s.control[0], s.control[1]))
    }
    /// Whether that step clamped the requested control to its bounds.
    #[getter]
    fn clamped(&self) -> bool {
        self.inner.step.is_some_and(|s| s.clamped)
    }
    /// Bytes this state holds (displacements, shaft and fields).
    #[getter]
    fn nbytes(&self) -> usize {
        self.core().nbytes()
    }
    /// Fingerprint of the simulator that made this state.
    #[getter]
    fn simulator_id(&self) -> u64 {
        self.core().sim_id
    }
    fn __eq__(&self, other: &Self) -> bool {
        self.inner.state == other.inner.state
    }
    fn __repr__(&self) -> String {
        let (y, o) = (self.core(), &self.inner.outcome);
        let p = y.tip().pos;
        format!(
            "State(stage={}, L={:.3}, tip_material=({:.3}, {:.3}), collided={}, exited={}, reached={})",
            y.stage, y.inserted_length, p[0], p[1], o.collided, o.exited, o.reached
        )
    }
    fn __reduce__<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyAny>, (Bound<'py, PyBytes>,))> {
        self.exact_field()?;
        let restore = py
            .import("needle_py._core")?
            .getattr("State")?
            .getattr("_from_bytes")?;
        Ok((restore, (PyBytes::new(py, &self.inner.encode()),)))
    }
    /// Decodes a pickled state; a corrupted one is a `ValueError`.
    #[staticmethod]
    fn _from_bytes(data: &[u8]) -> PyResult<Self> {
        Snapshot::decode(data).map(Self::from).map_err(to_py)
    }
}
