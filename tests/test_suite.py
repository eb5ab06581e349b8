"""The scene suite (issue 14): every suite scene loads, meshes within its bound, plans and runs the
pipeline end to end (both sensors across the suite); `experiment suite` is resumable scene by scene
and shows the deformation experiment in closed and open loop."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from needle_py import Scene, Simulator
from needle_py.apps import experiments
from needle_py.estimation.controller import plan_id
from needle_py.pipeline import PipelineSettings
from needle_py.pipeline.workflow import plan_under_uncertainty, warn_beyond_small_displacement
from needle_py.planning.planner import Plan, PlannerSettings, plan_candidates
from needle_py.tissue.scene import builtin_scene_names, suite_scene_names
from needle_py.tissue.simulator import SMALL_DISPLACEMENT_LIMIT
from stats import ACCURACY_CLAIMS, assert_rate_agrees, per_plan_allowance
from suite_cases import SEEDS, SETTINGS, finished_results, numbers, record_scenes, two_small_scenes

#: The bound the suite promises (issue 14: planning stays seconds).
MAX_NODES = 4000


def test_the_suite_is_the_shipped_suite_files_in_a_fixed_order() -> None:
    names = suite_scene_names()
    assert len(names) >= 6 and len(set(names)) == len(names)
    assert sorted(names) == [n for n in builtin_scene_names() if n.startswith("suite-")]
    # The order is the one docs/experiments.md's suite table documents (and reports follow).
    docs = (Path(__file__).parents[1] / "docs" / "experiments.md").read_text(encoding="utf-8")
    table = re.findall(r"^\| `(suite-[\w-]+)` \| [\d,]+ \|", docs, flags=re.MULTILINE)
    assert names == table, (names, table)


def test_every_suite_scene_says_what_it_tests() -> None:
    from importlib import resources

    for name in suite_scene_names():
        text = (resources.files("needle_py.tissue") / "scenes" / f"{name}.toml").read_text()
        assert text.startswith("# Suite: ") and "Tests " in text.split("\n\n")[0], name


# Alternating sensors: both are run end to end, each scene once.
@pytest.mark.parametrize(
    "name, sensor", [(n, ("tissue", "world")[i % 2]) for i, n in enumerate(suite_scene_names())]
)
def test_each_suite_scene_meshes_plans_and_runs_the_pipeline(name: str, sensor: str) -> None:
    scene = Scene.builtin(name)
    assert scene.name == name
    sim = Simulator(scene)
    assert 0 < len(sim.nodes) <= MAX_NODES
    # Ends on the plan count (deterministic for the seed; an iteration budget, not a wall clock, so
    # that a loaded machine plans the same: suite-angled, the slowest, needs 30,002) unless the scene
    # is unreachable; mc_runs=50 validates the best candidate (sampling error ~7 points: a smoke test).
    r = plan_under_uncertainty(
        scene,
        PipelineSettings(
            n_candidates=2,
            time_budget_s=None,
            planner=PlannerSettings(2, None, max_iterations=60_000),
            seed=0,
            mc_runs=50,
            validate_top=1,
            sensor=sensor,
        ),
        simulator=sim,
    )
    assert r.candidates, f"{name}: the planner found no plan ({r.planning.message})"
    assert r.planning.status == "found", f"{name}: {r.planning.message}"
    best = r.best
    assert best is not None and best.probability == max(c.probability for c in r.candidates)
    assert r.settings["sensor"] == sensor
    # Each candidate's controller is its plan's; the chosen plan, replayed here from its controls
    # (one rollout: full steps cost seconds on the larger meshes), is the plan it says (its stored
    # end) and reaches the target nominally.
    for c in r.candidates:
        assert c.controller.plan_id == plan_id(c.plan.controls, c.plan.reduced), name
    end = sim.rollout(sim.initial_state(), best.plan.controls)[-1]
    assert end.success and np.array_equal(sim.reduced(end), best.plan.reduced[-1]), name
    # The validation's counts partition its runs, and the estimate agrees with it within the
    # documented per-plan error of its sensor's estimate (stats.ACCURACY_CLAIMS) plus 3.29 standard
    # errors of 50 runs (up to 7 points): about 30 points, so this catches an estimate of another
    # plan or one off by half, not the accuracy figure (50 runs cannot).
    v = best.validation
    assert v is not None and v.n_runs == 50 and sum(v.counts.values()) == 50
    assert v.counts["success"] == int(v.success.sum()) == round(v.success_rate * 50)
    claim = ACCURACY_CLAIMS[(sensor, "persistent")]
    assert_rate_agrees(best.probability, v.counts["success"], 50, per_plan_allowance(claim), what=name)
    # Within the linear-elastic model's range, or the suite measures the model, not the method.
    assert max(sim.displacement_fraction(c.plan.states[-1]) for c in r.candidates) <= SMALL_DISPLACEMENT_LIMIT


def test_a_tissue_beyond_the_small_strain_range_is_warned_about() -> None:
    """The first suite-soft-edge, held at its far edge alone, bent as a cantilever: a straight 84 mm
    insertion moves its tissue by 0.98 of its height. Held on two edges (as shipped), 0.12."""
    import warnings

    shipped = Scene.builtin("suite-soft-edge")
    straight = np.tile([2.8, 0.0], (30, 1))
    for scene, warned in ((shipped.with_changes(tissue={"fixed_edges": [1]}), True), (shipped, False)):
        sim = Simulator(scene)
        plan = Plan.from_controls(sim, straight)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            warn_beyond_small_displacement(sim, [plan])
        assert [("beyond the small-strain" in str(w.message)) for w in caught] == ([True] if warned else [])


def test_suite_hexagon_stays_in_the_linear_range_across_its_cutting_force() -> None:
    """The first suite-hexagon, held at its 40 mm far edge alone, was compressed toward it by the
    needle's friction: along its first planned path at F_c·e^{2σ} the tissue moved by 0.38 of its
    height, beyond the small-displacement limit; its world-imaging estimate missed Monte Carlo by
    10.6 points. Held along its far side (as shipped), 0.050."""
    shipped = Scene.builtin("suite-hexagon")
    factor = float(np.exp(2.0 * shipped.uncertainty.log_sigma_cutting_force))
    for scene, beyond in ((shipped.with_changes(tissue={"fixed_edges": [2]}), True), (shipped, False)):
        sim = Simulator(scene)
        plan = plan_candidates(scene, PlannerSettings(1, 30.0), seed=0, simulator=sim).plans[0]
        s = sim.nominal_parameters.copy()
        s[3] *= factor
        largest = max(sim.displacement_fraction(y) for y in sim.rollout(plan.states[0], plan.controls, s))
        print(
            f"\nfixed edges {scene.tissue.fixed_edges}: largest displacement {largest:.3f} of the smaller side at F_c e^2s"
        )
        assert (largest > SMALL_DISPLACEMENT_LIMIT) == beyond, (scene.tissue.fixed_edges, largest)


def test_an_unreachable_target_is_reported_not_hidden() -> None:
    # The walled scene's target cannot be reached: the pipeline says so instead of failing.
    r = plan_under_uncertainty(
        Scene.builtin("walled"), PipelineSettings(n_candidates=1, time_budget_s=2.0, seed=0, mc_runs=50)
    )
    assert not r.candidates and r.best is None and r.planning.status == "no_plan"


def test_suite_resumes_keeping_finished_scenes(tmp_path, monkeypatch, small_suite) -> None:
    scenes = two_small_scenes()
    # The whole suite, uninterrupted: run once per test run (tests/conftest.py, the same settings).
    whole_dir, _ = small_suite
    whole = whole_dir / "report.md"
    assert whole.is_file() and (whole_dir / "suite.png").is_file()
    # The accuracy rows with each sensor's controller, and the suite's MAE per sensor.
    rows = json.loads((whole_dir / "small" / "result.json").read_text())["accuracy"]["rows"]
    assert sorted(r["sensor"] for r in rows) == sorted(experiments.SUITE_SENSORS)
    text = whole.read_text()
    assert all(f"Over the suite, {x} sensor: truncated MAE" in text for x in experiments.SUITE_SENSORS)

    calls: list[str] = []
    real_accuracy = experiments.accuracy

    def interrupted(out, settings, **kwargs):
        calls.append(settings.scene.name)
        if settings.scene.name == "small-soft":
            # In the middle of the second scene: its deformation experiments are done, this is not.
            raise KeyboardInterrupt
        return real_accuracy(out, settings, **kwargs)

    out = tmp_path / "resumed"
    monkeypatch.setattr(experiments, "accuracy", interrupted)
    with pytest.raises(KeyboardInterrupt):
        experiments.suite(out, SETTINGS, scenes=scenes, seeds=SEEDS)
    monkeypatch.setattr(experiments, "accuracy", real_accuracy)
    assert (out / "small-soft" / "deformation-world" / "result.json").is_file()
    assert calls == ["small", "small-soft"]
    assert json.loads((out / "small" / "result.json").read_text())["complete"] is True
    assert not (out / "small-soft" / "result.json").exists() and not (out / "report.md").exists()

    calls.clear()
    record_scenes(monkeypatch, calls)
    experiments.suite(out, SETTINGS, scenes=scenes, seeds=SEEDS)
    assert calls == ["small-soft"]  # the finished scene was kept, not recomputed
    assert json.loads((out / "result.json").read_text())["kept"] == ["small"]
    assert numbers(out) == numbers(whole_dir)

    # Other settings are another experiment: nothing is kept (which scenes are recomputed is asked,
    # not their numbers a fourth time: suite_cases.record_scenes).
    calls.clear()
    record_scenes(monkeypatch, calls, finished_results(whole_dir, scenes))
    experiments.suite(out, dataclasses.replace(SETTINGS, runs=21), scenes=scenes, seeds=SEEDS)
    assert calls == ["small", "small-soft"]


def test_suite_shows_both_loops_and_validates_a_plan_in_open_loop_once(small_suite) -> None:
    # The suite run once per test run (tests/conftest.py), with experiments.monte_carlo recorded.
    out, calls = small_suite
    assert {loop for _, loop, _ in calls} == {"open"}
    opened = [plan for scene_name, _, plan in calls if scene_name == "small"]
    data = json.loads((out / "small" / "result.json").read_text())
    assert data["settings"]["loops"] == ["closed", "open"]
    by = {
        (rec["loop"], rec["model"], sensor): rec
        for sensor, records in data["deformation"].items()
        for rec in records
    }
    assert sorted(by) == sorted(
        (loop, model, sensor)
        for loop in ("closed", "open")
        for model in ("deformable", "rigid")
        for sensor in experiments.SUITE_SENSORS
    )
    for model in ("deformable", "rigid"):
        tissue, world = by[("open", model, "tissue")], by[("open", model, "world")]
        # The open loop is of the plan the sensor's experiment chose, on the closed loop's seed.
        assert (
            tissue["plan"] == by[("closed", model, "tissue")]["plan"]
            and world["plan"] == by[("closed", model, "world")]["plan"]
        )
        assert tissue["validation"]["seed"] == by[("closed", model, "tissue")]["validation"]["seed"]
        assert not tissue["shared"] and world["shared"] == (world["plan"] == tissue["plan"])
        if world["shared"]:
            assert world["validation"] == tissue["validation"]
    # One open-loop validation per distinct plan, not one per sensor.
    distinct = [
        p
        for m in ("deformable", "rigid")
        for p in {by[("open", m, s)]["plan"] for s in experiments.SUITE_SENSORS}
    ]
    assert sorted(opened) == sorted(distinct)
    report = (out / "report.md").read_text()
    nodes = _small_nodes()
    assert (
        f"| small | {nodes} | closed, tissue imaging |" in report
        and f"| small | {nodes} | closed, world imaging |" in report
    )
    assert f"| small | {nodes} | open (" in report


def _small_nodes() -> str:
    """The small scene's node count as the report writes it (from its mesh, not a remembered figure)."""
    return f"{len(Simulator(Scene.builtin('small')).nodes):,}"


