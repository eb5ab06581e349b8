"""Obstacle constraints and target mass of the success probability (model §7): local
convexification against hand-checkable geometry and brute force, segment coverage, the target
mass against closed forms and Monte Carlo, and the whole estimate against a Monte Carlo of the
same linear system with exact segment–polygon collision checks."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.path import Path

from mc_cases import _segments_hit_convex
from needle_py._core import ObstacleGeometry
from needle_py.estimation.constraints import (
    NeedleConstraints,
    gaussian_mass_in_disc,
    gaussian_mass_in_polygon,
    needle_success_probability,
    target_mass,
)
from needle_py.estimation.probability import LinearGaussianLoop
from needle_py.tissue.scene import Scene
from stats import Z_TEST, assert_rate_agrees, detectable_rate_difference


def square(x0: float, y0: float, w: float, h: float | None = None) -> np.ndarray:
    h = w if h is None else h
    return np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]], dtype=float)


TISSUE = square(-20.0, -20.0, 40.0)


# --- (a) convexification -------------------------------------------------------------------------


def test_isotropic_gaussian_gets_the_nearest_face_of_a_square():
    g = ObstacleGeometry([square(2.0, -1.0, 2.0)], TISSUE)
    a, b, source, sigmas, _ = g.convexify(np.zeros(2), 0.64 * np.eye(2))
    assert source.tolist() == [0]
    np.testing.assert_allclose(a[0], [1.0, 0.0], atol=1e-12)
    assert b[0] == pytest.approx(2.0, abs=1e-12)
    assert sigmas[0] == pytest.approx(2.5, abs=1e-12)  # 2 mm at σ = 0.8 mm


def _whitened_boundary(
    poly: np.ndarray, mean: np.ndarray, L: np.ndarray, per_edge: int = 20_000
) -> np.ndarray:
    s = np.linspace(0.0, 1.0, per_edge, endpoint=False)[:, None]
    pts = np.concatenate([p + s * (q - p) for p, q in zip(poly, np.roll(poly, -1, axis=0), strict=True)])
    return np.linalg.solve(L, (pts - mean).T).T


def _brute_force_closest(z: np.ndarray) -> np.ndarray:
    """The sample of z (m, 2) closest to the origin, refined on the dense chord around it."""
    k = int(np.argmin(np.hypot(*z.T)))
    s = np.linspace(0.0, 1.0, 20_001)[:, None]
    fine = np.concatenate([z[k - 1] + s * (z[k] - z[k - 1]), z[k] + s * (z[(k + 1) % len(z)] - z[k])])
    return fine[np.argmin(np.hypot(*fine.T))]


@pytest.mark.parametrize(
    "cov",
    [np.array([[2.0, 0.9], [0.9, 0.6]]), np.array([[0.3, -0.25], [-0.25, 1.5]])],
)
def test_anisotropic_normal_matches_brute_force_closest_point_in_the_whitened_frame(cov):
    poly = np.array([[2.0, 0.5], [4.0, 1.0], [3.5, 3.0], [1.5, 2.5]])
    mean = np.array([0.2, -0.1])
    g = ObstacleGeometry([poly], TISSUE)
    a, b, source, sigmas, _ = g.convexify(mean, cov, max_sigma=10.0)
    assert source[0] == 0
    L = np.linalg.cholesky(cov)
    z = _whitened_boundary(poly, mean, L)
    z0 = _brute_force_closest(z)
    r = np.hypot(*z0)
    n_white = z0 / r
    expect = np.linalg.solve(L.T, n_white)  # a ∝ L⁻ᵀ n
    expect /= np.linalg.norm(expect)
    np.testing.assert_allclose(a[0], expect, atol=1e-6)
    assert sigmas[0] == pytest.approx(r, abs=1e-6)
    # The half-plane passes through the closest point and its α is the whitened distance.
    closest = mean + L @ z0
    assert a[0] @ closest == pytest.approx(b[0], abs=1e-6)
    assert (b[0] - a[0] @ mean) / np.sqrt(a[0] @ cov @ a[0]) == pytest.approx(sigmas[0], rel=1e-10)
    # Every boundary sample is on the excluded side of it (a convex obstacle).
    pts = mean + z @ L.T
    assert (pts @ a[0] >= b[0] - 1e-9).all()


def test_obstacle_beyond_max_sigma_gives_no_constraint():
    g = ObstacleGeometry([square(4.0, -1.0, 2.0)], None)  # 4σ away
    assert g.convexify(np.zeros(2), np.eye(2), max_sigma=3.5)[0].shape == (0, 2)
    assert g.convexify(np.zeros(2), np.eye(2), max_sigma=4.5)[2].tolist() == [0]


def test_tissue_boundary_gives_a_constraint_that_keeps_the_inside():
    g = ObstacleGeometry([], square(0.0, 0.0, 10.0))
    a, b, source, sigmas, _ = g.convexify(np.array([9.0, 5.0]), np.eye(2))
    assert source.tolist() == [-1]
    np.testing.assert_allclose(a[0], [1.0, 0.0], atol=1e-12)
    assert b[0] == pytest.approx(10.0) and sigmas[0] == pytest.approx(1.0)
    # A mean outside the tissue: same half-plane, negative α.
    a, b, source, sigmas, _ = g.convexify(np.array([10.5, 5.0]), np.eye(2))
    np.testing.assert_allclose(a[0], [1.0, 0.0], atol=1e-12)
    assert b[0] == pytest.approx(10.0) and sigmas[0] == pytest.approx(-0.5)
    assert g.convexify(np.array([5.0, 5.0]), np.eye(2))[1].size == 0


def test_mean_inside_an_obstacle_is_pushed_out_through_the_nearest_face():
    g = ObstacleGeometry([square(-1.0, -0.3, 3.0, 2.0)], None)
    a, b, source, sigmas, _ = g.convexify(np.zeros(2), np.eye(2))
    np.testing.assert_allclose(a[0], [0.0, 1.0], atol=1e-12)  # exclude y > −0.3
    assert b[0] == pytest.approx(-0.3) and sigmas[0] == pytest.approx(-0.3)
    assert source[0] == 0


def test_obstacle_hidden_behind_another_half_plane_is_pruned():
    front, hidden = square(2.0, -1.0, 1.0, 2.0), square(4.0, -0.5, 1.0)
    both = ObstacleGeometry([front, hidden], None)
    assert both.convexify(np.zeros(2), np.eye(2), max_sigma=6.0)[2].tolist() == [0]
    alone = ObstacleGeometry([hidden], None)
    assert alone.convexify(np.zeros(2), np.eye(2), max_sigma=6.0)[2].tolist() == [0]  # within reach alone
    # Beside it, not behind it: both constrain.
    side = ObstacleGeometry([front, square(-0.5, 2.5, 1.0)], None)
    assert sorted(side.convexify(np.zeros(2), np.eye(2))[2].tolist()) == [0, 1]


def test_bad_covariance_is_a_value_error():
    g = ObstacleGeometry([square(2.0, -1.0, 2.0)], None)
    with pytest.raises(ValueError, match="cov"):
        g.convexify(np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="obstacles\\[0\\]"):
        ObstacleGeometry([np.zeros((2, 2))], None)


# --- (b) segment coverage ------------------------------------------------------------------------


def test_obstacle_grazed_mid_cut_is_constrained_though_the_end_point_is_clear():
    # A box above x ∈ [4, 6] of the cut y = 0 from x = 0 to 10, 0.5 mm from it.
    g = ObstacleGeometry([square(4.0, 0.5, 2.0, 1.5)], None)
    start, end, cov = np.zeros(2), np.array([10.0, 0.0]), 0.25 * np.eye(2)
    assert g.segment_constraints(start, end, np.zeros(2), cov, 1, sweep=False)[1].size == 0  # end point only
    points = g.segment_constraints(start, end, np.zeros(2), cov, 4, sweep=False)
    swept = g.segment_constraints(start, end, np.zeros(2), cov)
    assert points[2].tolist() == swept[2].tolist() == [0]
    assert points[4][0] == pytest.approx(0.5)  # the point at s = 1/2
    assert 0.4 - 1e-12 <= swept[4][0] <= 0.6 + 1e-12  # where the cut passes the box
    for a, b, _, _, _ in (points, swept):
        np.testing.assert_allclose(a[0], [0.0, 1.0], atol=1e-12)
        assert b[0] == pytest.approx(0.5)  # ȳ ≤ 0.5 on the deviation
    # Shifted by the deviation mean: α = (0.5 − 0.2)/0.5.
    for sweep in (False, True):
        a, b, _, sigmas, _ = g.segment_constraints(start, end, np.array([0.0, 0.2]), cov, 4, sweep=sweep)
        assert sigmas[0] == pytest.approx(0.6) and b[0] == pytest.approx(0.5)


def test_a_constraint_found_mid_cut_is_transferred_to_the_stage_deviation():
    # An oblique face: the half-plane at p*_k, translated to the end, has the same α under x̄.
    g = ObstacleGeometry([np.array([[4.0, 1.0], [6.0, 0.6], [6.0, 3.0]])], None)
    cov, m = np.array([[0.5, 0.1], [0.1, 0.3]]), np.array([0.1, -0.05])
    start, end = np.zeros(2), np.array([10.0, 0.0])
    a, b, source, sigmas, fraction = g.segment_constraints(start, end, m, cov, 4, sweep=False)
    assert source.tolist() == [0] and fraction[0] < 1.0
    p_k = start + fraction[0] * (end - start)
    a_abs, b_abs, *_ = g.convexify(p_k + m, cov)
    np.testing.assert_allclose(a[0], a_abs[0], atol=1e-12)
    assert b[0] == pytest.approx(b_abs[0] - a_abs[0] @ p_k)
    assert sigmas[0] == pytest.approx((b[0] - a[0] @ m) / np.sqrt(a[0] @ cov @ a[0]))


# --- (c) target mass -----------------------------------------------------------------------------


@pytest.mark.parametrize("sigma,r", [(0.5, 1.0), (2.0, 0.7), (0.05, 1.3)])
def test_disc_mass_of_a_centred_isotropic_gaussian_is_the_rayleigh_cdf(sigma, r):
    exact = 1.0 - np.exp(-(r**2) / (2.0 * sigma**2))
    c = np.array([3.0, -1.0])
    assert gaussian_mass_in_disc(c, sigma**2 * np.eye(2), c, r) == pytest.approx(exact, abs=1e-9)


def test_target_masses_agree_with_monte_carlo():
    """Disc and (non-convex) polygon masses against 10^6 samples: the exact mass within Z_TEST
    standard errors of the hit rate (stats.assert_rate_agrees, no allowance: the same quantity);
    a mass 0.23 points off (stats.detectable_rate_difference at p = 0.5) fails with 90% power."""
    rng = np.random.default_rng(1)
    mu, cov = np.array([0.7, -0.4]), np.array([[0.8, 0.3], [0.3, 0.25]])
    x = rng.multivariate_normal(mu, cov, 10**6)
    center, r = np.array([0.2, 0.1]), 1.1
    poly = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [1.0, 0.5], [0.0, 2.0]])  # not convex
    for mass, hits in (
        (gaussian_mass_in_disc(mu, cov, center, r), np.hypot(*(x - center).T) <= r),
        (gaussian_mass_in_polygon(mu, cov, poly), Path(poly).contains_points(x)),
        (gaussian_mass_in_polygon(mu, cov, poly[::-1]), Path(poly).contains_points(x)),
    ):
        assert detectable_rate_difference(0.5, len(x)) <= 0.0023
        assert_rate_agrees(mass, int(hits.sum()), len(x), what="target mass")


def test_polygon_mass_of_a_quadrant_and_of_a_huge_square():
    assert gaussian_mass_in_polygon(np.zeros(2), np.eye(2), square(0.0, 0.0, 50.0)) == pytest.approx(
        0.25, abs=1e-12
    )
    assert gaussian_mass_in_polygon(np.zeros(2), np.eye(2), square(-50.0, -50.0, 100.0)) == pytest.approx(
        1.0, abs=1e-12
    )


def test_target_mass_is_taken_around_the_nominal_final_tip():
    scene, plan, *_ = toy_system(square(34.0, 40.6, 2.0, 3.4))
    mass = target_mass(scene, plan[-1])
    sigma = 0.5
    cov = np.diag([sigma**2, sigma**2, 9.0, 9.0])
    expect = 1.0 - np.exp(-(scene.target.radius**2) / (2 * sigma**2))
    assert mass(np.zeros(4), cov) == pytest.approx(expect, abs=1e-9)
    assert mass(np.array([10.0, 0, 0, 0]), cov) < 1e-12


# --- (d) the whole estimate against Monte Carlo --------------------------------------------------


def toy_system(
    obstacle: np.ndarray,
    T: int = 7,
    v: float = 10.0,
    sw: float = 0.6,
    sv: float = 0.5,
    p0: float = 0.3,
    gain: float = 0.5,
    radius: float = 1.5,
):
    """A point moving at v mm per stage along +x from the entry (0, 40), past one obstacle, with an
    LQG-like closed loop on its position deviation: x̄_t = x̄_{t−1} − gain x̂_{t−1} + w_t,
    z_t = x̄_t + v_t, x̂ a Kalman filter; the joint ŷ = (x̄, x̂) gives F_t, G_t (model §6)."""
    scene = Scene.from_dict(
        {
            "name": "toy",
            "tissue": {
                "polygon": [[0, 0], [100, 0], [100, 80], [0, 80]],
                "element_size": 2.0,
                "fixed_edges": [1],
                "youngs_modulus": 0.04,
                "poisson_ratio": 0.45,
            },
            "needle": {
                "entry": [0, 40],
                "heading": 0.0,
                "max_curvature": 0.02,
                "insertion_min": 1.0,
                "insertion_max": 10.0,
                "friction": 0.0,
                "cutting_force": 0.0,
                "kernel_radius": 2.0,
            },
            "obstacles": [{"name": "box", "polygon": obstacle.tolist()}],
            "target": {"center": [v * T, 40.0], "radius": radius},
        }
    )
    t = np.arange(T + 1)
    plan = np.column_stack([v * t, np.full(T + 1, 40.0), np.zeros(T + 1), v * t])
    Id, Z = np.eye(2), np.zeros((2, 2))
    M, Nv, P = sw**2 * Id, sv**2 * Id, p0**2 * Id
    F, G = [], []
    for _ in range(T):
        Pp = P + M
        K = Pp @ np.linalg.inv(Pp + Nv)
        P = (Id - K) @ Pp
        F.append(np.block([[Id, -gain * Id], [K, (1 - gain) * Id - K]]))
        G.append(np.block([[Id, Z], [K, K]]))
    Q = np.block([[M, Z], [Z, Nv]])
    R0 = np.block([[p0**2 * Id, Z], [Z, Z]])
    return scene, plan, np.array(F), np.array(G), Q, R0


def _segments_hit_box(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Exact: does each segment a_i → b_i meet the closed box [lo, hi] (Liang–Barsky clipping)?"""
    d = b - a
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    ok = np.ones(len(a), dtype=bool)
    for k in range(2):
        for p, q in ((-d[:, k], a[:, k] - lo[k]), (d[:, k], hi[k] - a[:, k])):
            parallel = p == 0
            ok &= ~(parallel & (q < 0))
            with np.errstate(divide="ignore", invalid="ignore"):
                r = q / p
            t0 = np.where(~parallel & (p < 0), np.maximum(t0, r), t0)
            t1 = np.where(~parallel & (p > 0), np.minimum(t1, r), t1)
    return ok & (t0 <= t1)


