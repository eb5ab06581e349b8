"""Needle-specific inputs of the success probability in 3-D (model §7, §14): per-stage half-spaces from
the obstacle surfaces and the tissue boundary, and the target's Gaussian mass.

:class:`NeedleConstraints3` is the ``constraints(t, mean, cov)`` callable of
:func:`needle_py.estimation.probability.success_probability_linear` for x = (P_tip, ξ, L). With
``sweep=True`` (the default) each obstacle is swept along the stage's cut (model §7, "Covering the
cut", in 3-D): the cut behind the tip, from ``1/points_per_segment`` of it to its end and rigidly
shifted with the tip, touches the obstacle exactly when the tip's deviation lies in the obstacle swept
back along it, and the half-space is tangent to that set at its nearest point to the mean (in the
covariance's metric: the closest pair of the whitened cut and surface). An obstacle the mean-shifted cut
touches, and stage 0, keep the points rule: the points rule of model §7 in 3-D (Patil, van den Berg, Alterovitz, ICRA 2012): at ``points_per_segment``
points of each nominal cut, shifted by the current mean deviation of the tip, each obstacle's nearest
point *in the metric of the tip's covariance* (the nearest point after whitening by the Cholesky factor
L of Σ_PP) gives the half-space tangent to the covariance ellipsoid's level set there; per obstacle the
most constraining one (fewest standard deviations) is kept. The tissue boundary is checked at the
stage's end point only (the simulator flags an exit when the new tip is outside the mesh), its half-space
keeping the tip inside. As in 2-D the deviation is taken to be the same all along the cut, and geometry
farther than ``max_sigma`` standard deviations is ignored. Unlike 2-D, stage 0 checks the obstacles at the
start: a Med-RAD lung entry lies 0.25–0.5 mm from the bronchial tree, and the start's spread puts it
inside in 44% of the runs, whose first cut then collides (without it the estimate was 0.93 where Monte
Carlo gave 0.56). With the points rule alone a cut between the points can clip an obstacle the points
do not see (a toy cut 1 mm below a box between two points: stage factor 0.987 against 0.843 of shifted
cuts that miss it; swept 0.841).

:func:`target_mass3` integrates the mass of the final tip's Gaussian inside the target: exactly for a
sphere (:func:`gaussian_mass_in_ball`, a quadrature along one eigen-axis of the disc masses of the
other two); for a surface (a mask's region) by a fixed scrambled-Sobol
rule of :data:`TARGET_QMC_POINTS` points whose containment the simulator decides (randomised quasi-Monte
Carlo, error about 1e-3 for a target the size of the spread, measured against the sphere formula).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import quad
from scipy.special import ndtr, ndtri
from scipy.stats import qmc

from .._util.arrays import float_array, integer, real_number
from .._util.geometry import boundary_faces, closest_pairs_segment_triangles, closest_points_on_triangles
from ..tissue.simulator import Simulator3
from .constraints import checked_geometry_options, gaussian_mass_in_disc
from .probability import TargetMass

#: A triangle whose nearest point lies within this many standard deviations of a half-space's plane
#: (or beyond it) is bounded by it: no further half-space of the same obstacle for it.
COVERED_SIGMA = 0.1
#: Points of the quasi-Monte-Carlo rule of a surface target's mass (2^12).
TARGET_QMC_POINTS = 4096
#: Absolute accuracy asked of the ball quadrature, and the tails beyond this many standard deviations
#: left out of it (mass < 1e-32).
_QUAD_EPSABS = 1e-10
_TAIL_SIGMAS = 12.0


class NeedleConstraints3:
    """``constraints(t, mean, cov)`` of a 3-D plan (module docs).

    Parameters
    ----------
    sim : Simulator3
        The obstacles' closed surfaces, the tissue mesh (whose boundary faces bound it) and the
        containment queries, material frame, mm.
    plan_reduced : (T+1, 7)
        Nominal reduced states x*_t = (P_tip, ξ, L) of the plan.
    points_per_segment : int
        Points per cut at which the obstacles are checked, >= 1, the end point included.
    max_sigma : float
        Geometry farther than this many standard deviations is ignored, > 0.
    per_obstacle : int
        Half-spaces per obstacle and stage at most, >= 1, at the cut's point nearest to it
        (:meth:`_Triangles.half_spaces`: more than one only where a non-convex surface has parts on
        the safe side of the first).
    sweep : bool
        The swept rule (model §7, "Covering the cut"): each obstacle swept along the stage's cut
        from ``1/points_per_segment`` of it to its end, its half-space tangent at the nearest point
        of the swept obstacle to the tip, i.e. at the Mahalanobis-closest pair of the mean-shifted
        cut and the obstacle; an obstacle that the mean-shifted cut touches falls back to the points
        rule. False: the points rule alone.

    Notes
    -----
    Called with the stage t, the mean (n_x,) and covariance (n_x, n_x) of x̄_t it returns ``(a (k,
    n_x), b (k,))`` with the position block in the first three columns, or None when nothing is
    within reach (at t = 0 only the obstacles at the start are checked).
    """

    def __init__(
        self,
        sim: Simulator3,
        plan_reduced: Any,
        points_per_segment: int = 4,
        max_sigma: float = 3.5,
        per_obstacle: int = 1,
        sweep: bool = True,
    ):
        if not isinstance(sim, Simulator3):
            raise ValueError(f"sim: expected a Simulator3, got {type(sim).__name__}")  # noqa: TRY004
        reduced, max_sigma = checked_geometry_options(plan_reduced, 7, points_per_segment, max_sigma)
        self.per_obstacle = integer("per_obstacle", per_obstacle, minimum=1)
        if not isinstance(sweep, (bool, np.bool_)):
            raise ValueError(f"sweep: expected True or False, got {sweep!r}")
        self.sweep = bool(sweep)
        self.sim = sim
        self.path = reduced[:, :3].copy()
        self.points_per_segment = int(points_per_segment)
        self.max_sigma = max_sigma
        # Each surface as its triangles' corners, and a bounding sphere per triangle for culling.
        self._obstacles = [_Triangles(v, f) for v, f in sim.surfaces()[:-1]]
        self._boundary = _Triangles(sim.nodes, boundary_faces(sim.tetrahedra, sim.nodes))

    @property
    def n_stages(self) -> int:
        return self.path.shape[0] - 1

    def __call__(
        self, t: int, mean: NDArray[np.float64], cov: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        mean = np.asarray(mean, dtype=np.float64)
        found = self.half_spaces(t, mean, cov)
        return _rows([(a, b) for a, b, _, _ in found], mean.shape[0])

    def half_spaces(
        self, t: int, mean: NDArray[np.float64], cov: NDArray[np.float64]
    ) -> list[tuple[NDArray[np.float64], float, float, int]]:
        """The half-spaces of stage t as (a (3,), b, fraction, source): a·x̄_P <= b on the tip's
        position deviation, at the point a fraction along the cut (1: the stage's end; 0 at t = 0,
        the start), from obstacle ``source`` (−1: the tissue boundary). What ``self(t, mean, cov)``
        returns as rows, with where each comes from (the refinement moves each point with the cut)."""
        integer("t", t, minimum=0, maximum=self.n_stages)
        mean = np.asarray(mean, dtype=np.float64)
        cov = np.asarray(cov, dtype=np.float64)
        if mean.ndim != 1 or mean.shape[0] < 3 or cov.shape != (mean.shape[0], mean.shape[0]):
            raise ValueError(
                f"mean, cov: expected shapes (n_x,), (n_x, n_x) with n_x >= 3, got {mean.shape}, {cov.shape}"
            )
        sigma = 0.5 * (cov[:3, :3] + cov[:3, :3].T)
        try:
            chol = np.asarray(np.linalg.cholesky(sigma), dtype=np.float64)
        except np.linalg.LinAlgError:
            if t == 0:  # a start without spread: the planner refuses an entry inside an obstacle
                return []
            raise ValueError(f"cov: the tip-position block of stage {t} is not positive definite") from None
        reach = self.max_sigma * math.sqrt(float(np.linalg.eigvalsh(sigma)[-1]))
        n = self.points_per_segment
        if t == 0:
            # The start itself: its spread can put it inside an obstacle next to the entry, and the
            # first cut, which begins there, collides (no stage before it checks the point).
            points = self.path[:1] + mean[:3]
            fractions = np.zeros(1)
        else:
            start, end = self.path[t - 1], self.path[t]
            fractions = np.arange(1, n + 1) / n
            points = start + np.outer(fractions, end - start) + mean[:3]
        _, inside_obstacle, _ = self.sim.regions_at(points)
        rows: list[tuple[NDArray[np.float64], float, float, int]] = []
        # The swept part of the cut, from the tip back to 1/n of it (the first 1/n is the previous
        # stage's: swept from 0 it would count that stage's contact again).
        back = None if t == 0 or not self.sweep else -(1.0 - 1.0 / n) * (self.path[t] - self.path[t - 1])
        start_inside: NDArray[np.bool_] | None = None
        for j, obstacle in enumerate(self._obstacles):
            swept = None
            if back is not None and not inside_obstacle[:, j].any():
                swept = obstacle.swept_half_spaces(points[-1], back, chol, reach, self.per_obstacle)
            if swept is not None:
                found = [((d, normal), 1.0 - lam * (1.0 - 1.0 / n)) for d, normal, lam in swept]
            else:  # the points rule: at t = 0, without the sweep, or where the mean's cut touches it
                found = self._points_rule(obstacle, points, fractions, inside_obstacle[:, j], chol, reach)
            if t == 0 and found:
                if start_inside is None:
                    start_inside = self.sim.regions_at(points[0] + _QMC_NORMALS @ chol.T)[1]
                found = _with_start_mass(found, start_inside[:, j])
            rows.extend(
                (*_deviation_row(h, chol, mean), fraction, j)
                for h, fraction in found
                if h[0] <= self.max_sigma
            )
        if t == 0:  # the entry is on the tissue's boundary: the simulator checks only new tips for exits
            return rows
        in_tissue = bool(self.sim.regions_at(points[-1:])[0][0])
        # The boundary bounds the tissue from the inside: its safe side is the tip's side when inside.
        wall = self._boundary.half_space(points[-1], chol, reach, not in_tissue)
        if wall is not None and wall[0] <= self.max_sigma:
            rows.append((*_deviation_row(wall, chol, mean), 1.0, -1))
        return rows

    def _points_rule(
        self,
        obstacle: _Triangles,
        points: NDArray[np.float64],
        fractions: NDArray[np.float64],
        inside: NDArray[np.bool_],
        chol: NDArray[np.float64],
        reach: float,
    ) -> list[tuple[tuple[float, NDArray[np.float64]], float]]:
        """The obstacle's half-spaces at the point of ``points`` where they constrain most, each with
        that point's fraction along the cut."""
        best: list[tuple[float, NDArray[np.float64]]] = []
        at = 0
        for k, p in enumerate(points):
            here = obstacle.half_spaces(p, chol, reach, bool(inside[k]), self.per_obstacle)
            if here and (not best or here[0][0] < best[0][0]):
                best, at = here, k
        return [(h, float(fractions[at])) for h in best]


