"""``needle-plan experiment medrad`` (issue 29 item 6) on synthetic cases in Med-RAD's layout: every
(target, start) pair found and run end to end, the rigid model's choice the one its own estimates
make, a pair that cannot be planned recorded with its reason while the others go on, and the
switches refused where they do not apply."""

from __future__ import annotations

import json

import numpy as np
import pytest

from needle_py.apps.cli import main
from needle_py.apps.experiments import run_experiment
from needle_py.apps.medrad import MedradRun, _comparison, medrad, medrad_cases
from needle_py.pipeline.settings import EvaluationSettings
from needle_py.pipeline.workflow import evaluate_plans
from needle_py.planning import PlannerSettings
from needle_py.planning.planner import Plan
from needle_py.planning.planner3 import plan_candidates3
from needle_py.systems.needle3 import NeedleSystem3
from needle_py.tissue.scene3 import Scene3, read_medrad_case
from needle_py.tissue.simulator import Simulator3
from test_scene3 import write_case

ITERATIONS = 3000


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Two cases: the synthetic liver with two targets (three pairs), and a copy whose only target
    lies outside every mask (its pair must fail with the reason, not stop the run)."""
    root = tmp_path_factory.mktemp("medrad")
    case, _, _ = write_case(root, paired=True)
    bad = root / "Liver" / "Patient8"
    bad.mkdir()
    for p in case.iterdir():
        if p.suffix == ".gz":
            (bad / p.name).write_bytes(p.read_bytes())
    np.savetxt(bad / "target.txt", [0.0, 0.0, 200.0])
    np.savetxt(bad / "start1.txt", np.loadtxt(case / "target1_start1.txt"))
    return root


def test_every_pair_of_every_case_is_found(data, tmp_path):
    cases = medrad_cases(data)
    assert [c.name for c in cases] == ["Patient8", "Patient9"]
    assert read_medrad_case(cases[1]).pairs() == [(0, 0), (1, 0), (1, 1)]
    assert read_medrad_case(cases[0]).pairs() == [(0, 0)]
    assert medrad_cases(cases[1]) == [cases[1]]  # a case folder itself
    with pytest.raises(ValueError, match="data: no Med-RAD case"):
        medrad_cases(tmp_path)
    with pytest.raises(ValueError, match="data: not a directory"):
        medrad_cases(tmp_path / "missing")
    (tmp_path / "linked").mkdir()
    (tmp_path / "linked" / "Liver").symlink_to(data / "Liver")  # a checkout linked in is read through
    assert [c.name for c in medrad_cases(tmp_path / "linked")] == ["Patient8", "Patient9"]
    with pytest.raises(ValueError, match="sensors"):
        MedradRun(sensors=("tissue", "tissue"))
    with pytest.raises(ValueError, match="n_plans"):
        MedradRun(n_plans=0)


def test_the_experiment_runs_every_pair_and_records_the_failure(data, tmp_path):
    report = run_experiment(
        "medrad",
        tmp_path,
        seed=3,
        data=data,
        n_plans=2,
        runs=200,
        max_iterations=ITERATIONS,
        sensors=["tissue"],
    )
    result = json.loads((tmp_path / "result.json").read_text())
    records = result["records"]
    assert [(r["case"], r["target"], r["start"]) for r in records] == [
        ("Liver/Patient8", 0, 0),
        ("Liver/Patient9", 0, 0),
        ("Liver/Patient9", 1, 0),
        ("Liver/Patient9", 1, 1),
    ]
    assert records[0]["failed"] and "outside the tissue" in records[0]["reason"]
    for figure in ("success.png", "estimate_vs_mc.png"):
        assert (tmp_path / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = report.read_text()
    assert "Liver/Patient8 (target 0, start 0): ValueError: target:" in text
    for r in records[1:]:
        assert not r.get("failed"), r.get("reason")
        assert r["tetrahedra"] > 0 and r["dofs"] < 3 * r["nodes"] and r["candidates"] >= 1
        s = r["sensors"]["tissue"]
        validated = s["validated"]
        assert 1 <= len(validated) <= 3 and all(sum(v["counts"].values()) == 200 for v in validated)
        # The chosen plan is the best estimate, validated; the error is over the validated plans.
        assert s["estimate"] == max(v["estimate"] for v in validated)
        assert s["chosen"] in [v["plan"] for v in validated]
        errors = [v["estimate"] - v["success_rate"] for v in validated]
        assert s["mae"] == pytest.approx(np.mean(np.abs(errors)))
        assert f"| {r['case']} | {r['target']}, {r['start']} | tissue | #{s['chosen']} |" in text

    # The rigid model's choice is the argmax of its own estimates on the same candidates (planned
    # again here with the experiment's seed and iteration budget, which fix them).
    r = records[1]
    scene = Scene3.from_medrad(data / "Liver" / "Patient9", target=0, start=0)
    rigid = Simulator3(scene, rigid=True)
    settings = PlannerSettings(
        n_plans=2, time_budget_s=None, max_iterations=ITERATIONS, aim_inside=False, max_tree_iterations=1000
    )
    found = plan_candidates3(scene, settings, seed=3, simulator=rigid, rigid=True)
    system = NeedleSystem3(rigid)
    own = evaluate_plans(
        system,
        [Plan.from_controls(system, p.controls) for p in found.plans],
        EvaluationSettings(mc_runs=0, sensor="tissue"),
    )
    assert len(own.candidates) == r["candidates"]
    rigid_estimates = [c.probability for c in own.candidates]
    assert r["sensors"]["tissue"]["rigid_model"]["chosen"] == int(np.argmax(rigid_estimates))
    assert r["sensors"]["tissue"]["rigid_model"]["estimate"] == pytest.approx(max(rigid_estimates))


def test_the_switches_are_refused_where_they_do_not_apply(data, tmp_path, capsys):
    with pytest.raises(ValueError, match="data: the medrad experiment needs"):
        run_experiment("medrad", tmp_path, n_plans=1)
    with pytest.raises(ValueError, match="data: only for the medrad"):
        run_experiment("accuracy", tmp_path, data=data)
    assert (
        main(["experiment", "medrad", "--data", str(data), "--sensors", "eyes", "--out", str(tmp_path)]) != 0
    )
    assert "--sensors" in capsys.readouterr().err


def _choice(plan: int, rate: float, lo: float, hi: float) -> dict:
    return {"chosen": plan, "validation": {"success_rate": rate, "interval": [lo, hi]}}


def test_the_verdict_needs_intervals_that_do_not_overlap():
    assert _comparison(_choice(1, 0.9, 0.88, 0.92), _choice(1, 0.9, 0.88, 0.92)) == "same plan"
    assert _comparison(_choice(1, 0.9, 0.88, 0.92), _choice(2, 0.8, 0.78, 0.82)) == "deformation-aware better"
    assert _comparison(_choice(1, 0.7, 0.68, 0.72), _choice(2, 0.8, 0.78, 0.82)) == "rigid better"
    assert _comparison(_choice(1, 0.85, 0.83, 0.87), _choice(2, 0.84, 0.82, 0.86)) == "within the intervals"


def test_a_folder_that_does_not_read_as_a_case_is_recorded(tmp_path):
    """Two organ masks in one folder: the case is refused by the reader, recorded, and the run ends
    with a report rather than an exception."""
    case, _, _ = write_case(tmp_path / "data")
    (case / "brain.nii.gz").write_bytes((case / "liver.nii.gz").read_bytes())
    report = medrad(tmp_path / "out", tmp_path / "data", MedradRun(n_plans=1, runs=10, sensors=("tissue",)))
    record = json.loads((tmp_path / "out" / "result.json").read_text())["records"][0]
    assert record["failed"] and "expected one organ mask" in record["reason"]
    assert "- Liver/Patient9: ValueError: case_dir: expected one organ mask" in report.read_text()
