"""The planner's first candidates of a scene, planned once per test run and shared by the test
modules that validate them (tests/test_experiments.py, tests/test_open_loop_estimate.py,
tests/test_montecarlo.py, tests/test_distributed.py).

Seed 0 and a 120 s budget the search ends before, on the plan count (asserted: a search cut by the
budget fails the test that asked for it). The search does not depend on
how many plans it is asked for (``RrtPlanner.solve`` stops once it has them; each plan grows from a
fresh tree in turn and is deepened after those before it), so the first ``n`` plans of a larger run
are the plans of a run asked for ``n``: a scene is planned again only when a test asks for more
plans than any before it (tests/test_planning_aim.py and the planner's own tests plan for
themselves).
"""

from __future__ import annotations

from needle_py import Scene, Simulator
from needle_py.estimation.controller import PlanController, design_controller
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import Plan, PlannerSettings, plan_candidates

#: Plans of a scene planned at the first request, the most any test asks for (the accuracy check's
#: 24 on the default scene), so a later, larger request does not plan it again.
PLAN_AT_LEAST = {"default": 24}

_PLANNED: dict[str, tuple[Scene, Simulator, list[Plan]]] = {}
_CONTROLLERS: dict[str, list[PlanController]] = {}


def first_candidates(name: str, n: int) -> tuple[Scene, Simulator, list[Plan]]:
    """The scene (``"default"``: :meth:`Scene.default`, else the built-in of that name), its
    simulator and the planner's first ``n`` plans of it."""
    if name not in _PLANNED or len(_PLANNED[name][2]) < n:
        n_ask = max(n, PLAN_AT_LEAST.get(name, 0))
        scene = Scene.default() if name == "default" else Scene.builtin(name)
        sim = Simulator(scene)
        result = plan_candidates(scene, PlannerSettings(n_ask, 120.0), seed=0, simulator=sim)
        plans = result.plans
        # The sharing above holds only for a search that ended on the plan count: one cut by the
        # 120 s budget (a slow or loaded machine) found other, fewer plans, and a test would check
        # fewer than it says. Fail loudly instead.
        assert result.status == "found" and len(plans) == n_ask, (
            f"{name}: {len(plans)} of the {n_ask} plans asked for in {result.time_used:.0f} s of the 120 s "
            f"budget ({result.status}: {result.message}); the tests need the search to end on the count"
        )
        _PLANNED[name] = (scene, sim, plans)
    scene, sim, plans = _PLANNED[name]
    return scene, sim, plans[:n]


def first_controllers(name: str, n: int) -> list[PlanController]:
    """The persistent-model controllers (tissue-frame imaging, the pipeline's linearisation and
    design in the deforming tissue) of :func:`first_candidates`' first ``n`` plans, designed once per
    test run: a plan's controller depends on the plan alone, so the first ``n`` are shared too."""
    done = _CONTROLLERS.setdefault(name, [])
    if len(done) < n:
        scene, sim, plans = first_candidates(name, n)
        done += [design_controller(linearize(sim, p), scene, "persistent") for p in plans[len(done) :]]
    return done[:n]
