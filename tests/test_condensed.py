"""Condensed tissue along a plan (model §11): the same runs as the full solver, to round-off."""

from __future__ import annotations

import functools
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mc_cases import HEADING_TOL, POSITION_TOL, assert_same_runs
from needle_py import Scene, Simulator
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.pipeline import PipelineSettings
from needle_py.pipeline.workflow import plan_under_uncertainty
from needle_py.planning.planner import Plan, replay
from needle_py.validation.montecarlo import monte_carlo


@functools.lru_cache(maxsize=None)
def _candidates(name: str, n: int, seed: int = 0):
    """Planned once per module (planning is deterministic for a seed)."""
    scene = Scene.builtin(name)
    sim = Simulator(scene)
    result = plan_under_uncertainty(
        scene, PipelineSettings(n_candidates=n, time_budget_s=60, seed=seed, mc_runs=0), simulator=sim
    )
    assert len(result.candidates) == n
    return scene, sim, result.candidates


@pytest.mark.parametrize("name, n", [("default", 3), ("small", 2)])
def test_condensed_monte_carlo_equals_the_full_solver_run_by_run(name: str, n: int) -> None:
    # Run by run to round-off: a few dozen runs per plan prove the equality (a differing step shows in
    # the first run that takes it); the band's fallback has its own test below.
    _, sim, candidates = _candidates(name, n)
    for c in candidates:
        full = monte_carlo(sim, c.plan, c.controller, 40, seed=7, solver="full", keep_trajectories=40)
        cond = monte_carlo(sim, c.plan, c.controller, 40, seed=7, solver="condensed", keep_trajectories=40)
        assert (full.solver, cond.solver) == ("full", "condensed")
        assert_same_runs(full, cond)
        assert cond.band is not None and 0 < cond.band["dofs"] < 2 * len(sim.nodes)


def test_runs_that_leave_the_band_fall_back_exactly_and_are_counted() -> None:
    # A narrow band and a wide initial pose error force runs out of it; they must still equal the
    # full solver's (the fallback rebuilds U from the cumulative load with one solve).
    scene, _, candidates = _candidates("small", 2)
    wide = scene.with_changes(uncertainty={"initial_position": 1.5})
    sim = Simulator(wide)
    plan = candidates[0].plan
    states = replay(plan, sim)
    plan = Plan(plan.controls, np.array([sim.reduced(y) for y in states]), states)
    pc = design_controller(linearize(sim, plan), wide)
    full = monte_carlo(sim, plan, pc, 150, seed=3, solver="full", keep_trajectories=150)
    cond = monte_carlo(sim, plan, pc, 150, seed=3, solver="condensed", band_width=0.5, keep_trajectories=150)
    assert 0 < cond.fallbacks < 150
    assert_same_runs(full, cond)


def test_per_stage_poisson_ratio_takes_the_full_path() -> None:
    scene, _, candidates = _candidates("small", 2)
    soft = scene.with_changes(uncertainty={"sigma_poisson_ratio": 0.01})
    sim = Simulator(soft)
    states = replay(candidates[0].plan, sim)
    plan = Plan(candidates[0].plan.controls, np.array([sim.reduced(y) for y in states]), states)
    pc = design_controller(linearize(sim, plan), soft)
    full = monte_carlo(sim, plan, pc, 60, seed=2, solver="full")
    cond = monte_carlo(sim, plan, pc, 60, seed=2, solver="condensed")
    assert cond.fallbacks == 60  # every run draws its own ν
    assert_same_runs(full, cond)


def test_bad_band_input_is_a_value_error(sim: Simulator) -> None:
    path = np.array([[0.0, 40.0], [30.0, 40.0]])
    for width in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="band_width"):
            sim.condensed_band(path, width)
    # A band of the default scene's simulator handed to the small scene's Monte Carlo.
    _, small_sim, candidates = _candidates("small", 2)
    c = candidates[0]
    band = sim.condensed_band(path, 2.0)
    lqg = c.controller.controller
    with pytest.raises(ValueError, match="different simulator"):
        small_sim._core.monte_carlo(
            c.plan.states[0],
            c.plan.reduced,
            np.array([small_sim.observe(y) for y in c.plan.states]),
            c.plan.controls,
            lqg.L,
            lqg.K,
            lqg.model.A,
            lqg.model.B,
            lqg.model.H,
            mode="persistent",
            sensor="tissue",
            seed=0,
            first_run=0,
            n_runs=2,
            keep_trajectories=0,
            band=band,
        )
    assert Simulator(Scene.builtin("small"), rigid=True).condensed_band(path, 1.0) is None
    with pytest.raises(ValueError, match="solver"):
        monte_carlo(small_sim, c.plan, c.controller, 2, seed=0, solver="sparse")


