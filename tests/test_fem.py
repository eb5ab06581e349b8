"""Plane-strain P1 elasticity (`needle_py.tissue.fem`) against independent references: the patch test, an
analytic solution of Navier's equations, scikit-fem, exact scaling laws, mirror symmetry, input
validation and the quality of `mesh_polygon`."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from needle_py.tissue.fem import mesh_polygon, solve_static

# A simple, non-convex pentagon (reflex vertex at (2, 1.6)), all corner angles >= 30°.
PENTAGON = np.array([[0.0, 0.0], [4.0, 0.5], [3.5, 3.0], [2.0, 1.6], [0.3, 2.8]])
# The non-convex polygon of the Rust mesh tests: a square with a V notch from the top.
NOTCHED = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [5.0, 4.0], [0.0, 10.0]])


# --- helpers (independent of the code under test) ----------------------------------------------------


def polygon_area(poly: np.ndarray) -> float:
    """Shoelace area of a simple polygon."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))


def nodes_on_polygon(nodes: np.ndarray, poly: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Indices of nodes within `tol` of any polygon edge, found geometrically."""
    dist = np.full(len(nodes), np.inf)
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        d = b - a
        s = np.clip((nodes - a) @ d / (d @ d), 0.0, 1.0)
        dist = np.minimum(dist, np.linalg.norm(a + s[:, None] * d - nodes, axis=1))
    return np.flatnonzero(dist <= tol)


def signed_areas(nodes: np.ndarray, tris: np.ndarray) -> np.ndarray:
    a, b, c = (nodes[tris[:, k]] for k in range(3))
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1]))


def triangle_angles_deg(nodes: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(m, 3) interior angles."""
    p = nodes[tris]
    out = np.empty(tris.shape)
    for k in range(3):
        u = p[:, (k + 1) % 3] - p[:, k]
        v = p[:, (k + 2) % 3] - p[:, k]
        cos = np.einsum("ij,ij->i", u, v) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
        out[:, k] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return out


def unique_edges(tris: np.ndarray) -> np.ndarray:
    e = np.vstack([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def mean_edge_length(nodes: np.ndarray, tris: np.ndarray) -> float:
    e = unique_edges(tris)
    return float(np.linalg.norm(nodes[e[:, 0]] - nodes[e[:, 1]], axis=1).mean())


def p1_gradients(nodes: np.ndarray, tris: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(m, 2, 2) constant displacement gradients G[i, j] = ∂u_i/∂x_j of a P1 field u (n, 2)."""
    dx = np.stack([nodes[tris[:, 1]] - nodes[tris[:, 0]], nodes[tris[:, 2]] - nodes[tris[:, 0]]], axis=-1)
    du = np.stack([u[tris[:, 1]] - u[tris[:, 0]], u[tris[:, 2]] - u[tris[:, 0]]], axis=-1)
    return du @ np.linalg.inv(dx)


def rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


# --- 1. patch tests ---------------------------------------------------------------------------------


def test_patch_test_reproduces_arbitrary_linear_field_inside_irregular_polygon() -> None:
    """Boundary data of u = a + B x and no loads give u = a + B x at every interior node."""
    nodes, tris = mesh_polygon(PENTAGON, 0.35)
    boundary = nodes_on_polygon(nodes, PENTAGON)
    interior = np.setdiff1d(np.arange(len(nodes)), boundary)
    assert len(interior) > 20 and len(boundary) > 20
    a = np.array([0.013, -0.021])
    b = np.array([[0.020, -0.011], [0.017, -0.006]])  # not symmetric: strain plus a rotation
    exact = a + nodes @ b.T
    for nu in (0.3, 0.45):
        u = solve_static(nodes, tris, 2.5, nu, boundary, np.zeros_like(nodes), exact)
        assert rel_diff(u[interior], exact[interior]) < 1e-10
        np.testing.assert_array_equal(u[boundary], exact[boundary])


def test_constant_stress_patch_with_consistent_edge_tractions_is_exact() -> None:
    """Bar [0,4]×[0,1]: left edge held at the uniaxial plane-strain field, traction σ on the right
    edge integrated onto its nodes; the FE solution is the exact field ε_xx = (1-ν²)σ/E,
    ε_yy = -ν(1+ν)σ/E everywhere."""
    poly = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 1.0], [0.0, 1.0]])
    nodes, tris = mesh_polygon(poly, 0.3)
    e, nu, sigma = 2.0, 0.3, 0.1
    exx, eyy = (1 - nu**2) * sigma / e, -nu * (1 + nu) * sigma / e
    exact = np.column_stack([exx * nodes[:, 0], eyy * nodes[:, 1]])
    left = np.flatnonzero(np.abs(nodes[:, 0]) < 1e-12)
    right = np.flatnonzero(np.abs(nodes[:, 0] - 4.0) < 1e-12)
    right = right[np.argsort(nodes[right, 1])]
    edges = {tuple(e) for e in unique_edges(tris)}
    forces = np.zeros_like(nodes)
    for i, j in itertools.pairwise(right):
        assert (min(i, j), max(i, j)) in edges  # consecutive right-edge nodes bound a boundary edge
        half = 0.5 * sigma * (nodes[j, 1] - nodes[i, 1])
        forces[[i, j], 0] += half
    assert math.isclose(forces[:, 0].sum(), sigma * 1.0, rel_tol=1e-14)
    u = solve_static(nodes, tris, e, nu, left, forces, exact)
    assert rel_diff(u, exact) < 1e-10


# --- 2. convergence to an analytic solution ---------------------------------------------------------

KELVIN_B = 0.8
LINEAR_A = np.array([[0.01, 0.02], [-0.005, 0.03]])


def kelvin_field(x: np.ndarray) -> np.ndarray:
    """u = B x/|x|² + A x: radial displacement B/r (divergence- and curl-free, so it solves Navier's
    equations without body force for any λ, μ) plus a linear field."""
    r2 = np.einsum("...i,...i->...", x, x)[..., None]
    return KELVIN_B * x / r2 + x @ LINEAR_A.T


def kelvin_gradient(x: np.ndarray) -> np.ndarray:
    """∂u_i/∂x_j = B (δ_ij/r² - 2 x_i x_j/r⁴) + A_ij."""
    r2 = np.einsum("...i,...i->...", x, x)[..., None, None]
    outer = x[..., :, None] * x[..., None, :]
    return KELVIN_B * (np.eye(2) / r2 - 2.0 * outer / r2**2) + LINEAR_A


def kelvin_errors(h: float, nu: float) -> tuple[float, float, float, float, float]:
    """(mean edge, nodal max error, lumped nodal RMS error, L2 error, L2 error of the gradient) on
    the square [1,3]²."""
    square = np.array([[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [1.0, 3.0]])
    nodes, tris = mesh_polygon(square, h)
    exact = kelvin_field(nodes)
    boundary = nodes_on_polygon(nodes, square)
    u = solve_static(nodes, tris, 1.0, nu, boundary, np.zeros_like(nodes), exact)
    area = signed_areas(nodes, tris)
    grad = p1_gradients(nodes, tris, u)
    # Edge-midpoint rule (exact for quadratics) for ∫|u_h - u|² and ∫|∇u_h - ∇u|².
    l2, h1 = 0.0, 0.0
    for i, j in ((0, 1), (1, 2), (2, 0)):
        mid = 0.5 * (nodes[tris[:, i]] + nodes[tris[:, j]])
        uh = 0.5 * (u[tris[:, i]] + u[tris[:, j]])
        l2 += np.sum(area / 3 * np.sum((uh - kelvin_field(mid)) ** 2, axis=1))
        h1 += np.sum(area / 3 * np.sum((grad - kelvin_gradient(mid)) ** 2, axis=(1, 2)))
    nodal_err = np.linalg.norm(u - exact, axis=1)
    lumped = np.zeros(len(nodes))
    np.add.at(lumped, tris.ravel(), np.repeat(area / 3, 3))
    rms = math.sqrt(float(lumped @ nodal_err**2))
    return mean_edge_length(nodes, tris), float(nodal_err.max()), rms, math.sqrt(l2), math.sqrt(h1)


@pytest.mark.parametrize("nu", [0.3, 0.45])
def test_converges_to_kelvin_solution_at_order_two_in_l2_and_one_in_gradient(nu: float) -> None:
    """Dirichlet data from the exact field on the whole boundary of [1,3]², h halved three times:
    fitted slopes ≈ 2 for the L2 and lumped nodal RMS errors, ≈ 1 for the gradient error. The nodal
    max error is only O(h² |ln h|) on unstructured meshes (peaking by the corner (1, 1) where ∇²u is
    largest) and is held to a looser slope."""
    rows = np.array([kelvin_errors(h, nu) for h in (0.4, 0.2, 0.1, 0.05)])
    log_h = np.log(rows[:, 0])
    slopes = [float(np.polyfit(log_h, np.log(rows[:, k]), 1)[0]) for k in (1, 2, 3, 4)]
    print(f"\nnu={nu}  mean edge | nodal max | nodal RMS | L2 | L2 of gradient")
    for r in rows:
        print("  " + "  ".join(f"{v:.4e}" for v in r))
    print("  fitted slopes: nodal max {:.3f}, nodal RMS {:.3f}, L2 {:.3f}, gradient {:.3f}".format(*slopes))
    assert np.all(np.diff(rows[:, 1:], axis=0) < 0), "every error decreases under refinement"
    nodal_max, nodal_rms, l2, gradient = slopes
    assert 1.8 <= l2 <= 2.3
    assert 1.8 <= nodal_rms <= 2.3
    assert 1.5 <= nodal_max <= 2.3
    assert 0.85 <= gradient <= 1.3


# --- 3. scikit-fem ----------------------------------------------------------------------------------


def skfem_solve(nodes, tris, e, nu, fixed, forces, fixed_values=None) -> np.ndarray:
    """The same problem in scikit-fem with plane-strain Lamé parameters computed here."""
    skfem = pytest.importorskip("skfem")
    from skfem.models.elasticity import linear_elasticity

    lam = e * nu / ((1 + nu) * (1 - 2 * nu))  # plane strain = the 3-D λ, μ with ε_zz = 0
    mu = e / (2 * (1 + nu))
    mesh = skfem.MeshTri(nodes.T.copy(), tris.T.copy())
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTriP1()))
    k = skfem.asm(linear_elasticity(lam, mu), basis)
    dofs = basis.nodal_dofs  # (2, n): row 0 the x dofs, row 1 the y dofs of each node
    f = np.zeros(basis.N)
    f[dofs[0]], f[dofs[1]] = forces[:, 0], forces[:, 1]
    x = np.zeros(basis.N)
    if fixed_values is not None:
        x[dofs[0]], x[dofs[1]] = fixed_values[:, 0], fixed_values[:, 1]
    fixed_dofs = dofs[:, fixed].ravel()
    u = skfem.solve(*skfem.condense(k, f, x=x, D=fixed_dofs))
    return np.column_stack([u[dofs[0]], u[dofs[1]]])


@pytest.mark.parametrize("nu", [0.3, 0.45])
@pytest.mark.parametrize("prescribed", [False, True], ids=["clamped", "prescribed"])
def test_matches_scikit_fem_on_irregular_mesh(nu: float, prescribed: bool) -> None:
    """Pentagon mesh, one edge fixed (at zero or at arbitrary values), a few arbitrary nodal forces:
    displacements agree with scikit-fem to 1e-8 relative."""
    nodes, tris = mesh_polygon(PENTAGON, 0.3)
    fixed = nodes_on_polygon(nodes, PENTAGON[[0, 1]])  # the bottom edge (0,0)–(4,0.5)
    rng = np.random.default_rng(7)
    forces = np.zeros_like(nodes)
    loaded = rng.choice(np.setdiff1d(np.arange(len(nodes)), fixed), size=6, replace=False)
    forces[loaded] = rng.normal(scale=0.05, size=(6, 2))
    values = rng.normal(scale=0.01, size=nodes.shape) if prescribed else None
    e = 3.7
    u = solve_static(nodes, tris, e, nu, fixed, forces, values)
    ref = skfem_solve(nodes, tris, e, nu, fixed, forces, values)
    diff = rel_diff(u, ref)
    print(f"\nnu={nu} prescribed={prescribed}: max|u - u_skfem| / max|u_skfem| = {diff:.2e}")
    assert diff < 1e-8


# --- 4. scaling laws --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clamped_pentagon():
    nodes, tris = mesh_polygon(PENTAGON, 0.3)
    fixed = nodes_on_polygon(nodes, PENTAGON[[0, 1]])
    rng = np.random.default_rng(3)
    f1, f2 = rng.normal(size=(2, *nodes.shape))
    return nodes, tris, fixed, f1, f2


def test_displacements_scale_as_one_over_youngs_modulus(clamped_pentagon) -> None:
    """K = E K̂: E and 3E give u and u/3."""
    nodes, tris, fixed, f1, _ = clamped_pentagon
    u1 = solve_static(nodes, tris, 1.3, 0.45, fixed, f1)
    u3 = solve_static(nodes, tris, 3.9, 0.45, fixed, f1)
    assert rel_diff(3.0 * u3, u1) < 1e-12


def test_prescribed_displacements_without_loads_do_not_depend_on_youngs_modulus(clamped_pentagon) -> None:
    """With zero forces the solution for given boundary displacements is independent of E."""
    nodes, tris, fixed, _, _ = clamped_pentagon
    values = np.random.default_rng(5).normal(scale=0.01, size=nodes.shape)
    zero = np.zeros_like(nodes)
    u1 = solve_static(nodes, tris, 0.04, 0.3, fixed, zero, values)
    u2 = solve_static(nodes, tris, 400.0, 0.3, fixed, zero, values)
    assert rel_diff(u2, u1) < 1e-12


def test_displacements_are_linear_in_the_forces(clamped_pentagon) -> None:
    """u(2 f1 - 3 f2) = 2 u(f1) - 3 u(f2)."""
    nodes, tris, fixed, f1, f2 = clamped_pentagon

    def solve(f):
        return solve_static(nodes, tris, 2.0, 0.3, fixed, f)

    assert rel_diff(solve(2 * f1 - 3 * f2), 2 * solve(f1) - 3 * solve(f2)) < 1e-11


def test_poisson_ratio_changes_the_solution(clamped_pentagon) -> None:
    """Sanity: ν = 0.3 and ν = 0.45 give visibly different displacements, both finite."""
    nodes, tris, fixed, f1, _ = clamped_pentagon
    ua = solve_static(nodes, tris, 2.0, 0.3, fixed, f1)
    ub = solve_static(nodes, tris, 2.0, 0.45, fixed, f1)
    assert np.all(np.isfinite(ua)) and np.all(np.isfinite(ub))
    assert rel_diff(ua, ub) > 1e-2


# --- 5. mirror symmetry -----------------------------------------------------------------------------


def test_mirror_symmetric_mesh_and_load_give_mirror_symmetric_displacement() -> None:
    """Upper half meshed, mirrored about y = 0 (axis nodes merged, mirrored triangles re-oriented),
    the far edge x = 4 clamped, mirrored forces: u_x(x,-y) = u_x(x,y), u_y(x,-y) = -u_y(x,y)."""
    half = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 1.5], [2.0, 2.2], [0.0, 1.0]])
    top, top_tris = mesh_polygon(half, 0.3)
    n = len(top)
    on_axis = np.abs(top[:, 1]) < 1e-12
    assert on_axis.sum() >= 10 and np.all(top[:, 1] > -1e-12)
    off = np.flatnonzero(~on_axis)
    mirror = np.arange(n)  # node i of the top half -> its mirror image in the full mesh
    mirror[off] = n + np.arange(len(off))
    nodes = np.vstack([top, top[off] * [1.0, -1.0]])
    tris = np.vstack([top_tris, mirror[top_tris][:, [0, 2, 1]]])
    assert np.all(signed_areas(nodes, tris) > 0)
    assert math.isclose(signed_areas(nodes, tris).sum(), 2 * polygon_area(half), rel_tol=1e-12)
    fixed = np.flatnonzero(np.abs(nodes[:, 0] - 4.0) < 1e-12)
    rng = np.random.default_rng(11)
    forces = np.zeros_like(nodes)
    forces[:n] = rng.normal(size=(n, 2))
    forces[np.flatnonzero(on_axis), 1] = 0.0
    forces[mirror[off]] = forces[off] * [1.0, -1.0]
    u = solve_static(nodes, tris, 1.7, 0.45, fixed, forces)
    scale = np.abs(u).max()
    assert np.abs(u[mirror, 0] - u[:n, 0]).max() <= 1e-10 * scale
    assert np.abs(u[mirror, 1] + u[:n, 1]).max() <= 1e-10 * scale
    assert np.abs(u[on_axis.nonzero()[0], 1]).max() <= 1e-10 * scale


# --- 6. bad input -----------------------------------------------------------------------------------

NODES = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
TRIS = np.array([[0, 1, 2], [1, 3, 2]])
GOOD = {
    "nodes": NODES,
    "triangles": TRIS,
    "youngs_modulus": 1.0,
    "poisson_ratio": 0.3,
    "fixed_nodes": [0, 1],
    "nodal_forces": np.zeros((4, 2)),
}
NODES_COLLINEAR = np.vstack([NODES, [[2.0, 0.0]]])

BAD_SOLVE = {
    "nodes shape (n, 3)": ({"nodes": np.zeros((4, 3))}, "nodes"),
    "nodes 1-D": ({"nodes": np.zeros(8)}, "nodes"),
    "nodes ragged": ({"nodes": [[0, 0], [1]]}, "nodes"),
    "nodes strings": ({"nodes": NODES.astype(str)}, "nodes"),
    "nodes NaN": ({"nodes": np.where(np.eye(4, 2, dtype=bool), np.nan, NODES)}, "nodes"),
    "nodes inf": ({"nodes": NODES + [[0, 0], [0, 0], [np.inf, 0], [0, 0]]}, "nodes"),
    "triangles shape (m, 2)": ({"triangles": TRIS[:, :2]}, "triangles"),
    "triangles 1-D": ({"triangles": TRIS.ravel()}, "triangles"),
    "triangles with fractions": ({"triangles": TRIS + 0.5}, "triangles"),
    "triangles strings": ({"triangles": TRIS.astype(str)}, "triangles"),
    "triangle index out of range": ({"triangles": [[0, 1, 4], [1, 3, 2]]}, "triangles"),
    "triangle index negative": ({"triangles": [[0, 1, -1], [1, 3, 2]]}, "triangles"),
    "triangle clockwise": ({"triangles": [[0, 2, 1], [1, 3, 2]]}, "triangles"),
    "triangle degenerate": (
        {
            "nodes": NODES_COLLINEAR,
            "triangles": [[0, 1, 2], [1, 3, 2], [0, 1, 4]],
            "nodal_forces": np.zeros((5, 2)),
        },
        "triangles",
    ),
    "empty mesh": (
        {
            "nodes": np.zeros((0, 2)),
            "triangles": np.zeros((0, 3), int),
            "fixed_nodes": [],
            "nodal_forces": np.zeros((0, 2)),
        },
        "nodes",
    ),
    "no triangles": ({"triangles": np.zeros((0, 3), int)}, "triangles"),
    "fixed node negative": ({"fixed_nodes": [-1]}, "fixed_nodes"),
    "fixed node out of range": ({"fixed_nodes": [4]}, "fixed_nodes"),
    "fixed nodes with fractions": ({"fixed_nodes": [0.5]}, "fixed_nodes"),
    "fixed nodes 2-D": ({"fixed_nodes": [[0, 1]]}, "fixed_nodes"),
    "no fixed nodes": ({"fixed_nodes": []}, "fixed_nodes"),
    "every node fixed": ({"fixed_nodes": [0, 1, 2, 3]}, "fixed_nodes"),
    "forces wrong length": ({"nodal_forces": np.zeros((3, 2))}, "nodal_forces"),
    "forces 1-D": ({"nodal_forces": np.zeros(8)}, "nodal_forces"),
    "forces strings": ({"nodal_forces": np.zeros((4, 2)).astype(str)}, "nodal_forces"),
    "forces NaN": ({"nodal_forces": np.full((4, 2), np.nan)}, "nodal_forces"),
    "fixed_values wrong shape": ({"fixed_values": np.zeros((3, 2))}, "fixed_values"),
    "fixed_values NaN": ({"fixed_values": np.full((4, 2), np.nan)}, "fixed_values"),
    "nu = 0.5": ({"poisson_ratio": 0.5}, "poisson_ratio"),
    "nu = 0.5 with fixed_values": ({"poisson_ratio": 0.5, "fixed_values": np.zeros((4, 2))}, "poisson_ratio"),
    "nu = 0.7": ({"poisson_ratio": 0.7}, "poisson_ratio"),
    "nu = -1": ({"poisson_ratio": -1.0}, "poisson_ratio"),
    "nu NaN": ({"poisson_ratio": float("nan")}, "poisson_ratio"),
    "E = 0": ({"youngs_modulus": 0.0}, "youngs_modulus"),
    "E < 0": ({"youngs_modulus": -2.0}, "youngs_modulus"),
    "E NaN": ({"youngs_modulus": float("nan")}, "youngs_modulus"),
    "E inf": ({"youngs_modulus": float("inf")}, "youngs_modulus"),
    "E string": ({"youngs_modulus": "1"}, "youngs_modulus"),
    "E bool": ({"youngs_modulus": True}, "youngs_modulus"),
}


@pytest.mark.parametrize("change, field", BAD_SOLVE.values(), ids=BAD_SOLVE.keys())
def test_solve_static_rejects_bad_input_naming_the_field(change: dict, field: str) -> None:
    """Each malformed argument gives a ValueError whose message names it."""
    with pytest.raises(ValueError, match=field):
        solve_static(**{**GOOD, **change})


def test_solve_static_accepts_the_baseline_of_the_bad_input_cases() -> None:
    """The unmodified input of the cases above is valid: the fixed bottom edge carries the load."""
    u = solve_static(**{**GOOD, "nodal_forces": [[0, 0], [0, 0], [0.1, 0], [0.1, 0]]})
    assert np.all(u[:2] == 0) and np.all(u[2:, 0] > 0)


def test_node_in_no_triangle_raises_instead_of_crashing() -> None:
    """A node outside every triangle would make K singular: rejected up front, naming the nodes."""
    with pytest.raises(ValueError, match="nodes: node 4 belongs to no triangle"):
        solve_static(**{**GOOD, "nodes": np.vstack([NODES, [[5.0, 5.0]]]), "nodal_forces": np.zeros((5, 2))})


SQUARE = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
BAD_MESH = {
    "element_size = 0": (SQUARE, 0.0, "element_size"),
    "element_size < 0": (SQUARE, -0.1, "element_size"),
    "element_size NaN": (SQUARE, float("nan"), "element_size"),
    "element_size inf": (SQUARE, float("inf"), "element_size"),
    "two vertices": (SQUARE[:2], 0.3, "polygon"),
    "no vertices": (np.zeros((0, 2)), 0.3, "polygon"),
    "polygon shape (p, 3)": (np.zeros((4, 3)), 0.3, "polygon"),
    "polygon NaN": ([[0.0, 0.0], [1.0, np.nan], [1.0, 1.0]], 0.3, "polygon"),
    "polygon strings": (np.array(SQUARE).astype(str), 0.3, "polygon"),
}


@pytest.mark.parametrize("polygon, size, field", BAD_MESH.values(), ids=BAD_MESH.keys())
def test_mesh_polygon_rejects_bad_input_naming_the_field(polygon, size, field: str) -> None:
    """Each malformed argument gives a ValueError whose message names it."""
    with pytest.raises(ValueError, match=field):
        mesh_polygon(polygon, size)


def test_mesh_polygon_rejects_self_intersecting_polygon() -> None:
    """A bow-tie is not a simple polygon: ValueError naming the polygon, not a Rust panic."""
    try:
        mesh_polygon([[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]], 0.3)
    except BaseException as err:  # noqa: BLE001 - pyo3's PanicException derives from BaseException
        assert isinstance(err, ValueError) and "polygon" in str(err), repr(err)
    else:
        pytest.fail("no error for a self-intersecting polygon")


def test_mesh_polygon_rejects_zero_area_polygon_naming_the_polygon() -> None:
    """Three collinear vertices enclose nothing: the error names the polygon the caller passed."""
    with pytest.raises(ValueError, match="polygon"):
        mesh_polygon([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], 0.3)


@pytest.mark.parametrize("size", ["a", None], ids=["string", "None"])
def test_mesh_polygon_rejects_non_numeric_element_size_naming_the_field(size) -> None:
    """Like youngs_modulus in solve_static, a non-number element_size is a ValueError naming it."""
    with pytest.raises(ValueError, match="element_size"):
        mesh_polygon(SQUARE, size)


# --- 7. mesh quality --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "polygon, size",
    [
        (np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0]]), 1.0),
        (NOTCHED, 0.7),
        (PENTAGON, 0.25),
        (NOTCHED[::-1].copy(), 0.9),  # clockwise input
    ],
    ids=["rectangle", "notched", "pentagon", "notched-clockwise"],
)
def test_mesh_polygon_covers_the_polygon_with_ccw_30_degree_triangles_of_the_requested_size(
    polygon: np.ndarray, size: float
) -> None:
    """Area = polygon area, min angle ≥ 29°, all triangles CCW, mean edge within ×1.6 of the size,
    every polygon vertex a node and every node inside or on the polygon."""
    from matplotlib.path import Path

    nodes, tris = mesh_polygon(polygon, size)
    assert nodes.shape[1] == 2 and tris.shape[1] == 3 and np.issubdtype(tris.dtype, np.integer)
    assert tris.min() >= 0 and tris.max() < len(nodes)
    assert len(np.unique(tris)) == len(nodes), "no unused nodes"
    area = signed_areas(nodes, tris)
    assert np.all(area > 0)
    assert abs(area.sum() - polygon_area(polygon)) <= 1e-9 * polygon_area(polygon)
    angles = triangle_angles_deg(nodes, tris)
    assert angles.min() >= 29.0, angles.min()
    mean_edge = mean_edge_length(nodes, tris)
    assert size / 1.6 <= mean_edge <= size * 1.6, mean_edge
    for v in polygon:
        assert np.min(np.linalg.norm(nodes - v, axis=1)) < 1e-12
    inside = Path(polygon).contains_points(nodes)
    on_edge = np.zeros(len(nodes), bool)
    on_edge[nodes_on_polygon(nodes, polygon)] = True
    assert np.all(inside | on_edge)
    print(
        f"\n{len(nodes)} nodes, {len(tris)} triangles, min angle {angles.min():.2f}°, mean edge {mean_edge:.3f}"
    )
