"""Writing a pipeline run to a directory: ``report.md``, ``result.json``, ``plans.npz`` and figures,
each written whole (temporary name, then rename).

A run of a :class:`~needle_py.contract.System` (model §12) writes the same files without the needle's
fields and figures: ``estimate_vs_mc.png``, and ``scene.png`` when the system's class has a figure
registered with :func:`register_system_figure` (the manipulation scenario's is
:func:`needle_py.output.plots.save_manipulation_figure`): the final state of the chosen plan with its path.
A 3-D needle run (:class:`~needle_py.systems.needle3.NeedleSystem3`) also draws ``candidates.png`` and
``uncertainty.png`` in orthogonal views and a 3-D view, and writes the chosen plan with its uncertainty
tube (``chosen_tube.vtu``) and as a 3D Slicer markups curve (``chosen.mrk.json``), :data:`FILES3`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shlex
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._util.files import write_text
from ..certification.certify import CertificationResult
from ..pipeline.results import Candidate, PipelineResult
from ..planning.planner import PLANS_FORMAT, Plan, save_plans, write_plans
from ..systems.manipulation import ManipulationSimulator
from ..systems.needle3 import NeedleSystem3
from ..tissue.scene import Scene
from ..tissue.simulator import SMALL_DISPLACEMENT_LIMIT, Simulator
from ..validation.montecarlo import MonteCarloResult

FIGURES = {
    "scene": "scene.png",
    "candidates": "candidates.png",
    "uncertainty": "uncertainty.png",
    "estimate_vs_mc": "estimate_vs_mc.png",
}

#: What a 3-D needle run (:class:`~needle_py.systems.needle3.NeedleSystem3`) writes besides: the chosen
#: plan's tip path with its uncertainty tube (:func:`~needle_py.output.vtk.write_tube_vtk`, ParaView
#: and 3D Slicer) and the path as a 3D Slicer markups curve (RAS mm).
FILES3 = {"tube": "chosen_tube.vtu", "curve": "chosen.mrk.json"}
#: The tube's size in standard deviations, in the VTK file and the uncertainty figure.
TUBE_SIGMA = 2.0

#: Every file :func:`save_pipeline_result` may write into its directory.
PIPELINE_FILES = ("plans.npz", *FIGURES.values(), *FILES3.values(), "result.json", "report.md")


def check_output_names(out: str | Path, names: Sequence[str] = PIPELINE_FILES) -> None:
    """No file a run writes into ``out`` exists there as a directory: checked before the first file is
    written (a run found it at the end, after six of seven files). ValueError naming the path."""
    for name in names:
        if (Path(out) / name).is_dir():
            raise ValueError(f"{Path(out) / name}: is a directory where the run writes a file; move it away")


#: ``save(path, system, state, title=..., path_states=...) -> Path``: a figure of a system's state.
SystemFigure = Callable[..., Path]
_SYSTEM_FIGURES: dict[type, SystemFigure] = {}


def register_system_figure(system_type: type, save: SystemFigure) -> None:
    """Draw ``scene.png`` of a run of ``system_type`` (or a subclass) with ``save(path, system,
    state, title=str, path_states=list of states) -> Path``: the chosen plan's final state and its
    states on the way. The manipulation scenario's figure is built in."""
    if not isinstance(system_type, type) or not callable(save):
        raise ValueError("register_system_figure: expected a class and a callable")
    _SYSTEM_FIGURES[system_type] = save


def system_figure(system: Any) -> SystemFigure | None:
    """The figure registered for ``system``'s class or its nearest base, else None."""
    from . import plots  # matplotlib, only when drawing

    figures = {
        ManipulationSimulator: plots.save_manipulation_figure,
        NeedleSystem3: plots.save_needle_system3_figure,
        **_SYSTEM_FIGURES,
    }
    return next((figures[c] for c in type(system).__mro__ if c in figures), None)


