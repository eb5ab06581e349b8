"""Chance-constrained refinement of a plan's nominal controls by sequential convex programming
(model §10), each sub-problem a second-order-cone programme solved by clarabel.

One iteration, around the current plan (x*_t, u*_t) with its LQG controller:

1. **Linear model of a control correction.** With the plan's linearisation (model §5) a
   correction Δu of the nominal controls moves the nominal states by x̄_t ≈ G_t vec(Δu), where
   G_0 = 0 and G_t = A_t G_{t−1} + B_t E_{t−1} (E_{t−1} picks the controls of stage t), i.e.
   x̄_t = Σ_{k<t} (Π_{j=k+2}^{t} A_j) B_{k+1} Δu_k (:func:`control_sensitivities`).
2. **Chance constraints.** The a-priori distribution x̄_t ~ N(μ_t, Σ_t) of the current closed loop
   (LQG-MP, model §6) and the local convexification of the free space around the nominal cuts
   (model §7 step 1, :class:`~needle_py.estimation.constraints.NeedleConstraints`) give half-planes
   aᵀx̄ ≤ b on the tip deviation at a point a fraction s along the cut of stage t. The shift of
   that point by the correction is interpolated along the cut, (1 − s) G_{t−1} + s G_t, and the
   constraint asks for a margin of k standard deviations along its normal,
   σ = √(aᵀ Σ_t a):

       aᵀ(μ_t + ((1 − s) G_{t−1} + s G_t) Δu) + k σ ≤ b.

   The target asks the same of the final tip: for a disc (centre c, radius r)
   ‖x*_T + μ_T + G_T Δu − c‖ ≤ r − k σ_T with σ_T = √λ_max(Σ_T) (the spread along the worst
   direction, since the direction to the centre changes with Δu), a second-order cone; a convex
   polygon target gives one half-plane per edge, each with its own σ.
3. **The programme.** Over (Δu, k): maximise the smallest margin k − (ε/2)‖D Δu‖² subject to the
   constraints above, the control bounds u* + Δu ∈ [u_lo, u_hi] (the planner's control margin by
   default, model §9), the trust region ‖D Δu‖₂ ≤ ρ (D scales δ and c by their half-ranges) and
   k ≤ k_max. The covariances are those of the current controller, held fixed: the programme is
   then convex, and Δu = 0 with k = the current margin is always feasible. ε is a small
   regulariser that picks the least correction among near-equal margins.
4. **Verification.** The corrected controls are rolled out in the full simulator; a rollout
   that collides, leaves the tissue or ends outside the target is rejected. Otherwise it is
   re-linearised (on the starting plan's condensed band, model §11), the controller re-designed
   and the truncated-Gaussian probability of success (model §7) re-estimated; the step is accepted only if that estimate improves. A rejected step
   shrinks the trust region; an accepted one grows it.

The iteration stops on convergence (a step that improves the estimate by less than
``tolerance``, or a correction of zero length), an exhausted trust region, the iteration budget,
or a solver status other than solved (reported with clarabel's status; the plan is left as it
was).

The code follows these steps: the linear model (:func:`control_sensitivities`,
:func:`chance_constraints`, :func:`control_bounds`); the trust region and its shrink and grow rules
(:class:`TrustRegion`); the proposal, one programme assembled from its pieces
(:func:`step_programme`) and solved (:func:`solve_step`); the verification of a proposal in the
full simulator (:func:`nominal_outcome`, then re-linearisation and the estimate); and the loop
over them (:func:`refine`, its other settings in :class:`RefinementSettings`).

The number of stages T is fixed: a plan that needs δ_max at every stage to reach the target can
only be steered, not lengthened. The max-min objective only sees the smallest margin, so a step
may lower other margins down to it; the acceptance test on the estimate is what guards against
that.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import clarabel
import numpy as np
import scipy.sparse as sparse
from numpy.typing import NDArray

from .._util import geometry as geo
from .._util.arrays import float_array, integer, real_number
from .._util.choices import NOISE_MODELS, SOLVERS, NoiseModel, Solver, check_choice
from .._util.sealed import Sealed
from ..estimation.constraints import NeedleConstraints, plan_success_probability
from ..estimation.controller import PlanController, design_controller
from ..estimation.linearization import linearize
from ..estimation.lqgmp import APriori
from ..planning.planner import Plan
from ..tissue.scene import Scene, Target
from ..tissue.simulator import DEFAULT_BAND_WIDTH, Simulator

Status = Literal["converged", "budget", "trust_region", "solver_failed"]

#: clarabel statuses whose solution is used (AlmostSolved: reduced accuracy, and every step is
#: checked in the full simulator anyway).
USABLE_STATUSES = ("Solved", "AlmostSolved")


# ---------------------------------------------------------------------------------------------
# The linear model of a control correction


def control_sensitivities(A: Any, B: Any) -> NDArray[np.float64]:
    """Response of the states to a correction of all the controls.

    Parameters
    ----------
    A : (T, n, n)
        ``A[t-1]`` = A_t, stage t = 1 … T (the index convention of :mod:`needle_py.estimation.lqg`).
    B : (T, n, m)

    Returns
    -------
    G : (T+1, n, T·m)
        x̄_t = G[t] @ Δu.ravel() for a correction Δu (T, m) of the nominal controls, with no
        other deviation: G_0 = 0, G_t = A_t G_{t−1} + B_t E_{t−1}.
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.ndim != 3 or A.shape[1] != A.shape[2]:
        raise ValueError(f"A: expected shape (T, n, n), got {A.shape}")
    T, n = A.shape[0], A.shape[1]
    if B.ndim != 3 or B.shape[:2] != (T, n):
        raise ValueError(f"B: expected shape ({T}, {n}, m), got {B.shape}")
    if not (np.isfinite(A).all() and np.isfinite(B).all()):
        raise ValueError("A, B: contain NaN or infinity")
    m = B.shape[2]
    G = np.zeros((T + 1, n, T * m))
    for t in range(1, T + 1):
        G[t] = A[t - 1] @ G[t - 1]
        G[t][:, (t - 1) * m : t * m] += B[t - 1]
    return G