def test_deformation_closed_loop_records_do_not_depend_on_the_open_loop(tmp_path) -> None:
    small = Scene.builtin("small")
    settings = experiments.ExperimentSettings(0, small, n_plans=1, runs=20, budget=20.0)
    options = {"seeds": 1, "sensor": "world"}
    both = json.loads(
        experiments.deformation(tmp_path / "both", settings, **options).with_name("result.json").read_text()
    )
    closed = json.loads(
        experiments.deformation(tmp_path / "closed", settings, loops=("closed",), **options)
        .with_name("result.json")
        .read_text()
    )
    assert [r for r in both["records"] if r["loop"] == "closed"] == closed["records"]
    assert {r["loop"] for r in both["records"]} == {"closed", "open"}
    # The noise-free run of a deformable plan is its own prediction (the planner steps equal full
    # steps to round-off, issue 12); a rigid plan's lands elsewhere in the deforming tissue.
    nominal = {r["model"]: r["nominal"] for r in both["records"] if r["loop"] == "open"}
    assert nominal["deformable"]["tip_offset_mm"] < 1e-6 < nominal["rigid"]["tip_offset_mm"]
    report = (tmp_path / "both" / "report.md").read_text()
    assert "Result (closed loop): seed 0:" in report and "Result (open loop): seed 0:" in report
    with pytest.raises(ValueError, match="loops"):
        experiments.deformation(tmp_path / "bad", settings, loops=("closed", "half"), **options)
    with pytest.raises(ValueError, match="loops"):
        experiments.deformation(tmp_path / "bad", settings, loops=(), **options)


