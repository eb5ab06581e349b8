"""Chance-constrained refinement of a 3-D needle plan (model §10 in 3-D, §14): the iteration of
:func:`~needle_py.refinement.sequential_convex.refine` on the 3-D needle as a System.

What changes with the dimension, and only that, is here:

- **Chance constraints**: the estimator's half-spaces (:class:`~needle_py.estimation.constraints3.
  NeedleConstraints3`, the points rule in 3-D, with the System's ``per_obstacle``), each with the
  point along its cut it was found at, so that the correction moves it with the cut as in 2-D:
  aᵀ(μ_t + ((1 − s) G_{t−1} + s G_t) Δu) + k σ ≤ b on the 3-D tip deviation.
- **Target**: a ball, a second-order cone in 3-D: a sphere target itself; a surface target (a mask's
  region) by the ball inscribed in it at its deepest point (:meth:`Simulator3.target_deepest_point
  <needle_py.tissue.simulator.Simulator3.target_deepest_point>`, radius its margin there), a
  conservative convex stand-in: every point of it is inside the target.
- **Controls** (δ, c1, c2): δ in the middle (1 − margin) of its range, the curvature in the disc of
  radius 1 − margin, one second-order cone per stage (the simulator's own limit is the unit disc);
  the trust region scales δ by its half-range and c by 1.
- **Verification**: the corrected controls rolled out by the System (``Plan.from_controls``), a
  success when no state collided or exited and the last reached the target; then the System's
  linearisation (the core's; in deforming tissue on the starting plan's condensed band, kept across
  the steps as in 2-D, a run that leaves it solving in full), its controller and the truncated
  estimate.

The programme, its trust region and the acceptance rule are 2-D's, unchanged.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._util.arrays import float_array
from .._util.choices import check_choice
from ..estimation.constraints3 import NeedleConstraints3
from ..planning.planner import Plan
from ..systems.needle3 import SENSORS_3D, NeedleSystem3
from ..tissue.simulator import Simulator3
from .sequential_convex import (
    Ball,
    ChanceConstraints,
    RefinementResult,
    RefinementSettings,
    StepProblem,
    StepSolution,
    TrustRegion,
    _assess,
    _Iterate,
    _Verification,
    checked_request,
    control_scale,
    control_sensitivities,
    insertion_band,
    sequential_convex,
    solve_step,
)


def chance_constraints3(constraints: NeedleConstraints3, mean: Any, cov: Any) -> ChanceConstraints:
    """The obstacle and tissue half-spaces of every stage t >= 1 of a 3-D plan (module docs), unit
    normals on the tip's position deviation.

    Parameters
    ----------
    constraints : NeedleConstraints3
        Around the plan's nominal states (its reach is the refinement's ``reach_sigma``).
    mean, cov : (T+1, n), (T+1, n, n)
        A-priori distribution of the true-state deviation; the first three entries are the tip.
    """
    if not isinstance(constraints, NeedleConstraints3):
        raise ValueError(f"constraints: expected NeedleConstraints3, got {type(constraints).__name__}")  # noqa: TRY004
    T = constraints.n_stages
    mean = float_array("mean", mean, (T + 1, None))
    cov = float_array("cov", cov, (T + 1, mean.shape[1], mean.shape[1]))
    rows = [(t, *h) for t in range(1, T + 1) for h in constraints.half_spaces(t, mean[t], cov[t])]
    if not rows:
        return ChanceConstraints.empty(3)
    t = np.array([r[0] for r in rows], dtype=np.int64)
    a = np.array([r[1] for r in rows])
    norm = np.linalg.norm(a, axis=1)
    n = a / norm[:, None]
    return ChanceConstraints(
        stage=t,
        fraction=np.array([r[3] for r in rows]),
        normal=n,
        offset=np.array([r[2] for r in rows]) / norm,
        sigma=np.sqrt(np.einsum("ki,kij,kj->k", n, cov[t, :3, :3], n)),
        mean=np.einsum("ki,ki->k", n, mean[t, :3]),
        source=np.array([r[4] for r in rows], dtype=np.int64),
    )


def target_ball(sim: Simulator3) -> Ball:
    """The 3-D target as the programme's ball (module docs): a sphere itself, a surface by the ball
    inscribed at its deepest point."""
    if not isinstance(sim, Simulator3):
        raise ValueError(f"sim: expected a Simulator3, got {type(sim).__name__}")  # noqa: TRY004
    sphere = sim.target_sphere
    if sphere is not None:
        return Ball(np.asarray(sphere[0], dtype=np.float64), float(sphere[1]))
    deepest = np.asarray(sim.target_deepest_point, dtype=np.float64)
    radius = float(sim.target_margin(deepest[None, :])[0])
    if not radius > 0:
        raise ValueError(f"target: its deepest point {deepest} is not inside it (margin {radius:g} mm)")
    return Ball(deepest, radius)


def control_bounds3(
    system: NeedleSystem3, controls: Any, control_margin: float = 0.2
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(lower (T, 3), upper (T, 3), curvature radius (T,)) of the refined controls: the planner's rule
    (model §9) in 3-D, δ in the middle (1 − margin) of [δ_min, δ_max] and ‖c‖ ≤ 1 − margin (the box
    on c1, c2 is the disc's, which bounds them); a current control outside widens its bound to itself,
    so the current plan is always feasible."""
    u = float_array("controls", controls, (None, 3))
    (d_lo, d_hi), margin = insertion_band(system.scene.needle, control_margin)
    radius = np.maximum(1 - margin, np.hypot(u[:, 1], u[:, 2]))
    lo = np.minimum(np.c_[np.full(len(u), d_lo), -radius, -radius], u)
    hi = np.maximum(np.c_[np.full(len(u), d_hi), radius, radius], u)
    return lo, hi, radius


