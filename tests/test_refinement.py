"""Chance-constrained plan refinement (model §10): the control-correction model against the linear
recursion, the second-order-cone programme against toy problems with known optima, failed solves
that leave the plan alone, and on the default scene accepted iterates that are real collision-free
rollouts into the target and a refined plan that does better in closed-loop Monte Carlo."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from needle_py import Scene, Simulator
from needle_py.apps.experiments import refinement_experiment
from needle_py.planning.planner import Plan, PlannerSettings, plan_candidates
from needle_py.refinement.sequential_convex import (
    ChanceConstraints,
    RefinementResult,
    RefinementSettings,
    StepProblem,
    control_bounds,
    control_sensitivities,
    nominal_outcome,
    refine,
    solve_step,
    step_programme,
)
from needle_py.tissue.scene import Target
from needle_py.validation.montecarlo import monte_carlo

# --- the linear model of a correction -----------------------------------------------------------


def test_control_sensitivities_match_the_linear_recursion() -> None:
    rng = np.random.default_rng(3)
    T, n, m = 7, 4, 2
    A = np.eye(n) + 0.2 * rng.standard_normal((T, n, n))
    B = rng.standard_normal((T, n, m))
    du = rng.standard_normal((T, m))
    G = control_sensitivities(A, B)
    x = np.zeros(n)
    np.testing.assert_array_equal(G[0], 0.0)
    for t in range(1, T + 1):
        x = A[t - 1] @ x + B[t - 1] @ du[t - 1]
        np.testing.assert_allclose(G[t] @ du.ravel(), x, rtol=1e-12, atol=1e-12)


# --- the programme on toy problems ----------------------------------------------------------------
# A point moved by its controls, p_t = p_{t−1} + u_{t−1}, two stages from p_0 = 0 with nominal
# u* = 0: G is [I 0] at stage 1 and [I I] at stage 2.

TOY_G = control_sensitivities(np.tile(np.eye(2), (2, 1, 1)), np.tile(np.eye(2), (2, 1, 1)))


def one_halfplane(normal, offset, sigma, stage=1, fraction=1.0) -> ChanceConstraints:
    return ChanceConstraints(
        np.array([stage]),
        np.array([fraction]),
        np.array([normal], dtype=float),
        np.array([offset], dtype=float),
        np.array([sigma], dtype=float),
        np.zeros(1),
        np.zeros(1, dtype=np.int64),
    )


def toy_step(constraints, target, trust_radius=10.0, bound=1.0, regularization=0.0, **kw):
    problem = StepProblem(
        TOY_G,
        constraints,
        target,
        np.zeros(2),
        0.25 * np.eye(2),
        np.zeros((2, 2)),
        -bound * np.ones((2, 2)),
        bound * np.ones((2, 2)),
        trust_radius,
    )
    return solve_step(
        problem,
        regularization=regularization,
        **kw,
    )


def test_socp_returns_the_known_optimum_of_a_linear_toy_problem() -> None:
    # Obstacle y ≥ 0.5 at stage 1 (σ = 0.5), target disc at (2, 1) of radius 1 (σ_T = 0.5), |u| ≤ 1.
    # Reaching x = 2 needs u_x = 1 in both stages; in y, k ≤ 1 − 2 y₁ (obstacle) and, as the second
    # stage can add at most 1, k ≤ 2(1 − |y₁|) for y₁ < 0 (target): both equal at y₁ = −1/4, k = 3/2.
    sol = toy_step(one_halfplane([0.0, 1.0], 0.5, 0.5), Target(center=np.array([2.0, 1.0]), radius=1.0))
    assert sol.status == "Solved"
    assert sol.margin == pytest.approx(1.5, abs=1e-7)
    # The x components sit on a flat (second-order) optimum of the disc, so they are only as exact
    # as the square root of the solver's gap tolerance.
    np.testing.assert_allclose(sol.delta_u, [[1.0, -0.25], [1.0, 1.0]], atol=1e-4)
    assert sol.current_margin == pytest.approx(2.0 * (1.0 - math.sqrt(5.0)), abs=1e-12)


def test_trust_region_limits_the_step_along_the_best_direction() -> None:
    # Only the target: with ‖Δu‖ ≤ ρ the final tip gets at most √2 ρ towards the centre c, by
    # moving both stages by (ρ/√2) ĉ; then k = (r − (|c| − √2 ρ))/σ_T.
    c, r, rho = np.array([2.0, 1.0]), 1.0, 0.5
    sol = toy_step(ChanceConstraints.empty(), Target(center=c, radius=r), trust_radius=rho)
    assert sol.status == "Solved"
    expected = (r - (np.linalg.norm(c) - math.sqrt(2.0) * rho)) / 0.5
    assert sol.margin == pytest.approx(expected, abs=1e-7)
    step = rho / math.sqrt(2.0) * c / np.linalg.norm(c)
    np.testing.assert_allclose(sol.delta_u, [step, step], atol=1e-6)
    assert sol.step_norm == pytest.approx(rho, abs=1e-7)


def _random_step_problem(seed: int, T: int, k: int) -> tuple[np.ndarray, ChanceConstraints]:
    """Control sensitivities of a random 2-D system and k chance constraints at stages 1 … T."""
    rng = np.random.default_rng(seed)
    A, B = np.eye(2) + 0.1 * rng.standard_normal((T, 2, 2)), rng.standard_normal((T, 2, 2))
    G = control_sensitivities(A, B)
    angles = rng.uniform(0.0, 2.0 * np.pi, k)
    cc = ChanceConstraints(
        np.array([1, 2, 2, 3]),
        np.array([1.0, 0.5, 1.0, 0.25]),
        np.c_[np.cos(angles), np.sin(angles)],
        rng.uniform(0.5, 1.5, k),
        rng.uniform(0.2, 0.5, k),
        rng.uniform(-0.1, 0.1, k),
        np.zeros(k, dtype=np.int64),
    )
    return G, cc


def test_socp_agrees_with_slsqp_on_a_random_linear_system() -> None:
    # Every constraint at once (half-planes mid-cut, disc target, bounds, trust region with scaled
    # controls) on a random 2-D system, against scipy's SLSQP on the same programme written with
    # explicit norms (convex, so a local optimum is the optimum).
    T, k = 3, 4
    G, cc = _random_step_problem(5, T, k)
    target = Target(center=np.array([1.5, -0.5]), radius=0.8)
    cov = np.array([[0.09, 0.02], [0.02, 0.04]])
    lo, hi, rho, scale = -0.6 * np.ones((T, 2)), 0.7 * np.ones((T, 2)), 0.9, np.array([1.0, 0.5])
    problem = StepProblem(G, cc, target, np.zeros(2), cov, np.zeros((T, 2)), lo, hi, rho, scale)
    sol = solve_step(problem, regularization=0.0)
    assert sol.status == "Solved"

    sigma_T = math.sqrt(np.linalg.eigvalsh(cov)[-1])
    d = np.tile(1.0 / scale, T)
    Gs = np.array([(1 - s) * G[t - 1, :2] + s * G[t, :2] for t, s in zip(cc.stage, cc.fraction, strict=True)])
    a_G = np.einsum("ki,kin->kn", cc.normal, Gs)

    def target_margin(z: np.ndarray) -> float:
        return target.radius - sigma_T * z[-1] - float(np.linalg.norm(G[T, :2] @ z[:-1] - target.center))

    constraints = [
        {"type": "ineq", "fun": lambda z: cc.offset - cc.mean - a_G @ z[:-1] - cc.sigma * z[-1]},
        {"type": "ineq", "fun": target_margin},
        {"type": "ineq", "fun": lambda z: rho**2 - np.sum((d * z[:-1]) ** 2)},
    ]
    bounds = [*zip(lo.ravel(), hi.ravel(), strict=True), (None, 6.0)]
    ref = minimize(
        lambda z: -z[-1],
        np.r_[np.zeros(2 * T), -5.0],
        method="SLSQP",
        constraints=constraints,
        bounds=bounds,
        options={"ftol": 1e-12, "maxiter": 500},
    )
    assert ref.success, ref.message
    assert sol.margin == pytest.approx(ref.x[-1], abs=1e-7)
    np.testing.assert_allclose(sol.delta_u.ravel(), ref.x[:-1], atol=1e-5)


@pytest.mark.parametrize(
    "target",
    [
        Target(center=np.array([1.5, -0.5]), radius=0.8),
        Target(polygon=np.array([[1.0, -1.0], [2.5, -1.0], [2.0, 0.5]])),
    ],
)
def test_no_correction_at_the_current_margin_is_feasible(target: Target) -> None:
    # Module docs, step 3: Δu = 0 with k = the current margin satisfies every cone of the programme,
    # with the margin active on at least one row.
    T, k = 3, 4
    G, cc = _random_step_problem(8, T, k)
    u = np.zeros((T, 2))
    cov = np.array([[0.09, 0.02], [0.02, 0.04]])
    prog = step_programme(StepProblem(G, cc, target, np.zeros(2), cov, u, u - 0.6, u + 0.7, 0.9), 6.0, 1e-3)
    assert prog.n_constraints == k
    z = np.r_[np.zeros(2 * T), prog.current_margin]
    slack = prog.b - prog.A @ z
    start, tight = 0, []
    for cone in prog.cones:
        part = slack[start : start + cone.dim]
        start += cone.dim
        if cone.dim == 2 * T + 1:  # the trust region: (ρ, 0)
            assert part[0] > 0 and np.all(part[1:] == 0.0)
        elif "SecondOrder" in type(cone).__name__:
            tight.append(part[0] - np.linalg.norm(part[1:]))
            assert tight[-1] >= -1e-12
        else:
            assert part.min() >= -1e-12
            tight.append(part.min())
    assert start == slack.size
    assert min(tight) == pytest.approx(0.0, abs=1e-12)


def test_polygon_target_centres_the_tip_with_the_least_correction() -> None:
    # The square [1, 3] × [0, 2]: every edge is 1 from its centre (2, 1), σ = 0.5 along each normal,
    # so k = 2 at p_2 = (2, 1); the regulariser splits it evenly over the two stages.
    square = np.array([[1.0, 0.0], [3.0, 0.0], [3.0, 2.0], [1.0, 2.0]])
    sol = toy_step(ChanceConstraints.empty(), Target(polygon=square[::-1]), regularization=1e-4)
    assert sol.status == "Solved"
    assert sol.margin == pytest.approx(2.0, abs=1e-6)
    np.testing.assert_allclose(sol.delta_u, [[1.0, 0.5], [1.0, 0.5]], atol=1e-5)


def test_margin_cap_and_zero_step_when_nothing_needs_changing() -> None:
    # The tip already at the centre of a huge target: the margin hits k_max with Δu = 0.
    big = Target(center=np.zeros(2), radius=100.0)
    sol = toy_step(ChanceConstraints.empty(), big, max_margin=4.0, regularization=1e-3)
    assert sol.status == "Solved"
    assert sol.margin == pytest.approx(4.0, abs=1e-6)
    np.testing.assert_allclose(sol.delta_u, 0.0, atol=1e-6)


def test_failed_solve_is_reported_with_clarabels_status() -> None:
    sol = toy_step(
        one_halfplane([0.0, 1.0], 0.5, 0.5),
        Target(center=np.array([2.0, 1.0]), radius=1.0),
        settings={"max_iter": 1},
    )
    assert sol.status == "MaxIterations" and not sol.usable
    np.testing.assert_array_equal(sol.delta_u, 0.0)


def test_bad_inputs_name_the_field() -> None:
    target = Target(center=np.array([2.0, 1.0]), radius=1.0)
    with pytest.raises(ValueError, match="trust_radius"):
        toy_step(ChanceConstraints.empty(), target, trust_radius=0.0)
    with pytest.raises(ValueError, match="lower, upper"):
        StepProblem(
            TOY_G,
            ChanceConstraints.empty(),
            target,
            np.zeros(2),
            np.eye(2),
            np.full((2, 2), 2.0),
            -np.ones((2, 2)),
            np.ones((2, 2)),
            1.0,
        )
    with pytest.raises(ValueError, match="settings.no_such_option"):
        toy_step(ChanceConstraints.empty(), target, settings={"no_such_option": 1})
    with pytest.raises(ValueError, match="sigma"):
        one_halfplane([0.0, 1.0], 0.5, 0.0)
    ell = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.0], [1.0, 2.0], [0.0, 2.0]])
    with pytest.raises(ValueError, match="target.polygon"):
        toy_step(ChanceConstraints.empty(), Target(polygon=ell))


def test_control_bounds_keep_the_planners_margin_and_the_current_controls(scene: Scene) -> None:
    lo, hi = control_bounds(scene, [[2.0, 0.0], [2.9, -0.95]], control_margin=0.2)
    np.testing.assert_allclose(lo, [[1.2, -0.8], [1.2, -0.95]])
    np.testing.assert_allclose(hi, [[2.8, 0.8], [2.9, 0.8]])
    with pytest.raises(ValueError, match="control_margin"):
        control_bounds(scene, [[2.0, 0.0]], control_margin=1.0)


# --- the default scene --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def candidate(scene: Scene, sim: Simulator) -> Plan:
    # Ends on the plan count, so the plan is the same on every machine.
    return plan_candidates(scene, PlannerSettings(1, 300.0), seed=0, simulator=sim).plans[0]


@pytest.fixture(scope="module")
def refined(sim: Simulator, candidate: Plan) -> RefinementResult:
    return refine(candidate, sim, RefinementSettings(max_iterations=6))


def test_every_accepted_iterate_is_a_collision_free_rollout_into_the_target(
    sim: Simulator, refined: RefinementResult
) -> None:
    accepted = [it for it in refined.iterations if it.accepted]
    assert accepted, refined.message
    previous = refined.initial_probability
    for it in accepted:
        plan = Plan.from_controls(sim, it.controls)
        assert nominal_outcome(sim, plan) == "ok"
        assert not any(s.collided or s.exited for s in plan.states)
        assert it.probability > previous
        previous = it.probability
    np.testing.assert_array_equal(refined.plan.controls, accepted[-1].controls)
    replayed = Plan.from_controls(sim, refined.plan.controls)
    np.testing.assert_array_equal(replayed.reduced, refined.plan.reduced)
    assert refined.probability == pytest.approx(accepted[-1].probability)
    lo, hi = control_bounds(sim.scene, refined.initial_plan.controls)
    assert (refined.plan.controls >= lo).all() and (refined.plan.controls <= hi).all()
    for it in refined.iterations:
        assert it.status == "Solved" and it.trust_radius > 0
        assert it.solve_s > 0 and (not it.accepted or it.linearize_s > 0 and it.estimate_s > 0)


def test_refined_plan_succeeds_more_often_in_monte_carlo(sim: Simulator, refined: RefinementResult) -> None:
    before = monte_carlo(sim, refined.initial_plan, refined.initial_controller, 200, seed=11)
    after = monte_carlo(sim, refined.plan, refined.controller, 200, seed=11)
    assert after.interval[0] > before.interval[1], (before.interval, after.interval)


def test_failed_solve_leaves_the_plan_as_it_was(sim: Simulator, candidate: Plan) -> None:
    r = refine(candidate, sim, RefinementSettings(solver_settings={"max_iter": 1}))
    assert r.status == "solver_failed" and "MaxIterations" in r.message
    assert r.solver_statuses == ["MaxIterations"] and r.accepted == 0
    assert r.plan is candidate and r.probability == r.initial_probability


def test_experiment_rows_without_accepted_steps_reuse_the_original(sim: Simulator, candidate: Plan) -> None:
    rows = refinement_experiment(
        sim, [candidate], 8, seed=2, settings=RefinementSettings(solver_settings={"max_iter": 1})
    )
    (row,) = rows
    assert row.accepted == 0 and row.status == "solver_failed"
    assert row.mc_after == row.mc_before and row.interval_after == row.interval_before
    assert row.estimate_after == row.estimate_before and row.max_control_change == 0.0 and not row.improved
    table = row.as_dict()
    assert table["interval_after_lo"] == row.interval_after[0] and table["improved"] is False


def test_refine_rejects_bad_arguments(sim: Simulator, candidate: Plan) -> None:
    with pytest.raises(ValueError, match="max_iterations"):
        refine(candidate, sim, RefinementSettings(max_iterations=0))
    with pytest.raises(ValueError, match="trust_radius"):
        refine(candidate, sim, RefinementSettings(trust_radius=5.0, max_trust_radius=2.0))
    with pytest.raises(ValueError, match="noise_model"):
        refine(candidate, sim, RefinementSettings(noise_model="gaussian"))
    with pytest.raises(ValueError, match="plan"):
        refine(candidate.controls, sim)
    with pytest.raises(ValueError, match="solver"):
        refine(candidate, sim, RefinementSettings(solver="sparse"))
    with pytest.raises(ValueError, match="band_width"):
        refine(candidate, sim, RefinementSettings(band_width=0.0))


def test_refinement_on_the_condensed_band_takes_the_full_solvers_steps(
    sim: Simulator, candidate: Plan, refined: RefinementResult
) -> None:
    """The default (condensed, the starting plan's band kept across iterations) against full solves:
    the same iterations, statuses and decisions; controls and estimates equal to what the
    linearisation's round-off (≤ 1e-9 relative, tests/test_condensed.py) can move them."""
    full = refine(candidate, sim, RefinementSettings(max_iterations=6, solver="full"))
    assert [i.accepted for i in full.iterations] == [i.accepted for i in refined.iterations]
    assert [i.rollout for i in full.iterations] == [i.rollout for i in refined.iterations]
    assert full.status == refined.status
    np.testing.assert_allclose(refined.plan.controls, full.plan.controls, rtol=0, atol=1e-6)
    assert abs(refined.probability - full.probability) <= 1e-6


@pytest.mark.parametrize("fault", ["collided", "exited"])
def test_a_step_that_collides_or_leaves_the_tissue_is_rejected_whatever_its_estimate(
    sim: Simulator, monkeypatch, fault: str
) -> None:
    """The rollout check alone stands between a proposed step and acceptance: the programme is made to
    propose a step whose nominal rollout goes straight through the vessel (curvature 0) or leaves the
    tissue (δ = 3 mm and the tightest downward turn every stage: a 60 mm circle that
    passes under the gland and out of the lower edge after ~75 mm), and the estimator is made to rate every
    plan it is shown higher than the last. Every step is still rejected, by its rollout outcome, and
    the plan is kept."""
    import needle_py.refinement.sequential_convex as refinement

    # 34 stages of 2 mm below the vessel into the target (tests/test_simulator.py's CURVED).
    candidate = Plan.from_controls(sim, np.c_[np.full(34, 2.0), np.r_[[-1.0] * 8, [0.0] * 4, [1.0] * 22]])
    assert refinement.nominal_outcome(sim, candidate) == "ok"
    target = candidate.controls.copy()
    if fault == "collided":
        target[:, 1] = 0.0
    else:
        target[:, 0] = sim.scene.needle.insertion_max
        target[:, 1] = -1.0
    bad = target - candidate.controls
    assert refinement.nominal_outcome(sim, Plan.from_controls(sim, candidate.controls + bad)) == fault

    def propose(*args, **kwargs):
        return refinement.StepSolution("Solved", bad, 1.0, 0.0, 1.0, -1.0, 1, 0.0, 0)

    calls = iter(range(1, 1000))
    real = refinement.plan_success_probability

    def flattering(*args, **kwargs):
        return dataclasses.replace(real(*args, **kwargs), probability=0.001 * next(calls))

    monkeypatch.setattr(refinement, "_propose", propose)
    monkeypatch.setattr(refinement, "plan_success_probability", flattering)
    r = refine(candidate, sim, RefinementSettings(max_iterations=3))
    assert [it.rollout for it in r.iterations] == [fault] * 3
    assert r.accepted == 0 and r.plan is candidate