def test_suite_refuses_bad_scene_lists(tmp_path) -> None:
    small = Scene.builtin("small")
    with pytest.raises(ValueError, match="scenes: names must be distinct"):
        experiments.suite(tmp_path, SETTINGS, scenes=[small, small], seeds=1)
    with pytest.raises(ValueError, match="seeds"):
        experiments.suite(tmp_path, SETTINGS, scenes=[small], seeds=0)


def test_success_by_scene_figure_checks_its_series(tmp_path) -> None:
    from needle_py.output.plots import save_success_by_scene_figure

    path = save_success_by_scene_figure(tmp_path / "s.png", ["a", "b"], {"x": [(0.9, 0.8, 0.95), None]})
    assert path.is_file()
    with pytest.raises(ValueError, match=r"series\['x'\]: expected 2 entries"):
        save_success_by_scene_figure(tmp_path / "t.png", ["a", "b"], {"x": [(0.9, 0.8, 0.95)]})
    with pytest.raises(ValueError, match="lo <= rate <= hi"):
        save_success_by_scene_figure(tmp_path / "t.png", ["a"], {"x": [(0.7, 0.8, 0.95)]})
    assert not (tmp_path / "t.png").exists()
    two = {"x": [(0.9, 0.8, 0.95)], "y": [(0.5, 0.4, 0.6)]}
    assert save_success_by_scene_figure(
        tmp_path / "p.png", ["a"], two, panels={"closed": ["x"], "open": ["y"]}
    ).is_file()
    for panels in (
        {"closed": ["x"]},
        {"closed": ["x", "y"], "open": ["y"]},
        {"closed": ["x", "y"], "open": []},
    ):
        with pytest.raises(ValueError, match="panels"):
            save_success_by_scene_figure(tmp_path / "t.png", ["a"], two, panels=panels)
    assert not (tmp_path / "t.png").exists()


def test_the_suite_command_writes_both_loops(tmp_path, capsys) -> None:
    from needle_py.apps.cli import main

    out = tmp_path / "cli"
    assert (
        main(
            [
                "experiment",
                "suite",
                "small",
                "--n-plans",
                "1",
                "--runs",
                "20",
                "--budget",
                "20",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "report:" in capsys.readouterr().out
    data = json.loads((out / "result.json").read_text())
    assert data["settings"]["loops"] == ["closed", "open"] and data["scenes"] == ["small"]
    report = (out / "report.md").read_text()
    nodes = _small_nodes()
    assert (
        report.count(f"| small | {nodes} | closed, ") == 4 and f"| small | {nodes} | open (" in report
    )  # 2 seeds
    assert (out / "suite.png").is_file()
