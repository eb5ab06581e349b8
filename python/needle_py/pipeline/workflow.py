"""The whole method in one call: plan candidates, linearise each, give it an LQG controller, estimate
its probability of success without sampling, choose the best, validate by closed-loop Monte Carlo.

``plan_under_uncertainty(scene_or_system, ...)`` (a needle Scene, or any System of model §12) returns a
:class:`~needle_py.pipeline.results.PipelineResult`; :func:`needle_py.output.report.save_pipeline_result` writes ``report.md``, ``result.json``, ``plans.npz`` and
the figures. Every phase is timed; long phases show progress bars. What a run does is logged to this
module's logger: at INFO with ``progress`` (the command line shows it), at DEBUG without.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import Executor
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from .._util.choices import DEFAULT_SENSOR, SENSORS, Method, NoiseModel, Sensor, check_choice
from .._util.parallel import check_executor
from .._util.progress import progress_iter
from ..certification.certify import certify
from ..contract import System, check_system, runs_on_normals
from ..estimation.constraints import plan_success_probability
from ..estimation.controller import PlanController, design_controller
from ..estimation.linearization import linearize
from ..estimation.probability import ProbabilityResult
from ..planning.planner import Plan, PlannerSettings, PlanningResult, plan_candidates, plan_system
from ..refinement.sequential_convex import RefinementSettings, refine
from ..refinement.sequential_convex3 import refine3
from ..tissue.scene import Scene
from ..tissue.scene3 import Scene3
from ..tissue.simulator import SMALL_DISPLACEMENT_LIMIT, Simulator
from ..validation.montecarlo import MonteCarloRequest, monte_carlo_many, runs_in_core
from .results import Candidate, PipelineResult
from .settings import (
    CHOICE_RULES,
    EvaluationSettings,
    PipelineSettings,
    SystemPipelineSettings,
    foreign_field,
)

log = logging.getLogger(__name__)


def _progress_level(progress: bool) -> int:
    """The level of a run's progress messages: INFO when progress is shown, else DEBUG."""
    return logging.INFO if progress else logging.DEBUG


