"""Simulation-based RRT planner (model §9): candidate plans through deforming tissue.

The search runs in the core (``_core.TreeSearch``, after OMPL's control-based ``RRT``): each tree
node keeps its full simulator state; an expansion tries several sampled controls from the node
nearest a goal-biased tip sample that can reach it with bounded curvature, in one batched step,
and keeps the collision-free child closest to the sample. A child that meets the core's one success
rule (``State.success``: the tip in the target, never collided, never out of the tissue) ends the
search with a plan; this module replays it with full steps and keeps it if its path differs from
those already kept by at least ``min_path_distance``. With ``PlannerSettings.aim_inside`` the plans
kept then end deeper inside the target (:func:`aim_inside_target`) instead of at its rim.

:func:`plan_candidates` is the one-call entry point; it builds an :class:`RrtPlanner` from the
simulator and :class:`PlannerSettings` and solves it.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .._core import PlannerBand, TreeSearch
from .._util import geometry as geo
from .._util.arrays import float_array, integer, seed_of
from .._util.choices import SOLVERS, Solver, check_choice
from .._util.files import atomic_path
from .._util.geometry import distance_to_boundary
from .._util.progress import progress_bar
from .._util.sealed import Sealed, sealed, unsealed
from ..contract import check_system, checked_outcome, checked_reduced, checked_step, checked_vector
from ..tissue.scene import Scene
from ..tissue.simulator import PLANAR_BAND_BYTES, Simulator, State

log = logging.getLogger(__name__)

Status = Literal["found", "partial", "no_plan"]

#: Longest the core's search runs between returns to Python, s.
SEARCH_SLICE_S = 0.25

#: Version of the plans file format (see :func:`save_plans`).
PLANS_FORMAT = 1


@dataclass(frozen=True)
class Plan:
    """A nominal plan: controls and the states they produce from the initial state.

    Attributes
    ----------
    controls : (T, 2)
        (δ mm, c) per stage.
    reduced : (T+1, 4)
        Nominal reduced states x_t = (x, y, Θ, L), tissue frame, x_0 the initial state.
    states : list of T+1 State
        The stored full simulator states y_t.
    rigid : bool
        Planned with deformation switched off.
    """

    controls: NDArray[np.float64]
    reduced: NDArray[np.float64]
    states: list[State] = field(repr=False)
    rigid: bool = False

    @classmethod
    def from_controls(cls, sim: Simulator | Any, controls: Any) -> Plan:
        """The plan of running ``controls`` (T, 2) from the initial state of ``sim``, or (T, n_u)
        from that of a :class:`~needle_py.contract.System` at its nominal parameters."""
        if not isinstance(sim, Simulator):
            return cls._from_system(sim, controls)
        states = sim.rollout(sim.initial_state(), controls)
        return cls(
            np.asarray(controls, dtype=np.float64),
            np.array([sim.reduced(s) for s in states]),
            states,
            sim.rigid,
        )

    @classmethod
    def _from_system(cls, system: Any, controls: Any) -> Plan:
        check_system(system)
        controls = float_array("controls", controls, (None, len(system.control_names)))
        s0 = np.asarray(system.parameter_model.nominal, dtype=np.float64)
        states, xs = [system.initial_state()], []
        xs.append(checked_reduced(system, states[0]))
        for u in controls:
            y, x = checked_step(system, states[-1], u, s0)
            states.append(y)
            xs.append(x)
        return cls(controls, np.array(xs), states)

    def __reduce__(self) -> tuple[Any, tuple[bytes, str]]:
        """Pickled sealed (:mod:`needle_py._util.sealed`): an edited control or a swapped state is
        a ValueError on load (:func:`restored_plan`), not a plan whose states disagree with it."""
        return restored_plan, sealed((self.controls, self.reduced, list(self.states), self.rigid))

    @property
    def n_stages(self) -> int:
        return len(self.controls)

    @property
    def path(self) -> NDArray[np.float64]:
        """Tip positions in the tissue frame, (T+1, 2)."""
        return self.reduced[:, :2]

    @property
    def length(self) -> float:
        """Total inserted length, mm."""
        return float(self.reduced[-1, 3])


def restored_plan(data: bytes, digest: str) -> Plan:
    """A pickled :class:`Plan`, its checksum and its shapes checked: controls (T, n_u) and reduced
    (T+1, n_x) finite, T+1 states, a needle plan's states at stages 0 … T."""
    controls, reduced, states, rigid = unsealed("plan", data, digest)
    controls = float_array("plan.controls", controls, (None, None))
    T = len(controls)
    reduced = float_array("plan.reduced", reduced, (T + 1, None))
    if not isinstance(states, list) or len(states) != T + 1:
        raise ValueError(f"plan.states: expected {T + 1} states for {T} controls")
    stages = [s.stage for s in states if isinstance(s, State)]
    if stages and stages != list(range(T + 1)):
        raise ValueError("plan.states: not the states of stages 0 … T in order")
    return Plan(controls, reduced, states, bool(rigid))


@dataclass(frozen=True)
class PlanningResult(Sealed):
    """What a planning run produced and how it ended.

    Attributes
    ----------
    plans : list of Plan
        Distinct plans that reach the target, in the order found.
    status : {"found", "partial", "no_plan"}
        All requested plans found; some but fewer than requested when the budget ran out; none.
    tree_size : int
        Nodes in all trees grown.
    trees : int
        Trees grown (a fresh one for each plan, or when one stalls).
    iterations : int
        Expansions attempted.
    steps : int
        Simulator steps the search took (every child of every expansion).
    time_used : float
        Wall time, s.
    time_to_first : float or None
        Wall time until the first plan, s.
    message : str
        How it ended, in words.
    rejected : int
        Plans the search found in its coarsened tissue that failed when replayed in the scene's
        (:attr:`PlannerSettings.coarsening`; 0 otherwise).
    """

    plans: list[Plan]
    status: Status
    tree_size: int
    trees: int
    iterations: int
    time_used: float
    time_to_first: float | None
    message: str
    steps: int
    rejected: int = 0


