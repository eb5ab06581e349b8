"""The whole method in one call: plan candidates, linearise each, give it an LQG controller, estimate
its probability of success without sampling, choose the best, validate by closed-loop Monte Carlo.

``plan_under_uncertainty(scene, ...)`` returns a :class:`~needle_py.results.PipelineResult`;
:func:`needle_py.report.save_pipeline_result` writes ``report.md``, ``result.json``, ``plans.npz`` and
the figures. Every phase is timed; long phases show progress bars.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .constraints import plan_success_probability
from ._progress import progress_iter
from ._choices import NOISE_MODELS, SENSORS, SOLVERS, NoiseModel, Sensor, Solver, check_choice
from .design import PlanController, design_controller
from .linearization import linearize
from .montecarlo import monte_carlo
from .planning import Plan, PlanningResult, plan_candidates
from .probability import ProbabilityResult
from .results import Candidate, PipelineResult
from .scene import Scene
from .simulator import Simulator
from .system import check_system

def assess_plan(
    sim: Simulator | Any,
    plan: Plan,
    noise_model: NoiseModel = "persistent",
    sensor: Sensor | str = "tissue",
    baselines: Sequence[str] = ("boole", "lqgmp"),
    scene: Scene | None = None,
) -> tuple[PlanController, ProbabilityResult, dict[str, float], dict[str, float]]:
    """Linearise ``plan``, design its controller and estimate its probability of success.

    ``sim`` is the needle simulator (the Rust paths) or any :class:`~needle_py.system.System`
    (the generic paths: its finite differences, covariances, constraints and goal mass).
    ``scene`` (needle only; default ``sim.scene``) supplies the constraints and the uncertainty
    model; passing another one lets a plan made in one tissue model be judged in another.
    Returns (controller, truncated estimate, {baseline: probability}, wall times s of
    "linearisation", "design" and "baselines").
    """
    if not isinstance(sim, Simulator):
        if scene is not None:
            raise ValueError("scene: only for the needle Simulator (a system carries its own task)")
        check_system(sim)
        scene = sim
    scene = sim.scene if scene is None else scene
    t0 = time.perf_counter()
    lin = linearize(sim, plan, sensor=sensor)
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
    solver: Solver = "condensed",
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
    solver : {"condensed", "full"}
        How the validation's Monte Carlo solves the tissue (DESIGN §11; equal to round-off).
    """
    for name, value, low in (("n_candidates", n_candidates, 1), ("mc_runs", mc_runs, 0), ("validate_top", validate_top, 0)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
    if mc_runs > 0 and validate_top < 1:
        raise ValueError("validate_top: must be >= 1 when mc_runs > 0")
    check_choice("noise_model", noise_model, NOISE_MODELS)
    check_choice("mc_mode", mc_mode, NOISE_MODELS)
    check_choice("sensor", sensor, SENSORS)
    check_choice("solver", solver, SOLVERS)
    settings = {"n_candidates": int(n_candidates), "time_budget_s": float(time_budget_s), "seed": int(seed),
                "noise_model": noise_model, "sensor": sensor, "mc_runs": int(mc_runs),
                "validate_top": int(validate_top), "mc_mode": mc_mode, "rigid_planning": bool(rigid_planning),
                "refined": refine is not None, "solver": solver}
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
        plans = [refine(p, planner_sim) for p in progress_iter(plans, "refining", "plan", progress)]
    t_planning = time.perf_counter() - t0
    result = evaluate_plans(sim, plans, noise_model=noise_model, sensor=sensor, mc_runs=mc_runs,
                            validate_top=validate_top, mc_mode=mc_mode, seed=seed + 1, model_simulator=planner_sim,
                            planning=planning, progress=progress, solver=solver)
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
    solver: Solver = "condensed",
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
                "rigid_planning": bool(rebased), "refined": False, "solver": solver}
    timings: dict[str, float] = {"planning": 0.0}
    candidates: list[Candidate] = []
    timings.update({"linearisation": 0.0, "design": 0.0, "estimation": 0.0, "baselines": 0.0})
    for i, plan in enumerate(progress_iter(plans, "estimating", "plan", progress)):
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
                             keep_trajectories=50 if i == chosen else 0, progress=progress, solver=solver)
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