@pytest.mark.parametrize("sensor", ["tissue", "world"])
def test_condensed_linearisation_equals_the_full_one(sensor: str) -> None:
    """Every array of the linear model to 1e-7 relative (issue 12), whole-rollout sensitivities and
    the world sensor's noise responses included."""
    _, sim, candidates = _candidates("default", 3)
    plan = candidates[0].plan
    full = linearize(sim, plan, sensor, solver="full")
    cond = linearize(sim, plan, sensor, solver="condensed")
    for name in ("A", "B", "V", "S", "Phi", "H", "Hs", "Psi", "Gamma", "Omega"):
        a, b = getattr(full, name), getattr(cond, name)
        if a is None:
            assert b is None
            continue
        assert np.abs(a - b).max() <= 1e-7 * np.abs(a).max(), name


@pytest.mark.parametrize("name, n", [("default", 3), ("small", 2)])
def test_condensed_rollout_with_drawn_parameters_equals_the_full_one(name: str, n: int) -> None:
    """Open-loop rollouts of each candidate with drawn parameters (E, μ_f, F_c per rollout, actuation
    errors per stage, ν nominal as the band needs): reduced states within 1e-9 mm / 1e-11 rad, on
    the band or, for a rollout that drifts out of it without feedback, after the exact fallback."""
    _, sim, candidates = _candidates(name, n)
    rng = np.random.default_rng(11)
    nominal = sim.nominal_parameters
    for c in candidates:
        band = sim.condensed_band(c.plan.states[-1].shaft_material())
        stayed = 0
        u = sim.scene.uncertainty
        sigma_p = np.array([u.log_sigma_youngs_modulus, u.log_sigma_friction, u.log_sigma_cutting_force])
        sigma_a = np.array([u.sigma_insertion, u.sigma_curvature])
        for scale in (0.1, 0.5, 2.0):  # times the scene's own uncertainty, open loop
            s = np.tile(nominal, (c.plan.n_stages, 1))
            s[:, [0, 2, 3]] *= np.exp(scale * sigma_p * rng.standard_normal(3))
            s[:, 4:] = rng.normal(0.0, scale * sigma_a, size=(c.plan.n_stages, 2))
            full = np.array([sim.reduced(y) for y in sim.rollout(c.plan.states[0], c.plan.controls, s)])
            cond, fell_back = sim.reduced_rollout(c.plan.states[0], c.plan.controls, s, band=band)
            stayed += not fell_back
            assert np.abs(full - cond)[:, [0, 1, 3]].max() <= POSITION_TOL
            assert np.abs(full - cond)[:, 2].max() <= HEADING_TOL
        assert stayed >= 1, "no rollout stayed on the band: the comparison never exercised condensed steps"


def test_a_condensed_rollout_needs_a_band_of_its_simulator(sim: Simulator) -> None:
    path = np.array([[0.0, 40.0], [30.0, 40.0]])
    controls = np.array([[2.0, 0.0]] * 3)
    with pytest.raises(ValueError, match="band"):
        sim.reduced_rollout(sim.initial_state(), controls, band=None)
    small = Simulator(Scene.builtin("small"))
    with pytest.raises(ValueError, match="different simulator"):
        small.reduced_rollout(small.initial_state(), controls, band=sim.condensed_band(path, 2.0))


# --- the planner's growing band (model §11) -----------------------------------------------------------


def _planned(name: str, n: int, solver: str, band_bytes: int = 256 * 2**20):
    from needle_py.planning.planner import PlannerSettings, RrtPlanner

    sim = Simulator(Scene.builtin(name))
    planner = RrtPlanner(
        sim, PlannerSettings(n_plans=n, time_budget_s=600, solver=solver, band_bytes=band_bytes)
    )
    return sim, planner, planner.solve(0)


@functools.lru_cache(maxsize=None)
def _planned_full(name: str, n: int):
    """The full-step planner's result, planned once per module (the same seed and settings give the
    same search): both bounds on the small scene's band are compared with the same full-step plans."""
    return _planned(name, n, "full")[2]


# The small scene with 6 plans under both bounds (the 1 MiB band stops growing early, and the rest of
# the larger tree is expanded with full steps), the default scene with 3.
@pytest.mark.parametrize(
    "name, n, band_bytes", [("small", 6, 256 * 2**20), ("default", 3, 256 * 2**20), ("small", 6, 2**20)]
)
def test_the_planner_on_its_growing_band_makes_the_full_step_planners_plans(
    name: str, n: int, band_bytes: int
) -> None:
    """Same seed, same tree and the same plans to round-off (1e-9 in the controls: a decision that
    round-off flipped would move a control by the scale of the controls, ~0.1, and grow another
    tree); the kept plans are replayed with full steps. With a 1 MiB bound the band stops growing
    early and the rest of the tree is expanded with full steps, still the same plans."""
    full = _planned_full(name, n)
    sim, planner, cond = _planned(name, n, "condensed", band_bytes)
    assert (cond.tree_size, cond.iterations, len(cond.plans)) == (
        full.tree_size,
        full.iterations,
        len(full.plans),
    )
    # The bound is the claim: the band never holds more compliance than it was allowed.
    assert planner.band is not None and 0 < planner.band.nbytes <= band_bytes
    for p, q in zip(cond.plans, full.plans, strict=True):
        np.testing.assert_allclose(p.controls, q.controls, rtol=0, atol=1e-9)
        np.testing.assert_allclose(p.reduced, q.reduced, rtol=0, atol=1e-9)
        assert not any(y.is_partial for y in p.states)
        replayed = sim.rollout(sim.initial_state(), p.controls)
        np.testing.assert_array_equal(p.states[-1].displacements, replayed[-1].displacements)


