"""The method on every case of a Med-RAD directory (``needle-plan experiment medrad --data DIR``).

For each case folder under the directory and each (target, start) pair it holds: the scene
(:meth:`~needle_py.tissue.scene3.Scene3.from_medrad` with its defaults), the tissue meshed and
factorised, candidates from the 3-D RRT in rigid tissue, then for each sensor every candidate
linearised and estimated in the deforming tissue and the best ``top`` validated there by closed-loop
Monte Carlo; the estimator's error over them; and the plan the rigid-tissue model would choose (its
own linearisation and estimate), validated in the deforming tissue with the deforming model's
controller, so that the two choices differ only in the model that chose. A pair that fails (a mesh
refused, no plan found) is recorded with its reason and the run goes on.
"""

from __future__ import annotations

import os
import time
import traceback
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._util.choices import check_choice
from .._util.progress import progress_bar
from ..output.plots import save_estimate_vs_mc_figure, save_success_by_scene_figure
from ..output.report import save_experiment_report, validation_dict
from ..pipeline.settings import EvaluationSettings
from ..pipeline.workflow import evaluate_plans
from ..planning.planner import Plan, PlannerSettings
from ..planning.planner3 import plan_candidates3
from ..systems.needle3 import SENSORS_3D, NeedleSystem3
from ..tissue.scene3 import MEDRAD_ORGANS, Scene3, read_medrad_case
from ..tissue.simulator import Simulator3
from ..validation.montecarlo import monte_carlo


def medrad_cases(data: str | Path) -> list[Path]:
    """The case folders under ``data`` (``data`` itself if it is one): folders with an organ mask
    (:data:`~needle_py.tissue.scene3.MEDRAD_ORGANS`) and a ``target*.txt``, sorted by path."""
    root = Path(data)
    if not root.is_dir():
        raise ValueError(f"data: not a directory: {root}")

    def is_case(d: Path) -> bool:
        names = [p.name for p in d.iterdir() if p.is_file()]
        organ = any(n.removesuffix(".gz").removesuffix(".nii") in MEDRAD_ORGANS for n in names)
        return organ and any(n.startswith("target") and n.endswith(".txt") for n in names)

    folders, seen = [], set()
    for top, dirs, _ in os.walk(root, followlinks=True):  # a checkout linked in is read too
        real = os.path.realpath(top)
        if real in seen:  # a link back up the tree
            dirs.clear()
            continue
        seen.add(real)
        folders.append(Path(top))
    cases = sorted(d for d in folders if is_case(d))
    if not cases:
        raise ValueError(
            f"data: no Med-RAD case under {root} (a case folder holds an organ mask "
            f"({', '.join(MEDRAD_ORGANS)}) and target*.txt)"
        )
    return cases


@dataclass(frozen=True)
class MedradRun:
    """The sizes of a run: candidates, Monte-Carlo runs per validated plan, the planner's wall-time
    budget (s) and tree size, how many best-estimated plans are validated, the sensors, the seed
    (``seed`` plans, ``seed + 1`` validates)."""

    n_plans: int = 10
    runs: int = 2000
    budget: float | None = 30.0
    top: int = 3
    max_iterations: int | None = None
    sensors: tuple[str, ...] = SENSORS_3D
    seed: int = 0
    progress: bool = False
    executor: Executor | None = None

    def __post_init__(self) -> None:
        for name in ("n_plans", "runs", "top"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name}: must be an int >= 1, got {getattr(self, name)!r}")
        if self.budget is not None and not self.budget > 0:
            raise ValueError(f"budget: must be a number of seconds > 0, got {self.budget!r}")
        if self.max_iterations is not None and self.max_iterations < 1:
            raise ValueError(f"max_iterations: must be >= 1, got {self.max_iterations!r}")
        if not self.sensors or len(set(self.sensors)) != len(self.sensors):
            raise ValueError(f"sensors: expected distinct sensors of tissue, world, got {self.sensors!r}")
        for s in self.sensors:
            check_choice("sensors", s, SENSORS_3D)


