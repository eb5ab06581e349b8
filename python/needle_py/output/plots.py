"""Figures of the pipeline (model §1): the scene in the world at the end of a plan, the candidate plans
coloured by their estimated probability of success, the chosen plan's tip uncertainty, the estimates
against Monte Carlo, and a generic line figure for the experiments.

Every ``save_*`` function checks its inputs (``ValueError`` naming the argument), draws with matplotlib's
Agg canvas on a figure that pyplot never sees (so nothing is left open and the caller's backend is not
touched), writes the PNG whole or not at all, and returns its path. Lengths are in mm. Tip paths are in
the tissue (material) frame, where the anatomy stands still; the world figures show it moved.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .._util.arrays import float_array, real_number
from .._util.files import atomic_path

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from ..tissue.scene import Scene
    from ..tissue.simulator import Simulator, State

#: Colours shared by every figure, so that an obstacle or the target looks the same in all of them.
OBSTACLE_COLOR = "tab:red"
TARGET_COLOR = "tab:green"
TISSUE_COLOR = "0.3"
NEEDLE_COLOR = "k"
#: Colour map of probabilities of success; red and green are taken by obstacles and target.
PROBABILITY_CMAP = "cividis"
_LABEL_BOX = {"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.7}


def _cmap(name: str) -> Any:
    from matplotlib import colormaps

    return colormaps[name]


def _light_blues() -> Any:
    """The lighter two thirds of "Blues", under which the obstacles, target and needle stay legible."""
    from matplotlib.colors import ListedColormap

    return ListedColormap(_cmap("Blues")(np.linspace(0.0, 0.65, 256)), name="light_blues")


# --- geometry -----------------------------------------------------------------------------------------


def _densify(polygon: NDArray[np.float64], step: float = 0.5) -> NDArray[np.float64]:
    """Closed polyline through ``polygon`` with points every ``step`` mm, so that its deformed image
    shows the curvature the deformation gives it."""
    closed = np.vstack([polygon, polygon[:1]])
    out = []
    for a, b in zip(closed[:-1], closed[1:], strict=True):
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / step)))
        out.append(a + np.linspace(0, 1, n, endpoint=False)[:, None] * (b - a))
    out.append(closed[-1:])
    return np.vstack(out)


def _target_outline(scene: Scene) -> NDArray[np.float64]:
    target = scene.target
    if target.is_disc:
        a = np.linspace(0, 2 * np.pi, 73)
        return target.center + target.radius * np.c_[np.cos(a), np.sin(a)]
    return _densify(np.asarray(target.polygon))


def _obstacle_label(obstacle: Any) -> str:
    kind = getattr(obstacle, "kind", None)  # scenes may tag obstacles with a kind (vessel, bone, ...)
    return f"{obstacle.name} ({kind})" if kind and kind != obstacle.name else obstacle.name


#: Drawing order of the names of obstacles and target: above the tip paths, ellipses and runs (4 to 7),
#: so that no path hides a name.
NAME_ZORDER = 8


def _name_below(ax: Axes, polygon: NDArray[np.float64], text: str, color: str) -> None:
    """``text`` centred under ``polygon``, above everything drawn on the scene, in a white halo that
    keeps it legible over a path without hiding the path as a box would."""
    from matplotlib.patheffects import withStroke

    ax.annotate(
        text,
        (polygon[:, 0].mean(), polygon[:, 1].min()),
        xytext=(0, -2),
        textcoords="offset points",
        ha="center",
        va="top",
        fontsize=8,
        color=color,
        zorder=NAME_ZORDER,
        path_effects=[withStroke(linewidth=2.5, foreground="white")],
    )


def _draw_entry(ax: Axes, entry: NDArray[np.float64], heading: float, length: float) -> None:
    """The needle's entry point and, ``length`` mm long, its initial heading."""
    ax.plot(*entry, marker="o", ms=4, color=NEEDLE_COLOR, ls="none", zorder=5, label="entry")
    ax.annotate(
        "",
        xy=entry + length * np.array([np.cos(heading), np.sin(heading)]),
        xytext=(float(entry[0]), float(entry[1])),
        arrowprops={"arrowstyle": "->", "color": NEEDLE_COLOR, "lw": 1.2},
        zorder=5,
    )


#: The world (RAS+) axis a label slice's scene axis runs along, by its name in LabelSlice.axes.
RAS_AXES = {"x": "R", "y": "A", "z": "S"}


def gaussian_ellipse_mass(k_sigma: float) -> float:
    """Probability mass of a 2-D Gaussian inside its ``k_sigma`` ellipse: 1 − exp(−k²/2) (the
    chi-squared law with 2 degrees of freedom), 0.8647 for 2σ, not the 0.954 of a 1-D ±2σ interval."""
    return float(-np.expm1(-0.5 * k_sigma**2))


# --- input checks -------------------------------------------------------------------------------------


def _tip_path(name: str, value: Any) -> NDArray[np.float64]:
    """A tip path (m, 2), or reduced states (m, 4) of which the first two columns are the tip."""
    arr = float_array(name, value, (None, None))
    if arr.shape[1] not in (2, 4):
        raise ValueError(f"{name}: expected shape (n, 2) or (n, 4), got {arr.shape}")
    if len(arr) == 0:
        raise ValueError(f"{name}: empty path")
    return np.ascontiguousarray(arr[:, :2])


def _probabilities(name: str, value: Any, n: int | None = None) -> NDArray[np.float64]:
    arr = float_array(name, value, (None,) if n is None else (n,))
    if ((arr < 0) | (arr > 1)).any():
        k = int(np.flatnonzero((arr < 0) | (arr > 1))[0])
        raise ValueError(f"{name}[{k}]: a probability must be in [0, 1] (got {arr[k]:g})")
    return arr


def _index(name: str, value: Any, n: int) -> int | None:
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: expected an integer index or None, got {value!r}")
    if not 0 <= int(value) < n:
        raise ValueError(f"{name}: index {int(value)} out of range (have {n} candidates)")
    return int(value)


# --- drawing ------------------------------------------------------------------------------------------


def _new_figure(figsize: tuple[float, float], ncols: int = 1, **kwargs: Any) -> tuple[Figure, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, **kwargs)
    return fig, axes


def _save(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as a PNG at ``path``, whole or not at all."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


#: How the estimation methods are written in legends, as in the report.
METHOD_NAMES = {"boole": "Boole", "lqgmp": "LQG-MP"}


def _method(name: str) -> str:
    return METHOD_NAMES.get(name, name)


def _figure(
    path: str | Path,
    figsize: tuple[float, float],
    draw: Callable[[Figure, Any], None],
    ncols: int = 1,
    **kwargs: Any,
) -> Path:
    """Make a figure, ``draw(fig, axes)`` on it and save it; nothing is written if drawing fails."""
    fig, axes = _new_figure(figsize, ncols, **kwargs)
    try:
        draw(fig, axes)
        return _save(fig, path)
    finally:
        fig.clear()


def _scene_limits(ax: Axes, scene: Scene, margin: float = 0.03) -> None:
    poly = np.asarray(scene.tissue.polygon)
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    pad = margin * (hi - lo).max()
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)


