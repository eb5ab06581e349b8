"""The whole method in 3-D through the system contract (issue 29 items 2-4): the 3-D needle as a
System, its estimator geometry (nearest points in the covariance's metric, the tissue boundary, the
target's Gaussian mass) against independent references, its LQG gains against python-control's dlqr /
dlqe, the estimate against closed-loop Monte Carlo, a rotation of the whole scene leaving the
estimates unchanged, and certified estimates (the core's runs on chosen normals, the linear loop on
the same normals) against plain Monte Carlo."""

from __future__ import annotations

import math
import pickle
from dataclasses import replace

import control
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.stats import ncx2

from needle_py._util.geometry import boundary_faces, closest_points_on_triangles
from needle_py.certification import CertificationSettings, certify
from needle_py.contract import check_system, clamped_control, draw_factors, draw_size
from needle_py.estimation.constraints3 import (
    NeedleConstraints3,
    gaussian_mass_in_ball,
    target_mass3,
)
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import finite_differences, linearize
from needle_py.pipeline.settings import EvaluationSettings
from needle_py.pipeline.workflow import evaluate_plans
from needle_py.planning import PlannerSettings
from needle_py.planning.planner import Plan
from needle_py.planning.planner3 import plan_candidates3
from needle_py.systems.needle3 import NeedleSystem3
from needle_py.tissue.mesh3d import box_mesh
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3
from needle_py.validation.montecarlo import MonteCarloRequest, chunks_of, run_chunk, run_system_chunk
from stats import FULL_PRECISION, Z_POWER, Z_TEST, assert_rate_agrees, detectable_mae, mae_bound, rate_se

SETTINGS = PlannerSettings(
    n_plans=3, time_budget_s=None, max_iterations=6000, max_tree_iterations=1000, aim_inside=False
)


@pytest.fixture(scope="module")
def rigid() -> tuple[NeedleSystem3, list[Plan]]:
    scene = Scene3.builtin("block3d")
    sim = Simulator3(scene, rigid=True)
    system = NeedleSystem3(sim)
    found = plan_candidates3(scene, SETTINGS, seed=1, simulator=sim, rigid=True)
    return system, [Plan.from_controls(system, p.controls) for p in found.plans]


# -- geometry against brute force and closed forms ---------------------------------------------------


def test_closest_points_on_triangles_match_dense_sampling():
    rng = np.random.default_rng(0)
    a, b, c = (rng.normal(size=(200, 3)) for _ in range(3))
    p = rng.normal(size=3) * 2.0
    q = closest_points_on_triangles(p, a, b, c)
    # On the triangle: barycentric coordinates in [0, 1].
    for i in range(200):
        m = np.column_stack([b[i] - a[i], c[i] - a[i]])
        v, w = np.linalg.lstsq(m, q[i] - a[i], rcond=None)[0]
        assert v >= -1e-9 and w >= -1e-9 and v + w <= 1 + 1e-9
        assert np.linalg.norm(a[i] + m @ [v, w] - q[i]) < 1e-9
    # Nearest: no point of a dense barycentric grid is closer (a 1/60 grid is within 2% of the edge).
    g = np.array([(i / 60, j / 60) for i in range(61) for j in range(61 - i)])
    samples = a[:, None, :] + g[None, :, :1] * (b - a)[:, None, :] + g[None, :, 1:] * (c - a)[:, None, :]
    brute = np.linalg.norm(samples - p, axis=2).min(axis=1)
    mine = np.linalg.norm(q - p, axis=1)
    assert np.all(mine <= brute + 1e-12)
    assert np.all(brute - mine <= 0.05 * np.linalg.norm(b - a, axis=1).clip(1.0))


