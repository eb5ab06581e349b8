"""The whole method in one call: plan candidates, linearise each, give it an LQG controller, estimate
its probability of success without sampling, choose the best, validate by closed-loop Monte Carlo.

``plan_under_uncertainty(scene_or_system, ...)`` (a needle Scene, or any System of model §12) returns a
:class:`~needle_py.pipeline.results.PipelineResult`; :func:`needle_py.output.report.save_pipeline_result` writes ``report.md``, ``result.json``, ``plans.npz`` and
the figures. Every phase is timed; long phases show progress bars.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import replace
from typing import Any

import numpy as np

from .._util.choices import (
    DEFAULT_SENSOR,
    NOISE_MODELS,
    SENSORS,
    SOLVERS,
    NoiseModel,
    Sensor,
    Solver,
    check_choice,
)
from .._util.parallel import check_executor
from .._util.progress import progress_iter
from ..contract import System, check_system
from ..estimation.constraints import plan_success_probability
from ..estimation.controller import PlanController, design_controller
from ..estimation.linearization import linearize
from ..estimation.probability import ProbabilityResult
from ..planning.planner import (
    Plan,
    PlannerSettings,
    PlanningResult,
    SystemPlannerSettings,
    plan_candidates,
    plan_system,
)
from ..tissue.scene import Scene
from ..tissue.simulator import SMALL_DISPLACEMENT_LIMIT, Simulator
from ..validation.montecarlo import MonteCarloRequest, monte_carlo_many
from .results import Candidate, PipelineResult


def assess_plan(
    sim: Simulator | Any,
    plan: Plan,
    noise_model: NoiseModel = "persistent",
    sensor: Sensor | str = DEFAULT_SENSOR,
    baselines: Sequence[str] = ("boole", "lqgmp"),
    scene: Scene | None = None,
) -> tuple[PlanController, ProbabilityResult, dict[str, float], dict[str, float]]:
    """Linearise ``plan``, design its controller and estimate its probability of success.

    ``sim`` is the needle simulator (the Rust paths) or any :class:`~needle_py.contract.System`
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
    scene_or_system: Scene | System,
    n_candidates: int = 20,
    time_budget_s: float = 60.0,
    seed: int = 0,
    *,
    noise_model: NoiseModel = "persistent",
    sensor: Sensor | str | None = None,
    mc_runs: int = 2000,
    validate_top: int = 3,
    mc_mode: NoiseModel = "persistent",
    rigid_planning: bool = False,
    simulator: Simulator | None = None,
    progress: bool = False,
    refine: Callable[[Plan, Simulator], Plan] | None = None,
    solver: Solver | None = None,
    planner: SystemPlannerSettings | None = None,
    executor: Executor | None = None,
    aim_inside: bool | None = None,
) -> PipelineResult:
    """Plan, estimate, choose and validate (the published method, end to end).

    Parameters
    ----------
    scene_or_system : Scene or System
        A needle :class:`~needle_py.tissue.scene.Scene` (planned by :class:`~needle_py.planning.planner.RrtPlanner`
        through the Rust simulator), or any :class:`~needle_py.contract.System` (planned by
        :func:`~needle_py.planning.planner.plan_system`, everything else on the generic paths, model §12).
    n_candidates : int
        Distinct candidate plans wanted from the RRT, >= 1.
    time_budget_s : float
        Planner's wall-time budget, s.
    seed : int
        Seeds the planner; the Monte-Carlo runs use ``seed + 1``.
    noise_model : {"persistent", "per_stage"}
        Model the controller and the estimate are built on.
    sensor : str, optional
        The needle's "world" (default, :data:`~needle_py._util.choices.DEFAULT_SENSOR`) or "tissue"; one of ``system.sensors`` for a System (default
        the first).
    mc_runs : int
        Closed-loop runs per validated plan (0: no validation).
    validate_top : int
        How many of the best-estimated candidates to validate (>= 1 when mc_runs > 0).
    mc_mode : {"persistent", "per_stage"}
        How the Monte Carlo draws the persistent parameters.
    rigid_planning : bool
        Needle only. Plan, linearise and estimate in rigid tissue (the baseline that ignores
        deformation); the validation still runs in the deforming tissue.
    simulator : Simulator, optional
        Needle only. A simulator of ``scene`` to reuse.
    refine : callable, optional
        Needle only. ``refine(plan, sim) -> plan`` applied to every candidate before it is assessed.
    solver : {"condensed", "full"}, optional
        Needle only (default "condensed"). How the validation's Monte Carlo solves the tissue
        (model §11; equal to round-off).
    planner : SystemPlannerSettings, optional
        System only: the RRT's settings (default ``SystemPlannerSettings()``); its ``n_plans`` and
        ``time_budget_s`` are replaced by ``n_candidates`` and ``time_budget_s``.
    executor : concurrent.futures.Executor, optional
        Runs the validation's Monte-Carlo chunks (a process pool, a Dask cluster's
        ``Client.get_executor()``); the results equal the local run's bit for bit.
    aim_inside : bool, optional
        Needle only. Deepen the plans into the target (:attr:`~needle_py.planning.planner.PlannerSettings.aim_inside`;
        None: its default, on).

    A needle-only option given for a System, or ``planner`` for a Scene, is a ValueError naming it.
    """
    for name, value, low in (
        ("n_candidates", n_candidates, 1),
        ("mc_runs", mc_runs, 0),
        ("validate_top", validate_top, 0),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name}: must be an integer >= {low}, got {value!r}")
    if mc_runs > 0 and validate_top < 1:
        raise ValueError("validate_top: must be >= 1 when mc_runs > 0")
    check_choice("noise_model", noise_model, NOISE_MODELS)
    check_choice("mc_mode", mc_mode, NOISE_MODELS)
    check_executor(executor)
    if isinstance(scene_or_system, Simulator):
        raise ValueError("scene_or_system: give the needle's Scene (and its Simulator as simulator=)")
    if not isinstance(scene_or_system, Scene):
        _refuse_needle_options(
            rigid_planning=rigid_planning,
            simulator=simulator,
            refine=refine,
            solver=solver,
            aim_inside=aim_inside,
        )
        return _plan_system_under_uncertainty(
            scene_or_system,
            n_candidates,
            time_budget_s,
            seed,
            noise_model,
            sensor,
            mc_runs,
            validate_top,
            mc_mode,
            progress,
            planner,
            executor,
        )
    if planner is not None:
        raise ValueError("planner: only for a System (a needle Scene is planned by RrtPlanner)")
    scene = scene_or_system
    sensor = DEFAULT_SENSOR if sensor is None else sensor
    solver = "condensed" if solver is None else solver
    aim_inside = PlannerSettings.aim_inside if aim_inside is None else aim_inside
    check_choice("sensor", sensor, SENSORS)
    check_choice("solver", solver, SOLVERS)
    settings = {
        "n_candidates": int(n_candidates),
        "time_budget_s": float(time_budget_s),
        "seed": int(seed),
        "noise_model": noise_model,
        "sensor": sensor,
        "mc_runs": int(mc_runs),
        "validate_top": int(validate_top),
        "mc_mode": mc_mode,
        "rigid_planning": bool(rigid_planning),
        "refined": refine is not None,
        "solver": solver,
        "aim_inside": aim_inside,
    }
    t_start = time.perf_counter()
    sim = simulator if simulator is not None else Simulator(scene)
    if sim.rigid:
        raise ValueError("simulator: must model deformation (rigid_planning=True plans without it)")
    t0 = time.perf_counter()
    planner_sim = Simulator(scene, rigid=True) if rigid_planning else sim
    planning = plan_candidates(
        scene,
        n_candidates,
        time_budget_s,
        seed,
        rigid=rigid_planning,
        simulator=planner_sim,
        progress=progress,
        aim_inside=aim_inside,
    )
    plans = list(planning.plans)
    if refine is not None:
        plans = [refine(p, planner_sim) for p in progress_iter(plans, "refining", "plan", progress)]
    t_planning = time.perf_counter() - t0
    result = evaluate_plans(
        sim,
        plans,
        noise_model=noise_model,
        sensor=sensor,
        mc_runs=mc_runs,
        validate_top=validate_top,
        mc_mode=mc_mode,
        seed=seed + 1,
        model_simulator=planner_sim,
        planning=planning,
        progress=progress,
        solver=solver,
        executor=executor,
    )
    result.timings["planning"] = t_planning
    result.timings["total"] = time.perf_counter() - t_start
    result.settings.update(settings)
    if not rigid_planning:
        warn_beyond_small_displacement(sim, plans)
    return result


