"""The RRT planner in 3-D (model §9 with the tip of model §14): candidate plans through a
tetrahedral tissue, with the core's search (``_core.TreeSearch3``).

The search is the 2-D one's, written once in the core over the dimension: goal-biased tip samples
in the tissue or the target, the nearest node that reaches a sample inside the curvature-bounded
cone (the arc leaving the tip tangentially through the sample bends at most ``max_command`` κ_max),
a batch of controls (δ, c1, c2) — the one along that arc, the rest uniform in δ and on the disc
``|c| <= max_command`` — and the collision-free child nearest the sample. In deforming tissue the
expansions step on the growing band of model §11 (``solver="condensed"``, the default: the dofs
within reach of an expanded tip join it, each compliance column solved once, at most
``band_bytes`` of it), the same as full steps to round-off; a plan is kept, replayed with full
steps, if its tip path is at least ``min_path_distance`` from those kept. With
``PlannerSettings.coarsening`` above 1 the search runs in the tissue meshed in larger cubes (inside
the scene's) and each plan is replayed in the scene's own tissue and kept only if it succeeds there.
With
``PlannerSettings.aim_inside`` (the default) the plans kept then end deeper inside the target
(:func:`aim_inside_target3`, the 2-D deepening with the 3-D tip, target and walls) instead of at its
rim.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from .._core import State3, TreeSearch3
from .._util.arrays import float_array, seed_of
from .._util.sealed import sealed, unsealed
from ..tissue.scene3 import Scene3
from ..tissue.simulator import BAND_CACHE_BYTES, Simulator3
from .planner import (
    AIM_TAIL_STAGES,
    ControlRanges,
    Deepening,
    PlannerSettings,
    PlanningResult,
    aim_lengths,
    check_aim,
    control_ranges,
    deepened_in_turn,
    path_distance,
    planning_result,
    plans_meta,
    read_plans,
    search_options,
    search_plans,
    tangent_arc,
    write_plans,
)


@dataclass(frozen=True)
class Plan3:
    """A nominal 3-D plan: controls and the states they produce from the initial state.

    Attributes
    ----------
    controls : (T, 3)
        (δ mm, c1, c2) per stage, ``c1² + c2² <= 1``.
    states : list of T+1 State3
        The full simulator states.
    rigid : bool
        Planned with deformation switched off.
    """

    controls: NDArray[np.float64]
    states: list[State3] = field(repr=False)
    rigid: bool = False

    @classmethod
    def from_controls(cls, sim: Simulator3, controls: Any) -> Plan3:
        """The plan of running ``controls`` (T, 3) from the initial state of ``sim``."""
        c = float_array("controls", controls, (None, 3))
        return cls(c, sim.rollout(sim.initial_state(), c), sim.rigid)

    def __reduce__(self) -> tuple[Any, tuple[bytes, str]]:
        """Pickled sealed, as :class:`~needle_py.planning.planner.Plan`."""
        return restored_plan3, sealed((self.controls, list(self.states), self.rigid))

    @property
    def n_stages(self) -> int:
        return len(self.controls)

    @property
    def path(self) -> NDArray[np.float64]:
        """Tip positions in the tissue frame, (T+1, 3)."""
        return np.array([s.tip_material for s in self.states])

    @property
    def frames(self) -> NDArray[np.float64]:
        """Tip frames in the tissue frame, (T+1, 3, 3), columns e1 (bevel), e2, the tangent."""
        return np.array([s.frame for s in self.states])

    @property
    def length(self) -> float:
        """Total inserted length, mm."""
        return float(self.states[-1].inserted_length)

    @property
    def reduced(self) -> NDArray[np.float64]:
        """(T+1, 7): x_t = (P, ξ, L) of model §14 with ξ the rotation vector of the tip frame
        against the entry frame (R_t = R_0 exp([ξ]×)), tissue frame."""
        frames = self.frames
        xi = Rotation.from_matrix(np.einsum("ji,tjk->tik", frames[0], frames)).as_rotvec()
        lengths = np.array([s.inserted_length for s in self.states])
        return np.column_stack([self.path, xi, lengths])


def restored_plan3(data: bytes, digest: str) -> Plan3:
    """A pickled :class:`Plan3`, its checksum and shapes checked."""
    controls, states, rigid = unsealed("plan", data, digest)
    controls = float_array("plan.controls", controls, (None, 3))
    T = len(controls)
    if not isinstance(states, list) or len(states) != T + 1 or not all(isinstance(s, State3) for s in states):
        raise ValueError(f"plan.states: expected {T + 1} 3-D states for {T} controls")
    if [s.stage for s in states] != list(range(T + 1)):
        raise ValueError("plan.states: not the states of stages 0 … T in order")
    return Plan3(controls, states, bool(rigid))


class RrtPlanner3:
    """The reachability-guided RRT through the 3-D simulator (see the module).

    Parameters
    ----------
    sim : Simulator3
        The forward model; plans are rigid iff ``sim.rigid``.
    settings : PlannerSettings
        As in 2-D; ``max_command`` bounds ``|c|`` on the disc, ``solver`` and ``band_bytes`` choose
        the growing band or full steps for the search, and ``aim_inside`` deepens the plans found
        (:func:`aim_inside_target3`, with full steps).

    Attributes
    ----------
    ranges : ControlRanges
        The insertion range, largest ``|c|`` and most stages of the plans.
    band : PlannerBand3 or None
        The growing band the expansions step on (None in rigid tissue or with ``solver="full"``).
    """

    def __init__(self, sim: Simulator3, settings: PlannerSettings) -> None:
        if not isinstance(sim, Simulator3):
            raise ValueError(f"sim: expected a Simulator3, got {type(sim).__name__}")
        if not isinstance(settings, PlannerSettings):
            raise ValueError(f"settings: expected PlannerSettings, got {type(settings).__name__}")
        self.sim = sim
        self.settings = settings
        depth = float(np.linalg.norm(sim.target_center - sim.entry)) + sim.target_radius
        self.ranges: ControlRanges = control_ranges(sim.scene.needle, settings, depth)
        #: The simulator the search steps in: ``sim`` itself, or its tissue coarsened
        #: (``settings.coarsening``, deforming tissue only).
        self.search_sim = sim if sim.rigid else sim.coarsened(settings.coarsening)
        band_bytes = BAND_CACHE_BYTES if settings.band_bytes is None else settings.band_bytes
        self.band = (
            self.search_sim.planner_band(band_bytes)
            if settings.solver == "condensed" and not sim.rigid
            else None
        )

    def search(self, seed: int) -> TreeSearch3:
        """The core's search for these settings, from the initial state, seeded by ``seed``."""
        return self.search_sim.tree_search(seed, self.band, **search_options(self.settings, self.ranges))

    def solve(self, seed: int) -> PlanningResult:
        """Plan up to ``settings.n_plans`` distinct plans (a :class:`PlanningResult` of
        :class:`Plan3`); equal seeds give equal plans whenever the run ends on the plan count or on
        ``max_iterations``."""
        t0 = time.perf_counter()
        seed = seed_of(seed)
        self._check_reach()
        self._check_entry(self.sim)
        if self.search_sim is not self.sim:
            self._check_entry(self.search_sim)
        search = self.search(seed)
        s = self.settings
        plans, time_to_first, rejected = search_plans(search, s, t0, self.exact_plan, self.is_distinct)
        if s.aim_inside:
            plans = deepened_in_turn(
                plans,
                lambda plan, kept: aim_inside_target3(
                    self.sim, plan, self.ranges, distinct_from=kept, min_path_distance=s.min_path_distance
                ),
            )
        return planning_result(plans, search, s, seed, t0, time_to_first, rejected)

    def exact_plan(self, controls: NDArray[np.float64]) -> Plan3 | None:
        """The plan of ``controls`` replayed in the scene's tissue with full steps; None when the
        search ran in a coarsened tissue and the replay fails (collides, leaves the tissue or misses
        the target)."""
        plan = Plan3.from_controls(self.sim, controls)
        if self.search_sim is not self.sim and not plan.states[-1].success:
            return None
        return plan

    def is_distinct(self, path: NDArray[np.float64], plans: list[Plan3]) -> bool:
        """Whether the tip path ``path`` (k, 3) is at least ``min_path_distance`` from every one of
        ``plans``'."""
        return all(path_distance(path, q.path) >= self.settings.min_path_distance for q in plans)

    def _check_reach(self) -> None:
        """A target no insertion of at most ``max_stages`` x δ_max can reach, refused before the
        budget is spent: every path to a target point is at least as long as the straight line to
        it, and one to a point behind the entry plane turns its tangent by 90° or more, which takes
        at least π / (2 κ_max). Allowed a tenth of the tissue's diagonal for deformation."""
        needle = self.sim.scene.needle
        points = self.sim.surfaces()[-1][0] - self.sim.entry
        ahead = points @ self.sim.frame[:, 2]
        turn = np.where(ahead > 0.0, 0.0, 0.5 * np.pi / needle.max_curvature)
        need = np.maximum(np.linalg.norm(points, axis=1), turn)
        nodes = np.asarray(self.sim.nodes)
        longest = self.ranges.max_stages * needle.insertion_max
        slack = 0.1 * float(np.linalg.norm(nodes.max(axis=0) - nodes.min(axis=0)))
        k = int(np.argmin(need))
        if need[k] > longest + slack:
            raise ValueError(
                f"target: out of reach: its nearest point needs an insertion of at least {need[k]:.0f} mm, more "
                f"than the {longest:.0f} mm the planner inserts at most (max_stages {self.ranges.max_stages} "
                f"x insertion_max {needle.insertion_max:g} mm)"
            )

    def _check_entry(self, sim: Simulator3) -> None:
        """A scene whose entry admits no first stage in ``sim`` (every control of a grid over the
        insertion range and the disc collides or leaves the tissue), refused before the budget is
        spent."""
        needle = sim.scene.needle
        angle = np.linspace(0.0, 2 * np.pi, 8, endpoint=False)
        disc = np.r_[[[0.0, 0.0]], np.c_[np.cos(angle), np.sin(angle)]]
        controls = np.vstack(
            [np.c_[np.full(len(disc), d), disc] for d in (needle.insertion_min, needle.insertion_max)]
        )
        children = sim.expand(sim.initial_state(), controls)
        if all(c.collided or c.exited for c in children):
            if sim is not self.sim:
                raise ValueError(
                    f"coarsening: every first stage collides or leaves the tissue meshed in cubes "
                    f"{sim.coarsening} times larger (the entry lies too near its edge); use a smaller one"
                )
            _, inside, _ = sim.regions_at(np.asarray(sim.entry, dtype=np.float64)[None, :])
            names = [o.name for o, hit in zip(sim.scene.obstacles, inside[0], strict=True) if hit]
            why = f": the entry lies inside obstacle {', '.join(map(repr, names))}" if names else ""
            raise ValueError(
                f"needle.entry: no reachable entry, every first stage collides or leaves the tissue{why}"
            )


