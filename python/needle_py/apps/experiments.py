"""The paper's experiments, each a function that writes ``report.md``, ``result.json`` and figures
into a directory (``needle-plan experiment NAME``).

- ``accuracy``: truncated / Boole / LQG-MP estimates against Monte Carlo on the default scene's
  candidates, both noise models (like Table I of Patil et al., ICRA 2012).
- ``deformation``: the best plan chosen with a rigid tissue model versus with the deformable one,
  both validated in the deforming tissue, in closed and in open loop.
- ``selection``: the highest-estimate plan versus the shortest plan.
- ``noise-model``: per-stage versus persistent estimates against persistent Monte Carlo.
- ``softness``: the estimator's error as the tissue goes from stiff to soft.
- ``sensor``: tissue versus world imaging: success and estimator error.
- ``refinement``: candidates before and after chance-constrained refinement.
- ``suite``: ``deformation`` (both sensors, closed and open loop) and the ``accuracy`` rows on each
  scene of the suite, resumable scene by scene.
- ``medrad``: the method in 3-D on every case of a Med-RAD directory (``data``), deformation-aware
  against rigid-tissue choice (:mod:`needle_py.apps.medrad`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .._util.arrays import integer, real_number, seed_of
from .._util.choices import DEFAULT_SENSOR, METHODS, SENSORS, NoiseModel, Sensor, check_choice
from .._util.parallel import check_executor
from .._util.progress import progress_bar
from ..estimation.constraints import plan_success_probability
from ..estimation.controller import plan_id
from ..output.report import save_experiment_report, validation_dict, write_json
from ..pipeline.settings import PipelineSettings
from ..pipeline.workflow import assess_plan, plan_under_uncertainty
from ..planning.planner import Plan, PlannerSettings, plan_candidates
from ..refinement.sequential_convex import RefinementSettings, control_scale, refine
from ..tissue.scene import Scene
from ..tissue.simulator import Simulator
from ..validation.montecarlo import LOOPS, Loop, Mode, MonteCarloRequest, monte_carlo, monte_carlo_many
from .medrad import MedradRun
from .medrad import medrad as medrad_run


class Run(NamedTuple):
    """An experiment's settings with its own defaults filled in (:data:`DEFAULT_SIZES`)."""

    seed: int
    scene: Scene | None
    n_plans: int
    runs: int
    budget: float | None
    progress: bool
    executor: Executor | None
    max_iterations: int | None


@dataclass(frozen=True)
class ExperimentSettings:
    """What every experiment takes: the planner and Monte-Carlo seed (``seed`` plans, ``seed + 1``
    validates), the scene (None: the experiment's default, the default scene for most), the number of
    candidate plans, Monte-Carlo runs per plan and the planner's wall-time budget in seconds per run
    (None: the experiment's own default, :data:`DEFAULT_SIZES`), a progress bar, the executor its
    Monte Carlos run on (this process when None; any ``concurrent.futures.Executor``, the same numbers)
    and the planner's iteration budget per run (``max_iterations``; given without ``budget``, the
    search has no wall-time limit, so that a seed plans the same on any machine).
    """

    seed: int = 0
    scene: Scene | None = None
    n_plans: int | None = None
    runs: int | None = None
    budget: float | None = None
    progress: bool = False
    executor: Executor | None = None
    max_iterations: int | None = None

    def __post_init__(self) -> None:
        seed_of(self.seed)
        for name in ("n_plans", "runs", "max_iterations"):
            if getattr(self, name) is not None:
                integer(name, getattr(self, name), minimum=1)
        if self.budget is not None and not real_number("budget", self.budget) > 0:
            raise ValueError(f"budget: must be a number of seconds > 0, got {self.budget!r}")
        if self.scene is not None and not isinstance(self.scene, Scene):
            raise ValueError(f"scene: expected a Scene, got {type(self.scene).__name__}")
        check_executor(self.executor)


#: Each experiment's defaults (candidate plans, Monte-Carlo runs per plan, planner budget in s), for
#: what its :class:`ExperimentSettings` leaves None.
DEFAULT_SIZES: dict[str, tuple[int, int, float]] = {
    "accuracy": (20, 10_000, 120.0),
    "deformation": (10, 2000, 90.0),
    "selection": (10, 2000, 90.0),
    "noise-model": (10, 2000, 90.0),
    "softness": (6, 1000, 60.0),
    "sensor": (8, 2000, 90.0),
    "refinement": (10, 1000, 90.0),
    "suite": (3, 200, 15.0),
    "medrad": (10, 2000, 30.0),
}


def _resolve(settings: ExperimentSettings | None, experiment: str) -> Run:
    """``settings`` (default: all defaults) with ``experiment``'s defaults for what was left None."""
    s = settings or ExperimentSettings()
    n_plans, runs, budget = DEFAULT_SIZES[experiment]
    iterations = None if s.max_iterations is None else int(s.max_iterations)
    return Run(
        int(s.seed),
        s.scene,
        n_plans if s.n_plans is None else int(s.n_plans),
        runs if s.runs is None else int(s.runs),
        (None if iterations is not None else budget) if s.budget is None else float(s.budget),
        bool(s.progress),
        s.executor,
        iterations,
    )


def _budget_text(run: Run) -> str:
    wall = "no wall-time limit" if run.budget is None else f"budget {run.budget:g} s"
    return wall if run.max_iterations is None else f"{wall} and {run.max_iterations} iterations"


def _planner(run: Run) -> PlannerSettings:
    """The planner's settings of an experiment run."""
    return PlannerSettings(run.n_plans, run.budget, max_iterations=run.max_iterations, progress=run.progress)


def _plans(scene: Scene, sim: Simulator, run: Run) -> list[Plan]:
    result = plan_candidates(scene, _planner(run), seed=run.seed, simulator=sim)
    if not result.plans:
        raise ValueError(f"scene {scene.name!r}: the planner found no plan ({result.message})")
    return result.plans