def draw_scene(ax: Axes, scene: Scene, *, names: bool = True, alpha: float = 0.35) -> None:
    """Draw the undeformed scene in the tissue frame: tissue boundary (fixed edges thick), obstacles
    (named unless ``names`` is False; fill opacity ``alpha``), target and the needle's entry point;
    axes in mm, equal aspect, limits the tissue's bounding box."""
    poly = np.asarray(scene.tissue.polygon)
    ring = np.vstack([poly, poly[:1]])
    ax.plot(*ring.T, color=TISSUE_COLOR, lw=1.0, zorder=2)
    for k, e in enumerate(scene.tissue.fixed_edges):
        ax.plot(
            *ring[[e, e + 1]].T,
            color=TISSUE_COLOR,
            lw=3.0,
            solid_capstyle="butt",
            zorder=2,
            label="fixed boundary" if k == 0 else None,
        )
    for i, obstacle in enumerate(scene.obstacles):
        p = np.asarray(obstacle.polygon)
        ax.fill(
            *p.T, color=OBSTACLE_COLOR, alpha=alpha, lw=0, zorder=3, label="obstacles" if i == 0 else None
        )
        ax.plot(*np.vstack([p, p[:1]]).T, color=OBSTACLE_COLOR, lw=0.8, zorder=3)
        if names:
            _name_below(ax, p, _obstacle_label(obstacle), "darkred")
    ax.fill(
        *_target_outline(scene).T,
        color=TARGET_COLOR,
        alpha=0.6,
        lw=0.8,
        ec=TARGET_COLOR,
        zorder=3,
        label="target",
    )
    needle = scene.needle
    _draw_entry(ax, np.asarray(needle.entry), needle.heading, _arrow_length(scene))
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm, tissue frame)")
    ax.set_ylabel("y (mm, tissue frame)")
    _scene_limits(ax, scene)


def _arrow_length(scene: Scene) -> float:
    """Length of a heading arrow, mm: 6% of the tissue's larger side."""
    return 0.06 * float(np.ptp(np.asarray(scene.tissue.polygon), axis=0).max())


def draw_world(
    ax: Axes, sim: Simulator, state: State, *, show_reference: bool = True, names: bool = True
) -> None:
    """Draw the tissue as imaging sees it at ``state``: deformed mesh, obstacles and target moved
    with the tissue (named unless ``names`` is False), the needle's entry and initial heading, the
    needle with its tip's heading, and (dashed) where the anatomy was at rest."""
    scene = sim.scene
    world = sim.deformed_nodes(state)
    ax.triplot(world[:, 0], world[:, 1], sim.triangles, color="0.75", lw=0.3, zorder=1)
    outline = _densify(np.asarray(scene.tissue.polygon), 1.0)
    ax.plot(*sim.world_points(state, outline).T, color=TISSUE_COLOR, lw=1.0, zorder=2)
    fixed = sim.nodes[sim.fixed_nodes]
    ax.plot(*fixed.T, ls="none", marker="|", color="0.2", ms=4, zorder=2, label="fixed boundary")
    for i, obstacle in enumerate(scene.obstacles):
        ring = _densify(np.asarray(obstacle.polygon))
        if show_reference:
            ax.plot(*ring.T, color=OBSTACLE_COLOR, lw=0.8, ls="--", alpha=0.6, zorder=3)
        moved = sim.world_points(state, ring)
        ax.fill(*moved.T, color=OBSTACLE_COLOR, alpha=0.45, zorder=3, label="obstacles" if i == 0 else None)
        if names:
            _name_below(ax, moved, _obstacle_label(obstacle), "darkred")
    ring = _target_outline(scene)
    if show_reference:
        ax.plot(*ring.T, color=TARGET_COLOR, lw=0.8, ls="--", alpha=0.7, zorder=3, label="at rest")
    moved = sim.world_points(state, ring)
    ax.fill(*moved.T, color=TARGET_COLOR, alpha=0.7, zorder=3, label="target")
    if names:
        _name_below(ax, moved, "target", "darkgreen")
    entry = sim.world_points(state, np.asarray(scene.needle.entry)[None])[0]
    _draw_entry(ax, entry, scene.needle.heading, _arrow_length(scene))
    shaft = state.shaft_world()
    ax.plot(*shaft.T, color=NEEDLE_COLOR, lw=1.8, zorder=4, label="needle")
    pose = state.tip_pose
    ax.annotate(
        "",
        xy=pose[:2] + 3 * np.array([np.cos(pose[2]), np.sin(pose[2])]),
        xytext=(float(pose[0]), float(pose[1])),
        arrowprops={"arrowstyle": "->", "color": NEEDLE_COLOR},
        zorder=5,
    )
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")


# --- the figures --------------------------------------------------------------------------------------


def save_simulation_figure(
    path: str | Path, sim: Simulator, state: State, title: str = "", collision: Any = None
) -> Path:
    """Write a PNG of :func:`draw_world` at ``state`` (whole or not at all); ``collision`` (2,), the
    world tip where the needle first hit an obstacle, is marked with a red cross and the obstacle's name,
    and the title says success or failure."""

    def draw(fig: Figure, ax: Axes) -> None:
        draw_world(ax, sim, state)
        if collision is not None and state.collision_obstacle is not None:
            name = sim.scene.obstacles[state.collision_obstacle].name
            ax.plot(*collision, "x", color="red", ms=12, mew=3, zorder=9, label=f"collision with {name!r}")
        outcome = "success" if state.success else "failure"
        ax.set_title(
            title or f"{sim.scene.name}: stage {state.stage}, L = {state.inserted_length:.1f} mm: {outcome}"
        )
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)

    return _figure(path, (9, 7.5), draw)


def save_deformed_figure(path: str | Path, sim: Simulator, state: State, title: str = "") -> Path:
    """Write a PNG of the world at ``state`` (the end of the chosen plan): the deformed mesh shaded by
    the displacement magnitude |U| per node, obstacles and target moved with the tissue (dashed: at
    rest), the fixed boundary and the needle shaft.

    Parameters
    ----------
    path : str or Path
    sim : Simulator
    state : State
        A state of ``sim``, e.g. ``plan.states[-1]``.
    title : str
        Default: scene name, stage, inserted length and how far the target moved.
    """
    world = sim.deformed_nodes(state)  # checks that the state is one of sim's
    magnitude = np.hypot(*(world - sim.nodes).T)

    def draw(fig: Figure, ax: Axes) -> None:
        shade = ax.tripcolor(
            world[:, 0],
            world[:, 1],
            magnitude,
            triangles=sim.triangles,
            shading="gouraud",
            cmap=_light_blues(),
            vmin=0.0,
            vmax=max(float(magnitude.max()), 1e-9),
            zorder=0,
        )
        draw_world(ax, sim, state)
        fig.colorbar(shade, ax=ax, shrink=0.8, label="tissue displacement |U| (mm)")
        ax.set_title(
            title
            or (
                f"{sim.scene.name}: deformed tissue at stage {state.stage}, L = {state.inserted_length:.1f} mm, "
                f"target moved {sim.target_displacement(state):.2f} mm"
            ),
            fontsize=10,
        )
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)

    return _figure(path, (9, 6.6), draw)