def aim_inside_target3(
    sim: Simulator3,
    plan: Plan3,
    ranges: ControlRanges,
    tail_stages: int = AIM_TAIL_STAGES,
    distinct_from: Sequence[Plan3] = (),
    min_path_distance: float = 0.0,
) -> Plan3:
    """``plan`` with its final tip moved deeper into the target, within the planner's control ranges:
    :func:`~needle_py.planning.planner.aim_inside_target` in 3-D.

    The same greedy regrowth of the plan's last k = 0 … ``tail_stages`` stages, one batched step
    (:meth:`Simulator3.expand`) per stage, with the 3-D tip: from each state it tries the exact arc
    to the target's deepest point (:attr:`Simulator3.target_deepest_point`) — leaving the tip
    tangentially, its curvature vector along the aim's offset normal to the tangent, in the tip
    frame's (e1, e2) as the core's steering does, ``|c|`` clipped to ``max_command`` — and a grid of
    lengths × commands on the disc (none, and ``max_command`` in six directions starting at the aim's);
    the margin is :meth:`Simulator3.target_margin`, and the clearance kept is to the obstacles'
    surfaces and the tissue mesh's boundary (:meth:`Simulator3.wall_distance`). The result is the deepest success met that comes no nearer
    those than the stages it replaces and stays ``min_path_distance`` from ``distinct_from``; ``plan``
    itself unless one is strictly deeper. No random draws. In deforming tissue the tails are tried with
    full steps (the growing band is the search's alone in 3-D): 2.5 s a plan on the block in 10 mm
    cubes, 48 s on ``block3d`` (after a 13 s search).

    Parameters
    ----------
    sim : Simulator3
        The model ``plan`` was made in.
    plan : Plan3
        A plan whose final state is a success.
    ranges : ControlRanges
        The planner's (:attr:`RrtPlanner3.ranges`).
    tail_stages, distinct_from, min_path_distance
        As in 2-D.

    Returns
    -------
    Plan3
        Final margin >= ``plan``'s, a success; its states those of :meth:`Simulator3.rollout` of its
        controls; controls within the ranges.
    """
    if not isinstance(sim, Simulator3):
        raise ValueError(f"sim: expected a Simulator3, got {type(sim).__name__}")
    if not isinstance(plan, Plan3):
        raise ValueError(f"plan: expected a Plan3, got {type(plan).__name__}")
    insertion_range, max_command, max_stages = ranges
    lo, hi = check_aim(sim, plan, insertion_range, max_command, max_stages, tail_stages, min_path_distance)
    deepening = _VolumeDeepening(sim, plan, (lo, hi), max_command, distinct_from, min_path_distance)
    tail = deepening.best_tail(max_stages, tail_stages)
    if tail is None:
        return plan
    keep, tail_controls, tail_states = tail
    controls = np.vstack([plan.controls[:keep], *tail_controls])
    return Plan3(controls, [*plan.states[: keep + 1], *tail_states], sim.rigid)


