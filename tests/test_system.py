"""The system contract (model §12): a pure-Python system through the whole method, the generic
paths against the Rust ones on the needle, worker-count independence, and bad systems rejected
naming the method."""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np
import pytest

from mc_cases import GENTLE, colliding_scene, everything
from needle_py import Simulator
from needle_py.contract import RunDraws, System, check_system, default_draw_run, draw_run
from needle_py.estimation.controller import covariances, design_controller, system_covariances
from needle_py.estimation.linearization import linearize
from needle_py.pipeline.workflow import assess_plan
from needle_py.planning.planner import Plan, SystemPlannerSettings, plan_system
from needle_py.systems.needle import NeedleSystem
from needle_py.validation.montecarlo import monte_carlo
from stats import Z_TEST, assert_rate_agrees, assert_spread_ratio, detectable_rate_difference
from system_cases import STRAIGHT, PointRobot

#: Runs of the estimate-against-Monte-Carlo check. At p ≈ 0.67 the standard error is
#: sqrt(p (1 − p) / 6000) = 0.61 points, so the 2-point tolerance is 3.3 SE: a true gap of 2
#: points or more fails with probability ≥ 50%, and an exact estimate passes with 99.9%.
AGREEMENT_RUNS = 6000


@pytest.fixture(scope="module")
def robot() -> PointRobot:
    return PointRobot()


# -- a pure-Python system through plan → linearise → LQG → estimate → Monte Carlo → selection


def test_a_python_system_runs_through_the_whole_method(robot: PointRobot) -> None:
    check_system(robot)
    assert isinstance(robot, System)
    planning = plan_system(
        robot, SystemPlannerSettings(n_plans=3, max_iterations=3000, max_stages=30), seed=1
    )
    assert planning.status == "found"
    for p in planning.plans:  # every plan reaches the goal without collision at the nominal parameters
        final = robot.outcome(p.states[-1])
        assert final.reached and not any(
            robot.outcome(y).collided or robot.outcome(y).exited for y in p.states
        )
    candidates = [Plan.from_controls(robot, STRAIGHT), *planning.plans]
    assessed = [assess_plan(robot, p, sensor="position") for p in candidates]
    estimates = [a[1].probability for a in assessed]
    # The straight plan passes 0.08 above the box: its truncated estimate against its Monte Carlo.
    pc, estimate, baselines, _ = assessed[0]
    mc = monte_carlo(robot, candidates[0], pc, AGREEMENT_RUNS, seed=5)
    se = math.sqrt(mc.success_rate * (1 - mc.success_rate) / mc.n_runs)
    print(
        f"straight plan: estimate {estimate.probability:.4f}, Boole {baselines['boole']:.4f}, "
        f"LQG-MP {baselines['lqgmp']:.4f}, Monte Carlo {mc.success_rate:.4f} ± {se:.4f} (SE)"
    )
    assert 0.3 < mc.success_rate < 0.9  # the check has something to see
    # An exact estimate passes with 99.9%; a true gap of 2 points fails with >= 50% (AGREEMENT_RUNS).
    assert detectable_rate_difference(mc.success_rate, mc.n_runs, power=0.5) <= 0.021
    assert_rate_agrees(estimate.probability, mc.counts["success"], mc.n_runs, what="truncated estimate")
    assert mc.counts["collided"] > 0 and mc.collisions.sum() == mc.counts["collided"]
    # Selection: the best-estimated candidate, validated, does at least as well as the straight plan.
    chosen = int(np.argmax(estimates))
    best = monte_carlo(robot, candidates[chosen], assessed[chosen][0], 1000, seed=6)
    assert best.success_rate >= mc.success_rate


def test_the_per_stage_model_also_runs_on_a_python_system(robot: PointRobot) -> None:
    plan = Plan.from_controls(robot, STRAIGHT)
    pc, estimate, _, _ = assess_plan(robot, plan, noise_model="per_stage", sensor="position")
    assert pc.controller.model.n == 2 and 0.3 < estimate.probability < 0.9
    lin = linearize(robot, plan, "position")
    assert lin.S.shape == (20, 2, 1) and lin.Gamma is None
    # The gain acts on the commanded 0.5 per stage along x: Φ_t = ∂x_t/∂ln g = 0.5 t.
    np.testing.assert_allclose(lin.Phi[:, 0, 0], 0.5 * np.arange(21), rtol=1e-8)


# -- the generic paths on the needle reproduce the Rust ones


@pytest.fixture(scope="module")
def short_plan(sim: Simulator) -> Plan:
    return Plan.from_controls(sim, np.c_[np.full(8, 2.0), np.r_[[-0.5] * 4, [0.5] * 4]])