def test_boundary_faces_close_the_box_outward():
    mesh = box_mesh([0, 0, 0], [8, 6, 4], 2.0)
    faces = boundary_faces(mesh.tetrahedra, mesh.nodes)
    # Each cube face on the surface is two triangles: 2 (4·3 + 4·2 + 3·2) · 2.
    assert len(faces) == 2 * 2 * (4 * 3 + 4 * 2 + 3 * 2)
    a, b, c = (mesh.nodes[faces[:, k]] for k in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    assert volume == pytest.approx(8 * 6 * 4, rel=1e-12)


@pytest.mark.parametrize("sigma, offset", [(0.5, 0.0), (0.7, 1.5), (2.0, 5.0)])
def test_ball_mass_is_the_noncentral_chi_square_for_an_isotropic_gaussian(sigma, offset):
    mean = np.array([1.0, 2.0, 3.0]) + offset * np.array([0.6, 0.0, 0.8])
    got = gaussian_mass_in_ball(mean, sigma**2 * np.eye(3), [1.0, 2.0, 3.0], 2.5)
    want = (
        ncx2.cdf(2.5**2 / sigma**2, 3, offset**2 / sigma**2)
        if offset
        else ncx2.cdf(2.5**2 / sigma**2, 3, 1e-300)
    )
    assert got == pytest.approx(want, abs=1e-8)


def test_ball_mass_of_an_elongated_gaussian_matches_monte_carlo():
    rng = np.random.default_rng(3)
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    cov = q @ np.diag([0.04, 1.0, 6.0]) @ q.T
    mean, center, radius = np.array([0.5, -0.3, 1.0]), np.zeros(3), 2.0
    n = 400_000
    draws = rng.multivariate_normal(mean, cov, size=n)
    mc = np.mean(np.linalg.norm(draws - center, axis=1) <= radius)
    got = gaussian_mass_in_ball(mean, cov, center, radius)
    # 5 standard errors of the Monte-Carlo rate (se 8e-4): a wrong eigenframe is off by > 0.02.
    assert abs(got - mc) <= 5 * rate_se(mc, n)
    # A degenerate direction (zero variance) is allowed: the mass of a disc's slice.
    flat = gaussian_mass_in_ball([0.0, 0.0, 1.0], np.diag([1.0, 1.0, 0.0]), [0, 0, 0], 2.0)
    assert flat == pytest.approx(1.0 - math.exp(-0.5 * 3.0), abs=1e-8)


def test_constraints_take_the_nearest_point_in_the_covariance_metric(rigid):
    system, plans = rigid
    plan = plans[0]
    constraints = NeedleConstraints3(system.sim, plan.reduced, points_per_segment=1)
    rng = np.random.default_rng(5)
    vertices, faces = system.sim.surfaces()[0]
    for t in range(1, plan.n_stages + 1, 2):
        q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        cov = np.zeros((7, 7))
        cov[:3, :3] = q @ np.diag([0.3, 1.0, 4.0]) @ q.T
        cov[3:, 3:] = 1e-4 * np.eye(4)
        rows = constraints(t, np.zeros(7), cov)
        p = plan.reduced[t, :3]
        # Reference: per triangle, the smallest Mahalanobis distance as a constrained minimisation
        # over its barycentric coordinates (SLSQP), independent of the whitening and Ericson's regions.
        inv = np.linalg.inv(cov[:3, :3])
        a, b, c = (vertices[faces[:, k]] for k in range(3))
        best = np.inf
        reach = 5.0 * math.sqrt(np.linalg.eigvalsh(cov[:3, :3])[-1])
        for i in range(len(faces)):
            corners = np.array([a[i], b[i], c[i]])
            if (
                np.linalg.norm(corners - p, axis=1).min()
                > reach + np.linalg.norm(corners - corners[0], axis=1).max()
            ):
                continue  # beyond 5 sds (a vertex-based bound): cannot be the nearest within 3.5
            best = min(best, _mahalanobis_to_triangle(a[i], b[i], c[i], p, inv))
        brute = math.sqrt(best)
        if brute > constraints.max_sigma + 0.2:
            continue
        assert rows is not None
        a_rows, b_rows = rows
        # Standard deviations to each half-space: b / sqrt(aᵀΣa); the obstacle's is the brute force's.
        sds = b_rows / np.sqrt(np.einsum("ij,jk,ik->i", a_rows[:, :3], cov[:3, :3], a_rows[:, :3]))
        assert np.min(np.abs(sds - brute)) < 1e-5 * max(brute, 1.0)
        # The half-space is tangent there: its boundary touches the surface, and p is on its safe side.
        assert np.all(b_rows > 0)


def _mahalanobis_to_triangle(a, b, c, p, inv) -> float:
    """min over the triangle (a, b, c) of (q − p)ᵀ inv (q − p), by SLSQP on its barycentric coordinates."""
    m = np.column_stack([b - a, c - a])

    def f(vw):
        d = a + m @ vw - p
        return float(d @ inv @ d)

    res = minimize(
        f, [1 / 3, 1 / 3], method="SLSQP", bounds=[(0, 1), (0, 1)],
        constraints=[{"type": "ineq", "fun": lambda vw: 1.0 - vw[0] - vw[1]}],
        options={"ftol": 1e-14, "maxiter": 200},
    )  # fmt: skip
    return float(res.fun)


def _box(lo, hi):
    """A box's corners (8, 3) and outward triangles (12, 3)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[(lo, hi)[i & 1][0], (lo, hi)[i >> 1 & 1][1], (lo, hi)[i >> 2 & 1][2]] for i in range(8)])
    f = [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4]]
    f += [[2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]
    return v, np.array(f)


def test_a_branching_obstacle_bounds_the_tip_on_each_branch(tmp_path):
    """One obstacle of two slabs 2 mm either side of the tip (a branching surface, as a bronchial
    tree): with one half-space per obstacle the estimator sees one slab and misses the other's
    collisions (9 points here); with up to two, the two half-spaces bound the tip between the slabs,
    the set the simulator calls free on the same 200,000 samples of the tip's Gaussian."""
    meshio = pytest.importorskip("meshio")
    va, fa = _box([25, 32, 15], [55, 40, 45])
    vb, fb = _box([25, 20, 15], [55, 28, 45])
    meshio.write(
        tmp_path / "tree.obj", meshio.Mesh(np.vstack([va, vb]), [("triangle", np.vstack([fa, fb + 8]))])
    )
    d = Scene3.builtin("block3d").to_dict()
    d["obstacles"] = [{"name": "tree", "surface": str(tmp_path / "tree.obj")}]
    sim = Simulator3(Scene3.from_dict(d), rigid=True)
    path = np.zeros((2, 7))
    path[:, :3] = [[0.0, 30.0, 30.0], [40.0, 30.0, 30.0]]
    sigma = 1.5
    cov = np.zeros((7, 7))
    cov[:3, :3] = sigma**2 * np.eye(3)
    x = path[1, :3] + sigma * np.random.default_rng(0).standard_normal((200_000, 3))
    free = ~sim.regions_at(x)[1].any(axis=1)
    for k, expected_rows in ((1, 1), (2, 2), (3, 2)):
        a, b = NeedleConstraints3(sim, path, points_per_segment=1, per_obstacle=k)(1, np.zeros(7), cov)
        assert len(b) == expected_rows
        np.testing.assert_allclose(b, 2.0 / sigma, rtol=1e-9)  # the slabs 2 mm away, in units of σ
        inside_rows = np.all((x - path[1, :3]) @ a[:, :3].T <= b, axis=1)  # a x̄ <= b, x̄ the deviation
        if k == 1:
            assert inside_rows.mean() - free.mean() > 0.08  # the other slab's collisions missed
        else:
            assert np.mean(inside_rows == free) > 0.999


def test_a_convex_obstacle_gives_one_half_space_however_many_are_allowed(rigid):
    """The block's vessels are convex: a second half-space per obstacle finds nothing on the safe side
    of the first, at every stage of every plan, so the rows are those of one per obstacle."""
    system, plans = rigid
    for c in evaluate_plans(system, plans, EvaluationSettings(mc_runs=0)).candidates:
        plan, apriori = c.plan, c.controller.apriori()
        one = NeedleConstraints3(system.sim, plan.reduced)
        three = NeedleConstraints3(system.sim, plan.reduced, per_obstacle=3)
        for t in range(plan.n_stages + 1):
            mean, cov = apriori.mean[t, :7], apriori.cov[t, :7, :7]
            r1, r3 = one(t, mean, cov), three(t, mean, cov)
            assert (r1 is None) == (r3 is None)
            if r1 is not None:
                np.testing.assert_array_equal(r3[0], r1[0])
                np.testing.assert_array_equal(r3[1], r1[1])


def test_the_tissue_boundary_bounds_a_tip_near_it(rigid):
    system, plans = rigid
    plan = plans[0]
    constraints = NeedleConstraints3(system.sim, plan.reduced)
    cov = np.diag([1.5**2] * 3 + [1e-4] * 4)
    # The first stage's tip is a few mm inside the entry face x = 0: a half-space x >= 0, at x/σ sds.
    rows = constraints(1, np.zeros(7), cov)
    assert rows is not None
    a, b = rows
    sds = b / np.sqrt(np.einsum("ij,jk,ik->i", a, cov, a))
    x = plan.reduced[1, 0]
    assert np.min(np.abs(sds - x / 1.5)) < 1e-6
    assert rows[0].shape[1] == 7


def test_the_surface_target_rule_matches_the_sphere_formula():
    scene = Scene3.builtin("block3d")
    sim = Simulator3(scene, rigid=True)
    x = np.r_[sim.target_center + [1.0, 2.0, 0.5], np.zeros(4)]
    cov = np.diag([1.5, 0.8, 2.0, 1e-4, 1e-4, 1e-4, 1e-4])
    exact = target_mass3(sim, x)(np.zeros(7), cov)
    sphere, sim.target_sphere = sim.target_sphere, None  # the same sphere, as a triangulated surface
    try:
        approx = target_mass3(sim, x)(np.zeros(7), cov)
    finally:
        sim.target_sphere = sphere
    # The rule's 4,096 scrambled-Sobol points (error ~1e-3) on the triangulated sphere (its volume
    # 1-2% short of the ball's): within 0.02.
    assert abs(approx - exact) < 0.02
    assert 0.1 < exact < 0.9


# -- the system and its linearisation -----------------------------------------------------------------


def test_the_3d_needle_passes_the_system_checks_and_its_chart_round_trips(rigid):
    system, plans = rigid
    check_system(system)
    y = plans[0].states[6]
    x = system.reduced(y)
    moved = x + np.r_[0.01, -0.02, 0.03, 1e-3, -2e-3, 5e-4, 0.01]
    np.testing.assert_allclose(system.reduced(system.with_reduced(y, moved)), moved, atol=1e-12)
    # A control beyond the curvature disc is scaled onto it; the filter is told what was applied.
    applied = clamped_control(system, np.array([9.0, 0.9, 0.9]))
    np.testing.assert_allclose(applied, [4.0, 0.9 / math.hypot(0.9, 0.9), 0.9 / math.hypot(0.9, 0.9)])
    stepped = system.step(y, np.array([9.0, 0.9, 0.9]), system.parameter_model.nominal)
    np.testing.assert_allclose(stepped.control, applied)
    with pytest.raises(ValueError, match="x"):
        system.with_reduced(y, np.r_[x[:3], 4.0, 0.0, 0.0, x[6]])


def test_the_system_pickles_as_what_rebuilds_it(rigid):
    system, plans = rigid
    restored = pickle.loads(pickle.dumps(system))
    # The restored simulator accepts the original's states and steps them alike.
    y = plans[0].states[3]
    u, s0 = plans[0].controls[3], system.parameter_model.nominal
    np.testing.assert_array_equal(
        restored.reduced(restored.step(y, u, s0)), system.reduced(system.step(y, u, s0))
    )


def test_the_jacobians_match_a_hand_differenced_step(rigid):
    system, plans = rigid
    plan = plans[1]
    lin = finite_differences(system, plan, "tissue")
    s0 = system.parameter_model.nominal
    t = 8
    y = plan.states[t]
    x = system.reduced(y)
    u = plan.controls[t]
    for j, h in [(0, 1e-2), (4, 1e-3), (5, 1e-3)]:  # tip x, a heading axis, the roll
        e = np.zeros(7)
        e[j] = h
        plus = system.reduced(system.step(system.with_reduced(y, x + e), u, s0))
        minus = system.reduced(system.step(system.with_reduced(y, x - e), u, s0))
        np.testing.assert_allclose(lin.A[t][:, j], (plus - minus) / (2 * h), atol=1e-5)
    e = np.array([0.0, 1e-3, 0.0])  # the first curvature command
    plus = system.reduced(system.step(y, u + e, s0))
    minus = system.reduced(system.step(y, u - e, s0))
    np.testing.assert_allclose(lin.B[t][:, 1], (plus - minus) / 2e-3, atol=1e-5)
    # The kinematics: a roll turns the curvature's direction, moving the next tip sideways.
    assert np.abs(lin.A[t][:3, 5]).max() > 1e-3


# -- the core's linearisation and closed loop against the generic ones --------------------------------


@pytest.mark.parametrize("deforming", [False, True])
def test_the_cores_linearisation_is_the_generic_finite_differences(deforming, rigid):
    """NeedleSystem3.linearize (needle_core::linearize3, on the plan's band in deforming tissue)
    against finite_differences over NeedleSystem3.step, matrix by matrix: both difference the same
    steps, so they agree to the differences' round-off (measured 1e-8); a wrong column, a
    sign, a parameter or a chart off by a stage is O(1e-3) or more."""
    if deforming:
        scene = _coarse_block()
        system = NeedleSystem3(Simulator3(scene))
        found = plan_candidates3(scene, replace(SETTINGS, n_plans=1), seed=1, simulator=system.sim)
        plan = Plan.from_controls(system, found.plans[0].controls[:8])
    else:
        system, plan = rigid[0], rigid[1][0]
    for sensor in ("tissue", "world"):
        core = linearize(system, plan, sensor)
        generic = finite_differences(system, plan, sensor)
        names = ["A", "B", "V", "S", "Phi", "H", "Hs", "Psi"] + (
            ["Gamma", "Omega"] if sensor == "world" else []
        )
        for name in names:
            a, b = getattr(core, name), getattr(generic, name)
            assert a.shape == b.shape, name
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-7, err_msg=f"{sensor} {name}")
        assert core.sensor == sensor
        if deforming:  # the tissue's parameters move the tip: Φ is compared where it is not zero
            assert np.abs(core.Phi[:, :3, 0]).max() > 1e-3


