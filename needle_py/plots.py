"""Figures: the scene in the world, with the deformed mesh, the moved anatomy and the needle."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from ._io import atomic_path

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from .simulator import Simulator, State


def _densify(polygon: NDArray[np.float64], step: float = 0.5) -> NDArray[np.float64]:
    """Closed polyline through ``polygon`` with points every ``step`` mm, so that its deformed image
    shows the curvature the deformation gives it."""
    closed = np.vstack([polygon, polygon[:1]])
    out = []
    for a, b in zip(closed[:-1], closed[1:]):
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / step)))
        out.append(a + np.linspace(0, 1, n, endpoint=False)[:, None] * (b - a))
    out.append(closed[-1:])
    return np.vstack(out)


def _target_outline(sim: Simulator) -> NDArray[np.float64]:
    target = sim.scene.target
    if target.is_disc:
        a = np.linspace(0, 2 * np.pi, 73)
        return target.center + target.radius * np.c_[np.cos(a), np.sin(a)]
    return _densify(np.asarray(target.polygon))


def draw_world(ax: Axes, sim: Simulator, state: State, *, show_reference: bool = True) -> None:
    """Draw the tissue as imaging sees it at ``state``: deformed mesh, obstacles and target moved
    with the tissue, the needle, and (dashed) where the anatomy was at rest."""
    scene = sim.scene
    world = sim.deformed_nodes(state)
    ax.triplot(world[:, 0], world[:, 1], sim.triangles, color="0.75", lw=0.3, zorder=1)
    outline = _densify(np.asarray(scene.tissue.polygon), 1.0)
    ax.plot(*sim.world_points(state, outline).T, color="0.3", lw=1.0, zorder=2)
    fixed = sim.nodes[sim.fixed_nodes]
    ax.plot(*fixed.T, ls="none", marker="|", color="0.2", ms=4, zorder=2, label="fixed boundary")
    for i, obstacle in enumerate(scene.obstacles):
        ring = _densify(np.asarray(obstacle.polygon))
        if show_reference:
            ax.plot(*ring.T, color="tab:red", lw=0.8, ls="--", alpha=0.6, zorder=3)
        ax.fill(*sim.world_points(state, ring).T, color="tab:red", alpha=0.45, zorder=3,
                label="obstacles" if i == 0 else None)
    ring = _target_outline(sim)
    if show_reference:
        ax.plot(*ring.T, color="tab:green", lw=0.8, ls="--", alpha=0.7, zorder=3, label="at rest")
    ax.fill(*sim.world_points(state, ring).T, color="tab:green", alpha=0.7, zorder=3, label="target")
    shaft = state.shaft_world()
    ax.plot(*shaft.T, color="k", lw=1.8, zorder=4, label="needle")
    pose = state.tip_pose
    ax.annotate("", xy=pose[:2] + 3 * np.array([np.cos(pose[2]), np.sin(pose[2])]), xytext=pose[:2],
                arrowprops={"arrowstyle": "->", "color": "k"}, zorder=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")


def save_simulation_figure(path: str | Path, sim: Simulator, state: State, title: str = "") -> Path:
    """Write a PNG of :func:`draw_world` at ``state`` (whole or not at all)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 7.5), dpi=120)
    try:
        draw_world(ax, sim, state)
        ax.set_title(title or f"{sim.scene.name}: stage {state.stage}, L = {state.inserted_length:.1f} mm")
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
        path = Path(path)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", bbox_inches="tight")
    finally:
        plt.close(fig)
    return path
