"""The chance-constrained refinement of 3-D plans (issue 29 item 4, model §10 in 3-D): its half-spaces
are the estimator's, its linear model of a correction predicts the rolled-out cut to second order, the
curvature stays in its disc, a mask target's ball lies inside the target, and a refined block3d plan
validates better in Monte Carlo than the plan it started from; bad arguments are named."""

from __future__ import annotations

import numpy as np
import pytest

from needle_py import Scene, Simulator
from needle_py.estimation.constraints3 import NeedleConstraints3
from needle_py.planning.planner import Plan, PlannerSettings
from needle_py.planning.planner3 import plan_candidates3
from needle_py.refinement.sequential_convex import (
    Ball,
    ChanceConstraints,
    RefinementResult,
    RefinementSettings,
    StepProblem,
    control_sensitivities,
    solve_step,
)
from needle_py.refinement.sequential_convex3 import (
    chance_constraints3,
    control_bounds3,
    nominal_outcome3,
    refine3,
    target_ball,
)
from needle_py.systems.needle3 import NeedleSystem3
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3
from needle_py.validation.montecarlo import monte_carlo

#: block3d's first plan of seed 1 stopped at the target's rim (aim_inside=False): its estimate 0.48.
SETTINGS = PlannerSettings(1, None, max_iterations=20_000, max_tree_iterations=1000, aim_inside=False)


@pytest.fixture(scope="module")
def system() -> NeedleSystem3:
    return NeedleSystem3(Simulator3(Scene3.builtin("block3d"), rigid=True))


@pytest.fixture(scope="module")
def rim(system: NeedleSystem3) -> Plan:
    found = plan_candidates3(system.scene, SETTINGS, seed=1, simulator=system.sim, rigid=True)
    assert found.status == "found" and len(found.plans) == 1
    return Plan.from_controls(system, found.plans[0].controls)


@pytest.fixture(scope="module")
def refined(system: NeedleSystem3, rim: Plan) -> RefinementResult:
    return refine3(rim, system, RefinementSettings(max_iterations=4))


def test_the_chance_constraints_are_the_estimators_half_spaces(system, rim, refined) -> None:
    """Stage by stage, the refinement's rows are NeedleConstraints3's (the estimator's, with the same
    reach) normalised: the same half-spaces, each with the cut point it was found at (a fraction k/n
    of the cut) and its source (an obstacle, or −1 for the tissue's boundary, at the stage's end)."""
    ap = refined.initial_controller.apriori()
    nc = NeedleConstraints3(system.sim, rim.reduced, 4, 10.0)
    cc = chance_constraints3(nc, ap.mean, ap.cov)
    assert cc.size > 0 and cc.dim == 3
    for t in range(1, rim.n_stages + 1):
        rows = nc(t, ap.mean[t], ap.cov[t])
        here = np.asarray(cc.stage) == t
        if rows is None:
            assert not here.any()
            continue
        a, b = rows
        norm = np.linalg.norm(a[:, :3], axis=1)
        np.testing.assert_allclose(np.asarray(cc.normal)[here], a[:, :3] / norm[:, None], atol=1e-12)
        np.testing.assert_allclose(np.asarray(cc.offset)[here], b / norm, atol=1e-12)
    fractions = np.asarray(cc.fraction)
    assert np.all(np.isin(np.round(4 * fractions, 12), [1, 2, 3, 4]))
    assert (fractions < 1).any()  # the obstacles' points are along the cuts, not all at their ends
    assert np.all(fractions[np.asarray(cc.source) == -1] == 1.0)
    assert set(np.asarray(cc.source)) <= set(range(-1, len(system.sim.surfaces()) - 1))