def save_candidates_figure(
    path: str | Path,
    sim: Simulator,
    paths: Sequence[Any],
    probabilities: Any,
    chosen: int | None = None,
    title: str = "",
) -> Path:
    """Write a PNG of the candidate plans' tip paths over the undeformed scene (tissue frame), each
    coloured by its estimated probability of success; the chosen one thick and labelled.

    Parameters
    ----------
    path : str or Path
    sim : Simulator
    paths : sequence of (T_i+1, 2)
        Tip paths, ``plan.path`` (``plan.reduced[:, :2]``); (T_i+1, 4) reduced states are accepted too.
    probabilities : (n,)
        Estimated probability of success of each candidate, in [0, 1].
    chosen : int, optional
        Index of the chosen candidate.
    """
    if isinstance(paths, np.ndarray) and paths.ndim == 2:
        raise ValueError(
            "paths: expected a sequence of (T_i+1, 2) tip paths, got one array of shape "
            f"{paths.shape}; wrap a single path in a list"
        )
    tips = [_tip_path(f"paths[{i}]", p) for i, p in enumerate(paths)]
    if not tips:
        raise ValueError("paths: no candidate paths")
    prob = _probabilities("probabilities", probabilities, len(tips))
    best = _index("chosen", chosen, len(tips))

    def draw(fig: Figure, ax: Axes) -> None:
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize
        from matplotlib.patheffects import Normal, Stroke

        draw_scene(ax, sim.scene, alpha=0.3)
        cmap, norm = _cmap(PROBABILITY_CMAP), Normalize(0.0, 1.0)
        for i in np.argsort(prob, kind="stable"):  # the most promising on top
            if i != best:
                ax.plot(*tips[i].T, color=cmap(norm(prob[i])), lw=1.2, alpha=0.9, zorder=4)
        if best is not None:
            p = tips[best]
            ax.plot(
                *p.T,
                color=cmap(norm(prob[best])),
                lw=3.2,
                zorder=5,
                path_effects=[Stroke(linewidth=5.0, foreground="k"), Normal()],
                label=f"chosen: candidate {best}, P = {prob[best]:.2f}",
            )
            ax.annotate(
                f"#{best}",
                p[-1],
                xytext=(6, 4),
                textcoords="offset points",
                fontsize=9,
                fontweight="bold",
                zorder=6,
            )
        fig.colorbar(ScalarMappable(norm, cmap), ax=ax, shrink=0.8, label="estimated probability of success")
        ax.set_title(
            title or f"{sim.scene.name}: {len(tips)} candidate plans (tip paths, tissue frame)", fontsize=10
        )
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)

    return _figure(path, (9, 6.2), draw)


def _ellipse_axes(covs: NDArray[np.float64], k_sigma: float) -> tuple[NDArray[np.float64], ...]:
    """Full widths, heights (mm) and angles (degrees) of the k-sigma ellipses of covariances (m, 2, 2);
    a zero or singular covariance gives a zero axis, not an error."""
    sym = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    values, vectors = np.linalg.eigh(sym)  # ascending
    values = np.clip(values, 0.0, None)
    widths = 2 * k_sigma * np.sqrt(values[:, 1])
    heights = 2 * k_sigma * np.sqrt(values[:, 0])
    angles = np.degrees(np.arctan2(vectors[:, 1, 1], vectors[:, 0, 1]))
    return widths, heights, angles