def test_a_systems_own_linearisation_is_checked(rigid, monkeypatch):
    """The contract's optional linearize is held to the system's shapes: a wrong one is a ValueError
    naming the matrix, not a controller of the wrong size later."""
    system, plans = rigid
    good = linearize(system, plans[0], "tissue")
    monkeypatch.setattr(system, "linearize", lambda plan, sensor: replace(good, A=good.A[:, :6, :6]))
    with pytest.raises(ValueError, match=r"system.linearize: A has shape"):
        linearize(system, plans[0], "tissue")
    monkeypatch.setattr(system, "linearize", lambda plan, sensor: good)
    with pytest.raises(ValueError, match="sensor"):
        linearize(system, plans[0], "world")


def _coarse_block() -> Scene3:
    """The built-in block in 10 mm cubes: deforming, and cheap to step fully."""
    d = Scene3.builtin("block3d").to_dict()
    d["tissue"]["element_size"] = 10.0
    return Scene3.from_dict(d)


@pytest.mark.parametrize("deforming", [False, True])
def test_the_cores_runs_are_the_generic_runs_run_by_run(deforming, rigid):
    if deforming:
        scene = _coarse_block()
        system = NeedleSystem3(Simulator3(scene))
        found = plan_candidates3(scene, replace(SETTINGS, n_plans=1), seed=1, simulator=system.sim)
        plans = [Plan.from_controls(system, found.plans[0].controls)]
    else:
        system, plans = rigid[0], rigid[1][:1]
    candidate = evaluate_plans(system, plans, EvaluationSettings(mc_runs=0, sensor="world")).candidates[0]
    # The streams' runs, then runs on chosen normals (certification's, the core's map of them against
    # the system's draws_from_normals over step).
    normals = np.random.default_rng(3).standard_normal(
        (12, draw_size(system, candidate.plan.n_stages, "persistent", "world"))
    )
    for solver, chosen in (("full", None), ("condensed", None), ("condensed", normals)):
        request = MonteCarloRequest(
            system, candidate.plan, candidate.controller, 12, 5, keep_trajectories=3, solver=solver
        )
        (chunk,) = chunks_of(request)
        chunk = replace(chunk, normals=chosen)
        core, generic = run_chunk(chunk), run_system_chunk(chunk)
        assert (core.band is not None) == (deforming and solver == "condensed")
        for name, column in core.columns.items():
            if column.dtype.kind == "f":
                np.testing.assert_allclose(column, generic.columns[name], atol=1e-9, err_msg=name)
            else:
                np.testing.assert_array_equal(column, generic.columns[name], err_msg=name)
        assert 0 < core.columns["success"].sum() or core.columns["collided"].any()


