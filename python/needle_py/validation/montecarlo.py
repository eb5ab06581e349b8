"""Closed- and open-loop Monte-Carlo validation in the full simulator (model §8), run in Rust in parallel.

Each run draws the tissue parameters (once per run, ``"persistent"``, or every stage,
``"per_stage"``), actuation and imaging noise every stage and the initial pose error, then executes
the plan in closed loop: u_t = clamp(u*_t + L_t x̂_t), a full simulator step, a noisy observation,
and the Kalman update of the model the controller was designed on. Runs are independent streams
keyed by (seed, run index): results do not depend on the thread count or on how the runs are split
into chunks. Any other :class:`~needle_py.contract.System` runs the same loop over its ``step`` in
Python (:func:`run_system_chunk`), its draws from the system's ``draw_run``. The chunks are tasks of :func:`needle_py._util.parallel.run_tasks`, so they can run on any
``concurrent.futures.Executor`` (a process pool, a Dask cluster) with the same results, bit for bit.

Open loop (``loop="open"``) executes the nominal controls alone, u_t = ū_t, under the same draws: it
is the closed loop with every gain zero (L = K = A = B = H = 0, so x̂ stays 0 and u_t = ū_t + 0 is ū_t
exactly), which the same code runs on both solvers and any executor. It has no sensor; its runs draw
as the default sensor's closed-loop runs do (the needle's "tissue", a System's first), their imaging
noise unused, so run i of an open-loop validation meets the tissue, initial error and actuation
noise of run i of that sensor's closed loop with the same seed (common random numbers).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._util.arrays import integer, real_number, seed_of
from .._util.choices import LOOPS, NOISE_MODELS, SENSORS, SOLVERS, Loop, NoiseModel, Solver, check_choice
from .._util.parallel import check_executor, run_tasks
from .._util.progress import progress_bar
from .._util.sealed import Sealed
from ..contract import (
    check_runs_on_normals,
    check_system,
    checked_observation,
    checked_outcome,
    checked_reduced,
    checked_step,
    clamped_control,
    draw_run,
    draws_from_normals,
    observation_size,
)
from ..estimation.controller import PlanController, plan_id
from ..planning.planner import Plan
from ..systems.needle3 import NeedleSystem3
from ..tissue.simulator import DEFAULT_BAND_WIDTH, Simulator, State

log = logging.getLogger(__name__)

#: How the runs draw the persistent parameters (model §8).
Mode = NoiseModel


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default)."""
    if n <= 0:
        raise ValueError("n: must be > 0")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # The interval always holds p; at p = 0 or 1 round-off can put its end an ulp short of it.
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


@dataclass(frozen=True)
class MonteCarloResult(Sealed):
    """Outcomes of closed- or open-loop runs of one plan.

    Attributes
    ----------
    success_rate : float
    interval : (float, float)
        95% Wilson interval of the success rate.
    n_runs : int
    counts : dict
        ``success``, ``collided``, ``exited``, ``missed`` (no collision, no exit, final tip outside
        the target).
    collisions : (n_obstacles, T) int
        First collisions by obstacle and stage.
    final_deviation : (n_runs, 4)
        x_T − x*_T of every run (tissue frame).
    trajectories : (k, T+1, 4)
        Reduced states of the first k runs.
    mode : {"persistent", "per_stage"}
    seed : int
    success : (n_runs,) bool
        Per-run success (the core's rule), in run order.
    solver : {"condensed", "full"}
    fallbacks : int
        Condensed runs that left the band and finished with full steps (exact either way).
    band : dict or None
        The condensed band: ``dofs``, ``nodes``, ``nbytes``, ``margin`` and ``radius`` (mm).
    loop : {"closed", "open"}
    """

    success_rate: float
    interval: tuple[float, float]
    n_runs: int
    counts: dict[str, int]
    collisions: NDArray[np.int64]
    final_deviation: NDArray[np.float64]
    trajectories: NDArray[np.float64] = field(repr=False)
    success: NDArray[np.bool_] = field(repr=False)
    mode: Mode = "persistent"
    seed: int = 0
    solver: Solver = "full"
    fallbacks: int = 0
    band: dict[str, float] | None = None
    loop: Loop = "closed"

    @property
    def final_std(self) -> NDArray[np.float64]:
        """Standard deviation of the final reduced state, (4,)."""
        return self.final_deviation.std(axis=0, ddof=1)


