"""
Quickstart: the whole method on a scene
=======================================

Plan candidate insertions with the RRT, linearise each, design its LQG controller, estimate its
probability of success with truncated Gaussians, and validate the best by closed-loop Monte Carlo
in the deforming tissue (model §1). The ``small`` built-in scene (50 × 40 mm, one vessel) keeps this
to seconds; ``Scene.default()`` with the defaults is the real run (``needle-plan demo``).
"""

import tempfile
from pathlib import Path

import matplotlib.pyplot as plt

from needle_py import PipelineSettings, Scene, plan_under_uncertainty, save_pipeline_result

scene = Scene.builtin("small")
result = plan_under_uncertainty(scene, PipelineSettings(n_candidates=4, seed=0, mc_runs=300, validate_top=2))

# %%
# Every candidate has an estimate; the validated ones also have a Monte-Carlo rate with its 95 %
# Wilson interval. ``ranking()`` says whether the estimate ranked the validated ones right.
for c in result.candidates:
    mc = c.validation
    line = f"#{c.index}: {c.plan.n_stages} stages, estimate {c.probability:.3f}"
    if mc is not None:
        line += f", Monte Carlo {mc.success_rate:.3f} [{mc.interval[0]:.3f}, {mc.interval[1]:.3f}]"
    print(line)
consistent, message = result.ranking()
print("chosen:", result.best.index)
print(message)

# %%
# ``save_pipeline_result`` writes the report, ``result.json``, the plans and the figures; here the
# chosen plan's uncertainty figure: 2σ a-priori tip ellipses and Monte-Carlo trajectories.
out = Path(tempfile.mkdtemp())
files = save_pipeline_result(result, out)
print("\n".join(sorted(p.name for p in out.iterdir())))
fig = plt.figure(figsize=(12, 4))
ax = fig.add_axes((0, 0, 1, 1))
ax.imshow(plt.imread(files["uncertainty"]))
ax.set_axis_off()
