"""``needle-plan run`` and ``demo`` on a 3-D scene (issue 29 item 5): the whole method through the 3-D
needle as a System writes the pipeline's files and the 3-D ones; what result.json records is what the
report says; the Slicer curve is the chosen plan in RAS; the VTK tube is the k-sigma ellipse of the
tip's covariance across the path (against the closed form and the support function); the options the
3-D run does not take are refused by name."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from needle_py.apps import cli
from needle_py.apps.cli import main
from needle_py.output.report import FIGURES, FILES3, TUBE_SIGMA
from needle_py.output.vtk import tube_rings
from needle_py.tissue.scene3 import Scene3

meshio = pytest.importorskip("meshio")

#: A short rigid run on block3d: 3 plans (found by seed 1 within 6000 expansions), each refined, 60 runs
#: of the 2 best, the chosen one certified to ±5 points.
RUN = ["--n-plans", "3", "--max-iterations", "6000", "--seed", "1", "--runs", "60", "--top", "2", "-q"]
RUN += ["--certify", "0.05", "--refine"]


@pytest.fixture(scope="module")
def run3(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("run3")
    assert main(["run", "block3d", *RUN, "--out", str(out)]) == 0
    return out, json.loads((out / "result.json").read_text(encoding="utf-8"))


def _plans(out: Path) -> dict[str, np.ndarray]:
    with np.load(out / "plans.npz") as data:
        return {k: data[k] for k in data.files}


def test_run_writes_every_promised_file(run3) -> None:
    out, data = run3
    promised = {"plans.npz", "result.json", "report.md", *FIGURES.values(), *FILES3.values()}
    assert promised <= {p.name for p in out.iterdir()}
    assert set(data["files"].values()) == promised - {"result.json"}
    for name in FIGURES.values():
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert data["system"] == "NeedleSystem3" and data["scene"]["name"] == "block3d"
    assert data["settings"]["tissue"] == "rigid" and data["settings"]["planner"]["aim_inside"] is True
    assert data["settings"]["refined"] is True and data["timings_s"]["refinement"] > 0
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary left


def test_result_json_is_what_the_report_says(run3) -> None:
    out, data = run3
    report = (out / "report.md").read_text(encoding="utf-8")
    rows = {
        int(m[1]): m
        for m in re.finditer(
            r"^\| (\d+)( \*\*\(chosen\)\*\*)? \| (\d+) \| ([\d.]+) \| [\d.]+ \| [\d.]+ \| [\d.]+ \| (.+) \|$",
            report,
            re.M,
        )
    }
    assert sorted(rows) == [c["index"] for c in data["candidates"]]
    validated = 0
    for c in data["candidates"]:
        row = rows[c["index"]]
        assert (row[2] is not None) == (c["index"] == data["chosen"])
        assert int(row[3]) == c["stages"]
        assert float(row[4]) == pytest.approx(c["estimate"], abs=5e-4)
        v = c["validation"]
        if v is None:
            assert row[5] == "—"
            continue
        validated += 1
        rate, lo, hi = map(float, re.findall(r"[\d.]+", row[5]))
        assert (rate, lo, hi) == pytest.approx((v["success_rate"], *v["interval"]), abs=5e-4)
        assert v["n_runs"] == 60
    assert validated == 2
    best = data["candidates"][data["chosen"]]
    assert best["estimate"] == max(c["estimate"] for c in data["candidates"])
    assert f"Candidate #{data['chosen']}: {best['stages']} stages" in report
    assert "; candidates refined (chance-constrained SCP)." in report
    assert f"over 60 runs: {best['validation']['counts']['success']} success" in report
    # The chosen plan's certificate: the interval the report states, as wide as asked.
    cert = best["certificate"]
    assert [c["certificate"] is None for c in data["candidates"]].count(False) == 1
    assert cert["ended"] == "reached" and 0.5 * (cert["interval"][1] - cert["interval"][0]) <= 0.05
    assert f"Certified: success ≥ {cert['interval'][0]:.3f} at 95%" in report


def test_markups_curve_is_the_chosen_plan_in_ras(run3) -> None:
    out, data = run3
    doc = json.loads((out / FILES3["curve"]).read_text(encoding="utf-8"))
    (markup,) = doc["markups"]
    assert markup["type"] == "Curve" and markup["coordinateSystem"] == "RAS"
    assert markup["coordinateUnits"] == "mm"
    points = np.array([p["position"] for p in markup["controlPoints"]])
    chosen = _plans(out)[f"reduced_{data['chosen']}"][:, :3]
    np.testing.assert_allclose(points, chosen, atol=1e-12)
    scene = Scene3.builtin("block3d")
    np.testing.assert_allclose(points[0], scene.needle.entry, atol=1e-9)  # it starts at the entry
    target = np.asarray(scene.target.center)
    assert np.linalg.norm(points[-1] - target) <= scene.target.radius + 0.5  # and ends at the target


def test_tube_vtk_holds_the_path_and_rings_around_it(run3) -> None:
    out, data = run3
    mesh = meshio.read(out / FILES3["tube"])
    chosen = _plans(out)[f"reduced_{data['chosen']}"][:, :3]
    n = len(chosen)
    part, stage = mesh.point_data["part"], mesh.point_data["stage"]
    n_ring = int((part == 1).sum()) // n
    assert len(mesh.points) == n * (1 + n_ring) and n_ring >= 8
    np.testing.assert_allclose(mesh.points[part == 0], chosen, atol=1e-12)
    cells = {c.type: c.data for c in mesh.cells}
    assert len(cells["line"]) == n - 1 and len(cells["quad"]) == (n - 1) * n_ring
    tangent = np.gradient(chosen, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]
    for t in range(n):
        ring = mesh.points[(part == 1) & (stage == t)] - chosen[t]
        # Around the path: centred on it, in the plane across it, reaching out on every side.
        np.testing.assert_allclose(ring.mean(axis=0), 0.0, atol=1e-9)
        assert np.abs(ring @ tangent[t]).max() < 1e-9
        radius = np.linalg.norm(ring, axis=1)
        assert radius.min() > 0.0 and radius.max() < 20.0


def test_tube_rings_are_the_k_sigma_ellipse_across_the_path() -> None:
    # Along x with Σ = diag(9, 4, 1) mm²: the 2σ ellipse across the path has semi-axes 4 (y) and 2 (z).
    path = np.c_[np.linspace(0.0, 10.0, 6), np.zeros(6), np.zeros(6)]
    covs = np.tile(np.diag([9.0, 4.0, 1.0]), (6, 1, 1))
    rings = tube_rings(path, covs, k_sigma=2.0, n_ring=64) - path[:, None, :]
    np.testing.assert_allclose(rings[..., 0], 0.0, atol=1e-12)
    np.testing.assert_allclose((rings[..., 1] / 4.0) ** 2 + (rings[..., 2] / 2.0) ** 2, 1.0, atol=1e-12)
    assert np.abs(rings[..., 1]).max() == pytest.approx(4.0) and np.abs(rings[..., 2]).max() == pytest.approx(
        2.0
    )
    # A curved path and a correlated Σ: in every direction v across the path the ring reaches
    # k √(vᵀ Σ v) (its support function; a 256-gon is within 1e-4 of it).
    rng = np.random.default_rng(0)
    s = np.linspace(0.0, 1.0, 9)
    bent = np.c_[40 * s, 10 * s**2, -6 * s**3]
    a = rng.normal(size=(9, 3, 3))
    sigma = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(3)
    rings = tube_rings(bent, sigma, k_sigma=TUBE_SIGMA, n_ring=256) - bent[:, None, :]
    tangent = np.gradient(bent, axis=0)
    for t in range(9):
        for _ in range(5):
            v = np.cross(tangent[t], rng.normal(size=3))
            v /= np.linalg.norm(v)
            assert (rings[t] @ v).max() == pytest.approx(TUBE_SIGMA * np.sqrt(v @ sigma[t] @ v), rel=1e-4)


@pytest.mark.parametrize(
    "options, named",
    [
        (["--solver", "full"], "--solver"),
        (["--sensor", "image"], "--sensor image"),
        (["--rigid", "--deforming"], "--deforming"),
    ],
)
def test_options_a_3d_run_does_not_take_are_refused_by_name(options, named, tmp_path, capsys) -> None:
    out = tmp_path / "o"
    assert main(["run", "block3d", *options, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"needle-plan: error: {named}:") and "\n" not in err
    assert not out.exists()  # refused before anything was written


def test_deforming_is_refused_for_a_2d_scene(tmp_path, capsys) -> None:
    assert main(["run", "small", "--deforming", "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.startswith("needle-plan: error: --deforming: only for 3-D scenes")


def test_demo_on_a_3d_scene_takes_its_small_defaults(monkeypatch) -> None:
    seen = []
    monkeypatch.setattr(cli, "_run_needle3", lambda scene, args: seen.append((scene, args)) or 0)
    assert main(["demo", "--scene", "block3d"]) == 0
    assert main(["demo", "--scene", "block3d", "--runs", "50", "--max-iterations", "100"]) == 0
    (scene, small), (_, given) = seen
    assert isinstance(scene, Scene3) and scene.name == "block3d"
    # The chosen plan certified to ±2 points, as in 2-D.
    assert (small.n_plans, small.runs, small.budget, small.certify) == (4, 300, 20.0, 0.02)
    # Given options stand; --max-iterations alone keeps the search free of a wall-time budget.
    assert (given.n_plans, given.runs, given.budget, given.max_iterations) == (4, 50, None, 100)


@pytest.mark.parametrize("options, deforming", [([], False), (["--rigid"], False), (["--deforming"], True)])
def test_a_3d_run_is_in_rigid_tissue_unless_deforming(options, deforming, tmp_path, monkeypatch) -> None:
    import needle_py.pipeline.workflow as workflow

    seen = []

    def stop(scene, planner, evaluation, *, deforming, refinement, executor):
        seen.append((planner, evaluation, deforming))
        raise KeyboardInterrupt  # the run stops here, before any planning

    monkeypatch.setattr(workflow, "plan_under_uncertainty3", stop)
    assert main(["run", "block3d", *options, "--n-plans", "2", "--runs", "7", "--out", str(tmp_path)]) == 130
    ((planner, evaluation, given),) = seen
    assert given is deforming
    assert (planner.n_plans, planner.aim_inside, evaluation.mc_runs) == (2, True, 7)
    assert evaluation.certify is None


def test_a_3d_runs_certify_switches_reach_its_evaluation(tmp_path, monkeypatch) -> None:
    import needle_py.pipeline.workflow as workflow

    seen = []

    def stop(scene, planner, evaluation, *, deforming, refinement, executor):
        seen.append(evaluation)
        raise KeyboardInterrupt

    monkeypatch.setattr(workflow, "plan_under_uncertainty3", stop)
    switches = [
        "--certify",
        "0.03",
        "--certify-runs",
        "600",
        "--certify-top",
        "2",
        "--choose-by",
        "certified_lower",
    ]
    assert main(["run", "block3d", *switches, "--seed", "4", "--out", str(tmp_path)]) == 130
    (evaluation,) = seen
    c = evaluation.certify
    assert (c.half_width, c.max_runs, evaluation.certify_top, evaluation.choose_by) == (
        0.03,
        600,
        2,
        "certified_lower",
    )
    assert c.seed == evaluation.seed