def save_uncertainty_figure(
    path: str | Path,
    sim: Simulator,
    path_nominal: Any,
    tip_covs: Any,
    trajectories: Any = None,
    k_sigma: float = 2.0,
    title: str = "",
) -> Path:
    """Write a PNG of the chosen plan's tip uncertainty, in three panels. Left: over the undeformed
    scene (tissue frame), the nominal tip path, its ``k_sigma`` tip ellipses at every stage and the
    Monte-Carlo tip trajectories. Middle: the same, zoomed on the end of the path and the target.
    Right: the deviation across the nominal path against stage, the ±k·σ band of the a-priori
    distribution and each Monte-Carlo run.

    Parameters
    ----------
    path : str or Path
    sim : Simulator
    path_nominal : (T+1, 2)
        Nominal tip path, ``plan.path``; (T+1, 4) reduced states are accepted.
    tip_covs : (T+1, 2, 2)
        A-priori covariance of the tip deviation at each stage (``apriori().cov[:, :2, :2]``), mm².
        Zero or singular ones (stage 0 may be exact) draw as points.
    trajectories : (k, T+1, 2) or (k, T+1, 4), optional
        Monte-Carlo tip paths or reduced states (``MonteCarloResult.trajectories``).
    k_sigma : float
        Ellipse size in standard deviations, > 0.
    """
    nominal = _tip_path("path_nominal", path_nominal)
    n = len(nominal)
    covs = float_array("tip_covs", tip_covs, (n, 2, 2))
    if np.abs(covs - np.swapaxes(covs, 1, 2)).max() > 1e-9 * max(1.0, float(np.abs(covs).max())):
        raise ValueError("tip_covs: covariances must be symmetric")
    k_sigma = real_number("k_sigma", k_sigma)
    if k_sigma <= 0:
        raise ValueError(f"k_sigma: must be > 0 (got {k_sigma:g})")
    runs = None
    if trajectories is not None:
        runs = float_array("trajectories", trajectories, (None, n, None))
        if runs.shape[2] not in (2, 4):
            raise ValueError(f"trajectories: expected shape (k, {n}, 2) or (k, {n}, 4), got {runs.shape}")
        runs = np.ascontiguousarray(runs[:, :, :2])
    widths, heights, angles = _ellipse_axes(covs, k_sigma)
    # Unit normal of the nominal path at each stage (central differences); where the path has no
    # length (one point) the normal is +y.
    tangent = np.gradient(nominal, axis=0) if n > 1 else np.array([[1.0, 0.0]])
    norm = np.hypot(tangent[:, 0], tangent[:, 1])
    tangent = np.where(norm[:, None] > 0, tangent / np.where(norm > 0, norm, 1.0)[:, None], [1.0, 0.0])
    normal = np.c_[-tangent[:, 1], tangent[:, 0]]
    sigma_across = np.sqrt(np.clip(np.einsum("ti,tij,tj->t", normal, covs, normal), 0.0, None))
    stages = np.arange(n)

    # The zoom: a square about the end of the path that holds the final tip (with its ellipse), the
    # target and the runs' final tips.
    scene = sim.scene
    ends = [nominal[-1:] - 0.5 * widths[-1], nominal[-1:] + 0.5 * widths[-1], _target_outline(scene)]
    if runs is not None:
        ends.append(runs[:, -1])
    lo, hi = np.vstack(ends).min(axis=0), np.vstack(ends).max(axis=0)
    half = max(4.0, 0.5 * float((hi - lo).max()) + 1.5)
    window = (0.5 * (lo + hi) - half, 0.5 * (lo + hi) + half)

    mass = gaussian_ellipse_mass(k_sigma)

    def draw_paths(ax: Axes) -> None:
        from matplotlib.collections import EllipseCollection
        from matplotlib.colors import to_rgba

        if runs is not None:
            for i, run in enumerate(runs):
                ax.plot(
                    *run.T,
                    color="tab:blue",
                    lw=0.6,
                    alpha=0.4,
                    zorder=4,
                    label=f"Monte Carlo ({len(runs)} runs)" if i == 0 else None,
                )
        # Opaque edges over a light fill: on the overview an ellipse is a few pixels across.
        ax.add_collection(
            EllipseCollection(
                widths,
                heights,
                angles,
                units="xy",
                offsets=nominal,
                offset_transform=ax.transData,
                facecolors=to_rgba("tab:orange", 0.3),
                edgecolors="darkorange",
                lw=0.9,
                zorder=5,
            )
        )
        ax.plot(
            [],
            [],
            color="tab:orange",
            lw=6,
            alpha=0.5,
            label=f"{k_sigma:g}σ tip ellipses (a priori, {mass:.0%} of the mass)",
        )
        ax.plot(*nominal.T, color=NEEDLE_COLOR, lw=1.2, marker=".", ms=3, zorder=6, label="nominal tip path")

    def draw(fig: Figure, axes: Any) -> None:
        from matplotlib.patches import Rectangle

        ax, zoom, side = axes
        draw_scene(ax, scene, alpha=0.3)
        draw_paths(ax)
        ax.add_patch(Rectangle(window[0], 2 * half, 2 * half, fill=False, ec="0.2", lw=0.8, ls=":", zorder=7))
        ax.legend(loc="upper left", fontsize=7, framealpha=0.9)
        ax.text(
            0.98,
            0.02,
            f"a {k_sigma:g}σ ellipse of a 2-D Gaussian holds 1 − e^(−{k_sigma**2 / 2:g}) = {mass:.1%} "
            f"of its mass\n(a 1-D ±{k_sigma:g}σ interval: {math.erf(k_sigma / math.sqrt(2)):.1%})",
            transform=ax.transAxes,
            ha="right",
            va="bottom",
            fontsize=7,
            bbox=_LABEL_BOX,
            zorder=NAME_ZORDER,
        )
        ax.set_title("tip paths over the scene (tissue frame)", fontsize=10)

        draw_scene(zoom, scene, names=False, alpha=0.3)
        draw_paths(zoom)
        zoom.set_xlim(window[0][0], window[1][0])
        zoom.set_ylim(window[0][1], window[1][1])
        zoom.set_ylabel("")
        zoom.set_title(f"near the end (dotted square), {k_sigma:g}σ ellipses ({mass:.0%})", fontsize=10)

        band = k_sigma * sigma_across
        side.fill_between(
            stages, -band, band, color="tab:orange", alpha=0.25, lw=0, label=f"±{k_sigma:g}σ (a priori)"
        )
        side.axhline(0.0, color=NEEDLE_COLOR, lw=1.2, label="nominal")
        if runs is not None:
            across = np.einsum("kti,ti->kt", runs - nominal, normal)
            for i, a in enumerate(across):
                side.plot(
                    stages,
                    a,
                    color="tab:blue",
                    lw=0.8,
                    alpha=0.7,
                    label="Monte-Carlo runs" if i == 0 else None,
                )
            spread = band > 0
            if spread.any():
                outside = np.abs(across[:, spread]) > band[spread]
                side.text(
                    0.98,
                    0.02,
                    f"{100 * outside.mean():.0f}% of run-stages outside ±{k_sigma:g}σ",
                    transform=side.transAxes,
                    ha="right",
                    va="bottom",
                    fontsize=8,
                )
        side.set_xlabel("stage t")
        side.set_ylabel("deviation across the nominal path (mm, + = left)")
        side.set_xlim(0, max(1, n - 1))
        side.legend(loc="upper left", fontsize=7, framealpha=0.9)
        side.set_title("deviation across the path, by stage", fontsize=10)
        fig.suptitle(title or f"{scene.name}: chosen plan, tip uncertainty ({n - 1} stages)", fontsize=11)

    return _figure(path, (15, 5.0), draw, ncols=3, width_ratios=[1.3, 0.85, 1])


def save_estimate_vs_mc_figure(
    path: str | Path,
    mc_rates: Any,
    intervals: Any,
    estimates: Any,
    chosen: int | None = None,
    title: str = "",
) -> Path:
    """Write a PNG of each candidate's estimated probability of success (y) against its Monte-Carlo
    success rate (x) with the rate's 95% interval as a horizontal error bar, one marker series per
    estimation method, the diagonal y = x and the chosen candidate circled. The legend gives each
    method's mean absolute error against Monte Carlo.

    Parameters
    ----------
    path : str or Path
    mc_rates : (n,)
        Monte-Carlo success rates, in [0, 1].
    intervals : (n, 2)
        Their 95% intervals (lower, upper), in [0, 1].
    estimates : (n,) or mapping of str to (n,)
        Estimated probabilities of success, or several by method name (e.g. ``{"truncated": ...,
        "boole": ..., "lqgmp": ...}``), in [0, 1].
    chosen : int, optional
        Index of the chosen candidate.
    """
    rates = _probabilities("mc_rates", mc_rates)
    n = len(rates)
    if n == 0:
        raise ValueError("mc_rates: no candidates")
    ci = float_array("intervals", intervals, (n, 2))
    if ((ci < 0) | (ci > 1)).any() or (ci[:, 0] > ci[:, 1]).any():
        raise ValueError("intervals: each row must be (lower, upper) with 0 <= lower <= upper <= 1")
    if isinstance(estimates, Mapping):
        if not estimates:
            raise ValueError("estimates: empty mapping")
        series = {str(k): _probabilities(f"estimates[{k!r}]", v, n) for k, v in estimates.items()}
    else:
        series = {"estimate": _probabilities("estimates", estimates, n)}
    best = _index("chosen", chosen, n)

    xerr = np.clip(np.c_[rates - ci[:, 0], ci[:, 1] - rates].T, 0.0, None)  # (2, n): below, above

    def draw(fig: Figure, ax: Axes) -> None:
        ax.plot([0, 1], [0, 1], color="0.5", ls="--", lw=1.0, zorder=1, label="y = x")
        markers = "osD^vP*X"
        for j, (name, est) in enumerate(series.items()):
            color = f"C{j}"
            ax.errorbar(
                rates,
                est,
                xerr=xerr,
                fmt="none",
                ecolor=color,
                elinewidth=0.8,
                capsize=2,
                alpha=0.45,
                zorder=2,
            )
            mae = float(np.abs(est - rates).mean())
            ax.plot(
                rates,
                est,
                ls="none",
                marker=markers[j % len(markers)],
                ms=5,
                color=color,
                mec="k",
                mew=0.4,
                zorder=3,
                label=f"{_method(name)} (mean |error| {mae:.3f})",
            )
            if best is not None:
                ax.plot(
                    rates[best],
                    est[best],
                    ls="none",
                    marker="o",
                    ms=15,
                    mfc="none",
                    mec="k",
                    mew=1.4,
                    zorder=4,
                    label="chosen plan" if j == 0 else None,
                )
        if (rates == 1).all() and all((est == 1).all() for est in series.values()):
            ax.text(
                0.5,
                0.45,
                f"every one of the {n} validated plans sits at (1, 1):\nestimate and Monte Carlo both 1, "
                "nothing tells them apart",
                ha="center",
                va="center",
                fontsize=9,
                bbox={"fc": "white", "ec": "0.6"},
            )
        ax.set_xlim(-0.02, 1.02)
        ax.set_ylim(-0.02, 1.02)
        ax.set_aspect("equal")
        ax.grid(True, color="0.9", lw=0.6, zorder=0)
        ax.set_xlabel("Monte-Carlo success rate (95% interval)")
        ax.set_ylabel("estimated probability of success")
        ax.set_title(title or f"estimate vs Monte Carlo, {n} candidate plans", fontsize=10)
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)

    return _figure(path, (6.2, 6.2), draw)


