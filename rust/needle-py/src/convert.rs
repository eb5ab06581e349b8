//! Every conversion between Python objects and core types, in one place (after polars'
//! `conversion/`): `Wrap<T>` reads a core value from a Python object; the `*_to_py` functions
//! write core values as numpy arrays.

use crate::errors::{to_py, value_error};
use needle_core::collision::{Polygon, Target};
use needle_core::mesh::{Mesh, Vec2};
use needle_core::montecarlo::NoiseMode;
use needle_core::observation::Sensor;
use needle_core::{NeedleConfig, Parameters, SceneConfig, Uncertainty, PARAMETER_NAMES, UNCERTAINTY_NAMES};
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

/// A core value read from a Python object.
pub(crate) struct Wrap<T>(pub T);

/// `obj.name` for an object, `obj[name]` for a mapping: a scene reads the same from a `Scene` and
/// from its `to_dict()`. None (or absent) gives None.
fn field_opt<'py>(obj: &Bound<'py, PyAny>, name: &str) -> Option<Bound<'py, PyAny>> {
    let v = match obj.cast::<PyDict>() {
        Ok(d) => d.get_item(name).ok().flatten(),
        Err(_) => obj.getattr(name).ok(),
    };
    v.filter(|v| !v.is_none())
}

fn field<'py>(obj: &Bound<'py, PyAny>, name: &str, path: &str) -> PyResult<Bound<'py, PyAny>> {
    field_opt(obj, name).ok_or_else(|| value_error(&format!("{path}.{name}"), "missing"))
}

fn float(obj: &Bound<'_, PyAny>, name: &str, path: &str) -> PyResult<f64> {
    field(obj, name, path)?
        .extract::<f64>()
        .map_err(|_| value_error(&format!("{path}.{name}"), "expected a number"))
}