def _monte_carlo(scene, plan, F, G, Q, R0, n, seed=0, convex=False):
    """The toy's success rate sampled n times, its obstacle a box (or, ``convex``, any convex
    polygon) tested on every cut."""
    rng = np.random.default_rng(seed)
    box = scene.obstacles[0].polygon
    lo, hi = box.min(axis=0), box.max(axis=0)

    def hit(a, b):
        return _segments_hit_convex(a, b, box) if convex else _segments_hit_box(a, b, lo, hi)

    tissue_lo, tissue_hi = scene.tissue.polygon.min(axis=0), scene.tissue.polygon.max(axis=0)
    y = np.zeros((n, R0.shape[0]))
    y[:, :2] = rng.multivariate_normal(np.zeros(2), R0[:2, :2], n)
    Lq = np.linalg.cholesky(Q)
    ok = np.ones(n, dtype=bool)
    prev = plan[0, :2] + y[:, :2]
    for t in range(1, len(plan)):
        y = y @ F[t - 1].T + (rng.standard_normal((n, Q.shape[0])) @ Lq.T) @ G[t - 1].T
        p = plan[t, :2] + y[:, :2]
        ok &= ~hit(prev, p)  # collision anywhere on the cut
        ok &= ((p > tissue_lo) & (p < tissue_hi)).all(axis=1)  # exit: the tip outside the tissue
        prev = p
    ok &= scene.target.contains(prev)
    p = ok.mean()
    return p, np.sqrt(p * (1 - p) / n)


