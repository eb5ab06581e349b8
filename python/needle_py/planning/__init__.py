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
:func:`load_plans` (``plans.npz``). In 3-D, :func:`plan_candidates3` and :class:`RrtPlanner3`
plan :class:`Plan3` (controls (T, 3)) through a :class:`~needle_py.tissue.Simulator3`, and
:func:`aim_inside_target3` deepens them as :func:`aim_inside_target` does in 2-D.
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
from .planner3 import Plan3, RrtPlanner3, aim_inside_target3, plan_candidates3

__all__ = [
    "AIM_TAIL_STAGES",
    "PLANS_FORMAT",
    "ControlRanges",
    "Plan",
    "Plan3",
    "PlannerSettings",
    "PlanningResult",
    "RrtPlanner",
    "RrtPlanner3",
    "Status",
    "SystemPlannerSettings",
    "aim_inside_target",
    "aim_inside_target3",
    "load_plans",
    "path_distance",
    "plan_candidates",
    "plan_candidates3",
    "plan_system",
    "replay",
    "save_plans",
    "write_plans",
]