@dataclass(frozen=True)
class MonteCarloRequest(Sealed):
    """One plan's validation, the arguments of :func:`monte_carlo`; a list of them runs as one set
    of tasks in :func:`monte_carlo_many`. ``sim`` may be any :class:`~needle_py.contract.System`
    (runs over its ``step`` in Python, :func:`run_system_chunk`; ``solver`` and ``band_width`` are
    the needle core's and do not apply). ``loop="open"`` runs the nominal controls alone and does
    not read ``controller`` (None allowed)."""

    sim: Simulator | Any
    plan: Plan
    controller: PlanController | None
    n_runs: int
    seed: int
    mode: Mode = "persistent"
    keep_trajectories: int = 0
    chunk: int = 1024
    solver: Solver = "condensed"
    band_width: float = DEFAULT_BAND_WIDTH
    loop: Loop = "closed"


@dataclass(frozen=True)
class RunChunk:
    """Runs ``first_run .. first_run + n_runs`` of one plan's streams keyed by ``seed``: one task.

    Everything a worker needs, and it pickles (the simulator as its scene, mode and mesh; the
    condensed band as the path and width it is rebuilt from, once per worker process; a
    :class:`~needle_py.contract.System` when it pickles).

    Attributes
    ----------
    sim : Simulator or System
        The needle's runs go to the core; a System's run over its ``step`` (:func:`run_system_chunk`).
    start : State
        The plan's first state.
    reduced : (T+1, n_x)
        Nominal reduced states x*.
    z_nominal : (T+1, n_z)
        Nominal observations.
    controls : (T, n_u)
        Nominal controls u*.
    gains : (L (T, n_u, n), K (T, n, n_z), A (T, n, n), B (T, n, n_u), H (T+1, n_z, n))
        All zero in open loop.
    seed, first_run, n_runs, keep_trajectories : int
    mode : {"persistent", "per_stage"}
    sensor : str
    band_path : (k, 2) or None
        Nominal shaft (material frame) of the condensed band; None for full steps (and a System).
    band_width : float
    normals : (n_runs, d) or None
        Chosen standard normals, a row per run, instead of the streams keyed by ``seed``
        (``first_run`` then only numbers the rows; ``keep_trajectories`` keeps the first rows): the
        runs of importance sampling and control variates (:mod:`needle_py.certification`). Row i
        gives exactly the run the streams make from the same normals.
    """

    sim: Simulator | Any
    start: State | Any
    reduced: NDArray[np.float64]
    z_nominal: NDArray[np.float64]
    controls: NDArray[np.float64]
    gains: tuple[NDArray[np.float64], ...]
    seed: int
    first_run: int
    n_runs: int
    mode: Mode
    sensor: str
    keep_trajectories: int
    band_path: NDArray[np.float64] | None = None
    band_width: float = DEFAULT_BAND_WIDTH
    normals: NDArray[np.float64] | None = field(default=None, repr=False)


#: The per-run columns of the core's run table, in run order.
_RUN_COLUMNS = (
    "success",
    "collided",
    "exited",
    "in_target",
    "collision_obstacle",
    "collision_stage",
    "final_deviation",
    "trajectories",
    "fell_back",
)


@dataclass(frozen=True)
class ChunkRuns:
    """What one :class:`RunChunk` returns: the per-run ``columns`` (:data:`_RUN_COLUMNS`, each with
    the chunk's runs first) and the condensed band's size (None for full steps)."""

    columns: dict[str, NDArray[Any]]
    band: dict[str, float] | None


def runs_in_core(sim: Any) -> bool:
    """Whether ``sim``'s runs go to the core: the needle simulators (2-D, and the 3-D needle's
    System); any other System runs over its ``step``."""
    return isinstance(sim, (Simulator, NeedleSystem3))