# -- the LQG gains against python-control -----------------------------------------------------------

#: A straight insertion: 100 stages of 4 mm, far enough for both Riccati recursions to converge.
STRAIGHT_STAGES, STRAIGHT_DELTA = 100, 4.0


@pytest.fixture(scope="module")
def straight() -> tuple[NeedleSystem3, Plan]:
    """A straight insertion along x in a rigid 420 mm bar, the bevel turned 30° about the axis so that
    the tip frame's normal plane is no pair of world axes: its stage matrices are the same at every stage
    (the first's A also cuts the slack in L)."""
    d = Scene3.builtin("block3d").to_dict()
    length, turn = STRAIGHT_STAGES * STRAIGHT_DELTA, math.radians(30.0)
    d["name"] = "straight-bar"
    d["tissue"].update(lo=[0.0, 0.0, 0.0], hi=[length + 20.0, 20.0, 20.0], element_size=10.0)
    d["needle"].update(
        entry=[0.0, 10.0, 10.0], direction=[1.0, 0.0, 0.0], bevel=[0.0, math.cos(turn), math.sin(turn)]
    )
    d["obstacles"] = []
    d["target"]["center"] = [length, 10.0, 10.0]
    system = NeedleSystem3(Simulator3(Scene3.from_dict(d), rigid=True))
    controls = np.tile([STRAIGHT_DELTA, 0.0, 0.0], (STRAIGHT_STAGES, 1))
    return system, Plan.from_controls(system, controls)


