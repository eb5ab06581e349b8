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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from .._util import geometry as geo
from .._util.choices import NOISE_MODELS, NoiseModel, check_choice
from .._util.sealed import Sealed
from ..estimation.constraints import NeedleConstraints
from ..estimation.controller import PlanController, covariances
from ..planning.planner import Plan
from ..tissue.scene import Scene
from ..tissue.simulator import Simulator

#: Directions of the target's tangent half-planes searched for design points.
_TARGET_DIRECTIONS = 32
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
        Standard deviations mapping ξ to s̄_p (4,), s_a (2,), x̄_0 (3,) and the imaging noise (n_z,).
    half_planes : list of (a (k, 2), b (k,), source (k,))
        Stage t = 1 … T at index t − 1.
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

    @property
    def n_stages(self) -> int:
        return len(self.F)

    @property
    def size(self) -> int:
        """d, the standard normals of one run (the core's ``draw_size``)."""
        T = self.n_stages
        return 7 + T * (2 + self.n_z) + (4 * max(T - 1, 0) if self.mode == "per_stage" else 0)

    def tip_deviations(self, xi: Any) -> NDArray[np.float64]:
        """x̄_t[:2] of the linear runs driven by ``xi`` (N, d): (N, T, 2), stage t at index t − 1."""
        xi = np.asarray(xi, dtype=np.float64)
        if xi.ndim != 2 or xi.shape[1] != self.size:
            raise ValueError(f"xi: expected shape (N, {self.size}), got {xi.shape}")
        out = np.empty((xi.shape[0], self.n_stages, 2))
        for at in range(0, xi.shape[0], _ROWS):
            out[at : at + _ROWS] = self._propagate(xi[at : at + _ROWS])
        return out

    def _propagate(self, xi: NDArray[np.float64]) -> NDArray[np.float64]:
        T, n, n_z = self.n_stages, self.n, self.n_z
        augmented = n > 4
        y = np.zeros((xi.shape[0], 2 * n))
        y[:, :3] = xi[:, 4:7] * self.sd_x0
        if augmented:
            y[:, 4:8] = xi[:, 0:4] * self.sd_sp
        tips = np.empty((xi.shape[0], T, 2))
        at = 7
        s_p = xi[:, 0:4]
        for t in range(T):
            if self.mode == "per_stage" and t > 0:
                s_p = xi[:, at : at + 4]
                at += 4
            parts = [] if augmented else [s_p * self.sd_sp]
            parts += [xi[:, at : at + 2] * self.sd_sa, xi[:, at + 2 : at + 2 + n_z] * self.sd_imaging]
            if self.observed_sp:
                parts.append(s_p * self.sd_sp)
            at += 2 + n_z
            y = y @ self.F[t].T + np.concatenate(parts, axis=1) @ self.G[t].T
            tips[:, t] = y[:, :2]
        return tips

    def success(self, xi: Any) -> NDArray[np.bool_]:
        """The simulator's success rule on the linear runs driven by ``xi`` (N, d): (N,) bool
        (module docstring)."""
        xi = np.asarray(xi, dtype=np.float64)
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

    def tip_maps(self) -> NDArray[np.float64]:
        """C_t, the linear maps ξ → x̄_t[:2]: (T, 2, d) (the runs of the unit vectors)."""
        return np.moveaxis(self.tip_deviations(np.eye(self.size)), 0, -1)

    def design_points(self) -> list[DesignPoint]:
        """The design point of every stage half-plane and the target's, most likely first."""
        C = self.tip_maps()
        points: list[DesignPoint] = []
        for t, (a, b, source) in enumerate(self.half_planes):
            for ai, bi, si in zip(a, b, source, strict=True):
                what = "tissue" if si < 0 else f"obstacle {int(si)}"
                points.extend(_half_plane_point(C[t].T @ ai, float(bi), f"stage {t + 1} {what}"))
        points.extend(self._target_points(C[-1]))
        return sorted(points, key=lambda p: p.beta)

    def _target_points(self, C: NDArray[np.float64]) -> list[DesignPoint]:
        """The tangent half-planes uᵀp ≤ h(u) − uᵀx*_T of the target (h its support function)
        at the directions where β is locally smallest."""
        angles = np.linspace(0.0, 2 * np.pi, _TARGET_DIRECTIONS, endpoint=False)
        u = np.c_[np.cos(angles), np.sin(angles)]
        if self.target.is_disc:
            support = u @ np.asarray(self.target.center) + float(self.target.radius)
        else:
            support = (u @ np.asarray(self.target.polygon).T).max(axis=1)
        b = support - u @ self.x_final
        c = u @ C  # (k, d)
        norm = np.linalg.norm(c, axis=1)
        beta = b / np.maximum(norm, np.finfo(float).tiny)
        local = (beta <= np.roll(beta, 1)) & (beta <= np.roll(beta, -1))
        out: list[DesignPoint] = []
        for k in np.flatnonzero(local):
            out.extend(_half_plane_point(c[k], float(b[k]), "target"))
        return out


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


def _half_plane_point(c: NDArray[np.float64], b: float, source: str) -> list[DesignPoint]:
    """The design point of {ξ : cᵀξ > b}, none when c = 0 (the half-plane never fails)."""
    norm = float(np.linalg.norm(c))
    if not norm > 0:
        return []
    beta = b / norm
    return [DesignPoint(beta * c / norm, beta, float(ndtr(-beta)), source)]


def linear_closed_loop(
    sim: Simulator, plan: Plan, controller: PlanController, mode: NoiseModel = "persistent"
) -> LinearClosedLoop:
    """The linear closed loop of ``plan`` under ``controller`` on the ξ of ``sim``'s runs in ``mode``.

    A persistent (augmented) controller carries s̄_p in its state, so it needs runs that draw s_p
    once (``mode="persistent"``); a per-stage controller takes s̄_p as stage noise and fits both.
    """
    check_choice("mode", mode, NOISE_MODELS)
    if not isinstance(sim, Simulator):
        raise ValueError(f"sim: the linear closed loop is the needle's, got {type(sim).__name__}")
    if not isinstance(controller, PlanController):
        raise ValueError(f"controller: expected a PlanController, got {type(controller).__name__}")
    if not isinstance(plan, Plan) or controller.n_stages != plan.n_stages:
        raise ValueError("plan: expected the Plan the controller was designed for")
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