@dataclass(frozen=True)
class ChanceConstraints(Sealed):
    """The linearised obstacle and tissue constraints of one refinement sub-problem.

    Constraint i reads aᵢᵀ x̄ ≤ bᵢ on the tip-position deviation (2-D, or 3-D for the 3-D needle) at
    the point a fraction sᵢ along the cut of stage tᵢ, and is asked to hold with a margin of k σᵢ.

    Attributes
    ----------
    stage : (k,) int
        Stage tᵢ ≥ 1 of the cut.
    fraction : (k,)
        sᵢ ∈ (0, 1]: 0 is the tip of stage t−1, 1 that of stage t.
    normal : (k, d), d = 2 or 3
        Unit normals aᵢ, pointing into the excluded region.
    offset : (k,)
        bᵢ, mm, on the deviation (as :meth:`NeedleConstraints.stage` returns it).
    sigma : (k,)
        σᵢ = √(aᵢᵀ Σ_t aᵢ), mm, the a-priori spread of the stage-t tip along aᵢ.
    mean : (k,)
        aᵢᵀ μ_t, mm, the a-priori mean deviation along aᵢ.
    source : (k,) int
        Index into ``scene.obstacles``, or −1 for the outside of the tissue.
    """

    stage: NDArray[np.int64]
    fraction: NDArray[np.float64]
    normal: NDArray[np.float64]
    offset: NDArray[np.float64]
    sigma: NDArray[np.float64]
    mean: NDArray[np.float64]
    source: NDArray[np.int64]

    def __post_init__(self) -> None:
        if np.ndim(self.offset) != 1:
            raise ValueError(f"offset: expected shape (k,), got {np.shape(self.offset)}")
        k = np.shape(self.offset)[0]
        d = np.shape(self.normal)[1] if np.ndim(self.normal) == 2 else 2
        if d not in (2, 3):
            raise ValueError(f"normal: expected shape (k, 2) or (k, 3), got {np.shape(self.normal)}")
        shapes = {
            "stage": (k,),
            "fraction": (k,),
            "normal": (k, d),
            "offset": (k,),
            "sigma": (k,),
            "mean": (k,),
            "source": (k,),
        }
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {value.shape}")
            if not np.isfinite(value).all():
                raise ValueError(f"{name}: contains NaN or infinity")
        if k and (np.asarray(self.sigma).min() <= 0):
            raise ValueError("sigma: must be > 0")
        if k and (np.asarray(self.stage).min() < 1):
            raise ValueError("stage: constraints start at stage 1")

    @property
    def size(self) -> int:
        return int(np.shape(self.offset)[0])

    @property
    def dim(self) -> int:
        """d: the dimension of the tip deviation the normals act on."""
        return int(np.shape(self.normal)[1])

    def margins(self) -> NDArray[np.float64]:
        """(b − aᵀμ)/σ of each constraint at Δu = 0, in standard deviations."""
        return (np.asarray(self.offset) - np.asarray(self.mean)) / np.asarray(self.sigma)

    @classmethod
    def empty(cls, dim: int = 2) -> ChanceConstraints:
        z = np.zeros(0)
        zi = np.zeros(0, dtype=np.int64)
        return cls(zi, z, np.zeros((0, dim)), z, z, z, zi)


def chance_constraints(
    scene: Scene,
    plan_reduced: Any,
    mean: Any,
    cov: Any,
    points_per_segment: int = 4,
    reach_sigma: float = 10.0,
) -> ChanceConstraints:
    """The obstacle and tissue half-planes of every stage of a plan (model §7 step 1).

    Parameters
    ----------
    scene : Scene
    plan_reduced : (T+1, 4)
        Nominal reduced states of the plan.
    mean, cov : (T+1, n), (T+1, n, n)
        A-priori distribution of the true-state deviation (``APriori.mean``, ``.cov``); the
        first two entries are the tip position.
    points_per_segment : int
        As in :class:`~needle_py.estimation.constraints.NeedleConstraints`.
    reach_sigma : float
        Geometry farther than this many standard deviations is left out. Larger than the
        estimator's 3.5σ because the correction moves the path: an obstacle out of the
        estimator's reach now may be within it after the step.
    """
    nc = NeedleConstraints(scene, plan_reduced, points_per_segment, reach_sigma)
    T = nc.n_stages
    mean = float_array("mean", mean, (T + 1, None))
    cov = float_array("cov", cov, (T + 1, mean.shape[1], mean.shape[1]))
    names = ("stage", "fraction", "normal", "offset", "sigma", "mean", "source")
    parts: dict[str, list[NDArray[Any]]] = {k: [] for k in names}
    for t in range(1, T + 1):
        planes = nc.stage(t, mean[t], cov[t])
        if not planes.b.size:
            continue
        S = cov[t, :2, :2]
        parts["stage"].append(np.full(planes.b.size, t, dtype=np.int64))
        parts["fraction"].append(planes.fraction)
        parts["normal"].append(planes.a)
        parts["offset"].append(planes.b)
        parts["sigma"].append(np.sqrt(np.einsum("ki,ij,kj->k", planes.a, S, planes.a)))
        parts["mean"].append(planes.a @ mean[t, :2])
        parts["source"].append(planes.source)
    if not parts["stage"]:
        return ChanceConstraints.empty()
    return ChanceConstraints(**{k: np.concatenate(v) for k, v in parts.items()})  # type: ignore[arg-type]


