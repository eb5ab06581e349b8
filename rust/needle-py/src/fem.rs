//! The FEM solve and the mesher, exposed for verification (`needle_py.fem`).

use crate::convert::{
    field_rows_to_py, field_to_py, index_rows_of, mesh_from_arrays, points_of, points_to_py, rows_of,
};
use crate::errors::{to_py, value_error};
use needle_core::fem::Elasticity;
use needle_core::mesh::Mesh;
use needle_core::tet::TetMesh;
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
    let fixed = indices_below("fixed_nodes", "node", &fixed_nodes, nodes.shape()[0])?;
    let forces = flat_rows::<2>("nodal_forces", &nodal_forces)?;
    let prescribed = fixed_values
        .map(|a| flat_rows::<2>("fixed_values", &a))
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

/// Static 3-D solve on P1 tetrahedra: (displacements (n, 3), how many inverted tetrahedra were
/// reoriented). Mesh checks, assembly, factorisation and solve run without the GIL.
#[pyfunction]
#[pyo3(signature = (nodes, tetrahedra, youngs_modulus, poisson_ratio, fixed_dofs, nodal_forces, fixed_values=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn solve_static_tetrahedra<'py>(
    py: Python<'py>,
    nodes: PyReadonlyArray2<'py, f64>,
    tetrahedra: PyReadonlyArray2<'py, i64>,
    youngs_modulus: f64,
    poisson_ratio: f64,
    fixed_dofs: PyReadonlyArray1<'py, i64>,
    nodal_forces: PyReadonlyArray2<'py, f64>,
    fixed_values: Option<PyReadonlyArray2<'py, f64>>,
) -> PyResult<(Bound<'py, PyArray2<f64>>, usize)> {
    let points = rows_of::<3>("mesh.nodes", &nodes)?;
    let tets = index_rows_of::<4>("mesh.tetrahedra", &tetrahedra, points.len())?;
    let fixed = indices_below("fixed_dofs", "dof", &fixed_dofs, 3 * points.len())?;
    let forces = flat_rows::<3>("nodal_forces", &nodal_forces)?;
    let prescribed = fixed_values
        .map(|a| flat_rows::<3>("fixed_values", &a))
        .transpose()?;
    let (u, reoriented) = py
        .detach(|| {
            let mesh = Arc::new(TetMesh::new(points, tets).map_err(|e| e.under("mesh"))?);
            let reoriented = mesh.reoriented;
            let u = Elasticity::with_fixed_dofs(mesh, &fixed)?.solve_with_prescribed(
                youngs_modulus,
                poisson_ratio,
                &forces,
                prescribed.as_deref(),
            )?;
            Ok::<_, needle_core::CoreError>((u, reoriented))
        })
        .map_err(to_py)?;
    Ok((field_rows_to_py(py, &u, 3), reoriented))
}

/// Indices in [0, `n`) from a (k,) array; an index outside is refused as "`what` v out of range".
fn indices_below(field: &str, what: &str, a: &PyReadonlyArray1<'_, i64>, n: usize) -> PyResult<Vec<usize>> {
    a.as_array()
        .iter()
        .map(|&v| {
            if v < 0 || v >= n as i64 {
                Err(value_error(field, format!("{what} {v} out of range")))
            } else {
                Ok(v as usize)
            }
        })
        .collect()
}

/// An (n, N) float array flattened row by row: a field with N components per node.
fn flat_rows<const N: usize>(field: &str, a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<f64>> {
    Ok(rows_of::<N>(field, a)?.into_iter().flatten().collect())
}
