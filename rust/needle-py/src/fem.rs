//! The FEM solve and the mesher, exposed for verification (`needle_py.fem`).

use crate::convert::{field_to_py, mesh_from_arrays, points_of, points_to_py};
use crate::errors::{to_py, value_error};
use needle_core::fem::Elasticity;
use needle_core::mesh::Mesh;
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::prelude::*;
use std::sync::Arc;

/// Nodes (n, 2) and triangles (m, 3) of a mesh, as numpy arrays.
type MeshArrays<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<i64>>);

/// Meshes a simple polygon: returns (nodes (n, 2), triangles (m, 3)).
#[pyfunction]
pub(crate) fn mesh_polygon<'py>(
    py: Python<'py>,
    polygon: PyReadonlyArray2<'py, f64>,
    element_size: f64,
) -> PyResult<MeshArrays<'py>> {
    let poly = points_of("polygon", &polygon)?;
    let mesh = py
        .detach(|| Mesh::from_polygon(&poly, element_size))
        .map_err(to_py)?;
    let tris = Array2::from_shape_fn((mesh.triangles.len(), 3), |(i, j)| mesh.triangles[i][j] as i64);
    Ok((points_to_py(py, &mesh.nodes), tris.into_pyarray(py)))
}

/// Static plane-strain solve: displacements (n, 2).
#[pyfunction]
#[pyo3(signature = (nodes, triangles, youngs_modulus, poisson_ratio, fixed_nodes, nodal_forces, fixed_values=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn solve_static<'py>(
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
        .map(|&v| {
            if v < 0 || v >= n {
                Err(value_error("fixed_nodes", format!("node {v} out of range")))
            } else {
                Ok(v as usize)
            }
        })
        .collect::<PyResult<_>>()?;
    let forces: Vec<f64> = points_of("nodal_forces", &nodal_forces)?
        .into_iter()
        .flatten()
        .collect();
    let prescribed: Option<Vec<f64>> = fixed_values
        .map(|a| points_of("fixed_values", &a).map(|p| p.into_iter().flatten().collect()))
        .transpose()?;
    let mesh = Arc::new(mesh_from_arrays(&nodes, &triangles)?);
    let u = py
        .detach(|| {
            Elasticity::new(mesh, &fixed)?.solve_with_prescribed(
                youngs_modulus,
                poisson_ratio,
                &forces,
                prescribed.as_deref(),
            )
        })
        .map_err(to_py)?;
    Ok(field_to_py(py, &u))
}