def _straight_stage(scene: Scene3, delta: float, sensor: str) -> tuple[np.ndarray, ...]:
    """A, B, V (one stage after the first) and H of a straight insertion in rigid tissue, by hand.

    With the entry frame R₀ = [b₁ b₂ τ] (τ the direction, b₁ the bevel's part normal to it) and k the
    curvature's frame coordinates, model §14's arc at k = 0 and §15's chart R = R₀ exp([ξ]×) give to
    first order P' = P + δ R₀ (e₃ + ξ × e₃) + δ²/2 (k₁ b₁ + k₂ b₂), ξ' = ξ + δ e₃ × k, L' = L + δ; with
    δ = u₀ (1 + e_δ) and k = κ_max (u₁, u₂) + (e_κ1, e_κ2). The tissue sensor sees P, the world one
    φ(P) = P and the target's image, which nothing moves.
    """
    tau = np.array(scene.needle.direction, dtype=np.float64) / np.linalg.norm(scene.needle.direction)
    b1 = np.array(scene.needle.bevel, dtype=np.float64)
    b1 -= (b1 @ tau) * tau
    b1 /= np.linalg.norm(b1)
    r0 = np.column_stack([b1, np.cross(tau, b1), tau])
    kappa = scene.needle.max_curvature
    cross_e3 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # ξ × e₃ = −[e₃]× ξ
    A = np.eye(7)
    A[:3, 3:6] = -delta * r0 @ cross_e3
    B = np.zeros((7, 3))
    B[:3, 0], B[6, 0] = tau, 1.0
    B[:3, 1:] = kappa * delta**2 / 2 * r0[:, :2]
    B[3:6, 1] = kappa * delta * np.array([0.0, 1.0, 0.0])  # e₃ × e₁ = e₂
    B[3:6, 2] = -kappa * delta * np.array([1.0, 0.0, 0.0])  # e₃ × e₂ = −e₁
    V = np.column_stack([delta * B[:, 0], B[:, 1:] / kappa])
    H = np.eye(3, 7) if sensor == "tissue" else np.vstack([np.eye(3, 7), np.zeros((3, 7))])
    return A, B, V, H


@pytest.mark.parametrize("noise_model", ["per_stage", "persistent"])
@pytest.mark.parametrize("sensor", ["tissue", "world"])
def test_the_lqg_gains_of_a_straight_insertion_are_dlqr_and_dlqe(straight, sensor, noise_model):
    """The 3-D needle's LQR and Kalman gains, as the pipeline designs them on its own linearisation
    (linearize, then design_controller with the system's cost and covariances), against python-control's
    dlqr / dlqe on the stage matrices written by hand (_straight_stage) and the weights and noise model
    §15 states, on a straight insertion in rigid tissue, which is time-invariant after its first stage.

    dlqr / dlqe are defined on w = (P, ξ₁, ξ₂) only: the roll ξ₃ is neither steered, weighed nor seen,
    and L is steered but neither weighed nor seen, so the full 7-state has no stabilising DARE solution.
    The rest is what the recursions give exactly. A's columns of ξ₃ and L (after the first stage) are
    their unit vectors (a roll turns no curvature when there is none), so w's rows are closed and with C
    zero on ξ₃, L and the parameters, S_T is zero on their rows, hence BᵀSA and the gain's columns on
    them, hence every S_t: the LQR gains are dlqr's on w and zero on the rest. On the filter's side ξ₃
    has no noise, no coupling and a diagonal P₀: its gain row is zero and its variance stays P₀'s; L − τᵀP
    is constant (δ and e_δ move both alike), so L's gain row tends to τᵀ times the tip's as the filter
    forgets the start, by (1 − K_ττ)^T ≈ 0.67^100; the parameters (persistent) do nothing in rigid
    tissue (S = 0): zero gains, their prior kept.

    The package's matrices are central differences, off the hand-written ones by their truncation (the
    rotation's curvature over the step): 3e-9 of A and B, 2.4e-8 of V, measured; the gains then differ
    by at most 3e-8 relative (measured), held to 1e-6, and ξ₃'s variance, through A's 1 − 2.6e-9 on its
    diagonal squared over 100 stages, by 5e-7, held to 5e-6. The planted faults of conftest.py's issue 29
    table moved the gains by 0.48 to 2 relative.
    """
    system, plan = straight
    scene, u = system.scene, system.scene.uncertainty
    A, B, V, H = _straight_stage(scene, STRAIGHT_DELTA, sensor)
    lin = linearize(system, plan, sensor)
    for name, ref, got in (("A", A, lin.A[1:]), ("B", B, lin.B), ("V", V, lin.V), ("H", H, lin.H[1:])):
        scale = 1e-7 * np.abs(ref).max()
        np.testing.assert_allclose(got, np.broadcast_to(ref, got.shape), rtol=0, atol=scale, err_msg=name)
    pc = design_controller(lin, system, noise_model).controller
    n = 7 if noise_model == "per_stage" else 11
    T, p = STRAIGHT_STAGES, H.shape[0]
    assert pc.L.shape == (T, 3, n) and pc.K.shape == (T, n, p)
    w, tol = slice(0, 5), 1e-6
    # LQR: model §15's weights, 1/mm² on the tip, 100/rad² on ξ₁, ξ₂; 1/mm² on δ, 0.1 on each curvature.
    C, D = np.diag([1.0, 1.0, 1.0, 100.0, 100.0]), np.diag([1.0, 0.1, 0.1])
    K_lqr, S_lqr, _ = control.dlqr(A[w, w], B[w], C, D)
    far = T // 2  # the first half's gains have converged to round-off (the slowest pole is 0.66)
    L_far, S_far = pc.L[:far, :, w], pc.cost_to_go[1 : far + 1, w, w]
    np.testing.assert_allclose(
        L_far, np.broadcast_to(-K_lqr, L_far.shape), rtol=0, atol=tol * np.abs(K_lqr).max()
    )
    np.testing.assert_allclose(
        S_far, np.broadcast_to(S_lqr, S_far.shape), rtol=0, atol=tol * np.abs(S_lqr).max()
    )
    assert np.abs(pc.L[1:, :, 5:]).max() <= tol * np.abs(K_lqr).max()
    assert np.abs(pc.cost_to_go[1:, 5:, :]).max() <= tol * np.abs(S_lqr).max()
    # Kalman: dlqe's predictor gain A K and a-priori covariance X, whose update gives P_post (the last
    # stage's: the filter's slowest pole is 0.84, its covariance converges by 0.84² a stage).
    M = np.diag([u.sigma_insertion, u.sigma_curvature, u.sigma_curvature]) ** 2
    N = u.imaging_noise**2 * np.eye(p)
    L_dlqe, X, _ = control.dlqe(A[w, w], V[w], H[:, w], M, N)
    K, P = pc.K[-1], pc.P_post[-1]
    np.testing.assert_allclose(A[w, w] @ K[w], L_dlqe, rtol=0, atol=tol * np.abs(L_dlqe).max())
    post = X - X @ H[:, w].T @ np.linalg.solve(H[:, w] @ X @ H[:, w].T + N, H[:, w] @ X)
    np.testing.assert_allclose(P[w, w], post, rtol=0, atol=tol * np.abs(post).max())
    tiny = tol * np.abs(K[w]).max()
    assert np.abs(K[5]).max() <= tiny and np.abs(K[7:]).max(initial=0.0) <= tiny
    assert P[5, 5] == pytest.approx(u.initial_heading**2, rel=5e-6)
    assert np.abs(np.delete(P[5], 5)).max() <= tol * P[5, 5]
    np.testing.assert_allclose(K[6], B[:3, 0] @ K[:3], rtol=0, atol=tiny)  # B[:3, 0] = τ
    if noise_model == "persistent":
        sp = [
            u.log_sigma_youngs_modulus,
            u.sigma_poisson_ratio,
            u.log_sigma_friction,
            u.log_sigma_cutting_force,
        ]
        np.testing.assert_allclose(P[7:, 7:], np.diag(sp) ** 2, rtol=1e-12, atol=0)