def assess_plan(
    sim: Simulator | Any,
    plan: Plan,
    noise_model: NoiseModel = "persistent",
    sensor: Sensor | str = DEFAULT_SENSOR,
    baselines: Sequence[Method] = ("boole", "lqgmp"),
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
    others: dict[str, float] = {
        m: plan_success_probability(pc, scene, method=m).probability for m in baselines
    }
    times = {"linearisation": t_lin, "design": t_design, "baselines": time.perf_counter() - t0}
    return pc, estimate, others, times


def plan_under_uncertainty(
    scene_or_system: Scene | System,
    settings: PipelineSettings | SystemPipelineSettings | None = None,
    *,
    simulator: Simulator | None = None,
    executor: Executor | None = None,
) -> PipelineResult:
    """Plan, estimate, choose and validate (the published method, end to end).

    Parameters
    ----------
    scene_or_system : Scene or System
        A needle :class:`~needle_py.tissue.scene.Scene` (planned by :class:`~needle_py.planning.planner.RrtPlanner`
        through the Rust simulator), or any :class:`~needle_py.contract.System` (planned by
        :func:`~needle_py.planning.planner.plan_system`, everything else on the generic paths, model §12).
    settings : PipelineSettings or SystemPipelineSettings, optional
        What the run is asked for (where every option is described): :class:`PipelineSettings` for a
        Scene, :class:`SystemPipelineSettings` for a System; None: that class's defaults. The other
        class is a ValueError naming its first option the problem does not take (or "settings").
    simulator : Simulator, optional
        Needle only. A simulator of the scene to reuse (deforming).
    executor : concurrent.futures.Executor, optional
        Runs the validation's Monte-Carlo chunks (a process pool, a Dask cluster's
        ``Client.get_executor()``); the results equal the local run's bit for bit.
    """
    check_executor(executor)
    if isinstance(scene_or_system, Simulator):
        raise ValueError("scene_or_system: give the needle's Scene (and its Simulator as simulator=)")
    needle = isinstance(scene_or_system, Scene)
    expected = PipelineSettings if needle else SystemPipelineSettings
    settings = expected() if settings is None else settings
    if not isinstance(settings, expected):
        if not isinstance(settings, (PipelineSettings, SystemPipelineSettings)):
            raise ValueError(f"settings: expected {expected.__name__}, got {type(settings).__name__}")
        name = foreign_field(settings, expected)
        if name == "settings":
            raise ValueError(f"settings: expected {expected.__name__}, got {type(settings).__name__}")
        raise ValueError(
            f"{name}: only for the needle simulator (a System is planned, estimated and validated on the "
            "generic paths, model §12)"
            if needle is False
            else f"{name}: only for a System (a needle Scene is planned by RrtPlanner)"
        )
    if not isinstance(scene_or_system, Scene):
        if simulator is not None:
            raise ValueError(_NEEDLE_ONLY.format(name="simulator"))
        assert isinstance(settings, SystemPipelineSettings)  # settings is an `expected` (checked above)
        return _plan_system_under_uncertainty(scene_or_system, settings, executor)
    assert isinstance(settings, PipelineSettings)  # settings is an `expected` (checked above)
    return _plan_needle_under_uncertainty(scene_or_system, settings, simulator, executor)


#: What a needle-only option given for a System says.
_NEEDLE_ONLY = (
    "{name}: only for the needle simulator (a System is planned, estimated and validated on the "
    "generic paths, model §12)"
)


def _plan_needle_under_uncertainty(
    scene: Scene, settings: PipelineSettings, simulator: Simulator | None, executor: Executor | None
) -> PipelineResult:
    """:func:`plan_under_uncertainty` for a needle Scene: :func:`plan_candidates` (refined with
    ``settings.refinement``), then :func:`evaluate_plans`."""
    s = settings
    t_start = time.perf_counter()
    sim = simulator if simulator is not None else Simulator(scene)
    if sim.rigid:
        raise ValueError("simulator: must model deformation (rigid_planning=True plans without it)")
    t0 = time.perf_counter()
    planner_sim = Simulator(scene, rigid=True) if s.rigid_planning else sim
    assert s.planner is not None  # resolved by PipelineSettings
    planning = plan_candidates(scene, s.planner, seed=s.seed, rigid=s.rigid_planning, simulator=planner_sim)
    plans = list(planning.plans)
    if s.refinement is not None:
        plans = [
            refine(p, planner_sim, s.refinement).plan
            for p in progress_iter(plans, "refining", "plan", s.progress)
        ]
    t_planning = time.perf_counter() - t0
    result = evaluate_plans(
        sim,
        plans,
        s.evaluation(s.sensor, s.solver),
        model_simulator=planner_sim,
        planning=planning,
        executor=executor,
    )
    result.timings["planning"] = t_planning
    result.timings["total"] = time.perf_counter() - t_start
    result.settings.update({**asdict(s), "refined": s.refinement is not None})
    if not s.rigid_planning:
        warn_beyond_small_displacement(sim, plans)
    return result


#: How a 3-D run's candidates are planned, as its report says.
PLANNED_BY_3D = "RRT in rigid tissue (`plan_candidates3`, kinematic, as UNC's planners)"


def plan_under_uncertainty3(
    scene: Scene3,
    planner: PlannerSettings,
    evaluation: EvaluationSettings | None = None,
    *,
    deforming: bool = False,
    refinement: RefinementSettings | None = None,
    executor: Executor | None = None,
) -> PipelineResult:
    """The method on a 3-D needle scene (model §14): candidates planned by
    :func:`~needle_py.planning.planner3.plan_candidates3` in rigid tissue, then :func:`evaluate_plans`
    on the 3-D needle as a System (:class:`~needle_py.systems.needle3.NeedleSystem3`).

    Parameters
    ----------
    scene : Scene3
    planner : PlannerSettings
        The 3-D RRT's settings (with ``aim_inside``, the default, the plans are deepened into the
        target in the rigid tissue they are planned in: :func:`~needle_py.planning.planner3.aim_inside_target3`).
        Seeded by ``evaluation.seed``.
    evaluation : EvaluationSettings, optional
        Estimation and validation (None: its defaults); a System's: ``solver`` is a ValueError
        naming it, ``certify`` runs in the core on chosen normals (model §15).
    deforming : bool
        Estimate and validate in the deforming tissue (the plans' controls replayed there, so their
        nominal paths are the deformed ones); else in the rigid kinematic tissue they were planned in.
        Its linearisation and Monte Carlo run in the core on each plan's condensed band, whose set-up
        (one solve per band dof) is the slow part: about 20 s a plan on a Med-RAD liver case.
    refinement : RefinementSettings, optional
        Refine every candidate (:func:`~needle_py.refinement.sequential_convex3.refine3` with these
        settings and ``evaluation.sensor``) in the tissue it is evaluated in, before the evaluation;
        None: no refinement.
    executor : concurrent.futures.Executor, optional
        As in :func:`evaluate_plans`.
    """
    from ..planning.planner3 import plan_candidates3
    from ..systems.needle3 import NeedleSystem3
    from ..tissue.simulator import Simulator3

    if not isinstance(scene, Scene3):
        raise ValueError(f"scene: expected a Scene3, got {type(scene).__name__}")
    if not isinstance(planner, PlannerSettings):
        raise ValueError(f"planner: expected PlannerSettings, got {type(planner).__name__}")
    evaluation = EvaluationSettings() if evaluation is None else evaluation
    if not isinstance(evaluation, EvaluationSettings):
        raise ValueError(f"evaluation: expected EvaluationSettings, got {type(evaluation).__name__}")
    if refinement is not None and not isinstance(refinement, RefinementSettings):
        raise ValueError(f"refinement: expected RefinementSettings or None, got {type(refinement).__name__}")
    t_start = time.perf_counter()
    rigid_sim = Simulator3(scene, rigid=True)
    planning = plan_candidates3(scene, planner, seed=evaluation.seed, simulator=rigid_sim, rigid=True)
    system = NeedleSystem3(Simulator3(scene, rigid=False) if deforming else rigid_sim)
    plans = [Plan.from_controls(system, p.controls) for p in planning.plans]
    t_planning = time.perf_counter() - t_start
    if refinement is not None:
        sensor = _system_sensor(system, evaluation.sensor)
        plans = [
            refine3(p, system, refinement, sensor).plan
            for p in progress_iter(plans, "refining", "plan", evaluation.progress)
        ]
    t_refinement = time.perf_counter() - t_start - t_planning
    result = evaluate_plans(system, plans, evaluation, planning=planning, executor=executor)
    result.timings["planning"] = t_planning
    if refinement is not None:
        result.timings["refinement"] = t_refinement
    result.timings["total"] = time.perf_counter() - t_start
    result.settings.update(
        {
            "planner": asdict(planner),
            "planned_by": PLANNED_BY_3D,
            "tissue": "deforming" if deforming else "rigid",
            "refined": refinement is not None,
        }
    )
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


def _plan_system_under_uncertainty(
    system: Any, settings: SystemPipelineSettings, executor: Executor | None
) -> PipelineResult:
    """:func:`plan_under_uncertainty` for a System: :func:`plan_system`, then :func:`evaluate_plans`."""
    check_system(system)
    s = settings
    sensor = _system_sensor(system, s.sensor)
    t_start = time.perf_counter()
    assert s.planner is not None  # resolved by SystemPipelineSettings
    log.log(
        _progress_level(s.progress),
        "planning %d candidates in %s (budget %d expansions%s)",
        s.n_candidates,
        type(system).__name__,
        s.planner.max_iterations,
        "" if s.time_budget_s is None else f", {s.time_budget_s:g} s",
    )
    planning = plan_system(system, s.planner, s.seed)
    t_planning = time.perf_counter() - t_start
    result = evaluate_plans(
        system, planning.plans, s.evaluation(sensor), planning=planning, executor=executor
    )
    result.timings["planning"] = t_planning
    result.timings["total"] = time.perf_counter() - t_start
    result.settings.update({**asdict(s), "sensor": sensor})
    return result


def _system_sensor(system: Any, sensor: str | None) -> str:
    """The sensor of a System: ``sensor`` if it is one of ``system.sensors``, the first by default."""
    sensors = tuple(system.sensors)
    if sensor is None:
        return sensors[0]
    return check_choice("sensor", sensor, sensors)


#: Why a System's run refuses ``certify``.
SYSTEM_CERTIFY = (
    "certify: this System's runs cannot be driven by chosen standard normals: it has its own draw_run "
    "without draws_from_normals and draw_factors (see needle_py.contract.System)"
)

#: Runs per Monte-Carlo task of a System: its runs step in Python (ms each), so short tasks keep the
#: workers balanced and the progress bar moving; the results do not depend on it.
SYSTEM_CHUNK = 64


def evaluate_plans(
    sim: Simulator | System,
    plans: Sequence[Plan],
    settings: EvaluationSettings | None = None,
    *,
    model_simulator: Simulator | None = None,
    planning: PlanningResult | None = None,
    executor: Executor | None = None,
) -> PipelineResult:
    """Assess given plans, choose the best and validate the ``settings.validate_top`` best-estimated
    ones (all by default) with ``settings.mc_runs`` closed-loop runs seeded by ``settings.seed``.

    ``sim`` is the needle simulator or any :class:`~needle_py.contract.System` (plans of its reduced
    state and controls, e.g. from :func:`~needle_py.planning.planner.plan_system` or
    :meth:`Plan.from_controls`). ``settings`` (:class:`EvaluationSettings`, where the options are
    described; None: its defaults). Needle only: ``model_simulator`` (default ``sim``) is the tissue
    model the plans are linearised and estimated in, the validation always running in ``sim``.
    ``planning`` is recorded in the result (default: the plans, as given). The validations'
    Monte-Carlo chunks go to ``executor`` as one set of tasks (this process when None), with the same
    results either way.
    """
    check_executor(executor)
    settings = EvaluationSettings() if settings is None else settings
    if not isinstance(settings, EvaluationSettings):
        raise ValueError(f"settings: expected EvaluationSettings, got {type(settings).__name__}")
    needle = isinstance(sim, Simulator)
    if needle:
        sensor: str = check_choice(
            "sensor", DEFAULT_SENSOR if settings.sensor is None else settings.sensor, SENSORS
        )
        solver = "condensed" if settings.solver is None else settings.solver
    else:
        for name, given in (("model_simulator", model_simulator), ("solver", settings.solver)):
            if given is not None:
                raise ValueError(_NEEDLE_ONLY.format(name=name))
        check_system(sim)
        if settings.certify is not None and not runs_on_normals(sim):
            raise ValueError(SYSTEM_CERTIFY)
        sensor = _system_sensor(sim, settings.sensor)
        solver = None
        _check_system_plans(sim, plans)
    t_start = time.perf_counter()
    model_sim = sim if model_simulator is None else model_simulator
    # Plans made in a rigid model of the deforming needle simulator are rebased onto it.
    rebase_onto = (
        sim
        if isinstance(sim, Simulator)
        and model_simulator is not None
        and model_simulator is not sim
        and model_simulator.rigid
        else None
    )
    rebased = rebase_onto is not None
    if planning is None:
        planning = PlanningResult(
            list(plans), "found" if plans else "no_plan", 0, 0, 0, 0.0, None, f"{len(plans)} given plans", 0
        )
    validate_top = len(plans) if settings.validate_top is None else settings.validate_top
    recorded = {
        **asdict(settings),
        "n_candidates": len(plans),
        "sensor": sensor,
        "validate_top": validate_top,
        "rigid_planning": bool(rebased) if needle else None,
        "refined": False if needle else None,
        "solver": solver,
    }
    timings: dict[str, float] = {"planning": 0.0}
    candidates: list[Candidate] = []
    timings.update({"linearisation": 0.0, "design": 0.0, "estimation": 0.0, "baselines": 0.0})
    noise_model, mc_runs, seed, progress = (
        settings.noise_model,
        settings.mc_runs,
        settings.seed,
        settings.progress,
    )
    for i, plan in enumerate(progress_iter(plans, "estimating", "plan", progress)):
        # The rigid baseline also chooses with the rigid model; it is executed in the deforming tissue.
        pc, estimate, others, times = assess_plan(
            model_sim, plan, noise_model, sensor, scene=sim.scene if isinstance(sim, Simulator) else None
        )
        for key, value in times.items():
            timings[key] += value
        timings["estimation"] += estimate.time_s
        candidates.append(
            Candidate(
                i,
                plan if rebase_onto is None else rebase(plan, rebase_onto),
                pc,
                estimate,
                others,
                times["linearisation"],
            )
        )

    by_estimate = sorted(range(len(candidates)), key=lambda i: (-candidates[i].probability, i))
    t0 = time.perf_counter()
    if settings.certify is not None:
        _certify_candidates(sim, candidates, by_estimate[: settings.certify_top], settings, executor)
    timings["certification"] = time.perf_counter() - t0
    chosen = choose(candidates, settings.choose_by)
    t0 = time.perf_counter()
    if mc_runs > 0 and candidates:
        # The chosen plan and the best-estimated others (the same as the best-estimated when the
        # estimate chooses).
        order = [i for i in [chosen, *by_estimate] if i is not None]
        order = list(dict.fromkeys(order))[:validate_top]
        log.log(
            _progress_level(progress),
            "validating %s",
            ", ".join(f"candidate #{i} (estimate {candidates[i].probability:.3f})" for i in order),
        )
        backend = {"solver": solver} if needle else {} if runs_in_core(sim) else {"chunk": SYSTEM_CHUNK}
        requests = [
            MonteCarloRequest(
                sim,
                candidates[i].plan,
                candidates[i].controller,
                mc_runs,
                seed,
                mode=settings.mc_mode,
                keep_trajectories=50 if i == chosen else 0,
                **backend,
            )
            for i in order
        ]
        for i, mc in zip(order, monte_carlo_many(requests, executor, progress), strict=True):
            candidates[i] = replace(candidates[i], validation=mc)
    timings["validation"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    scene = sim.scene if isinstance(sim, Simulator) else getattr(sim, "scene", None)
    return PipelineResult(scene, candidates, chosen, planning, timings, recorded, sim)


def _certify_candidates(
    sim: Simulator | System,
    candidates: list[Candidate],
    order: Sequence[int],
    settings: EvaluationSettings,
    executor: Executor | None,
) -> None:
    """Certify ``candidates[i]`` for i in ``order`` with ``settings.certify``, in place."""
    assert settings.certify is not None
    for i in order:
        c = candidates[i]
        log.log(
            _progress_level(settings.progress), "certifying candidate #%d (estimate %.3f)", i, c.probability
        )
        candidates[i] = replace(c, certificate=certify(sim, c.plan, c.controller, settings.certify, executor))


def choose(candidates: Sequence[Candidate], rule: str = "estimate") -> int | None:
    """Index of the chosen candidate: the highest truncated estimate (``"estimate"``), or the highest
    certified lower bound among the certified ones (``"certified_lower"``, ties to the higher
    estimate); the first on ties; None without candidates (or, by the lower bound, without a
    certified one)."""
    check_choice("choose_by", rule, CHOICE_RULES)
    if rule == "estimate":
        pool = list(range(len(candidates)))
        key = [(c.probability, c.probability) for c in candidates]
    else:
        pool = [i for i, c in enumerate(candidates) if c.certificate is not None]
        key = [
            (c.certificate.lower if c.certificate is not None else -1.0, c.probability) for c in candidates
        ]
    return max(pool, key=lambda i: (*key[i], -i)) if pool else None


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
    states = [
        carriers[0],
        *(sim.with_reduced(s, x) for s, x in zip(carriers[1:], plan.reduced[1:], strict=True)),
    ]
    return Plan(plan.controls, plan.reduced, states)