def warn_beyond_small_displacement(sim: Simulator, plans: Sequence[Plan]) -> None:
    """A warning when a plan's tissue moves beyond the linear-elastic model's range
    (:data:`~needle_py.tissue.simulator.SMALL_DISPLACEMENT_LIMIT`): its estimates are unreliable there."""
    fractions = [sim.displacement_fraction(p.states[-1]) for p in plans if p.states]
    if fractions and max(fractions) > SMALL_DISPLACEMENT_LIMIT:
        k = int(np.argmax(fractions))
        warnings.warn(
            f"scene {sim.scene.name!r}: the tissue's largest displacement along plan {k} is "
            f"{max(fractions):.0%} of its smaller side, beyond the small-strain model's range "
            f"({SMALL_DISPLACEMENT_LIMIT:.0%}); its estimates and plans are unreliable (hold the tissue "
            f"on more edges or make it stiffer)",
            stacklevel=2,
        )


def _refuse_needle_options(**given: Any) -> None:
    """A ValueError naming the first needle-only option given (not None / False) for a System."""
    for name, value in given.items():
        if value is not None and value is not False:
            raise ValueError(
                f"{name}: only for the needle simulator (a System is planned, estimated and "
                f"validated on the generic paths, model §12)"
            )


def _plan_system_under_uncertainty(
    system: Any,
    n_candidates: int,
    time_budget_s: float,
    seed: int,
    noise_model: NoiseModel,
    sensor: str | None,
    mc_runs: int,
    validate_top: int,
    mc_mode: NoiseModel,
    progress: bool,
    planner: SystemPlannerSettings | None,
    executor: Executor | None,
) -> PipelineResult:
    """:func:`plan_under_uncertainty` for a System: :func:`plan_system`, then :func:`evaluate_plans`."""
    check_system(system)
    sensor = _system_sensor(system, sensor)
    if planner is not None and not isinstance(planner, SystemPlannerSettings):
        raise ValueError(f"planner: expected SystemPlannerSettings, got {type(planner).__name__}")
    settings_rrt = replace(
        SystemPlannerSettings() if planner is None else planner,
        n_plans=int(n_candidates),
        time_budget_s=time_budget_s,
    )
    t_start = time.perf_counter()
    if progress:
        print(f"planning {n_candidates} candidates in {type(system).__name__} (budget {time_budget_s:g} s)")
    planning = plan_system(system, settings_rrt, seed)
    t_planning = time.perf_counter() - t_start
    result = evaluate_plans(
        system,
        planning.plans,
        noise_model=noise_model,
        sensor=sensor,
        mc_runs=mc_runs,
        validate_top=validate_top,
        mc_mode=mc_mode,
        seed=seed + 1,
        planning=planning,
        progress=progress,
        executor=executor,
    )
    result.timings["planning"] = t_planning
    result.timings["total"] = time.perf_counter() - t_start
    result.settings.update(
        {
            "n_candidates": int(n_candidates),
            "time_budget_s": float(time_budget_s),
            "seed": int(seed),
            "planner": {
                k: getattr(settings_rrt, k)
                for k in ("max_iterations", "max_stages", "n_controls", "min_final_distance")
            },
        }
    )
    return result


