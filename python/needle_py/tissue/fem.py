"""P1 finite elements, exposed for verification against analytic solutions and other FEM libraries:
plane-strain triangles (the simulator's tissue, model §4) and 3-D tetrahedra (model §13), both solved by
the same Rust operator."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

import needle_py._core as _core

from .._util.arrays import float_array, index_array, real_number


def solve_static(
    nodes: Any,
    triangles: Any,
    youngs_modulus: float,
    poisson_ratio: float,
    fixed_nodes: Any,
    nodal_forces: Any,
    fixed_values: Any = None,
    fixed_components: Any = None,
) -> NDArray[np.float64]:
    """Static linear-elastic displacements of a P1 mesh: plane-strain triangles, or tetrahedra in 3-D.

    The dimension d follows the elements: (m, 3) triangles with (n, 2) nodes, or (m, 4) tetrahedra with
    (n, 3) nodes (isotropic 3-D elasticity, model §13).

    Parameters
    ----------
    nodes : (n, d) float
        Node positions, mm.
    triangles : (m, 3) int or (m, 4) int
        Node indices. Triangles must be counter-clockwise (clockwise or degenerate ones are rejected);
        inverted tetrahedra (negative volume) are reoriented with a warning giving their count,
        degenerate (flat) ones are rejected.
    youngs_modulus : float
        E, MPa, > 0.
    poisson_ratio : float
        ν in (-1, 0.5).
    fixed_nodes : (k,) int
        Dirichlet nodes, at zero unless ``fixed_values`` is given.
    nodal_forces : (n, d) float
        Nodal forces: N per mm of thickness (2-D), N (3-D).
    fixed_values : (n, d) float, optional
        Prescribed displacements; only the held components of ``fixed_nodes`` are read.
    fixed_components : (k, 3) bool, optional
        Tetrahedra only: which components of each fixed node are held (a roller holds one); every
        component by default.

    Returns
    -------
    (n, d) float
        Nodal displacements, mm.
    """
    try:
        tetrahedral = np.shape(triangles)[1:] == (4,)
    except ValueError:  # ragged: the 2-D checks name it
        tetrahedral = False
    e = real_number("youngs_modulus", youngs_modulus)
    nu = real_number("poisson_ratio", poisson_ratio)
    if tetrahedral:
        return _solve_tetrahedra(
            nodes, triangles, e, nu, fixed_nodes, nodal_forces, fixed_values, fixed_components
        )
    if fixed_components is not None:
        raise ValueError("fixed_components: rollers are built for tetrahedral meshes only")
    nodes = float_array("nodes", nodes, (None, 2))
    n = nodes.shape[0]
    triangles = index_array("triangles", triangles, (None, 3))
    fixed = index_array("fixed_nodes", fixed_nodes, (None,))
    forces = float_array("nodal_forces", nodal_forces, (n, 2))
    values = None if fixed_values is None else float_array("fixed_values", fixed_values, (n, 2))
    return _core.solve_static(nodes, triangles, e, nu, fixed, forces, values)


def _solve_tetrahedra(
    nodes: Any,
    tetrahedra: Any,
    e: float,
    nu: float,
    fixed_nodes: Any,
    nodal_forces: Any,
    fixed_values: Any,
    fixed_components: Any,
) -> NDArray[np.float64]:
    """:func:`solve_static` on (m, 4) tetrahedra: the held dofs node · 3 + component."""
    nodes = float_array("nodes", nodes, (None, 3))
    n = nodes.shape[0]
    tets = index_array("tetrahedra", tetrahedra, (None, 4))
    fixed = index_array("fixed_nodes", fixed_nodes, (None,))
    forces = float_array("nodal_forces", nodal_forces, (n, 3))
    values = None if fixed_values is None else float_array("fixed_values", fixed_values, (n, 3))
    if fixed_components is None:
        held = np.ones((fixed.size, 3), dtype=bool)
    else:
        held = np.asarray(fixed_components)
        if held.dtype != np.bool_ or held.shape != (fixed.size, 3):
            raise ValueError(
                f"fixed_components: expected a ({fixed.size}, 3) bool array, got {held.dtype} {held.shape}"
            )
    if fixed.size and (fixed.min() < 0 or fixed.max() >= n):
        bad = fixed[(fixed < 0) | (fixed >= n)][0]
        raise ValueError(f"fixed_nodes: node {bad} out of range ({n} nodes)")
    dofs = np.unique((3 * fixed[:, None] + np.arange(3))[held])
    if dofs.size == 0:
        raise ValueError("fixed_nodes: no node is fixed: the stiffness matrix is singular")
    if dofs.size == 3 * n:
        raise ValueError("fixed_nodes: every node is fixed")
    u, reoriented = _core.solve_static_tetrahedra(nodes, tets, e, nu, dofs, forces, values)
    if reoriented:
        warnings.warn(
            f"tetrahedra: {reoriented} inverted tetrahedra (negative volume) reoriented", stacklevel=3
        )
    return u


def mesh_polygon(polygon: Any, element_size: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Triangulate a simple polygon with 30°-quality Delaunay refinement (spade).

    Parameters
    ----------
    polygon : (p, 2) float
        Vertices, mm, listed once each.
    element_size : float
        Target edge length, mm.

    Returns
    -------
    nodes : (n, 2) float
    triangles : (m, 3) int, counter-clockwise
    """
    polygon = float_array("polygon", polygon, (None, 2))
    return _core.mesh_polygon(polygon, real_number("element_size", element_size))
