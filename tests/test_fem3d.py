"""3-D P1 tetrahedral elasticity (`needle_py.tissue.fem.solve_static` on (m, 4) tetrahedra, model §13)
against independent references: scikit-fem's `MeshTet`/`ElementTetP1` linear elasticity on a perturbed
mesh with mixed loads, the analytic bar under uniaxial load, exact scaling in E, reoriented and
degenerate tetrahedra, and input validation."""

from __future__ import annotations

import numpy as np
import pytest

from needle_py.tissue.fem import solve_static


def rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    p = nodes[tets]
    return np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) / 6


def oriented(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """``tets`` with the middle nodes of negative ones swapped (computed here, not by the code under test)."""
    tets = tets.copy()
    neg = signed_volumes(nodes, tets) < 0
    tets[neg, 1], tets[neg, 2] = tets[neg, 2], tets[neg, 1].copy()
    return tets


def perturbed_box(seed: int = 0, shape: tuple[int, int, int] = (5, 4, 3)):
    """scikit-fem's tensor tet mesh of [0, 2] x [0, 1.5] x [0, 1] with every interior node moved at
    random by up to 0.2 of a cell: nodes (n, 3), positively oriented tetrahedra (m, 4)."""
    skfem = pytest.importorskip("skfem")
    axes = [np.linspace(0, size, k + 1) for size, k in zip((2.0, 1.5, 1.0), shape, strict=True)]
    mesh = skfem.MeshTet.init_tensor(*axes)
    nodes = mesh.p.T.copy()
    cell = np.array([size / k for size, k in zip((2.0, 1.5, 1.0), shape, strict=True)])
    interior = np.all((nodes > 1e-9) & (nodes < np.array([2.0, 1.5, 1.0]) - 1e-9), axis=1)
    rng = np.random.default_rng(seed)
    nodes[interior] += rng.uniform(-0.2, 0.2, size=(int(interior.sum()), 3)) * cell
    tets = oriented(nodes, mesh.t.T.astype(np.int64))
    assert np.all(signed_volumes(nodes, tets) > 0)
    return nodes, tets


def skfem_solve(nodes, tets, e, nu, fixed_dofs, forces, fixed_values):
    """The same problem in scikit-fem: `linear_elasticity` with its own `lame_parameters`."""
    skfem = pytest.importorskip("skfem")
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    mesh = skfem.MeshTet(nodes.T.copy(), tets.T.copy())
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP1()))
    k = skfem.asm(linear_elasticity(*lame_parameters(e, nu)), basis)
    dofs = basis.nodal_dofs  # (3, n): the x, y, z dofs of each node
    f, x = np.zeros(basis.N), np.zeros(basis.N)
    for c in range(3):
        f[dofs[c]], x[dofs[c]] = forces[:, c], fixed_values[:, c]
    ours = np.asarray(fixed_dofs)  # node * 3 + component
    held = dofs[ours % 3, ours // 3]
    u = skfem.solve(*skfem.condense(k, f, x=x, D=held))
    return np.column_stack([u[dofs[c]] for c in range(3)])


# Not 0.25, where λ = μ and a swap of the two would go unseen.
@pytest.mark.parametrize("nu", [0.3, 0.45])
def test_matches_scikit_fem_on_a_perturbed_mesh_with_mixed_loads(nu: float) -> None:
    """Perturbed box; the face x = 0 clamped, the face x = 2 held at arbitrary displacements in y only
    (a roller carrying a prescribed shear), arbitrary nodal forces everywhere else: the displacements
    agree with scikit-fem to 1e-10 relative (round-off of two sparse direct solves)."""
    nodes, tets = perturbed_box()
    n = len(nodes)
    left = np.flatnonzero(nodes[:, 0] < 1e-9)
    right = np.flatnonzero(nodes[:, 0] > 2.0 - 1e-9)
    rng = np.random.default_rng(11)
    forces = rng.normal(scale=0.05, size=(n, 3))
    values = np.zeros((n, 3))
    values[right, 1] = rng.normal(scale=0.01, size=len(right))
    fixed = np.concatenate([left, right])
    components = np.vstack([np.ones((len(left), 3), bool), np.tile([False, True, False], (len(right), 1))])
    e = 3.7
    u = solve_static(nodes, tets, e, nu, fixed, forces, values, fixed_components=components)
    dofs = np.concatenate([(3 * left[:, None] + np.arange(3)).ravel(), 3 * right + 1])
    ref = skfem_solve(nodes, tets, e, nu, np.sort(dofs), forces, values)
    diff = rel_diff(u, ref)
    print(f"\nnu={nu}: {len(tets)} tets, max|u - u_skfem| / max|u_skfem| = {diff:.2e}")
    assert diff < 1e-10
    np.testing.assert_array_equal(u[left], 0.0)
    np.testing.assert_array_equal(u[right, 1], values[right, 1])


def test_bar_under_uniaxial_load_stretches_by_fl_over_ea_and_contracts_by_nu() -> None:
    """Bar [0, 2] x [0, 1.5] x [0, 1] (interior nodes perturbed), rollers on x = 0, y = 0, z = 0 (one
    component each), a uniform traction σ on x = 2 as consistent nodal forces (σ A_f / 3 to each corner
    of every face there): the exact solution u = (σ/E x, -ν σ/E y, -ν σ/E z) is linear, so P1 gives it
    to round-off: elongation F L / (E A), lateral contraction ν times the strain."""
    nodes, tets = perturbed_box(seed=1)
    e, nu, sigma = 2.5, 0.35, 0.04
    length, area = 2.0, 1.5 * 1.0
    forces = np.zeros_like(nodes)
    for face in ([0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]):
        tri = tets[:, face]
        on_end = np.all(nodes[tri, 0] > length - 1e-9, axis=1)
        p = nodes[tri[on_end]]
        face_area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        np.add.at(forces[:, 0], tri[on_end].ravel(), np.repeat(sigma * face_area / 3, 3))
    assert abs(forces[:, 0].sum() - sigma * area) < 1e-14
    fixed, components = [], []
    for c in range(3):
        on = np.flatnonzero(nodes[:, c] < 1e-9)
        fixed.append(on)
        components.append(np.tile(np.arange(3) == c, (len(on), 1)))
    u = solve_static(
        nodes, tets, e, nu, np.concatenate(fixed), forces, fixed_components=np.vstack(components)
    )
    strain = sigma / e
    exact = nodes * np.array([strain, -nu * strain, -nu * strain])
    diff = rel_diff(u, exact)
    end = np.flatnonzero(nodes[:, 0] > length - 1e-9)
    elongation = u[end, 0].mean()
    print(
        f"\nbar: max|u - exact| / max|exact| = {diff:.2e}, elongation {elongation:.15g} vs F L/(E A) "
        f"{sigma * area * length / (e * area):.15g}"
    )
    assert diff < 1e-12
    assert abs(elongation - sigma * area * length / (e * area)) < 1e-13
    top = np.flatnonzero(nodes[:, 2] > 1.0 - 1e-9)
    assert np.allclose(u[top, 2], -nu * strain * 1.0, rtol=1e-11, atol=0)


def clamped_case():
    nodes, tets = perturbed_box(seed=2, shape=(4, 3, 3))
    fixed = np.flatnonzero(nodes[:, 0] < 1e-9)
    forces = np.random.default_rng(4).normal(size=nodes.shape)
    return nodes, tets, fixed, forces


def test_displacements_scale_as_one_over_youngs_modulus() -> None:
    """K(E) = E K(1): E and 3E give u and u/3; ν is the only parameter that refactorises."""
    nodes, tets, fixed, forces = clamped_case()
    u1 = solve_static(nodes, tets, 1.3, 0.45, fixed, forces)
    u3 = solve_static(nodes, tets, 3.9, 0.45, fixed, forces)
    assert rel_diff(3.0 * u3, u1) < 1e-13
    assert rel_diff(solve_static(nodes, tets, 1.3, 0.3, fixed, forces), u1) > 1e-3


def test_inverted_tetrahedra_are_reoriented_with_a_warning_giving_the_count() -> None:
    nodes, tets, fixed, forces = clamped_case()
    reference = solve_static(nodes, tets, 2.0, 0.4, fixed, forces)
    flipped = tets.copy()
    flipped[[3, 10, 17], 2], flipped[[3, 10, 17], 3] = tets[[3, 10, 17], 3], tets[[3, 10, 17], 2]
    assert np.sum(signed_volumes(nodes, flipped) < 0) == 3
    with pytest.warns(UserWarning, match="tetrahedra: 3 inverted tetrahedra"):
        u = solve_static(nodes, flipped, 2.0, 0.4, fixed, forces)
    assert rel_diff(u, reference) < 1e-12


def test_degenerate_tetrahedra_are_refused_naming_the_field() -> None:
    """A tetrahedron whose fourth node lies in the plane of the other three (to round-off) is flat."""
    nodes = np.vstack([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [[0.3, 0.3, 1e-17]]])
    with pytest.raises(ValueError, match=r"mesh\.tetrahedra: tetrahedron 1 is degenerate"):
        solve_static(nodes, [[0, 1, 2, 3], [0, 1, 2, 4]], 2.0, 0.4, [0, 1, 2], np.zeros((5, 3)))


UNIT_NODES = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
GOOD = {
    "nodes": UNIT_NODES,
    "triangles": np.array([[0, 1, 2, 3]]),
    "youngs_modulus": 1.0,
    "poisson_ratio": 0.3,
    "fixed_nodes": [0, 1, 2],
    "nodal_forces": np.zeros((4, 3)),
}
BAD = {
    "nodes (n, 2)": ({"nodes": UNIT_NODES[:, :2]}, "nodes"),
    "nodes NaN": ({"nodes": np.where(np.eye(4, 3, dtype=bool), np.nan, UNIT_NODES)}, "nodes"),
    "nodes strings": ({"nodes": UNIT_NODES.astype(str)}, "nodes"),
    "tetrahedra floats": ({"triangles": np.array([[0, 1, 2, 3.5]])}, "tetrahedra"),
    "tetrahedra out of range": ({"triangles": np.array([[0, 1, 2, 4]])}, "tetrahedra"),
    "tetrahedra negative": ({"triangles": np.array([[0, 1, 2, -1]])}, "tetrahedra"),
    "forces (n, 2)": ({"nodal_forces": np.zeros((4, 2))}, "nodal_forces"),
    "forces NaN": ({"nodal_forces": np.full((4, 3), np.nan)}, "nodal_forces"),
    "fixed_values shape": ({"fixed_values": np.zeros((3, 3))}, "fixed_values"),
    "fixed node out of range": ({"fixed_nodes": [7]}, "fixed_nodes"),
    "no fixed node": ({"fixed_nodes": []}, "fixed_nodes"),
    "every node fixed": ({"fixed_nodes": [0, 1, 2, 3]}, "fixed_nodes"),
    "components shape": ({"fixed_components": np.ones((2, 3), bool)}, "fixed_components"),
    "components not bool": ({"fixed_components": np.ones((3, 3))}, "fixed_components"),
    "nu = 0.5": ({"poisson_ratio": 0.5}, "poisson_ratio"),
    "E = 0": ({"youngs_modulus": 0.0}, "youngs_modulus"),
    "duplicate tetrahedron": ({"triangles": np.array([[0, 1, 2, 3], [3, 2, 1, 0]])}, "tetrahedra"),
}


@pytest.mark.parametrize("change, field", BAD.values(), ids=BAD.keys())
def test_bad_input_is_a_value_error_naming_the_field(change: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        solve_static(**{**GOOD, **change})


def test_the_baseline_of_the_bad_input_cases_solves() -> None:
    """One tetrahedron held at three nodes, pulled at the fourth along z: it moves along +z only
    by F / k with k its axial stiffness, and the rollers of the 2-D form are refused."""
    forces = np.zeros((4, 3))
    forces[3, 2] = 0.1
    u = solve_static(**{**GOOD, "nodal_forces": forces})
    lam, mu = 0.3 / (1.3 * 0.4), 1 / (2 * 1.3)
    assert np.all(u[:3] == 0) and np.allclose(u[3, :2], 0, atol=1e-15)
    assert abs(u[3, 2] - 0.1 / ((lam + 2 * mu) / 6)) < 1e-14
    with pytest.raises(ValueError, match="fixed_components"):
        solve_static(
            UNIT_NODES[:3, :2], [[0, 1, 2]], 1.0, 0.3, [0], np.zeros((3, 2)), fixed_components=[[True, True]]
        )
