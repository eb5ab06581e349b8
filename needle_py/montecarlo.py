"""Closed-loop Monte-Carlo validation in the full simulator (DESIGN §8), run in Rust in parallel.

Each run draws the tissue parameters (once per run, ``"persistent"``, or every stage,
``"per_stage"``), actuation and imaging noise every stage and the initial pose error, then executes
the plan in closed loop: u_t = clamp(u*_t + L_t x̂_t), a full simulator step, a noisy observation,
and the Kalman update of the model the controller was designed on. Runs are independent streams
keyed by (seed, run index): results do not depend on the thread count or on how the runs are split
into chunks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ._choices import NOISE_MODELS, SOLVERS, NoiseModel, Solver, check_choice
from ._progress import progress_bar
from .design import PlanController, plan_id
from .planning import Plan
from .simulator import DEFAULT_BAND_WIDTH, Simulator

#: How the runs draw the persistent parameters (DESIGN §8).
Mode = NoiseModel


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default)."""
    if n <= 0:
        raise ValueError("n: must be > 0")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class MonteCarloResult:
    """Outcomes of closed-loop runs of one plan.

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

    @property
    def final_std(self) -> NDArray[np.float64]:
        """Standard deviation of the final reduced state, (4,)."""
        return self.final_deviation.std(axis=0, ddof=1)


def monte_carlo(
    sim: Simulator,
    plan: Plan,
    controller: PlanController,
    n_runs: int,
    seed: int,
    mode: Mode = "persistent",
    keep_trajectories: int = 0,
    chunk: int = 1024,
    progress: bool = False,
    solver: Solver = "condensed",
    band_width: float = DEFAULT_BAND_WIDTH,
) -> MonteCarloResult:
    """Validate ``plan`` with its ``controller`` by ``n_runs`` closed-loop runs in ``sim``.

    The controller's own noise model is independent of ``mode``: a per-stage controller can be run
    against persistent tissue, which is how the noise-model experiment compares them.

    ``solver="condensed"`` (DESIGN §11) steps the tissue on a band of ``band_width`` mm around the
    plan's nominal shaft, exactly (to round-off) as the full solve would; a run whose tip leaves the
    band, or whose Poisson ratio differs from the nominal (σ_ν > 0), continues with full steps and is
    counted in ``fallbacks``. ``solver="full"`` takes one sparse solve per step.
    """
    if isinstance(n_runs, bool) or not isinstance(n_runs, (int, np.integer)) or n_runs <= 0:
        raise ValueError(f"n_runs: must be a positive integer, got {n_runs!r}")
    check_choice("mode", mode, NOISE_MODELS)
    check_choice("solver", solver, SOLVERS)
    if isinstance(keep_trajectories, bool) or not isinstance(keep_trajectories, (int, np.integer)) or keep_trajectories < 0:
        raise ValueError(f"keep_trajectories: must be an integer >= 0, got {keep_trajectories!r}")
    if not isinstance(controller, PlanController):
        raise ValueError(f"controller: expected a PlanController, got {type(controller).__name__}")
    if controller.plan_id != plan_id(plan.controls, plan.reduced) or controller.n_stages != plan.n_stages:
        raise ValueError("controller: was designed for another plan")
    c, m = controller.controller, controller.controller.model
    for name, value in (("L", c.L), ("K", c.K), ("A", m.A), ("B", m.B), ("H", m.H)):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"controller.{name}: contains NaN or infinity")
    z_nominal = np.array([sim.observe(y, controller.sensor) for y in plan.states])
    gains = [np.ascontiguousarray(a, dtype=np.float64) for a in (c.L, c.K, m.A, m.B, m.H)]
    band = None if solver == "full" else sim.condensed_band(plan.states[-1].shaft_material(), band_width)
    parts = []
    with progress_bar(n_runs, "Monte Carlo", "run", progress) as bar:
        for first in range(0, n_runs, chunk):
            count = min(chunk, n_runs - first)
            parts.append(sim._core.monte_carlo(
                plan.states[0], np.ascontiguousarray(plan.reduced), z_nominal, np.ascontiguousarray(plan.controls),
                *gains, mode=mode, sensor=controller.sensor, seed=int(seed), first_run=first, n_runs=count,
                keep_trajectories=keep_trajectories, band=band,
            ))
            bar.update(count)
    runs = {k: np.concatenate([getattr(p, k) for p in parts])
            for k in ("success", "collided", "exited", "in_target", "collision_obstacle", "collision_stage",
                      "final_deviation", "trajectories", "fell_back")}
    success = runs["success"]
    n_ok = int(success.sum())
    collisions = np.zeros((len(sim.scene.obstacles), plan.n_stages), dtype=np.int64)
    for o, t in zip(runs["collision_obstacle"], runs["collision_stage"]):
        if o >= 0 and t < plan.n_stages:
            collisions[o, t] += 1
    counts = {
        "success": n_ok,
        "collided": int(runs["collided"].sum()),
        "exited": int((runs["exited"] & ~runs["collided"]).sum()),
        "missed": int((~runs["in_target"] & ~runs["collided"] & ~runs["exited"]).sum()),
    }
    return MonteCarloResult(
        success_rate=n_ok / n_runs, interval=wilson_interval(n_ok, n_runs), n_runs=n_runs, counts=counts,
        collisions=collisions, final_deviation=runs["final_deviation"],
        trajectories=runs["trajectories"], mode=mode, seed=int(seed), success=success,
        solver="full" if band is None else "condensed", fallbacks=int(runs["fell_back"].sum()),
        band=None if band is None else {"dofs": band.dofs, "nodes": band.nodes, "nbytes": band.nbytes,
                                        "margin": band.margin, "radius": band.radius},
    )