def evaluate_row(
    sim: Simulator,
    plan: Plan,
    noise_model: NoiseModel,
    mc_modes: Sequence[NoiseModel],
    runs: int,
    seed: int,
    sensor: Sensor = "tissue",
    executor: Executor | None = None,
) -> dict[str, Any]:
    """One plan under one controller model: the three estimates (with their times) and Monte Carlo
    in each of ``mc_modes``, the Monte Carlos' chunks one set of tasks on ``executor``."""
    pc, estimate, _, times = assess_plan(sim, plan, noise_model, sensor, baselines=())
    row: dict[str, Any] = {
        "noise_model": noise_model,
        "sensor": sensor,
        "stages": plan.n_stages,
        "linearisation_s": times["linearisation"],
    }
    for m in METHODS:
        # The time of one estimate: the best of three (the first call also warms caches up).
        runs_of = [estimate if m == "truncated" else plan_success_probability(pc, sim.scene, method=m)]
        runs_of += [plan_success_probability(pc, sim.scene, method=m) for _ in range(2)]
        row[m] = runs_of[0].probability
        row[f"{m}_ms"] = 1e3 * min(r.time_s for r in runs_of)
    ap = pc.apriori()
    row["predicted_final_std"] = np.sqrt(np.diag(ap.cov[-1])[:2]).tolist()
    validations = monte_carlo_many(
        [MonteCarloRequest(sim, plan, pc, runs, seed, mode) for mode in mc_modes], executor
    )
    for mode, mc in zip(mc_modes, validations, strict=True):
        row[f"mc_{mode}"] = validation_dict(mc)
        row[f"mc_{mode}_final_std"] = mc.final_std[:2].tolist()
    return row