def _system_sensor(system: Any, sensor: str | None) -> str:
    """The sensor of a System: ``sensor`` if it is one of ``system.sensors``, the first by default."""
    sensors = tuple(system.sensors)
    if sensor is None:
        return sensors[0]
    return check_choice("sensor", sensor, sensors)


#: Runs per Monte-Carlo task of a System: its runs step in Python (ms each), so short tasks keep the
#: workers balanced and the progress bar moving; the results do not depend on it.
SYSTEM_CHUNK = 64


def evaluate_plans(
    sim: Simulator | System,
    plans: Sequence[Plan],
    *,
    noise_model: NoiseModel = "persistent",
    sensor: Sensor | str | None = None,
    mc_runs: int = 2000,
    validate_top: int | None = None,
    mc_mode: NoiseModel = "persistent",
    seed: int = 1,
    model_simulator: Simulator | None = None,
    planning: PlanningResult | None = None,
    progress: bool = False,
    solver: Solver | None = None,
    executor: Executor | None = None,
) -> PipelineResult:
    """Assess given plans, choose the best and validate the ``validate_top`` best-estimated ones
    (all by default) with ``mc_runs`` closed-loop runs seeded by ``seed``.

    ``sim`` is the needle simulator or any :class:`~needle_py.contract.System` (plans of its reduced
    state and controls, e.g. from :func:`~needle_py.planning.planner.plan_system` or
    :meth:`Plan.from_controls`). ``sensor`` defaults to the needle's :data:`~needle_py._util.choices.DEFAULT_SENSOR`, or the system's first.
    Needle only: ``model_simulator`` (default ``sim``) is the tissue model the plans are linearised
    and estimated in, the validation always running in ``sim``; ``solver`` (default "condensed").
    The validations' Monte-Carlo chunks go to ``executor`` as one set of tasks (this process when
    None), with the same results either way.
    """
    check_executor(executor)
    needle = isinstance(sim, Simulator)
    if needle:
        sensor = DEFAULT_SENSOR if sensor is None else sensor
        solver = "condensed" if solver is None else solver
    else:
        _refuse_needle_options(model_simulator=model_simulator, solver=solver)
        check_system(sim)
        sensor = _system_sensor(sim, sensor)
        _check_system_plans(sim, plans)
    t_start = time.perf_counter()
    model_sim = sim if model_simulator is None else model_simulator
    rebased = needle and model_sim is not sim and model_sim.rigid
    if planning is None:
        planning = PlanningResult(
            list(plans), "found" if plans else "no_plan", 0, 0, 0, 0.0, None, f"{len(plans)} given plans", 0
        )
    validate_top = len(plans) if validate_top is None else validate_top
    settings = {
        "n_candidates": len(plans),
        "seed": int(seed),
        "noise_model": noise_model,
        "sensor": sensor,
        "mc_runs": int(mc_runs),
        "validate_top": int(validate_top),
        "mc_mode": mc_mode,
        "rigid_planning": bool(rebased) if needle else None,
        "refined": False if needle else None,
        "solver": solver,
    }
    timings: dict[str, float] = {"planning": 0.0}
    candidates: list[Candidate] = []
    timings.update({"linearisation": 0.0, "design": 0.0, "estimation": 0.0, "baselines": 0.0})
    for i, plan in enumerate(progress_iter(plans, "estimating", "plan", progress)):
        # The rigid baseline also chooses with the rigid model; it is executed in the deforming tissue.
        pc, estimate, others, times = assess_plan(
            model_sim, plan, noise_model, sensor, scene=sim.scene if needle else None
        )
        for key, value in times.items():
            timings[key] += value
        timings["estimation"] += estimate.time_s
        candidates.append(
            Candidate(i, rebase(plan, sim) if rebased else plan, pc, estimate, others, times["linearisation"])
        )

    chosen = None
    if candidates:
        chosen = max(range(len(candidates)), key=lambda i: (candidates[i].probability, -i))
    t0 = time.perf_counter()
    if mc_runs > 0 and candidates:
        order = sorted(range(len(candidates)), key=lambda i: (-candidates[i].probability, i))[:validate_top]
        if progress:
            print(
                "validating "
                + ", ".join(f"candidate #{i} (estimate {candidates[i].probability:.3f})" for i in order)
            )
        backend = {"solver": solver} if needle else {"chunk": SYSTEM_CHUNK}
        requests = [
            MonteCarloRequest(
                sim,
                candidates[i].plan,
                candidates[i].controller,
                mc_runs,
                seed,
                mode=mc_mode,
                keep_trajectories=50 if i == chosen else 0,
                **backend,
            )
            for i in order
        ]
        for i, mc in zip(order, monte_carlo_many(requests, executor, progress)):
            c = candidates[i]
            candidates[i] = Candidate(
                c.index, c.plan, c.controller, c.estimate, c.baselines, c.linearisation_s, mc
            )
    timings["validation"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    scene = sim.scene if needle else getattr(sim, "scene", None)
    return PipelineResult(scene, candidates, chosen, planning, timings, settings, sim)


def _check_system_plans(system: Any, plans: Sequence[Plan]) -> None:
    """Every plan a :class:`Plan` of the system's sizes: controls (T, n_u), reduced (T+1, n_x), T+1 states."""
    n_x, n_u = len(system.state_names), len(system.control_names)
    for i, p in enumerate(plans):
        if not isinstance(p, Plan):
            raise ValueError(f"plans[{i}]: expected a Plan, got {type(p).__name__}")
        T = len(p.controls)
        if np.shape(p.controls) != (T, n_u) or np.shape(p.reduced) != (T + 1, n_x) or len(p.states) != T + 1:
            raise ValueError(
                f"plans[{i}]: expected controls ({T}, {n_u}), reduced ({T + 1}, {n_x}) and {T + 1} states, "
                f"got {np.shape(p.controls)}, {np.shape(p.reduced)} and {len(p.states)}"
            )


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