def validation_dict(mc: MonteCarloResult | None, needle: bool = True) -> dict[str, Any] | None:
    if mc is None:
        return None
    return {
        "success_rate": mc.success_rate,
        "interval": list(mc.interval),
        "n_runs": mc.n_runs,
        "counts": dict(mc.counts),
        "mode": mc.mode,
        "seed": mc.seed,
        "solver": mc.solver if needle else None,
        "fallbacks": mc.fallbacks if needle else None,
        "band": mc.band if needle else None,
    }


def certificate_dict(cert: CertificationResult | None) -> dict[str, Any] | None:
    """A certificate as ``result.json`` records it (:data:`~needle_py.pipeline.results.CANDIDATE_FIELDS`)."""
    if cert is None:
        return None
    return {
        "estimate": cert.estimate,
        "interval": list(cert.interval),
        "standard_error": cert.standard_error,
        "runs": cert.runs,
        "batches": cert.batches,
        "ended": cert.ended,
        "method": cert.method,
        "variance_reduction": cert.variance_reduction,
        "variance_reduction_note": cert.variance_reduction_note,
        "linear_samples": cert.linear_samples,
        "failure_bound": cert.failure_bound,
        "effective_sample_size": cert.effective_sample_size,
        "control_mean": cert.control_mean,
        "confidence": cert.confidence,
        "statement": cert.statement(),
        "settings": dataclasses.asdict(cert.settings),
    }


def certificate_line(cert: CertificationResult) -> str:
    """The certificate in words: "success ≥ p at 95%", the interval, the runs and how it ended."""
    s = cert.settings
    asked = (
        f"±{s.half_width:g}"
        if s.half_width is not None
        else f"±{s.relative_width:g} of the failure probability"
    )
    exact = (
        f" by the exact bound of {int((~cert.success).sum())} failing runs"
        if cert.failure_bound is not None
        else ""
    )
    reached = (
        f"the requested half-width {asked} reached{exact}"
        if cert.ended == "reached"
        else f"**the run budget ({s.max_runs}) ran out before the requested half-width {asked}**"
    )
    # The interval, not the estimate: unbiased, the estimate may leave [0, 1] (the interval is clipped).
    return (
        f"Certified: {cert.statement()} (interval [{cert.interval[0]:.3f}, {cert.interval[1]:.3f}], "
        f"{cert.runs} simulator runs, `{cert.method}`; {reached})."
    )


def choice_line(result: PipelineResult) -> str:
    """Which rule chose the plan."""
    if result.settings.get("choose_by") != "certified_lower":
        return "Chosen by the highest estimated probability of success."
    bounds = sorted(
        ((c.certificate.lower, c.index) for c in result.candidates if c.certificate is not None), reverse=True
    )
    listed = ", ".join(f"#{i} ≥ {lower:.3f}" for lower, i in bounds)
    return (
        f"Chosen by the highest certified lower bound among the {len(bounds)} certified candidates "
        f"({listed})."
    )


def candidate_dict(c: Candidate, needle: bool = True) -> dict[str, Any]:
    return {
        "index": c.index,
        "stages": c.plan.n_stages,
        "length_mm": float(c.plan.reduced[-1, 3]) if needle else None,
        "controls": np.round(c.plan.controls, 12).tolist(),
        "estimate": c.probability,
        "estimate_ms": 1e3 * c.estimate.time_s,
        "target_factor": c.estimate.target_factor,
        "boole": c.baselines.get("boole"),
        "lqgmp": c.baselines.get("lqgmp"),
        "linearisation_s": c.linearisation_s,
        "validation": validation_dict(c.validation, needle),
        "certificate": certificate_dict(c.certificate),
    }


