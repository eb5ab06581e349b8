"""Simulation-based RRT planner (DESIGN §9): candidate plans through deforming tissue.

The forward model is the coupled simulator; every tree node keeps its reduced state x and its full
simulator state y. Expansion tries several sampled controls from a node in one batched Rust call and
keeps the collision-free child closest to the sample. Plans are read off the tree each time a child
reaches the (deformed) target, the simulator's ``reached`` flag, without having collided or left the
tissue; only plans whose paths differ from those already found by at least ``min_path_distance`` are
kept.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ._arrays import float_array
from ._geometry import points_in_polygon
from ._io import atomic_path
from .scene import Scene
from .simulator import Simulator, State

Status = Literal["found", "partial", "no_plan"]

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
    def from_controls(cls, sim: Simulator, controls: Any) -> Plan:
        """The plan of running ``controls`` (T, 2) from the initial state of ``sim``."""
        states = sim.rollout(sim.initial_state(), controls)
        return cls(np.asarray(controls, dtype=np.float64), np.array([sim.reduced(s) for s in states]), states, sim.rigid)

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


@dataclass(frozen=True)
class PlanningResult:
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
    time_used : float
        Wall time, s.
    time_to_first : float or None
        Wall time until the first plan, s.
    message : str
        How it ended, in words.
    """

    plans: list[Plan]
    status: Status
    tree_size: int
    trees: int
    iterations: int
    time_used: float
    time_to_first: float | None
    message: str


def path_distance(a: NDArray[np.float64], b: NDArray[np.float64], samples: int = 64) -> float:
    """Distance between two tip paths (k, 2): the largest gap between points at equal fractions of
    arc length (a discrete Fréchet-like distance that ignores how the stages are split), mm."""

    def resample(p: NDArray[np.float64]) -> NDArray[np.float64]:
        s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(p, axis=0).T))]
        t = np.linspace(0.0, s[-1], samples)
        return np.c_[np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])]

    return float(np.hypot(*(resample(a) - resample(b)).T).max())