def control_bounds(
    scene: Scene, controls: Any, control_margin: float = 0.2
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bounds (T, 2), (T, 2) of the refined controls.

    The planner's rule (model §9): ``control_margin`` of each control's half-range is left free
    at both bounds for the feedback controller, so δ lies in the middle (1 − margin) of
    [δ_min, δ_max] and ``|c|`` ≤ 1 − margin. A current control outside these bounds widens them to
    itself, so that the current plan is always feasible.
    """
    u = float_array("controls", controls, (None, 2))
    (d_lo, d_hi), margin = insertion_band(scene.needle, control_margin)
    lo = np.broadcast_to([d_lo, -(1 - margin)], u.shape)
    hi = np.broadcast_to([d_hi, 1 - margin], u.shape)
    return np.minimum(lo, u), np.maximum(hi, u)


def insertion_band(needle: Any, control_margin: float) -> tuple[tuple[float, float], float]:
    """((lower, upper) of δ, the margin checked): the middle (1 − margin) of a needle's
    [δ_min, δ_max], the planner's rule (model §9) in 2-D and 3-D."""
    margin = real_number("control_margin", control_margin)
    if not 0.0 <= margin < 1.0:
        raise ValueError(f"control_margin: must be in [0, 1), got {margin:g}")
    mid = 0.5 * (needle.insertion_max + needle.insertion_min)
    half = 0.5 * (needle.insertion_max - needle.insertion_min) * (1 - margin)
    return (mid - half, mid + half), margin


def control_scale(scene: Any) -> NDArray[np.float64]:
    """(2,): the natural size of each control, by which the trust region scales it: the half-range
    of [δ_min, δ_max] for δ (mm) and 1 for c (a 3-D scene's needle: the same for δ, and c has two
    components, :func:`~needle_py.refinement.sequential_convex3.control_scale3`)."""
    nd = scene.needle
    return np.array([0.5 * (nd.insertion_max - nd.insertion_min), 1.0])


# ---------------------------------------------------------------------------------------------
# The trust region


def trust_region_numbers(
    radius: Any, min_radius: Any, max_radius: Any, shrink: Any, grow: Any
) -> tuple[float, float, float, float, float]:
    """The trust region's numbers as floats, checked; a ValueError names the field as
    :class:`RefinementSettings` calls it (trust_radius, min_trust_radius, ...)."""
    rho = real_number("trust_radius", radius)
    rho_min = real_number("min_trust_radius", min_radius)
    rho_max = real_number("max_trust_radius", max_radius)
    if not 0 < rho_min <= rho <= rho_max:
        raise ValueError(
            "trust_radius: need 0 < min_trust_radius <= trust_radius <= max_trust_radius, "
            f"got {rho_min:g}, {rho:g}, {rho_max:g}"
        )
    shrink = real_number("shrink", shrink)
    if not 0 < shrink < 1:
        raise ValueError(f"shrink: must be in (0, 1), got {shrink:g}")
    grow = real_number("grow", grow)
    if grow < 1:
        raise ValueError(f"grow: must be >= 1, got {grow:g}")
    return rho, rho_min, rho_max, shrink, grow


@dataclass(frozen=True)
class TrustRegion(Sealed):
    """The trust region ‖D Δu‖₂ ≤ ρ of the sub-problems and the rules by which ρ changes (module
    docs, steps 3 and 4).

    Attributes
    ----------
    radius : float
        Initial ρ, ``min_radius <= radius <= max_radius``.
    min_radius, max_radius : float
        The refinement stops when ρ falls below the first; growth stops at the second.
    shrink, grow : float
        Factors of ρ after a rejected (0 < shrink < 1) and an accepted (grow ≥ 1) step.
    scale : (m,)
        Natural size of each control (:func:`control_scale`); D = diag(1/scale) at every stage.
    """

    radius: float
    min_radius: float
    max_radius: float
    shrink: float
    grow: float
    scale: NDArray[np.float64]

    def __post_init__(self) -> None:
        rho, rho_min, rho_max, shrink, grow = trust_region_numbers(
            self.radius, self.min_radius, self.max_radius, self.shrink, self.grow
        )
        scale = float_array("scale", self.scale, (None,))
        if (scale <= 0).any():
            raise ValueError("scale: must be > 0")
        for name, value in (
            ("radius", rho),
            ("min_radius", rho_min),
            ("max_radius", rho_max),
            ("shrink", shrink),
            ("grow", grow),
            ("scale", scale),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def of(cls, settings: RefinementSettings, scene: Scene) -> TrustRegion:
        """The trust region of :func:`refine`'s ``settings`` in ``scene`` (:func:`control_scale`)."""
        s = settings
        return cls(
            s.trust_radius, s.min_trust_radius, s.max_trust_radius, s.shrink, s.grow, control_scale(scene)
        )

    def grown(self, radius: float) -> float:
        """ρ after an accepted step."""
        return min(radius * self.grow, self.max_radius)

    def shrunk(self, radius: float) -> float:
        """ρ after a rejected step."""
        return radius * self.shrink

    def exhausted(self, radius: float) -> bool:
        """ρ has fallen below its minimum: the refinement stops."""
        return radius < self.min_radius

    @staticmethod
    def is_zero_step(step_norm: float, radius: float) -> bool:
        """A step of no length at round-off level of ρ: the linear model's optimum is the plan."""
        return step_norm <= 1e-9 * max(radius, 1.0)


# ---------------------------------------------------------------------------------------------
# The proposal: one second-order-cone programme


@dataclass(frozen=True)
class StepSolution(Sealed):
    """What one refinement sub-problem returned.

    Attributes
    ----------
    status : str
        clarabel's status (``"Solved"``, ``"AlmostSolved"``, ``"PrimalInfeasible"``,
        ``"MaxIterations"``, ``"NumericalError"``, …).
    delta_u : (T, m)
        The control correction; zero unless the status is usable (:data:`USABLE_STATUSES`).
    margin : float
        The smallest margin k at the solution, in standard deviations (NaN if not usable).
    current_margin : float
        The smallest margin at Δu = 0 (obstacles, tissue and target), for comparison.
    step_norm : float
        ‖D Δu‖₂, in the units of the trust region.
    objective : float
        clarabel's primal objective, −k + (ε/2)‖D Δu‖².
    solver_iterations : int
    solve_time_s : float
        clarabel's solve time.
    n_constraints : int
        Obstacle and tissue constraints in the programme (the target, bounds and trust region not
        counted).
    """

    status: str
    delta_u: NDArray[np.float64]
    margin: float
    current_margin: float
    step_norm: float
    objective: float
    solver_iterations: int
    solve_time_s: float
    n_constraints: int

    @property
    def usable(self) -> bool:
        return self.status in USABLE_STATUSES


@dataclass(frozen=True)
class DiscTarget(Sealed):
    """A disc target (a ball in 3-D) in the programme's terms: ‖d − centre‖ ≤ radius − σ k on the
    final deviation d, a second-order cone.

    Attributes
    ----------
    centre : (2,) or (3,)
        c − x̄: the disc's centre relative to the a-priori mean x̄ of the final tip, mm.
    radius : float
        r, mm.
    sigma : float
        σ_T = √λ_max(Σ_T), the final tip's spread along its worst direction, mm.
    """

    centre: NDArray[np.float64]
    radius: float
    sigma: float

    def margin(self) -> float:
        """k at Δu = 0."""
        return (self.radius - float(np.linalg.norm(self.centre))) / max(self.sigma, 1e-300)


@dataclass(frozen=True)
class PolygonTarget(Sealed):
    """A convex polygon target in the programme's terms: nᵢᵀd + σᵢ k ≤ eᵢ per edge on the final
    deviation d.

    Attributes
    ----------
    normal : (k, 2)
        Outward unit normals nᵢ of the edges.
    offset : (k,)
        eᵢ, mm: the edges' offsets relative to the a-priori mean of the final tip.
    sigma : (k,)
        σᵢ = √(nᵢᵀ Σ_T nᵢ), mm.
    """

    normal: NDArray[np.float64]
    offset: NDArray[np.float64]
    sigma: NDArray[np.float64]

    def margin(self) -> float:
        """k at Δu = 0."""
        return float((self.offset / np.maximum(self.sigma, 1e-300)).min())


@dataclass(frozen=True)
class Ball(Sealed):
    """A 3-D target region as the programme sees it: a ball (a sphere target, or the ball inscribed
    in a surface target at its deepest point, :func:`~needle_py.refinement.sequential_convex3.target_ball`).

    Attributes
    ----------
    centre : (3,)
        mm, material frame.
    radius : float
        > 0, mm.
    """

    centre: NDArray[np.float64]
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", float_array("centre", self.centre, (3,)))
        radius = real_number("radius", self.radius)
        if not radius > 0:
            raise ValueError(f"radius: must be > 0 mm, got {radius:g}")
        object.__setattr__(self, "radius", radius)


def target_terms(
    target: Target | Ball, tip: NDArray[np.float64], cov: NDArray[np.float64]
) -> DiscTarget | PolygonTarget:
    """The target in the programme's terms for a final tip at ``tip`` (d,) with spread ``cov``
    (d, d): d = 2 for a scene's Target, 3 for a Ball."""
    if isinstance(target, Ball) or target.is_disc:
        sigma = math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (cov + cov.T))[-1]), 0.0))
        centre = np.asarray(target.centre if isinstance(target, Ball) else target.center, dtype=np.float64)
        return DiscTarget(centre - tip, float(target.radius), sigma)  # type: ignore[arg-type]
    poly = np.asarray(target.polygon, dtype=np.float64)
    if not _is_convex(poly):
        raise ValueError("target.polygon: refinement needs a disc or a convex polygon target")
    ccw = poly if geo.signed_area(poly) > 0 else poly[::-1]
    edge = np.roll(ccw, -1, 0) - ccw
    normal = np.c_[edge[:, 1], -edge[:, 0]] / np.hypot(edge[:, 0], edge[:, 1])[:, None]  # outward for CCW
    offset = np.einsum("ij,ij->i", normal, ccw) - normal @ tip
    sigma = np.sqrt(np.einsum("ki,ij,kj->k", normal, cov, normal))
    return PolygonTarget(normal, offset, sigma)


