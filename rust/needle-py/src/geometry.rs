//! Bindings of `needle_core::convexify`: numpy <-> core types, GIL release, error mapping only.

use crate::convert::points_of;
use crate::errors::{to_py, value_error};
use needle_core::convexify::{ConvexifyOptions, Geometry, Source};
use needle_core::mesh::Vec2;
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;

/// Half-planes as numpy arrays: a (k, 2) unit normals, b (k,), source (k,) (obstacle index, −1 for
/// the tissue), sigmas (k,) standardized distances, fraction (k,) point along the cut.
type Planes<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
);

fn point(field: &str, a: &PyReadonlyArray1<'_, f64>) -> PyResult<Vec2> {
    let a = a.as_array();
    if a.len() != 2 {
        return Err(value_error(
            field,
            format!("expected shape (2,), got ({},)", a.len()),
        ));
    }
    Ok([a[0], a[1]])
}

fn cov2(field: &str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<[[f64; 2]; 2]> {
    if a.shape() != [2, 2] {
        return Err(value_error(
            field,
            format!("expected shape (2, 2), got {:?}", a.shape()),
        ));
    }
    let a = a.as_array();
    Ok([[a[[0, 0]], a[[0, 1]]], [a[[1, 0]], a[[1, 1]]]])
}

fn source_index(s: Source) -> i64 {
    match s {
        Source::Obstacle(i) => i as i64,
        Source::Tissue => -1,
    }
}

fn planes_to_py<'py>(py: Python<'py>, rows: &[(Source, Vec2, f64, f64, f64)]) -> Planes<'py> {
    (
        Array2::from_shape_fn((rows.len(), 2), |(i, j)| rows[i].1[j]).into_pyarray(py),
        PyArray1::from_vec(py, rows.iter().map(|r| r.2).collect()),
        PyArray1::from_vec(py, rows.iter().map(|r| source_index(r.0)).collect()),
        PyArray1::from_vec(py, rows.iter().map(|r| r.3).collect()),
        PyArray1::from_vec(py, rows.iter().map(|r| r.4).collect()),
    )
}

/// Static obstacle polygons and the tissue outline, for local convexification (model §7 step 1).
#[pyclass(module = "needle_py._core", frozen)]
struct ObstacleGeometry {
    inner: Geometry,
}

#[pymethods]
impl ObstacleGeometry {
    #[new]
    #[pyo3(signature = (obstacles, tissue=None))]
    fn new(
        obstacles: Vec<PyReadonlyArray2<'_, f64>>,
        tissue: Option<PyReadonlyArray2<'_, f64>>,
    ) -> PyResult<Self> {
        let obstacles = obstacles
            .iter()
            .enumerate()
            .map(|(i, o)| points_of(&format!("obstacles[{i}]"), o))
            .collect::<PyResult<Vec<_>>>()?;
        let tissue = tissue.map(|t| points_of("tissue", &t)).transpose()?;
        Ok(Self {
            inner: Geometry::new(&obstacles, tissue.as_deref()).map_err(to_py)?,
        })
    }

    #[getter]
    fn n_obstacles(&self) -> usize {
        self.inner.n_obstacles()
    }

    /// Half-planes a p <= b around p ~ N(mean (2,), cov (2, 2)): (a, b, source, sigmas, fraction),
    /// fraction all 1.
    #[pyo3(signature = (mean, cov, max_sigma=needle_core::convexify::DEFAULT_MAX_SIGMA, include_tissue=true))]
    fn convexify<'py>(
        &self,
        py: Python<'py>,
        mean: PyReadonlyArray1<'py, f64>,
        cov: PyReadonlyArray2<'py, f64>,
        max_sigma: f64,
        include_tissue: bool,
    ) -> PyResult<Planes<'py>> {
        let (mean, cov) = (point("mean", &mean)?, cov2("cov", &cov)?);
        let g = &self.inner;
        let h = py
            .detach(|| g.convexify(mean, &cov, max_sigma, include_tissue))
            .map_err(to_py)?;
        Ok(planes_to_py(
            py,
            &h.iter()
                .map(|h| (h.source, h.normal, h.offset, h.sigmas, 1.0))
                .collect::<Vec<_>>(),
        ))
    }

    /// Constraints a x̄ <= b on the stage-t tip deviation covering the cut start (2,) -> end (2,)
    /// for x̄ ~ N(deviation_mean (2,), cov (2, 2)), the obstacles swept along the cut or (sweep=False)
    /// convexified at points_per_segment points: (a, b, source, sigmas, fraction).
    #[pyo3(signature = (start, end, deviation_mean, cov, points_per_segment=needle_core::convexify::DEFAULT_POINTS_PER_SEGMENT, max_sigma=needle_core::convexify::DEFAULT_MAX_SIGMA, sweep=true))]
    #[allow(clippy::too_many_arguments)]
    fn segment_constraints<'py>(
        &self,
        py: Python<'py>,
        start: PyReadonlyArray1<'py, f64>,
        end: PyReadonlyArray1<'py, f64>,
        deviation_mean: PyReadonlyArray1<'py, f64>,
        cov: PyReadonlyArray2<'py, f64>,
        points_per_segment: usize,
        max_sigma: f64,
        sweep: bool,
    ) -> PyResult<Planes<'py>> {
        let (start, end, m, cov) = (
            point("start", &start)?,
            point("end", &end)?,
            point("deviation_mean", &deviation_mean)?,
            cov2("cov", &cov)?,
        );
        let options = ConvexifyOptions {
            max_sigma,
            points_per_segment,
            sweep,
        };
        let g = &self.inner;
        let c = py
            .detach(|| g.segment_constraints(start, end, m, &cov, &options))
            .map_err(to_py)?;
        Ok(planes_to_py(
            py,
            &c.iter()
                .map(|c| (c.source, c.normal, c.offset, c.sigmas, c.fraction))
                .collect::<Vec<_>>(),
        ))
    }
}

/// Adds this module's classes to the extension module.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<ObstacleGeometry>()
}
