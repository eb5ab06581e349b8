"""The whole method in one call: plan candidates, linearise each, give it an LQG controller, estimate
its probability of success without sampling, choose the best, validate by closed-loop Monte Carlo.

``plan_under_uncertainty(scene, ...)`` returns a :class:`PipelineResult`; ``result.save(out_dir)``
writes ``report.md``, ``result.json`` (fields in :data:`RESULT_FIELDS`), ``plans.npz`` and the
figures. Every phase is timed; long phases show progress bars.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .constraints import plan_success_probability
from .design import NoiseModel, PlanController, design_controller
from .linearization import Sensor
from .montecarlo import MonteCarloResult, monte_carlo
from .planning import Plan, PlanningResult, plan_candidates
from .probability import ProbabilityResult
from .scene import Scene
from .simulator import Simulator

#: Fields of ``result.json`` (``candidates[i]`` entries in :data:`CANDIDATE_FIELDS`).
RESULT_FIELDS: dict[str, str] = {
    "format": "\"needle_py.result\", version 1",
    "scene": "name and fingerprint of the scene (sha256 of its canonical form)",
    "settings": "the arguments of the run: n_candidates, time_budget_s, seed, noise_model, sensor, "
                "mc_runs, validate_top, mc_mode, rigid_planning",
    "timings_s": "wall time per phase: planning, linearisation, design, estimation (truncated), baselines "
                 "(Boole and LQG-MP estimates), validation, total",
    "planning": "status (found / partial / no_plan), message, plans, tree_size, iterations, time_to_first_s",
    "candidates": "one entry per candidate plan, in the planner's order",
    "chosen": "index of the chosen plan (highest estimated probability), or null without plans",
    "ranking": "consistent (bool): the chosen plan's validated rate is at least every other validated "
               "candidate's within the 95% intervals; message: the same in words",
}
CANDIDATE_FIELDS: dict[str, str] = {
    "index": "position in the planner's list",
    "stages": "T, number of stages",
    "length_mm": "inserted length at the end, mm",
    "controls": "(T, 2) nominal controls: insertion mm, curvature command in [-1, 1]",
    "estimate": "truncated-Gaussian probability of success",
    "estimate_ms": "wall time of that estimate, ms",
    "target_factor": "Gaussian mass of the final tip inside the target",
    "boole": "Boole-bound estimate (the baseline)",
    "lqgmp": "LQG-MP chi-square estimate (the baseline)",
    "linearisation_s": "wall time of the plan's linearisation, s",
    "validation": "null, or success_rate, interval (95% Wilson), n_runs, counts (success, collided, "
                  "exited, missed), mode, seed",
}


@dataclass(frozen=True)
class Candidate:
    """One candidate plan with its controller, estimates and (if validated) Monte-Carlo result."""

    index: int
    plan: Plan
    controller: PlanController = field(repr=False)
    estimate: ProbabilityResult = field(repr=False)
    baselines: dict[str, float]
    linearisation_s: float
    validation: MonteCarloResult | None = field(default=None, repr=False)

    @property
    def probability(self) -> float:
        return self.estimate.probability


@dataclass(frozen=True)
class PipelineResult:
    """Everything a run produced, enough to inspect it or run it again.

    Attributes
    ----------
    scene : Scene
    candidates : list of Candidate
    chosen : int or None
        Index into ``candidates`` of the plan with the highest estimated probability.
    planning : PlanningResult
    timings : dict
        Wall time per phase, s (keys as in :data:`RESULT_FIELDS`).
    settings : dict
        The arguments of the run.
    """

    scene: Scene
    candidates: list[Candidate]
    chosen: int | None
    planning: PlanningResult = field(repr=False)
    timings: dict[str, float]
    settings: dict[str, Any]
    simulator: Simulator = field(repr=False)

    @property
    def best(self) -> Candidate | None:
        return None if self.chosen is None else self.candidates[self.chosen]

    def ranking(self) -> tuple[bool, str]:
        """Whether the estimate ranked the validated candidates right (within the intervals)."""
        best = self.best
        if best is None or best.validation is None:
            return True, "no validated plan"
        lo = best.validation.interval[0]
        beaten = [c for c in self.candidates
                  if c is not best and c.validation is not None and c.validation.interval[1] < lo]
        others = [c for c in self.candidates if c is not best and c.validation is not None]
        # Mis-ranked: another validated candidate's rate is above the chosen one's, beyond both intervals.
        better = [c for c in others if c.validation.interval[0] > best.validation.interval[1]]
        if better:
            names = ", ".join(f"#{c.index} ({c.validation.success_rate:.3f})" for c in better)
            return False, (f"the estimate mis-ranked the plans: {names} validated above the chosen "
                           f"#{best.index} ({best.validation.success_rate:.3f}) beyond both intervals")
        if not others:
            return True, "only the chosen plan was validated"
        return True, (f"the chosen plan #{best.index} validated at least as well as the {len(others)} other "
                      f"validated candidates within the intervals ({len(beaten)} significantly worse)")

    def save(self, out_dir: str | Path, figures: bool = True) -> dict[str, Path]:
        """Write report.md, result.json, plans.npz and the figures into ``out_dir``."""
        from .report import save_pipeline_result

        return save_pipeline_result(self, Path(out_dir), figures=figures)


def assess_plan(
    sim: Simulator,
    plan: Plan,
    noise_model: NoiseModel = "persistent",
    sensor: Sensor = "tissue",
    baselines: Sequence[str] = ("boole", "lqgmp"),
    scene: Scene | None = None,
) -> tuple[PlanController, ProbabilityResult, dict[str, float], dict[str, float]]:
    """Linearise ``plan``, design its controller and estimate its probability of success.

    ``scene`` (default ``sim.scene``) supplies the constraints and the uncertainty model; passing
    another one lets a plan made in one tissue model be judged in another.
    Returns (controller, truncated estimate, {baseline: probability}, wall times s of
    "linearisation", "design" and "baselines").
    """
    scene = sim.scene if scene is None else scene
    t0 = time.perf_counter()
    lin = sim.linearize(plan, sensor=sensor)
    t_lin = time.perf_counter() - t0
    t0 = time.perf_counter()
    pc = design_controller(lin, scene, noise_model)
    t_design = time.perf_counter() - t0
    estimate = plan_success_probability(pc, scene)
    t0 = time.perf_counter()
    others = {m: plan_success_probability(pc, scene, method=m).probability for m in baselines}
    times = {"linearisation": t_lin, "design": t_design, "baselines": time.perf_counter() - t0}
    return pc, estimate, others, times


def plan_under_uncertainty(
    scene: Scene,
    n_candidates: int = 20,
    time_budget_s: float = 60.0,
    seed: int = 0,
    *,
    noise_model: NoiseModel = "persistent",
    sensor: Sensor = "tissue",
    mc_runs: int = 2000,
    validate_top: int = 3,
    mc_mode: NoiseModel = "persistent",
    rigid_planning: bool = False,
    simulator: Simulator | None = None,
    progress: bool = False,
    refine: Callable[[Plan, Simulator], Plan] | None = None,
) -> PipelineResult:
    """Plan, estimate, choose and validate (the published method, end to end).

    Parameters
    ----------
    scene : Scene
    n_candidates : int
        Distinct candidate plans wanted from the RRT, >= 1.
    time_budget_s : float
        Planner's wall-time budget, s.
    seed : int
        Seeds the planner; the Monte-Carlo runs use ``seed + 1``.
    noise_model : {"persistent", "per_stage"}
        Model the controller and the estimate are built on.
    sensor : {"tissue", "world"}
    mc_runs : int
        Closed-loop runs per validated plan (0: no validation).
    validate_top : int
        How many of the best-estimated candidates to validate (>= 1 when mc_runs > 0).
    mc_mode : {"persistent", "per_stage"}
        How the Monte Carlo draws the tissue parameters.
    rigid_planning : bool
        Plan, linearise and estimate in rigid tissue (the baseline that ignores deformation); the
        validation still runs in the deforming tissue.
    simulator : Simulator, optional
        A simulator of ``scene`` to reuse.
    refine : callable, optional
        ``refine(plan, sim) -> plan`` applied to every candidate before it is assessed.
    """
    for name, value, low in (("n_candidates", n_candidates, 1), ("mc_runs", mc_runs, 0), ("validate_top", validate_top, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
    if mc_runs > 0 and validate_top < 1:
        raise ValueError("validate_top: must be >= 1 when mc_runs > 0")
    for name, value in (("noise_model", noise_model), ("mc_mode", mc_mode)):
        if value not in ("persistent", "per_stage"):
            raise ValueError(f"{name}: expected 'persistent' or 'per_stage', got {value!r}")
    if sensor not in ("tissue", "world"):
        raise ValueError(f"sensor: expected 'tissue' or 'world', got {sensor!r}")
    settings = {"n_candidates": int(n_candidates), "time_budget_s": float(time_budget_s), "seed": int(seed),
                "noise_model": noise_model, "sensor": sensor, "mc_runs": int(mc_runs),
                "validate_top": int(validate_top), "mc_mode": mc_mode, "rigid_planning": bool(rigid_planning),
                "refined": refine is not None}
    t_start = time.perf_counter()
    sim = simulator if simulator is not None else Simulator(scene)
    if sim.rigid:
        raise ValueError("simulator: must model deformation (rigid_planning=True plans without it)")
    t0 = time.perf_counter()
    planner_sim = Simulator(scene, rigid=True) if rigid_planning else sim
    planning = plan_candidates(scene, n_candidates, time_budget_s, seed, rigid=rigid_planning,
                               simulator=planner_sim, progress=progress)
    plans = list(planning.plans)
    if refine is not None:
        plans = [refine(p, planner_sim) for p in _bar(plans, progress, "refining")]
    t_planning = time.perf_counter() - t0
    result = evaluate_plans(sim, plans, noise_model=noise_model, sensor=sensor, mc_runs=mc_runs,
                            validate_top=validate_top, mc_mode=mc_mode, seed=seed + 1, model_simulator=planner_sim,
                            planning=planning, progress=progress)
    result.timings["planning"] = t_planning
    result.timings["total"] = time.perf_counter() - t_start
    result.settings.update(settings)
    return result


def evaluate_plans(
    sim: Simulator,
    plans: Sequence[Plan],
    *,
    noise_model: NoiseModel = "persistent",
    sensor: Sensor = "tissue",
    mc_runs: int = 2000,
    validate_top: int | None = None,
    mc_mode: NoiseModel = "persistent",
    seed: int = 1,
    model_simulator: Simulator | None = None,
    planning: PlanningResult | None = None,
    progress: bool = False,
) -> PipelineResult:
    """Assess given plans, choose the best and validate the ``validate_top`` best-estimated ones
    (all by default) with ``mc_runs`` closed-loop runs seeded by ``seed``.

    ``model_simulator`` (default ``sim``) is the tissue model the plans are linearised and estimated
    in; the validation always runs in ``sim``.
    """
    t_start = time.perf_counter()
    model_sim = sim if model_simulator is None else model_simulator
    rebased = model_sim is not sim and model_sim.rigid
    if planning is None:
        planning = PlanningResult(list(plans), "found" if plans else "no_plan", 0, 0, 0, 0.0, None,
                                  f"{len(plans)} given plans")
    validate_top = len(plans) if validate_top is None else validate_top
    settings = {"n_candidates": len(plans), "seed": int(seed), "noise_model": noise_model, "sensor": sensor,
                "mc_runs": int(mc_runs), "validate_top": int(validate_top), "mc_mode": mc_mode,
                "rigid_planning": bool(rebased), "refined": False}
    timings: dict[str, float] = {"planning": 0.0}
    candidates: list[Candidate] = []
    timings.update({"linearisation": 0.0, "design": 0.0, "estimation": 0.0, "baselines": 0.0})
    for i, plan in enumerate(_bar(plans, progress, "estimating")):
        # The rigid baseline also chooses with the rigid model; it is executed in the deforming tissue.
        pc, estimate, others, times = assess_plan(model_sim, plan, noise_model, sensor, scene=sim.scene)
        for key, value in times.items():
            timings[key] += value
        timings["estimation"] += estimate.time_s
        candidates.append(Candidate(i, rebase(plan, sim) if rebased else plan, pc, estimate, others,
                                    times["linearisation"]))

    chosen = None
    if candidates:
        chosen = max(range(len(candidates)), key=lambda i: (candidates[i].probability, -i))
    t0 = time.perf_counter()
    if mc_runs > 0 and candidates:
        order = sorted(range(len(candidates)), key=lambda i: (-candidates[i].probability, i))[:validate_top]
        for rank, i in enumerate(order):
            c = candidates[i]
            if progress:
                print(f"validating candidate #{i} ({rank + 1}/{len(order)}): estimate {c.probability:.3f}")
            mc = monte_carlo(sim, c.plan, c.controller, mc_runs, seed, mode=mc_mode,
                             keep_trajectories=50 if i == chosen else 0, progress=progress)
            candidates[i] = Candidate(c.index, c.plan, c.controller, c.estimate, c.baselines, c.linearisation_s, mc)
    timings["validation"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    return PipelineResult(sim.scene, candidates, chosen, planning, timings, settings, sim)


def rebase(plan: Plan, sim: Simulator) -> Plan:
    """A plan made in another tissue model (e.g. rigid), as that model predicted it, in states of
    ``sim`` so that ``sim`` can execute it in closed loop: its controls and nominal reduced states,
    with ``sim``'s own rollout of the controls carrying them (so the nominal observations are of the
    predicted tip).

    The controller designed on it tracks the path the other model predicted, which is what a system
    planned without deformation would do.
    """
    carriers = sim.rollout(sim.initial_state(), plan.controls)
    states = [carriers[0], *(sim.with_reduced(s, x) for s, x in zip(carriers[1:], plan.reduced[1:]))]
    return Plan(plan.controls, plan.reduced, states)


def _bar(items: Sequence[Any], enabled: bool, desc: str) -> Any:
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, desc=desc, unit="plan")