def _is_convex(poly: NDArray[np.float64]) -> bool:
    e = np.roll(poly, -1, 0) - poly
    turn = e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0]
    scale = float(np.abs(turn).max())
    return bool((turn >= -1e-12 * scale).all() or (turn <= 1e-12 * scale).all())


@dataclass(frozen=True)
class StepProgramme(Sealed):
    """One refinement sub-problem in clarabel's form: minimise ½zᵀPz + qᵀz subject to
    Az + s = b, s ∈ cones, over z = (Δu (T·m), k) (module docs, step 3).

    Attributes
    ----------
    P : (T·m + 1, T·m + 1) sparse
        (ε/2)‖D Δu‖² as ½zᵀPz.
    q : (T·m + 1,)
        −k.
    A : (rows, T·m + 1) sparse
    b : (rows,)
    cones : list of clarabel cones
        In the order of A's rows: the linear rows (obstacles and tissue, a polygon target, control
        bounds, k ≤ k_max), a disc (ball) target's cone, the 3-D curvature discs' cones, the trust
        region's cone.
    current_margin : float
        k at Δu = 0, which with Δu = 0 is always feasible.
    n_constraints : int
        Obstacle and tissue rows.
    """

    P: sparse.csc_matrix
    q: NDArray[np.float64]
    A: sparse.csc_matrix
    b: NDArray[np.float64]
    cones: list[Any]
    current_margin: float
    n_constraints: int