# -- the estimate against the closed loop ------------------------------------------------------------


def test_the_3d_estimate_agrees_with_closed_loop_monte_carlo(rigid):
    system, plans = rigid
    runs = 2000 if FULL_PRECISION else 400
    result = evaluate_plans(system, plans, EvaluationSettings(mc_runs=runs, validate_top=None, seed=2))
    est = np.array([c.probability for c in result.candidates])
    mc = np.array([c.validation.success_rate for c in result.candidates])
    # The claim (issue 29): a truncated MAE of 3 points. The bound is the claim plus what the rates'
    # noise adds; it fails a mean error of detectable_mae nine times in ten: about 12 points with
    # CI's 400 runs a plan, 6 with NEEDLE_TEST_FULL=1's 2,000.
    ses = [rate_se(p, runs) for p in mc]
    mae = float(np.mean(np.abs(est - mc)))
    assert mae <= mae_bound(0.03, 0.03, ses), (est, mc)
    # Each plan within 5 points beyond its Monte-Carlo error: a filter told the box-clipped control
    # instead of the one the disc allows (a planted fault) puts one of these plans 17 points off.
    for e, c in zip(est, result.candidates, strict=True):
        assert_rate_agrees(e, int(c.validation.counts["success"]), runs, allowance=0.05)
    assert detectable_mae(0.03, 0.03, ses) < (0.08 if FULL_PRECISION else 0.15)
    assert est.min() < 0.9  # the plans differ: one passes close to a vessel or the target's edge
    for c in result.candidates:
        assert c.validation.final_deviation.shape == (runs, 7)


def _rotated(scene: Scene3) -> Scene3:
    """The scene turned by 120° about (1, 1, 1): (x, y, z) -> (z, x, y), a box onto a box."""
    q = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    d = scene.to_dict()
    turn = lambda v: (q @ np.asarray(v, float)).tolist()  # noqa: E731
    d["tissue"]["lo"], d["tissue"]["hi"] = turn(d["tissue"]["lo"]), turn(d["tissue"]["hi"])
    for key in ("entry", "direction", "bevel"):
        d["needle"][key] = turn(d["needle"][key])
    for o in d["obstacles"]:
        o["cylinder"] = [turn(p) for p in o["cylinder"]]
    d["target"]["center"] = turn(d["target"]["center"])
    d["name"] = scene.name + "-turned"
    return Scene3.from_dict(d)