def run_chunk(chunk: RunChunk) -> ChunkRuns:
    """Run one chunk in the core (its runs in parallel on the process's threads), or, for a
    System, over its ``step`` (:func:`run_system_chunk`)."""
    if not runs_in_core(chunk.sim):
        return run_system_chunk(chunk)
    # The 2-D and 3-D simulators take the same arguments.
    sim: Any = chunk.sim.sim if isinstance(chunk.sim, NeedleSystem3) else chunk.sim
    band = None if chunk.band_path is None else sim.condensed_band(chunk.band_path, chunk.band_width)
    args = (chunk.start, (chunk.reduced, chunk.z_nominal, chunk.controls), chunk.gains, band)
    common: dict[str, Any] = {
        "mode": chunk.mode,
        "sensor": chunk.sensor,
        "keep_trajectories": chunk.keep_trajectories,
    }
    if chunk.normals is not None:
        normals = np.ascontiguousarray(chunk.normals, dtype=np.float64)
        raw = sim.monte_carlo_on_normals(*args, normals=normals, **common)
    else:
        raw = sim.monte_carlo(
            *args, seed=chunk.seed, first_run=chunk.first_run, n_runs=chunk.n_runs, **common
        )
    return ChunkRuns(
        {k: getattr(raw, k) for k in _RUN_COLUMNS},
        None
        if band is None
        else {
            "dofs": band.dofs,
            "nodes": band.nodes,
            "nbytes": band.nbytes,
            "margin": band.margin,
            "radius": band.radius,
        },
    )


def run_system_chunk(chunk: RunChunk) -> ChunkRuns:
    """The closed-loop runs of a chunk over the system's ``step`` (model §8, as the core runs
    them): run i draws everything from :func:`~needle_py.contract.draw_run` (seed, i), starts at
    ``with_reduced(y*_0, x*_0 + initial)``, and per stage applies u = u*_t + L_t x̂ clamped to the admissible controls (:func:`~needle_py.contract.clamped_control`),
    steps with that stage's parameters, observes with the stage's imaging noise and updates x̂
    with the applied control. A run steps on to T after a collision or an exit (so that every run
    has a final deviation) and fails by the first state that collided or exited; it succeeds when
    no state did and the final one reached the goal. Open loop is this loop with all gains zero.
    With ``chunk.normals``, row i's draws are :func:`~needle_py.contract.draws_from_normals` of it
    (a system with its own ``draw_run`` is driven so only if it maps normals itself:
    :func:`~needle_py.contract.runs_on_normals`)."""
    system: Any = chunk.sim  # a System: run_chunk sends the needle's chunks to the core
    T = len(chunk.controls)
    L, K, A, B, H = chunk.gains
    n, n_z = A.shape[1], H.shape[1]
    n_x = chunk.reduced.shape[1]
    x_star_T = chunk.reduced[-1]
    cols: dict[str, list[Any]] = {k: [] for k in _RUN_COLUMNS}
    if chunk.normals is not None:
        check_runs_on_normals(system)
    for i, run in enumerate(range(chunk.first_run, chunk.first_run + chunk.n_runs)):
        d = _draws_of_run(system, chunk, i, T)
        y = system.with_reduced(chunk.start, chunk.reduced[0] + d.initial)
        x = checked_reduced(system, y, "with_reduced")
        xhat = np.zeros(n)
        kept = i if chunk.normals is not None else run
        trajectory = [x] if kept < chunk.keep_trajectories else None
        collided = exited = False
        obstacle = stage = -1
        for t in range(T):
            u = chunk.controls[t] + L[t] @ xhat
            if not np.all(np.isfinite(u)):
                raise ValueError(
                    f"monte_carlo: the feedback control of stage {t + 1} is not finite (controller gains overflow)"
                )
            applied = clamped_control(system, u)
            y, x = checked_step(system, y, applied, d.parameters[t])
            prior = A[t] @ xhat + B[t] @ (applied - chunk.controls[t])
            z = checked_observation(system, y, chunk.sensor, n_z)
            xhat = prior + K[t] @ (z + d.imaging[t] - chunk.z_nominal[t + 1] - H[t + 1] @ prior)
            o = checked_outcome(system, y)
            if o.collided and not collided:
                collided, obstacle, stage = True, int(o.obstacle), t
            exited = exited or o.exited
            if trajectory is not None:
                trajectory.append(x)
        if not np.all(np.isfinite(xhat)):
            raise ValueError("monte_carlo: the final estimate is not finite (controller gains overflow)")
        reached = checked_outcome(system, y).reached
        cols["success"].append(reached and not collided and not exited)
        cols["collided"].append(collided)
        cols["exited"].append(exited)
        cols["in_target"].append(reached)
        cols["collision_obstacle"].append(obstacle)
        cols["collision_stage"].append(stage)
        cols["final_deviation"].append(x - x_star_T)
        cols["fell_back"].append(False)
        if trajectory is not None:
            cols["trajectories"].append(np.array(trajectory))
    columns: dict[str, NDArray[Any]] = {}
    for k, v in cols.items():
        if k == "final_deviation":
            columns[k] = np.array(v, dtype=np.float64).reshape(-1, n_x)
        elif k == "trajectories":
            columns[k] = np.array(v, dtype=np.float64).reshape(-1, T + 1, n_x)
        elif k in ("collision_obstacle", "collision_stage"):
            columns[k] = np.array(v, dtype=np.int64)
        else:
            columns[k] = np.array(v, dtype=bool)
    return ChunkRuns(columns, None)