@pytest.mark.parametrize("sensor", ["tissue", "world"])
def test_generic_finite_differences_reproduce_the_rust_linearisation(
    sim: Simulator, short_plan: Plan, sensor: str
) -> None:
    """A, B, V, S, Φ, H, Ψ to 1e-6 relative (of each array's largest entry, so round-off on entries
    near zero does not count); the generic scheme takes the same steps from the same states."""
    rust = linearize(sim, short_plan, sensor)
    generic = linearize(NeedleSystem(sim), short_plan, sensor)
    names = ["A", "B", "V", "S", "Phi", "H", "Psi"] + (["Hs"] if sensor == "world" else [])
    for name in names:
        r, g = getattr(rust, name), getattr(generic, name)
        assert g.shape == r.shape, name
        np.testing.assert_allclose(g, r, rtol=1e-6, atol=1e-6 * np.abs(r).max(), err_msg=name)
    if sensor == "world":
        # Γ, Ω: every noise source but the initial tip's x, which the core differences one-sidedly
        # at the entry (its inside test is the mesh's; the contract's rule is a ValueError).
        for name in ("Gamma", "Omega"):
            r, g = getattr(rust, name), getattr(generic, name)
            np.testing.assert_allclose(
                g[:, 1:], r[:, 1:], rtol=1e-6, atol=1e-6 * np.abs(r).max(), err_msg=name
            )
    else:
        assert generic.Gamma is None and np.abs(generic.Hs).max() < 1e-9