def test_each_half_space_carries_the_cut_point_it_was_found_at(system, rim, refined) -> None:
    """An obstacle's half-space of stage t is taken at the cut point nearest the obstacle in the
    covariance's metric: its margin (b − a·μ)/σ is that point's Mahalanobis distance to the surface,
    the smallest over the cut's points, and its fraction names that point. Checked against each
    point's own distance (the surface's whitened nearest point); a fraction recorded as the stage's end
    whatever the point fails it."""
    ap = refined.initial_controller.apriori()
    nc = NeedleConstraints3(system.sim, rim.reduced, 4, 10.0)
    checked = 0
    for t in range(1, rim.n_stages + 1):
        mean, cov = ap.mean[t], ap.cov[t]
        chol = np.linalg.cholesky(0.5 * (cov[:3, :3] + cov[:3, :3].T))
        reach = 10.0 * np.sqrt(np.linalg.eigvalsh(cov[:3, :3])[-1])
        start, end = rim.reduced[t - 1, :3], rim.reduced[t, :3]
        for a, b, fraction, source in nc.half_spaces(t, mean, cov):
            if source < 0:
                continue
            sigma = np.sqrt(a @ cov[:3, :3] @ a)
            margin = (b - a @ mean[:3]) / sigma
            distances = []
            for s in (0.25, 0.5, 0.75, 1.0):
                found = nc._obstacles[source].half_spaces(
                    start + s * (end - start) + mean[:3], chol, reach, False, 1
                )
                distances.append(found[0][0] if found else np.inf)
            assert margin == pytest.approx(min(distances), rel=1e-9)
            assert distances[int(round(4 * fraction)) - 1] == pytest.approx(margin, rel=1e-9)
            checked += 1
    assert checked >= 3


def test_the_linear_model_of_a_correction_predicts_the_rolled_out_cut(system, rim) -> None:
    """x̄ ≈ ((1 − s) G_{t−1} + s G_t) Δu at a fraction s along each cut (what the chance rows
    constrain) against the same point of the cut rolled out with the corrected controls: the error
    is second order, so halving Δu quarters it (ratio 4 within 25%), and at ε = 10⁻³ of the controls'
    scale it is below 1% of the shift."""
    lin = system.linearize(rim, "tissue")
    G = control_sensitivities(lin.A, lin.B)
    direction = np.random.default_rng(5).normal(size=rim.controls.shape) * [0.5, 0.05, 0.05]

    def errors(eps: float) -> tuple[float, float]:
        du = eps * direction
        moved = Plan.from_controls(system, rim.controls + du)
        shift = moved.reduced[:, :3] - rim.reduced[:, :3]
        worst, size = 0.0, 0.0
        for t in range(1, rim.n_stages + 1):
            for s in (0.25, 1.0):
                actual = (1 - s) * shift[t - 1] + s * shift[t]
                predicted = ((1 - s) * G[t - 1, :3] + s * G[t, :3]) @ du.ravel()
                worst = max(worst, float(np.linalg.norm(actual - predicted)))
                size = max(size, float(np.linalg.norm(actual)))
        return worst, size

    e1, size = errors(1e-3)
    e2, _ = errors(5e-4)
    assert e1 <= 0.01 * size
    assert 3.0 <= e1 / e2 <= 5.0, (e1, e2)


def test_the_curvature_stays_in_its_disc() -> None:
    """A toy step whose target pulls the tip along (c1, c2) = (1, 1) (tip x, y = c1, c2): the box alone
    would give c = (0.8, 0.8), |c| = 1.13 beyond the needle's disc; with the disc of radius 0.8 the
    step ends on it, along the diagonal."""
    G = np.zeros((2, 3, 3))
    G[1, 0, 1] = G[1, 1, 2] = 1.0
    problem = StepProblem(
        G,
        ChanceConstraints.empty(3),
        Ball(np.array([2.0, 2.0, 0.0]), 1.0),
        np.zeros(3),
        0.01 * np.eye(3),
        np.array([[5.0, 0.0, 0.0]]),
        np.array([[4.0, -0.8, -0.8]]),
        np.array([[6.0, 0.8, 0.8]]),
        10.0,
        (1.0, 1.0, 1.0),
        curvature_radius=np.array([0.8]),
    )
    step = solve_step(problem)
    c = step.delta_u[0, 1:]
    assert step.usable and np.hypot(*c) == pytest.approx(0.8, abs=1e-6)
    assert c[0] == pytest.approx(c[1], abs=1e-6)