/// An (n, 2) float array, from a numpy array or nested sequences.
pub(crate) fn points(field: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<Vec2>> {
    let np = obj.py().import("numpy")?;
    let a = np
        .call_method1("asarray", (obj, "float64"))
        .map_err(|_| value_error(field, "expected an (n, 2) array of numbers"))?;
    let a: PyReadonlyArray2<f64> = a
        .extract()
        .map_err(|_| value_error(field, "expected an (n, 2) array of numbers"))?;
    points_of(field, &a)
}

/// A point (2,), from a numpy array or a sequence.
pub(crate) fn point(field: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec2> {
    let p = points(
        field,
        &obj.py()
            .import("numpy")?
            .call_method1("reshape", (obj, (-1, 2)))
            .map_err(|_| value_error(field, "expected 2 numbers"))?,
    )?;
    match p[..] {
        [q] => Ok(q),
        _ => Err(value_error(field, "expected 2 numbers")),
    }
}

pub(crate) fn points_of(field: &str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<Vec2>> {
    rows_of(field, a)
}

/// The rows of an (n, N) float array.
pub(crate) fn rows_of<const N: usize>(field: &str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<[f64; N]>> {
    if a.shape()[1] != N {
        return Err(value_error(
            field,
            format!("expected shape (n, {N}), got {:?}", a.shape()),
        ));
    }
    Ok(a.as_array()
        .rows()
        .into_iter()
        .map(|r| std::array::from_fn(|k| r[k]))
        .collect())
}

/// The rows of an (m, N) index array, each index in [0, `n`).
pub(crate) fn index_rows_of<const N: usize>(
    field: &str,
    a: &PyReadonlyArray2<'_, i64>,
    n: usize,
) -> PyResult<Vec<[usize; N]>> {
    if a.shape()[1] != N {
        return Err(value_error(
            field,
            format!("expected shape (m, {N}), got {:?}", a.shape()),
        ));
    }
    let mut rows = Vec::with_capacity(a.shape()[0]);
    for r in a.as_array().rows() {
        if r.iter().any(|&v| v < 0 || v >= n as i64) {
            return Err(value_error(field, "node index out of range"));
        }
        rows.push(std::array::from_fn(|k| r[k] as usize));
    }
    Ok(rows)
}

pub(crate) fn fixed<const N: usize>(field: &str, a: &[f64]) -> PyResult<[f64; N]> {
    a.try_into()
        .map_err(|_| value_error(field, format!("expected {N} values, got {}", a.len())))
}

impl<'a, 'py> FromPyObject<'a, 'py> for Wrap<SceneConfig> {
    type Error = PyErr;

    /// A `needle_py.Scene` or its `to_dict()`.
    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        let scene = obj.to_owned();
        let tissue = field(&scene, "tissue", "scene")?;
        let needle = field(&scene, "needle", "scene")?;
        let target = field(&scene, "target", "scene")?;
        let entry = point("needle.entry", &field(&needle, "entry", "needle")?)?;
        let fixed_edges: Vec<usize> = field(&tissue, "fixed_edges", "tissue")?
            .extract()
            .map_err(|_| value_error("tissue.fixed_edges", "expected edge indices >= 0"))?;
        let obstacles = field(&scene, "obstacles", "scene")?
            .try_iter()?
            .enumerate()
            .map(|(i, o)| {
                Ok(Polygon::new(&points(
                    &format!("obstacles[{i}].polygon"),
                    &field(&o?, "polygon", &format!("obstacles[{i}]"))?,
                )?))
            })
            .collect::<PyResult<Vec<_>>>()?;
        let target = match (field_opt(&target, "polygon"), field_opt(&target, "radius")) {
            (Some(p), None) => Target::Polygon(Polygon::new(&points("target.polygon", &p)?)),
            (None, Some(r)) => {
                let center = point("target.center", &field(&target, "center", "target")?)?;
                Target::Disc {
                    center,
                    radius: r
                        .extract()
                        .map_err(|_| value_error("target.radius", "expected a number"))?,
                }
            }
            _ => {
                return Err(value_error(
                    "target",
                    "give exactly one of a radius (disc) or a polygon",
                ))
            }
        };
        let uncertainty = match field_opt(&scene, "uncertainty") {
            None => Uncertainty::default(),
            Some(u) => {
                let mut a = [0.0; 9];
                for (v, name) in a.iter_mut().zip(UNCERTAINTY_NAMES) {
                    *v = float(&u, name, "uncertainty")?;
                }
                Uncertainty::from_array(a).map_err(to_py)?
            }
        };
        Ok(Wrap(SceneConfig {
            tissue: points("tissue.polygon", &field(&tissue, "polygon", "tissue")?)?,
            element_size: float(&tissue, "element_size", "tissue")?,
            fixed_edges,
            needle: NeedleConfig {
                entry,
                heading: float(&needle, "heading", "needle")?,
                max_curvature: float(&needle, "max_curvature", "needle")?,
                insertion_min: float(&needle, "insertion_min", "needle")?,
                insertion_max: float(&needle, "insertion_max", "needle")?,
                kernel_radius: float(&needle, "kernel_radius", "needle")?,
            },
            nominal: Parameters {
                youngs_modulus: float(&tissue, "youngs_modulus", "tissue")?,
                poisson_ratio: float(&tissue, "poisson_ratio", "tissue")?,
                friction: float(&needle, "friction", "needle")?,
                cutting_force: float(&needle, "cutting_force", "needle")?,
                insertion_error: 0.0,
                curvature_error: 0.0,
            },
            obstacles,
            target,
            uncertainty,
        }))
    }
}

/// A mesh given as (nodes (n, 2) float, triangles (m, 3) int).
impl<'a, 'py> FromPyObject<'a, 'py> for Wrap<Mesh> {
    type Error = PyErr;

    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        let (nodes, triangles): (PyReadonlyArray2<f64>, PyReadonlyArray2<i64>) = obj
            .extract()
            .map_err(|_| value_error("mesh", "expected (nodes (n, 2) float64, triangles (m, 3) int64)"))?;
        mesh_from_arrays(&nodes, &triangles).map(Wrap)
    }
}

/// A validated core mesh from node (n, 2) and triangle (m, 3) arrays.
pub(crate) fn mesh_from_arrays(
    nodes: &PyReadonlyArray2<'_, f64>,
    triangles: &PyReadonlyArray2<'_, i64>,
) -> PyResult<Mesh> {
    let nodes = points_of("mesh.nodes", nodes)?;
    let tris = index_rows_of::<3>("mesh.triangles", triangles, nodes.len())?;
    Mesh::new(nodes, tris).map_err(|e| to_py(e.under("mesh")))
}

impl<'a, 'py> FromPyObject<'a, 'py> for Wrap<Sensor> {
    type Error = PyErr;

    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        let s = obj
            .cast::<PyString>()
            .map_err(|_| value_error("sensor", "expected 'tissue' or 'world'"))?;
        Sensor::from_name(&s.to_cow()?).map(Wrap).map_err(to_py)
    }
}

impl<'a, 'py> FromPyObject<'a, 'py> for Wrap<NoiseMode> {
    type Error = PyErr;

    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        let s = obj
            .cast::<PyString>()
            .map_err(|_| value_error("mode", "expected 'persistent' or 'per_stage'"))?;
        NoiseMode::from_name(&s.to_cow()?).map(Wrap).map_err(to_py)
    }
}