def save_series_figure(
    path: str | Path,
    x: Any,
    series: Mapping[str, Any],
    xlabel: str,
    ylabel: str,
    title: str = "",
    logx: bool = False,
) -> Path:
    """Write a PNG of one or more lines y(x), e.g. an experiment sweep.

    Parameters
    ----------
    path : str or Path
    x : (n,)
        Abscissae, > 0 if ``logx``.
    series : mapping of str to (n,) or to (y, lo, hi)
        Each line by name; with ``(y, lo, hi)``, three (n,) arrays, the band ``lo..hi`` is shaded.
    xlabel, ylabel : str
        Axis labels, with units.
    logx : bool
        Logarithmic x axis.
    """
    xs = float_array("x", x, (None,))
    n = len(xs)
    if n == 0:
        raise ValueError("x: empty")
    if logx and (xs <= 0).any():
        raise ValueError("x: must be > 0 with logx=True")
    if not isinstance(series, Mapping) or not series:
        raise ValueError("series: expected a non-empty mapping of name to y (n,) or (y, lo, hi)")
    lines: dict[str, tuple[NDArray[np.float64], NDArray[np.float64] | None, NDArray[np.float64] | None]] = {}
    for name, value in series.items():
        if isinstance(value, tuple):
            if len(value) != 3:
                raise ValueError(f"series[{name!r}]: a tuple must be (y, lo, hi), got {len(value)} items")
            y, lo, hi = (float_array(f"series[{name!r}][{i}]", v, (n,)) for i, v in enumerate(value))
            lines[str(name)] = (y, lo, hi)
        else:
            lines[str(name)] = (float_array(f"series[{name!r}]", value, (n,)), None, None)

    def draw(fig: Figure, ax: Axes) -> None:
        order = np.argsort(xs, kind="stable")
        for j, (name, (y, lo, hi)) in enumerate(lines.items()):
            color = f"C{j}"
            if lo is not None and hi is not None:
                ax.fill_between(xs[order], lo[order], hi[order], color=color, alpha=0.2, lw=0)
            ax.plot(xs[order], y[order], color=color, marker="o", ms=4, lw=1.4, label=_method(name))
        if logx:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, color="0.9", lw=0.6)
        if title:
            ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8, framealpha=0.9)

    return _figure(path, (6.4, 4.4), draw)


def save_success_by_scene_figure(
    path: str | Path,
    scenes: Sequence[str],
    series: Mapping[str, Sequence[Any]],
    title: str = "",
    panels: Mapping[str, Sequence[str]] | None = None,
) -> Path:
    """Write a PNG of validated success rates scene by scene: for each scene (x, by name) one marker per
    series with its 95% interval as a vertical error bar, the series side by side.

    Parameters
    ----------
    path : str or Path
    scenes : sequence of str
        Scene names, in the order drawn; n >= 1.
    series : mapping of str to sequence of (rate, lo, hi) or None
        Each series by name (e.g. ``"deformable, world sensor"``), n entries: the success rate and
        its 95% interval, in [0, 1] with lo <= rate <= hi, or None where the series has no value
        (no plan found); drawn as a cross at 0.
    title : str
    panels : mapping of str to sequence of str, optional
        Panels side by side sharing the rate axis (e.g. closed and open loop), by title: the names
        of the series each draws, every series in exactly one. Default: one panel of all.
    """
    names = [str(s) for s in scenes]
    n = len(names)
    if n == 0:
        raise ValueError("scenes: empty")
    if not isinstance(series, Mapping) or not series:
        raise ValueError("series: expected a non-empty mapping of name to n (rate, lo, hi) or None")
    values: dict[str, tuple[NDArray[np.float64], NDArray[np.bool_]]] = {}
    for name, entries in series.items():
        if len(entries) != n:
            raise ValueError(f"series[{name!r}]: expected {n} entries (one per scene), got {len(entries)}")
        missing = np.array([e is None for e in entries])
        v = float_array(f"series[{name!r}]", [(0.0, 0.0, 0.0) if e is None else e for e in entries], (n, 3))
        if ((v < 0) | (v > 1)).any() or (v[:, 1] > v[:, 0]).any() or (v[:, 0] > v[:, 2]).any():
            raise ValueError(
                f"series[{name!r}]: each entry must be (rate, lo, hi) with 0 <= lo <= rate <= hi <= 1"
            )
        values[str(name)] = (v, missing)
    groups = (
        {"": list(values)} if panels is None else {str(k): [str(x) for x in v] for k, v in panels.items()}
    )
    drawn = [x for v in groups.values() for x in v]
    if not groups or any(not v for v in groups.values()) or sorted(drawn) != sorted(values):
        raise ValueError("panels: each panel names some series, and every series is in exactly one panel")

    def draw(fig: Figure, axes: Any) -> None:
        for ax, (panel, members) in zip(np.atleast_1d(axes), groups.items(), strict=True):
            k = len(members)
            width = 0.8 / k
            markers = "osD^vP*X"
            for j, name in enumerate(members):
                v, missing = values[name]
                x = np.arange(n) - 0.4 + width * (j + 0.5)
                ok = ~missing
                color = f"C{j % 10}"
                ax.errorbar(
                    x[ok],
                    v[ok, 0],
                    yerr=np.c_[v[ok, 0] - v[ok, 1], v[ok, 2] - v[ok, 0]].T,
                    fmt=markers[j % len(markers)],
                    color=color,
                    mec="k",
                    mew=0.4,
                    ms=5,
                    capsize=2,
                    elinewidth=0.9,
                    label=_method(name),
                )
                if missing.any():
                    ax.plot(
                        x[missing], np.zeros(int(missing.sum())), ls="none", marker="x", color=color, ms=6
                    )
            ax.set_xticks(np.arange(n), names, rotation=30, ha="right", fontsize=8)
            ax.set_xlim(-0.6, n - 0.4)
            ax.set_ylim(-0.03, 1.03)
            ax.grid(True, axis="y", color="0.9", lw=0.6)
            if panel:
                ax.set_title(panel, fontsize=9)
            ax.legend(fontsize=7, framealpha=0.9, loc="lower left")
        np.atleast_1d(axes)[0].set_ylabel("validated success rate (95% interval)")
        fig.suptitle(title or "success by scene (x: no plan)", fontsize=10)

    k = len(groups)
    return _figure(path, (k * max(6.4, 1.1 * n + 2.0), 4.6), draw, ncols=k, sharey=True)


