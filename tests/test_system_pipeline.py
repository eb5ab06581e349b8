"""The front door for any System (model §12): plan_under_uncertainty / evaluate_plans on the point
robot of tests/system_cases.py choose the highest estimate and validate it with the Monte Carlo
the pipeline claims, the report files of a System, equal results at 1 and 2 worker processes,
needle-only options refused by name, and ``needle-plan run manipulation`` end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

import needle_py
from needle_py import Scene
from needle_py.apps.cli import _load_manipulation, main
from needle_py.output.report import register_system_figure, result_dict, save_pipeline_result
from needle_py.pipeline import EvaluationSettings, PipelineSettings, SystemPipelineSettings
from needle_py.pipeline.results import CANDIDATE_FIELDS, RESULT_FIELDS
from needle_py.pipeline.workflow import evaluate_plans, plan_under_uncertainty
from needle_py.planning.planner import Plan, SystemPlannerSettings
from needle_py.refinement import RefinementSettings
from needle_py.systems.manipulation import ManipulationScene
from needle_py.validation.montecarlo import monte_carlo
from system_cases import STRAIGHT, PointRobot

#: The robot's RRT: 3000 iterations is far more than 3 plans need (about 70), so the run ends on the
#: plan count and equal seeds give equal plans whatever the machine's speed.
PLANNER = SystemPlannerSettings(max_iterations=3000, max_stages=30)
RUNS = 300


def _run(executor=None):
    return plan_under_uncertainty(
        PointRobot(),
        SystemPipelineSettings(
            n_candidates=3, time_budget_s=60.0, seed=1, mc_runs=RUNS, validate_top=2, planner=PLANNER
        ),
        executor=executor,
    )


@pytest.fixture(scope="module")
def robot_result():
    return _run()


def test_a_system_run_chooses_the_highest_estimate_and_validates_the_top_ones(robot_result) -> None:
    r = robot_result
    assert r.planning.status == "found" and len(r.candidates) == 3 and not r.needle
    estimates = [c.probability for c in r.candidates]
    assert r.chosen == int(np.argmax(estimates))
    top = sorted(range(3), key=lambda i: (-estimates[i], i))[:2]
    assert [c.index for c in r.candidates if c.validation is not None] == sorted(top)
    assert r.best.validation.n_runs == RUNS and len(r.best.validation.trajectories) == 50
    assert r.settings["sensor"] == "position" and r.settings["solver"] is None
    assert r.settings["planner"]["max_iterations"] == PLANNER.max_iterations
    assert set(r.timings) >= {
        "planning",
        "linearisation",
        "design",
        "estimation",
        "baselines",
        "validation",
        "total",
    }
    # The validation is the Monte Carlo of that plan with its controller, seeded by seed + 1, run for run.
    for c in r.candidates:
        if c.validation is not None:
            direct = monte_carlo(r.simulator, c.plan, c.controller, RUNS, seed=2)
            np.testing.assert_array_equal(c.validation.success, direct.success)
            np.testing.assert_array_equal(c.validation.final_deviation, direct.final_deviation)


def test_evaluate_plans_on_a_system_validates_all_and_chooses_the_best(robot_result) -> None:
    robot = robot_result.simulator
    # The straight plan passes 0.08 above the box (estimate ~0.67); the planned ones ~1.
    plans = [Plan.from_controls(robot, STRAIGHT), *robot_result.planning.plans]
    r = evaluate_plans(robot, plans, EvaluationSettings(mc_runs=200, seed=4))
    estimates = [c.probability for c in r.candidates]
    assert min(estimates) < 0.9 < max(estimates)
    assert r.chosen == int(np.argmax(estimates)) and r.chosen != 0
    assert all(c.validation is not None and c.validation.seed == 4 for c in r.candidates)
    assert r.candidates[r.chosen].validation.success_rate > r.candidates[0].validation.success_rate
    with pytest.raises(ValueError, match=r"plans\[0\]"):
        evaluate_plans(
            robot, [Plan(np.zeros((2, 3)), np.zeros((3, 2)), [None] * 3)], EvaluationSettings(mc_runs=0)
        )


def test_a_system_run_writes_its_report(robot_result, tmp_path) -> None:
    r = robot_result
    files = save_pipeline_result(r, tmp_path)
    names = {p.name for p in tmp_path.iterdir()}
    assert names == {"report.md", "result.json", "plans.npz", "estimate_vs_mc.png"}  # no figure registered
    assert mpimg.imread(tmp_path / "estimate_vs_mc.png").ndim == 3
    data = json.loads((tmp_path / "result.json").read_text())
    assert set(RESULT_FIELDS) <= set(data)
    assert data["scene"] == {"name": "PointRobot", "fingerprint": None} and data["system"] == "PointRobot"
    assert data["chosen"] == r.chosen and data["settings"]["rigid_planning"] is None
    for c, cand in zip(data["candidates"], r.candidates, strict=True):
        assert set(CANDIDATE_FIELDS) <= set(c) and c["length_mm"] is None
        assert np.shape(c["controls"]) == (c["stages"], 2) and c["estimate"] == cand.probability
    chosen = data["candidates"][r.chosen]["validation"]
    assert chosen["success_rate"] == r.best.validation.success_rate
    assert chosen["solver"] is None and chosen["band"] is None and chosen["fallbacks"] is None
    with np.load(tmp_path / "plans.npz") as npz:
        meta = json.loads(str(npz["meta"]))
        assert (
            meta["n_plans"] == 3 and meta["system"] == "PointRobot" and meta["control_names"] == ["vx", "vy"]
        )
        for i, c in enumerate(r.candidates):
            np.testing.assert_array_equal(npz[f"controls_{i}"], c.plan.controls)
            np.testing.assert_array_equal(npz[f"reduced_{i}"], c.plan.reduced)
    report = (tmp_path / "report.md").read_text()
    assert "(chosen)" in report and "length mm" not in report and "(estimate_vs_mc.png)" in report
    assert f"| {r.chosen} **(chosen)** |" in report
    assert files["report"].name == "report.md"


class FiguredRobot(PointRobot):
    """A point robot with a figure registered for it."""


def test_a_registered_system_figure_draws_the_chosen_plans_end(robot_result, tmp_path) -> None:
    calls = []

    def figure(path, system, state, title="", path_states=()):
        calls.append((system, state, list(path_states), title))
        Path(path).write_bytes(b"png")
        return Path(path)

    register_system_figure(FiguredRobot, figure)
    robot = FiguredRobot()
    r = evaluate_plans(robot, robot_result.planning.plans, EvaluationSettings(mc_runs=0))
    files = save_pipeline_result(r, tmp_path)
    assert files["scene"].name == "scene.png" and (tmp_path / "scene.png").read_bytes() == b"png"
    [(system, state, states, title)] = calls
    assert system is robot and state == r.best.plan.states[-1] and states == r.best.plan.states
    assert f"#{r.chosen}" in title and "(scene.png)" in (tmp_path / "report.md").read_text()


def _numbers(data):
    """result.json without its wall times."""
    data = json.loads(json.dumps(data))
    del data["timings_s"], data["planning"]["time_to_first_s"]
    for c in data["candidates"]:
        del c["estimate_ms"], c["linearisation_s"]
    return data


def test_equal_seeds_give_equal_results_at_1_and_2_worker_processes(robot_result) -> None:
    # 300 runs in chunks of 64: 5 tasks per validated plan, spread over the workers.
    with ProcessPoolExecutor(1) as one:
        r1 = _run(one)
    with ProcessPoolExecutor(2) as two:
        r2 = _run(two)
    local = _numbers(result_dict(robot_result))
    assert _numbers(result_dict(r1)) == local
    assert _numbers(result_dict(r2)) == local
    for a, b in zip(robot_result.candidates, r2.candidates, strict=True):
        if a.validation is not None:
            np.testing.assert_array_equal(a.validation.final_deviation, b.validation.final_deviation)


@pytest.mark.parametrize(
    "option, value",
    [
        ("rigid_planning", True),
        ("refinement", RefinementSettings()),
        ("solver", "full"),
        ("simulator", object()),
    ],
)
def test_needle_only_options_for_a_system_name_the_option(option, value) -> None:
    with pytest.raises(ValueError, match=f"^{option}: only for the needle"):
        if option == "simulator":
            plan_under_uncertainty(
                PointRobot(), SystemPipelineSettings(n_candidates=2, time_budget_s=5.0), simulator=value
            )
        plan_under_uncertainty(
            PointRobot(), PipelineSettings(n_candidates=2, time_budget_s=5.0, **{option: value})
        )


def test_evaluate_plans_refuses_needle_options_and_foreign_sensors(robot_result) -> None:
    robot, plans = robot_result.simulator, robot_result.planning.plans
    for option, value in (("model_simulator", robot), ("solver", "condensed")):
        with pytest.raises(ValueError, match=f"^{option}: only for the needle"):
            if option == "model_simulator":
                evaluate_plans(robot, plans, EvaluationSettings(mc_runs=0), model_simulator=value)
            evaluate_plans(robot, plans, EvaluationSettings(mc_runs=0, **{option: value}))
    with pytest.raises(ValueError, match="^sensor"):
        evaluate_plans(robot, plans, EvaluationSettings(sensor="tissue", mc_runs=0))
    with pytest.raises(ValueError, match="^sensor"):
        plan_under_uncertainty(
            robot, SystemPipelineSettings(n_candidates=2, time_budget_s=5.0, seed=0, sensor="world")
        )


def test_the_planner_option_is_for_systems_only() -> None:
    with pytest.raises(ValueError, match="^planner"):
        plan_under_uncertainty(
            Scene.builtin("small"), SystemPipelineSettings(n_candidates=2, time_budget_s=5.0, planner=PLANNER)
        )
    with pytest.raises(ValueError, match="^planner"):
        plan_under_uncertainty(
            PointRobot(),
            SystemPipelineSettings(n_candidates=2, time_budget_s=5.0, seed=0, planner={"max_stages": 3}),
        )


# -- needle-plan run manipulation ------------------------------------------------------------------


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """``needle-plan`` in a fresh process importing the package under test, run outside the source tree."""
    here = str(Path(needle_py.__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}
    return subprocess.run(
        [sys.executable, "-m", "needle_py.apps.cli", *args],
        env=env,
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def test_cli_runs_the_manipulation_scenario_end_to_end(tmp_path) -> None:
    out = tmp_path / "manip"
    p = _cli(
        "run",
        "manipulation",
        "--n-plans",
        "2",
        "--budget",
        "60",
        "--runs",
        "20",
        "--top",
        "1",
        "--seed",
        "0",
        "--out",
        str(out),
        cwd=tmp_path,
    )
    assert p.returncode == 0, p.stderr
    assert "2 candidates" in p.stdout and "chosen plan #" in p.stdout and "report:" in p.stdout
    assert {"report.md", "result.json", "plans.npz", "scene.png", "estimate_vs_mc.png"} <= {
        q.name for q in out.iterdir()
    }
    data = json.loads((out / "result.json").read_text())
    scene = ManipulationScene.default()
    assert data["scene"] == {"name": scene.name, "fingerprint": scene.fingerprint()}
    assert data["system"] == "ManipulationSimulator" and data["settings"]["sensor"] == "image"
    assert len(data["candidates"]) == 2 and data["candidates"][data["chosen"]]["validation"]["n_runs"] == 20
    assert mpimg.imread(out / "scene.png").ndim == 3
    assert "(scene.png)" in (out / "report.md").read_text()


def test_run_manipulation_without_scikit_fem_names_the_extra(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "skfem", None)  # import skfem now raises ImportError
    out = tmp_path / "o"
    assert main(["run", "manipulation", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install scikit-fem" in err and ".[manipulation]" in err
    assert not out.exists()


def test_a_manipulation_toml_says_its_kind(tmp_path, capsys) -> None:
    scene = ManipulationScene.default().with_changes(name="softer", lesion_stiffness_ratio=2.0)
    path = tmp_path / "m.toml"
    scene.write_toml(path)  # says its kind
    assert path.read_text().startswith('kind = "manipulation"\n')
    assert _load_manipulation(str(path)) == scene
    body = scene.to_toml().split("\n", 1)[1]
    plain = tmp_path / "plain.toml"
    plain.write_text(body)  # no kind: read as a needle scene, whose loader rejects it
    assert _load_manipulation(str(plain)) is None
    path.write_text('kind = "sofa"\n' + body)
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "kind" in capsys.readouterr().err
    assert main(["run", "manipulation", "--rigid", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("needle-plan: error: --rigid") and err.count("\n") == 1
    assert not (tmp_path / "o").exists()