/// Parameter rows (k, 6) in [`PARAMETER_NAMES`] order, each validated.
pub(crate) fn parameter_rows(a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<Parameters>> {
    parameter_rows_of(a, &PARAMETER_NAMES, Parameters::from_slice)
}

/// Rows (k, len(names)) of a parameter schedule, each read by `parse` (which names a bad value).
pub(crate) fn parameter_rows_of<P>(
    a: &PyReadonlyArray2<'_, f64>,
    names: &[&str],
    parse: fn(&[f64]) -> needle_core::Result<P>,
) -> PyResult<Vec<P>> {
    if a.shape()[1] != names.len() {
        return Err(value_error(
            "s",
            format!("expected shape (k, {}), got {:?}", names.len(), a.shape()),
        ));
    }
    a.as_array()
        .rows()
        .into_iter()
        .map(|r| parse(&r.to_vec()).map_err(to_py))
        .collect()
}

pub(crate) fn points_to_py<'py>(py: Python<'py>, p: &[Vec2]) -> Bound<'py, PyArray2<f64>> {
    rows_to_py(py, p)
}

/// Rows of N as (k, N).
pub(crate) fn rows_to_py<'py, const N: usize>(py: Python<'py>, p: &[[f64; N]]) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((p.len(), N), |(i, j)| p[i][j]).into_pyarray(py)
}

/// A flat interleaved field (x0, y0, x1, …) as (n, 2).
pub(crate) fn field_to_py<'py>(py: Python<'py>, u: &[f64]) -> Bound<'py, PyArray2<f64>> {
    field_rows_to_py(py, u, 2)
}

/// A flat interleaved field of `dim` components per node as (n, dim).
pub(crate) fn field_rows_to_py<'py>(py: Python<'py>, u: &[f64], dim: usize) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((u.len() / dim, dim), |(i, j)| u[dim * i + j]).into_pyarray(py)
}

/// A sequence of equally shaped nalgebra matrices as (T, rows, cols).
pub(crate) fn matrices_to_py<'py, R, C, S>(
    py: Python<'py>,
    m: &[needle_core::nalgebra::Matrix<f64, R, C, S>],
    rows: usize,
    cols: usize,
) -> Bound<'py, PyArray3<f64>>
where
    R: needle_core::nalgebra::Dim,
    C: needle_core::nalgebra::Dim,
    S: needle_core::nalgebra::RawStorage<f64, R, C>,
{
    Array3::from_shape_fn((m.len(), rows, cols), |(t, i, j)| m[t][(i, j)]).into_pyarray(py)
}