def _draws_of_run(system: Any, chunk: RunChunk, i: int, T: int) -> Any:
    """The draws of the chunk's i-th run: its stream's, or its row of chosen normals."""
    if chunk.normals is None:
        return draw_run(system, chunk.seed, chunk.first_run + i, T, chunk.mode, chunk.sensor)
    return draws_from_normals(system, chunk.normals[i], T, chunk.mode, chunk.sensor)


#: Most Monte-Carlo runs of one plan (``n_runs``, ``--runs``): checked before any chunk is built
#: (10⁸ runs of a plan are days of computing; a standard error of 5e-5 needs fewer).
MAX_RUNS = 10**8


def chunks_of(r: MonteCarloRequest) -> list[RunChunk]:
    """Check a request and split its runs into chunks of ``r.chunk`` (the last one shorter)."""
    n_runs = integer("n_runs", r.n_runs, minimum=1, maximum=MAX_RUNS)
    seed = seed_of(r.seed)
    check_choice("mode", r.mode, NOISE_MODELS)
    check_choice("solver", r.solver, SOLVERS)
    check_choice("loop", r.loop, LOOPS)
    keep = integer("keep_trajectories", r.keep_trajectories, minimum=0)
    chunk = integer("chunk", r.chunk, minimum=1)
    sim, plan = r.sim, r.plan
    if not isinstance(plan, Plan):
        raise ValueError(f"plan: expected a Plan, got {type(plan).__name__}")
    needle = isinstance(sim, Simulator)
    if not needle:
        check_system(sim)
    if r.loop == "closed":
        sensor, gains = _closed_loop_gains(sim, plan, r.controller)
    else:
        sensor, gains = _open_loop_gains(sim, plan)
    band_path, width = None, real_number("band_width", r.band_width)
    if runs_in_core(sim):
        if r.solver == "condensed" and not (sim.sim if isinstance(sim, NeedleSystem3) else sim).rigid:
            if not width > 0:
                raise ValueError(f"band_width: must be > 0 mm, got {width:g}")
            band_path = np.ascontiguousarray(plan.states[-1].shaft_material(), dtype=np.float64)
    if r.loop == "open":  # K = 0: the innovation, and so the nominal observations, are never read
        z_nominal = np.zeros((plan.n_stages + 1, gains[1].shape[2]))
    elif needle:
        z_nominal = np.array([sim.observe(y, sensor) for y in plan.states])
    else:
        n_z = observation_size(sim, sensor)
        z_nominal = np.array([checked_observation(sim, y, sensor, n_z) for y in plan.states])
    reduced, controls = np.ascontiguousarray(plan.reduced), np.ascontiguousarray(plan.controls)
    return [
        RunChunk(
            sim,
            plan.states[0],
            reduced,
            z_nominal,
            controls,
            gains,
            seed,
            first,
            min(chunk, n_runs - first),
            r.mode,
            sensor,
            keep,
            band_path,
            width,
        )
        for first in range(0, n_runs, chunk)
    ]