def save_labels_figure(
    path: str | Path,
    labels: Any,
    spacing: Any,
    origin: Any,
    scene: Scene,
    title: str = "",
    axes: Sequence[str] | None = None,
) -> Path:
    """Write a PNG of a scene's outlines (:func:`draw_scene`) over the label image it was made from.

    Parameters
    ----------
    path : str or Path
    labels : (nx, ny) int
        Label image; pixel ``[i, j]`` is centred at ``origin + (i, j) * spacing`` mm (as in
        :meth:`needle_py.tissue.scene.Scene.from_labels`).
    spacing : (2,)
        Pixel size along x and y, mm.
    origin : (2,)
        Centre of pixel ``[0, 0]``, mm.
    scene : Scene
    title : str
    axes : (str, str), optional
        The world (NIfTI RAS+) axes image x and y run along, ``"x"``, ``"y"`` or ``"z"``
        (:attr:`~needle_py.tissue.anatomy.LabelSlice.axes`): the figure's axes are then labelled
        R, A or S (mm). None: an image without orientation, whose axes are the scene's x and y.
    """
    image = np.asarray(labels)
    if axes is not None and (len(axes) != 2 or not set(axes) <= set(RAS_AXES) or axes[0] == axes[1]):
        raise ValueError(f"axes: expected two of 'x', 'y', 'z' (LabelSlice.axes), got {axes!r}")
    if image.ndim != 2 or image.dtype.kind not in "iub":
        raise ValueError(
            f"labels: expected a 2-D integer image, got shape {image.shape}, dtype {image.dtype}"
        )
    sp = float_array("spacing", spacing, (2,))
    org = float_array("origin", origin, (2,))
    values = np.unique(image)

    def draw(fig: Figure, ax: Axes) -> None:
        from matplotlib.colors import BoundaryNorm, ListedColormap

        # One grey per label, light enough for the outlines drawn over it.
        greys = ListedColormap(_cmap("Greys")(np.linspace(0.05, 0.5, max(len(values), 2))))
        index = np.searchsorted(values, image)
        lo, hi = org - 0.5 * sp, org + (np.array(image.shape) - 0.5) * sp
        shown = ax.imshow(
            index.T,
            origin="lower",
            extent=(lo[0], hi[0], lo[1], hi[1]),
            cmap=greys,
            norm=BoundaryNorm(np.arange(len(values) + 1) - 0.5, greys.N),
            interpolation="nearest",
            zorder=0,
        )
        draw_scene(ax, scene)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        if axes is not None:
            # A slice's scene coordinates are its world coordinates (load_label_slice).
            ax.set_xlabel(f"{RAS_AXES[axes[0]]} (mm, scanner RAS+ {axes[0]})")
            ax.set_ylabel(f"{RAS_AXES[axes[1]]} (mm, scanner RAS+ {axes[1]})")
        bar = fig.colorbar(shown, ax=ax, shrink=0.8, ticks=np.arange(len(values)), label="label")
        bar.ax.set_yticklabels([str(v) for v in values])
        ax.set_title(title or f"{scene.name}: outlines over the labels", fontsize=10)
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)

    return _figure(path, (8, 6.6), draw)


def save_manipulation_figure(
    path: str | Path, sim: Any, state: Any, title: str = "", path_states: Sequence[Any] = ()
) -> Path:
    """Write a PNG of the manipulation scene (:mod:`needle_py.systems.manipulation`) at ``state``: the deformed
    slice shaded by |U| (the undeformed outline dashed), the held edge, the grasped patch, the lesion
    (with the stiffer disc's deformed outline), the vessel landmarks, the needle line with its corridor
    and goal band, and the gripper's workspace box.

    Parameters
    ----------
    path : str or Path
    sim : ManipulationSimulator
    state : ManipulationState
        A state of ``sim``, e.g. ``plan.states[-1]``.
    title : str
        Default: scene name, stage and the lesion's distance from the needle line.
    path_states : sequence of ManipulationState
        States whose lesion and gripper positions are drawn as paths (e.g. ``plan.states``).
    """
    world = sim.deformed_nodes(state)  # checks that the state is one of sim's
    scene, tissue = sim.scene, sim.tissue
    magnitude = np.hypot(*(world - tissue.nodes).T)
    x = sim.reduced(state)
    lesion, landmarks, gripper = x[:2], x[2:-2].reshape(-1, 2), x[-2:]
    trail = np.array([sim.reduced(y) for y in path_states]) if len(path_states) else np.zeros((0, x.size))
    normal = scene.needle_normal
    along = np.array([normal[1], -normal[0]])
    p = np.asarray(scene.needle_point)
    span = 1.5 * float(np.hypot(scene.width, scene.height))
    ts = np.array([-span, span])
    disc = np.c_[np.cos(np.linspace(0, 2 * np.pi, 97)), np.sin(np.linspace(0, 2 * np.pi, 97))]
    disc = np.asarray(scene.lesion) + scene.lesion_radius * 0.999 * disc
    disc_world = tissue.world(np.asarray(state.displacement), disc)

    def band(ax: Axes, half: float, **kw: Any) -> None:
        lo, hi = p + half * normal, p - half * normal
        corners = np.array([lo + ts[0] * along, lo + ts[1] * along, hi + ts[1] * along, hi + ts[0] * along])
        ax.fill(corners[:, 0], corners[:, 1], **kw)

    def draw(fig: Figure, ax: Axes) -> None:
        shade = ax.tripcolor(
            world[:, 0],
            world[:, 1],
            magnitude,
            triangles=tissue.triangles,
            shading="gouraud",
            cmap=_light_blues(),
            vmin=0.0,
            vmax=max(float(magnitude.max()), 1e-9),
            zorder=0,
        )
        ax.triplot(world[:, 0], world[:, 1], tissue.triangles, color="0.6", lw=0.3, zorder=1)
        W, H = scene.width, scene.height
        ax.plot([0, W, W, 0, 0], [0, 0, H, H, 0], ls="--", color=TISSUE_COLOR, lw=0.8, label="slice at rest")
        ax.plot([0, 0], [0, H], color=TISSUE_COLOR, lw=4, solid_capstyle="butt", label="held edge")
        patch = world[tissue.gripper_nodes]
        patch = patch[np.argsort(patch[:, 0])]
        ax.plot(patch[:, 0], patch[:, 1], color="tab:purple", lw=4, label="grasped patch")
        lo, hi = scene.workspace_low, scene.workspace_high
        ax.plot(
            [lo[0], hi[0], hi[0], lo[0], lo[0]],
            [lo[1], lo[1], hi[1], hi[1], lo[1]],
            color="tab:purple",
            lw=0.8,
            ls=":",
            label="gripper workspace",
        )
        band(ax, scene.corridor_half_width, color=OBSTACLE_COLOR, alpha=0.15, lw=0, label="needle corridor")
        band(ax, scene.goal_tolerance, color=TARGET_COLOR, alpha=0.3, lw=0, label="goal band")
        line = p + np.outer(ts, along)
        ax.plot(line[:, 0], line[:, 1], color=NEEDLE_COLOR, lw=1.2, label="biopsy needle line")
        ax.plot(disc_world[:, 0], disc_world[:, 1], color=TARGET_COLOR, lw=0.8)
        ax.plot(*lesion, "o", color=TARGET_COLOR, ms=7, mec="k", label="lesion", zorder=5)
        ax.plot(
            landmarks[:, 0],
            landmarks[:, 1],
            "-s",
            color=OBSTACLE_COLOR,
            ms=5,
            mec="k",
            label="vessel landmarks",
            zorder=5,
        )
        ax.plot(*gripper, "P", color="tab:purple", ms=9, mec="k", label="gripper", zorder=5)
        if trail.shape[0]:
            ax.plot(trail[:, 0], trail[:, 1], ".-", color=TARGET_COLOR, lw=0.8, ms=3, zorder=4)
            ax.plot(trail[:, -2], trail[:, -1], ".-", color="tab:purple", lw=0.8, ms=3, zorder=4)
        pts = np.vstack([world, [hi]])
        ax.set_xlim(float(pts[:, 0].min()) - 3, float(pts[:, 0].max()) + 3)
        ax.set_ylim(float(min(pts[:, 1].min(), lo[1])) - 3, float(pts[:, 1].max()) + 3)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        fig.colorbar(shade, ax=ax, shrink=0.8, label="tissue displacement |U| (mm)")
        offset = float(scene.line_offsets(lesion[None])[0])
        ax.set_title(
            title or f"{scene.name}: stage {state.stage}, lesion {offset:+.2f} mm from the needle line",
            fontsize=10,
        )
        ax.legend(loc="lower right", fontsize=7, framealpha=0.9)

    return _figure(path, (9, 6.6), draw)