def test_the_needle_system_has_the_scene_covariances(sim: Simulator) -> None:
    ns = NeedleSystem(sim)
    for n_z, sensor in ((2, "tissue"), (4, "world")):
        a, b = covariances(sim.scene, n_z), system_covariances(ns, sensor)
        for name in ("sp", "sa", "imaging", "P0"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@pytest.fixture(scope="module")
def colliding() -> tuple[Simulator, Plan]:
    sim = Simulator(colliding_scene("both", 0.2))
    return sim, Plan.from_controls(sim, GENTLE)


@pytest.mark.parametrize(("mode", "sensor"), [("persistent", "tissue"), ("per_stage", "world")])
def test_generic_monte_carlo_reproduces_the_rust_runs(colliding, mode: str, sensor: str) -> None:
    """Run for run: outcomes exactly, final deviations to 1e-9 mm (the loops sum in other orders)."""
    sim, plan = colliding
    pc = design_controller(linearize(sim, plan, sensor), sim.scene)
    rust = monte_carlo(sim, plan, pc, 24, seed=7, mode=mode, solver="full", keep_trajectories=3)
    generic = monte_carlo(NeedleSystem(sim), plan, pc, 24, seed=7, mode=mode, keep_trajectories=3, chunk=10)
    assert 0 < rust.counts["success"] < 24 and rust.counts["collided"] > 0
    for name in ("success", "collisions"):
        np.testing.assert_array_equal(getattr(generic, name), getattr(rust, name), err_msg=name)
    assert generic.counts == rust.counts
    np.testing.assert_allclose(generic.final_deviation, rust.final_deviation, rtol=0, atol=1e-9)
    np.testing.assert_allclose(generic.trajectories, rust.trajectories, rtol=0, atol=1e-9)


def test_the_needle_draws_are_the_cores(colliding) -> None:
    sim, _ = colliding
    ns = NeedleSystem(sim)
    d = draw_run(ns, 7, 3, 5, "persistent", "world")
    assert d.parameters.shape == (5, 6) and d.imaging.shape == (5, 4) and d.initial[3] == 0.0
    assert np.all(d.parameters[:, :4] == d.parameters[0, :4])  # persistent: drawn once
    per_stage = draw_run(ns, 7, 3, 5, "per_stage", "world")
    np.testing.assert_array_equal(per_stage.parameters[0], d.parameters[0])  # the same stream
    assert not np.array_equal(per_stage.parameters[1, :4], per_stage.parameters[0, :4])
    assert not np.array_equal(draw_run(ns, 7, 4, 5, "persistent", "world").initial, d.initial)


# -- seeding: equal results at any worker count and chunking


def test_one_and_two_process_workers_give_identical_results(robot: PointRobot) -> None:
    plan = Plan.from_controls(robot, STRAIGHT)
    pc = assess_plan(robot, plan, sensor="position")[0]
    here = everything(monte_carlo(robot, plan, pc, 300, seed=9, keep_trajectories=5))
    for workers in (1, 2):
        with ProcessPoolExecutor(max_workers=workers) as pool:
            there = everything(
                monte_carlo(robot, plan, pc, 300, seed=9, keep_trajectories=5, chunk=70, executor=pool)
            )
        assert there.keys() == here.keys()
        for key in here:
            np.testing.assert_array_equal(there[key], here[key], err_msg=f"{workers} workers: {key}")


def test_default_draws_are_keyed_by_seed_and_run(robot: PointRobot) -> None:
    a = default_draw_run(robot, 3, 10, 4, "persistent", "position")
    np.testing.assert_array_equal(
        a.imaging, default_draw_run(robot, 3, 10, 4, "persistent", "position").imaging
    )
    assert not np.array_equal(a.imaging, default_draw_run(robot, 3, 11, 4, "persistent", "position").imaging)
    assert not np.array_equal(a.imaging, default_draw_run(robot, 4, 10, 4, "persistent", "position").imaging)
    assert np.all(a.parameters[:, 0] == a.parameters[0, 0]) and np.all(a.parameters[:, 0] > 0)
    # Their spread is the system's: ln g ~ N(0, 0.05²) over many runs.
    gains = np.log(
        [default_draw_run(robot, 3, i, 1, "persistent", "position").parameters[0, 0] for i in range(2000)]
    )
    assert abs(gains.std() - 0.05) < 0.05 * 4 / math.sqrt(2 * 2000)  # 4 SE of a std estimate


def test_default_per_stage_draws_are_new_every_stage(robot: PointRobot) -> None:
    """Mode "per_stage": the persistent parameter (ln g) is drawn again every stage, independently
    of the others, with the system's spread; stage 0 and the initial error are the persistent
    mode's (the same stream). Over 1,000 runs of 4 stages: each stage's std of ln g within the χ²
    interval of 0.05 (stats.assert_spread_ratio, ±7.5%) and each pair of stages' correlation within
    3.29/√1000 = 0.10 of 0 (detects a correlation of 0.14 with 90% power; a stage reusing stage
    0's draw has correlation 1)."""
    n, T = 1000, 4
    draws = [default_draw_run(robot, 5, i, T, "per_stage", "position") for i in range(n)]
    log_gain = np.log([d.parameters[:, 0] for d in draws])  # (n, T)
    assert_spread_ratio(log_gain.std(axis=0, ddof=1), np.full(T, 0.05), n, what="per-stage ln g")
    r = np.corrcoef(log_gain.T)[np.triu_indices(T, 1)]
    assert np.all(np.abs(r) <= Z_TEST / math.sqrt(n)), f"correlations between stages {np.round(r, 3)}"
    persistent = default_draw_run(robot, 5, 0, T, "persistent", "position")
    np.testing.assert_array_equal(draws[0].parameters[0], persistent.parameters[0])
    np.testing.assert_array_equal(draws[0].initial, persistent.initial)


# -- bad input to the contract: ValueError naming the method


class _NoPropose(PointRobot):
    propose = None  # type: ignore[assignment]


class _ShortStep(PointRobot):
    def step(self, y, u, s):
        return replace(super().step(y, u, s), p=(0.0,))  # type: ignore[arg-type]


class _NanObservation(PointRobot):
    def observe(self, y, sensor):
        z = super().observe(y, sensor)
        return z if y.p == (0.0, 0.0) else z * np.nan


class _BadOutcome(PointRobot):
    def outcome(self, y):
        return (False, False, True)


class _BadParameters(PointRobot):
    def __init__(self) -> None:
        super().__init__()
        self.parameter_model = replace(self.parameter_model, cov_actuation=np.eye(3))


class _NoNoise(PointRobot):
    def __getattribute__(self, name):
        if name == "noise":
            raise AttributeError(name)
        return super().__getattribute__(name)


@pytest.mark.parametrize(
    ("system", "message"),
    [
        (_NoPropose(), "system: has no method 'propose'"),
        (_NoNoise(), "system: has no attribute 'noise'"),
        (_BadOutcome(), "system.outcome: returned tuple"),
        (
            _BadParameters(),
            "system.parameter_model.cov_actuation: returned cov_actuation of shape (3, 3), expected (2, 2)",
        ),
    ],
)
def test_check_system_names_the_member(system, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        check_system(system)


def test_a_step_of_the_wrong_shape_names_step() -> None:
    with pytest.raises(ValueError, match=r"system\.step: returned x of shape \(1,\), expected \(2,\)"):
        Plan.from_controls(_ShortStep(), STRAIGHT)


def test_a_nan_observation_names_observe(robot: PointRobot) -> None:
    plan = Plan.from_controls(robot, STRAIGHT)
    with pytest.raises(ValueError, match=r"system\.observe: returned NaN"):
        linearize(_NanObservation(), plan, "position")


def test_a_bad_draw_names_draw_run(robot: PointRobot) -> None:
    class BadDraws(PointRobot):
        def draw_run(self, seed, run, n_stages, mode, sensor):
            d = default_draw_run(self, seed, run, n_stages, mode, sensor)
            return RunDraws(d.parameters[:, :2], d.initial, d.imaging)

    plan = Plan.from_controls(robot, STRAIGHT)
    pc = assess_plan(robot, plan, sensor="position")[0]
    with pytest.raises(
        ValueError, match=r"system\.draw_run: returned parameters of shape \(20, 2\), expected \(20, 3\)"
    ):
        monte_carlo(BadDraws(), plan, pc, 4, seed=1)


def test_an_unknown_sensor_is_named(robot: PointRobot) -> None:
    with pytest.raises(ValueError, match="sensor: 'tissue' is not one of the system's sensors"):
        linearize(robot, Plan.from_controls(robot, STRAIGHT), "tissue")