def _pair(case: Path, data: Path, target: int, start: int, run: MedradRun) -> dict[str, Any]:
    """One (target, start) pair of a case, end to end; raises what a stage raises."""
    record: dict[str, Any] = {"case": str(case.relative_to(data)) if case != data else case.name}
    record.update({"target": target, "start": start})
    t0 = time.perf_counter()
    scene = Scene3.from_medrad(case, target=target, start=start)
    elastic = Simulator3(scene)
    rigid = Simulator3(scene, rigid=True)
    record.update(
        {
            "tetrahedra": len(elastic.tetrahedra),
            "nodes": len(elastic.nodes),
            "dofs": 3 * len(elastic.nodes) - len(elastic.fixed_dofs),
            "mesh_s": time.perf_counter() - t0,
        }
    )
    t1 = time.perf_counter()
    settings = PlannerSettings(
        n_plans=run.n_plans,
        time_budget_s=run.budget,
        max_iterations=run.max_iterations,
        aim_inside=False,
        max_tree_iterations=1000,
    )
    found = plan_candidates3(scene, settings, seed=run.seed, simulator=rigid, rigid=True)
    record.update({"candidates": len(found.plans), "planning_s": time.perf_counter() - t1})
    if not found.plans:
        raise ValueError(f"no plan found ({found.message})")
    deforming, kinematic = NeedleSystem3(elastic), NeedleSystem3(rigid)
    in_tissue = [Plan.from_controls(deforming, p.controls) for p in found.plans]
    in_rigid = [Plan.from_controls(kinematic, p.controls) for p in found.plans]
    record["sensors"] = {}
    for sensor in run.sensors:
        t2 = time.perf_counter()
        evaluation = EvaluationSettings(
            mc_runs=run.runs, validate_top=run.top, seed=run.seed + 1, sensor=sensor
        )
        aware = evaluate_plans(deforming, in_tissue, evaluation, executor=run.executor)
        model = evaluate_plans(kinematic, in_rigid, EvaluationSettings(mc_runs=0, sensor=sensor))
        validated = [c for c in aware.candidates if c.validation is not None]
        errors = [c.probability - c.validation.success_rate for c in validated if c.validation]
        assert aware.chosen is not None and model.chosen is not None  # there are candidates
        pick = aware.candidates[model.chosen]
        rigid_validation = pick.validation or monte_carlo(
            deforming, pick.plan, pick.controller, run.runs, run.seed + 1, executor=run.executor
        )
        best = aware.candidates[aware.chosen]
        record["sensors"][sensor] = {
            "chosen": aware.chosen,
            "estimate": best.probability,
            "validation": validation_dict(best.validation, needle=False),
            "validated": [
                {
                    "plan": c.index,
                    "estimate": c.probability,
                    "boole": c.baselines["boole"],
                    "lqgmp": c.baselines["lqgmp"],
                    "success_rate": c.validation.success_rate,
                    "interval": list(c.validation.interval),
                    "counts": dict(c.validation.counts),
                }
                for c in validated
                if c.validation is not None
            ],
            "mae": float(np.mean(np.abs(errors))),
            "bias": float(np.mean(errors)),
            "rigid_model": {
                "chosen": model.chosen,
                "estimate": model.candidates[model.chosen].probability,
                "validation": validation_dict(rigid_validation, needle=False),
            },
            "timings": {**{k: float(v) for k, v in aware.timings.items()}, "wall": time.perf_counter() - t2},
        }
    record["total_s"] = time.perf_counter() - t0
    return record


def _rate(v: dict[str, Any] | None) -> str:
    if v is None:
        return "—"
    return f"{v['success_rate']:.3f} [{v['interval'][0]:.3f}, {v['interval'][1]:.3f}]"


def _comparison(aware: dict[str, Any], rigid: dict[str, Any]) -> str:
    """Which choice did better in the deforming tissue, when the intervals say so."""
    if aware["chosen"] == rigid["chosen"]:
        return "same plan"
    a, r = aware["validation"], rigid["validation"]
    if a["interval"][0] > r["interval"][1]:
        return "deformation-aware better"
    if r["interval"][0] > a["interval"][1]:
        return "rigid better"
    return "within the intervals"


