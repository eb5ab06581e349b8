"""``needle-plan``'s switches of issue 14: ``--loops`` for the deformation and suite experiments,
``--sensors`` for the accuracy experiment and ``--aim-inside/--no-aim-inside`` for the planning commands; bad values are one line naming the
option, exit code 2, before any work (no output directory made)."""

from __future__ import annotations

import json
import time

import pytest

from needle_py.apps import experiments
from needle_py.apps.cli import main
from needle_py.pipeline import workflow as pipeline
from needle_py.planning import planner as planning


class _Stop(Exception):
    """Raised by a stand-in once it has seen its arguments: the command goes no further."""


@pytest.mark.parametrize(
    "args, needle",
    [
        (["experiment", "suite", "--loops", "closed,half"], "'half'"),
        (["experiment", "deformation", "--loops", ""], "expected closed and/or open"),
        (["experiment", "suite", "--loops", "open,open"], "a loop is named twice"),
        (["experiment", "accuracy", "--loops", "open"], "only for the deformation and suite experiments"),
        (["experiment", "accuracy", "--sensors", "tissue,camera"], "'camera'"),
        (["experiment", "accuracy", "--sensors", "world,world"], "a sensor is named twice"),
        (["experiment", "suite", "--sensors", "world"], "only for the accuracy experiment"),
    ],
)
def test_bad_list_switches_are_one_line_naming_the_option_before_any_work(
    args, needle, tmp_path, capsys
) -> None:
    # In this process (main is what the needle-plan script runs; test_hardening runs the script
    # itself in a fresh process): a refusal before any work takes milliseconds.
    out = tmp_path / "out"
    t0 = time.perf_counter()
    rc = main([*args, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith(f"needle-plan: error: {args[2]}:") and err.count("\n") == 1 and needle in err, err
    assert not out.exists()  # refused before the output directory, let alone planning
    assert time.perf_counter() - t0 < 5.0, "refused only after some work"


def _experiment_on_small(tmp_path, name: str, *options: str) -> dict:
    """``needle-plan experiment NAME`` on the small scene (budget 20 s); its result.json."""
    out = tmp_path / name
    assert main(["experiment", name, "--scene", "small", "--budget", "20", *options, "--out", str(out)]) == 0
    return json.loads((out / "result.json").read_text())


def test_the_accuracy_experiment_tabulates_the_sensors_given(tmp_path) -> None:
    data = _experiment_on_small(
        tmp_path, "accuracy", "--n-plans", "1", "--runs", "20", "--sensors", "world,tissue"
    )
    assert data["sensors"] == ["world", "tissue"]
    assert [r["sensor"] for r in data["rows"] if r["noise_model"] == "persistent"] == ["world", "tissue"]
    assert {s["sensor"] for s in data["summary"]} == {"world", "tissue"}


def test_aim_inside_takes_no_value(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as stop:  # argparse's refusal
        main(["plan", "--aim-inside=yes", "-o", str(tmp_path / "p.npz")])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "--aim-inside" in err, err
    assert not (tmp_path / "p.npz").exists()


def test_the_deformation_experiment_runs_the_loops_given(tmp_path) -> None:
    data = _experiment_on_small(tmp_path, "deformation", "--n-plans", "2", "--runs", "10", "--loops", "open")
    assert data["loops"] == ["open"]
    assert {r["loop"] for r in data["records"]} == {"open"}
    assert {r["chosen_by"] for r in data["records"]} == {"open-loop estimate"}


@pytest.mark.parametrize(
    "given, expected",
    [([], None), (["--loops", "open"], ["open"]), (["--loops", " open , closed "], ["open", "closed"])],
)
def test_loops_reach_the_experiment(given, expected, tmp_path, monkeypatch) -> None:
    seen = {}

    def stand_in(name, out, **kwargs):
        seen.update(kwargs, name=name)
        raise _Stop

    monkeypatch.setattr(experiments, "run_experiment", stand_in)
    with pytest.raises(_Stop):
        main(["experiment", "suite", *given, "--out", str(tmp_path / "o")])
    assert seen["name"] == "suite" and seen.get("loops") == expected


def test_run_experiment_refuses_loops_for_another_experiment(tmp_path) -> None:
    with pytest.raises(ValueError, match="loops: only for"):
        experiments.run_experiment("accuracy", tmp_path, loops=["open"])
    with pytest.raises(ValueError, match="loops"):
        experiments.run_experiment("suite", tmp_path, loops=["half"])
    with pytest.raises(ValueError, match="sensors: only for the accuracy"):
        experiments.run_experiment("suite", tmp_path, sensors=["world"])
    with pytest.raises(ValueError, match="sensors"):
        experiments.run_experiment("accuracy", tmp_path, sensors=["camera"], n_plans=1, budget=1)


@pytest.mark.parametrize(
    "given, expected", [([], None), (["--aim-inside"], True), (["--no-aim-inside"], False)]
)
@pytest.mark.parametrize("command", [["demo"], ["run", "small"]])
def test_aim_inside_reaches_the_pipeline(command, given, expected, tmp_path, monkeypatch) -> None:
    seen = {}

    def stand_in(scene, settings, **kwargs):
        seen["aim_inside"] = settings.aim_inside
        raise _Stop

    monkeypatch.setattr(pipeline, "plan_under_uncertainty", stand_in)
    with pytest.raises(_Stop):
        main([*command, *given, "--out", str(tmp_path / "o")])
    # None: PlannerSettings' default
    assert seen["aim_inside"] is (planning.PlannerSettings.aim_inside if expected is None else expected)


@pytest.mark.parametrize(
    "given, expected",
    [([], {}), (["--aim-inside"], {"aim_inside": True}), (["--no-aim-inside"], {"aim_inside": False})],
)
def test_aim_inside_reaches_the_planner(given, expected, tmp_path, monkeypatch) -> None:
    seen = {}

    def stand_in(scene, settings, **kwargs):
        seen["aim_inside"] = settings.aim_inside
        raise _Stop

    monkeypatch.setattr(planning, "plan_candidates", stand_in)
    with pytest.raises(_Stop):
        main(["plan", "small", *given, "-o", str(tmp_path / "p.npz")])
    # {}: PlannerSettings' default
    assert seen["aim_inside"] is expected.get("aim_inside", planning.PlannerSettings.aim_inside)


def test_no_aim_inside_plans_stop_at_the_rim_and_are_recorded(tmp_path) -> None:
    """The switch end to end: each run's plan is the planner's with that setting (small scene, seed
    0, where deepening changes the plan) and its settings record it."""
    import numpy as np

    from needle_py import Scene, Simulator

    small = Scene.builtin("small")
    sim = Simulator(small)
    for flag, aim in (("--no-aim-inside", False), ("--aim-inside", True)):
        out = tmp_path / flag.strip("-")
        assert (
            main(["run", "small", "--n-plans", "1", "--budget", "20", "--runs", "0", flag, "--out", str(out)])
            == 0
        )
        data = json.loads((out / "result.json").read_text())
        assert data["settings"]["aim_inside"] is aim
        expected = planning.plan_candidates(
            small, planning.PlannerSettings(1, 20.0, aim_inside=aim), seed=0, simulator=sim
        ).plans[0]
        got = np.array(data["candidates"][0]["controls"])  # result.json keeps 11 significant digits
        assert got.shape == expected.controls.shape and np.allclose(
            got, expected.controls, rtol=0, atol=1e-9
        ), flag
        other = planning.plan_candidates(
            small, planning.PlannerSettings(1, 20.0, aim_inside=not aim), seed=0, simulator=sim
        ).plans[0]
        assert got.shape != other.controls.shape or not np.allclose(got, other.controls, rtol=0, atol=1e-9), (
            flag
        )


def test_aim_inside_is_refused_for_the_manipulation(tmp_path, capsys) -> None:
    for flag in ("--aim-inside", "--no-aim-inside"):
        assert main(["run", "manipulation", flag, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert (
            err == f"needle-plan: error: {flag}: only for needle scenes, not for the manipulation scenario"
        ), err
        assert not (tmp_path / "o").exists()