def _closed_loop_gains(
    sim: Simulator | Any, plan: Plan, controller: Any
) -> tuple[str, tuple[NDArray[np.float64], ...]]:
    """The sensor and (L, K, A, B, H) of a plan's controller, checked against the plan and ``sim``."""
    if not isinstance(controller, PlanController):
        raise ValueError(f"controller: expected a PlanController, got {type(controller).__name__}")
    if controller.plan_id != plan_id(plan.controls, plan.reduced) or controller.n_stages != plan.n_stages:
        raise ValueError("controller: was designed for another plan")
    c, m = controller.controller, controller.controller.model
    for name, value in (("L", c.L), ("K", c.K), ("A", m.A), ("B", m.B), ("H", m.H)):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"controller.{name}: contains NaN or infinity")
    if isinstance(sim, Simulator):
        check_choice("sensor", controller.sensor, SENSORS)
    else:
        observation_size(sim, controller.sensor)
        n_x = len(sim.state_names)
        if m.n < n_x or np.shape(plan.reduced)[1] != n_x:
            raise ValueError(
                f"controller: its state size {m.n} does not fit the system's reduced state ({n_x})"
            )
    return controller.sensor, tuple(
        np.ascontiguousarray(a, dtype=np.float64) for a in (c.L, c.K, m.A, m.B, m.H)
    )


def _open_loop_gains(sim: Simulator | Any, plan: Plan) -> tuple[str, tuple[NDArray[np.float64], ...]]:
    """The draw layout's sensor (the needle's "tissue", a System's first) and all-zero (L, K, A, B,
    H) on the reduced state: the closed loop with them applies u_t = ū_t (module docstring)."""
    T, n_u = np.shape(plan.controls)
    sensor: str
    if isinstance(sim, Simulator):
        sensor, n_x = SENSORS[0], 4
        n_z = len(sim.observe(plan.states[0], sensor))
    else:
        sensor, n_x = str(tuple(sim.sensors)[0]), len(sim.state_names)
        n_z = observation_size(sim, sensor)
        if np.shape(plan.reduced)[1] != n_x:
            raise ValueError(
                f"plan: its reduced state has {np.shape(plan.reduced)[1]} entries, the system's {n_x}"
            )
    shapes = ((T, n_u, n_x), (T, n_x, n_z), (T, n_x, n_x), (T, n_x, n_u), (T + 1, n_z, n_x))
    return sensor, tuple(np.zeros(shape) for shape in shapes)


def combine_chunks(r: MonteCarloRequest, parts: Sequence[ChunkRuns]) -> MonteCarloResult:
    """The result of a request from its chunks' runs, in run order."""
    runs = {k: np.concatenate([p.columns[k] for p in parts]) for k in _RUN_COLUMNS}
    n_runs = int(r.n_runs)
    success = runs["success"]
    n_ok = int(success.sum())
    if isinstance(r.sim, Simulator):
        n_obstacles = len(r.sim.scene.obstacles)
    else:  # a system names no obstacle count: as many as its runs hit
        n_obstacles = int(runs["collision_obstacle"].max(initial=-1)) + 1
    collisions = np.zeros((n_obstacles, r.plan.n_stages), dtype=np.int64)
    for o, t in zip(runs["collision_obstacle"], runs["collision_stage"], strict=True):
        if o >= 0 and t < r.plan.n_stages:
            collisions[o, t] += 1
    counts = {
        "success": n_ok,
        "collided": int(runs["collided"].sum()),
        "exited": int((runs["exited"] & ~runs["collided"]).sum()),
        "missed": int((~runs["in_target"] & ~runs["collided"] & ~runs["exited"]).sum()),
    }
    band = parts[0].band
    return MonteCarloResult(
        success_rate=n_ok / n_runs,
        interval=wilson_interval(n_ok, n_runs),
        n_runs=n_runs,
        counts=counts,
        collisions=collisions,
        final_deviation=runs["final_deviation"],
        trajectories=runs["trajectories"],
        mode=r.mode,
        seed=int(r.seed),
        success=success,
        solver="full" if band is None else "condensed",
        fallbacks=int(runs["fell_back"].sum()),
        band=band,
        loop=r.loop,
    )