def control_scale3(system: NeedleSystem3) -> NDArray[np.float64]:
    """(3,): the natural size of each control for the trust region: δ's half-range, 1 for c1, c2."""
    return np.r_[control_scale(system.scene), 1.0]


def nominal_outcome3(system: NeedleSystem3, plan: Plan) -> str:
    """``"ok"`` if no state of the plan's rollout collided or exited and the last reached the target,
    else ``"collided"``, ``"exited"`` or ``"missed"``: the Monte-Carlo success rule on the nominal run."""
    outcomes = [system.outcome(y) for y in plan.states]  # type: ignore[arg-type]
    if any(o.collided for o in outcomes):
        return "collided"
    if any(o.exited for o in outcomes):
        return "exited"
    return "ok" if outcomes[-1].reached else "missed"


def refine3(
    plan: Plan,
    system: NeedleSystem3,
    settings: RefinementSettings | None = None,
    sensor: str = "tissue",
) -> RefinementResult:
    """Refine a 3-D plan's nominal controls for a higher probability of success (module docs).

    Parameters
    ----------
    plan : Plan
        A plan of ``system`` with its T+1 stored states (``Plan.from_controls(system, controls)``).
    system : NeedleSystem3
        The 3-D needle, rigid or deforming, whose estimator judges each step.
    settings : RefinementSettings, optional
        As for :func:`~needle_py.refinement.sequential_convex.refine`; ``solver`` only
        ``"condensed"`` (the core's linearisation on the starting plan's band of ``band_width``).
    sensor : {"tissue", "world"}
        Of the controller designed for each plan.

    Returns
    -------
    RefinementResult
    """
    t_start = time.perf_counter()
    if not isinstance(system, NeedleSystem3):
        raise ValueError(f"system: expected a NeedleSystem3, got {type(system).__name__}")  # noqa: TRY004
    settings = checked_request(plan, settings)
    if plan.controls.shape[1:] != (3,):
        raise ValueError(f"plan: expected controls (T, 3) of the 3-D needle, got {plan.controls.shape}")
    sensor = check_choice("sensor", sensor, SENSORS_3D)
    if settings.solver != "condensed":
        raise ValueError(
            "solver: a 3-D plan is linearised by its System (the core, on the starting plan's condensed "
            "band); only 'condensed'"
        )
    s = settings
    region = TrustRegion(
        s.trust_radius, s.min_trust_radius, s.max_trust_radius, s.shrink, s.grow, control_scale3(system)
    )
    ball = target_ball(system.sim)
    lower, upper, radius = control_bounds3(system, plan.controls, s.control_margin)
    # The starting plan's band, kept across the steps (None in rigid tissue).
    band = system.sim.condensed_band(plan.states[-1].shaft_material(), s.band_width)

    def propose(current: _Iterate, rho: float) -> StepSolution:
        p, ap = current.plan, current.apriori
        G = control_sensitivities(current.linearization.A, current.linearization.B)
        nc = NeedleConstraints3(
            system.sim, p.reduced, s.points_per_segment, s.reach_sigma, system.per_obstacle, system.sweep
        )
        problem = StepProblem(
            G,
            chance_constraints3(nc, ap.mean, ap.cov),
            ball,
            p.reduced[-1, :3] + ap.mean[-1, :3],
            ap.cov[-1, :3, :3],
            p.controls,
            lower,
            upper,
            rho,
            region.scale,
            # Interior-point tolerance can leave a refined |c| a hair beyond its disc.
            curvature_radius=np.maximum(radius, np.hypot(p.controls[:, 1], p.controls[:, 2])),
        )
        return solve_step(problem, s.max_margin, s.regularization, s.solver_settings)

    def verify(current: _Iterate, step: StepSolution) -> _Verification:
        t0 = time.perf_counter()
        candidate = Plan.from_controls(system, current.plan.controls + step.delta_u)
        t_roll = time.perf_counter() - t0
        outcome = nominal_outcome3(system, candidate)
        if outcome != "ok":
            return _Verification(candidate, outcome, None, t_roll)
        t0 = time.perf_counter()
        lin = system.linearize(candidate, sensor, band)
        t_lin = time.perf_counter() - t0
        t0 = time.perf_counter()
        assessed = _assess(system, candidate, lin, s)
        return _Verification(candidate, outcome, assessed, t_roll, t_lin, time.perf_counter() - t0)

    initial = _assess(system, plan, system.linearize(plan, sensor, band), s)
    return sequential_convex(initial, s, region, propose, verify, t_start)
