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
        (["experiment", "suite", "--sensors", "world"], "only for the accuracy and medrad experiments"),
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
    assert main(["experiment", name, "small", "--budget", "20", *options, "--out", str(out)]) == 0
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


def test_no_aim_inside_plans_stop_at_the_rim_and_are_recorded(tmp_path, no_figures) -> None:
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


# -- one set of conventions (issue 31): misspellings, --version, the sensor's default ----------------


@pytest.mark.parametrize(
    "args, needle",
    [
        (["rnu", "small"], "invalid choice: 'rnu' (did you mean 'run'?)"),
        (["plan", "small", "--n-plan", "2"], "unrecognized option --n-plan (did you mean '--n-plans'?)"),
        # an abbreviation is not taken for the option it abbreviates (it was: --n-plan 2 ran 20 plans)
        (["plan", "small", "--budg", "1"], "unrecognized option --budg (did you mean '--budget'?)"),
        (["scene", "from-label", "x.npy"], "invalid choice: 'from-label' (did you mean 'from-labels'?)"),
        (["run", "small", "--noise-model", "persistant"], "(did you mean 'persistent'?)"),
    ],
)
def test_misspellings_are_one_line_with_a_suggestion_before_any_work(
    args, needle, tmp_path, capsys, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stop:
        main(args)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and needle in err, err
    assert not list(tmp_path.iterdir())  # nothing planned, nothing written


@pytest.mark.parametrize(
    "args, needle",
    [
        (["simulate", "smal"], "no built-in scene 'smal' (did you mean 'small'?)"),
        (["experiment", "acuracy"], "unknown experiment 'acuracy' (did you mean 'accuracy'?)"),
    ],
)
def test_misspelt_scene_and_experiment_names_get_a_suggestion(args, needle, tmp_path, capsys) -> None:
    assert main([*args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err


def test_version_is_the_package_version(capsys) -> None:
    import tomllib
    from pathlib import Path

    import needle_py

    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert capsys.readouterr().out == f"needle-plan {pyproject['project']['version']}\n"
    assert needle_py.__version__ == pyproject["project"]["version"]


@pytest.mark.parametrize("command", ["demo", "run", "evaluate"])
def test_the_sensor_help_names_the_real_default(command, capsys) -> None:
    from needle_py._util.choices import DEFAULT_SENSOR
    from needle_py.pipeline.settings import PipelineSettings

    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert PipelineSettings().sensor == DEFAULT_SENSOR
    assert f"{DEFAULT_SENSOR} (the default for needle scenes)" in text, text


# -- an iteration budget: the same plans on any machine ----------------------------------------------


def _controls(path) -> list:
    import numpy as np

    with np.load(path) as data:
        return [data[k] for k in sorted(data.files) if k.startswith("controls_")]


def test_max_iterations_alone_gives_the_same_plans_on_a_slow_machine(tmp_path, capsys, monkeypatch) -> None:
    """Small scene, seed 3: 250 expansions find 1 of 3 plans (0.8 s). With --max-iterations and no
    --budget there is no wall-time limit, so a machine 10,000 times slower (a clock that runs that
    fast) does the same search; two wall budgets that both suffice change nothing either."""
    import numpy as np

    args = ["plan", "small", "--n-plans", "3", "--max-iterations", "250", "--seed", "3"]

    def plan(name: str, *extra: str) -> tuple[list, str]:
        assert main([*args, *extra, "-o", str(tmp_path / name)]) == 0
        out = capsys.readouterr().out
        return _controls(tmp_path / name), out.split(" expansions")[0].rsplit("(", 1)[1]

    reference, expansions = plan("a.npz")
    assert expansions == "250" and len(reference) == 1
    runs = [plan("b.npz", "--budget", "100"), plan("c.npz", "--budget", "1000")]
    real = planning.time.perf_counter
    monkeypatch.setattr(planning.time, "perf_counter", lambda: 1e4 * real())
    runs.append(plan("slow.npz"))
    monkeypatch.undo()
    for controls, done in runs:
        assert done == "250" and len(controls) == len(reference)
        assert all(np.array_equal(x, y) for x, y in zip(controls, reference, strict=True))


# -- evaluate's scene; provenance and repeating a run from its result.json ---------------------------


@pytest.fixture
def no_figures(monkeypatch) -> None:
    """The pipeline commands without their figures (seconds of matplotlib the tests here need not)."""
    from needle_py.output import report

    monkeypatch.setattr(report, "save_figures", lambda result, out: {})


def test_evaluate_uses_the_scene_its_plans_file_records(tmp_path, capsys, no_figures) -> None:
    plans = tmp_path / "p.npz"
    assert main(["plan", "small", "--n-plans", "1", "--max-iterations", "300", "-o", str(plans)]) == 0
    assert main(["evaluate", str(plans), "--runs", "0", "--out", str(tmp_path / "e")]) == 0
    assert json.loads((tmp_path / "e" / "result.json").read_text())["scene"]["name"] == "small"
    capsys.readouterr()
    # the old spelling still works, with a warning; a scene the plans were not made for is refused
    assert (
        main(["evaluate", str(plans), "--scene", "small", "--runs", "0", "--out", str(tmp_path / "f")]) == 0
    )
    assert "--scene is deprecated" in capsys.readouterr().err
    assert main(["evaluate", str(plans), "default", "--out", str(tmp_path / "g")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "plans were made for scene 'small'" in err, err


def test_a_run_records_its_provenance_and_repeats_from_its_result_json(tmp_path, capsys, no_figures) -> None:
    import numpy as np

    import needle_py

    first, again, changed = tmp_path / "first", tmp_path / "again", tmp_path / "changed"
    command = ["run", "small", "--n-plans", "2", "--max-iterations", "300", "--runs", "0", "--seed", "4"]
    assert main([*command, "--out", str(first)]) == 0
    data = json.loads((first / "result.json").read_text())
    assert data["provenance"]["version"] == needle_py.__version__
    assert data["provenance"]["command"] == ["needle-plan", *command, "--out", str(first)]
    report_md = (first / "report.md").read_text()
    assert "## Provenance" in report_md and "--max-iterations 300" in report_md
    assert f'"n_controls": {data["settings"]["planner"]["n_controls"]}' in report_md
    assert main(["run", "--config", str(first / "result.json"), "--out", str(again)]) == 0
    repeated = json.loads((again / "result.json").read_text())
    assert repeated["settings"] == data["settings"] and repeated["scene"] == data["scene"]
    plans = _controls(first / "plans.npz")
    assert plans  # seed 4: one plan in the 300 expansions
    assert all(np.array_equal(x, y) for x, y in zip(plans, _controls(again / "plans.npz"), strict=True))
    # a setting no switch sets comes from the file, a switch given replaces the recorded value
    data["settings"]["planner"]["n_controls"] = 3
    (first / "result.json").write_text(json.dumps(data))
    # (exit 1 if these settings find no plan: result.json records them either way)
    assert main(["run", "--config", str(first / "result.json"), "--seed", "5", "--out", str(changed)]) in (
        0,
        1,
    )
    settings = json.loads((changed / "result.json").read_text())["settings"]
    assert settings["planner"]["n_controls"] == 3 and settings["seed"] == 5
    assert {k: v for k, v in settings.items() if k not in ("planner", "seed")} == {
        k: v for k, v in data["settings"].items() if k not in ("planner", "seed")
    }
    capsys.readouterr()
    data["settings"]["bogus"] = 1
    (first / "result.json").write_text(json.dumps(data))
    assert main(["run", "--config", str(first / "result.json"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "settings.bogus: not a setting of PipelineSettings" in err, err


@pytest.mark.parametrize(
    "given, budget, iterations",
    [
        ([], 60.0, None),
        (["--max-iterations", "7"], None, 7),
        (["--max-iterations", "7", "--budget", "5"], 5.0, 7),
    ],
)
@pytest.mark.parametrize("command", [["demo"], ["run", "small"], ["run", "manipulation"]])
def test_the_budgets_reach_the_planner(command, given, budget, iterations, tmp_path, monkeypatch) -> None:
    if command[-1] == "manipulation":
        pytest.importorskip("skfem")
    seen = {}

    def stand_in(scene, settings, **kwargs):
        seen.update(budget=settings.planner.time_budget_s, iterations=settings.planner.max_iterations)
        raise _Stop

    monkeypatch.setattr(pipeline, "plan_under_uncertainty", stand_in)
    with pytest.raises(_Stop):
        main([*command, *given, "--out", str(tmp_path / "o")])
    if command[-1] == "manipulation" and iterations is None:
        iterations = 1000  # MANIPULATION_PLANNER_OPTIONS
    assert seen == {"budget": budget, "iterations": iterations}


def test_run_needs_a_scene_or_a_readable_config(tmp_path, capsys) -> None:
    out = tmp_path / "o"
    not_a_result = tmp_path / "x.json"
    not_a_result.write_text('{"format": {"name": "something else"}}')
    (tmp_path / "list.json").write_text('[{"format": "needle_py.result"}]')
    for args, needle in (
        ([], "SCENE: give a scene (a TOML file or a built-in name) or --config RESULT_JSON"),
        (["--config", str(tmp_path / "none.json")], "--config: file not found"),
        (["--config", str(not_a_result)], "is not a needle_py result.json"),
        (["--config", str(tmp_path / "list.json")], "is not a needle_py result.json"),
    ):
        assert main(["run", *args, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and needle in err, err
        assert not out.exists()


@pytest.mark.parametrize(
    "command, given, expected",
    [
        (["demo"], [], (0.02, 20000, 1, "estimate")),  # demo certifies the chosen plan by default
        (["demo"], ["--no-certify"], None),
        (["run", "small"], [], None),
        (
            ["run", "small"],
            [
                "--certify",
                "0.03",
                "--certify-runs",
                "500",
                "--certify-top",
                "2",
                "--choose-by",
                "certified_lower",
            ],
            (0.03, 500, 2, "certified_lower"),
        ),
    ],
)
def test_certify_switches_reach_the_pipeline(command, given, expected, tmp_path, monkeypatch) -> None:
    seen = {}

    def stand_in(scene, settings, **kwargs):
        seen["settings"] = settings
        raise _Stop

    monkeypatch.setattr(pipeline, "plan_under_uncertainty", stand_in)
    with pytest.raises(_Stop):
        main([*command, *given, "--seed", "4", "--out", str(tmp_path / "o")])
    s = seen["settings"]
    if expected is None:
        assert s.certify is None and s.choose_by == "estimate"
        return
    assert (s.certify.half_width, s.certify.max_runs, s.certify_top, s.choose_by) == expected
    assert s.certify.seed == 5  # the run's Monte-Carlo seed, seed + 1


def test_the_manipulation_runs_certify_switches_reach_its_settings(tmp_path, monkeypatch) -> None:
    """The manipulation scenario is a System with the default draws: its run certifies as the
    needle's does (SystemPipelineSettings seeds the certificate by seed + 1)."""
    pytest.importorskip("skfem", reason="scikit-fem (the 'manipulation' extra) is not installed")
    seen = {}

    def stand_in(system, settings, **kwargs):
        seen["settings"] = settings
        raise _Stop

    monkeypatch.setattr(pipeline, "plan_under_uncertainty", stand_in)
    switches = ["--certify", "0.05", "--certify-top", "2", "--choose-by", "certified_lower", "--seed", "4"]
    with pytest.raises(_Stop):
        main(["run", "manipulation", *switches, "--out", str(tmp_path / "o")])
    s = seen["settings"]
    assert (s.certify.half_width, s.certify_top, s.choose_by, s.certify.seed) == (
        0.05,
        2,
        "certified_lower",
        5,
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "small", "--certify", "0"], "--certify: the half-width must be in (0, 1)"),
        (["demo", "--certify", "nan"], "--certify: the half-width must be in (0, 1)"),
        (["run", "small", "--certify-runs", "500"], "--certify-runs: only with --certify"),
        (["run", "small", "--certify", "0.02", "--certify-runs", "1"], "--certify-runs: must be >= 2"),
        (["run", "small", "--certify", "0.02", "--certify-runs", "50"], "max_runs"),
        (["run", "small", "--choose-by", "certified_lower"], "certify:"),
        (["run", "manipulation", "--certify", "0"], "--certify: the half-width must be in (0, 1)"),
    ],
)
def test_bad_certify_switches_exit_2_before_any_work(args, message, tmp_path, capsys) -> None:
    out = tmp_path / "o"
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not out.exists()
