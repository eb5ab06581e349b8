"""
A scene from a label image
==========================

Segmentations come as label images: one integer per pixel. ``Scene.from_labels`` traces each
region by marching squares, simplifies the outlines to a tolerance in mm, holds the tissue's far
side fixed and moves the entry onto the outline (model §3). Here the label image is made by hand: a
60 × 40 mm slice at 0.5 mm pixels, a vessel (label 2) and a lesion (label 3). A NIfTI volume works
the same way through ``load_label_slice`` (see the scenes page).
"""

import matplotlib.pyplot as plt
import numpy as np

from needle_py import PipelineSettings, Scene, plan_under_uncertainty
from needle_py.output.plots import draw_scene

spacing = (0.5, 0.5)  # mm per pixel along x (axis 0) and y (axis 1)
x, y = np.meshgrid(np.arange(120) * 0.5 + 0.25, np.arange(80) * 0.5 + 0.25, indexing="ij")
labels = np.ones((120, 80), np.int16)  # 1: tissue
labels[np.hypot(x - 28, y - 23) < 3.0] = 2  # a vessel across the straight path
labels[np.hypot(x - 46, y - 20) < 3.0] = 3  # the lesion, the target

scene = Scene.from_labels(
    labels,
    spacing,
    (0.0, 0.0),
    tissue=1,
    obstacles={2: "vessel"},
    target=3,
    entry=(0.0, 20.0),
    heading=0.0,
    element_size=2.0,  # mm; the default follows the pixels, finer and slower
)
print(f"about {scene.tissue.estimated_node_count} nodes; tissue {len(scene.tissue.polygon)} vertices")
print("fixed edges", scene.tissue.fixed_edges)
print("obstacles", [o.name for o in scene.obstacles], "| target", len(scene.target.polygon), "vertices")

fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
left.imshow(labels.T, origin="lower", extent=(0, 60, 0, 40), cmap="viridis")
left.set_title("label image")
draw_scene(right, scene)
right.set_title("traced scene (tissue frame, mm)")

# %%
# The scene is an ordinary one: it runs through the whole method (``scene.to_toml(path)`` writes it
# for ``needle-plan run``).
result = plan_under_uncertainty(scene, PipelineSettings(n_candidates=3, seed=0, mc_runs=200, validate_top=1))
best = result.best
print(
    f"chosen #{best.index}: estimate {best.probability:.3f}, Monte Carlo {best.validation.success_rate:.3f}"
)
