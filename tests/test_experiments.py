"""Every experiment runs end to end (on the small scene, few plans and runs) and writes its report
and result.json; the error statistics are the usual ones."""

from __future__ import annotations

import json

import numpy as np
import pytest

from needle_py import Scene
from needle_py.cli import main
from needle_py.experiments import EXPERIMENTS, error_stats, run_experiment


def test_error_statistics() -> None:
    s = error_stats([0.5, 0.7, 0.2], [0.4, 0.8, 0.2])
    assert s["mae"] == pytest.approx(0.2 / 3)
    assert s["bias"] == pytest.approx(0.0, abs=1e-15)
    assert s["max"] == pytest.approx(0.1)
    assert s["spread"] == pytest.approx(np.std([0.1, -0.1, 0.0], ddof=1))


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_each_experiment_writes_its_report(name, tmp_path) -> None:
    report = run_experiment(name, tmp_path, seed=0, scene=Scene.builtin("small"), n_plans=2, runs=30, budget=20)
    text = report.read_text()
    assert text.startswith("# ") and "|" in text
    data = json.loads((tmp_path / "result.json").read_text())
    assert data["experiment"] == name
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    for line in text.splitlines():
        if line.startswith("!["):
            assert (tmp_path / line.split("(")[1].rstrip(")")).is_file()


def test_accuracy_table_has_every_method_and_noise_model(tmp_path) -> None:
    run_experiment("accuracy", tmp_path, scene=Scene.builtin("small"), n_plans=2, runs=30, budget=20)
    summary = json.loads((tmp_path / "result.json").read_text())["summary"]
    combos = {(r["noise_model"], r["mc_mode"], r["method"]) for r in summary}
    assert combos == {(m, mode, method) for m, mode in [("persistent", "persistent"), ("per_stage", "persistent"),
                                                         ("per_stage", "per_stage")]
                      for method in ("truncated", "boole", "lqgmp")}
    assert all(0.0 <= r["mae"] <= 1.0 and r["ms"] > 0 for r in summary)


def test_bad_experiment_options_name_the_field(tmp_path) -> None:
    with pytest.raises(ValueError, match="runs"):
        run_experiment("accuracy", tmp_path, runs=0)
    with pytest.raises(ValueError, match="colour"):
        run_experiment("accuracy", tmp_path, colour=3)
    assert main(["experiment", "accuracy", "--runs", "0", "--out", str(tmp_path / "x")]) == 2
