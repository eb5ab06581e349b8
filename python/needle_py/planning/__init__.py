"""Candidate plans: an RRT over the simulator from the entry into the target (the needle), or over
any :class:`~needle_py.contract.System`.

>>> from needle_py.planning import PlannerSettings, plan_candidates
>>> from needle_py.tissue import Scene
>>> found = plan_candidates(Scene.builtin("small"), 2, 20.0, 0)   # doctest: +SKIP
>>> [plan.n_stages for plan in found.plans]                        # doctest: +SKIP

A :class:`Plan` holds the nominal controls (T, 2) and the T + 1 states they reach;
:class:`PlanningResult` says how the search ended (:class:`Status`). :class:`RrtPlanner` is the
search with its :class:`PlannerSettings`; :func:`plan_system` plans a System with
:class:`SystemPlannerSettings`. Plans are saved and loaded with :func:`save_plans` and
:func:`load_plans` (``plans.npz``).
"""

from .planner import (
    AIM_TAIL_STAGES,
    PLANS_FORMAT,
    ControlRanges,
    Plan,
    PlannerSettings,
    PlanningResult,
    RrtPlanner,
    Status,
    SystemPlannerSettings,
    aim_inside_target,
    load_plans,
    path_distance,
    plan_candidates,
    plan_system,
    replay,
    save_plans,
    write_plans,
)

__all__ = [
    "AIM_TAIL_STAGES",
    "PLANS_FORMAT",
    "ControlRanges",
    "Plan",
    "PlannerSettings",
    "PlanningResult",
    "RrtPlanner",
    "Status",
    "SystemPlannerSettings",
    "aim_inside_target",
    "load_plans",
    "path_distance",
    "plan_candidates",
    "plan_system",
    "replay",
    "save_plans",
    "write_plans",
]
