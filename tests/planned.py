"""The planner's first candidates of a scene, planned once per test run and shared by the test
modules that validate them (tests/test_experiments.py, tests/test_open_loop_estimate.py,
tests/test_montecarlo.py, tests/test_distributed.py).

Seed 0 and a 120 s budget the search ends before, on the plan count. The search does not depend on
how many plans it is asked for (``RrtPlanner.solve`` stops once it has them; each plan grows from a
fresh tree in turn and is deepened after those before it), so the first ``n`` plans of a larger run
are the plans of a run asked for ``n``: a scene is planned again only when a test asks for more
plans than any before it (tests/test_planning_aim.py and the planner's own tests plan for
themselves).
"""

from __future__ import annotations

from needle_py import Scene, Simulator
from needle_py.planning.planner import Plan, PlannerSettings, plan_candidates

_PLANNED: dict[str, tuple[Scene, Simulator, list[Plan]]] = {}


def first_candidates(name: str, n: int) -> tuple[Scene, Simulator, list[Plan]]:
    """The scene (``"default"``: :meth:`Scene.default`, else the built-in of that name), its
    simulator and the planner's first ``n`` plans of it."""
    if name not in _PLANNED or len(_PLANNED[name][2]) < n:
        scene = Scene.default() if name == "default" else Scene.builtin(name)
        sim = Simulator(scene)
        plans = plan_candidates(scene, PlannerSettings(n, 120.0), seed=0, simulator=sim).plans
        assert len(plans) == n, (name, n, len(plans))
        _PLANNED[name] = (scene, sim, plans)
    scene, sim, plans = _PLANNED[name]
    return scene, sim, plans[:n]
