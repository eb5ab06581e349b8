"""Writing a pipeline run to a directory: ``report.md``, ``result.json``, ``plans.npz`` and figures,
each written whole (temporary name, then rename)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ._io import write_text
from .montecarlo import MonteCarloResult
from .planning import save_plans
from .results import Candidate, PipelineResult

FIGURES = {
    "scene": "scene.png",
    "candidates": "candidates.png",
    "uncertainty": "uncertainty.png",
    "estimate_vs_mc": "estimate_vs_mc.png",
}


def validation_dict(mc: MonteCarloResult | None) -> dict[str, Any] | None:
    if mc is None:
        return None
    return {"success_rate": mc.success_rate, "interval": list(mc.interval), "n_runs": mc.n_runs,
            "counts": dict(mc.counts), "mode": mc.mode, "seed": mc.seed, "solver": mc.solver,
            "fallbacks": mc.fallbacks, "band": mc.band}


def candidate_dict(c: Candidate) -> dict[str, Any]:
    return {
        "index": c.index,
        "stages": c.plan.n_stages,
        "length_mm": float(c.plan.reduced[-1, 3]),
        "controls": np.round(c.plan.controls, 12).tolist(),
        "estimate": c.probability,
        "estimate_ms": 1e3 * c.estimate.time_s,
        "target_factor": c.estimate.target_factor,
        "boole": c.baselines.get("boole"),
        "lqgmp": c.baselines.get("lqgmp"),
        "linearisation_s": c.linearisation_s,
        "validation": validation_dict(c.validation),
    }


def result_dict(result: PipelineResult) -> dict[str, Any]:
    consistent, message = result.ranking()
    p = result.planning
    return {
        "format": {"name": "needle_py.result", "version": 1},
        "scene": {"name": result.scene.name, "fingerprint": result.scene.fingerprint()},
        "settings": dict(result.settings),
        "timings_s": dict(result.timings),
        "planning": {"status": p.status, "message": p.message, "plans": len(p.plans), "tree_size": p.tree_size,
                     "iterations": p.iterations, "time_to_first_s": p.time_to_first},
        "candidates": [candidate_dict(c) for c in result.candidates],
        "chosen": result.chosen,
        "ranking": {"consistent": consistent, "message": message},
    }


def save_experiment_report(out: Path, title: str, lines: list[str], data: dict[str, Any]) -> Path:
    """An experiment's ``result.json`` and ``report.md`` (a title and its lines) in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "result.json", data)
    write_text(out / "report.md", "\n".join([f"# {title}", "", *lines]) + "\n")
    return out / "report.md"


def write_json(path: Path, data: Any) -> None:
    write_text(path, json.dumps(data, indent=1, allow_nan=False) + "\n")


def _fmt_interval(mc: MonteCarloResult | None) -> str:
    if mc is None:
        return "—"
    return f"{mc.success_rate:.3f} [{mc.interval[0]:.3f}, {mc.interval[1]:.3f}]"


