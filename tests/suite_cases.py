"""The small-scene suite shared by the suite's tests (tests/test_suite.py, tests/test_open_loop.py):
its scenes and settings, run once per test run by tests/conftest.py's ``small_suite`` fixture (the
suite is deterministic for its seed and resumable scene by scene, so a test that needs a finished
suite reads that one instead of planning and validating the same scenes again)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from needle_py import Scene
from needle_py.apps import experiments

#: One plan, 20 runs, a 20 s budget (the run ends on the plan count), one seed.
SETTINGS = experiments.ExperimentSettings(n_plans=1, runs=20, budget=20.0)
SEEDS = 1


def two_small_scenes() -> list[Scene]:
    small = Scene.builtin("small")
    return [small, small.replace_tissue(youngs_modulus=0.02).with_changes(name="small-soft")]


def numbers(out: Path) -> list[Any]:
    """The per-scene results of a suite report without what differs between runs (times, kept)."""
    data = json.loads((out / "result.json").read_text())
    results = data["results"]
    for r in results:
        r.pop("time_s")
        for row in r["accuracy"]["rows"]:
            for key in [k for k in row if k.endswith("_ms") or k.endswith("_s")]:
                row.pop(key)
        for s in r["accuracy"]["summary"]:
            s.pop("ms")
    return [results, data["truncated_overall"]]


def record_scenes(
    monkeypatch: pytest.MonkeyPatch, calls: list[str], finished: dict[str, Any] | None = None
) -> None:
    """Replace ``experiments.suite_scene`` by one that appends each scene's name to ``calls`` and
    then computes the scene, or, given ``finished`` (results by scene name), returns its finished
    result with the settings it was given: what is asked is which scenes the suite recomputes (its
    decision, taken before suite_scene is called), not the same numbers once more."""
    real = experiments.suite_scene

    def recording(out: Path, scene: Scene, settings: dict[str, Any], *a: Any, **k: Any) -> dict[str, Any]:
        calls.append(scene.name)
        if finished is None:
            return real(out, scene, settings, *a, **k)
        return {**finished[scene.name], "settings": settings}

    monkeypatch.setattr(experiments, "suite_scene", recording)


def finished_results(out: Path, scenes: list[Scene]) -> dict[str, Any]:
    """The finished per-scene results of the suite in ``out``, by scene name."""
    return {sc.name: json.loads((out / sc.name / "result.json").read_text()) for sc in scenes}