def _report_lines(data: Path, run: MedradRun, records: list[dict[str, Any]], wall: float) -> list[str]:
    budget = "no wall-time limit" if run.budget is None else f"budget {run.budget:g} s"
    if run.max_iterations is not None:
        budget += f", {run.max_iterations} iterations"
    lines = [
        f"Data `{data}`; per (target, start) pair: {run.n_plans} candidates from the 3-D RRT in rigid tissue "
        f"(seed {run.seed}, {budget}), each linearised and estimated in the deforming tissue, "
        f"the best {run.top} validated there by {run.runs} closed-loop runs (seed {run.seed + 1}, persistent "
        "parameters); the rigid-tissue model's choice (its own linearisation and estimate) validated in the "
        "deforming tissue with the deforming model's controller. Rates with 95% intervals; MAE over the "
        f"validated plans, points. Wall time {wall:.0f} s.",
        "",
        "## Cases",
        "",
        "| case | target, start | tets | nodes | mesh s | candidates | planning s | total s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        if r.get("failed"):
            continue
        lines.append(
            f"| {r['case']} | {r['target']}, {r['start']} | {r['tetrahedra']:,} | {r['nodes']:,} | "
            f"{r['mesh_s']:.1f} | {r['candidates']} | {r['planning_s']:.1f} | {r['total_s']:.0f} |"
        )
    lines += [
        "",
        "## Chosen plans, estimator error, deformation-aware against rigid-tissue choice",
        "",
        "| case | target, start | sensor | chosen | estimate | Monte Carlo [95%] | MAE | bias | rigid model's "
        "choice | its Monte Carlo in deforming tissue | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        for sensor, s in r.get("sensors", {}).items():
            g = s["rigid_model"]
            lines.append(
                f"| {r['case']} | {r['target']}, {r['start']} | {sensor} | #{s['chosen']} | {s['estimate']:.3f} | "
                f"{_rate(s['validation'])} | {100 * s['mae']:.1f} | {100 * s['bias']:+.1f} | #{g['chosen']} | "
                f"{_rate(g['validation'])} | {_comparison(s, g)} |"
            )
    failed = [r for r in records if r.get("failed")]
    lines += ["", "## Failed", ""]
    lines += [
        f"- {r['case']}"
        + ("" if r["target"] is None else f" (target {r['target']}, start {r['start']})")
        + f": {r['reason']}"
        for r in failed
    ] or ["None."]
    return lines


def _figures(out: Path, run: MedradRun, records: list[dict[str, Any]]) -> None:
    """``success.png`` (each pair's chosen plan and the rigid model's choice, validated in the
    deforming tissue, a panel per sensor) and ``estimate_vs_mc.png`` (every validated plan)."""
    done = [r for r in records if r.get("sensors")]
    if not done:
        return
    labels = [f"{r['case']} t{r['target']} s{r['start']}" for r in done]

    def entry(v: dict[str, Any] | None) -> tuple[float, float, float] | None:
        return None if v is None else (v["success_rate"], *v["interval"])

    series: dict[str, list[Any]] = {}
    panels: dict[str, list[str]] = {}
    for sensor in run.sensors:
        aware, rigid = f"deformation-aware, {sensor}", f"rigid model's choice, {sensor}"
        series[aware] = [entry(r["sensors"][sensor]["validation"]) for r in done]
        series[rigid] = [entry(r["sensors"][sensor]["rigid_model"]["validation"]) for r in done]
        panels[f"{sensor} sensor"] = [aware, rigid]
    save_success_by_scene_figure(
        out / "success.png", labels, series, "Chosen plans in the deforming tissue (Monte Carlo, 95%)", panels
    )
    validated = [v for r in done for s in r["sensors"].values() for v in s["validated"]]
    save_estimate_vs_mc_figure(
        out / "estimate_vs_mc.png",
        [v["success_rate"] for v in validated],
        [v["interval"] for v in validated],
        {
            m: [v[key] for v in validated]
            for m, key in (("truncated", "estimate"), ("boole", "boole"), ("lqgmp", "lqgmp"))
        },
        title="Med-RAD: validated plans, every case and sensor",
    )


def _save(out: Path, data: Path, run: MedradRun, records: list[dict[str, Any]], wall: float) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    _figures(out, run, records)
    return save_experiment_report(
        out,
        "Med-RAD: the method on every case",
        _report_lines(data, run, records, wall),
        {
            "experiment": "medrad",
            "data": str(data),
            "settings": {
                "n_plans": run.n_plans,
                "runs": run.runs,
                "budget": run.budget,
                "max_iterations": run.max_iterations,
                "top": run.top,
                "sensors": list(run.sensors),
                "seed": run.seed,
            },
            "records": records,
            "wall_s": wall,
        },
    )


def medrad(out: Path, data: str | Path, run: MedradRun | None = None) -> Path:
    """Run every (target, start) pair of every case under ``data`` (module docs) into ``out``:
    ``report.md``, ``result.json`` (one record per pair, a failed pair with its reason) and the
    figures ``success.png`` and ``estimate_vs_mc.png``, written again after each pair so that a long
    run's finished pairs are kept. Returns the report's path."""
    run = MedradRun() if run is None else run
    data = Path(data)
    records: list[dict[str, Any]] = []

    def failed(case: Path, i: int | None, j: int | None, err: BaseException) -> None:
        records.append(
            {
                "case": str(case.relative_to(data)) if case != data else case.name,
                "target": i,
                "start": j,
                "failed": True,
                "reason": f"{type(err).__name__}: {err}",
                "where": traceback.format_exception(err)[-2].strip(),
            }
        )

    pairs: list[tuple[Path, int, int]] = []
    for case in medrad_cases(data):
        try:
            pairs += [(case, i, j) for i, j in read_medrad_case(case).pairs()]
        except ValueError as err:  # a folder that looks like a case but does not read as one
            failed(case, None, None, err)
    t0 = time.perf_counter()
    report = _save(out, data, run, records, 0.0)
    with progress_bar(len(pairs), "Med-RAD pairs", "pair", run.progress) as bar:
        for case, i, j in pairs:
            try:
                records.append(_pair(case, data, i, j, run))
            except (ValueError, RuntimeError, MemoryError) as err:
                failed(case, i, j, err)
            report = _save(out, data, run, records, time.perf_counter() - t0)
            bar.update(1)
    return report