#: Directions on the disc at ``max_command`` that a 3-D deepening stage tries, the first the aim's.
AIM_DIRECTIONS_3D = 6


class _VolumeDeepening(Deepening):
    """The 3-D :class:`~needle_py.planning.planner.Deepening` (the docs of :func:`aim_inside_target3`)."""

    sim: Simulator3

    def __init__(
        self,
        sim: Simulator3,
        plan: Plan3,
        insertion_range: tuple[float, float],
        max_command: float,
        distinct_from: Sequence[Plan3],
        min_path_distance: float,
    ) -> None:
        super().__init__(sim, plan, insertion_range, max_command, distinct_from, min_path_distance)
        self.aim = sim.target_deepest_point

    def margin(self, state: State3) -> float:
        return float(self.sim.target_margin(state.tip_material)[0])

    def tip(self, state: State3) -> NDArray[np.float64]:
        return np.asarray(state.tip_material, dtype=np.float64)

    def expand(self, state: State3, controls: NDArray[np.float64]) -> list[State3]:
        return self.sim.expand(state, controls)

    def controls_from(self, state: State3) -> NDArray[np.float64]:
        frame = np.asarray(state.frame)
        w = self.aim - state.tip_material
        along = float(frame[:, 2] @ w)
        lateral = frame[:, :2].T @ w  # the aim's offset normal to the tangent, in (e1, e2)
        sideways = float(np.hypot(*lateral))
        curvature, arc = tangent_arc(
            float(np.linalg.norm(w)), math.atan2(sideways, along), self.kappa, self.hi
        )
        bearing = math.atan2(lateral[1], lateral[0]) if sideways > 0 else 0.0
        m = self.max_command
        r = min(abs(curvature) / self.kappa, m)
        angles = bearing + 2 * np.pi * np.arange(AIM_DIRECTIONS_3D) / AIM_DIRECTIONS_3D
        commands = np.vstack(
            [
                [r * math.cos(bearing), r * math.sin(bearing)],
                [0.0, 0.0],
                m * np.c_[np.cos(angles), np.sin(angles)],
            ]
        )
        commands = np.unique(commands, axis=0)
        lengths = aim_lengths(self.lo, self.hi, arc)
        return np.array([(length, c1, c2) for length in lengths for c1, c2 in commands])

    def wall_distance(self, points: NDArray[np.float64]) -> float:
        return float(self.sim.wall_distance(points).min())