class _Tree:
    """RRT nodes with a KD-tree over tip positions, rebuilt as the tree grows; the nodes added
    since the last rebuild are searched by a vectorised scan."""

    def __init__(self, rigid: bool) -> None:
        self.rigid = rigid
        self.n = 0
        self.pos = np.empty((1024, 2))
        self.heading = np.empty(1024)
        self.stage = np.empty(1024, dtype=np.int64)
        self.states: list[State] = []
        self.parents: list[int] = []
        self.controls: list[NDArray[np.float64]] = []
        self.reduced: list[NDArray[np.float64]] = []
        self.kd: cKDTree | None = None
        self.indexed = 0

    def add(self, state: State, x: NDArray[np.float64], parent: int, control: NDArray[np.float64]) -> int:
        if self.n == len(self.pos):
            self.pos = np.resize(self.pos, (2 * self.n, 2))
            self.heading = np.resize(self.heading, 2 * self.n)
            self.stage = np.resize(self.stage, 2 * self.n)
        self.pos[self.n], self.heading[self.n], self.stage[self.n] = x[:2], x[2], state.stage
        self.n += 1
        self.states.append(state)
        self.reduced.append(x)
        self.parents.append(parent)
        self.controls.append(control)
        if self.n - self.indexed > max(32, self.n // 4):
            self.kd = cKDTree(self.pos[: self.n])
            self.indexed = self.n
        return self.n - 1

    def candidates(self, p: NDArray[np.float64], k: int) -> NDArray[np.int64]:
        """Indices of about the k nodes nearest to p (the indexed ones by KD-tree, plus all recent)."""
        found = np.empty(0, dtype=np.int64)
        if self.kd is not None:
            _, idx = self.kd.query(p, k=min(k, self.indexed))
            found = np.atleast_1d(idx).astype(np.int64)
        return np.r_[found, np.arange(self.indexed, self.n)]

    def branch(self, node: int) -> tuple[list[int], NDArray[np.float64]]:
        """Node indices root → node and the controls along them (T, 2)."""
        chain = [node]
        while self.parents[chain[-1]] >= 0:
            chain.append(self.parents[chain[-1]])
        chain.reverse()
        return chain, np.array([self.controls[i] for i in chain[1:]]).reshape(-1, 2)


def reachability(
    positions: NDArray[np.float64], headings: NDArray[np.float64], sample: NDArray[np.float64], kappa_max: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """For tips at ``positions`` (k, 2) with ``headings`` (k,), the distance to ``sample`` and the
    curvature of the arc that leaves each tip tangentially and passes through it, 2 sin α / d with α
    the bearing off the heading; a sample behind a tip (|α| > π/2) gets infinite curvature. A
    bevel tip reaches the sample iff |curvature| <= κ_max (the reachability-guided metric of needle
    RRTs)."""
    delta = sample - positions
    d = np.hypot(delta[:, 0], delta[:, 1])
    alpha = np.angle(np.exp(1j * (np.arctan2(delta[:, 1], delta[:, 0]) - headings)))
    curvature = np.where(np.abs(alpha) < math.pi / 2, 2.0 * np.sin(alpha) / np.maximum(d, 1e-12), np.inf)
    return d, curvature


def plan_candidates(
    scene: Scene,
    n_plans: int,
    time_budget_s: float,
    seed: int,
    rigid: bool = False,
    *,
    simulator: Simulator | None = None,
    max_iterations: int | None = None,
    n_controls: int = 2,
    goal_bias: float = 0.15,
    n_candidates: int = 32,
    max_tree_iterations: int = 4000,
    control_margin: float = 0.2,
    min_path_distance: float = 1.0,
    max_stages: int | None = None,
    progress: bool = False,
) -> PlanningResult:
    """Plan up to ``n_plans`` distinct plans from the entry into the target.

    Parameters
    ----------
    scene : Scene
    n_plans : int
        Plans wanted, >= 1.
    time_budget_s : float
        Wall-time budget, s, > 0. The run ends when ``n_plans`` are found, the budget or
        ``max_iterations`` is spent.
    seed : int
        Seed of the sampler. Equal seeds give equal plans whenever the run ends on the plan count or
        on ``max_iterations`` (a run cut by the wall clock ends at a machine-dependent point).
    rigid : bool
        Plan in rigid tissue (the baseline that ignores deformation).
    simulator : Simulator, optional
        Reuse a simulator of ``scene`` (its ``rigid`` must match).
    n_controls : int
        Candidate controls tried per expansion (one batched Rust call): the control that steers
        at the sample and ``n_controls - 1`` random ones.
    goal_bias : float
        Probability of sampling inside the target instead of anywhere in the tissue.
    n_candidates : int
        Nodes nearest to a sample (KD-tree) among which the nearest one that can reach it with
        bounded curvature is expanded; samples no candidate can reach are dropped.
    control_margin : float
        Fraction of each control's half-range, in [0, 1), that plans leave free at both bounds
        for the feedback controller: with 0.2, |c| <= 0.8 and δ within the middle 80% of
        [δ_min, δ_max]. The simulator clamps controls and the linear model does not see it: plans
        at the bounds spread wider and drift in Monte Carlo (at δ = δ_max every stage the tip fell
        1.9 mm short on average).
    max_tree_iterations : int
        Expansions after which a tree that found nothing is abandoned for a fresh one.
    min_path_distance : float
        Two plans are distinct when :func:`path_distance` between their tip paths is at least this, mm.
    max_stages : int, optional
        Deepest tree node, in stages; default: twice the stages of δ_min needed to reach the target.
    progress : bool
        Show a progress bar (plans found) on stderr.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")
    if isinstance(n_plans, bool) or not isinstance(n_plans, (int, np.integer)) or n_plans < 1:
        raise ValueError(f"n_plans: must be an integer >= 1, got {n_plans!r}")
    if not isinstance(time_budget_s, (int, float)) or not math.isfinite(time_budget_s) or time_budget_s <= 0:
        raise ValueError(f"time_budget_s: must be a positive number of seconds, got {time_budget_s!r}")
    if max_iterations is not None and (not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1):
        raise ValueError(f"max_iterations: must be an integer >= 1, got {max_iterations!r}")
    if not 0.0 <= goal_bias <= 1.0:
        raise ValueError(f"goal_bias: must be in [0, 1], got {goal_bias!r}")
    if not (isinstance(control_margin, (int, float)) and 0.0 <= control_margin < 1.0):
        raise ValueError(f"control_margin: must be in [0, 1), got {control_margin!r}")
    if n_controls < 1:
        raise ValueError(f"n_controls: must be >= 1, got {n_controls!r}")
    sim = simulator if simulator is not None else Simulator(scene, rigid=rigid)
    if sim.scene.fingerprint() != scene.fingerprint() or sim.rigid != rigid:
        raise ValueError("simulator: was built for another scene or another rigid mode")

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    needle = scene.needle
    half = 0.5 * (needle.insertion_max - needle.insertion_min) * (1.0 - control_margin)
    mid = 0.5 * (needle.insertion_max + needle.insertion_min)
    lo, hi = mid - half, mid + half
    max_command = 1.0 - control_margin
    target = scene.target
    depth = float(np.hypot(*(target.centroid - needle.entry))) + (target.radius or 0.0)
    if max_stages is None:
        max_stages = 2 * math.ceil(depth / lo)
    polygon = np.asarray(scene.tissue.polygon)
    bbox_lo, bbox_hi = polygon.min(0), polygon.max(0)
    kappa = max_command * needle.max_curvature  # the curvature plans may use
    root_state = sim.initial_state()
    root_x = sim.reduced(root_state)
    _check_entry(sim, root_state, needle.insertion_min, needle.insertion_max)

    plans: list[Plan] = []
    time_to_first = None
    iterations = nodes = trees = 0
    tree = _Tree(rigid)
    tree_iterations = 0
    bar = _progress_bar(n_plans, progress)
    try:
        while len(plans) < n_plans:
            if time.perf_counter() - t0 > time_budget_s or (max_iterations is not None and iterations >= max_iterations):
                break
            if tree.n == 0 or tree_iterations >= max_tree_iterations:
                # A fresh tree for each plan: later plans are not the first plan's branch again.
                nodes += tree.n
                trees += 1
                tree, tree_iterations = _Tree(rigid), 0
                tree.add(root_state, root_x, -1, np.zeros(2))
            iterations += 1
            tree_iterations += 1
            goal_sample = rng.random() < goal_bias
            sample = _sample(rng, goal_sample, target, polygon, bbox_lo, bbox_hi)
            # Nearest node from which the bevel tip can reach the sample (reachability-guided).
            idx = tree.candidates(sample, n_candidates)
            d, curvature = reachability(tree.pos[idx], tree.heading[idx], sample, kappa)
            ok = (np.abs(curvature) <= kappa) & (tree.stage[idx] < max_stages)
            if not ok.any():
                continue
            j = int(np.argmin(np.where(ok, d, np.inf)))
            near, dist, curv = int(idx[j]), float(d[j]), float(curvature[j])
            # Extend towards the sample; towards the goal keep extending while it stays reachable
            # (the "connect" heuristic), so that a branch that gets close also gets in.
            for _ in range(max_stages if goal_sample else 1):
                node, reached = self_extend(sim, tree, near, sample, dist, curv, needle.max_curvature, max_command, lo, hi, n_controls, rng)
                if node is None:
                    break
                if reached is not None:
                    plan = reached
                    if all(path_distance(plan.path, q.path) >= min_path_distance for q in plans):
                        plans.append(plan)
                        if time_to_first is None:
                            time_to_first = time.perf_counter() - t0
                        bar.update(1)
                        # The next plan grows from a fresh tree, so it is not this branch again; a
                        # duplicate leaves the tree to find another way in.
                        tree_iterations = max_tree_iterations
                    break
                near = node
                if tree.stage[near] >= max_stages:
                    break
                d1, c1 = reachability(tree.pos[near : near + 1], tree.heading[near : near + 1], sample, kappa)
                if not abs(c1[0]) <= kappa or d1[0] >= dist:
                    break
                dist, curv = float(d1[0]), float(c1[0])
    finally:
        bar.close()
    nodes += tree.n
    elapsed = time.perf_counter() - t0
    if len(plans) >= n_plans:
        status, message = "found", f"found {len(plans)} distinct plans"
    elif plans:
        status, message = "partial", f"budget spent: found {len(plans)} of {n_plans} distinct plans"
    else:
        status, message = "no_plan", "no plan found within the budget"
    return PlanningResult(plans, status, nodes, trees, iterations, elapsed, time_to_first, message)


def self_extend(
    sim: Simulator, tree: _Tree, near: int, sample, dist: float, curvature: float, kappa_max: float,
    max_command: float, lo: float, hi: float, n_controls: int, rng,
) -> tuple[int | None, Plan | None]:
    """One expansion of node ``near`` towards ``sample``: the steering control (the arc through the
    sample, its length clipped to [δ_min, δ_max]) and random ones, stepped in one batched call; the
    collision-free child closest to the sample joins the tree. Returns (new node or None, the plan
    if the child reached the target)."""
    controls = np.c_[rng.uniform(lo, hi, n_controls), rng.uniform(-max_command, max_command, n_controls)]
    half_turn = 0.5 * curvature * dist  # = α, the bearing off the heading
    arc = dist if abs(half_turn) < 1e-9 else dist * half_turn / math.sin(half_turn)
    controls[0] = [np.clip(arc, lo, hi), np.clip(curvature / kappa_max, -max_command, max_command)]
    children = sim.expand(tree.states[near], controls)
    free = [k for k, c in enumerate(children) if not (c.collided or c.exited)]
    if not free:
        return None, None
    best = min(free, key=lambda k: float(np.hypot(*(children[k].tip_material - sample))))
    child = children[best]
    x = sim.reduced(child)
    if not child.reached:
        return tree.add(child, x, near, controls[best]), None
    chain, chain_controls = tree.branch(near)
    plan = Plan(
        np.vstack([chain_controls, controls[best]]),
        np.array([tree.reduced[i] for i in chain] + [x]),
        [tree.states[i] for i in chain] + [child],
        tree.rigid,
    )
    return near, plan


def _sample(rng, goal: bool, target, polygon, lo, hi) -> NDArray[np.float64]:
    if goal:
        if target.is_disc:
            r = target.radius * math.sqrt(rng.random())
            a = rng.uniform(0, 2 * math.pi)
            return np.asarray(target.center) + r * np.array([math.cos(a), math.sin(a)])
        tlo, thi = np.asarray(target.polygon).min(0), np.asarray(target.polygon).max(0)
        while True:
            p = rng.uniform(tlo, thi)
            if target.contains(p):
                return p
    while True:
        p = rng.uniform(lo, hi)
        if points_in_polygon(p[None, :], polygon)[0]:
            return p


def _check_entry(sim: Simulator, root: State, lo: float, hi: float) -> None:
    """A scene whose entry admits no first stage (every control collides or leaves the tissue)."""
    controls = np.c_[np.full(9, lo), np.linspace(-1, 1, 9)]
    controls = np.vstack([controls, np.c_[np.full(9, hi), np.linspace(-1, 1, 9)]])
    if all(c.collided or c.exited for c in sim.expand(root, controls)):
        raise ValueError("needle.entry: no reachable entry, every first stage collides or leaves the tissue")


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress_bar(total: int, enabled: bool) -> Any:
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc="plans", unit="plan")


def replay(plan: Plan, sim: Simulator) -> list[State]:
    """Run a plan's controls from the initial state of ``sim`` (e.g. a rigid plan in deformable
    tissue); T+1 states."""
    return sim.rollout(sim.initial_state(), plan.controls)


def succeeded(state: State) -> bool:
    """The nominal outcome the planner asks for: reached, never collided, never left the tissue."""
    return bool(state.reached and not state.collided and not state.exited)


# -- plans files ----------------------------------------------------------------------------------


def save_plans(path: str | Path, plans: list[Plan], scene: Scene) -> Path:
    """Write plans to an ``.npz`` file (written whole or not at all).

    Format (version 1): ``meta`` is a JSON string with ``format``, ``scene_fingerprint``,
    ``scene_name``, ``rigid`` and ``n_plans``; for each plan i, ``controls_i`` (T, 2) and
    ``reduced_i`` (T+1, 4). Full states are not stored: :func:`load_plans` re-simulates them, which
    is exact (the simulator is deterministic) and checked against ``reduced_i``.
    """
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path: plans files end in .npz, got {path.name}")
    rigid = {p.rigid for p in plans}
    if len(rigid) > 1:
        raise ValueError("plans: mixes rigid and deformable plans")
    meta = {
        "format": PLANS_FORMAT,
        "scene_fingerprint": scene.fingerprint(),
        "scene_name": scene.name,
        "rigid": bool(rigid.pop()) if rigid else False,
        "n_plans": len(plans),
    }
    arrays: dict[str, Any] = {"meta": np.array(json.dumps(meta))}
    for i, p in enumerate(plans):
        arrays[f"controls_{i}"] = p.controls
        arrays[f"reduced_{i}"] = p.reduced
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return path


def load_plans(path: str | Path, sim: Simulator) -> list[Plan]:
    """Read a plans file written by :func:`save_plans` for ``sim``'s scene and re-simulate each plan.

    Raises ValueError if the file is not a plans file, belongs to another scene, or a replay does
    not reproduce the stored nominal states.
    """
    path = Path(path)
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
