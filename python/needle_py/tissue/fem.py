"""Plane-strain P1 finite elements, exposed for verification against analytic solutions and other
FEM libraries. The simulator uses the same Rust code (model §4)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _core
from .._util.arrays import float_array, index_array, real_number


def solve_static(
    nodes: Any,
    triangles: Any,
    youngs_modulus: float,
    poisson_ratio: float,
    fixed_nodes: Any,
    nodal_forces: Any,
    fixed_values: Any = None,
) -> NDArray[np.float64]:
    """Static linear-elastic displacements of a P1 plane-strain mesh.

    Parameters
    ----------
    nodes : (n, 2) float
        Node positions, mm.
    triangles : (m, 3) int
        Counter-clockwise node indices; clockwise (inverted) or degenerate triangles are rejected.
    youngs_modulus : float
        E, MPa, > 0.
    poisson_ratio : float
        ν in (-1, 0.5).
    fixed_nodes : (k,) int
        Dirichlet nodes (both components), at zero unless ``fixed_values`` is given.
    nodal_forces : (n, 2) float
        Nodal forces, N per mm of thickness.
    fixed_values : (n, 2) float, optional
        Prescribed displacements; only the rows of ``fixed_nodes`` are read.

    Returns
    -------
    (n, 2) float
        Nodal displacements, mm.
    """
    nodes = float_array("nodes", nodes, (None, 2))
    n = nodes.shape[0]
    triangles = index_array("triangles", triangles, (None, 3))
    fixed = index_array("fixed_nodes", fixed_nodes, (None,))
    forces = float_array("nodal_forces", nodal_forces, (n, 2))
    values = None if fixed_values is None else float_array("fixed_values", fixed_values, (n, 2))
    e = real_number("youngs_modulus", youngs_modulus)
    nu = real_number("poisson_ratio", poisson_ratio)
    return _core.solve_static(nodes, triangles, e, nu, fixed, forces, values)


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