def test_a_rotation_of_the_whole_scene_leaves_the_estimates_unchanged(rigid):
    system, plans = rigid
    turned = NeedleSystem3(Simulator3(_rotated(system.sim.scene), rigid=True))
    q = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    settings = EvaluationSettings(mc_runs=300, validate_top=1, seed=4)
    here = evaluate_plans(system, plans, settings)
    there_plans = [Plan.from_controls(turned, p.controls) for p in plans]
    for p, r in zip(plans, there_plans, strict=True):
        np.testing.assert_allclose(r.reduced[:, :3], p.reduced[:, :3] @ q.T, atol=1e-9)
        np.testing.assert_allclose(r.reduced[:, 3:], p.reduced[:, 3:], atol=1e-9)
    there = evaluate_plans(turned, there_plans, settings)
    for a, b in zip(here.candidates, there.candidates, strict=True):
        assert b.probability == pytest.approx(a.probability, abs=1e-6)
        for m in a.baselines:
            assert b.baselines[m] == pytest.approx(a.baselines[m], abs=1e-6)
    # The runs differ (the draws are in world axes), their rates only by the Monte-Carlo error.
    for a, b in zip(here.candidates, there.candidates, strict=True):
        va, vb = a.validation, b.validation
        if va is None:
            assert vb is None
            continue
        assert abs(va.success_rate - vb.success_rate) <= 4 * math.hypot(
            rate_se(va.success_rate, 300), rate_se(vb.success_rate, 300)
        )


def test_lqgmp_scores_the_tip_in_three_dimensions(rigid):
    """LQG-MP's χ score counts the workspace's degrees of freedom: 3 for the tip in 3-D."""
    system, plans = rigid
    from needle_py.estimation.constraints import plan_success_probability
    from needle_py.pipeline.workflow import assess_plan

    controller, _, baselines, _ = assess_plan(system, plans[2], sensor="tissue")
    three = plan_success_probability(controller, system, method="lqgmp", dof=3).probability
    two = plan_success_probability(controller, system, method="lqgmp", dof=2).probability
    assert baselines["lqgmp"] == pytest.approx(three, abs=1e-12)
    assert three < two - 1e-3  # a third dimension to stray in: a lower score


def test_a_start_whose_spread_reaches_an_obstacle_counts_its_collisions():
    """A vessel 0.1 mm beside the entry (σ = 0.3 mm per axis): about 37% of the starts lie inside it
    and their first cut collides, as on the Med-RAD lung case's starts beside the bronchial tree.
    The estimate counts them at stage 0; without that check (a planted fault) it read 0.93 where
    Monte Carlo gave 0.56 on the lung, and here about 1.0 against about 0.6."""
    d = Scene3.builtin("block3d").to_dict()
    d["needle"]["entry"] = [5.0, 30.0, 30.0]
    d["obstacles"] = [{"name": "beside", "cylinder": [[5.0, 33.1, 20.0], [5.0, 33.1, 40.0]], "radius": 3.0}]
    scene = Scene3.from_dict(d)
    sim = Simulator3(scene, rigid=True)
    system = NeedleSystem3(sim)
    found = plan_candidates3(scene, replace(SETTINGS, n_plans=1), seed=1, simulator=sim, rigid=True)
    plans = [Plan.from_controls(system, found.plans[0].controls)]
    runs = 1000
    result = evaluate_plans(system, plans, EvaluationSettings(mc_runs=runs, seed=4))
    c = result.candidates[0]
    first = float(c.estimate.stage_factors[0])
    survived = 1.0 - c.validation.counts["collided"] / runs
    assert 0.5 < first < 0.75, first  # Φ(0.1 / 0.3) = 0.63 of the starts outside the vessel
    assert c.validation.counts["collided"] > 0.25 * runs
    # The stage factors against the runs' survival: the same 5 points' allowance as the estimate's test.
    assert_rate_agrees(float(np.prod(c.estimate.stage_factors)), round(survived * runs), runs, allowance=0.05)
    assert_rate_agrees(c.probability, int(c.validation.counts["success"]), runs, allowance=0.05)


# -- certification in 3-D (issue 30 item 5) -------------------------------------------------------