def _chance_rows(
    c: ChanceConstraints, G: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """aᵀ((1 − s) G_{t−1} + s G_t) Δu + σ k ≤ b − aᵀμ per obstacle and tissue constraint."""
    t, d = np.asarray(c.stage), c.dim
    s = np.asarray(c.fraction)[:, None]
    Gs = (1.0 - s)[:, :, None] * G[t - 1, :d, :] + s[:, :, None] * G[t, :d, :]  # (k, d, n_u)
    rows = np.c_[np.einsum("ki,kin->kn", np.asarray(c.normal), Gs), np.asarray(c.sigma)]
    return rows, np.asarray(c.offset) - np.asarray(c.mean)


def _bound_rows(
    u: NDArray[np.float64], lo: NDArray[np.float64], hi: NDArray[np.float64], k_max: float
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    """lo ≤ u + Δu ≤ hi, and k ≤ k_max."""
    n_u = u.size
    eye = np.eye(n_u, n_u + 1)
    return [eye, -eye, np.eye(1, n_u + 1, n_u)], [(hi - u).ravel(), (u - lo).ravel(), np.array([k_max])]


def _disc_cone(disc: DiscTarget, GT: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(r − σ_T k, G_T Δu − (c − tip)) ∈ SOC(d + 1)."""
    d, n_u = GT.shape
    soc = np.zeros((d + 1, n_u + 1))
    soc[0, n_u] = disc.sigma
    soc[1:, :n_u] = -GT
    return soc, np.r_[disc.radius, -disc.centre]


def _curvature_cones(
    controls: NDArray[np.float64], radius: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(r_t, c_t + Δc_t) ∈ SOC(3) per stage: the 3-D curvature (controls' columns 1, 2) in its disc."""
    T, m = controls.shape
    rows = np.zeros((3 * T, T * m + 1))
    rhs = np.zeros(3 * T)
    for t in range(T):
        rows[3 * t + 1, t * m + 1] = rows[3 * t + 2, t * m + 2] = -1.0
        rhs[3 * t : 3 * t + 3] = radius[t], controls[t, 1], controls[t, 2]
    return rows, rhs


def _trust_region_cone(
    d: NDArray[np.float64], radius: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(ρ, D Δu) ∈ SOC(T·m + 1), D = diag(d)."""
    n_u = d.size
    trust = np.zeros((n_u + 1, n_u + 1))
    trust[1:, :n_u] = -np.diag(d)
    return trust, np.r_[radius, np.zeros(n_u)]


@dataclass(frozen=True, eq=False)
class StepProblem(Sealed):
    """One chance-constrained sub-problem (module docs, step 3) around the current controls, checked
    when made (ValueError naming the field).

    Attributes
    ----------
    G : (T+1, n, T·m), n ≥ d
        :func:`control_sensitivities`; rows 0 … d−1 are the tip position (d = 2, or 3 for a Ball).
    constraints : ChanceConstraints
        Obstacle and tissue half-planes (half-spaces in 3-D) with their a-priori means and spreads.
    target : Target or Ball
        A disc or a convex polygon; a :class:`Ball` in 3-D.
    final_tip : (d,)
        x*_T[:d] + μ_T[:d]: the a-priori mean of the final tip, mm.
    final_cov : (d, d)
        Σ_T[:d, :d], its a-priori covariance.
    controls, lower, upper : (T, m)
        Current controls u* and the bounds of u* + Δu (``lower <= controls <= upper``).
    trust_radius : float
        ρ > 0 of ‖D Δu‖₂ ≤ ρ, D = diag(1/scale) per control.
    scale : (m,)
        Natural size of each control (the half-range of δ, 1 for c), > 0.
    curvature_radius : (T,) or None
        The 3-D needle's curvature disc: ‖(u_t1, u_t2) + Δ‖ ≤ r_t per stage (m = 3; each r_t at
        least the current ‖(u_t1, u_t2)‖, so Δu = 0 stays feasible); None in 2-D.
    """

    G: Any
    constraints: ChanceConstraints
    target: Target | Ball
    final_tip: Any
    final_cov: Any
    controls: Any
    lower: Any
    upper: Any
    trust_radius: float
    scale: Any = (1.0, 1.0)
    curvature_radius: Any = None

    def __post_init__(self) -> None:
        u = float_array("controls", self.controls, (None, None))
        T, m = u.shape
        if not isinstance(self.target, (Target, Ball)):
            raise ValueError(f"target: expected a Target or a Ball, got {type(self.target).__name__}")  # noqa: TRY004
        d = self.dim
        G = float_array("G", self.G, (T + 1, None, T * m))
        if G.shape[1] < d:
            raise ValueError(f"G: expected at least {d} state rows (the tip position), got {G.shape[1]}")
        if not isinstance(self.constraints, ChanceConstraints):
            got = type(self.constraints).__name__
            raise ValueError(f"constraints: expected ChanceConstraints, got {got}")  # noqa: TRY004
        if self.constraints.size and self.constraints.dim != d:
            raise ValueError(f"constraints: normals of dimension {self.constraints.dim}, the target's is {d}")
        lo = float_array("lower", self.lower, (T, m))
        hi = float_array("upper", self.upper, (T, m))
        if (lo > u + 1e-12).any() or (hi < u - 1e-12).any():
            raise ValueError("lower, upper: must bracket the current controls")
        rho = real_number("trust_radius", self.trust_radius)
        if rho <= 0:
            raise ValueError(f"trust_radius: must be > 0 (got {rho:g})")
        sc = float_array("scale", self.scale, (m,))
        if (sc <= 0).any():
            raise ValueError("scale: must be > 0")
        if self.constraints.size and int(np.max(self.constraints.stage)) > T:
            raise ValueError(f"constraints.stage: stages go up to T = {T}")
        tip = float_array("final_tip", self.final_tip, (d,))
        cov = float_array("final_cov", self.final_cov, (d, d))
        curvature = None
        if self.curvature_radius is not None:
            if m != 3:
                raise ValueError(f"curvature_radius: only for controls (δ, c1, c2), m = 3, got m = {m}")
            curvature = float_array("curvature_radius", self.curvature_radius, (T,))
            if (curvature < np.hypot(u[:, 1], u[:, 2]) - 1e-12).any():
                raise ValueError("curvature_radius: must be at least each stage's current |c|")
        # A frozen dataclass keeps the checked arrays in place of what it was given.
        for name, value in zip(
            (
                "G",
                "final_tip",
                "final_cov",
                "controls",
                "lower",
                "upper",
                "trust_radius",
                "scale",
                "curvature_radius",
            ),
            (G, tip, cov, u, lo, hi, rho, sc, curvature),
            strict=True,
        ):
            object.__setattr__(self, name, value)

    @property
    def dim(self) -> int:
        """d: 3 for a Ball target, else 2."""
        return 3 if isinstance(self.target, Ball) else 2

    @property
    def weights(self) -> NDArray[np.float64]:
        """The diagonal of D, (T·m,): 1/scale per control, stage by stage."""
        return np.tile(1.0 / self.scale, self.controls.shape[0])


def step_programme(problem: StepProblem, max_margin: float, regularization: float) -> StepProgramme:
    """Assemble ``problem``'s programme from its constraints, target, bounds and trust region, the
    margin capped at ``max_margin`` and the step's norm weighted by ``regularization`` (as
    :func:`solve_step` checks them)."""
    G, constraints, controls = problem.G, problem.constraints, problem.controls
    lower, upper, weights = problem.lower, problem.upper, problem.weights
    target = target_terms(problem.target, problem.final_tip, problem.final_cov)
    n_u = controls.size
    GT = G[-1, : problem.dim, :]
    rows: list[NDArray[np.float64]] = []
    rhs: list[NDArray[np.float64]] = []
    if constraints.size:
        r, h = _chance_rows(constraints, G)
        rows.append(r)
        rhs.append(h)
    if isinstance(target, PolygonTarget):
        rows.append(np.c_[target.normal @ GT, target.sigma])
        rhs.append(target.offset)
    bound_rows, bound_rhs = _bound_rows(controls, lower, upper, max_margin)
    A_lin = np.vstack(rows + bound_rows)
    blocks = [A_lin]
    b_parts = [np.concatenate(rhs + bound_rhs)]
    cones: list[Any] = [clarabel.NonnegativeConeT(A_lin.shape[0])]
    if isinstance(target, DiscTarget):
        soc, h = _disc_cone(target, GT)
        blocks.append(soc)
        b_parts.append(h)
        cones.append(clarabel.SecondOrderConeT(GT.shape[0] + 1))
    if problem.curvature_radius is not None:
        soc, h = _curvature_cones(controls, problem.curvature_radius)
        blocks.append(soc)
        b_parts.append(h)
        cones.extend(clarabel.SecondOrderConeT(3) for _ in range(controls.shape[0]))
    trust, h = _trust_region_cone(weights, problem.trust_radius)
    blocks.append(trust)
    b_parts.append(h)
    cones.append(clarabel.SecondOrderConeT(n_u + 1))
    q = np.zeros(n_u + 1)
    q[n_u] = -1.0
    margins = [max_margin]
    if constraints.size:
        margins.append(float(constraints.margins().min()))
    margins.append(target.margin())
    return StepProgramme(
        P=sparse.diags(np.r_[regularization * weights * weights, 0.0], format="csc"),
        q=q,
        A=sparse.csc_matrix(np.vstack(blocks)),
        b=np.concatenate(b_parts),
        cones=cones,
        current_margin=min(margins),
        n_constraints=constraints.size,
    )


def _clarabel_settings(settings: dict[str, Any] | None) -> Any:
    opts = clarabel.DefaultSettings()
    opts.verbose = False
    for key, value in (settings or {}).items():
        if not hasattr(opts, key):
            raise ValueError(f"settings.{key}: not a clarabel setting")
        setattr(opts, key, value)
    return opts


def solve_step(
    problem: StepProblem,
    max_margin: float = 6.0,
    regularization: float = 1e-3,
    settings: dict[str, Any] | None = None,
) -> StepSolution:
    """Solve one chance-constrained sub-problem (module docs, step 3) with clarabel.

    Parameters
    ----------
    problem : StepProblem
        The sensitivities, constraints, target, final distribution, controls, bounds and trust region.
    max_margin : float
        Cap k_max on the margin, > 0, so that the programme stays bounded when nothing limits it.
    regularization : float
        ε ≥ 0 of the least-correction term.
    settings : dict, optional
        clarabel ``DefaultSettings`` attributes to override (e.g. ``{"max_iter": 50}``);
        ``verbose`` is off unless asked.

    Returns
    -------
    StepSolution
    """
    if not isinstance(problem, StepProblem):
        raise ValueError(f"problem: expected a StepProblem, got {type(problem).__name__}")
    k_max = real_number("max_margin", max_margin)
    if k_max <= 0:
        raise ValueError(f"max_margin: must be > 0 (got {k_max:g})")
    eps = real_number("regularization", regularization)
    if eps < 0:
        raise ValueError(f"regularization: must be >= 0 (got {eps:g})")
    u, lo, hi, d = problem.controls, problem.lower, problem.upper, problem.weights
    T, m = u.shape
    n_u = T * m
    prog = step_programme(problem, k_max, eps)
    opts = _clarabel_settings(settings)

    sol = clarabel.DefaultSolver(prog.P, prog.q, prog.A, prog.b, prog.cones, opts).solve()
    status = str(sol.status)
    if status not in USABLE_STATUSES:
        return StepSolution(
            status,
            np.zeros((T, m)),
            math.nan,
            prog.current_margin,
            0.0,
            float(sol.obj_val),
            int(sol.iterations),
            float(sol.solve_time),
            prog.n_constraints,
        )
    z = np.asarray(sol.x, dtype=np.float64)
    du = np.clip(u + z[:n_u].reshape(T, m), lo, hi) - u  # solver tolerance must not breach a bound
    step_norm = float(np.linalg.norm(d * du.ravel()))
    return StepSolution(
        status,
        du,
        float(z[n_u]),
        prog.current_margin,
        step_norm,
        float(sol.obj_val),
        int(sol.iterations),
        float(sol.solve_time),
        prog.n_constraints,
    )


# ---------------------------------------------------------------------------------------------
# The verification


def nominal_outcome(sim: Simulator, plan: Plan) -> str:
    """``"ok"`` if the plan's rollout never collides or leaves the tissue and its final tip is in
    the target (the Monte-Carlo success rule applied to the nominal run), else ``"collided"``,
    ``"exited"`` or ``"missed"``."""
    final = plan.states[-1]
    if final.collided:
        return "collided"
    if final.exited:
        return "exited"
    return "ok" if final.in_target else "missed"


@dataclass(frozen=True)
class _Iterate:
    """A plan with what the refinement knows of it: linearisation, LQG controller, a-priori
    distributions (model §6) and truncated-Gaussian estimate (model §7)."""

    plan: Plan
    linearization: Any
    controller: PlanController
    apriori: APriori
    probability: float


def _assess(model: Any, plan: Plan, lin: Any, settings: RefinementSettings) -> _Iterate:
    """The plan's controller, a-priori distributions and estimate in ``model``: the needle's Scene,
    or a System (the 3-D needle)."""
    pc = design_controller(lin, model, settings.noise_model)
    ap = pc.apriori()
    p = plan_success_probability(pc, model, "truncated", **settings.estimate_options).probability
    return _Iterate(plan, lin, pc, ap, float(p))


@dataclass(frozen=True)
class _Verification:
    """A proposed correction checked in the full simulator (module docs, step 4).

    ``assessed`` is None unless the rollout's outcome is ``"ok"``; the step is accepted when its
    estimate beats the current one.
    """

    candidate: Plan
    outcome: str
    assessed: _Iterate | None
    rollout_s: float
    linearize_s: float = 0.0
    estimate_s: float = 0.0

    @property
    def probability(self) -> float | None:
        return None if self.assessed is None else self.assessed.probability


def _verify(
    sim: Simulator, current: _Iterate, step: StepSolution, settings: RefinementSettings, band: Any
) -> _Verification:
    """Roll the corrected controls out; if the nominal run succeeds, re-linearise and re-estimate."""
    t0 = time.perf_counter()
    candidate = Plan.from_controls(sim, current.plan.controls + step.delta_u)
    t_roll = time.perf_counter() - t0
    outcome = nominal_outcome(sim, candidate)
    if outcome != "ok":
        return _Verification(candidate, outcome, None, t_roll)
    t0 = time.perf_counter()
    lin = linearize(sim, candidate, solver=settings.solver, band=band)
    t_lin = time.perf_counter() - t0
    t0 = time.perf_counter()
    assessed = _assess(sim.scene, candidate, lin, settings)
    t_est = time.perf_counter() - t0
    return _Verification(candidate, outcome, assessed, t_roll, t_lin, t_est)


# ---------------------------------------------------------------------------------------------
# Results of the refinement


@dataclass(frozen=True)
class RefinementIteration(Sealed):
    """One iteration of :func:`refine`.

    Attributes
    ----------
    index : int
        0, 1, …
    trust_radius : float
        ρ the programme was solved with.
    status : str
        clarabel's status.
    current_margin, predicted_margin : float
        Smallest margin (σ) of the linearised constraints at the current plan and at the solution.
    step_norm : float
        ‖D Δu‖₂ of the solution.
    n_constraints : int
        Obstacle and tissue constraints in the programme.
    rollout : str
        Outcome of the corrected controls in the full simulator: ``"ok"``, ``"collided"``,
        ``"exited"``, ``"missed"`` (final tip outside the target), or ``"skipped"`` (no usable
        solution, or a zero step).
    probability : float or None
        Truncated-Gaussian estimate of the candidate (None if it was not estimated).
    best_probability : float
        Estimate of the plan kept after this iteration.
    accepted : bool
    linearize_s, solve_s, rollout_s, estimate_s : float
        Wall times: the candidate's linearisation; building and solving the programme (including
        the chance constraints of the current plan); the rollout; controller design, a-priori
        distributions and the estimate.
    controls : (T, m) or None
        The candidate's controls u* + Δu (None when nothing was rolled out).
    clarabel_s : float
        clarabel's own solve time (part of ``solve_s``).
    """

    index: int
    trust_radius: float
    status: str
    current_margin: float
    predicted_margin: float
    step_norm: float
    n_constraints: int
    rollout: str
    probability: float | None
    best_probability: float
    accepted: bool
    linearize_s: float
    solve_s: float
    rollout_s: float
    estimate_s: float
    controls: NDArray[np.float64] | None = field(default=None, repr=False)
    clarabel_s: float = 0.0

    @property
    def time_s(self) -> float:
        return self.linearize_s + self.solve_s + self.rollout_s + self.estimate_s


@dataclass(frozen=True)
class RefinementResult(Sealed):
    """The refined plan and the history of the sequential convex programme.

    Attributes
    ----------
    plan : Plan
        The refined plan (the initial one if no step was accepted). Every accepted step is a real
        simulator rollout that reaches the target without collision or exit, so the plan is one
        whenever a step was accepted or the initial plan was one (an initial plan that fails
        nominally, e.g. a rigid plan replayed in deforming tissue, can be repaired).
    controller : PlanController
        Its LQG controller.
    probability : float
        Its truncated-Gaussian probability of success.
    initial_plan : Plan
    initial_controller : PlanController
    initial_probability : float
    iterations : list of RefinementIteration
    status : {"converged", "budget", "trust_region", "solver_failed"}
        Converged (improvement below tolerance, or a zero step); iteration budget spent; trust
        region shrunk below its minimum; a solve with an unusable clarabel status.
    message : str
    setup_s : float
        Linearisation, design and estimate of the initial plan, s.
    time_s : float
        Wall time of the whole refinement, s.
    """

    plan: Plan
    controller: PlanController = field(repr=False)
    probability: float
    initial_plan: Plan = field(repr=False)
    initial_controller: PlanController = field(repr=False)
    initial_probability: float
    iterations: list[RefinementIteration]
    status: Status
    message: str
    setup_s: float
    time_s: float

    @property
    def accepted(self) -> int:
        """Steps accepted."""
        return sum(it.accepted for it in self.iterations)

    @property
    def improvement(self) -> float:
        return self.probability - self.initial_probability

    @property
    def solver_statuses(self) -> list[str]:
        return [it.status for it in self.iterations]

    @property
    def trust_radii(self) -> list[float]:
        return [it.trust_radius for it in self.iterations]


# ---------------------------------------------------------------------------------------------
# The sequential convex programme


@dataclass(frozen=True, kw_only=True)
class RefinementSettings(Sealed):
    """What :func:`refine` is asked for (every option has its default here), checked.

    Attributes
    ----------
    noise_model : {"persistent", "per_stage"}
        Of the controller that is designed (and re-designed) for each plan.
    max_iterations : int
        Iteration budget (programmes solved), >= 1.
    trust_radius : float
        Initial ρ of ‖D Δu‖₂ ≤ ρ, D scaling δ by the half-range of [δ_min, δ_max] and c by 1
        (dimensionless).
    min_trust_radius, max_trust_radius : float
        The refinement stops when ρ falls below the first; growth stops at the second
        (0 < min <= trust_radius <= max).
    shrink, grow : float
        Factors of ρ after a rejected (0 < shrink < 1) and an accepted (grow >= 1) step.
    tolerance : float
        An accepted step that improves the estimate by less than this ends the refinement, >= 0.
    control_margin : float
        Refined controls keep this fraction of each control's half-range free, as the planner does.
    points_per_segment : int
        As in :func:`chance_constraints`.
    reach_sigma : float
        As in :func:`chance_constraints`, > 0.
    max_margin, regularization : float
        As in :func:`solve_step` (mm, and the weight of the step's norm).
    solver_settings : dict or None
        Clarabel's settings, :func:`solve_step`'s ``settings``.
    estimate_options : dict
        Passed to :func:`~needle_py.estimation.constraints.plan_success_probability`.
    solver : {"condensed", "full"}
        How the (re-)linearisations solve the tissue: on the band of the starting plan, kept across
        the iterations (model §11; perturbed runs that leave it fall back exactly), or full solves;
        equal to round-off.
    band_width : float
        That band's width, mm, > 0.
    """

    noise_model: NoiseModel = "persistent"
    max_iterations: int = 8
    trust_radius: float = 0.5
    min_trust_radius: float = 0.02
    max_trust_radius: float = 2.0
    shrink: float = 0.5
    grow: float = 1.5
    tolerance: float = 1e-3
    control_margin: float = 0.2
    points_per_segment: int = 4
    reach_sigma: float = 10.0
    max_margin: float = 6.0
    regularization: float = 1e-3
    solver_settings: dict[str, Any] | None = None
    estimate_options: dict[str, Any] = field(default_factory=dict)
    solver: Solver = "condensed"
    band_width: float = DEFAULT_BAND_WIDTH

    def __post_init__(self) -> None:
        check_choice("noise_model", self.noise_model, NOISE_MODELS)
        check_choice("solver", self.solver, SOLVERS)
        band_width = real_number("band_width", self.band_width)
        if not band_width > 0:
            raise ValueError(f"band_width: must be > 0 mm, got {band_width:g}")
        integer("max_iterations", self.max_iterations, minimum=1)
        trust_region_numbers(
            self.trust_radius, self.min_trust_radius, self.max_trust_radius, self.shrink, self.grow
        )
        tolerance = real_number("tolerance", self.tolerance)
        if tolerance < 0:
            raise ValueError(f"tolerance: must be >= 0, got {tolerance:g}")
        reach_sigma = real_number("reach_sigma", self.reach_sigma)
        if reach_sigma <= 0:
            raise ValueError(f"reach_sigma: must be > 0, got {reach_sigma:g}")
        object.__setattr__(self, "tolerance", tolerance)
        object.__setattr__(self, "reach_sigma", reach_sigma)
        object.__setattr__(self, "estimate_options", dict(self.estimate_options or {}))


def _propose(
    scene: Scene,
    current: _Iterate,
    radius: float,
    region: TrustRegion,
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    settings: RefinementSettings,
) -> StepSolution:
    """The sub-problem around the current plan with its controller's a-priori distributions, solved."""
    plan, ap = current.plan, current.apriori
    G = control_sensitivities(current.linearization.A, current.linearization.B)
    cc = chance_constraints(
        scene, plan.reduced, ap.mean, ap.cov, settings.points_per_segment, settings.reach_sigma
    )
    problem = StepProblem(
        G,
        cc,
        scene.target,
        plan.reduced[-1, :2] + ap.mean[-1, :2],
        ap.cov[-1, :2, :2],
        plan.controls,
        lower,
        upper,
        radius,
        region.scale,
    )
    return solve_step(problem, settings.max_margin, settings.regularization, settings.solver_settings)


def _iteration(
    index: int,
    radius: float,
    step: StepSolution,
    solve_s: float,
    check: _Verification | None,
    best_probability: float,
    accepted: bool = False,
) -> RefinementIteration:
    """The history record of one iteration; ``check`` is None when nothing was rolled out."""
    skipped = RefinementIteration(
        index=index,
        trust_radius=radius,
        status=step.status,
        current_margin=step.current_margin,
        predicted_margin=step.margin,
        step_norm=step.step_norm,
        n_constraints=step.n_constraints,
        rollout="skipped",
        probability=None,
        best_probability=best_probability,
        accepted=accepted,
        linearize_s=0.0,
        solve_s=solve_s,
        rollout_s=0.0,
        estimate_s=0.0,
        controls=None,
        clarabel_s=step.solve_time_s,
    )
    if check is None:
        return skipped
    return replace(
        skipped,
        rollout=check.outcome,
        probability=check.probability,
        linearize_s=check.linearize_s,
        rollout_s=check.rollout_s,
        estimate_s=check.estimate_s,
        controls=check.candidate.controls,
    )


def refine(plan: Plan, sim: Simulator, settings: RefinementSettings | None = None) -> RefinementResult:
    """Refine a plan's nominal controls for a higher probability of success (module docs).

    Parameters
    ----------
    plan : Plan
        With its T+1 stored states (as planned, or from :meth:`Plan.from_controls`).
    sim : Simulator
        The simulator of the scene the plan was made in.
    settings : RefinementSettings, optional
        What the refinement is asked for (its attributes); None: ``RefinementSettings()``.

    Returns
    -------
    RefinementResult
    """
    t_start = time.perf_counter()
    if not isinstance(sim, Simulator):
        raise ValueError(f"sim: expected a Simulator, got {type(sim).__name__}")  # noqa: TRY004
    settings = checked_request(plan, settings)
    scene = sim.scene
    region = TrustRegion.of(settings, scene)

    band = (
        None
        if settings.solver == "full"
        else sim.condensed_band(plan.states[-1].shaft_material(), settings.band_width)
    )
    current = _assess(sim.scene, plan, linearize(sim, plan, solver=settings.solver, band=band), settings)
    lower, upper = control_bounds(scene, plan.controls, settings.control_margin)

    def propose(it: _Iterate, rho: float) -> StepSolution:
        return _propose(scene, it, rho, region, lower, upper, settings)

    def verify(it: _Iterate, step: StepSolution) -> _Verification:
        return _verify(sim, it, step, settings, band)

    return sequential_convex(current, settings, region, propose, verify, t_start)


def checked_request(plan: Any, settings: RefinementSettings | None) -> RefinementSettings:
    """The plan and settings of a refinement, checked (a ValueError naming the field); the settings,
    ``RefinementSettings()`` for None."""
    if not isinstance(plan, Plan):
        raise ValueError(f"plan: expected a Plan, got {type(plan).__name__}")  # noqa: TRY004
    if len(plan.states) != plan.n_stages + 1 or plan.n_stages < 1:
        raise ValueError("plan: needs at least one stage and its T+1 stored states")
    settings = RefinementSettings() if settings is None else settings
    if not isinstance(settings, RefinementSettings):
        raise ValueError(f"settings: expected RefinementSettings, got {type(settings).__name__}")
    return settings


def sequential_convex(
    initial: _Iterate,
    settings: RefinementSettings,
    region: TrustRegion,
    propose: Any,
    verify: Any,
    t_start: float,
) -> RefinementResult:
    """The iteration of :func:`refine` (module docs, steps 3 and 4) from the assessed ``initial``
    plan: ``propose(current, rho)`` solves the sub-problem around the current plan, ``verify(current,
    step)`` rolls its correction out and assesses it; the trust region grows on an accepted step
    and shrinks on a rejected one. The 3-D needle's refinement runs the same iteration on its own
    sub-problems (:mod:`.sequential_convex3`)."""
    current = initial
    setup_s = time.perf_counter() - t_start
    history: list[RefinementIteration] = []

    def result(status: Status, message: str) -> RefinementResult:
        return RefinementResult(
            current.plan,
            current.controller,
            current.probability,
            initial.plan,
            initial.controller,
            initial.probability,
            history,
            status,
            message,
            setup_s,
            time.perf_counter() - t_start,
        )

    rho = region.radius
    for index in range(settings.max_iterations):
        t0 = time.perf_counter()
        step = propose(current, rho)
        t_solve = time.perf_counter() - t0

        if not step.usable:
            history.append(_iteration(index, rho, step, t_solve, None, current.probability))
            return result("solver_failed", f"iteration {index}: clarabel status {step.status}; plan kept")
        if region.is_zero_step(step.step_norm, rho):
            history.append(_iteration(index, rho, step, t_solve, None, current.probability))
            return result("converged", f"converged after {index} iterations: zero step (linear optimum)")

        check = verify(current, step)
        # Acceptance (module docs, step 4): a successful rollout whose estimate improves.
        if check.assessed is not None and check.assessed.probability > current.probability:
            gain = check.assessed.probability - current.probability
            current = check.assessed
            history.append(_iteration(index, rho, step, t_solve, check, current.probability, accepted=True))
            if gain < settings.tolerance:
                return result("converged", f"converged after {index + 1} iterations (gain {gain:.2g})")
            rho = region.grown(rho)
            continue
        history.append(_iteration(index, rho, step, t_solve, check, current.probability))
        rho = region.shrunk(rho)
        if region.exhausted(rho):
            message = f"trust region below {region.min_radius:g} after {index + 1} iterations"
            return result("trust_region", message)
    return result("budget", f"iteration budget of {settings.max_iterations} spent")