def monte_carlo_many(
    requests: Sequence[MonteCarloRequest],
    executor: Executor | None = None,
    progress: bool = False,
) -> list[MonteCarloResult]:
    """Several validations as one set of tasks, one per (plan, run chunk), on ``executor`` (this
    process when None); results in request order, equal bit for bit to running each here.

    Every request is checked before any task starts. The progress bar counts runs as chunks finish.
    """
    check_executor(executor)
    requests = list(requests)
    for r in requests:
        if not isinstance(r, MonteCarloRequest):
            raise ValueError(f"requests: expected MonteCarloRequest items, got {type(r).__name__}")
    chunks = [chunks_of(r) for r in requests]
    tasks = [c for cs in chunks for c in cs]
    log.debug(
        "Monte Carlo: %d plans, %d runs in %d tasks on %s",
        len(requests),
        sum(int(r.n_runs) for r in requests),
        len(tasks),
        "this process" if executor is None else type(executor).__name__,
    )
    with progress_bar(sum(int(r.n_runs) for r in requests), "Monte Carlo", "run", progress) as bar:
        parts = run_tasks(run_chunk, tasks, executor, on_done=lambda i, _: bar.update(tasks[i].n_runs))
    out, at = [], 0
    for r, cs in zip(requests, chunks, strict=True):
        out.append(combine_chunks(r, parts[at : at + len(cs)]))
        at += len(cs)
    return out


def monte_carlo(
    sim: Simulator | Any,
    plan: Plan,
    controller: PlanController | None,
    n_runs: int,
    seed: int,
    mode: Mode = "persistent",
    keep_trajectories: int = 0,
    chunk: int = 1024,
    progress: bool = False,
    solver: Solver = "condensed",
    band_width: float = DEFAULT_BAND_WIDTH,
    executor: Executor | None = None,
    loop: Loop = "closed",
) -> MonteCarloResult:
    """Validate ``plan`` with its ``controller`` by ``n_runs`` closed-loop runs in ``sim``: the
    needle simulator (in Rust), or any :class:`~needle_py.contract.System` (over its ``step``, with
    the same seeding rule: run i draws from the stream keyed by (seed, i), :func:`run_system_chunk`).

    The controller's own noise model is independent of ``mode``: a per-stage controller can be run
    against persistent tissue, which is how the noise-model experiment compares them.

    ``solver="condensed"`` (model §11) steps the tissue on a band of ``band_width`` mm around the
    plan's nominal shaft, exactly (to round-off) as the full solve would; a run whose tip leaves the
    band, or whose Poisson ratio differs from the nominal (σ_ν > 0), continues with full steps and is
    counted in ``fallbacks``. ``solver="full"`` takes one sparse solve per step.

    The runs go in chunks of ``chunk``, one task each, to ``executor`` (any
    ``concurrent.futures.Executor``; this process when None); the result does not depend on the
    executor, the number of workers or ``chunk``.

    ``loop="open"`` executes the nominal controls alone (u_t = ū_t) under the same draws, on either
    solver; ``controller`` is not read (module docstring).
    """
    return monte_carlo_many(
        [
            MonteCarloRequest(
                sim, plan, controller, n_runs, seed, mode, keep_trajectories, chunk, solver, band_width, loop
            )
        ],
        executor,
        progress,
    )[0]
