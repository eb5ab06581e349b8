"""
The manipulation scenario: moving tissue onto a needle
======================================================

The RSS 2011 paper's second scenario (model §12), built on scikit-fem: a gripper moves a patch of a
neo-Hookean tissue slice so that a stiff lesion comes onto a fixed biopsy needle's line while a
vessel's landmarks stay out of the needle's corridor. It runs through the generic planner,
linearisation, LQG, estimator and Monte Carlo by the ``System`` contract alone. Needs the
``manipulation`` extra (``pip install ".[manipulation]"`` in a clone).
"""

import tempfile
from pathlib import Path

import matplotlib.pyplot as plt

from needle_py.output.plots import save_manipulation_figure
from needle_py.pipeline import assess_plan
from needle_py.planning import SystemPlannerSettings, plan_system
from needle_py.systems import ManipulationSimulator
from needle_py.validation import monte_carlo

sim = ManipulationSimulator()  # ManipulationScene.default()
print("reduced state:", *sim.state_names[:4], "...", *sim.state_names[-2:])
settings = SystemPlannerSettings(n_plans=1, max_iterations=200, max_stages=4, n_controls=4)
plan = plan_system(sim, settings, seed=1).plans[0]
print(f"plan: {plan.n_stages} stages; gripper moves (mm):")
print(plan.controls.round(2))

# %%
# Estimate and validate the plan (a small Monte Carlo: a manipulation step is a Newton solve).
controller, estimate, baselines, _ = assess_plan(sim, plan, sensor="image")
mc = monte_carlo(sim, plan, controller, 40, seed=7)
print(f"estimate {estimate.probability:.3f}")
print(f"baselines: Boole {baselines['boole']:.3f}, LQG-MP {baselines['lqgmp']:.3f}")
lo, hi = mc.interval
print(f"Monte Carlo {mc.success_rate:.3f} [{lo:.3f}, {hi:.3f}] over {mc.n_runs} runs")

out = Path(tempfile.mkdtemp()) / "slice.png"
path = save_manipulation_figure(out, sim, plan.states[-1], path_states=plan.states)
image = plt.imread(path)
fig = plt.figure(figsize=(9, 9 * image.shape[0] / image.shape[1]))
ax = fig.add_axes((0, 0, 1, 1))
ax.imshow(image)
ax.set_axis_off()
