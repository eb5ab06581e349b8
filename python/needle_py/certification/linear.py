"""The linear closed loop of a plan driven by a simulator run's own standard normals (model §6, §8).

A Monte-Carlo run of the needle is a function of d standard normals ξ (the core's layout,
:meth:`~needle_py.tissue.simulator.Simulator.monte_carlo_draw_size`): s_p = (ln E, ν, ln μ_f, ln F_c)
(4), the initial tip-pose error (3), then per stage s_p again (mode ``"per_stage"``, after the first
stage), s_a = (e_δ, e_κ) (2) and the imaging noise (n_z), each σ ξ in the linear model's variables
(:func:`~needle_py.estimation.controller.covariances`). The same ξ drive the controller's joint
closed loop (model §6),

    ŷ_t = F_t ŷ_{t−1} + G_t w_t,   ŷ_0 = (x̄_0, 0),   w_t = (m_t, n_t),

with x̄_0 the initial error (and, augmented, s̄_p), m_t the stage's s_a (and, per stage, s̄_p) and
n_t the imaging noise. What the linear model cannot carry it leaves out (the control clamp, the
world sensor's fitted residual noise); the surrogate needs only to be correlated with the
simulator's outcome, not equal to it, because its mean is known separately (control variate).

Success of a linear run is the simulator's rule on the linear tip path p*_t + x̄_t[:2]: no point of
any cut (at s = 1/4, 1/2, 3/4, 1 of it, as the estimator's points rule) inside an obstacle, every
stage's tip inside the tissue, the final tip inside the target. On the two-cyst plan of the tests
(600 runs, p ≈ 0.45) it agreed with the simulator on 93.5% of the runs, correlation 0.875, against
92.0% and 0.840 for the estimator's own rule (the half-planes below, fixed at the a-priori
distribution): a variance-reduction factor 1/(1 − ρ²) of 4.3 against 3.4.

The estimator's half-planes (model §7) give the failure regions' design points: at every stage
t = 1 … T the half-planes aᵀx̄_t[:2] ≤ b that :class:`~needle_py.estimation.constraints.NeedleConstraints`
builds around the a-priori distribution of x̄_t (obstacles swept along the cut, the tissue
outline). Since x̄_t = C_t ξ is linear in ξ, each half-plane fails on {ξ : (C_tᵀa)ᵀξ > b}, whose
design point (the most likely failing ξ) is ξ* = β c/‖c‖, c = C_tᵀa, β = b/‖c‖, with probability
Φ(−β) (first-order reliability, exact for a half-plane); the target's are those of its tangent
half-planes at the directions where β is locally smallest.

A :class:`~needle_py.contract.System` (:func:`system_linear_closed_loop`) has the same ξ layout in
its own sizes (:func:`~needle_py.contract.draw_size`: θ_p, the initial error, per stage θ_p again,
θ_a and the imaging noise), mapped by the Cholesky-like factors of its covariances instead of the
needle's standard deviations; its success rule and half-planes are its ``stage_constraints`` rows on
x̄_t and its ``goal_mass`` of the final point. Its goal gives design points when the system states
its support function (the contract's optional ``goal_support``, the 3-D needle's target): the
tangent half-planes at :data:`GOAL_DIRECTIONS_3D` directions (a Fibonacci sphere in 3-D, the
needle's circle in 2-D) where β is smallest among the nearest directions (6 in 3-D, 2 in 2-D), each
refined on the sphere by Nelder–Mead (the grid's spacing alone left β 3–5% high on block3d plans).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize
from scipy.special import ndtr

from .._util import geometry as geo
from .._util.arrays import float_array
from .._util.choices import NOISE_MODELS, NoiseModel, check_choice
from .._util.sealed import Sealed
from ..contract import (
    GoalMass,
    check_runs_on_normals,
    check_system,
    draw_factors,
    goal_support,
    observation_size,
    workspace_dimension,
)
from ..estimation.constraints import NeedleConstraints
from ..estimation.controller import PlanController, covariances
from ..planning.planner import Plan
from ..tissue.scene import Scene
from ..tissue.simulator import Simulator

#: Directions of the target's tangent half-planes searched for design points.
_TARGET_DIRECTIONS = 32
#: Directions of a 3-D goal's tangent half-planes (a Fibonacci sphere), and the nearest ones a
#: local minimum of β is taken over.
GOAL_DIRECTIONS_3D = 256
_GOAL_NEIGHBOURS_3D = 6
#: Rows of ξ propagated at once: small enough that numpy's matrix products stay single-threaded
#: (threaded BLAS on these (rows, 2n) products was 10x slower on a shared 2-core machine).
_ROWS = 1024
#: Where along each cut the linear path is checked against the obstacles.
_CUT_POINTS = (0.25, 0.5, 0.75, 1.0)


@dataclass(frozen=True)
class DesignPoint(Sealed):
    """The most likely failing ξ of one half-plane of the linear model.

    Attributes
    ----------
    xi : (d,)
        ξ* = β c/‖c‖.
    beta : float
        Reliability index ‖ξ*‖ (signed: < 0 when the nominal run already fails it).
    probability : float
        Φ(−β), the half-plane's failure probability under the nominal density.
    source : str
        ``"stage t obstacle i"``, ``"stage t tissue"`` or ``"target"``.
    """

    xi: NDArray[np.float64] = field(repr=False)
    beta: float
    probability: float
    source: str


@dataclass(frozen=True)
class LinearClosedLoop(Sealed):
    """A plan's linear closed loop on the simulator's standard normals (module docstring).

    Attributes
    ----------
    F : (T, 2n, 2n)
    G : (T, 2n, q + r)
        The controller's joint closed loop (model §6).
    n : int
        State size of the controller's model (4, or 8 augmented with s_p).
    mode : {"persistent", "per_stage"}
        How the runs draw s_p (the ξ layout).
    n_z : int
    sd_sp, sd_sa, sd_x0, sd_imaging : arrays
        Factors mapping ξ to s̄_p (n_p,), s_a (n_a,), x̄_0's first entries and the imaging noise
        (n_z,): each a vector of standard deviations (the needle's, independent: s̄_p = σ ξ, x̄_0's
        first 3 from 3 normals, L fixed) or a matrix L with L Lᵀ the covariance (a System's,
        :func:`~needle_py.contract.draws_from_normals`: s̄_p = L ξ; ``sd_x0`` (n_x, k_0), x̄_0
        from k_0 normals).
    half_planes : list of (a (k, observed), b (k,), source (k,))
        Stage t = 1 … T at index t − 1, on x̄_t[:observed].
    x_final : (2,)
        The nominal final tip x*_T[:2].
    target : Target
    path : (T+1, 2)
        The nominal tip positions p*_t.
    obstacles : tuple of (start (k, 2), end (k, 2))
        Each obstacle polygon's edges; ``tissue`` the tissue outline's.
    observed_sp : bool
        The per-stage model's observation sees s̄_p through H^s (the world sensor): its noise
        carries the stage's s̄_p again, which the runs' ξ supply.
    n_x : int
        The physical state's size (the augmented state carries s̄_p after it).
    observed : int
        Entries of x̄_t the success rule reads: 2 (the needle's tip) or n_x (a System's).
    goal : GoalMass or None
        A System's goal mass around its nominal final state (its success rule below); None for the
        needle, whose rule is the scene's geometry.
    goal_support : callable or None
        A System's goal support function h(u) on (k, d) unit directions (the contract's
        ``goal_support``, checked), whose tangent half-planes give the goal's design points; None:
        the goal gives none (the needle's target is ``target``).
    """

    F: NDArray[np.float64] = field(repr=False)
    G: NDArray[np.float64] = field(repr=False)
    n: int
    mode: NoiseModel
    n_z: int
    sd_sp: NDArray[np.float64]
    sd_sa: NDArray[np.float64]
    sd_x0: NDArray[np.float64]
    sd_imaging: NDArray[np.float64]
    half_planes: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]] = field(repr=False)
    x_final: NDArray[np.float64]
    target: Any = field(repr=False)
    observed_sp: bool = False
    path: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    obstacles: tuple[tuple[NDArray[np.float64], NDArray[np.float64]], ...] = field(default=(), repr=False)
    tissue: tuple[NDArray[np.float64], NDArray[np.float64]] | None = field(default=None, repr=False)
    n_x: int = 4
    observed: int = 2
    goal: GoalMass | None = field(default=None, repr=False)
    goal_support: Any = field(default=None, repr=False)

    @property
    def n_stages(self) -> int:
        return len(self.F)

    @property
    def size(self) -> int:
        """d, the standard normals of one run (the core's ``draw_size``, a System's
        :func:`~needle_py.contract.draw_size`)."""
        T, n_p = self.n_stages, len(self.sd_sp)
        redraws = n_p * max(T - 1, 0) if self.mode == "per_stage" else 0
        return n_p + self.sd_x0.shape[-1] + T * (len(self.sd_sa) + self.n_z) + redraws

    def tip_deviations(self, xi: Any) -> NDArray[np.float64]:
        """x̄_t[:observed] of the linear runs driven by ``xi`` (N, d): (N, T, observed), stage t at
        index t − 1 (the needle's tip deviations, a System's reduced-state deviations)."""
        xi = np.asarray(xi, dtype=np.float64)
        if xi.ndim != 2 or xi.shape[1] != self.size:
            raise ValueError(f"xi: expected shape (N, {self.size}), got {xi.shape}")
        out = np.empty((xi.shape[0], self.n_stages, self.observed))
        for at in range(0, xi.shape[0], _ROWS):
            out[at : at + _ROWS] = self._propagate(xi[at : at + _ROWS])
        return out

    def _propagate(self, xi: NDArray[np.float64]) -> NDArray[np.float64]:
        T, n, n_z, n_x = self.n_stages, self.n, self.n_z, self.n_x
        n_p, n_a = len(self.sd_sp), len(self.sd_sa)
        rows, k0 = len(self.sd_x0), self.sd_x0.shape[-1]  # x̄_0's entries set, from k0 normals
        augmented = n > n_x
        y = np.zeros((xi.shape[0], 2 * n))
        y[:, :rows] = _scaled(xi[:, n_p : n_p + k0], self.sd_x0)
        if augmented:
            y[:, n_x : n_x + n_p] = _scaled(xi[:, 0:n_p], self.sd_sp)
        out = np.empty((xi.shape[0], T, self.observed))
        at = n_p + k0
        s_p = xi[:, 0:n_p]
        for t in range(T):
            if self.mode == "per_stage" and t > 0:
                s_p = xi[:, at : at + n_p]
                at += n_p
            parts = [] if augmented else [_scaled(s_p, self.sd_sp)]
            parts += [
                _scaled(xi[:, at : at + n_a], self.sd_sa),
                _scaled(xi[:, at + n_a : at + n_a + n_z], self.sd_imaging),
            ]
            if self.observed_sp:
                parts.append(_scaled(s_p, self.sd_sp))
            at += n_a + n_z
            y = y @ self.F[t].T + np.concatenate(parts, axis=1) @ self.G[t].T
            out[:, t] = y[:, : self.observed]
        return out

    def success(self, xi: Any) -> NDArray[np.bool_]:
        """The simulator's success rule on the linear runs driven by ``xi`` (N, d): (N,) bool
        (module docstring); a System's, every stage's constraint rows met and the final state in
        the goal (:meth:`_system_success`)."""
        xi = np.asarray(xi, dtype=np.float64)
        if self.goal is not None:
            return self._system_success(xi)
        tips = self.path[1:] + self.tip_deviations(xi)  # (N, T, 2)
        N = len(xi)
        first = self.path[0] + xi[:, 4:6] * self.sd_x0[:2]
        before = np.concatenate([first[:, None], tips[:, :-1]], axis=1)
        ok = np.asarray(self.target.contains(tips[:, -1]), dtype=bool)
        for s in _CUT_POINTS:
            points = (before + s * (tips - before)).reshape(-1, 2)
            for start, end in self.obstacles:
                ok &= ~_inside(points, start, end).reshape(N, -1).any(axis=1)
        if self.tissue is not None:
            ok &= geo.points_inside_edges(tips.reshape(-1, 2), *self.tissue).reshape(N, -1).all(axis=1)
        return ok

    def _system_success(self, xi: NDArray[np.float64]) -> NDArray[np.bool_]:
        """A System's rule on the linear runs: a·x̄_t ≤ b for every row of every stage (its
        ``stage_constraints`` around the a-priori distribution, the estimator's rows) and the final
        x̄_T in its goal, read as the goal mass of the point x̄_T (a Gaussian of zero covariance)
        ≥ 1/2."""
        dev = self.tip_deviations(xi)  # (N, T, n_x)
        ok = np.ones(len(xi), dtype=bool)
        for t, (a, b, _) in enumerate(self.half_planes):
            if len(a):
                ok &= np.all(dev[:, t] @ a.T <= b, axis=1)
        assert self.goal is not None
        zero = np.zeros((self.n_x, self.n_x))
        # One Python call per run: only for the runs the rows let through.
        passed = np.flatnonzero(ok)
        mass = np.array([self.goal(x, zero) for x in dev[passed, -1]], dtype=np.float64)
        if not np.all(np.isfinite(mass)):
            raise ValueError("system.goal_mass: returned NaN for a point (a zero covariance)")
        ok[passed] = mass >= 0.5
        return ok

    def tip_maps(self) -> NDArray[np.float64]:
        """C_t, the linear maps ξ → x̄_t[:observed]: (T, observed, d) (the runs of the unit vectors)."""
        return np.moveaxis(self.tip_deviations(np.eye(self.size)), 0, -1)

    def design_points(self) -> list[DesignPoint]:
        """The design point of every stage half-plane and the target's, most likely first."""
        C = self.tip_maps()
        points: list[DesignPoint] = []
        for t, (a, b, source) in enumerate(self.half_planes):
            for ai, bi, si in zip(a, b, source, strict=True):
                if self.goal is not None:
                    what = f"row {int(si)}"
                else:
                    what = "tissue" if si < 0 else f"obstacle {int(si)}"
                points.extend(_half_plane_point(C[t].T @ ai, float(bi), f"stage {t + 1} {what}"))
        if self.goal is None:
            points.extend(self._target_points(C[-1]))
        elif self.goal_support is not None:  # else a System's goal is a mass function alone
            points.extend(self._goal_points(C[-1]))
        return sorted(points, key=lambda p: p.beta)

    def _goal_points(self, C: NDArray[np.float64]) -> list[DesignPoint]:
        """A System's goal as :meth:`_target_points` takes the needle's: the tangent half-planes
        uᵀp ≤ h(u) of its support function over the first d state coordinates, at the directions
        where β is smallest among their nearest ones (module docs)."""
        d = int(self.goal_support.dimension)
        x, Cd = self.x_final[:d], C[:d]

        def beta_of(
            u: NDArray[np.float64],
        ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
            b = self.goal_support(u) - u @ x
            c = u @ Cd
            return b / np.maximum(np.linalg.norm(c, axis=1), np.finfo(float).tiny), b, c

        u = goal_directions(d)
        beta, _, _ = beta_of(u)
        out: list[DesignPoint] = []
        for k in local_minima(u, beta):
            # The grid's direction refined on the sphere (its spacing left β a few % high).
            best = minimize(
                lambda v: float(beta_of(v[None, :] / np.linalg.norm(v))[0][0]),
                u[k],
                method="Nelder-Mead",
                options={"xatol": 1e-7, "fatol": 1e-10, "maxiter": 400},
            ).x
            _, b, c = beta_of(best[None, :] / np.linalg.norm(best))
            out.extend(_half_plane_point(c[0], float(b[0]), "target"))
        return out

    def _target_points(self, C: NDArray[np.float64]) -> list[DesignPoint]:
        """The tangent half-planes uᵀp ≤ h(u) − uᵀx*_T of the target (h its support function)
        at the directions where β is locally smallest."""
        u = goal_directions(2)
        if self.target.is_disc:
            support = u @ np.asarray(self.target.center) + float(self.target.radius)
        else:
            support = (u @ np.asarray(self.target.polygon).T).max(axis=1)
        b = support - u @ self.x_final
        c = u @ C  # (k, d)
        norm = np.linalg.norm(c, axis=1)
        beta = b / np.maximum(norm, np.finfo(float).tiny)
        out: list[DesignPoint] = []
        for k in local_minima(u, beta):
            out.extend(_half_plane_point(c[k], float(b[k]), "target"))
        return out


def goal_directions(d: int) -> NDArray[np.float64]:
    """Unit directions (k, d) of a goal's tangent half-planes: the needle's 32 on the circle in 2-D,
    :data:`GOAL_DIRECTIONS_3D` on a Fibonacci sphere in 3-D."""
    if d == 2:
        angles = np.linspace(0.0, 2 * np.pi, _TARGET_DIRECTIONS, endpoint=False)
        return np.c_[np.cos(angles), np.sin(angles)]
    if d != 3:
        raise ValueError(f"goal_support: design points of a goal in 2 or 3 dimensions, got {d}")
    i = np.arange(GOAL_DIRECTIONS_3D) + 0.5
    z = 1.0 - 2.0 * i / GOAL_DIRECTIONS_3D
    phi = np.pi * (1.0 + 5**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.c_[r * np.cos(phi), r * np.sin(phi), z]


def local_minima(u: NDArray[np.float64], beta: NDArray[np.float64]) -> NDArray[np.int64]:
    """The directions whose β is at most that of each of their nearest directions (2 in 2-D, the
    circle's neighbours; :data:`_GOAL_NEIGHBOURS_3D` in 3-D)."""
    k = 2 if u.shape[1] == 2 else _GOAL_NEIGHBOURS_3D
    nearest = np.argsort(-(u @ u.T), axis=1)[:, 1 : k + 1]
    return np.flatnonzero((beta[:, None] <= beta[nearest]).all(axis=1))


def _inside(
    points: NDArray[np.float64], start: NDArray[np.float64], end: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """Which of ``points`` (k, 2) lie in the polygon of edges (start, end), testing only those in its
    bounding box (most of a path is far from any obstacle)."""
    lo, hi = start.min(axis=0), start.max(axis=0)
    near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    out = np.zeros(len(points), dtype=bool)
    if near.size:
        out[near] = geo.points_inside_edges(points[near], start, end)
    return out


def _scaled(xi: NDArray[np.float64], factor: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows of ξ (N, k) mapped by a vector of standard deviations (k,) or a factor L (k, k): ξ Lᵀ."""
    return xi * factor if factor.ndim == 1 else xi @ factor.T


def _half_plane_point(c: NDArray[np.float64], b: float, source: str) -> list[DesignPoint]:
    """The design point of {ξ : cᵀξ > b}, none when c = 0 (the half-plane never fails)."""
    norm = float(np.linalg.norm(c))
    if not norm > 0:
        return []
    beta = b / norm
    return [DesignPoint(beta * c / norm, beta, float(ndtr(-beta)), source)]


def linear_closed_loop(
    sim: Simulator | Any, plan: Plan, controller: PlanController, mode: NoiseModel = "persistent"
) -> LinearClosedLoop:
    """The linear closed loop of ``plan`` under ``controller`` on the ξ of ``sim``'s runs in ``mode``.

    A persistent (augmented) controller carries s̄_p in its state, so it needs runs that draw s_p
    once (``mode="persistent"``); a per-stage controller takes s̄_p as stage noise and fits both.
    ``sim`` may be any :class:`~needle_py.contract.System` (:func:`system_linear_closed_loop`).
    """
    check_choice("mode", mode, NOISE_MODELS)
    if not isinstance(controller, PlanController):
        raise ValueError(f"controller: expected a PlanController, got {type(controller).__name__}")
    if not isinstance(plan, Plan) or controller.n_stages != plan.n_stages:
        raise ValueError("plan: expected the Plan the controller was designed for")
    if not isinstance(sim, Simulator):
        return system_linear_closed_loop(sim, plan, controller, mode)
    joint, _, _ = controller.closed_loop("closed")
    n = joint.n
    if n > 4 and mode != "persistent":
        raise ValueError("mode: a persistent (augmented) controller's linear loop needs mode='persistent'")
    scene: Scene = sim.scene
    n_z = controller.controller.model.H.shape[1]
    cov = covariances(scene, n_z)
    expected = (2 if n > 4 else 6) + n_z
    if joint.G.shape[2] not in (expected, expected + 4):
        raise ValueError(f"controller: its noise has {joint.G.shape[2]} columns, expected {expected}")
    apriori = controller.apriori()
    constraints = NeedleConstraints(scene, plan.reduced)
    planes = []
    for t in range(1, plan.n_stages + 1):
        s = constraints.stage(t, apriori.mean[t], apriori.cov[t])
        planes.append((s.a, s.b, s.source))
    return LinearClosedLoop(
        F=joint.F,
        G=joint.G,
        n=n,
        mode=mode,
        n_z=n_z,
        sd_sp=np.sqrt(np.diag(cov.sp)),
        sd_sa=np.sqrt(np.diag(cov.sa)),
        sd_x0=np.sqrt(np.diag(cov.P0))[:3],
        sd_imaging=np.sqrt(np.diag(cov.imaging)),
        half_planes=planes,
        x_final=np.asarray(plan.reduced[-1, :2], dtype=np.float64),
        target=scene.target,
        observed_sp=joint.G.shape[2] == expected + 4,
        path=np.ascontiguousarray(plan.reduced[:, :2], dtype=np.float64),
        obstacles=tuple(geo.edges(np.asarray(o.polygon, dtype=np.float64)) for o in scene.obstacles),
        tissue=geo.edges(np.asarray(scene.tissue.polygon, dtype=np.float64)),
    )


def system_linear_closed_loop(
    system: Any, plan: Plan, controller: PlanController, mode: NoiseModel = "persistent"
) -> LinearClosedLoop:
    """The linear closed loop of a :class:`~needle_py.contract.System`'s plan on the standard normals
    of its draws (:func:`~needle_py.contract.draws_from_normals`, mapped by the same factors,
    :func:`~needle_py.contract.draw_factors`, the system's own when it has them): θ_p − θ*_p = L_p ξ,
    x̄_0 = L_0 ξ, per stage θ_a − θ*_a = L_a ξ and the imaging noise L_N ξ, through the
    controller's joint closed loop.

    Its success rule is the estimator's geometry of the system (model §7): at every stage the rows
    a x̄_t ≤ b of ``system.stage_constraints`` around the a-priori distribution, and the final x̄_T
    in the goal of ``system.goal_mass`` (asked for the mass of a point, a zero covariance). What it
    leaves out: the clip of controls to their bounds and of parameters to theirs, and whatever of
    the system is not linear; the control variate needs only correlation (module docstring).
    """
    check_system(system)
    check_runs_on_normals(system)
    joint, _, _ = controller.closed_loop("closed")
    n, n_x = joint.n, len(system.state_names)
    pm = system.parameter_model
    n_p, n_a = pm.n_persistent, pm.n_actuation
    n_z = observation_size(system, controller.sensor)
    if np.shape(plan.reduced) != (plan.n_stages + 1, n_x):
        raise ValueError(f"plan: expected reduced states ({plan.n_stages + 1}, {n_x})")
    augmented = n > n_x
    if augmented and (n != n_x + n_p or mode != "persistent"):
        raise ValueError("mode: a persistent (augmented) controller's linear loop needs mode='persistent'")
    expected = (0 if augmented else n_p) + n_a + n_z
    columns = joint.G.shape[2]
    if columns not in (expected, expected + n_p) or (n_p == 0 and columns != expected):
        raise ValueError(f"controller: its noise has {columns} columns, expected {expected}")
    Lp, La, Lx, Lz = draw_factors(system, controller.sensor)
    apriori = controller.apriori()
    constraints = system.stage_constraints(np.asarray(plan.reduced, dtype=np.float64))
    planes = []
    for t in range(1, plan.n_stages + 1):
        rows = constraints(t, apriori.mean[t, :n_x], apriori.cov[t, :n_x, :n_x])
        if rows is None:
            a, b = np.zeros((0, n_x)), np.zeros(0)
        else:
            a = float_array(f"system.stage_constraints({t}) a", rows[0], (None, n_x))
            b = float_array(f"system.stage_constraints({t}) b", rows[1], (len(a),))
        planes.append((a, b, np.arange(len(b))))
    x_final = np.asarray(plan.reduced[-1], dtype=np.float64)
    return LinearClosedLoop(
        F=joint.F,
        G=joint.G,
        n=n,
        mode=mode,
        n_z=n_z,
        sd_sp=Lp,
        sd_sa=La,
        sd_x0=Lx,
        sd_imaging=Lz,
        half_planes=planes,
        x_final=x_final,
        target=None,
        observed_sp=n_p > 0 and columns == expected + n_p,
        path=np.asarray(plan.reduced, dtype=np.float64),
        n_x=n_x,
        observed=n_x,
        goal=system.goal_mass(x_final),
        goal_support=_GoalSupport(system) if getattr(system, "goal_support", None) is not None else None,
    )


class _GoalSupport:
    """A System's ``goal_support``, checked on every call, with the dimension it is over."""

    def __init__(self, system: Any) -> None:
        self.system, self.dimension = system, workspace_dimension(system)

    def __call__(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        h = goal_support(self.system, u)
        assert h is not None
        return h