# --- 3-D ----------------------------------------------------------------------------------------------

#: The three orthogonal views of a 3-D figure: (horizontal, vertical) coordinate and their RAS names.
ORTHOGONAL_VIEWS = ((0, 1, "R (mm)", "A (mm)"), (0, 2, "R (mm)", "S (mm)"), (1, 2, "A (mm)", "S (mm)"))


def save_simulation3_figure(path: str | Path, sim: Any, states: Sequence[Any], title: str = "") -> Path:
    """Write a PNG of a 3-D insertion (``sim`` a :class:`~needle_py.tissue.simulator.Simulator3`,
    ``states`` its rollout): three orthogonal views (axial R-A, coronal R-S, sagittal A-S) and a 3-D view
    of the needle's world path, the tissue's extent at rest, the obstacles' and the target's surfaces
    where the final field has carried them (their vertices, projected), the entry and, if any, the first
    collision."""
    final = states[-1]
    shaft = np.asarray(final.shaft_world(), float)
    surfaces = [(sim.world_points(final, v), t) for v, t in sim.surfaces()]
    hit = states[final.collision_stage + 1].tip_world if final.collision_stage is not None else None
    marks = [(shaft[0], {"marker": "o", "color": "tab:green", "ms": 6, "label": "entry"})]
    if hit is not None:
        marks.append(
            (np.asarray(hit), {"marker": "x", "color": "red", "ms": 10, "mew": 2.5, "label": "collision"})
        )
    outcome = "success" if final.success else "failure"
    return _views3(
        path,
        sim,
        surfaces,
        [(shaft, {"color": "black", "lw": 1.8, "label": "needle"})],
        marks,
        title or f"{sim.scene.name}: stage {final.stage}, L = {final.inserted_length:.1f} mm: {outcome}",
    )


def save_plans3_figure(path: str | Path, sim: Any, paths: Sequence[Any], title: str = "") -> Path:
    """Write a PNG of 3-D candidate plans (``paths`` their nominal tip paths, (T+1, 3) each, tissue
    frame) in the orthogonal and 3-D views of :func:`save_simulation3_figure`, over the tissue's extent
    and the obstacles' and target's surfaces at rest, the first plan drawn heaviest."""
    colours = [f"C{k % 10}" for k in range(len(paths))]
    lines = [
        (
            np.asarray(p, float),
            {"color": c, "lw": 2.2 if k == 0 else 1.0, "label": f"plan {k}" if k < 5 else None},
        )
        for k, (p, c) in enumerate(zip(paths, colours, strict=True))
    ]
    marks = [(np.asarray(sim.entry, float), {"marker": "o", "color": "tab:green", "ms": 6, "label": "entry"})]
    return _views3(path, sim, sim.surfaces(), lines, marks, title or f"{sim.scene.name}: {len(paths)} plans")


def save_candidates3_figure(
    path: str | Path,
    sim: Any,
    paths: Sequence[Any],
    probabilities: Any,
    chosen: int | None = None,
    title: str = "",
) -> Path:
    """Write a PNG of 3-D candidate plans in the orthogonal and 3-D views of
    :func:`save_simulation3_figure`, each tip path coloured by its estimated probability of success,
    the chosen one thick and outlined (the 3-D counterpart of :func:`save_candidates_figure`).

    Parameters
    ----------
    path : str or Path
    sim : Simulator3
    paths : sequence of (T_i+1, 3)
        Nominal tip paths, tissue frame (``plan.reduced[:, :3]``), mm.
    probabilities : (n,)
        Estimated probability of success of each candidate, in [0, 1].
    chosen : int, optional
        Index of the chosen candidate.
    """
    tips = [float_array(f"paths[{i}]", p, (None, 3)) for i, p in enumerate(paths)]
    if not tips:
        raise ValueError("paths: no candidate paths")
    prob = _probabilities("probabilities", probabilities, len(tips))
    best = _index("chosen", chosen, len(tips))
    from matplotlib.colors import Normalize

    cmap, norm = _cmap(PROBABILITY_CMAP), Normalize(0.0, 1.0)
    lines = [
        (tips[i], {"color": cmap(norm(prob[i])), "lw": 1.2, "alpha": 0.9})
        for i in np.argsort(prob, kind="stable")  # the most promising on top
        if i != best
    ]
    if best is not None:
        lines += [
            (tips[best], {"color": "black", "lw": 4.4}),
            (
                tips[best],
                {
                    "color": cmap(norm(prob[best])),
                    "lw": 2.6,
                    "label": f"chosen #{best}, P = {prob[best]:.2f}",
                },
            ),
        ]

    def colorbar(fig: Figure, axes: Any) -> None:
        from matplotlib.cm import ScalarMappable

        fig.colorbar(
            ScalarMappable(norm, cmap), ax=axes, shrink=0.6, label="estimated probability of success"
        )

    return _views3(
        path,
        sim,
        sim.surfaces(),
        lines,
        [(np.asarray(sim.entry, float), {"marker": "o", "color": "tab:green", "ms": 6, "label": "entry"})],
        title or f"{sim.scene.name}: {len(tips)} candidate plans (tip paths, tissue frame)",
        decorate=colorbar,
    )