def test_needle_probability_agrees_with_monte_carlo_on_a_linear_toy_needle():
    # A box whose lower corner the cut from x = 30 to x = 40 passes 0.6 mm below (about 1σ), while
    # the stage tips stay 4+ mm from it.
    scene, plan, F, G, Q, R0 = toy_system(square(34.0, 40.6, 2.0, 3.4))
    mc, se = _monte_carlo(scene, plan, F, G, Q, R0, 10**5)
    swept = needle_success_probability(LinearGaussianLoop(F, G, Q, R0, n_x=2), NeedleConstraints(scene, plan))
    four = needle_success_probability(
        LinearGaussianLoop(F, G, Q, R0, n_x=2),
        NeedleConstraints(scene, plan, points_per_segment=4, sweep=False),
    )
    one = needle_success_probability(
        LinearGaussianLoop(F, G, Q, R0, n_x=2),
        NeedleConstraints(scene, plan, points_per_segment=1, sweep=False),
    )
    print(
        f"\nMonte Carlo {mc:.4f} ± {se:.4f}; truncated, swept {swept.probability:.4f}, 4 points "
        f"{four.probability:.4f}, 1 point {one.probability:.4f}"
    )
    # Each within a stated 2 points of the Monte Carlo + Z_TEST se (se ≈ 0.15 points at 10^5 runs:
    # an estimate 2.7 points off fails with 90% power), and closer than the one-point rule.
    for p in (swept, four):
        assert_rate_agrees(p.probability, round(mc * 10**5), 10**5, 0.02, what="needle toy estimate")
        assert abs(p.probability - mc) < abs(one.probability - mc)
    assert 0.3 < mc < 0.9  # the obstacle and the target both matter