def path_distance(a: NDArray[np.float64], b: NDArray[np.float64], samples: int = 64) -> float:
    """Distance between two tip paths (k, 2) or (k, 3): the largest gap between points at equal
    fractions of arc length (a discrete Fréchet-like distance that ignores how the stages are
    split), mm."""

    def lengths(d: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.hypot(d[:, 0], d[:, 1]) if d.shape[1] == 2 else np.linalg.norm(d, axis=1)

    def resample(p: NDArray[np.float64]) -> NDArray[np.float64]:
        s = np.r_[0.0, np.cumsum(lengths(np.diff(p, axis=0)))]
        t = np.linspace(0.0, s[-1], samples)
        return np.stack([np.interp(t, s, p[:, k]) for k in range(p.shape[1])], axis=1)

    return float(lengths(resample(a) - resample(b)).max())


@dataclass(frozen=True)
class PlannerSettings(Sealed):
    """What an RRT planning run is asked for, besides the scene and the simulator.

    Attributes
    ----------
    n_plans : int
        Plans wanted, >= 1.
    time_budget_s : float, optional
        Wall-time budget, s, > 0. The run ends when ``n_plans`` are found, the budget or
        ``max_iterations`` is spent. None: no wall-clock limit (then ``max_iterations`` is
        required): the run does the same work on any machine, so a seed gives the same plans.
    max_iterations : int, optional
        Expansions attempted at most, >= 1.
    n_controls : int
        Candidate controls tried per expansion (one batched Rust call): the control that steers
        at the sample and ``n_controls - 1`` random ones.
    goal_bias : float
        Probability of sampling inside the target instead of anywhere in the tissue.
    n_candidates : int
        Nodes nearest to a sample that, with the tree's frontier (its newest quarter, at least 32
        nodes), are the candidates: the nearest candidate that can reach the sample with bounded
        curvature is expanded; samples no candidate can reach are dropped.
    max_tree_iterations : int
        Expansions after which a tree that found nothing is abandoned for a fresh one.
    control_margin : float
        Fraction of each control's half-range, in [0, 1), that plans leave free at both bounds
        for the feedback controller: with 0.2, ``|c|`` <= 0.8 and δ within the middle 80% of
        [δ_min, δ_max]. The simulator clamps controls and the linear model does not see it: plans
        at the bounds spread wider and drift in Monte Carlo (at δ = δ_max every stage the tip fell
        1.9 mm short on average).
    min_path_distance : float
        Two plans are distinct when :func:`path_distance` between their tip paths is at least this, mm.
    max_stages : int, optional
        Deepest tree node, in stages; default: twice the stages of δ_min needed to reach the target.
    progress : bool
        Show a progress bar (plans found) on stderr.
    solver : {"condensed", "full"}
        How expansions solve the tissue: on a band that grows with the explored region (model
        §11; each compliance column solved once and shared by every node), or one sparse solve per
        step. The plans come out replayed with full steps either way.
    band_bytes : int, optional
        Memory bound of the growing band's compliance, bytes; beyond it the band stops growing and
        nodes it does not cover are expanded with full steps. Default (None): :data:`~needle_py.tissue.simulator.PLANAR_BAND_BYTES` (256 MiB)
        in 2-D, :data:`~needle_py.tissue.simulator.BAND_CACHE_BYTES` in 3-D (a quarter of the
        machine's memory, at most 4 GiB), where a tree's band is larger: a Med-RAD liver tree took
        in 15,819 dofs (1.9 GiB), and at 256 MiB the band stopped at 5,790 with the rest in full steps.
    aim_inside : bool
        Deepen the plans found into the target (:func:`aim_inside_target`), in the order found:
        up to the last ``AIM_TAIL_STAGES`` stages of each are regrown, and stages added, towards the
        target's deepest point, within ``insertion_range``, ``max_command`` and ``max_stages``,
        collision-free and no nearer the obstacles than the stages replaced, so that the final tip's
        target margin — its signed distance inside the target, tissue frame
        (:meth:`~needle_py.tissue.scene.Target.margin`) — is the largest found while the plan stays a
        success and at least ``min_path_distance`` from the plans deepened before it. The search
        itself is the same as without (same plans found, iterations and status; ``time_used``
        includes the deepening): deepening steers every tail at one point, so plans that differ only
        where they cross the rim merge. Comparing deepened plans in the search rejected them (default
        scene, seed 0: 2 of 3 plans in 120 s, against 3 in about 2 s), and comparing the plans found
        with deepened ones changed which were kept (``suite-angled``: 6 of 8 plans in 300 s,
        against 8 in 73 s). On by default: on the default scene and six suite scenes (8 plans each,
        2,000 closed-loop runs) it raised the validated success by 7 points on average, paired
        [+4.6, +9.5]; False keeps plans that end where the tip first enters the target, at its rim.
    coarsening : int
        3-D, deforming tissue meshed in cubes (a box or masks): the search solves the tissue on
        cubes this many times larger, covering the scene's
        (:meth:`~needle_py.tissue.scene3.Scene3.tissue_mesh`), while the tissue still ends where
        the scene's mesh does; the growing band's columns are far cheaper there. Every plan it
        finds is replayed in the scene's own tissue with full steps and kept only if it succeeds
        there (:attr:`PlanningResult.rejected` counts the others). Med-RAD liver Patient1 at 3:
        first plan 2.5 s and ten in 22.5 s, replays included, against 91.8 s and 171.6 s at 1
        (model §9). 1 (the default): the search steps in the scene's tissue. Ignored in rigid
        tissue, which solves nothing; refused in 2-D.
    """

    n_plans: int
    time_budget_s: float | None
    max_iterations: int | None = None
    n_controls: int = 2
    goal_bias: float = 0.15
    n_candidates: int = 32
    max_tree_iterations: int = 4000
    control_margin: float = 0.2
    min_path_distance: float = 1.0
    max_stages: int | None = None
    progress: bool = False
    solver: Solver = "condensed"
    band_bytes: int | None = None
    aim_inside: bool = True
    coarsening: int = 1

    def __post_init__(self) -> None:
        integer("n_plans", self.n_plans, minimum=1)
        budget = self.time_budget_s
        if budget is not None and (
            not isinstance(budget, (int, float)) or not math.isfinite(budget) or budget <= 0
        ):
            raise ValueError(f"time_budget_s: must be a positive number of seconds, got {budget!r}")
        for name in ("max_iterations", "max_stages"):
            if getattr(self, name) is not None:
                integer(name, getattr(self, name), minimum=1)
        if budget is None and self.max_iterations is None:
            raise ValueError("time_budget_s: None (no wall-clock limit) needs max_iterations")
        if not 0.0 <= self.goal_bias <= 1.0:
            raise ValueError(f"goal_bias: must be in [0, 1], got {self.goal_bias!r}")
        if not (isinstance(self.control_margin, (int, float)) and 0.0 <= self.control_margin < 1.0):
            raise ValueError(f"control_margin: must be in [0, 1), got {self.control_margin!r}")
        for name in ("n_controls", "n_candidates", "max_tree_iterations"):
            integer(name, getattr(self, name), minimum=1)
        check_choice("solver", self.solver, SOLVERS)
        if self.band_bytes is not None:
            integer("band_bytes", self.band_bytes, minimum=0)
        if not isinstance(self.progress, (bool, np.bool_)):
            raise ValueError(f"progress: must be True or False, got {self.progress!r}")
        if not isinstance(self.aim_inside, (bool, np.bool_)):
            raise ValueError(f"aim_inside: must be True or False, got {self.aim_inside!r}")
        integer("coarsening", self.coarsening, minimum=1)


class RrtPlanner:
    """Reachability-guided RRT through the simulator (model §9), after OMPL's control-based
    ``RRT``: the core's :meth:`search` grows a fresh tree per plan by goal-biased tip samples,
    expanding the nearest node that can reach the sample with bounded curvature by a batch of
    sampled controls; :meth:`solve` keeps the distinct plans it finds, replayed with full steps
    (with ``aim_inside``, deepened into the target after the search: :func:`aim_inside_target`).

    Parameters
    ----------
    sim : Simulator
        The forward model; plans are rigid iff ``sim.rigid``.
    settings : PlannerSettings

    Attributes
    ----------
    insertion_range : (float, float)
        Insertion lengths plans use, mm: [δ_min, δ_max] less the control margin at both ends.
    max_command : float
        Largest ``|c|`` plans use.
    curvature_limit : float
        Largest curvature plans use, ``max_command`` κ_max, 1/mm.
    max_stages : int
        Deepest tree node, in stages.
    """

    def __init__(self, sim: Simulator, settings: PlannerSettings) -> None:
        if settings.coarsening != 1:
            raise ValueError(
                f"coarsening: 3-D only (the plane's tissue is a triangulation, not cubes), got {settings.coarsening}"
            )
        self.sim = sim
        self.settings = settings
        needle, target = sim.scene.needle, sim.scene.target
        depth = float(np.hypot(*(target.centroid - needle.entry))) + (target.radius or 0.0)
        ranges = control_ranges(needle, settings, depth)
        self.insertion_range, self.max_command, self.max_stages = ranges
        self.curvature_limit = self.max_command * needle.max_curvature
        band_bytes = PLANAR_BAND_BYTES if settings.band_bytes is None else settings.band_bytes
        self.band = sim.planner_band(band_bytes) if settings.solver == "condensed" and not sim.rigid else None

    @property
    def ranges(self) -> ControlRanges:
        """The insertion range, largest command and most stages of this planner's plans."""
        return ControlRanges(self.insertion_range, self.max_command, self.max_stages)

    def search(self, seed: int) -> TreeSearch:
        """The core's search for these settings, from the initial state, seeded by ``seed``."""
        return self.sim.tree_search(seed, self.band, **search_options(self.settings, self.ranges))

    def solve(self, seed: int) -> PlanningResult:
        """Plan up to ``settings.n_plans`` distinct plans; equal seeds give equal plans whenever the
        run ends on the plan count or on ``max_iterations``."""
        s = self.settings
        t0 = time.perf_counter()
        seed_of(seed)
        self._check_reach()
        self._check_entry(self.sim.initial_state())
        search = self.search(seed)
        plans, time_to_first, _ = search_plans(search, s, t0, self.exact_plan, self.is_distinct)
        if s.aim_inside:
            plans = deepened_in_turn(
                plans,
                lambda plan, kept: aim_inside_target(
                    self.sim,
                    plan,
                    self.ranges,
                    distinct_from=kept,
                    min_path_distance=s.min_path_distance,
                    band=self.band,
                ),
            )
        return planning_result(plans, search, s, seed, t0, time_to_first)

    def exact_plan(self, controls: NDArray[np.float64]) -> Plan:
        """The plan of ``controls`` (T, 2) as kept: replayed with full steps (a plan found on the
        growing band has partial states), the states linearisation and Monte Carlo start from."""
        return Plan.from_controls(self.sim, controls)

    def is_distinct(self, path: NDArray[np.float64], plans: list[Plan]) -> bool:
        """Whether the tip path ``path`` (k, 2) is at least ``min_path_distance`` from every one of
        ``plans``'."""
        return all(path_distance(path, q.path) >= self.settings.min_path_distance for q in plans)

    def _check_reach(self) -> None:
        """A target no insertion of at most ``max_stages`` x δ_max can reach at the needle's curvature
        limit (:func:`reach_lower_bound` of its outline), refused before the budget is spent. The
        bound ignores the tissue and obstacles and is allowed a tenth of the tissue's diagonal for
        deformation, so a target refused here is out of reach whatever the search does."""
        scene = self.sim.scene
        needle, target = scene.needle, scene.target
        if target.polygon is not None:
            outline = target.polygon
        else:
            angle = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
            outline = target.centroid + (target.radius or 0.0) * np.c_[np.cos(angle), np.sin(angle)]
        points = _densify(outline, 0.01 * geo.extent(outline))
        need = reach_lower_bound(needle.entry, needle.heading, needle.max_curvature, points)
        longest = self.max_stages * needle.insertion_max
        slack = 0.1 * geo.extent(scene.tissue.polygon)
        k = int(np.argmin(need))
        if need[k] > longest + slack:
            rel = points[k] - needle.entry
            off = math.degrees(abs(math.remainder(math.atan2(rel[1], rel[0]) - needle.heading, 2 * math.pi)))
            raise ValueError(
                f"target: out of reach: its nearest point ({off:.0f}° off the heading) needs an insertion "
                f"of at least {need[k]:.0f} mm at the curvature limit (radius {1 / needle.max_curvature:.0f} mm), "
                f"more than the {longest:.0f} mm the planner inserts at most (max_stages {self.max_stages} "
                f"x insertion_max {needle.insertion_max:g} mm)"
            )

    def _check_entry(self, root: State) -> None:
        """A scene whose entry admits no first stage (every control collides or leaves the tissue)."""
        lo, hi = self.sim.scene.needle.insertion_min, self.sim.scene.needle.insertion_max
        controls = np.c_[np.full(9, lo), np.linspace(-1, 1, 9)]
        controls = np.vstack([controls, np.c_[np.full(9, hi), np.linspace(-1, 1, 9)]])
        if all(c.collided or c.exited for c in self.sim.expand(root, controls)):
            raise ValueError(
                "needle.entry: no reachable entry, every first stage collides or leaves the tissue"
            )


def reach_lower_bound(entry: Any, heading: float, curvature: float, points: Any) -> NDArray[np.float64]:
    """The shortest insertion, mm, that takes a tip at ``entry (2,)`` with ``heading`` (rad) to each
    of ``points (k, 2)``, moving forward with curvature at most ``curvature`` (1/mm), final heading
    free (Dubins to a point): the shortest path is an arc then the tangent (CS) or two arcs of
    opposite turn (CC) of radius r = 1/κ (Bui, Souères, Boissonnat, Laumond, ICRA 1994); every
    path of those kinds is tried and the shortest kept. Tissue and obstacles are ignored: it is a
    lower bound on what the needle needs."""
    p = np.asarray(points, dtype=np.float64) - np.asarray(entry, dtype=np.float64)
    c, s = math.cos(heading), math.sin(heading)
    x, y = p[:, 0] * c + p[:, 1] * s, -p[:, 0] * s + p[:, 1] * c
    r = 1.0 / curvature
    # Each family turning left first; the right-first ones are the same on the mirrored point.
    return np.minimum.reduce(
        [_arc_tangent(x, y, r), _arc_tangent(x, -y, r), _two_arcs(x, y, r), _two_arcs(x, -y, r)]
    )


def _turn(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Counter-clockwise angle from direction angle ``a`` to ``b``, in [0, 2π)."""
    t = np.mod(b - a, 2 * np.pi)
    return np.where(t > 2 * np.pi - 1e-9, 0.0, t)  # a full turn is a rounded zero


def _arc_tangent(x: NDArray[np.float64], y: NDArray[np.float64], r: float) -> NDArray[np.float64]:
    """Length of a left arc from the origin (heading +x) then its tangent to (x, y); inf inside the
    left turning circle (centre (0, r)). The tangent leaves at arc angle θ with d sin(θ − β) = r."""
    qx, qy = x, y - r
    d = np.hypot(qx, qy)
    with np.errstate(invalid="ignore", divide="ignore"):
        theta = _turn(np.zeros_like(d), np.arctan2(qy, qx) + np.arcsin(np.minimum(r / d, 1.0)))
        return np.where(d >= r, r * theta + np.sqrt(np.maximum(d * d - r * r, 0.0)), np.inf)


def _two_arcs(x: NDArray[np.float64], y: NDArray[np.float64], r: float) -> NDArray[np.float64]:
    """Length of a left arc from the origin then a right arc ending at (x, y), the shorter of the two
    such paths; inf where there is none. The second circle's centre is 2r from the first's, (0, r),
    and r from the point; the switch is midway between the centres."""
    cx, cy = x, y - r
    d = np.hypot(cx, cy)
    best = np.full(len(x), np.inf)
    ok = (d >= r) & (d <= 3 * r) & (d > 0)
    if not ok.any():
        return best
    d, cx, cy, px, py = d[ok], cx[ok], cy[ok], x[ok], y[ok]
    a = (3 * r * r + d * d) / (2 * d)
    h = np.sqrt(np.maximum(4 * r * r - a * a, 0.0))
    for sign in (1.0, -1.0):
        ox = a * cx / d - sign * h * cy / d  # second centre, from the first
        oy = a * cy / d + sign * h * cx / d
        first = _turn(np.full_like(d, -0.5 * np.pi), np.arctan2(oy, ox))
        # Clockwise on the second circle, from the switch (towards the first centre) to the point.
        second = _turn(np.arctan2(py - (oy + r), px - ox), np.arctan2(-oy, -ox))
        best[ok] = np.minimum(best[ok], r * (first + second))
    return best


def _densify(polygon: NDArray[np.float64], step: float) -> NDArray[np.float64]:
    """The polygon's vertices and points along its edges at most ``step`` apart, (k, 2)."""
    start, end = geo.edges(polygon)
    parts = []
    for a, b in zip(start, end, strict=True):
        n = max(1, math.ceil(float(np.hypot(*(b - a))) / step))
        parts.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    return np.vstack(parts)


def control_ranges(needle: Any, settings: PlannerSettings, depth: float) -> ControlRanges:
    """The controls an RRT's plans use (:class:`ControlRanges`) for a ``needle`` (its insertion
    range and curvature) and a target ``depth`` mm from the entry (its far side): ``control_margin``
    of each half-range left free, and at most ``settings.max_stages`` stages (default twice the
    stages of the shortest insertion that reach that depth)."""
    half = 0.5 * (needle.insertion_max - needle.insertion_min) * (1.0 - settings.control_margin)
    mid = 0.5 * (needle.insertion_max + needle.insertion_min)
    insertion_range = (mid - half, mid + half)
    default_stages = 2 * math.ceil(depth / insertion_range[0])
    max_stages = settings.max_stages if settings.max_stages is not None else default_stages
    return ControlRanges(insertion_range, 1.0 - settings.control_margin, max_stages)


def search_options(settings: PlannerSettings, ranges: ControlRanges) -> dict[str, Any]:
    """The core search's keywords (``TreeSearch``, ``TreeSearch3``) for ``settings`` and ``ranges``."""
    return {
        "n_controls": settings.n_controls,
        "goal_bias": settings.goal_bias,
        "n_candidates": settings.n_candidates,
        "max_tree_iterations": settings.max_tree_iterations,
        "insertion_range": ranges.insertion_range,
        "max_command": ranges.max_command,
        "max_stages": ranges.max_stages,
    }


def search_plans(
    search: Any,
    settings: PlannerSettings,
    t0: float,
    exact_plan: Callable[[NDArray[np.float64]], Any],
    is_distinct: Callable[[NDArray[np.float64], list[Any]], bool],
) -> tuple[list[Any], float | None, int]:
    """Runs a core search (``TreeSearch`` or ``TreeSearch3``) until ``settings.n_plans`` distinct
    plans, its iterations or its time budget (counted from ``t0``) are spent: each plan found is
    kept, as ``exact_plan`` makes it from its controls, if ``is_distinct`` from those kept; then a
    fresh tree. ``exact_plan`` returns None for a plan that fails where it is replayed (a search in
    a coarsened tissue): a fresh tree too, since this one's next plans would share the failing
    branch. The plans, the time to the first, and how many were refused so."""
    s = settings
    limit = s.max_iterations if s.max_iterations is not None else 2**63
    plans: list[Any] = []
    time_to_first = None
    rejected = 0
    bar = progress_bar(s.n_plans, "plans", "plan", s.progress)
    try:
        while len(plans) < s.n_plans and search.iterations < limit:
            budget = math.inf if s.time_budget_s is None else s.time_budget_s
            left = budget - (time.perf_counter() - t0)
            if left <= 0:
                break
            # In slices: Ctrl-C and the progress bar are served between them.
            found = search.run(limit, min(left, SEARCH_SLICE_S))
            if found is None:
                continue
            controls, path = found
            if is_distinct(path, plans):
                plan = exact_plan(controls)
                if plan is None:
                    rejected += 1
                    search.new_tree()
                    continue
                plans.append(plan)
                # The next plan grows from a fresh tree, so it is not this branch again; a
                # duplicate leaves the tree to find another way in.
                search.new_tree()
                if time_to_first is None:
                    time_to_first = time.perf_counter() - t0
                bar.update(1)
    finally:
        bar.close()
    return plans, time_to_first, rejected


def deepened_in_turn(plans: list[Any], deepen: Callable[[Any, list[Any]], Any]) -> list[Any]:
    """The plans found, each deepened into the target by ``deepen(plan, kept)`` in the order found,
    kept apart from the deepened plans before it; after the search, not in it (see
    :attr:`PlannerSettings.aim_inside`)."""
    kept: list[Any] = []
    for plan in plans:
        kept.append(deepen(plan, kept))
    return kept


def planning_result(
    plans: list[Any],
    search: Any,
    settings: PlannerSettings,
    seed: int,
    t0: float,
    time_to_first: float | None,
    rejected: int = 0,
) -> PlanningResult:
    """The :class:`PlanningResult` of a search that kept ``plans`` (and refused ``rejected``)."""
    elapsed = time.perf_counter() - t0
    status: Status
    if len(plans) >= settings.n_plans:
        status, message = "found", f"found {len(plans)} distinct plans"
    elif plans:
        status, message = "partial", f"budget spent: found {len(plans)} of {settings.n_plans} distinct plans"
    else:
        status, message = "no_plan", "no plan found within the budget"
    if rejected:
        message += f" ({rejected} found in the coarsened tissue failed in the scene's)"
    log.debug(
        "RRT, seed %d: %s after %d expansions in %.2f s (%d nodes in %d trees)",
        seed,
        message,
        search.iterations,
        elapsed,
        search.tree_size,
        search.trees,
    )
    return PlanningResult(
        plans,
        status,
        search.tree_size,
        search.trees,
        search.iterations,
        elapsed,
        time_to_first,
        message,
        search.steps,
        rejected,
    )


def plan_candidates(
    scene: Scene,
    settings: PlannerSettings,
    *,
    seed: int,
    simulator: Simulator | None = None,
    rigid: bool = False,
) -> PlanningResult:
    """Plan up to ``settings.n_plans`` distinct plans from the entry into the target: an
    :class:`RrtPlanner` with ``settings`` (where every option is described), solved once.

    Parameters
    ----------
    scene : Scene
    settings : PlannerSettings
        What the search is asked for.
    seed : int
        Seed of the sampler, >= 0. Equal seeds give equal plans whenever the run ends on the plan
        count or on ``max_iterations`` (a run cut by the wall clock ends at a machine-dependent point).
    simulator : Simulator, optional
        Reuse a simulator of ``scene`` (its ``rigid`` must match).
    rigid : bool
        Plan in rigid tissue (the baseline that ignores deformation). A keyword, not a setting: it
        chooses the tissue model the search runs in (the simulator built, or checked against the one
        given), not how it searches; :class:`RrtPlanner` takes it from its simulator.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")
    if not isinstance(settings, PlannerSettings):
        raise ValueError(f"settings: expected PlannerSettings, got {type(settings).__name__}")
    sim = simulator if simulator is not None else Simulator(scene, rigid=rigid)
    if sim.scene.fingerprint() != scene.fingerprint() or sim.rigid != rigid:
        raise ValueError("simulator: was built for another scene or another rigid mode")
    return RrtPlanner(sim, settings).solve(seed)


def replay(plan: Plan, sim: Simulator) -> list[State]:
    """Run a plan's controls from the initial state of ``sim`` (e.g. a rigid plan in deformable
    tissue); T+1 states."""
    return sim.rollout(sim.initial_state(), plan.controls)


# -- plans that aim inside the target (issue 14) -------------------------------------------------

#: Stages at the end of a plan that :func:`aim_inside_target` may replace by ones of its own: 10
#: stages of 2.8 mm (s = 28 mm) at ``|c|`` = 0.8 on the default needle make an S-turn that moves the tip
#: κ (s/2)² ≈ 2.6 mm sideways, about a target radius; shorter tails left tips off-centre (default
#: scene, seed 0, 6 plans: mean margin 1.31 mm with 4 stages, 1.64 with 6, 1.77 with 10, of 2 mm).
AIM_TAIL_STAGES = 10


class ControlRanges(NamedTuple):
    """The controls a plan may use (:attr:`RrtPlanner.ranges`): each stage's insertion length
    within ``insertion_range`` (mm), ``|c|`` at most ``max_command``, at most ``max_stages`` stages."""

    insertion_range: tuple[float, float]
    max_command: float
    max_stages: int


def aim_inside_target(
    sim: Simulator,
    plan: Plan,
    ranges: ControlRanges,
    tail_stages: int = AIM_TAIL_STAGES,
    distinct_from: Sequence[Plan] = (),
    min_path_distance: float = 0.0,
    band: PlannerBand | None = None,
) -> Plan:
    """``plan`` with its final tip moved deeper into the target, within the planner's control ranges.

    The planner stops a branch the moment the tip enters the target, so plans end at its rim, where
    a small error in closed loop misses it. This function keeps the plan's first T − k stages for
    each k = 0 … ``tail_stages`` and grows the rest greedily, one batched step per stage: from the
    current state it tries the controls that steer along the arc to the target's deepest point
    (:attr:`~needle_py.tissue.scene.Target.deepest_point`) and a grid of lengths × commands, keeps the child
    that neither collided nor left the tissue with the largest target margin
    (:meth:`~needle_py.tissue.scene.Target.margin`: the tip's signed distance inside the target, tissue
    frame), and stops when the margin no longer grows or ``max_stages`` is reached. Of every final
    state met on the way that is a success (the core's rule: tip in the target, no collision, never
    out of the tissue), comes no nearer an obstacle or the tissue boundary than the stages it
    replaces did, and is at least ``min_path_distance`` from every plan of ``distinct_from``
    (:func:`path_distance`), the one with the largest margin is returned, ``plan`` itself unless
    one is strictly deeper. No random draws: equal plans give equal results.

    Parameters
    ----------
    sim : Simulator
        The model ``plan`` was made in (rigid plans deepen in the rigid model).
    plan : Plan
        A plan whose final state is a success, with full (not growing-band) states.
    ranges : ControlRanges
        Insertion lengths (mm) and the largest ``|c|`` allowed, and the stages the returned plan may
        have at most (the planner's, :attr:`RrtPlanner.ranges`).
    tail_stages : int
        Final stages of ``plan`` that may be replaced, >= 0 (0 only adds stages after its end).
    distinct_from : sequence of Plan
        Plans the result must stay ``min_path_distance`` from (the planner's plans kept so far).
    min_path_distance : float
        mm, >= 0.
    band : PlannerBand, optional
        Try the tails on this growing band (the planner's, :meth:`Simulator.planner_band`), the
        chosen one replayed with full steps; else with full steps.

    Returns
    -------
    Plan
        Final margin >= ``plan``'s, a success, replayed with full steps; controls within the ranges.
    """
    insertion_range, max_command, max_stages = ranges
    lo, hi = check_aim(sim, plan, insertion_range, max_command, max_stages, tail_stages, min_path_distance)
    deepening = _PlanarDeepening(sim, plan, (lo, hi), max_command, distinct_from, min_path_distance, band)
    tail = deepening.best_tail(max_stages, tail_stages)
    if tail is None:
        return plan
    keep, tail_controls, tail_states = tail
    controls = np.vstack([plan.controls[:keep], *tail_controls])
    if band is not None:
        return Plan.from_controls(sim, controls)
    states = [*plan.states[: keep + 1], *tail_states]
    return Plan(controls, np.array([sim.reduced(s) for s in states]), states, sim.rigid)


def check_aim(
    sim: Any,
    plan: Any,
    insertion_range: tuple[float, float],
    max_command: float,
    max_stages: int,
    tail_stages: int,
    min_path_distance: float,
) -> tuple[float, float]:
    """The arguments of :func:`aim_inside_target` (and of its 3-D form) checked; the insertion range
    as floats."""
    needle = sim.scene.needle
    lo, hi = (float(v) for v in insertion_range)
    if not needle.insertion_min <= lo <= hi <= needle.insertion_max:
        raise ValueError(
            f"insertion_range: must lie within [{needle.insertion_min:g}, "
            f"{needle.insertion_max:g}] mm and be ordered, got ({lo:g}, {hi:g})"
        )
    if not 0.0 <= max_command <= 1.0:
        raise ValueError(f"max_command: must be in [0, 1], got {max_command!r}")
    integer("tail_stages", tail_stages, minimum=0)
    if not (isinstance(min_path_distance, (int, float)) and min_path_distance >= 0):
        raise ValueError(f"min_path_distance: must be >= 0 mm, got {min_path_distance!r}")
    final = plan.states[-1]
    if plan.rigid != sim.rigid:
        raise ValueError("plan: made in another rigid mode than sim")
    if getattr(final, "is_partial", False):
        raise ValueError(
            "plan: holds growing-band states; replay it with full steps first (RrtPlanner.exact_plan)"
        )
    if not final.success:
        raise ValueError("plan: its final state is not a success (the tip is not in the target)")
    if not plan.n_stages <= max_stages:
        raise ValueError(f"max_stages: the plan already has {plan.n_stages} stages, more than {max_stages}")
    return lo, hi


#: The best deepening found so far: (stages of the plan kept, tail controls, tail states).
Tail = tuple[int, list[NDArray[np.float64]], list[Any]]


def tangent_arc(distance: float, angle: float, max_curvature: float, longest: float) -> tuple[float, float]:
    """The arc that leaves a tip tangentially and passes through a point ``distance`` mm away at
    ``angle`` rad from its tangent (signed in 2-D, >= 0 in 3-D): (curvature 2 sin α / d, length
    d α / sin α); a point behind the tip (``|angle|`` >= π/2) or at it gets a turn towards it as hard as
    allowed, (±``max_curvature``, ``longest``)."""
    if abs(angle) < math.pi / 2 and distance > 0:
        arc = distance if abs(angle) < 1e-9 else distance * angle / math.sin(angle)
        return 2.0 * math.sin(angle) / distance, arc
    return math.copysign(max_curvature, angle), longest


def aim_lengths(lo: float, hi: float, arc: float) -> NDArray[np.float64]:
    """The insertion lengths a deepening stage tries: the ends and middle of [lo, hi] and ``arc``
    clipped to it."""
    return np.unique([lo, 0.5 * (lo + hi), hi, float(np.clip(arc, lo, hi))])


class Deepening:
    """What :func:`aim_inside_target` (and its 3-D form) measures and tries along one plan, its
    arguments checked (:func:`check_aim`); a dimension supplies :meth:`margin`, :meth:`tip`,
    :meth:`controls_from`, :meth:`expand` and :meth:`wall_distance`."""

    def __init__(
        self,
        sim: Any,
        plan: Any,
        insertion_range: tuple[float, float],
        max_command: float,
        distinct_from: Sequence[Any],
        min_path_distance: float,
    ) -> None:
        self.sim, self.plan = sim, plan
        self.lo, self.hi = insertion_range
        self.max_command = max_command
        self.distinct_from, self.min_path_distance = distinct_from, min_path_distance
        self.kappa = sim.scene.needle.max_curvature
        #: The clearance of the plan's stages after its first k, by k.
        self.replaced_clearance: dict[int, float] = {}

    def margin(self, state: Any) -> float:
        """The tip's signed distance inside the target, mm."""
        raise NotImplementedError

    def tip(self, state: Any) -> NDArray[np.float64]:
        """The tip's position, tissue frame."""
        raise NotImplementedError

    def controls_from(self, state: Any) -> NDArray[np.float64]:
        """The controls tried from ``state``: the arc to the target's deepest point (its length and
        command clipped to the ranges) with a grid around it."""
        raise NotImplementedError

    def expand(self, state: Any, controls: NDArray[np.float64]) -> list[Any]:
        """One stage from ``state`` under each control, batched."""
        raise NotImplementedError

    def wall_distance(self, points: NDArray[np.float64]) -> float:
        """Nearest approach of ``points`` to an obstacle or the tissue boundary, mm."""
        raise NotImplementedError

    def clearance(self, path: NDArray[np.float64]) -> float:
        """Nearest approach of the tip path, at stage ends and chord midpoints, to an obstacle or the
        tissue boundary, mm."""
        return self.wall_distance(np.vstack([path, 0.5 * (path[1:] + path[:-1])]))

    def best_tail(self, max_stages: int, tail_stages: int) -> Tail | None:
        """The deepest tail (the docs of :func:`aim_inside_target`) over k = 0 … ``tail_stages``
        stages replaced; None when none is strictly deeper than the plan."""
        plan = self.plan
        best: Tail = (plan.n_stages, [], [])
        best_margin = self.margin(plan.states[-1])
        for k in range(min(tail_stages, plan.n_stages - 1) + 1):
            best_margin, best = self.grow(plan.n_stages - k, max_stages, best_margin, best)
        return best if best[2] else None

    def eligible(self, keep: int, tail: list[Any]) -> bool:
        """The tail keeps at least the clearance of the stages it replaces (a tail turned hard at
        the target could otherwise cut past an obstacle the plan steered round: collision-free in
        the nominal run, likelier to collide in closed loop) and the plan stays distinct."""
        plan = self.plan
        path = np.vstack([plan.path[: keep + 1], [self.tip(s) for s in tail]])
        if keep not in self.replaced_clearance:
            self.replaced_clearance[keep] = self.clearance(plan.path[keep:])
        if self.clearance(path[keep:]) < self.replaced_clearance[keep]:
            return False
        return all(path_distance(path, q.path) >= self.min_path_distance for q in self.distinct_from)

    def grow(self, keep: int, max_stages: int, best_margin: float, best: Tail) -> tuple[float, Tail]:
        """Regrow the plan after its first ``keep`` stages greedily (the docs of
        :func:`aim_inside_target`); the best (margin, tail) of those met and ``best``."""
        state = self.plan.states[keep]
        current = self.margin(state)
        tail_controls: list[NDArray[np.float64]] = []
        tail_states: list[Any] = []
        while keep + len(tail_controls) < max_stages:
            controls = self.controls_from(state)
            children = self.expand(state, controls)
            free = [j for j, c in enumerate(children) if not (c.collided or c.exited)]
            if not free:
                break
            margins = [self.margin(children[j]) for j in free]
            j = int(np.argmax(margins))
            if not margins[j] > current:
                break  # deeper stages only lose margin from here
            state, current = children[free[j]], margins[j]
            tail_controls.append(controls[free[j]])
            tail_states.append(state)
            if state.success and current > best_margin and self.eligible(keep, tail_states):
                best_margin, best = current, (keep, list(tail_controls), list(tail_states))
        return best_margin, best


class _PlanarDeepening(Deepening):
    """The 2-D :class:`Deepening`: the tip and heading of the reduced state, the target's
    :meth:`~needle_py.tissue.scene.Target.margin`, the obstacles' and the tissue's polygons."""

    def __init__(
        self,
        sim: Simulator,
        plan: Plan,
        insertion_range: tuple[float, float],
        max_command: float,
        distinct_from: Sequence[Plan],
        min_path_distance: float,
        band: PlannerBand | None,
    ) -> None:
        super().__init__(sim, plan, insertion_range, max_command, distinct_from, min_path_distance)
        self.band = band
        self.target = sim.scene.target
        self.aim = np.asarray(self.target.deepest_point, dtype=np.float64)
        self.walls = [np.asarray(o.polygon) for o in sim.scene.obstacles] + [
            np.asarray(sim.scene.tissue.polygon)
        ]

    def margin(self, state: State) -> float:
        return float(self.target.margin(self.sim.reduced(state)[:2]))

    def tip(self, state: State) -> NDArray[np.float64]:
        return np.asarray(self.sim.reduced(state)[:2], dtype=np.float64)

    def expand(self, state: State, controls: NDArray[np.float64]) -> list[State]:
        return list(self.sim.expand(state, controls, band=self.band))

    def controls_from(self, state: State) -> NDArray[np.float64]:
        x = self.sim.reduced(state)
        delta = self.aim - x[:2]
        alpha = math.remainder(math.atan2(delta[1], delta[0]) - x[2], 2 * math.pi)
        curvature, arc = tangent_arc(float(np.hypot(*delta)), alpha, self.kappa, self.hi)
        m = self.max_command
        command = float(np.clip(curvature / self.kappa, -m, m))
        commands = np.unique([command, *np.linspace(-m, m, 5)])
        return np.array([(length, c) for length in aim_lengths(self.lo, self.hi, arc) for c in commands])

    def wall_distance(self, points: NDArray[np.float64]) -> float:
        return min(float(distance_to_boundary(points, w).min()) for w in self.walls)


# -- plans files ----------------------------------------------------------------------------------


def save_plans(path: str | Path, plans: list[Plan], scene: Scene) -> Path:
    """Write plans to an ``.npz`` file (written whole or not at all).

    Format (version 1): ``meta`` is a JSON string with ``format``, ``scene_fingerprint``,
    ``scene_name``, ``scene`` (:meth:`Scene.to_dict`, which :func:`plans_scene` rebuilds; files
    written before it lack it), ``rigid`` and ``n_plans``; for each plan i, ``controls_i`` (T, 2) and
    ``reduced_i`` (T+1, 4). Full states are not stored: :func:`load_plans` re-simulates them, which
    is exact (the simulator is deterministic) and checked against ``reduced_i``.
    """
    return write_plans(Path(path), plans, plans_meta(Path(path), plans, scene))


def plans_meta(path: Path, plans: Sequence[Any], scene: Any, **extra: Any) -> dict[str, Any]:
    """A plans file's ``meta`` (:func:`save_plans`) for ``plans`` of ``scene``, the file name and
    the plans' tissue model checked."""
    if path.suffix != ".npz":
        raise ValueError(f"path: plans files end in .npz, got {path.name}")
    rigid = {p.rigid for p in plans}
    if len(rigid) > 1:
        raise ValueError("plans: mixes rigid and deformable plans")
    return {
        "format": PLANS_FORMAT,
        **extra,
        "scene_fingerprint": scene.fingerprint(),
        "scene_name": scene.name,
        "scene": scene.to_dict(),
        "rigid": bool(rigid.pop()) if rigid else False,
        "n_plans": len(plans),
    }


def write_plans(path: Path, plans: Sequence[Any], meta: dict[str, Any]) -> Path:
    """The plans file: ``meta`` as a JSON string, then ``controls_i`` and ``reduced_i`` of each plan,
    written whole or not at all (the layout :func:`save_plans` documents)."""
    arrays: dict[str, Any] = {"meta": np.array(json.dumps(meta))}
    for i, p in enumerate(plans):
        arrays[f"controls_{i}"] = p.controls
        arrays[f"reduced_{i}"] = p.reduced
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return path


def read_plans(path: Path) -> tuple[dict[str, Any], list[tuple[Any, Any]]]:
    """A plans file's meta and its (controls, reduced) arrays, the format checked."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            stored = [(data[f"controls_{i}"], data[f"reduced_{i}"]) for i in range(int(meta["n_plans"]))]
    except FileNotFoundError:
        raise
    except Exception as err:
        raise ValueError(f"{path}: not a plans file ({err})") from None
    if meta.get("format") != PLANS_FORMAT:
        raise ValueError(f"{path}: plans format {meta.get('format')!r}, expected {PLANS_FORMAT}")
    return meta, stored


def plans_scene(path: str | Path) -> Scene:
    """The scene a plans file was made for, rebuilt from the definition :func:`save_plans` records
    and checked against its fingerprint; a ValueError naming ``scene`` when the file records only
    the fingerprint (written before the definition was) and the scene is not the built-in one of
    its name."""
    path = Path(path)
    meta, _ = read_plans(path)
    name, fingerprint = meta.get("scene_name"), meta.get("scene_fingerprint")
    try:
        if "scene" in meta:
            scene = Scene.from_dict(meta["scene"], name=str(name))
        else:
            scene = Scene.builtin(str(name))
    except ValueError:
        scene = None
    if scene is None or scene.fingerprint() != fingerprint:
        raise ValueError(f"scene: {path} records scene {name!r} only by its fingerprint; give the scene file")
    return scene


def load_plans(path: str | Path, sim: Simulator) -> list[Plan]:
    """Read a plans file written by :func:`save_plans` for ``sim``'s scene and re-simulate each plan.

    Raises ValueError if the file is not a plans file, belongs to another scene, or a replay does
    not reproduce the stored nominal states.
    """
    path = Path(path)
    meta, stored = read_plans(path)
    if meta["scene_fingerprint"] != sim.scene.fingerprint():
        raise ValueError(f"{path}: plans were made for scene {meta['scene_name']!r}, not for this scene")
    plans = []
    for i, (controls, reduced) in enumerate(stored):
        controls = float_array(f"controls_{i}", controls, (None, 2))
        states = sim.rollout(sim.initial_state(), controls)
        replayed = np.array([sim.reduced(s) for s in states])
        if sim.rigid == meta["rigid"] and not np.array_equal(replayed, reduced):
            raise ValueError(f"{path}: plan {i} does not replay to its stored states")
        plans.append(Plan(controls, replayed, states, bool(meta["rigid"])))
    return plans


# -- a simple RRT over the system contract (model §9, §12) -------------------------------------


@dataclass(frozen=True)
class SystemPlannerSettings(Sealed):
    """What :func:`plan_system` is asked for.

    Attributes
    ----------
    n_plans : int
        Plans wanted, >= 1 (a fresh tree for each).
    max_iterations : int
        Expansions attempted at most, over all trees, >= 1.
    max_stages : int
        Deepest tree node, in stages, >= 1.
    n_controls : int
        Controls ``system.propose`` offers per expansion, >= 1.
    min_final_distance : float
        A plan is kept if ``system.distance`` from its final state to every earlier plan's is at
        least this (0 keeps every plan found).
    time_budget_s : float, optional
        Wall-time budget, s (the plans then depend on the machine's speed; the iteration budget alone
        keeps them reproducible).
    """

    n_plans: int = 1
    max_iterations: int = 2000
    max_stages: int = 50
    n_controls: int = 4
    min_final_distance: float = 0.0
    time_budget_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("n_plans", "max_iterations", "max_stages", "n_controls"):
            integer(name, getattr(self, name), minimum=1)
        if not (isinstance(self.min_final_distance, (int, float)) and self.min_final_distance >= 0):
            raise ValueError(f"min_final_distance: must be >= 0, got {self.min_final_distance!r}")
        if self.time_budget_s is not None and not (
            isinstance(self.time_budget_s, (int, float)) and self.time_budget_s > 0
        ):
            raise ValueError(f"time_budget_s: must be > 0 s, got {self.time_budget_s!r}")


def plan_system(system: Any, settings: SystemPlannerSettings, seed: int) -> PlanningResult:
    """RRT in any :class:`~needle_py.contract.System` (the needle keeps :class:`RrtPlanner`).

    Each iteration draws a target x from ``system.sample``, takes the node nearest to it by
    ``system.distance`` among those shallower than ``max_stages``, steps it by each of the
    ``system.propose`` controls at the nominal parameters, and keeps the child nearest to the
    target among those whose :class:`~needle_py.contract.Outcome` neither collided nor exited. A child
    that reached the goal ends the tree with a plan. Equal seeds give equal plans when the run ends
    on the plan count or the iteration budget.
    """
    check_system(system)
    if not isinstance(settings, SystemPlannerSettings):
        raise ValueError(f"settings: expected SystemPlannerSettings, got {type(settings).__name__}")
    rng = np.random.default_rng(seed_of(seed))
    n_x, n_u = len(system.state_names), len(system.control_names)
    s0 = np.asarray(system.parameter_model.nominal, dtype=np.float64)
    bounds = tuple(np.asarray(b, dtype=np.float64) for b in system.control_bounds())
    t0 = time.perf_counter()
    plans: list[Plan] = []
    iterations = nodes = trees = steps = 0
    time_to_first = None
    root = system.initial_state()
    x_root = checked_reduced(system, root)
    while len(plans) < settings.n_plans and iterations < settings.max_iterations:
        if settings.time_budget_s is not None and time.perf_counter() - t0 > settings.time_budget_s:
            break
        trees += 1
        states, xs, controls, parents, depth = [root], [x_root], [np.zeros(n_u)], [-1], [0]
        found = None
        while found is None and iterations < settings.max_iterations:
            if settings.time_budget_s is not None and time.perf_counter() - t0 > settings.time_budget_s:
                break
            iterations += 1
            target = checked_vector("sample", system.sample(rng), n_x)
            d = checked_vector("distance", system.distance(target, np.array(xs)), len(xs), "distances")
            d = np.where(np.array(depth) < settings.max_stages, d, np.inf)
            i = int(np.argmin(d))
            if not np.isfinite(d[i]):
                break
            best, tried = _expand_system_node(system, states[i], target, rng, settings.n_controls, s0, bounds)
            steps += tried
            if best is None:
                continue
            states.append(best[1])
            xs.append(best[2])
            controls.append(best[3])
            parents.append(i)
            depth.append(depth[i] + 1)
            if best[4]:
                found = len(states) - 1
        nodes += len(states)
        if found is None:
            continue
        chain = _chain(found, parents)
        plan = Plan(
            np.array([controls[k] for k in chain[1:]]).reshape(-1, n_u),
            np.array([xs[k] for k in chain]),
            [states[k] for k in chain],
        )
        far = all(
            float(system.distance(plan.reduced[-1], q.reduced[-1][None, :])[0]) >= settings.min_final_distance
            for q in plans
        )
        if far:
            plans.append(plan)
            if time_to_first is None:
                time_to_first = time.perf_counter() - t0
    elapsed = time.perf_counter() - t0
    status, message = _system_status(len(plans), settings.n_plans)
    return PlanningResult(plans, status, nodes, trees, iterations, elapsed, time_to_first, message, steps)


def _expand_system_node(
    system: Any,
    state: Any,
    target: NDArray[np.float64],
    rng: np.random.Generator,
    n_controls: int,
    s0: Any,
    bounds: tuple[NDArray[np.float64], ...],
) -> tuple[tuple[float, Any, NDArray[np.float64], NDArray[np.float64], bool] | None, int]:
    """One expansion of :func:`plan_system`: the ``system.propose`` controls (clipped to the bounds)
    stepped from ``state`` at the nominal parameters ``s0``; the child nearest ``target`` that neither collided nor exited, as
    (distance, state, x, u, reached), the first that reached the goal winning; and the steps taken."""
    n_u = len(system.control_names)
    low, high = bounds
    proposal = np.asarray(system.propose(state, target, rng, n_controls))
    if proposal.shape != (n_controls, n_u) or not np.all(np.isfinite(proposal)):
        raise ValueError(
            f"system.propose: returned controls of shape {proposal.shape}, expected finite ({n_controls}, {n_u})"
        )
    best = None
    steps = 0
    for u in np.clip(proposal, low, high):
        y, x = checked_step(system, state, u, s0)
        steps += 1
        o = checked_outcome(system, y)
        if o.collided or o.exited:
            continue
        dist = float(checked_vector("distance", system.distance(target, x[None, :]), 1, "distances")[0])
        if best is None or dist < best[0] or o.reached:
            best = (dist, y, x, u, o.reached)
            if o.reached:
                break
    return best, steps


def _chain(node: int, parents: list[int]) -> list[int]:
    """The tree's nodes from the root to ``node``."""
    chain = []
    while node >= 0:
        chain.append(node)
        node = parents[node]
    return chain[::-1]


def _system_status(found: int, wanted: int) -> tuple[Status, str]:
    if found >= wanted:
        return "found", f"found {found} plans"
    if found:
        return "partial", f"budget spent: found {found} of {wanted} plans"
    return "no_plan", "no plan found within the budget"