@pytest.mark.parametrize("mode", ["persistent", "per_stage"])
def test_the_3d_draw_factors_are_the_cores_map_of_the_normals(mode, rigid):
    """draws_from_normals (the core's map) against draw_factors (what the linear loop maps the same
    normals by), segment by segment of the layout written out here: s_p (4), the initial error of
    (P, ξ) (6; the inserted length none), then per stage s_p again (per_stage), s_a (3), imaging (n_z)."""
    system, plans = rigid
    T, pm = plans[0].n_stages, system.parameter_model
    for sensor, n_z in (("tissue", 3), ("world", 6)):
        Lp, La, L0, LN = draw_factors(system, sensor)
        d = draw_size(system, T, mode, sensor)
        assert d == 4 + 6 + T * (3 + n_z) + (4 * (T - 1) if mode == "per_stage" else 0)
        xi = 0.5 * np.random.default_rng(4).standard_normal(d)  # ν stays far inside its clip
        draws = system.draws_from_normals(xi, T, mode, sensor)
        theta = pm.coordinates(draws.parameters)
        nominal = pm.coordinates(pm.nominal)
        np.testing.assert_allclose(draws.initial, L0 @ xi[4:10], rtol=1e-12, atol=1e-15)
        at, s_p = 10, xi[:4]
        for t in range(T):
            if mode == "per_stage" and t > 0:
                s_p, at = xi[at : at + 4], at + 4
            np.testing.assert_allclose(theta[t, :4], nominal[:4] + Lp @ s_p, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(
                theta[t, 4:], nominal[4:] + La @ xi[at : at + 3], rtol=1e-12, atol=1e-15
            )
            np.testing.assert_allclose(
                draws.imaging[t], LN @ xi[at + 3 : at + 3 + n_z], rtol=1e-12, atol=1e-15
            )
            at += 3 + n_z
        assert at == d


@pytest.fixture(scope="module")
def certified3(rigid):
    """The first block3d plan's certificate (a fixed budget of 600 runs) and a plain Monte Carlo of
    2,000 runs of another seed: (certificate, the plain rate, its runs)."""
    system, plans = rigid
    runs = 2000
    c = evaluate_plans(system, plans[:1], EvaluationSettings(mc_runs=runs, seed=11)).candidates[0]
    settings = CertificationSettings(half_width=1e-4, max_runs=600, seed=3, linear_samples=20000)
    return certify(system, c.plan, c.controller, settings), c.validation.success_rate, runs


def test_the_3d_linear_loop_agrees_with_the_simulator_run_by_run(certified3):
    """g and f on the same normals: the 3-D linear loop agreed with the simulator's runs on 94.5% of
    600 (p ≈ 0.77); it must on at least 90%. A linear loop that read the initial error's normals in
    another order (position for heading) agreed on 81%."""
    cert, _, _ = certified3
    agreement = float(np.mean(cert.success == cert.linear_success))
    assert agreement >= 0.9, agreement
    assert cert.variance_reduction is not None and cert.variance_reduction > 2


def test_a_3d_certificate_agrees_with_plain_monte_carlo(certified3):
    """The core's runs on chosen normals (mixture proposal, linear control variate) unbiased against
    an independent plain Monte Carlo of 2,000 runs: |difference| within Z_TEST standard errors of it.
    With se ≈ 1.0 point (certified, 600 runs) and 0.95 (plain) the tolerance is 4.5 points and a
    bias of 6.4 fails nine times in ten; draws_from_normals with σ doubled puts it 14 points off."""
    cert, p_mc, runs = certified3
    se_mc = math.sqrt(p_mc * (1 - p_mc) / runs)
    tolerance = Z_TEST * math.hypot(cert.standard_error, se_mc)
    assert cert.ended == "budget" and cert.runs == 600
    assert abs(cert.estimate - p_mc) <= tolerance, (cert.estimate, p_mc, tolerance)
    print(f"certified {cert.estimate:.4f} ± {cert.standard_error:.4f}, plain {p_mc:.4f} ± {se_mc:.4f}")
    assert (Z_TEST + Z_POWER) * math.hypot(cert.standard_error, se_mc) < 0.08
    assert cert.interval[0] <= cert.estimate <= cert.interval[1]
    assert cert.proposal.sources  # the mixture is centred at the 3-D stage constraints' design points


def test_the_3d_targets_design_point_is_the_most_likely_miss(rigid):
    """The goal's design point from its support function (NeedleSystem3.goal_support, a sphere): on
    each block3d plan the linear loop's final tip at ξ* lies on the target's sphere (to 1e-6 mm: the
    nearest miss touches it), and no ξ of norm 0.999 β* in 20,000 directions misses (the nearest of
    the linear loop's misses, FORM's design point). The grid's unrefined direction put the tip
    0.016 mm beyond the sphere on the first plan; the support function's radius taken negative gives
    a negative β."""
    from needle_py.certification.linear import linear_closed_loop

    system, plans = rigid
    centre, radius = system.sim.target_sphere
    rng = np.random.default_rng(4)
    for plan in plans:
        pc = design_controller(linearize(system, plan, sensor="tissue"), system)
        loop = linear_closed_loop(system, plan, pc)
        (point,) = [p for p in loop.design_points() if p.source == "target"]
        C = loop.tip_maps()[-1][:3]
        tip = loop.x_final[:3] + C @ point.xi
        assert np.linalg.norm(tip - centre) == pytest.approx(radius, abs=1e-6)
        assert np.linalg.norm(point.xi) == pytest.approx(point.beta, rel=1e-12)
        xi = rng.normal(size=(20_000, loop.size))
        xi *= 0.999 * point.beta / np.linalg.norm(xi, axis=1)[:, None]
        tips = loop.x_final[:3] + xi @ C.T
        assert (np.linalg.norm(tips - centre, axis=1) <= radius).all()


def test_a_goal_support_of_the_wrong_shape_is_named(rigid):
    from needle_py.certification.linear import linear_closed_loop
    from needle_py.contract import goal_support

    system, plans = rigid

    class Bad(NeedleSystem3):
        def goal_support(self, directions):
            return np.zeros((len(directions), 2))

    bad = Bad(system.sim)
    with pytest.raises(
        ValueError, match=r"system.goal_support: returned h of shape \(4, 2\), expected \(4,\)"
    ):
        goal_support(bad, np.eye(4, 3))
    pc = design_controller(linearize(bad, plans[0], sensor="tissue"), bad)
    with pytest.raises(ValueError, match="system.goal_support"):
        linear_closed_loop(bad, plans[0], pc).design_points()


def test_a_3d_run_certifies_its_chosen_plan_as_a_pipeline_stage(rigid):
    """evaluate_plans on the 3-D needle (a System) with ``certify``: the best-estimated candidate
    certified, the others not; the certificate's interval as wide as asked."""
    system, plans = rigid
    settings = EvaluationSettings(mc_runs=0, certify=CertificationSettings(half_width=0.05, seed=2))
    result = evaluate_plans(system, plans, settings)
    best = max(range(len(plans)), key=lambda i: result.candidates[i].probability)
    certified = [i for i, c in enumerate(result.candidates) if c.certificate is not None]
    assert certified == [best]
    cert = result.candidates[best].certificate
    assert cert.ended == "reached" and cert.half_width <= 0.05 and cert.settings.seed == 1