def test_a_cut_passing_a_corner_between_the_points_is_covered_by_the_sweep():
    """A diamond whose lowest corner the cut from x = 30 to x = 40 passes 0.6 mm below (about 1σ),
    half-way between the points at s = 1/2 and 3/4. Each point sees the corner obliquely, so its
    half-plane is tilted and the points rule misses most of the collisions (measured 0.781 against
    Monte Carlo 0.656); the swept region's lowest edge is level and its half-plane excludes the
    diamond's sloping sides as well: at or below Monte Carlo, by 1.9 points."""
    h = 2.0
    diamond = np.array([[36.25, 40.6], [36.25 + h, 40.6 + h], [36.25, 40.6 + 2 * h], [36.25 - h, 40.6 + h]])
    scene, plan, F, G, Q, R0 = toy_system(diamond)
    mc, se = _monte_carlo(scene, plan, F, G, Q, R0, 10**5, convex=True)
    swept = needle_success_probability(
        LinearGaussianLoop(F, G, Q, R0, n_x=2), NeedleConstraints(scene, plan)
    ).probability
    points = needle_success_probability(
        LinearGaussianLoop(F, G, Q, R0, n_x=2), NeedleConstraints(scene, plan, sweep=False)
    ).probability
    print(f"\nMonte Carlo {mc:.4f} ± {se:.4f}; truncated, swept {swept:.4f}, points {points:.4f}")
    # docs/verification.md: "at most 3 points below a 10⁵-run Monte Carlo and not above it", each
    # side + Z_TEST se (se ≈ 0.15 points).
    assert -0.03 - Z_TEST * se <= swept - mc <= Z_TEST * se
    assert points - mc > 0.1


def test_needle_constraints_callable_shapes_and_stage_zero():
    scene, plan, *_ = toy_system(square(34.0, 40.6, 2.0, 3.4))
    c = NeedleConstraints(scene, plan)
    cov = np.diag([0.36, 0.36, 0.01, 0.01])
    assert c(0, np.zeros(4), cov) is None
    a, b = c(4, np.zeros(4), cov)
    assert a.shape == (1, 4) and b.shape == (1,) and (a[:, 2:] == 0).all()
    np.testing.assert_allclose(a[0, :2], [0.0, 1.0], atol=1e-12)
    assert b[0] == pytest.approx(0.6)
    assert c(1, np.zeros(4), cov) is None  # nothing within 3.5σ of the first cut
    with pytest.raises(ValueError, match="plan_reduced"):
        NeedleConstraints(scene, plan[:, :3])
    with pytest.raises(ValueError, match="sweep"):
        NeedleConstraints(scene, plan, sweep="yes")
    with pytest.raises(ValueError, match="t:"):
        c(8, np.zeros(4), cov)