def _with_start_mass(
    found: list[tuple[tuple[float, NDArray[np.float64]], float]], hit: NDArray[np.bool_]
) -> list[tuple[tuple[float, NDArray[np.float64]], float]]:
    """The start's half-space of an obstacle with the start's mass inside it, exactly (``hit``: which
    quasi-Monte-Carlo starts the simulator finds inside): one tangent half-space misjudges a
    branching surface beside the entry (a lung's bronchial tree: 0.374 for 0.425 of starts inside).
    The row keeps its normal and takes the offset whose Gaussian mass is the share outside; none
    inside leaves it as it is (below the rule's resolution)."""
    if not hit.any():
        return found
    free = min(max(1.0 - float(hit.mean()), 0.5 / len(hit)), 1.0 - 0.5 / len(hit))
    return [((float(ndtri(free)), found[0][0][1]), 0.0)]


def _rows(
    rows: list[tuple[NDArray[np.float64], float]], n_x: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """The half-spaces a x̄ <= b of ``rows`` on the position block of x̄ (n_x,), None without any."""
    if not rows:
        return None
    a = np.zeros((len(rows), n_x))
    a[:, :3] = np.array([r[0] for r in rows])
    return a, np.array([r[1] for r in rows])


def _deviation_row(
    found: tuple[float, NDArray[np.float64]], chol: NDArray[np.float64], mean: NDArray[np.float64]
) -> tuple[NDArray[np.float64], float]:
    """The half-space n·w <= d in the whitened frame w = L⁻¹(x̄_P − mean) as a row a·x̄_P <= b."""
    d, normal = found
    a = np.asarray(np.linalg.solve(chol.T, normal), dtype=np.float64)
    return a, float(d + a @ mean[:3])


class _Triangles:
    """A surface's triangles as corner arrays, with per-triangle bounding spheres for culling."""

    def __init__(self, vertices: Any, faces: Any) -> None:
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        self.a, self.b, self.c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        self.center = (self.a + self.b + self.c) / 3.0
        self.radius = np.sqrt(
            np.max([((q - self.center) ** 2).sum(axis=1) for q in (self.a, self.b, self.c)], axis=0)
        )

    def half_space(
        self, p: NDArray[np.float64], chol: NDArray[np.float64], reach: float, inside: bool
    ) -> tuple[float, NDArray[np.float64]] | None:
        """(signed standard deviations d, unit normal n) of the half-space n·w <= d tangent to the
        surface's Mahalanobis-nearest point to p in the whitened frame w = L⁻¹(q − p); d < 0 when p is
        on the wrong side (``inside``). None when no triangle is within ``reach`` mm."""
        found = self.half_spaces(p, chol, reach, inside, 1)
        return found[0] if found else None

    def half_spaces(
        self, p: NDArray[np.float64], chol: NDArray[np.float64], reach: float, inside: bool, count: int
    ) -> list[tuple[float, NDArray[np.float64]]]:
        """Up to ``count`` half-spaces of :meth:`half_space`'s form, nearest first: the first at the
        Mahalanobis-nearest point, each next one at the nearest point of the triangles still on the
        safe side of every half-space so far (by more than :data:`COVERED_SIGMA`), so that the
        branches of a non-convex surface (a bronchial or vascular tree) each bound the tip; a convex
        surface lies wholly beyond its first and gives one. Inside (d < 0): the first alone."""
        near = np.linalg.norm(self.center - p, axis=1) - self.radius <= reach
        if not near.any():
            return []
        q = closest_points_on_triangles(np.zeros(3), *self._whitened(p, chol, near))
        dist = np.sqrt((q * q).sum(axis=1))
        if inside:
            return [(-d, -normal) for d, normal, _ in _nearest_first(q, dist, 1)]
        return [(d, normal) for d, normal, _ in _nearest_first(q, dist, count)]

    def _whitened(
        self, p: NDArray[np.float64], chol: NDArray[np.float64], near: NDArray[np.bool_]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The ``near`` triangles' corners in the whitened frame w = L⁻¹(q − p)."""
        return tuple(  # type: ignore[return-value]
            np.linalg.solve(chol, (corner[near] - p).T).T for corner in (self.a, self.b, self.c)
        )

    def swept_half_spaces(
        self,
        p: NDArray[np.float64],
        back: NDArray[np.float64],
        chol: NDArray[np.float64],
        reach: float,
        count: int,
    ) -> list[tuple[float, NDArray[np.float64], float]] | None:
        """Up to ``count`` half-spaces n·w <= d of the surface swept along the segment from p to
        p + ``back`` (the cut behind the tip, rigidly shifted with it): a tip deviation w makes that
        segment touch the surface exactly when it lies in the swept surface, whose nearest point to
        p is y − x for the Mahalanobis-closest pair of segment point x and surface point y. Each as
        (d, n, λ) with x = p + λ back; chosen as :meth:`half_spaces` chooses. None when the segment
        touches the surface (no tangent: the caller falls back to the points rule)."""
        ax = np.asarray(back, dtype=np.float64)
        length2 = float(ax @ ax)
        rel = self.center - p
        lam = np.clip(rel @ ax / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(rel))
        near = np.linalg.norm(rel - lam[:, None] * ax, axis=1) - self.radius <= reach
        if not near.any():
            return []
        end = np.asarray(np.linalg.solve(chol, ax), dtype=np.float64)
        x, y, frac = closest_pairs_segment_triangles(np.zeros(3), end, *self._whitened(p, chol, near))
        z = y - x
        dist = np.sqrt((z * z).sum(axis=1))
        if dist.min() == 0.0:
            return None
        return [(d, normal, float(frac[i])) for d, normal, i in _nearest_first(z, dist, count)]


def _nearest_first(
    z: NDArray[np.float64], dist: NDArray[np.float64], count: int
) -> list[tuple[float, NDArray[np.float64], int]]:
    """Up to ``count`` (d, unit normal, index) of the whitened points ``z`` (their norms ``dist``),
    nearest first, each next one the nearest still on the safe side of every half-space n·w <= d so
    far by more than :data:`COVERED_SIGMA`; none from a point at the mean."""
    out: list[tuple[float, NDArray[np.float64], int]] = []
    open_ = np.ones(len(z), dtype=bool)
    while len(out) < count and open_.any():
        i = int(np.argmin(np.where(open_, dist, np.inf)))
        d = float(dist[i])
        if d == 0.0:
            break
        normal = z[i] / d
        out.append((d, normal, i))
        open_ &= z @ normal < d - COVERED_SIGMA
    return out


def target_mass3(sim: Simulator3, x_final_nominal: Any) -> TargetMass:
    """``mass(mean, cov)``: Gaussian mass of the final tip N(x*_T[:3] + mean[:3], cov[:3, :3]) in the
    simulator's target (a sphere exactly, a surface by the quasi-Monte-Carlo rule; module docs); for
    a zero covariance 1 or 0, whether the point is inside."""
    if not isinstance(sim, Simulator3):
        raise ValueError(f"sim: expected a Simulator3, got {type(sim).__name__}")  # noqa: TRY004
    x = np.asarray(x_final_nominal, dtype=np.float64)
    if x.ndim != 1 or x.shape[0] < 3 or not np.isfinite(x[:3]).all():
        raise ValueError(f"x_final_nominal: expected a finite state (n,) with n >= 3, got shape {x.shape}")
    p_nominal = x[:3].copy()
    sphere = sim.target_sphere
    normals = None if sphere is not None else _QMC_NORMALS

    def mass(mean: NDArray[np.float64], cov: NDArray[np.float64]) -> float:
        mu = p_nominal + np.asarray(mean, dtype=np.float64)[:3]
        sigma = np.asarray(cov, dtype=np.float64)[:3, :3]
        if not np.any(sigma):  # a point: the linear loop's success rule asks whether it is inside
            if sphere is not None:
                return float(np.linalg.norm(mu - np.asarray(sphere[0])) <= sphere[1])
            return float(sim.regions_at(mu[None, :])[2][0])
        if sphere is not None:
            return gaussian_mass_in_ball(mu, sigma, sphere[0], sphere[1])
        assert normals is not None
        try:
            chol = np.linalg.cholesky(0.5 * (sigma + sigma.T))
        except np.linalg.LinAlgError:
            raise ValueError("cov: the final tip-position block is not positive definite") from None
        return float(np.mean(sim.regions_at(mu + normals @ chol.T)[2]))

    return mass


def _qmc_normals(n: int) -> NDArray[np.float64]:
    """n standard normal points (n, 3) of a scrambled Sobol sequence with a fixed seed."""
    u = qmc.Sobol(d=3, scramble=True, seed=20121).random(n)
    return ndtri(np.clip(u, 1e-12, 1.0 - 1e-12))


#: The quasi-Monte-Carlo normals of a surface target's mass and of the start's mass inside an
#: obstacle (stage 0), made once.
_QMC_NORMALS = _qmc_normals(TARGET_QMC_POINTS)
_QMC_NORMALS.setflags(write=False)


def gaussian_mass_in_ball(mean: Any, cov: Any, center: Any, radius: float) -> float:
    """P(‖p − center‖ <= radius) for p ~ N(mean (3,), cov (3, 3)).

    In the eigenframe of cov the ball stays a ball and the coordinates are independent: with the
    first axis that of the largest variance s₁²,

        P = ∫ φ((x − ν₁)/s₁)/s₁ · D(√(r² − x²)) dx,

    D(h) the mass of the other two coordinates' Gaussian in the disc of radius h
    (:func:`~needle_py.estimation.constraints.gaussian_mass_in_disc`, itself one quadrature to 1e-12).
    x = r sin u removes the square-root end points and the range is cut to ν₁ ± 12 s₁; adaptive
    quadrature (scipy.integrate.quad) to 1e-10. A zero variance is allowed.
    """
    mu = float_array("mean", mean, (3,))
    sigma = float_array("cov", cov, (3, 3))
    c = float_array("center", center, (3,))
    r = real_number("radius", radius)
    if r <= 0:
        raise ValueError(f"radius: must be > 0 (got {r:g})")
    lam, vecs = np.linalg.eigh(0.5 * (sigma + sigma.T))
    if lam[-1] <= 0 or lam[0] < -1e-9 * lam[-1]:
        raise ValueError("cov: not positive semi-definite with a positive variance")
    lam = np.maximum(lam[::-1], 0.0)  # the largest first
    nu = vecs[:, ::-1].T @ (mu - c)
    s1 = math.sqrt(float(lam[0]))
    rest = np.diag(lam[1:])
    if lam[1] <= 1e-24 * lam[0]:  # all mass on a line
        return float(ndtr((r - nu[0]) / s1) - ndtr((-r - nu[0]) / s1)) if nu[1:] @ nu[1:] <= r * r else 0.0
    lo = math.asin(max(-1.0, min(1.0, (nu[0] - _TAIL_SIGMAS * s1) / r)))
    hi = math.asin(max(-1.0, min(1.0, (nu[0] + _TAIL_SIGMAS * s1) / r)))
    if hi <= lo:
        return 0.0
    norm = 1.0 / (s1 * math.sqrt(2.0 * math.pi))

    def integrand(u: float) -> float:
        x, h = r * math.sin(u), r * math.cos(u)
        if h <= 0.0:
            return 0.0
        return (
            norm
            * math.exp(-0.5 * ((x - nu[0]) / s1) ** 2)
            * gaussian_mass_in_disc(nu[1:], rest, (0.0, 0.0), h)
            * h
        )

    points = [u for u in (math.asin(max(-1.0, min(1.0, nu[0] / r))),) if lo < u < hi]
    value, _ = quad(integrand, lo, hi, epsabs=_QUAD_EPSABS, epsrel=1e-10, limit=200, points=points or None)
    return min(1.0, max(0.0, value))