def test_partial_states_are_exact_where_read_and_refuse_what_they_cannot_do(sim: Simulator) -> None:
    band = sim.planner_band()
    controls = np.array([[2.0, 0.6], [2.4, -0.3]])
    y_full, y_band = sim.initial_state(), sim.initial_state()
    for _ in range(6):  # a branch: each stage expands two children and follows the first
        kids_full = sim.expand(y_full, controls)
        kids_band = sim.expand(y_band, controls, band=band)
        assert all(k.is_partial for k in kids_band) and not any(k.is_partial for k in kids_full)
        for a, b in zip(kids_full, kids_band, strict=True):
            np.testing.assert_allclose(sim.reduced(a), sim.reduced(b), rtol=0, atol=POSITION_TOL)
            # Reading the whole field rebuilds it (one solve): observations, world points, the step.
            np.testing.assert_allclose(
                sim.observe(a, "world"), sim.observe(b, "world"), rtol=0, atol=POSITION_TOL
            )
            np.testing.assert_allclose(
                sim.deformed_nodes(a), sim.deformed_nodes(b), rtol=0, atol=POSITION_TOL
            )
        y_full, y_band = kids_full[0], kids_band[0]
    np.testing.assert_allclose(
        sim.reduced(sim.step(y_full, [2.0, 0.0])),
        sim.reduced(sim.step(y_band, [2.0, 0.0])),
        rtol=0,
        atol=POSITION_TOL,
    )
    with pytest.raises(ValueError, match="partial"):
        _ = y_band.displacements
    with pytest.raises(ValueError, match="partial"):
        pickle.dumps(y_band)
    other = Simulator(Scene.builtin("small"))
    with pytest.raises(ValueError, match="different simulator"):
        other.expand(other.initial_state(), controls, band=band)
    with pytest.raises(ValueError, match="band"):
        sim.expand(y_full, controls, band="not a band")
    with pytest.raises(ValueError, match="max_bytes"):
        sim.planner_band(-1)
    assert Simulator(Scene.builtin("small"), rigid=True).planner_band() is None


def test_the_planners_band_gives_the_same_plans_at_any_thread_count(tmp_path) -> None:
    script = (
        "import sys, numpy as np\n"
        "from needle_py import Scene, Simulator\n"
        "from needle_py.planning.planner import PlannerSettings, RrtPlanner\n"
        "sim = Simulator(Scene.builtin('small'))\n"
        "r = RrtPlanner(sim, PlannerSettings(n_plans=4, time_budget_s=600)).solve(3)\n"
        "np.save(sys.argv[1], np.concatenate([p.controls for p in r.plans]))\n"
    )
    import needle_py

    env = {**os.environ, "PYTHONPATH": str(Path(needle_py.__file__).parents[1])}
    out = []
    for threads in (1, 2):
        path = tmp_path / f"c{threads}.npy"
        subprocess.run(
            [sys.executable, "-c", script, str(path)],
            env={**env, "RAYON_NUM_THREADS": str(threads)},
            cwd=tmp_path,
            check=True,
        )
        out.append(np.load(path))
    np.testing.assert_array_equal(out[0], out[1])


def test_the_band_cache_builds_once_and_drops_the_least_recently_used(monkeypatch):
    """Threads asking for one band at once build it once (a liver band is ~20 s and ~340 MB); beyond
    the byte budget the least recently used band goes, the one just used stays."""
    import threading
    import time
    from types import SimpleNamespace

    from needle_py.tissue import simulator as simulator_module

    cache = simulator_module._BandCache()
    built = []

    def build(name):
        def make():
            built.append(name)
            time.sleep(0.05)
            return SimpleNamespace(nbytes=40, name=name)

        return make

    path = {k: np.full((2, 2), float(k)) for k in range(4)}
    threads = [threading.Thread(target=cache.get, args=(path[0], 4.0, build(0))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert built == [0]
    monkeypatch.setattr(simulator_module, "BAND_CACHE_BYTES", 100)  # room for two bands of 40
    cache.get(path[1], 4.0, build(1))
    cache.get(path[0], 4.0, build(0))  # used again: now the most recent
    cache.get(path[2], 4.0, build(2))  # over budget: band 1 goes
    assert built == [0, 1, 2]
    assert cache.get(path[0], 4.0, build(0)).name == 0 and built == [0, 1, 2]
    cache.get(path[1], 4.0, build(1))
    assert built == [0, 1, 2, 1]
