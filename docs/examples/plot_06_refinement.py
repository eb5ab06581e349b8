"""
Refinement: pushing a plan away from its obstacles
==================================================

A planner's candidate passes where it first found a way. Chance-constrained refinement (model §10)
corrects its nominal controls by sequential convex programming: each iteration maximises the margin,
in standard deviations of the closed loop's a-priori distribution, by which the plan clears every
obstacle and lands in the target; the corrected plan is rolled out in the full simulator and kept
only if its estimated probability of success improves. Both plans are then validated by the same
Monte-Carlo runs.
"""

import matplotlib.pyplot as plt

from needle_py import PlannerSettings, RefinementSettings, Scene, Simulator, plan_candidates, refine
from needle_py.output.plots import draw_scene
from needle_py.pipeline import assess_plan
from needle_py.validation import monte_carlo

scene = Scene.builtin("small")
sim = Simulator(scene)
plans = plan_candidates(scene, PlannerSettings(n_plans=3, time_budget_s=60), seed=0, simulator=sim).plans
estimates = [assess_plan(sim, p, sensor="tissue")[1].probability for p in plans]
plan = plans[min(range(len(plans)), key=estimates.__getitem__)]  # the weakest candidate

refined = refine(plan, sim, RefinementSettings(max_iterations=4))
print(f"{refined.status}: {refined.message}")
n = len(refined.iterations)
print(f"estimate {refined.initial_probability:.3f} -> {refined.probability:.3f} in {n} iterations")

# %%
# The same 300 runs (same seed: common random numbers) for both plans.
for name, p in (("original", refined.initial_plan), ("refined", refined.plan)):
    controller = assess_plan(sim, p, sensor="tissue")[0]
    mc = monte_carlo(sim, p, controller, 300, seed=1)
    print(f"{name}: Monte Carlo {mc.success_rate:.3f} [{mc.interval[0]:.3f}, {mc.interval[1]:.3f}]")

fig, ax = plt.subplots(figsize=(7, 5))
draw_scene(ax, scene)
ax.plot(*refined.initial_plan.reduced[:, :2].T, "--", color="0.3", label="original")
ax.plot(*refined.plan.reduced[:, :2].T, color="tab:purple", lw=2, label="refined")
ax.legend()
ax.set_title("tip paths in the tissue frame (mm)")