def result_dict(result: PipelineResult) -> dict[str, Any]:
    consistent, message = result.ranking()
    p = result.planning
    name, fingerprint = result.scene_identity()
    scene: dict[str, Any] = {"name": name, "fingerprint": fingerprint}
    if result.needle:
        scene["definition"] = _needle_scene(result).to_dict()
    return {
        "format": {"name": "needle_py.result", "version": 1},
        "scene": scene,
        "system": type(result.simulator).__name__,
        "provenance": dict(result.provenance),
        "settings": dict(result.settings),
        "timings_s": dict(result.timings),
        "planning": {
            "status": p.status,
            "message": p.message,
            "plans": len(p.plans),
            "tree_size": p.tree_size,
            "iterations": p.iterations,
            "time_to_first_s": p.time_to_first,
        },
        "candidates": [candidate_dict(c, result.needle) for c in result.candidates],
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


def _needle_scene(result: PipelineResult) -> Scene:
    """The Scene of a needle run."""
    if not isinstance(result.scene, Scene):
        raise ValueError(f"result.scene: a needle run's is its Scene, got {type(result.scene).__name__}")
    return result.scene


def _provenance_lines(result: PipelineResult) -> list[str]:
    """The report's provenance section: version, commit, command line and the complete settings."""
    p = result.provenance
    command = p.get("command")
    return [
        "## Provenance",
        "",
        f"needle_py {p.get('version')}, "
        + (f"commit `{p['commit']}`" if p.get("commit") else "not from a git checkout")
        + f", Python {p.get('python')}.",
        f"Command: `{shlex.join(command)}`." if command else "Run from Python (no command line).",
        *(
            ["Repeat it: `needle-plan run --config DIR/result.json` (the result.json beside this report)."]
            if result.needle
            else []
        ),
        "",
        "Settings (as in `result.json`):",
        "",
        "```json",
        json.dumps(result.settings, indent=1, allow_nan=False),
        "```",
    ]


def report_markdown(result: PipelineResult, files: dict[str, Path]) -> str:
    s, t = result.settings, result.timings
    consistent, message = result.ranking()
    sim = result.simulator
    needle = result.needle
    name, fingerprint = result.scene_identity()
    if isinstance(sim, Simulator):
        if fingerprint is None:
            raise ValueError("result.scene: a needle run's Scene is missing")
        intro = (
            f"Scene fingerprint `{fingerprint[:16]}`; {len(sim.nodes)} mesh nodes. "
            f"Seed {s['seed']}; noise model `{s['noise_model']}`, `{s['sensor']}` sensor"
            f"{'; planned in rigid tissue (baseline)' if s['rigid_planning'] else ''}"
            f"{'; candidates refined' if s.get('refined') else ''}."
        )
        planned = (
            f"1. RRT through the deforming tissue: {result.planning.message} "
            f"({result.planning.tree_size} nodes, {result.planning.iterations} expansions)."
        )
    else:
        system = sim
        intro = (
            f"System `{type(system).__name__}`"
            f"{f', scene fingerprint `{fingerprint[:16]}`' if fingerprint else ''}: "
            f"{len(system.state_names)} reduced states, {len(system.control_names)} controls. "
            f"Seed {s['seed']}; noise model `{s['noise_model']}`, `{s['sensor']}` sensor"
            + (f"; estimated and validated in {s['tissue']} tissue" if s.get("tissue") else "")
            + ("; candidates refined (chance-constrained SCP)." if s.get("refined") else ".")
        )
        planned = (
            f"1. {s.get('planned_by') or 'RRT over the system contract (`plan_system`)'}: {result.planning.message} "
            f"({result.planning.tree_size} nodes, {result.planning.iterations} expansions)."
        )
    lines = [
        f"# needle_py: plan under uncertainty on {'scene' if needle else 'system'} `{name}`",
        "",
        intro,
        "",
        "## What was run",
        "",
        planned,
        "2. Each candidate linearised by finite differences, given an LQG controller and its "
        "probability of success estimated with truncated Gaussians (Boole and LQG-MP as baselines).",
        _validation_line(result, needle),
        *_certification_lines(result),
        "",
        "## Timings",
        "",
        "| phase | s |",
        "|---|---:|",
        *[f"| {k} | {v:.2f} |" for k, v in t.items()],
        "",
        "## Candidates",
        "",
    ]
    if not result.candidates:
        lines.append(f"None: {result.planning.message}.")
    else:
        lines += [
            "| # | stages | length mm | estimate | ms | Boole | LQG-MP | Monte Carlo [95%] |"
            if needle
            else "| # | stages | estimate | ms | Boole | LQG-MP | Monte Carlo [95%] |",
            "|---:|---:|---:|---:|---:|---:|---:|---|" if needle else "|---:|---:|---:|---:|---:|---:|---|",
        ]
    for c in sorted(result.candidates, key=lambda c: -c.probability):
        mark = " **(chosen)**" if c.index == result.chosen else ""
        length = f" {c.plan.reduced[-1, 3]:.1f} |" if needle else ""
        lines.append(
            f"| {c.index}{mark} | {c.plan.n_stages} |{length} {c.probability:.3f} | "
            f"{1e3 * c.estimate.time_s:.1f} | {c.baselines.get('boole', math.nan):.3f} | "
            f"{c.baselines.get('lqgmp', math.nan):.3f} | {_fmt_interval(c.validation)} |"
        )
    lines += ["", "## Chosen plan", ""]
    best = result.best
    if best is None:
        lines.append(
            f"No plan reached the {'target' if needle else 'goal'}: {result.planning.message}; nothing was validated."
        )
    else:
        lines.append(
            f"Candidate #{best.index}: {best.plan.n_stages} stages, estimated probability of success "
            f"{best.probability:.3f}, validated {_fmt_interval(best.validation)}."
        )
        if best.certificate is not None:
            lines.append(certificate_line(best.certificate))
        lines.append(choice_line(result))
        in_tissue = needle or isinstance(sim, NeedleSystem3)
        if best.validation is not None:
            k = best.validation.counts
            lines.append(
                f"Outcomes over {best.validation.n_runs} runs: {k['success']} success, {k['collided']} "
                f"collided, {k['exited']} {'left the tissue' if in_tissue else 'left the workspace'}, "
                f"{k['missed']} missed the {'target' if in_tissue else 'goal'}."
            )
        if isinstance(sim, Simulator) and not s["rigid_planning"] and best.plan.states:
            moved = sim.displacement_fraction(best.plan.states[-1])
            lines.append(
                f"Largest tissue displacement at its end: {moved:.0%} of the tissue's smaller side "
                f"(the small-strain model's range ends near {SMALL_DISPLACEMENT_LIMIT:.0%})"
                f"{'.' if moved <= SMALL_DISPLACEMENT_LIMIT else ': **beyond it, the estimates are unreliable**.'}"
            )
        if not isinstance(sim, Simulator):
            lines += [
                "",
                "Controls ("
                + ", ".join(sim.control_names)
                + ") per stage: "
                + "; ".join("(" + ", ".join(f"{v:.3f}" for v in u) + ")" for u in best.plan.controls)
                + ".",
            ]
        lines += ["", f"Ranking: {message}." if consistent else f"**Ranking: {message}.**"]
    lines += ["", *_provenance_lines(result)]
    lines += _files_lines(files)
    for key, title in (
        ("scene", "Deformed tissue at the end of the chosen plan" if needle else "End of the chosen plan"),
        ("candidates", "Candidates coloured by estimated probability"),
        ("uncertainty", f"Chosen plan: {TUBE_SIGMA:g}σ tip ellipses and Monte-Carlo trajectories"),
        ("estimate_vs_mc", "Estimate versus Monte Carlo"),
    ):
        if key in files:
            lines += ["", f"### {title}", "", f"![{title}]({files[key].name})"]
    return "\n".join(lines) + "\n"


def _files_lines(files: dict[str, Path]) -> list[str]:
    """The report's list of the files written, with what the 3-D tube holds."""
    if not files:
        return []
    lines = ["", "## Files", "", *[f"- `{p.name}`" for p in files.values()], "- `result.json`"]
    if "tube" in files:
        lines += [
            "",
            f"`{files['tube'].name}` (ParaView, 3D Slicer) holds the chosen plan's tip path and its "
            f"uncertainty tube: at each stage the {TUBE_SIGMA:g}σ ellipse of the tip's a-priori marginal "
            "in the plane normal to the path.",
        ]
    return lines


def _certification_lines(result: PipelineResult) -> list[str]:
    """Step 4 of "What was run", when certificates were asked for."""
    s = result.settings
    if not s.get("certify"):
        return []
    n = sum(c.certificate is not None for c in result.candidates)
    return [
        f"4. The {n} best-estimated candidate{'s' if n != 1 else ''} certified by simulator runs on "
        f"chosen draws (`{s['certify']['method']}`), until the {100 * s['certify']['confidence']:g}% "
        "interval reached the requested width or the run budget ran out."
    ]


def _validation_line(result: PipelineResult, needle: bool) -> str:
    """Step 3 of "What was run": how many candidates were validated, said plainly when none was."""
    s, n = result.settings, len(result.validated)
    if not s["mc_runs"]:
        return "3. No validation (no Monte-Carlo runs asked for)."
    if n == 0:
        return f"3. **No plan was validated**: {result.planning.message}."
    by_estimate = sorted(result.candidates, key=lambda c: (-c.probability, c.index))
    validated = {c.index for c in result.validated}
    if validated == {c.index for c in by_estimate[:n]}:
        which = f"The {n} best-estimated candidate{'s' if n > 1 else ''}"
    else:  # the lower-bound rule chose a plan the estimate ranks lower: it is validated first
        others = n - 1
        which = f"The chosen candidate (#{result.chosen}, by its certified lower bound)" + (
            f" and the {others} best-estimated other{'s' if others > 1 else ''}" if others else ""
        )
    return (
        f"3. {which} validated by {s['mc_runs']} closed-loop "
        f"Monte-Carlo runs each (`{s['mc_mode']}` {'tissue ' if needle else ''}parameters)."
    )


def save_figures(result: PipelineResult, out: Path) -> dict[str, Path]:
    from . import plots

    sim, best = result.simulator, result.best
    files: dict[str, Path] = {}
    if best is None:
        return files
    if isinstance(sim, Simulator):
        final = sim.rollout(sim.initial_state(), best.plan.controls)[-1]
        files["scene"] = plots.save_deformed_figure(
            out / FIGURES["scene"],
            sim,
            final,
            title=f"{_needle_scene(result).name}: end of plan #{best.index}",
        )
        files["candidates"] = plots.save_candidates_figure(
            out / FIGURES["candidates"],
            sim,
            [c.plan.path for c in result.candidates],
            [c.probability for c in result.candidates],
            chosen=result.chosen,
        )
        tip_covs = best.controller.apriori().cov[:, :2, :2]
        traj = best.validation.trajectories if best.validation is not None else None
        files["uncertainty"] = plots.save_uncertainty_figure(
            out / FIGURES["uncertainty"],
            sim,
            best.plan.path,
            tip_covs,
            trajectories=traj if traj is not None and len(traj) else None,
            title=f"plan #{best.index}: estimate {best.probability:.3f}",
        )
    else:
        save = system_figure(sim)
        if save is not None:
            files["scene"] = save(
                out / FIGURES["scene"],
                sim,
                best.plan.states[-1],
                title=f"{result.scene_identity()[0]}: end of plan #{best.index} "
                f"(estimate {best.probability:.3f})",
                path_states=best.plan.states,
            )
        if isinstance(sim, NeedleSystem3):
            files.update(_figures3(result, out))
    validations = [(c, c.validation) for c in result.candidates if c.validation is not None]
    validated = [c for c, _ in validations]
    if validated:
        files["estimate_vs_mc"] = plots.save_estimate_vs_mc_figure(
            out / FIGURES["estimate_vs_mc"],
            [mc.success_rate for _, mc in validations],
            [mc.interval for _, mc in validations],
            {
                "truncated": [c.probability for c in validated],
                "boole": [c.baselines["boole"] for c in validated],
                "lqgmp": [c.baselines["lqgmp"] for c in validated],
            },
            chosen=next(i for i, c in enumerate(validated) if c.index == result.chosen)
            if any(c.index == result.chosen for c in validated)
            else None,
        )
    return files


def _figures3(result: PipelineResult, out: Path) -> dict[str, Path]:
    """``candidates.png`` and ``uncertainty.png`` of a 3-D needle run: the candidates coloured by their
    estimate, the chosen plan's tube and Monte-Carlo runs, in orthogonal views and a 3-D view."""
    from . import plots

    best = result.best
    assert best is not None and isinstance(result.simulator, NeedleSystem3)
    sim = result.simulator.sim
    traj = best.validation.trajectories if best.validation is not None else None
    return {
        "candidates": plots.save_candidates3_figure(
            out / FIGURES["candidates"],
            sim,
            [c.plan.reduced[:, :3] for c in result.candidates],
            [c.probability for c in result.candidates],
            chosen=result.chosen,
        ),
        "uncertainty": plots.save_uncertainty3_figure(
            out / FIGURES["uncertainty"],
            sim,
            best.plan.reduced[:, :3],
            best.controller.apriori().cov[:, :3, :3],
            trajectories=traj if traj is not None and len(traj) else None,
            k_sigma=TUBE_SIGMA,
            title=f"{sim.scene.name}: plan #{best.index}, estimate {best.probability:.3f}, and its "
            "Monte-Carlo runs",
        ),
    }


def save_files3(result: PipelineResult, out: Path) -> dict[str, Path]:
    """The files of :data:`FILES3` for a 3-D needle run with a chosen plan (else none): the tube of the
    :data:`TUBE_SIGMA` rings of the tip's a-priori covariance across the path, and the curve."""
    from .vtk import write_markups_curve, write_tube_vtk

    best = result.best
    if best is None or not isinstance(result.simulator, NeedleSystem3):
        return {}
    tip = best.plan.reduced[:, :3]
    files = {"curve": write_markups_curve(out / FILES3["curve"], tip, f"plan{best.index}")}
    try:
        files["tube"] = write_tube_vtk(
            out / FILES3["tube"], tip, best.controller.apriori().cov[:, :3, :3], k_sigma=TUBE_SIGMA
        )
    except ImportError as err:  # meshio is an extra: the run's other files stand without it
        warnings.warn(f"{FILES3['tube']} not written: {err}", stacklevel=2)
    return files


def save_system_plans(path: Path, plans: Sequence[Plan], result: PipelineResult) -> Path:
    """A System's plans in the layout of :func:`needle_py.planning.planner.save_plans` (version 1):
    ``meta`` JSON with ``format``, ``scene_fingerprint`` (null without one), ``scene_name``,
    ``rigid`` (false), ``n_plans``, and ``system``, ``state_names``, ``control_names``; arrays
    ``controls_i`` (T, n_u) and ``reduced_i`` (T+1, n_x). States are not stored (replay the
    controls from the system's initial state at its nominal parameters: ``Plan.from_controls``)."""
    name, fingerprint = result.scene_identity()
    system = result.simulator
    if isinstance(system, Simulator):
        raise ValueError("result: a needle run (save its plans with save_plans)")
    meta = {
        "format": PLANS_FORMAT,
        "scene_fingerprint": fingerprint,
        "scene_name": name,
        "rigid": False,
        "n_plans": len(plans),
        "system": type(system).__name__,
        "state_names": list(system.state_names),
        "control_names": list(system.control_names),
    }
    return write_plans(path, plans, meta)


def save_pipeline_result(result: PipelineResult, out: str | Path, figures: bool = True) -> dict[str, Path]:
    """Write the run into ``out`` (created if needed); returns the files by role."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    check_output_names(out)
    files: dict[str, Path] = {}
    if result.candidates:
        plans = [c.plan for c in result.candidates]
        files["plans"] = (
            save_plans(out / "plans.npz", plans, _needle_scene(result))
            if result.needle
            else save_system_plans(out / "plans.npz", plans, result)
        )
    files.update(save_files3(result, out))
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
