"""Open-loop validation (issue 14): the nominal controls executed without feedback under the closed
loop's draws; the same runs on both solvers, at any chunking and thread count; the closed loop as it
was."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import needle_py
from mc_cases import HEADING_TOL, POSITION_TOL, assert_same_runs, core_runs, two_cysts_case
from needle_py import Simulator
from needle_py.systems.needle import NeedleSystem
from needle_py.validation.montecarlo import monte_carlo

#: Equal to the full solver (issue 12, as tests/test_condensed.py): within 1e-9 mm and 1e-11 rad.
SEED = 5


def _case():
    """The two-cyst plan (tests/mc_cases.py): runs collide, reach and miss, so outcomes differ run to run."""
    return two_cysts_case()[1:]


def _hand_rolled(sim: Simulator, plan, seed: int, run: int) -> tuple[np.ndarray, bool]:
    """Run ``run`` of the stream ``seed`` written out: its draws from the core
    (``monte_carlo_draws``, the tissue sensor's layout), the start perturbed by the initial error,
    then ``sim.step`` with the nominal controls and each stage's parameters. Returns the reduced
    trajectory (T+1, 4) and success (in the target at the end, never collided or exited)."""
    s, initial, _ = sim._core.monte_carlo_draws(
        seed=seed, run=run, n_stages=plan.n_stages, mode="persistent", sensor="tissue"
    )
    y = sim.with_reduced(plan.states[0], plan.reduced[0] + np.r_[initial, 0.0])
    xs = [sim.reduced(y)]
    for t in range(plan.n_stages):
        y = sim.step(y, plan.controls[t], s[t])
        xs.append(sim.reduced(y))
    return np.array(xs), bool(y.in_target and not y.collided and not y.exited)


@pytest.mark.parametrize("solver", ["full", "condensed"])
def test_open_loop_runs_are_the_nominal_controls_rolled_out_by_hand(solver: str) -> None:
    sim, plan, _ = _case()
    n = 6
    r = monte_carlo(sim, plan, None, n, seed=SEED, loop="open", solver=solver, keep_trajectories=n)
    assert r.loop == "open" and r.solver == solver
    for i in range(n):
        xs, ok = _hand_rolled(sim, plan, SEED, i)
        np.testing.assert_allclose(
            r.trajectories[i][:, [0, 1, 3]], xs[:, [0, 1, 3]], rtol=0, atol=POSITION_TOL
        )
        np.testing.assert_allclose(r.trajectories[i][:, 2], xs[:, 2], rtol=0, atol=HEADING_TOL)
        assert r.success[i] == ok, i


def test_open_loop_is_the_same_on_both_solvers_and_any_chunking() -> None:
    sim, plan, pc = _case()
    full = monte_carlo(sim, plan, pc, 60, seed=SEED, loop="open", solver="full")
    cond = monte_carlo(sim, plan, None, 60, seed=SEED, loop="open", solver="condensed", chunk=7)
    assert_same_runs(full, cond)
    # The two-cyst plan's runs differ in outcome, so equal per-run outcomes say something.
    assert 0 < full.counts["success"] < 60 and full.counts["collided"] > 0


def test_the_closed_loop_is_unchanged_and_differs_from_the_open_loop() -> None:
    """Closed loop through monte_carlo equals the core called directly with the controller's gains
    (the path from before the open-loop option); the open loop on the same seed differs from it."""
    sim, plan, pc = _case()
    n = 40
    direct = core_runs(sim, plan, pc, SEED, 0, n, 0)
    closed = monte_carlo(sim, plan, pc, n, seed=SEED, solver="full")
    assert closed.loop == "closed"
    np.testing.assert_array_equal(closed.success, direct["success"])
    np.testing.assert_array_equal(closed.final_deviation, direct["final_deviation"])
    opened = monte_carlo(sim, plan, pc, n, seed=SEED, solver="full", loop="open")
    # Feedback corrects the initial error: the open loop's final deviations are other numbers.
    assert np.abs(opened.final_deviation - closed.final_deviation)[:, :2].min() > 0


def test_open_loop_over_the_system_contract_equals_the_core_run_by_run() -> None:
    """The generic path (NeedleSystem's step in Python, draws from the core) with the same seed."""
    sim, plan, pc = _case()
    n = 4
    core = monte_carlo(sim, plan, None, n, seed=SEED, loop="open", solver="full")
    generic = monte_carlo(NeedleSystem(sim), plan, None, n, seed=SEED, loop="open")
    assert_same_runs(core, generic)


def test_open_loop_is_the_same_with_one_and_two_threads(tmp_path) -> None:
    script = textwrap.dedent(
        """
        import sys, numpy as np
        sys.path.insert(0, sys.argv[2])
        from mc_cases import colliding_scene, gentle_plan
        from needle_py import Simulator
        from needle_py.validation.montecarlo import monte_carlo
        sim = Simulator(colliding_scene("both"))
        r = monte_carlo(sim, gentle_plan(sim), None, 24, seed=int(sys.argv[3]), loop="open", chunk=5)
        np.savez(sys.argv[1], success=r.success, final_deviation=r.final_deviation)
        """
    )
    sim, plan, _ = _case()
    here = monte_carlo(sim, plan, None, 24, seed=SEED, loop="open")
    out = tmp_path / "open.npz"
    # The package under test, where this process found it (a checkout without the compiled core must
    # not shadow an installed one).
    env = {
        **os.environ,
        "RAYON_NUM_THREADS": "2",
        "PYTHONPATH": str(Path(needle_py.__file__).resolve().parents[1]),
    }
    subprocess.run(
        [sys.executable, "-c", script, str(out), str(Path(__file__).parent), str(SEED)],
        check=True,
        env=env,
        cwd=tmp_path,
    )
    with np.load(out) as got:
        np.testing.assert_array_equal(got["success"], here.success)
        np.testing.assert_array_equal(got["final_deviation"], here.final_deviation)


def test_bad_loop_input() -> None:
    sim, plan, pc = _case()
    with pytest.raises(ValueError, match="loop"):
        monte_carlo(sim, plan, pc, 4, seed=0, loop="half")
    with pytest.raises(ValueError, match="controller"):
        monte_carlo(sim, plan, None, 4, seed=0)


def test_the_deformation_experiments_open_loop_chooses_by_the_open_loop_estimate(
    tmp_path, monkeypatch
) -> None:
    """Each model's open-loop plan is the candidate with the highest open-loop estimate, validated in
    open loop and recorded with every candidate's estimate; the closed loop keeps its own choice.
    The open-loop estimates are replaced by 1 − the closed-loop one, so that the two choices differ
    whatever the numbers (the open loop must then take the closed loop's worst candidate)."""
    import dataclasses
    import json

    from needle_py import Scene
    from needle_py.apps import experiments
    from needle_py.estimation.controller import plan_id

    real_estimate, real_mc = experiments.plan_success_probability, experiments.monte_carlo
    validated: list[str] = []

    def reversed_open(pc, scene, method="truncated", loop="closed", **options):
        r = real_estimate(pc, scene, method, **options)
        return r if loop == "closed" else dataclasses.replace(r, probability=1.0 - r.probability)

    def recording(sim, plan, controller, *args, **kwargs):
        validated.append(plan_id(plan.controls, plan.reduced))
        return real_mc(sim, plan, controller, *args, **kwargs)

    monkeypatch.setattr(experiments, "plan_success_probability", reversed_open)
    monkeypatch.setattr(experiments, "monte_carlo", recording)
    small = Scene.builtin("small")
    settings = experiments.ExperimentSettings(0, small, n_plans=3, runs=10, budget=30.0)
    path = experiments.deformation(tmp_path, settings, seeds=1, sensor="tissue")
    records = json.loads(path.with_name("result.json").read_text())["records"]
    for model in ("deformable", "rigid"):
        closed = next(r for r in records if r["model"] == model and r["loop"] == "closed")
        opened = next(r for r in records if r["model"] == model and r["loop"] == "open")
        assert closed["chosen_by"] == "closed-loop estimate" and opened["chosen_by"] == "open-loop estimate"
        est = opened["candidate_estimates"]
        assert len(est) == opened["candidates"] == 3 and len(set(est)) == 3
        assert opened["plan_index"] == int(np.argmax(est)) and opened["estimate"] == max(est)
        # 1 − closed: the open loop took the closed loop's lowest-estimate candidate, not its choice.
        assert opened["closed_loop_choice"] == closed["plan_index"] == int(np.argmin(est))
        assert opened["plan"] != closed["plan"] and opened["plan"] in validated
    assert "| plan (closed loop's) |" in path.read_text()


def test_a_suite_scene_from_before_the_open_loop_choice_is_recomputed(
    tmp_path, monkeypatch, small_suite
) -> None:
    """A finished scene whose open loop reused the closed loop's plans (no ``open_loop_choice`` in its
    settings) is not kept."""
    import json
    import shutil

    from needle_py.apps import experiments
    from suite_cases import SEEDS, SETTINGS, finished_results, record_scenes, two_small_scenes

    small = two_small_scenes()[0]
    settings = SETTINGS
    options = {"scenes": [small], "seeds": SEEDS}
    # The small scene finished by the suite run once per test run (tests/conftest.py, these
    # settings): kept, as it is current.
    shutil.copytree(small_suite[0] / "small", tmp_path / "small")
    calls: list[str] = []
    record_scenes(monkeypatch, calls)
    experiments.suite(tmp_path, settings, **options)
    assert calls == []
    stored = tmp_path / "small" / "result.json"
    data = json.loads(stored.read_text())
    assert data["settings"]["open_loop_choice"] == "open-loop estimate"
    del data["settings"]["open_loop_choice"]
    stored.write_text(json.dumps(data))
    record_scenes(monkeypatch, calls, finished_results(tmp_path, [small]))
    experiments.suite(tmp_path, settings, **options)
    assert calls == ["small"]
