"""The aim-inside study in 3-D (docs/model.md §9, "Aiming inside the target"): on ``block3d``, for
seeds 1-3, the method (``plan_under_uncertainty3``: 4 plans planned in rigid tissue, 300 closed-loop
runs each, the default sensor) with the plans stopped at the target's rim and deepened into it. Prints
each plan's final target margin, the estimates and validated success rates, and the chosen plan's.
About 1.5 minutes on 2 cores.

    .venv/bin/python scripts/aim_inside_study3d.py
"""

from dataclasses import replace

import numpy as np

from needle_py.pipeline.settings import EvaluationSettings
from needle_py.pipeline.workflow import plan_under_uncertainty3
from needle_py.planning import PlannerSettings
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3

scene = Scene3.builtin("block3d")
sim = Simulator3(scene, rigid=True)
settings = PlannerSettings(n_plans=4, time_budget_s=None, max_iterations=6000, max_tree_iterations=1000)
for seed in (1, 2, 3):
    for aim in (False, True):
        r = plan_under_uncertainty3(
            scene, replace(settings, aim_inside=aim), EvaluationSettings(mc_runs=300, seed=seed)
        )
        margins = sim.target_margin(np.array([c.plan.reduced[-1, :3] for c in r.candidates]))
        rates = [c.validation.success_rate if c.validation else float("nan") for c in r.candidates]
        chosen = r.candidates[r.chosen] if r.chosen is not None else None
        print(
            f"seed {seed} aim_inside {aim}: margins {np.round(margins, 2)} mm (mean {margins.mean():.2f}); "
            f"estimates {np.round([c.probability for c in r.candidates], 3)}; validated {np.round(rates, 3)}; "
            + (
                f"chosen {r.chosen}: estimate {chosen.probability:.3f}, validated "
                f"{chosen.validation.success_rate:.3f} {np.round(chosen.validation.interval, 3)}"
                if chosen is not None and chosen.validation is not None
                else "none chosen"
            )
            + f"; planning {r.timings['planning']:.1f} s",
            flush=True,
        )
