"""The open-loop estimate against open-loop Monte Carlo (README, "Open loop, estimated and chosen"):
the planner's candidates (seed 0) of the default scene (10) and of each suite scene (3), tissue-frame
linearisation, persistent model, 1,000 open-loop runs each. Prints the truncated estimate's MAE,
bias, spread and largest error over the plans, Boole's and LQG-MP's MAE, and how far the
closed-loop estimate taken for the open loop is off on average. About 3 minutes on 2 cores.

    .venv/bin/python scripts/open_loop_accuracy.py
"""

import numpy as np

from needle_py import Scene, Simulator
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import PlannerSettings, plan_candidates
from needle_py.tissue.scene import suite_scene_names
from needle_py.validation.montecarlo import monte_carlo

errs = {m: [] for m in ("truncated", "boole", "lqgmp")}
closed_err = []
worst = (0, "")
for name, n in [("default", 10)] + [(s, 3) for s in suite_scene_names()]:
    scene = Scene.builtin(name)
    sim = Simulator(scene)
    plans = plan_candidates(scene, PlannerSettings(n, 60), seed=0, simulator=sim).plans
    for plan in plans:
        ctl = design_controller(linearize(sim, plan), scene)
        mc = monte_carlo(sim, plan, ctl, 1000, seed=1, loop="open").success_rate
        for m in errs:
            e = plan_success_probability(ctl, scene, m, loop="open").probability - mc
            errs[m].append(e)
            if m == "truncated" and abs(e) > abs(worst[0]):
                worst = (e, name)
        closed_err.append(plan_success_probability(ctl, scene, "truncated").probability - mc)
    print(
        name,
        len(plans),
        "running truncated MAE",
        round(100 * np.mean(np.abs(errs["truncated"])), 1),
        flush=True,
    )
t = np.array(errs["truncated"])
print(
    "plans",
    len(t),
    "truncated MAE",
    round(100 * np.abs(t).mean(), 1),
    "bias",
    round(100 * t.mean(), 1),
    "spread",
    round(100 * t.std(ddof=1), 1),
    "worst",
    round(100 * worst[0], 1),
    worst[1],
)
print(
    "boole MAE",
    round(100 * np.abs(errs["boole"]).mean(), 1),
    "lqgmp MAE",
    round(100 * np.abs(errs["lqgmp"]).mean(), 1),
    "closed-loop estimate for open loop: mean error",
    round(100 * np.mean(closed_err), 1),
)