def save_uncertainty3_figure(
    path: str | Path,
    sim: Any,
    path_nominal: Any,
    tip_covs: Any,
    trajectories: Any = None,
    k_sigma: float = 2.0,
    title: str = "",
) -> Path:
    """Write a PNG of a 3-D plan's tip uncertainty in the orthogonal and 3-D views of
    :func:`save_simulation3_figure`: the nominal tip path, in each orthogonal view the ``k_sigma``
    ellipses of the tip's marginal in that view's plane at every stage (the projection of the
    a-priori distribution, so a projected Monte-Carlo run stays inside with the ellipse's mass), and
    the Monte-Carlo tip trajectories.

    Parameters
    ----------
    path : str or Path
    sim : Simulator3
    path_nominal : (T+1, 3)
        Nominal tip path, tissue frame, mm.
    tip_covs : (T+1, 3, 3)
        A-priori covariance of the tip deviation at each stage (``apriori().cov[:, :3, :3]``), mm².
    trajectories : (k, T+1, >=3), optional
        Monte-Carlo runs' reduced states (``MonteCarloResult.trajectories``), their first three
        columns the tip.
    k_sigma : float
        Ellipse size in standard deviations, > 0.
    """
    nominal = float_array("path_nominal", path_nominal, (None, 3))
    n = len(nominal)
    covs = float_array("tip_covs", tip_covs, (n, 3, 3))
    k_sigma = real_number("k_sigma", k_sigma)
    if k_sigma <= 0:
        raise ValueError(f"k_sigma: must be > 0 (got {k_sigma:g})")
    runs = None if trajectories is None else float_array("trajectories", trajectories, (None, n, None))
    if runs is not None and runs.shape[2] < 3:
        raise ValueError(f"trajectories: expected shape (k, {n}, >= 3), got {runs.shape}")
    lines = (
        []
        if runs is None
        else [
            (
                run[:, :3],
                {
                    "color": "tab:blue",
                    "lw": 0.6,
                    "alpha": 0.4,
                    "label": None if i else f"{len(runs)} Monte-Carlo runs",
                },
            )
            for i, run in enumerate(runs)
        ]
    )
    lines.append((nominal, {"color": "black", "lw": 1.8, "label": "nominal tip path"}))
    mass = gaussian_ellipse_mass(k_sigma)

    def ellipses(fig: Figure, axes: Any) -> None:
        from matplotlib.collections import EllipseCollection

        for ax, (i, j, _, _) in zip(axes[:3], ORTHOGONAL_VIEWS, strict=True):
            widths, heights, angles = _ellipse_axes(covs[:, [i, j]][:, :, [i, j]], k_sigma)
            ax.add_collection(
                EllipseCollection(
                    widths,
                    heights,
                    angles,
                    units="xy",
                    offsets=nominal[:, [i, j]],
                    offset_transform=ax.transData,
                    facecolor="tab:red",
                    edgecolor="tab:red",
                    alpha=0.3,
                    zorder=3,
                )
            )

    return _views3(
        path,
        sim,
        sim.surfaces(),
        lines,
        [(np.asarray(sim.entry, float), {"marker": "o", "color": "tab:green", "ms": 6, "label": "entry"})],
        (title or f"{sim.scene.name}: tip uncertainty of the plan")
        + f"\nred: the {k_sigma:g}σ ellipses of the tip's a-priori marginal in each view ({mass:.0%} of it)",
        decorate=ellipses,
    )


def save_needle_system3_figure(
    path: str | Path, system: Any, state: Any, title: str = "", path_states: Sequence[Any] = ()
) -> Path:
    """``scene.png`` of a :class:`~needle_py.systems.needle3.NeedleSystem3` run (the hook of
    :func:`needle_py.output.report.register_system_figure`): :func:`save_simulation3_figure` of the
    chosen plan's states (``path_states``, ending at ``state``)."""
    states = list(path_states) or [state]
    return save_simulation3_figure(path, system.sim, states, title)


def _views3(
    path: str | Path,
    sim: Any,
    surfaces: Sequence[tuple[Any, Any]],
    lines: Sequence[tuple[NDArray[np.float64], dict[str, Any]]],
    marks: Sequence[tuple[NDArray[np.float64], dict[str, Any]]],
    title: str,
    decorate: Callable[[Figure, Any], None] | None = None,
) -> Path:
    """Three orthogonal views and a 3-D view of polylines and marked points over the tissue's extent
    at rest and the surfaces (obstacles grey, the last, the target, orange); ``decorate(fig, axes)``
    adds to them last (the orthogonal views ``axes[:3]``, the 3-D view ``axes[3]``)."""
    nodes = np.asarray(sim.nodes, float)
    lo, hi = nodes.min(axis=0), nodes.max(axis=0)
    n_obstacles = len(surfaces) - 1

    def draw(fig: Figure, axes: Any) -> None:
        for ax, (i, j, xlabel, ylabel) in zip(axes[:3], ORTHOGONAL_VIEWS, strict=True):
            ax.add_patch(_box_patch(lo[[i, j]], hi[[i, j]]))
            for k, (v, t) in enumerate(surfaces):
                colour = "tab:orange" if k == n_obstacles else "tab:gray"
                # The surface's triangles projected: overlapping fills make its silhouette.
                ax.add_collection(
                    PolyCollection(
                        np.asarray(v)[np.asarray(t)][:, :, [i, j]],
                        facecolor=colour,
                        edgecolor="none",
                        alpha=0.08,
                    )
                )
            for points, style in lines:
                ax.plot(points[:, i], points[:, j], "-", **style)
            for point, style in marks:
                ax.plot(point[i], point[j], linestyle="none", **style)
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            ax.set_aspect("equal", adjustable="datalim")
        axes[0].legend(loc="upper left", fontsize=7, framealpha=0.9)
        ax3 = axes[3]
        for k, (v, t) in enumerate(surfaces):
            colour = "tab:orange" if k == n_obstacles else "tab:gray"
            v = np.asarray(v)
            ax3.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=t, color=colour, alpha=0.35, linewidth=0)
        for points, style in lines:
            ax3.plot(
                points[:, 0],
                points[:, 1],
                points[:, 2],
                "-",
                color=style["color"],
                lw=style["lw"],
                alpha=style.get("alpha", 1.0),
            )
        ax3.set_xlabel("R")
        ax3.set_ylabel("A")
        ax3.set_zlabel("S")
        ax3.set_box_aspect(tuple(np.maximum(hi - lo, 1e-9)))
        fig.suptitle(title)
        if decorate is not None:
            decorate(fig, axes)

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure as _Figure

    fig = _Figure(figsize=(12, 10), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(2, 2, k + 1) for k in range(3)] + [fig.add_subplot(2, 2, 4, projection="3d")]
    try:
        draw(fig, axes)
        return _save(fig, path)
    finally:
        fig.clear()


def _box_patch(lo: NDArray[np.float64], hi: NDArray[np.float64]) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle(
        tuple(lo), *(hi - lo), fill=False, ls="--", color="tab:blue", lw=1, label="tissue at rest"
    )