def error_stats(estimates: Sequence[float], truth: Sequence[float]) -> dict[str, float]:
    """Mean absolute error, spread (standard deviation of the error), bias and largest error, in
    probability units."""
    e = np.asarray(estimates, dtype=float) - np.asarray(truth, dtype=float)
    return {
        "mae": float(np.mean(np.abs(e))),
        "spread": float(np.std(e, ddof=1)) if len(e) > 1 else 0.0,
        "bias": float(np.mean(e)),
        "max": float(np.max(np.abs(e))),
        "n": len(e),
    }


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    numeric = [all(isinstance(r[i], (int, float)) for r in rows) for i in range(len(header))]
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" if n else "---" for n in numeric) + "|"]
    for r in rows:
        out.append("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v) for v in r) + " |")
    return out


def _rate(v: dict[str, Any]) -> str:
    return f"{v['success_rate']:.3f} [{v['interval'][0]:.3f}, {v['interval'][1]:.3f}]"


def accuracy(
    out: Path,
    settings: ExperimentSettings | None = None,
    *,
    noise_models: Sequence[NoiseModel] = ("persistent", "per_stage"),
    title: str = "Accuracy of the probability estimates against Monte Carlo",
    experiment: str = "accuracy",
    per_stage_runs: int | None = None,
    sensors: Sequence[Sensor] = ("tissue",),
) -> Path:
    """Every estimator against Monte Carlo on the candidates, in both noise models, for each of
    ``sensors`` (the controller's imaging; its Monte Carlo closes the loop with that sensor).

    ``runs`` closed-loop runs per plan for the persistent controller; ``per_stage_runs`` (default
    ``runs``) for each of the per-stage controller's two Monte Carlos. The Monte Carlos run on
    ``executor`` (this process when None) with the same results.
    """
    run = _resolve(settings, "accuracy")
    seed, scene, n_plans, runs, budget, progress, executor, _ = run
    from ..output import plots

    sensors = tuple(sensors)
    if not sensors or len(set(sensors)) != len(sensors):
        raise ValueError(f"sensors: expected distinct sensors, got {sensors!r}")
    for name in sensors:
        check_choice("sensors", name, SENSORS)
    scene = scene or Scene.default()
    out.mkdir(parents=True, exist_ok=True)
    sim = Simulator(scene)
    t0 = time.perf_counter()
    plans = _plans(scene, sim, run)
    rows: list[dict[str, Any]] = []
    controls = [p.controls.tolist() for p in plans]
    bar = progress_bar(
        len(plans) * len(noise_models) * len(sensors), "estimate + Monte Carlo", "plan", progress
    )
    for i, plan in enumerate(plans):
        for sensor_name in sensors:
            for model in noise_models:
                modes: tuple[NoiseModel, ...] = (
                    ("persistent",) if model == "persistent" else ("persistent", "per_stage")
                )
                n = runs if model == "persistent" or per_stage_runs is None else per_stage_runs
                row = evaluate_row(
                    sim, plan, model, modes, n, seed + 1, sensor=sensor_name, executor=executor
                )
                row["plan"] = i
                rows.append(row)
                bar.update(1)
        # Long runs keep what they measured: result.json holds the rows so far until the end.
        write_json(
            out / "result.json",
            {"experiment": experiment, "complete": False, "rows": rows, "controls": controls},
        )
    bar.close()
    summary = []
    for sensor_name in sensors:
        for model in noise_models:
            for mode in ("persistent", "per_stage"):
                sel = [
                    r
                    for r in rows
                    if r["sensor"] == sensor_name and r["noise_model"] == model and f"mc_{mode}" in r
                ]
                if not sel:
                    continue
                truth = [r[f"mc_{mode}"]["success_rate"] for r in sel]
                for m in METHODS:
                    s = error_stats([r[m] for r in sel], truth)
                    summary.append(
                        {
                            "sensor": sensor_name,
                            "noise_model": model,
                            "mc_mode": mode,
                            "method": m,
                            "ms": float(np.mean([r[f"{m}_ms"] for r in sel])),
                            **s,
                        }
                    )
    per = [r for r in rows if r["noise_model"] == "persistent" and r["sensor"] == sensors[0]]
    ratios = (
        np.array(
            [np.asarray(r["mc_persistent_final_std"]) / np.asarray(r["predicted_final_std"]) for r in per]
        )
        if per
        else np.zeros((0, 2))
    )
    runs_text = (
        f"{runs}"
        if per_stage_runs in (None, runs)
        else f"{runs} (persistent controller) and {per_stage_runs} (per-stage controller)"
    )
    lines = [
        f"{len(plans)} candidate plans of scene `{scene.name}` (RRT seed {seed}), {runs_text} closed-loop "
        f"Monte-Carlo runs per plan and mode (seed {seed + 1}); {time.perf_counter() - t0:.0f} s in all.",
        "",
        "Errors are in probability units (0.01 = 1 percentage point); spread is the standard deviation "
        "of the error; ms is the mean time of one estimate.",
        "",
        *_table(
            [
                "sensor",
                "controller / estimate model",
                "Monte Carlo",
                "method",
                "MAE",
                "spread",
                "bias",
                "max",
                "ms",
            ],
            [
                [
                    s["sensor"],
                    s["noise_model"],
                    s["mc_mode"],
                    s["method"],
                    s["mae"],
                    s["spread"],
                    s["bias"],
                    s["max"],
                    s["ms"],
                ]
                for s in summary
            ],
        ),
        "",
    ]
    if len(ratios):
        lines += [
            f"Final tip spread, Monte Carlo ÷ LQG-MP a-priori (persistent, {sensors[0]} sensor): x {np.median(ratios[:, 0]):.2f}, "
            f"y {np.median(ratios[:, 1]):.2f} (median over plans; range {ratios.min():.2f}–{ratios.max():.2f}).",
            "",
        ]
    lines += [
        "## Per plan",
        "",
        *_table(
            ["plan", "sensor", "model", "truncated", "boole", "lqgmp", "MC persistent", "MC per-stage"],
            [
                [
                    r["plan"],
                    r["sensor"],
                    r["noise_model"],
                    r["truncated"],
                    r["boole"],
                    r["lqgmp"],
                    _rate(r["mc_persistent"]),
                    _rate(r["mc_per_stage"]) if "mc_per_stage" in r else "—",
                ]
                for r in rows
            ],
        ),
        "",
        "![estimate vs Monte Carlo](estimate_vs_mc.png)",
    ]
    main = [r for r in rows if r["noise_model"] == noise_models[0] and r["sensor"] == sensors[0]]
    plots.save_estimate_vs_mc_figure(
        out / "estimate_vs_mc.png",
        [r["mc_persistent"]["success_rate"] for r in main],
        [r["mc_persistent"]["interval"] for r in main],
        {m: [r[m] for r in main] for m in METHODS},
        title=f"{noise_models[0]} model vs persistent Monte Carlo ({runs} runs, {sensors[0]} sensor)",
    )
    data = {
        "experiment": experiment,
        "scene": scene.name,
        "seed": seed,
        "runs": runs,
        "sensors": list(sensors),
        "per_stage_runs": per_stage_runs or runs,
        "summary": summary,
        "rows": rows,
        "controls": controls,
        "complete": True,
    }
    return save_experiment_report(out, title, lines, data)


def noise_model(
    out: Path,
    settings: ExperimentSettings | None = None,
) -> Path:
    """Per-stage versus persistent estimates, both against persistent Monte Carlo."""
    return accuracy(
        out,
        ExperimentSettings(*_resolve(settings, "noise-model")),
        experiment="noise-model",
        title="Noise model: per-stage versus persistent estimates against persistent Monte Carlo",
    )


def _check_loops(loops: Sequence[str]) -> tuple[Loop, ...]:
    if isinstance(loops, str) or not loops:
        raise ValueError(f"loops: expected a non-empty sequence of {LOOPS}, got {loops!r}")
    out = tuple(check_choice("loops", x, LOOPS) for x in loops)
    if len(set(out)) != len(out):
        raise ValueError(f"loops: names must be distinct, got {list(loops)}")
    return out


def deformation(
    out: Path,
    settings: ExperimentSettings | None = None,
    *,
    seeds: int = 2,
    sensor: Sensor = "tissue",
    loops: Sequence[Loop] = ("closed", "open"),
    open_loop_validations: dict[str, Any] | None = None,
) -> Path:
    """Choose the best plan with a rigid model and with the deformable one (over ``seeds`` planner
    seeds); validate both in the deforming tissue in each of ``loops``: closed (their controllers
    imaging with ``sensor``) and open (the nominal controls alone,
    :func:`~needle_py.validation.montecarlo.monte_carlo` ``loop="open"``, the same Monte-Carlo seed).

    Each loop chooses among the same candidates by its own estimate, each model's estimate in its
    own tissue model: closed by the closed-loop estimate with ``sensor``, open by the open-loop one
    (:func:`~needle_py.estimation.constraints.plan_success_probability` ``loop="open"``, which reads no
    sensor), so that neither loop is judged on a plan picked for the other. Each record says which
    estimate chose its plan (``chosen_by``); an open-loop record also holds every candidate's
    open-loop estimate and the closed loop's choice. ``open_loop_validations`` (filled in) holds
    open-loop validations by plan and Monte-Carlo seed, so that another sensor's experiment choosing
    the same plan reuses its open loop.
    """
    run = _resolve(settings, "deformation")
    seed, scene, n_plans, runs, budget, progress, executor, _ = run
    loops = _check_loops(loops)
    scene = scene or Scene.default()
    sim = Simulator(scene)
    done = {} if open_loop_validations is None else open_loop_validations
    records = []
    for k in range(seeds):
        for rigid in (False, True):
            closed = "closed" in loops
            pipeline = PipelineSettings(
                n_candidates=n_plans,
                time_budget_s=budget,
                planner=_planner(run),
                seed=seed + k,
                mc_runs=runs if closed else 0,
                validate_top=1 if closed else 0,
                rigid_planning=rigid,
                progress=progress,
                sensor=DEFAULT_SENSOR if sensor is None else sensor,
            )
            r = plan_under_uncertainty(scene, pipeline, simulator=sim, executor=executor)
            b = r.best
            mc_seed = seed + k + 1  # plan_under_uncertainty's Monte-Carlo seed
            base = {
                "seed": seed + k,
                "model": "rigid" if rigid else "deformable",
                "sensor": sensor,
                "candidates": len(r.candidates),
            }
            if closed:
                records.append(
                    {
                        **base,
                        **_chosen(b, b.probability if b else None, "closed-loop estimate"),
                        "loop": "closed",
                        "validation": validation_dict(b.validation) if b else None,
                    }
                )
            if "open" in loops:
                # The candidates' controllers are designed in their own model (rigid or deformable),
                # the constraints are the scene's: as the closed-loop estimate (evaluate_plans).
                open_estimates = [
                    plan_success_probability(c.controller, scene, loop="open").probability
                    for c in r.candidates
                ]
                best = max(range(len(open_estimates)), key=lambda i: (open_estimates[i], -i), default=None)
                o = r.candidates[best] if best is not None else None
                rec = {
                    **base,
                    **_chosen(o, open_estimates[best] if best is not None else None, "open-loop estimate"),
                    "candidate_estimates": open_estimates,
                    "closed_loop_choice": b.index if b else None,
                }
                key = f"{rec['plan']}/{mc_seed}"
                shared = o is not None and key in done
                if o is not None and not shared:
                    done[key] = validation_dict(
                        monte_carlo(
                            sim,
                            o.plan,
                            None,
                            runs,
                            mc_seed,
                            loop="open",
                            progress=progress,
                            executor=executor,
                        )
                    )
                records.append(
                    {
                        **rec,
                        "loop": "open",
                        "validation": done[key] if o else None,
                        "shared": shared,
                        "nominal": _nominal_replay(sim, o.plan) if o else None,
                    }
                )
    lines = [
        f"Scene `{scene.name}`; {n_plans} candidates per run, in each loop the one with the highest estimate "
        f"of that loop (closed loop: with {sensor}-frame imaging; open loop: without feedback, no sensor), each "
        f"model estimating in its own tissue model, validated by {runs} runs in the deforming tissue: closed "
        f"loop (LQG feedback, {sensor}-frame imaging) and open loop (the nominal controls alone; the same "
        "Monte-Carlo seed). The rigid model plans, linearises and estimates without deformation, and its "
        "controller tracks the path the rigid model predicts.",
        "",
    ]
    for loop in loops:
        sel = [rec for rec in records if rec["loop"] == loop]
        rows = [
            [
                rec["seed"],
                rec["model"],
                rec["candidates"],
                rec["estimate"] if rec["estimate"] is not None else "—",
                _rate(rec["validation"]) if rec["validation"] else "no plan",
            ]
            for rec in sel
        ]
        header = [
            "seed",
            "planning model",
            "candidates",
            f"estimate (own model, {loop} loop)",
            "validated in deforming tissue [95%]",
        ]
        if (
            loop == "open"
        ):  # which plan, what its noise-free run does, and how far the planner's prediction was
            header += ["plan (closed loop's)", "noise-free run", "its tip from the predicted, mm"]
            rows = [
                row
                + (
                    [
                        f"#{rec['plan_index']} (#{rec['closed_loop_choice']})",
                        "succeeds" if rec["nominal"]["success"] else "fails",
                        rec["nominal"]["tip_offset_mm"],
                    ]
                    if rec["nominal"]
                    else ["—", "—", "—"]
                )
                for row, rec in zip(rows, sel, strict=True)
            ]
        lines += [
            f"## {'Closed loop' if loop == 'closed' else 'Open loop'}",
            "",
            *_table(header, rows),
            "",
            _verdict(sel),
            "",
        ]
    return save_experiment_report(
        out,
        "Deformation: planning with versus without the tissue model",
        lines,
        {
            "experiment": "deformation",
            "runs": runs,
            "sensor": sensor,
            "loops": list(loops),
            "records": records,
        },
    )


def _chosen(c: Any, estimate: float | None, chosen_by: str) -> dict[str, Any]:
    """A deformation record's plan fields: the candidate ``c`` (None: no plan), the estimate that
    chose it and which estimate that was."""
    return {
        "estimate": estimate,
        "chosen_by": chosen_by,
        "plan_index": c.index if c else None,
        "plan": plan_id(c.plan.controls, c.plan.reduced) if c else None,
    }


def _nominal_replay(sim: Simulator, plan: Plan) -> dict[str, Any]:
    """The plan's controls run once without noise in ``sim`` (the open loop's mean run): whether that
    run succeeds and how far its final tip lands from the tip its planner predicted (mm; 0 for a plan
    made in ``sim``'s own tissue model)."""
    final = sim.rollout(sim.initial_state(), plan.controls)[-1]
    tip = sim.reduced(final)[:2]
    return {"success": bool(final.success), "tip_offset_mm": float(np.hypot(*(tip - plan.reduced[-1, :2])))}


def _comparison(d: dict[str, Any] | None, g: dict[str, Any] | None) -> str:
    """The deformable plan's validation ``d`` against the rigid one's ``g``, in words."""
    if d is None or g is None:
        return "a planner found no plan"
    if d["interval"][0] > g["interval"][1]:
        return f"deformable planning is better ({d['success_rate']:.3f} vs {g['success_rate']:.3f}, intervals apart)"
    if g["interval"][0] > d["interval"][1]:
        return (
            f"rigid planning is better ({g['success_rate']:.3f} vs {d['success_rate']:.3f}, intervals apart)"
        )
    return f"no significant difference ({d['success_rate']:.3f} vs {g['success_rate']:.3f})"


def _verdict(records: list[dict[str, Any]]) -> str:
    """Seed by seed, deformable against rigid, of records of one loop."""
    loops = {r["loop"] for r in records}
    if len(loops) != 1:
        raise ValueError(f"records: expected records of one loop, got {sorted(loops)}")
    words = []
    for s in sorted({r["seed"] for r in records}):
        d = next(r for r in records if r["seed"] == s and r["model"] == "deformable")["validation"]
        g = next(r for r in records if r["seed"] == s and r["model"] == "rigid")["validation"]
        words.append(f"seed {s}: {_comparison(d, g)}")
    return f"Result ({loops.pop()} loop): " + "; ".join(words) + "."


def selection(
    out: Path,
    settings: ExperimentSettings | None = None,
) -> Path:
    """The highest-estimate candidate versus the shortest one (fewest mm inserted, first found on ties)."""
    run = _resolve(settings, "selection")
    seed, scene, n_plans, runs, budget, progress, executor, _ = run
    scene = scene or Scene.default()
    sim = Simulator(scene)
    pipeline = PipelineSettings(
        n_candidates=n_plans,
        time_budget_s=budget,
        planner=_planner(run),
        seed=seed,
        mc_runs=0,
        validate_top=0,
        progress=progress,
    )
    r = plan_under_uncertainty(scene, pipeline, simulator=sim)
    if not r.candidates:
        raise ValueError("the planner found no plan")
    best = r.best
    assert best is not None  # the pipeline chooses a plan whenever it has candidates
    shortest = min(r.candidates, key=lambda c: (c.plan.reduced[-1, 3], c.index))
    picks = {"max-probability": best, "shortest": shortest}
    records: dict[str, dict[str, Any]] = {}
    validations = monte_carlo_many(
        [MonteCarloRequest(sim, c.plan, c.controller, runs, seed + 1) for c in picks.values()],
        executor,
        progress,
    )
    for (name, c), mc in zip(picks.items(), validations, strict=True):
        records[name] = {
            "index": c.index,
            "estimate": c.probability,
            "length_mm": float(c.plan.reduced[-1, 3]),
            "validation": validation_dict(mc),
        }
    lines = [
        f"Scene `{scene.name}`, {len(r.candidates)} candidates (RRT seed {seed}); each pick validated by {runs} runs.",
        "",
        *_table(
            ["selection", "plan", "length mm", "estimate", "Monte Carlo [95%]"],
            [
                [k, v["index"], v["length_mm"], v["estimate"], _rate(v["validation"])]
                for k, v in records.items()
            ],
        ),
    ]
    a, b = records["max-probability"]["validation"], records["shortest"]["validation"]
    if records["max-probability"]["index"] == records["shortest"]["index"]:
        lines += ["", "Result: the shortest plan is also the highest-estimate one."]
    else:
        better = a["interval"][0] > b["interval"][1]
        lines += [
            "",
            f"Result: max-probability {a['success_rate']:.3f} vs shortest {b['success_rate']:.3f}"
            + (" (intervals apart)." if better else " (intervals overlap)."),
        ]
    return save_experiment_report(
        out,
        "Selection: highest estimated probability versus shortest plan",
        lines,
        {"experiment": "selection", "runs": runs, "records": records},
    )


def softness(
    out: Path,
    settings: ExperimentSettings | None = None,
    *,
    factors: Sequence[float] = (4.0, 2.0, 1.0, 0.5, 0.25),
) -> Path:
    """The estimator's error and the linear model's spread as Young's modulus goes stiff → soft."""
    run = _resolve(settings, "softness")
    seed, scene, n_plans, runs, budget, progress, executor, _ = run
    from ..output import plots

    base = scene or Scene.default()
    e0 = base.tissue.youngs_modulus
    records: list[dict[str, Any]] = []
    for f in factors:
        scene = base.replace_tissue(youngs_modulus=e0 * f)
        sim = Simulator(scene)
        planner = _planner(run)
        plans = plan_candidates(scene, planner, seed=seed, simulator=sim).plans
        rows = [
            evaluate_row(sim, p, "persistent", ("persistent",), runs, seed + 1, executor=executor)
            for p in plans
        ]
        truth = [r["mc_persistent"]["success_rate"] for r in rows]
        ratio = [
            float(np.mean(np.asarray(r["mc_persistent_final_std"]) / np.asarray(r["predicted_final_std"])))
            for r in rows
        ]
        records.append(
            {
                "factor": f,
                "youngs_modulus": e0 * f,
                "plans": len(plans),
                **{m: error_stats([r[m] for r in rows], truth) if rows else None for m in METHODS},
                "spread_ratio": float(np.median(ratio)) if rows else None,
                "rows": rows,
            }
        )
    ok = [r for r in records if r["plans"]]
    table = [
        [
            r["youngs_modulus"],
            r["plans"],
            r["truncated"]["mae"],
            r["truncated"]["bias"],
            r["boole"]["mae"],
            r["lqgmp"]["mae"],
            r["spread_ratio"],
        ]
        for r in ok
    ]
    lines = [
        f"Default scene with Young's modulus scaled by {', '.join(f'{f:g}' for f in factors)} (E = {e0:g} N/mm² is 1); "
        f"{n_plans} candidates each, {runs} persistent Monte-Carlo runs per plan.",
        "",
        *_table(
            [
                "E N/mm²",
                "plans",
                "truncated MAE",
                "truncated bias",
                "Boole MAE",
                "LQG-MP MAE",
                "MC ÷ LQG-MP final spread",
            ],
            table,
        ),
        "",
        "![softness](softness.png)",
    ]
    if ok:
        plots.save_series_figure(
            out / "softness.png",
            [r["youngs_modulus"] for r in ok],
            {
                "truncated MAE": [r["truncated"]["mae"] for r in ok],
                "Boole MAE": [r["boole"]["mae"] for r in ok],
                "LQG-MP MAE": [r["lqgmp"]["mae"] for r in ok],
                "spread ratio − 1": [abs(r["spread_ratio"] - 1) for r in ok],
            },
            "Young's modulus (N/mm²)",
            "error",
            title="Estimator error versus tissue softness",
            logx=True,
        )
    return save_experiment_report(
        out,
        "Softness: where the linear-Gaussian approximation stops holding",
        lines,
        {"experiment": "softness", "runs": runs, "records": records},
    )


def sensor(
    out: Path,
    settings: ExperimentSettings | None = None,
) -> Path:
    """Tissue-frame versus world-frame imaging: validated success and estimator error."""
    run = _resolve(settings, "sensor")
    seed, scene, n_plans, runs, budget, progress, executor, _ = run
    scene = scene or Scene.default()
    sim = Simulator(scene)
    plans = _plans(scene, sim, run)
    rows = []
    for i, p in enumerate(plans):
        for s in ("tissue", "world"):
            row = evaluate_row(
                sim, p, "persistent", ("persistent",), runs, seed + 1, sensor=s, executor=executor
            )
            row["plan"] = i
            rows.append(row)
    summary = {}
    for s in ("tissue", "world"):
        sel = [r for r in rows if r["sensor"] == s]
        truth = [r["mc_persistent"]["success_rate"] for r in sel]
        summary[s] = {
            "mean_success": float(np.mean(truth)),
            **error_stats([r["truncated"] for r in sel], truth),
        }
    lines = [
        f"Scene `{scene.name}`, {len(plans)} candidates, persistent model, {runs} runs per plan and sensor.",
        "",
        *_table(
            ["sensor", "mean MC success", "truncated MAE", "bias", "max"],
            [[s, v["mean_success"], v["mae"], v["bias"], v["max"]] for s, v in summary.items()],
        ),
        "",
        *_table(
            ["plan", "sensor", "estimate", "Monte Carlo [95%]"],
            [[r["plan"], r["sensor"], r["truncated"], _rate(r["mc_persistent"])] for r in rows],
        ),
    ]
    return save_experiment_report(
        out,
        "Sensor: tissue-frame versus world-frame imaging",
        lines,
        {"experiment": "sensor", "runs": runs, "summary": summary, "rows": rows},
    )


@dataclass(frozen=True)
class RefinementRow:
    """One plan of :func:`refinement_experiment`.

    Attributes
    ----------
    plan : int
        Index in the list of plans.
    stages : int
    estimate_before, estimate_after : float
        Truncated-Gaussian estimates of the original and the refined plan.
    mc_before, mc_after : float
        Closed-loop Monte-Carlo success rates (same seed for both: common random numbers).
    interval_before, interval_after : (float, float)
        Their 95% Wilson intervals.
    accepted : int
        Refinement steps accepted (0: the refined plan is the original).
    iterations : int
    status : str
        How the refinement ended (:attr:`~needle_py.refinement.sequential_convex.RefinementResult.status`).
    max_control_change : float
        max ``|Δδ|`` / half-range and ``|Δc|`` over the stages, in the trust region's units.
    refine_s : float
        Wall time of the refinement, s.
    n_runs : int
    """

    plan: int
    stages: int
    estimate_before: float
    estimate_after: float
    mc_before: float
    interval_before: tuple[float, float]
    mc_after: float
    interval_after: tuple[float, float]
    accepted: int
    iterations: int
    status: str
    max_control_change: float
    refine_s: float
    n_runs: int

    @property
    def improved(self) -> bool:
        """The refined plan's Monte-Carlo rate is higher than the original's."""
        return self.mc_after > self.mc_before

    def as_dict(self) -> dict[str, Any]:
        """Flat columns for a table (each interval as ``*_lo``, ``*_hi``)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, tuple):
                out[f"{f.name}_lo"], out[f"{f.name}_hi"] = value
            else:
                out[f.name] = value
        out["improved"] = self.improved
        return out


def refinement_experiment(
    sim: Simulator,
    plans: list[Plan],
    n_runs: int,
    seed: int,
    *,
    settings: RefinementSettings | None = None,
    mode: Mode = "persistent",
    progress: bool = False,
    executor: Executor | None = None,
) -> list[RefinementRow]:
    """Refine each plan and validate the original and the refined plan by closed-loop Monte Carlo.

    Parameters
    ----------
    sim : Simulator
    plans : list of Plan
    n_runs : int
        Monte-Carlo runs per plan and version, ≥ 1.
    seed : int
        Seed of both Monte-Carlo runs of each plan (the same for the original and the refined
        plan, so that their difference is not drowned in sampling noise).
    settings : RefinementSettings, optional
        Of :func:`~needle_py.refinement.sequential_convex.refine` (None: its defaults); its
        ``noise_model`` is that of the controllers (and of the refinement's estimates).
    mode : {"persistent", "per_stage"}
        How Monte Carlo draws the tissue parameters.
    progress : bool
        Show a progress bar (plans done) on stderr.
    executor : concurrent.futures.Executor, optional
        Runs the Monte Carlos' chunks (both versions of a plan as one set of tasks); the same
        results as this process.
    Returns
    -------
    list of RefinementRow
        One per plan, in order.
    """
    if not isinstance(plans, (list, tuple)) or not all(isinstance(p, Plan) for p in plans):
        raise ValueError("plans: expected a list of Plan")
    integer("n_runs", n_runs, minimum=1)
    check_executor(executor)
    scale = control_scale(sim.scene)
    rows = []
    bar = progress_bar(len(plans), "refine + Monte Carlo", "plan", progress)
    for i, plan in enumerate(plans):
        r = refine(plan, sim, settings)
        versions = [(r.initial_plan, r.initial_controller)] + ([(r.plan, r.controller)] if r.accepted else [])
        validations = monte_carlo_many(
            [MonteCarloRequest(sim, p, c, n_runs, seed, mode) for p, c in versions], executor
        )
        before, after = validations[0], validations[-1]
        change = float(np.max(np.abs(r.plan.controls - r.initial_plan.controls) / scale))
        rows.append(
            RefinementRow(
                i,
                plan.n_stages,
                r.initial_probability,
                r.probability,
                before.success_rate,
                before.interval,
                after.success_rate,
                after.interval,
                r.accepted,
                len(r.iterations),
                r.status,
                change,
                r.time_s,
                int(n_runs),
            )
        )
        bar.update(1)
    bar.close()
    return rows


def refinement(
    out: Path,
    settings: ExperimentSettings | None = None,
) -> Path:
    """Candidates before and after chance-constrained refinement, validated by Monte Carlo (the same
    seed for both versions of a plan: common random numbers)."""
    run = _resolve(settings, "refinement")
    seed, scene, n_plans, runs, budget, progress, executor, _ = run
    scene = scene or Scene.default()
    sim = Simulator(scene)
    plans = _plans(scene, sim, run)
    rows = [
        r.as_dict()
        for r in refinement_experiment(sim, plans, runs, seed + 1, progress=progress, executor=executor)
    ]
    improved = sum(r["improved"] for r in rows)
    apart = sum(r["interval_after_lo"] > r["interval_before_hi"] for r in rows)
    worse = sum(r["interval_after_hi"] < r["interval_before_lo"] for r in rows)
    lines = [
        f"Scene `{scene.name}`, {len(plans)} candidates (RRT seed {seed}), persistent model; each plan and "
        f"its refined version validated by {runs} closed-loop runs.",
        "",
        *_table(
            [
                "plan",
                "stages",
                "estimate before",
                "after",
                "Monte Carlo before [95%]",
                "after [95%]",
                "steps accepted / tried",
                "ended by",
                "refine s",
            ],
            [
                [
                    r["plan"],
                    r["stages"],
                    r["estimate_before"],
                    r["estimate_after"],
                    f"{r['mc_before']:.3f} [{r['interval_before_lo']:.3f}, {r['interval_before_hi']:.3f}]",
                    f"{r['mc_after']:.3f} [{r['interval_after_lo']:.3f}, {r['interval_after_hi']:.3f}]",
                    f"{r['accepted']}/{r['iterations']}",
                    r["status"],
                    r["refine_s"],
                ]
                for r in rows
            ],
        ),
        "",
        f"Result: refinement raised the Monte-Carlo success rate on {improved} of {len(rows)} candidates "
        f"({apart} with disjoint intervals); {worse} got significantly worse.",
    ]
    return save_experiment_report(
        out,
        "Refinement: candidates before and after chance-constrained SCP",
        lines,
        {"experiment": "refinement", "runs": runs, "rows": rows},
    )


SUITE_SENSORS: tuple[Sensor, ...] = ("tissue", "world")


def _read_json(path: Path) -> Any:
    import json

    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def suite_scene(
    out: Path,
    scene: Scene,
    settings: dict[str, Any],
    progress: bool = False,
    executor: Executor | None = None,
) -> dict[str, Any]:
    """One scene of the suite: the :func:`deformation` experiment with each of :data:`SUITE_SENSORS`
    (in each of ``settings["loops"]``; a plan both sensors chose is validated in open loop once) and
    the persistent :func:`accuracy` rows with each of ``settings["accuracy_sensors"]``, each in its own
    folder of ``out``; ``out/result.json`` (written last, with ``"complete": true``) gathers them: ``deformation[sensor]`` the records of
    that sensor's experiment (each with its ``loop``). ``settings``: seed, n_plans, runs, budget,
    seeds, loops, accuracy_sensors (and open_loop_choice, how the open loop chose its plans, recorded)."""
    s = settings
    common = ExperimentSettings(
        s["seed"], scene, s["n_plans"], s["runs"], s["budget"], progress, executor, s.get("max_iterations")
    )
    t0 = time.perf_counter()
    sim = Simulator(scene)
    data: dict[str, Any] = {
        "experiment": "suite-scene",
        "scene": scene.name,
        "fingerprint": scene.fingerprint(),
        "settings": s,
        "nodes": len(sim.nodes),
        "deformation": {},
    }
    open_loop: dict[str, Any] = {}
    for sensor_name in SUITE_SENSORS:
        deformation(
            out / f"deformation-{sensor_name}",
            common,
            seeds=s["seeds"],
            sensor=sensor_name,
            loops=s["loops"],
            open_loop_validations=open_loop,
        )
        data["deformation"][sensor_name] = _read_json(out / f"deformation-{sensor_name}" / "result.json")[
            "records"
        ]
    try:
        accuracy(
            out / "accuracy",
            common,
            noise_models=("persistent",),
            sensors=s["accuracy_sensors"],
        )
        acc = _read_json(out / "accuracy" / "result.json")
        data["accuracy"] = {"summary": acc["summary"], "rows": acc["rows"]}
    except ValueError as err:
        if "found no plan" not in str(err):
            raise
        data["accuracy"] = {"summary": [], "rows": [], "no_plan": str(err)}
    data["time_s"] = time.perf_counter() - t0
    data["complete"] = True
    write_json(out / "result.json", data)
    return data


def _point(v: dict[str, Any] | None) -> tuple[float, float, float] | None:
    return None if v is None else (v["success_rate"], *v["interval"])


def _suite_scenes(
    out: Path, todo: list[Scene], settings: dict[str, Any], progress: bool, executor: Executor | None
) -> tuple[list[dict[str, Any]], list[str]]:
    """Each scene's results (kept from ``out``'s folder when complete for these settings, else
    computed) and the names of those kept."""
    results = []
    kept = []
    bar = progress_bar(len(todo), "suite", "scene", progress)
    for sc in todo:
        folder = out / sc.name
        old = _read_json(folder / "result.json")
        if (
            isinstance(old, dict)
            and old.get("complete") is True
            and old.get("settings") == settings
            and old.get("fingerprint") == sc.fingerprint()
        ):
            results.append(old)
            kept.append(sc.name)
        else:
            if progress:
                bar.write(f"suite: scene {sc.name}")
            results.append(suite_scene(folder, sc, settings, progress, executor))
        bar.update(1)
    bar.close()
    return results, kept


def _pick(r: dict[str, Any], sensor_name: str, loop: str, s: int) -> dict[str, dict[str, Any]]:
    """A scene result's deformation records of one sensor, loop and seed, by model."""
    return {
        rec["model"]: rec for rec in r["deformation"][sensor_name] if rec["seed"] == s and rec["loop"] == loop
    }


def _suite_series(
    results: list[dict[str, Any]], loops: Sequence[Loop], runs_of: list[int]
) -> tuple[dict[str, list[Any]], dict[str, list[str]]]:
    """The suite figure's series (validated success per scene) and its panels (one per loop)."""
    # The open loop reads no sensor: one row per seed where both sensors chose the same plans, else
    # one per sensor's choice.
    first, other = SUITE_SENSORS
    series: dict[str, list[Any]] = {}
    panels: dict[str, list[str]] = {}
    for loop in loops:
        for sensor_name in SUITE_SENSORS:
            for model in ("deformable", "rigid"):
                for run_seed in runs_of:
                    shared = loop == "open" and all(
                        _pick(r, first, loop, run_seed)[model]["plan"]
                        == _pick(r, other, loop, run_seed)[model]["plan"]
                        for r in results
                    )
                    if shared and sensor_name == other:
                        continue  # the first sensor's series holds these very validations
                    name = (
                        f"{model}, {sensor_name} sensor, seed {run_seed}"
                        if loop == "closed"
                        else f"{model}, both sensors' plan, seed {run_seed}"
                        if shared
                        else f"{model}, plan chosen with {sensor_name} sensor, seed {run_seed}"
                    )
                    series[name] = [
                        _point(_pick(r, sensor_name, loop, run_seed)[model]["validation"]) for r in results
                    ]
                    panels.setdefault(
                        "closed loop (LQG feedback)" if loop == "closed" else "open loop (nominal controls)",
                        [],
                    ).append(name)
    return series, panels


def _suite_rows(
    results: list[dict[str, Any]], loops: Sequence[Loop], runs_of: list[int]
) -> tuple[list[list[Any]], list[list[Any]], dict[str, Any]]:
    """The report's deformation rows, accuracy rows and the truncated estimate's error over the suite."""
    first, other = SUITE_SENSORS
    rows, acc_rows = [], []
    all_truncated: dict[str, list[float]] = {x: [] for x in SUITE_SENSORS}
    all_truth: dict[str, list[float]] = {x: [] for x in SUITE_SENSORS}
    for r in results:
        for loop in loops:
            for run_seed in runs_of:
                same = all(
                    _pick(r, first, loop, run_seed)[m]["plan"] == _pick(r, other, loop, run_seed)[m]["plan"]
                    for m in ("deformable", "rigid")
                )
                for sensor_name in SUITE_SENSORS if loop == "closed" or not same else (first,):
                    p = _pick(r, sensor_name, loop, run_seed)
                    d, g = p["deformable"]["validation"], p["rigid"]["validation"]
                    label = (
                        f"closed, {sensor_name} imaging"
                        if loop == "closed"
                        else "open (both sensors' plan)"
                        if same
                        else f"open, plan chosen with {sensor_name}"
                    )
                    rows.append(
                        [
                            r["scene"],
                            r["nodes"],
                            label,
                            run_seed,
                            _rate(d) if d else "no plan",
                            _rate(g) if g else "no plan",
                            _comparison(d, g),
                        ]
                    )
        for sensor_name in SUITE_SENSORS:
            sel = [row for row in r["accuracy"]["rows"] if row["sensor"] == sensor_name]
            truth = [row["mc_persistent"]["success_rate"] for row in sel]
            all_truth[sensor_name] += truth
            all_truncated[sensor_name] += [row["truncated"] for row in sel]
            stats = {m: error_stats([row[m] for row in sel], truth) if truth else None for m in METHODS}
            acc_rows.append(
                [r["scene"], sensor_name, len(truth)]
                + [s["mae"] if s else "—" for s in stats.values()]  # in the order of METHODS
                + [stats["truncated"]["bias"] if stats["truncated"] else "—"]
            )
    overall: dict[str, Any] = {
        x: error_stats(all_truncated[x], all_truth[x]) for x in SUITE_SENSORS if all_truth[x]
    }
    return rows, acc_rows, overall


def suite(
    out: Path,
    settings: ExperimentSettings | None = None,
    *,
    seeds: int = 2,
    scenes: Sequence[Scene] | None = None,
    loops: Sequence[Loop] = ("closed", "open"),
) -> Path:
    """The deformation experiment (both sensors, in each of ``loops``) and the accuracy rows on every
    scene of the suite (:func:`~needle_py.tissue.scene.suite_scene_names`; ``scene`` alone, or ``scenes``,
    instead), one folder per scene. Resumable: a scene whose ``result.json`` is complete for these
    settings is kept, not recomputed; the combined ``report.md``, ``result.json`` and ``suite.png``
    (one panel per loop) are written at the end."""
    run = _resolve(settings, "suite")
    seed, scene, n_plans, runs, budget, progress, executor, _ = run
    from ..output import plots
    from ..tissue.scene import suite_scene_names

    loops = _check_loops(loops)
    if scenes is not None and scene is not None:
        raise ValueError("scenes: give scene or scenes, not both")
    todo = (
        list(scenes)
        if scenes is not None
        else [scene]
        if scene is not None
        else [Scene.builtin(n) for n in suite_scene_names()]
    )
    if not todo or not all(isinstance(s, Scene) for s in todo):
        raise ValueError("scenes: expected a non-empty sequence of Scene")
    names = [s.name for s in todo]
    if len(set(names)) != len(names):
        raise ValueError(f"scenes: names must be distinct (they name the folders), got {names}")
    integer("seeds", seeds, minimum=1)
    # open_loop_choice: scenes run when the open loop reused the closed loop's plan are not kept.
    recorded = {
        "seed": int(seed),
        "n_plans": int(n_plans),
        "runs": int(runs),
        "budget": budget,
        "seeds": int(seeds),
        "loops": list(loops),
        "open_loop_choice": "open-loop estimate",
        "accuracy_sensors": list(SUITE_SENSORS),
    }
    if run.max_iterations is not None:  # absent otherwise, so that earlier scenes are still kept
        recorded["max_iterations"] = run.max_iterations
    out.mkdir(parents=True, exist_ok=True)
    results, kept = _suite_scenes(out, todo, recorded, progress, executor)
    runs_of = [seed + k for k in range(seeds)]
    series, panels = _suite_series(results, loops, runs_of)
    rows, acc_rows, overall = _suite_rows(results, loops, runs_of)
    plots.save_success_by_scene_figure(
        out / "suite.png",
        names,
        series,
        title=f"validated success by scene ({runs} runs per plan; x: no plan)",
        panels=panels,
    )
    lines = [
        f"{len(todo)} scenes; per scene and sensor, {seeds} planner seed(s) from {seed}, {n_plans} candidates per "
        f"run with {_budget_text(run)}, the highest-estimate plan of each model validated by {runs} runs in the "
        f"deforming tissue in {' and '.join(f'{x} loop' for x in loops)} (open loop: the nominal controls alone of "
        "the plan with the highest open-loop estimate, validated once for a plan both sensors chose); the accuracy rows are "
        f"{n_plans} candidates (planner seed {seed}), persistent model, each sensor's controller, {runs} Monte-Carlo "
        f"runs each (seed {seed + 1}). "
        "Each scene's own reports are in its folder."
        + (f" Kept from an earlier run: {', '.join(kept)}." if kept else ""),
        "",
        "## Deformation: planned with versus without the tissue model",
        "",
        *_table(["scene", "nodes", "loop", "seed", "deformable [95%]", "rigid [95%]", "result"], rows),
        "",
        "![success by scene](suite.png)",
        "",
        "## Accuracy against Monte Carlo (MAE in probability units)",
        "",
        *_table(
            ["scene", "sensor", "plans", "truncated MAE", "Boole MAE", "LQG-MP MAE", "truncated bias"],
            acc_rows,
        ),
        "",
    ]
    for sensor_name, o in overall.items():
        lines.append(
            f"Over the suite, {sensor_name} sensor: truncated MAE {o['mae']:.3f}, bias {o['bias']:+.3f}, "
            f"max {o['max']:.3f} ({o['n']} plans)."
        )
    data = {
        "experiment": "suite",
        "settings": recorded,
        "scenes": names,
        "kept": kept,
        "truncated_overall": overall,
        "results": results,
        "complete": True,
    }
    return save_experiment_report(out, "Scene suite: deformation and accuracy scene by scene", lines, data)


def medrad(
    out: Path,
    settings: ExperimentSettings | None = None,
    *,
    data: str | Path | None = None,
    sensors: Sequence[str] = ("tissue", "world"),
) -> Path:
    """:func:`needle_py.apps.medrad.medrad` on the Med-RAD directory ``data`` with the sizes of
    ``settings`` (its scene must be None: the cases are the scenes)."""
    run = _resolve(settings, "medrad")
    if data is None:
        raise ValueError("data: the medrad experiment needs a Med-RAD directory (--data DIR)")
    if run.scene is not None:
        raise ValueError("scene: the medrad experiment plans on the cases of --data, not on a scene")
    return medrad_run(
        out,
        data,
        MedradRun(
            n_plans=run.n_plans,
            runs=run.runs,
            budget=run.budget,
            max_iterations=run.max_iterations,
            sensors=tuple(sensors),
            seed=run.seed,
            progress=run.progress,
            executor=run.executor,
        ),
    )


EXPERIMENTS: dict[str, Callable[..., Path]] = {
    "accuracy": accuracy,
    "deformation": deformation,
    "selection": selection,
    "noise-model": noise_model,
    "softness": softness,
    "sensor": sensor,
    "refinement": refinement,
    "suite": suite,
    "medrad": medrad,
}


#: The experiments that take ``loops`` (closed and/or open loop).
LOOP_EXPERIMENTS: tuple[str, ...] = ("deformation", "suite")
#: The experiments that take ``sensors`` (the controllers' imaging, one table each).
SENSOR_EXPERIMENTS: tuple[str, ...] = ("accuracy", "medrad")
#: The experiments that take ``data`` (a directory of cases).
DATA_EXPERIMENTS: tuple[str, ...] = ("medrad",)


def run_experiment(
    name: str,
    out: Path,
    seed: int = 0,
    progress: bool = False,
    scene: Scene | None = None,
    executor: Executor | None = None,
    **options: Any,
) -> Path:
    """Run experiment ``name`` (a key of :data:`EXPERIMENTS`) into ``out`` on ``scene`` (default: the
    default scene); returns the report path. ``options``: n_plans, runs, budget, max_iterations
    (:class:`ExperimentSettings`), and loops for
    :data:`LOOP_EXPERIMENTS`. The Monte Carlos run on ``executor`` (any
    ``concurrent.futures.Executor``, e.g. a Dask cluster's; this process when None), with the same
    numbers."""
    if name not in EXPERIMENTS:
        raise ValueError(f"name: unknown experiment {name!r}; choose from {', '.join(EXPERIMENTS)}")
    sizes = {k: options.pop(k) for k in ("n_plans", "runs", "budget", "max_iterations") if k in options}
    for key, value in options.items():
        if key == "loops":
            if name not in LOOP_EXPERIMENTS:
                raise ValueError(
                    f"loops: only for the {' and '.join(LOOP_EXPERIMENTS)} experiments, not {name!r}"
                )
            _check_loops(value)
        elif key == "sensors":
            if name not in SENSOR_EXPERIMENTS:
                raise ValueError(
                    f"sensors: only for the {' and '.join(SENSOR_EXPERIMENTS)} experiment, not {name!r}"
                )
            # checked by the experiment before any work
        elif key == "data":
            if name not in DATA_EXPERIMENTS:
                raise ValueError(
                    f"data: only for the {' and '.join(DATA_EXPERIMENTS)} experiment, not {name!r}"
                )
        else:
            raise ValueError(f"{key}: not an experiment option")
    settings = ExperimentSettings(seed, scene, progress=progress, executor=executor, **sizes)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return EXPERIMENTS[name](out, settings, **options)