def report_markdown(result: PipelineResult, files: dict[str, Path]) -> str:
    s, t = result.settings, result.timings
    consistent, message = result.ranking()
    lines = [
        f"# needle_py: plan under uncertainty on scene `{result.scene.name}`",
        "",
        f"Scene fingerprint `{result.scene.fingerprint()[:16]}`; {len(result.simulator.nodes)} mesh nodes. "
        f"Seed {s['seed']}; noise model `{s['noise_model']}`, `{s['sensor']}` sensor"
        f"{'; planned in rigid tissue (baseline)' if s['rigid_planning'] else ''}"
        f"{'; candidates refined' if s.get('refined') else ''}.",
        "",
        "## What was run",
        "",
        f"1. RRT through the deforming tissue: {result.planning.message} "
        f"({result.planning.tree_size} nodes, {result.planning.iterations} expansions).",
        "2. Each candidate linearised by finite differences, given an LQG controller and its "
        "probability of success estimated with truncated Gaussians (Boole and LQG-MP as baselines).",
        f"3. The {s['validate_top']} best-estimated candidates validated by {s['mc_runs']} closed-loop "
        f"Monte-Carlo runs each (`{s['mc_mode']}` tissue parameters)." if s["mc_runs"] else "3. No validation.",
        "",
        "## Timings",
        "",
        "| phase | s |",
        "|---|---:|",
        *[f"| {k} | {v:.2f} |" for k, v in t.items()],
        "",
        "## Candidates",
        "",
        "| # | stages | length mm | estimate | ms | Boole | LQG-MP | Monte Carlo [95%] |",
        "|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for c in sorted(result.candidates, key=lambda c: -c.probability):
        mark = " **(chosen)**" if c.index == result.chosen else ""
        lines.append(
            f"| {c.index}{mark} | {c.plan.n_stages} | {c.plan.reduced[-1, 3]:.1f} | {c.probability:.3f} | "
            f"{1e3 * c.estimate.time_s:.1f} | {c.baselines.get('boole', math.nan):.3f} | "
            f"{c.baselines.get('lqgmp', math.nan):.3f} | {_fmt_interval(c.validation)} |")
    lines += ["", "## Chosen plan", ""]
    best = result.best
    if best is None:
        lines.append("No plan reached the target.")
    else:
        lines.append(f"Candidate #{best.index}: {best.plan.n_stages} stages, estimated probability of success "
                     f"{best.probability:.3f}, validated {_fmt_interval(best.validation)}.")
        if best.validation is not None:
            k = best.validation.counts
            lines.append(f"Outcomes over {best.validation.n_runs} runs: {k['success']} success, {k['collided']} "
                         f"collided, {k['exited']} left the tissue, {k['missed']} missed the target.")
        lines += ["", f"Ranking: {message}." if consistent else f"**Ranking: {message}.**"]
    if files:
        lines += ["", "## Files", "", *[f"- `{p.name}`" for p in files.values()], "- `result.json`"]
    for key, title in (("scene", "Deformed tissue at the end of the chosen plan"),
                       ("candidates", "Candidates coloured by estimated probability"),
                       ("uncertainty", "Chosen plan: 2σ tip ellipses and Monte-Carlo trajectories"),
                       ("estimate_vs_mc", "Estimate versus Monte Carlo")):
        if key in files:
            lines += ["", f"### {title}", "", f"![{title}]({files[key].name})"]
    return "\n".join(lines) + "\n"


def save_figures(result: PipelineResult, out: Path) -> dict[str, Path]:
    from . import plots

    sim, best = result.simulator, result.best
    files: dict[str, Path] = {}
    if best is None:
        return files
    final = sim.rollout(sim.initial_state(), best.plan.controls)[-1]
    files["scene"] = plots.save_deformed_figure(out / FIGURES["scene"], sim, final,
                                                title=f"{result.scene.name}: end of plan #{best.index}")
    files["candidates"] = plots.save_candidates_figure(
        out / FIGURES["candidates"], sim, [c.plan.path for c in result.candidates],
        [c.probability for c in result.candidates], chosen=result.chosen)
    tip_covs = best.controller.apriori().cov[:, :2, :2]
    traj = best.validation.trajectories if best.validation is not None else None
    files["uncertainty"] = plots.save_uncertainty_figure(
        out / FIGURES["uncertainty"], sim, best.plan.path, tip_covs,
        trajectories=traj if traj is not None and len(traj) else None,
        title=f"plan #{best.index}: estimate {best.probability:.3f}")
    validated = [c for c in result.candidates if c.validation is not None]
    if validated:
        files["estimate_vs_mc"] = plots.save_estimate_vs_mc_figure(
            out / FIGURES["estimate_vs_mc"],
            [c.validation.success_rate for c in validated],
            [c.validation.interval for c in validated],
            {"truncated": [c.probability for c in validated],
             "boole": [c.baselines["boole"] for c in validated],
             "lqgmp": [c.baselines["lqgmp"] for c in validated]},
            chosen=next(i for i, c in enumerate(validated) if c.index == result.chosen)
            if any(c.index == result.chosen for c in validated) else None)
    return files


def save_pipeline_result(result: PipelineResult, out: str | Path, figures: bool = True) -> dict[str, Path]:
    """Write the run into ``out`` (created if needed); returns the files by role."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    if result.candidates:
        files["plans"] = save_plans(out / "plans.npz", [c.plan for c in result.candidates], result.scene)
    if figures:
        files.update(save_figures(result, out))
    data = result_dict(result)
    data["files"] = {k: p.name for k, p in files.items()}
    data["files"]["report"] = "report.md"
    write_json(out / "result.json", data)
    files["result"] = out / "result.json"
    write_text(out / "report.md", report_markdown(result, {k: v for k, v in files.items() if k != "result"}))
    files["report"] = out / "report.md"
    return files