def plan_candidates3(
    scene: Scene3,
    settings: PlannerSettings,
    *,
    seed: int,
    simulator: Simulator3 | None = None,
    rigid: bool = False,
) -> PlanningResult:
    """Plan up to ``settings.n_plans`` distinct 3-D plans from the entry into the target: an
    :class:`RrtPlanner3`, solved once (the 3-D counterpart of
    :func:`~needle_py.planning.planner.plan_candidates`; ``rigid`` plans kinematically, as UNC's
    planners do)."""
    if not isinstance(scene, Scene3):
        raise ValueError(f"scene: expected a Scene3, got {type(scene).__name__}")
    sim = simulator if simulator is not None else Simulator3(scene, rigid=rigid)
    if sim.scene.fingerprint() != scene.fingerprint() or sim.rigid != rigid:
        raise ValueError("simulator: was built for another scene or another rigid mode")
    return RrtPlanner3(sim, settings).solve(seed)


def save_plans3(path: str | Path, plans: list[Plan3], scene: Scene3) -> Path:
    """Write 3-D plans to an ``.npz`` file (written whole or not at all), the layout of
    :func:`~needle_py.planning.planner.save_plans` with ``dimension`` 3 in ``meta``, ``scene``
    :meth:`Scene3.to_dict`, ``controls_i`` (T, 3) and ``reduced_i`` (T+1, 7) (:attr:`Plan3.reduced`)."""
    return write_plans(Path(path), plans, plans_meta(Path(path), plans, scene, dimension=3))


def load_plans3(path: str | Path, sim: Simulator3) -> list[Plan3]:
    """Read a file of :func:`save_plans3` for ``sim``'s scene and re-simulate each plan; a
    ValueError if it is not a 3-D plans file, belongs to another scene, or a replay in the tissue
    model it was planned in does not reproduce its stored states bit for bit."""
    path = Path(path)
    meta, stored = read_plans(path)
    if meta.get("dimension") != 3:
        raise ValueError(f"{path}: not a 3-D plans file")
    if meta["scene_fingerprint"] != sim.scene.fingerprint():
        raise ValueError(f"{path}: plans were made for scene {meta['scene_name']!r}, not for this scene")
    plans = []
    for i, (controls, reduced) in enumerate(stored):
        plan = Plan3.from_controls(sim, float_array(f"controls_{i}", controls, (None, 3)))
        if sim.rigid == meta["rigid"] and not np.array_equal(plan.reduced, reduced):
            raise ValueError(f"{path}: plan {i} does not replay to its stored states")
        plans.append(plan)
    return plans