def test_the_targets_ball_lies_inside_the_target(system, tmp_path) -> None:
    """A sphere target is its own ball; a mask's (the L of tests/test_planning_aim3d.py) is the ball
    at its deepest point with the margin there as radius: every point of it, 2,000 sampled inside and
    on its surface, is inside the target by the simulator's own containment."""
    from test_planning_aim3d import _l_shaped_target

    sphere = system.sim.target_sphere
    ball = target_ball(system.sim)
    np.testing.assert_array_equal(ball.centre, sphere[0])
    assert ball.radius == sphere[1]
    sim = Simulator3(_l_shaped_target(tmp_path), rigid=True)
    ball = target_ball(sim)
    assert ball.radius == pytest.approx(float(sim.target_margin(sim.target_deepest_point[None, :])[0]))
    rng = np.random.default_rng(0)
    v = rng.normal(size=(2000, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    r = ball.radius * np.r_[rng.uniform(size=1000) ** (1 / 3), np.full(1000, 1 - 1e-9)]
    assert sim.regions_at(ball.centre + r[:, None] * v)[2].all()


def test_a_refined_plan_succeeds_more_often_in_monte_carlo(system, rim, refined) -> None:
    """The rim plan (estimate 0.48) refined: each accepted iterate a nominal success whose estimate
    beats the one before, within the control bounds and the curvature disc, replayed bit for bit;
    and 500 closed-loop runs of each (the same seed) separate the two intervals (measured: 0.49 → 1.00
    on 2,000)."""
    accepted = [it for it in refined.iterations if it.accepted]
    assert accepted, refined.message
    previous = refined.initial_probability
    lo, hi, radius = control_bounds3(system, rim.controls)
    for it in accepted:
        plan = Plan.from_controls(system, it.controls)
        assert nominal_outcome3(system, plan) == "ok"
        assert it.probability > previous
        previous = it.probability
        assert (it.controls >= lo).all() and (it.controls <= hi).all()
        assert (np.hypot(it.controls[:, 1], it.controls[:, 2]) <= radius + 1e-7).all()
    np.testing.assert_array_equal(refined.plan.controls, accepted[-1].controls)
    np.testing.assert_array_equal(
        Plan.from_controls(system, refined.plan.controls).reduced, refined.plan.reduced
    )
    before = monte_carlo(system, refined.initial_plan, refined.initial_controller, 500, seed=11)
    after = monte_carlo(system, refined.plan, refined.controller, 500, seed=11)
    assert after.interval[0] > before.interval[1], (before.interval, after.interval)


def test_refine3_rejects_bad_arguments(system, rim) -> None:
    with pytest.raises(ValueError, match="system: expected a NeedleSystem3"):
        refine3(rim, Simulator(Scene.builtin("small")))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="solver: a 3-D plan"):
        refine3(rim, system, RefinementSettings(solver="full"))
    with pytest.raises(ValueError, match="sensor"):
        refine3(rim, system, sensor="image")
    with pytest.raises(ValueError, match="plan: expected a Plan"):
        refine3(rim.controls, system)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="curvature_radius: only for controls"):
        StepProblem(
            np.zeros((2, 2, 2)),
            ChanceConstraints.empty(),
            Scene.builtin("small").target,
            np.zeros(2),
            np.eye(2),
            np.zeros((1, 2)),
            -np.ones((1, 2)),
            np.ones((1, 2)),
            1.0,
            curvature_radius=np.ones(1),
        )
    with pytest.raises(ValueError, match="radius: must be > 0"):
        Ball(np.zeros(3), 0.0)
