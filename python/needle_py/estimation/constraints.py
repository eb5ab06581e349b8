"""Needle-specific inputs of the success probability (model §7): per-stage obstacle constraints and
the target mass.

:class:`NeedleConstraints` is the ``constraints(t, mean, cov)`` callable of
:func:`needle_py.estimation.probability.success_probability_linear`. At stage t ≥ 1 it convexifies the free
space locally (Patil, van den Berg, Alterovitz, ICRA 2012; model §7 step 1) around the nominal cut
from the tip x*_{t−1}[:2] to x*_t[:2], shifted by the current mean of the tip-position deviation,
in the frame of the Cholesky factor of its covariance. The geometry and the loop are in Rust
(``needle_core::convexify``, bound as ``needle_py._core.ObstacleGeometry``); the sweep, the points
along the cut, the one-constraint-per-obstacle rule and the transfer of a constraint found mid-cut
to the stage-t deviation are documented there:

* the simulator flags a collision anywhere on the cut, so each obstacle is swept along it: the
  cut's span s ∈ [1/n, 1] shifted by the deviation meets obstacle O exactly when the stage-t tip
  lies in O swept forward along that span, which is convexified once at the stage-t tip
  (``sweep=True``, the default; the cut's first 1/n is left to the previous stage); or
  (``sweep=False``, the points rule of model §7) obstacles are checked at ``points_per_segment`` points
  s_k = k/n of the cut (the end included), per obstacle the most constraining (smallest
  standardized distance) half-plane kept. One half-plane at the nearest point misses a cut
  sweeping past a corner: on ``suite-angled`` the points rule's estimate was 3.8 points above
  its own linear closed loop (4 plans, 40,000 samples), the swept one 0.6;
* the tissue outline is checked at the end point only, because the simulator flags an exit when the
  stage-t tip is outside the tissue;
* the deviation is taken to be the same all along the cut, so a half-plane aᵀp ≤ b found at the
  nominal point p*_k constrains the deviation as aᵀx̄_t ≤ b − aᵀp*_k (swept: p*_k = p*_t);
* stage 0 (the entry point, on the tissue boundary, before any cut) has no constraint.

:func:`target_mass` integrates the Gaussian mass of the final tip inside the target disc or polygon
(no bound, no sampling), and :func:`needle_success_probability` wires both into
``success_probability_linear``; :func:`plan_success_probability` applies it to a plan's controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import quad
from scipy.special import ndtr, owens_t

from .._core import ObstacleGeometry
from .._util import geometry as geo
from .._util.arrays import float_array, integer, real_number
from .._util.choices import Loop, Method
from .._util.sealed import Sealed
from ..contract import check_system, workspace_dimension
from ..tissue.scene import Scene, Target
from .controller import PlanController
from .probability import LinearGaussianLoop, ProbabilityResult, TargetMass, success_probability_linear

#: Tails beyond this many standard deviations are left out of the disc integral (mass < 1e-32).
_TAIL_SIGMAS = 12.0
#: Absolute accuracy asked of the disc quadrature.
_QUAD_EPSABS = 1e-12


@dataclass(frozen=True)
class StageHalfPlanes(Sealed):
    """The constraints of one stage on the tip-position deviation x̄_t[:2].

    Attributes
    ----------
    a : (k, 2)
        Unit normals, pointing into the excluded region.
    b : (k,)
        Offsets, mm: stage t succeeds when ``a @ x̄_t[:2] <= b``.
    source : (k,) int
        Index into ``scene.obstacles``, or −1 for the outside of the tissue.
    sigmas : (k,)
        Standardized distance (b − aᵀm)/√(aᵀΣa) under the distribution they were built for.
    fraction : (k,)
        Where along the cut (0 = stage t−1, 1 = stage t) each one was found.
    """

    a: NDArray[np.float64]
    b: NDArray[np.float64]
    source: NDArray[np.int64]
    sigmas: NDArray[np.float64]
    fraction: NDArray[np.float64]


class NeedleConstraints:
    """``constraints(t, mean, cov)`` for :func:`~needle_py.estimation.probability.success_probability_linear`.

    Parameters
    ----------
    scene : Scene
        Obstacles and tissue outline, tissue frame, mm.
    plan_reduced : (T+1, 4)
        Nominal reduced states x*_t = (tip x, tip y, Θ, L) of the plan (``Plan.reduced``).
    points_per_segment : int
        Points per cut at which the obstacles are convexified, ≥ 1, the end point included
        (model §7: 1 point gave 0.702, 4 points 0.604 against a Monte-Carlo 0.598 ± 0.039): the
        points rule, and the swept rule's stages whose mean-shifted cut crosses an obstacle.
    max_sigma : float
        Geometry farther than this many standard deviations is ignored, > 0.
    sweep : bool
        The obstacles swept along each cut (default) or convexified at points (module docs).

    Notes
    -----
    Calling the object with the stage t, the mean (n_x,) and covariance (n_x, n_x) of the true-state
    deviation x̄_t returns ``(a (k, n_x), b (k,))`` with the position block in the first two
    columns, or None when nothing is within reach (and always at t = 0).
    """

    def __init__(
        self,
        scene: Scene,
        plan_reduced: Any,
        points_per_segment: int = 4,
        max_sigma: float = 3.5,
        sweep: bool = True,
    ) -> None:
        if not isinstance(scene, Scene):
            # ValueError like every other bad argument here (STYLE: one error type per layer).
            raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")  # noqa: TRY004
        reduced, max_sigma = checked_geometry_options(plan_reduced, 4, points_per_segment, max_sigma)
        self.scene = scene
        self.path = np.ascontiguousarray(reduced[:, :2])
        self.points_per_segment = int(points_per_segment)
        self.max_sigma = max_sigma
        if not isinstance(sweep, (bool, np.bool_)):
            raise ValueError(f"sweep: expected True or False, got {sweep!r}")
        self.sweep = bool(sweep)
        self.geometry = ObstacleGeometry(
            [np.ascontiguousarray(o.polygon, dtype=np.float64) for o in scene.obstacles],
            np.ascontiguousarray(scene.tissue.polygon, dtype=np.float64),
        )

    @property
    def n_stages(self) -> int:
        """T, the number of cuts."""
        return self.path.shape[0] - 1

    def stage(self, t: int, mean: Any, cov: Any) -> StageHalfPlanes:
        """The half-planes of stage t for x̄_t ~ N(mean, cov).

        Parameters
        ----------
        t : int
            Stage, 0 … T.
        mean : (n_x,)
            Mean of the deviation x̄_t (only ``mean[:2]``, the tip position, is used).
        cov : (n_x, n_x)
            Its covariance (only ``cov[:2, :2]`` is used); the position block must be positive
            definite.
        """
        integer("t", t, minimum=0, maximum=self.n_stages)
        mean = np.asarray(mean, dtype=np.float64)
        cov = np.asarray(cov, dtype=np.float64)
        if mean.ndim != 1 or mean.shape[0] < 2 or cov.shape != (mean.shape[0], mean.shape[0]):
            raise ValueError(
                f"mean, cov: expected shapes (n_x,), (n_x, n_x) with n_x >= 2, got {mean.shape}, {cov.shape}"
            )
        if t == 0:
            empty = np.zeros(0)
            return StageHalfPlanes(np.zeros((0, 2)), empty, np.zeros(0, dtype=np.int64), empty, empty)
        a, b, source, sigmas, fraction = self.geometry.segment_constraints(
            self.path[t - 1],
            self.path[t],
            np.ascontiguousarray(mean[:2]),
            np.ascontiguousarray(0.5 * (cov[:2, :2] + cov[:2, :2].T)),
            self.points_per_segment,
            self.max_sigma,
            self.sweep,
        )
        return StageHalfPlanes(a, b, source, sigmas, fraction)

    def __call__(
        self, t: int, mean: NDArray[np.float64], cov: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        planes = self.stage(t, mean, cov)
        if not planes.b.size:
            return None
        a = np.zeros((planes.b.size, np.shape(mean)[0]))
        a[:, :2] = planes.a
        return a, planes.b


def checked_geometry_options(
    plan_reduced: Any, n_x: int, points_per_segment: Any, max_sigma: Any
) -> tuple[NDArray[np.float64], float]:
    """The nominal states (T+1, n_x) and ``max_sigma`` of a constraint builder, checked with
    ``points_per_segment`` (each a ValueError naming it)."""
    reduced = float_array("plan_reduced", plan_reduced, (None, n_x))
    if reduced.shape[0] < 1:
        raise ValueError("plan_reduced: expected at least one state")
    integer("points_per_segment", points_per_segment, minimum=1)
    sigma = real_number("max_sigma", max_sigma)
    if sigma <= 0:
        raise ValueError(f"max_sigma: must be > 0 (got {sigma:g})")
    return reduced, sigma


def target_mass(scene: Scene | Target, x_final_nominal: Any) -> TargetMass:
    """``mass(mean, cov)``: Gaussian mass of the final tip inside the target.

    Parameters
    ----------
    scene : Scene or Target
        The target disc or polygon, tissue frame, mm.
    x_final_nominal : (n,), n ≥ 2
        The nominal final state x*_T; its first two entries are the tip position.

    Returns
    -------
    callable
        ``mass(mean (n_x,), cov (n_x, n_x)) -> float``: the mass of N(x*_T[:2] + mean[:2],
        cov[:2, :2]) in the target (model §7, final stage), integrated to about 1e-10.
    """
    target = scene.target if isinstance(scene, Scene) else scene
    if not isinstance(target, Target):
        raise ValueError(f"scene: expected a Scene or a Target, got {type(scene).__name__}")  # noqa: TRY004
    x = np.asarray(x_final_nominal, dtype=np.float64)
    if x.ndim != 1 or x.shape[0] < 2 or not np.isfinite(x[:2]).all():
        raise ValueError(f"x_final_nominal: expected a finite state (n,) with n >= 2, got shape {x.shape}")
    p_nominal = x[:2].copy()

    def mass(mean: NDArray[np.float64], cov: NDArray[np.float64]) -> float:
        mu = p_nominal + np.asarray(mean, dtype=np.float64)[:2]
        sigma = np.asarray(cov, dtype=np.float64)[:2, :2]
        if target.is_disc:
            return gaussian_mass_in_disc(mu, sigma, target.center, target.radius)  # type: ignore[arg-type]
        return gaussian_mass_in_polygon(mu, sigma, target.polygon)

    return mass


def gaussian_mass_in_disc(mean: Any, cov: Any, center: Any, radius: float) -> float:
    """P(‖p − center‖ ≤ radius) for p ~ N(mean (2,), cov (2, 2)).

    In the eigenframe of cov, Σ = V diag(s₁², s₂²) Vᵀ with s₁ ≤ s₂, the disc stays a disc and

        P = ∫ φ((x − ν₁)/s₁)/s₁ [Φ((h(x) − ν₂)/s₂) − Φ((−h(x) − ν₂)/s₂)] dx,  h(x) = √(r² − x²),

    with ν = Vᵀ(mean − center); x = r sin u removes the square-root end points and the range is cut
    to ν₁ ± 12 s₁. Adaptive quadrature (scipy.integrate.quad) to 1e-12 absolute.
    """
    mu = float_array("mean", mean, (2,))
    sigma = float_array("cov", cov, (2, 2))
    c = float_array("center", center, (2,))
    r = real_number("radius", radius)
    if r <= 0:
        raise ValueError(f"radius: must be > 0 (got {r:g})")
    evals, evecs = np.linalg.eigh(0.5 * (sigma + sigma.T))
    scale = max(float(evals[-1]), np.finfo(float).tiny)
    if evals[0] < -1e-9 * scale:
        raise ValueError("cov: not positive semi-definite")
    s1, s2 = (math.sqrt(max(float(e), 0.0)) for e in evals)
    nu1, nu2 = evecs.T @ (mu - c)

    def chord(half: float) -> float:
        if s2 == 0.0:
            return float(abs(nu2) <= half)
        return float(ndtr((half - nu2) / s2) - ndtr((-half - nu2) / s2))

    if s1 <= 1e-12 * max(s2, r):  # all mass on a line: one chord
        return chord(math.sqrt(r * r - nu1 * nu1)) if abs(nu1) <= r else 0.0
    lo = math.asin(max(-1.0, min(1.0, (nu1 - _TAIL_SIGMAS * s1) / r)))
    hi = math.asin(max(-1.0, min(1.0, (nu1 + _TAIL_SIGMAS * s1) / r)))
    if hi <= lo:
        return 0.0
    norm = 1.0 / (s1 * math.sqrt(2.0 * math.pi))

    def integrand(u: float) -> float:
        x = r * math.sin(u)
        h = r * math.cos(u)
        return norm * math.exp(-0.5 * ((x - nu1) / s1) ** 2) * chord(h) * h

    points = [u for u in (math.asin(max(-1.0, min(1.0, nu1 / r))),) if lo < u < hi]
    value, _ = quad(integrand, lo, hi, epsabs=_QUAD_EPSABS, epsrel=1e-10, limit=400, points=points or None)
    return min(1.0, max(0.0, value))


def gaussian_mass_in_polygon(mean: Any, cov: Any, polygon: Any) -> float:
    """P(p ∈ polygon) for p ~ N(mean (2,), cov (2, 2)), polygon (m, 2) simple, either orientation.

    Whitened by the Cholesky factor, z = L⁻¹(p − mean), the polygon is the signed sum of the
    triangles (0, z_i, z_{i+1}). Each is split at the foot F of the perpendicular from 0 onto its
    edge's line, at distance h: the mass of the right triangle (0, F, F + s ê) is
    atan(s/h)/(2π) − T(h, s/h), with T Owen's T function (the part of the wedge beyond the edge).
    Exact up to Owen's T (scipy.special.owens_t).
    """
    mu = float_array("mean", mean, (2,))
    sigma = float_array("cov", cov, (2, 2))
    poly = float_array("polygon", polygon, (None, 2))
    if poly.shape[0] < 3:
        raise ValueError(f"polygon: expected at least 3 vertices, got {poly.shape[0]}")
    try:
        L = np.linalg.cholesky(0.5 * (sigma + sigma.T))
    except np.linalg.LinAlgError:
        raise ValueError("cov: not positive definite") from None
    z = np.linalg.solve(L, (poly - mu).T).T
    zj = np.roll(z, -1, axis=0)
    d = zj - z
    length = np.hypot(d[:, 0], d[:, 1])
    cross = z[:, 0] * zj[:, 1] - z[:, 1] * zj[:, 0]
    keep = (length > 0) & (np.abs(cross) > 1e-300)
    z, d, length, cross = z[keep], d[keep], length[keep], cross[keep]
    e = d / length[:, None]
    h = np.abs(cross) / length
    s_i = np.einsum("ij,ij->i", z, e)  # signed positions of the ends along the edge, from F
    s_j = s_i + length

    def right_triangle(s: NDArray[np.float64]) -> NDArray[np.float64]:
        a = np.abs(s) / h
        return np.sign(s) * (np.arctan(a) / (2.0 * np.pi) - owens_t(h, a))

    total = float(np.sum(np.sign(cross) * (right_triangle(s_j) - right_triangle(s_i))))
    mass = total if geo.signed_area(poly) > 0 else -total
    return min(1.0, max(0.0, mass))


def needle_success_probability(
    loop: LinearGaussianLoop,
    constraints: NeedleConstraints,
    method: Method = "truncated",
    *,
    target: bool = True,
    boole: bool = False,
    dof: int = 2,
) -> ProbabilityResult:
    """Probability that the closed loop around a plan avoids the obstacles, stays in the tissue and
    ends in the target (model §7).

    Parameters
    ----------
    loop, method, boole, dof
        As in :func:`~needle_py.estimation.probability.success_probability_linear`; the true-state deviation
        x̄ = ŷ[:n_x] has the tip position in its first two entries.
    constraints : NeedleConstraints
        The scene's obstacles, tissue and target around the plan's nominal reduced states, T + 1 of
        them for the loop's T stages.
    target : bool
        Whether the final target mass multiplies the probability.

    Returns
    -------
    ProbabilityResult
    """
    if not isinstance(constraints, NeedleConstraints):
        raise ValueError(f"constraints: expected NeedleConstraints, got {type(constraints).__name__}")
    F = loop.F if isinstance(loop, LinearGaussianLoop) else None
    T = np.shape(F)[0] if np.ndim(F) == 3 else None
    if T is not None and T != constraints.n_stages:
        raise ValueError(
            f"plan_reduced: expected T+1 = {T + 1} states to match F, got {constraints.n_stages + 1}"
        )
    mass = target_mass(constraints.scene, constraints.path[-1]) if target else None
    return success_probability_linear(loop, constraints, method, mass, boole, dof)


def plan_success_probability(
    controller: PlanController,
    scene: Scene | Any,
    method: Method = "truncated",
    loop: Loop = "closed",
    **options: Any,
) -> ProbabilityResult:
    """Probability that a plan's closed loop avoids the scene's obstacles, stays in the tissue and
    ends in the target (model §7): :func:`needle_success_probability` on
    :meth:`PlanController.closed_loop <needle_py.estimation.controller.PlanController.closed_loop>` around the
    plan's nominal states; ``options``: ``points_per_segment``, ``max_sigma`` and ``sweep`` for
    :class:`NeedleConstraints`, the rest (``target``, ``boole``, ``dof``) for it.

    ``loop="open"``: the same estimate for the plan executed without feedback, the controller's
    linear model with zero gains (:meth:`~needle_py.estimation.controller.PlanController.closed_loop`), as
    :func:`~needle_py.validation.montecarlo.monte_carlo` ``loop="open"`` validates it.

    ``scene`` may be a :class:`~needle_py.contract.System`: its ``stage_constraints`` and
    ``goal_mass`` around the nominal states are the constraints and the target mass
    (``options``: those of :func:`~needle_py.estimation.probability.success_probability_linear`).
    """
    if not isinstance(controller, PlanController):
        raise ValueError(f"controller: expected a PlanController, got {type(controller).__name__}")
    joint, Q, R0 = controller.closed_loop(loop)
    if not isinstance(scene, Scene):
        check_system(scene)
        x = controller.x_nominal
        options.setdefault("dof", workspace_dimension(scene))
        return success_probability_linear(
            LinearGaussianLoop(joint.F, joint.G, Q, R0, n_x=joint.n),
            _on_reduced(scene.stage_constraints(x), x.shape[1], joint.n),
            method=method,
            target=_mass_on_reduced(scene.goal_mass(x[-1]), x.shape[1]),
            **options,
        )
    geometry = {k: options.pop(k) for k in _GEOMETRY_OPTIONS if k in options}
    return needle_success_probability(
        LinearGaussianLoop(joint.F, joint.G, Q, R0, n_x=joint.n),
        NeedleConstraints(scene, controller.x_nominal, **geometry),
        method,
        **options,
    )


#: The options of :class:`NeedleConstraints` that :func:`plan_success_probability` passes it.
_GEOMETRY_OPTIONS = ("points_per_segment", "max_sigma", "sweep")


def _on_reduced(constraints: Any, n_x: int, n: int) -> Any:
    """A system's ``constraints(t, mean, cov)`` on x̄ (n_x,) as the estimator calls it on the
    possibly augmented state (n,): the parameters get zero columns."""

    def on_state(t: int, mean: NDArray[np.float64], cov: NDArray[np.float64]) -> Any:
        rows = constraints(t, mean[:n_x], cov[:n_x, :n_x])
        if rows is None:
            return None
        a = float_array(f"system.stage_constraints({t}) a", rows[0], (None, n_x))
        padded = np.zeros((a.shape[0], n))
        padded[:, :n_x] = a
        return padded, rows[1]

    return on_state


def _mass_on_reduced(mass: Any, n_x: int) -> Any:
    return lambda mean, cov: mass(mean[:n_x], cov[:n_x, :n_x])
