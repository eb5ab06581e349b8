"""Success probability of a linear-Gaussian closed loop (model §7): the truncated-Gaussian update
against scipy.stats.truncnorm, rejection sampling and a high-precision reference; the three
estimates against Monte-Carlo runs of the same linear systems; degenerate and bad input."""

from __future__ import annotations

from decimal import Decimal, getcontext

import numpy as np
import pytest
from scipy.stats import norm, truncnorm

from mc_cases import estimate_from_arrays
from needle_py.estimation.probability import LinearGaussianLoop, success_probability_linear, truncated_moments
from stats import rate_tolerance

METHODS = ("truncated", "boole", "lqgmp")
MC_RUNS = 100_000


# --- closed-loop toy systems ------------------------------------------------------------------


def lqg_joint(A, B, H, M, N, P0, C, D, T):
    """F (T, 2n, 2n), G (T, 2n, q), Q, R0 of LQR + Kalman on a time-invariant system, V = W = I
    (model §6: F = [[A, BL], [KHA, A + BL − KHA]], G = [[V, 0], [KHV, KW]], R0 = diag(P0, 0))."""
    n, m = A.shape[0], N.shape[0]
    S, gains = C.copy(), []
    for _ in range(T):
        L = -np.linalg.solve(B.T @ S @ B + D, B.T @ S @ A)
        S = C + A.T @ S @ A + A.T @ S @ B @ L
        gains.append(L)
    gains.reverse()
    P, F, G = P0.copy(), [], []
    for L in gains:
        Pm = A @ P @ A.T + M
        K = Pm @ H.T @ np.linalg.inv(H @ Pm @ H.T + N)
        P = (np.eye(n) - K @ H) @ Pm
        BL, KHA = B @ L, K @ H @ A
        F.append(np.block([[A, BL], [KHA, A + BL - KHA]]))
        G.append(np.block([[np.eye(n), np.zeros((n, m))], [K @ H, K]]))
    Q = np.zeros((n + m, n + m))
    Q[:n, :n], Q[n:, n:] = M, N
    R0 = np.zeros((2 * n, 2 * n))
    R0[:n, :n] = P0
    return np.array(F), np.array(G), Q, R0


def random_walk(n, m_var, n_var, T):
    """x_t = x_{t−1} + u + m, z = x + n in n dimensions, LQG-controlled."""
    eye = np.eye(n)
    return lqg_joint(eye, eye, eye, m_var * eye, n_var * eye, 0.02 * eye, eye, 0.1 * eye, T)


def double_integrator(T, dt=0.5):
    """Planar double integrator (x, vx, y, vy), acceleration input, position measured."""
    A1, B1 = np.array([[1.0, dt], [0.0, 1.0]]), np.array([[0.5 * dt * dt], [dt]])
    A, B = np.kron(np.eye(2), A1), np.kron(np.eye(2), B1)
    H = np.kron(np.eye(2), [[1.0, 0.0]])
    M, N = np.diag([0.002, 0.01, 0.002, 0.01]), 0.05 * np.eye(2)
    P0 = np.diag([0.02, 0.01, 0.02, 0.01])
    C, D = np.diag([1.0, 0.1, 1.0, 0.1]), 0.5 * np.eye(2)
    return lqg_joint(A, B, H, M, N, P0, C, D, T)


def monte_carlo(F, G, Q, R0, constraints, n_x, target=None, seed=0):
    """Success rate and 95% half-width of ŷ_t = F_t ŷ_{t−1} + G_t w_t simulated directly."""
    rng = np.random.default_rng(seed)
    N = R0.shape[0]
    e, U = np.linalg.eigh(R0)
    y = (rng.standard_normal((MC_RUNS, N)) * np.sqrt(np.clip(e, 0, None))) @ U.T
    e, U = np.linalg.eigh(Q)
    noise = np.sqrt(np.clip(e, 0, None))
    ok = np.ones(MC_RUNS, bool)
    for t, (a, b) in enumerate(constraints):
        if t:
            w = (rng.standard_normal((MC_RUNS, Q.shape[0])) * noise) @ U.T
            y = y @ F[t - 1].T + w @ G[t - 1].T
        if len(b):
            ok &= np.all(y[:, :n_x] @ np.asarray(a).T <= b, axis=1)
    if target is not None:
        ok &= target(y[:, :n_x])
    p = ok.mean()
    return p, 1.96 * np.sqrt(p * (1 - p) / MC_RUNS)


# README: "within 0.1–0.8 points of a 10⁵-run Monte Carlo on 1D, 2D and cluttered toy systems": the
# 0.8 points as the model allowance plus 3.29 standard errors of the 10⁵ runs (<= 0.16 points):
# about 1.3 points; an estimate 1.5 points off fails with 90% power.
TOY_CLAIM = 0.008
TARGET_CLAIM = 0.015


def toy_tolerance(p_mc: float) -> float:
    return rate_tolerance(p_mc, MC_RUNS, allowance=TOY_CLAIM)


def compare_with_monte_carlo(name, F, G, Q, R0, constraints, n_x, dof, **kw):
    """The three estimates and their errors against the Monte-Carlo rate, printed."""
    mc_target = kw.pop("mc_target", None)
    p_mc, half = monte_carlo(F, G, Q, R0, constraints, n_x, target=mc_target)
    err = {}
    for method in METHODS:
        loop = LinearGaussianLoop(F, G, Q, R0, n_x=n_x)
        res = success_probability_linear(loop, constraints, method=method, dof=dof, **kw)
        assert 0.0 <= res.probability <= 1.0
        err[method] = res.probability - p_mc
    print(
        f"\n{name}: MC {p_mc:.4f} [{p_mc - half:.4f}, {p_mc + half:.4f}]  "
        + "  ".join(f"{m} {p_mc + e:.4f} ({e:+.4f})" for m, e in err.items())
    )
    return p_mc, err


def half_planes(normal):
    """Both walls of a corridor |nᵀx| ≲ w: rows n and −n."""
    return np.array([normal, -np.asarray(normal)])


# --- the truncated-Gaussian update ------------------------------------------------------------


@pytest.mark.parametrize("alpha", np.linspace(-3.0, 5.0, 17))
def test_truncated_moments_match_scipy_truncnorm(alpha: float) -> None:
    mean, sd, b = 0.7, 1.9, 0.7 + alpha * 1.9
    res = success_probability_linear(
        LinearGaussianLoop(np.zeros((0, 1, 1)), np.zeros((0, 1, 1)), np.eye(1), [[sd**2]], y0=[mean], n_x=1),
        [([[1.0]], [b])],
    )
    ref = truncnorm(-np.inf, alpha, loc=mean, scale=sd)
    assert res.conditional_means[0, 0] == pytest.approx(ref.mean(), rel=1e-10, abs=1e-12)
    assert res.conditional_covs[0, 0, 0] == pytest.approx(ref.var(), rel=1e-9)
    assert res.probability == pytest.approx(norm.cdf(alpha), rel=1e-12)


@pytest.mark.parametrize("alpha", [-40.0, -20.0, -8.0, -5.0])
def test_truncated_moments_far_in_the_tail_match_a_high_precision_reference(alpha: float) -> None:
    # Laplace's continued fraction for the Mills ratio, 60 digits: an independent reference where
    # scipy's truncnorm itself loses digits (≈ 2e-7 relative at α = −40).
    getcontext().prec = 60
    beta, t = Decimal(-alpha), Decimal(0)
    for k in range(3000, 0, -1):
        t = Decimal(k) / (beta + t)
    lam_ref = beta + t
    var_ref = 1 + beta * lam_ref - lam_ref * lam_ref
    lam, w = truncated_moments(np.array([alpha]))
    assert lam[0] == pytest.approx(float(lam_ref), rel=1e-13)
    assert 1.0 - w[0] == pytest.approx(float(var_ref), rel=1e-9)


def test_one_half_plane_update_matches_rejection_sampling_and_closed_form() -> None:
    # A 4D joint (x̄, x̂) with n_x = 2; F swaps the blocks so that stage 1 reports the conditioned
    # x̂ part: the lifted update ã = [a; 0] must condition the estimate through the correlation.
    rng = np.random.default_rng(3)
    Lc = rng.standard_normal((4, 4))
    R0 = Lc @ Lc.T / 4 + 0.1 * np.eye(4)
    y0 = np.array([0.3, -0.2, 0.1, 0.4])
    a, b = np.array([0.8, -0.6]), 0.5
    swap = np.block([[np.zeros((2, 2)), np.eye(2)], [np.eye(2), np.zeros((2, 2))]])
    res = success_probability_linear(
        LinearGaussianLoop(swap[None], np.zeros((1, 4, 1)), np.eye(1), R0, y0=y0), [([a], [b]), None]
    )

    # Closed form: the joint is Gaussian given s = ãᵀŷ, so E[ŷ|s ≤ b] and Cov follow from the
    # truncated moments of s (scipy) by regression on s.
    at = np.r_[a, 0.0, 0.0]
    s_mean, s_var = at @ y0, at @ R0 @ at
    k = R0 @ at / s_var
    ts = truncnorm(-np.inf, (b - s_mean) / np.sqrt(s_var), loc=s_mean, scale=np.sqrt(s_var))
    mean_ref = y0 + k * (ts.mean() - s_mean)
    cov_ref = R0 - np.outer(k, k) * (s_var - ts.var())
    got_mean = np.r_[res.conditional_means[0], res.conditional_means[1]]
    got_cov = np.zeros((4, 4))
    got_cov[:2, :2], got_cov[2:, 2:] = res.conditional_covs[0], res.conditional_covs[1]
    np.testing.assert_allclose(got_mean, mean_ref, atol=1e-12)
    np.testing.assert_allclose(got_cov[:2, :2], cov_ref[:2, :2], atol=1e-12)
    np.testing.assert_allclose(got_cov[2:, 2:], cov_ref[2:, 2:], atol=1e-12)
    assert res.probability == pytest.approx(norm.cdf((b - s_mean) / np.sqrt(s_var)), rel=1e-12)

    # Rejection sampling, 1e6 draws: within 5 standard errors.
    x = rng.multivariate_normal(y0, R0, size=1_000_000)
    kept = x[x[:, :2] @ a <= b]
    n_kept = len(kept)
    assert n_kept / len(x) == pytest.approx(res.probability, abs=5 * np.sqrt(0.25 / len(x)))
    sample_cov = np.cov(kept.T)
    se_mean = np.sqrt(np.diag(sample_cov) / n_kept)
    assert np.all(np.abs(kept.mean(axis=0) - got_mean) < 5 * se_mean)
    sd = np.sqrt(np.diag(sample_cov))
    se_cov = 2 * np.outer(sd, sd) / np.sqrt(n_kept)  # generous for the fourth moments involved
    for blk in (slice(0, 2), slice(2, 4)):
        assert np.all(np.abs(sample_cov[blk, blk] - got_cov[blk, blk]) < 5 * se_cov[blk, blk])


# --- against Monte-Carlo on linear systems ----------------------------------------------------


def test_truncated_matches_monte_carlo_in_a_1d_corridor() -> None:
    T, b = 20, 0.6
    F, G, Q, R0 = random_walk(1, 0.04, 0.09, T)
    constraints = [(half_planes([1.0]), [b, b])] * (T + 1)
    p_mc, err = compare_with_monte_carlo("1D corridor", F, G, Q, R0, constraints, n_x=1, dof=1)
    assert 0.3 < p_mc < 0.9
    assert abs(err["truncated"]) <= toy_tolerance(p_mc)
    assert abs(err["truncated"]) < min(abs(err["boole"]), abs(err["lqgmp"]))


def test_truncated_matches_monte_carlo_in_a_2d_corridor() -> None:
    T, th = 30, 0.4
    F, G, Q, R0 = random_walk(2, 0.04, 0.09, T)
    constraints = [(half_planes([-np.sin(th), np.cos(th)]), [0.6, 0.7])] * (T + 1)
    p_mc, err = compare_with_monte_carlo("2D corridor", F, G, Q, R0, constraints, n_x=2, dof=2)
    assert 0.3 < p_mc < 0.9
    assert abs(err["truncated"]) <= toy_tolerance(p_mc)
    assert abs(err["truncated"]) < min(abs(err["boole"]), abs(err["lqgmp"]))


def cluttered_constraints(T, seed=11):
    """0–3 half-planes per stage on the position of a double integrator, directions and
    distances changing with t."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(T + 1):
        k = rng.integers(0, 4)
        ang = rng.uniform(0, 2 * np.pi, k)
        a = np.zeros((k, 4))
        a[:, 0], a[:, 2] = np.cos(ang), np.sin(ang)
        out.append((a, rng.uniform(0.6, 1.2, k)))
    return out


def test_truncated_matches_monte_carlo_among_changing_half_planes() -> None:
    T = 35
    F, G, Q, R0 = double_integrator(T)
    constraints = cluttered_constraints(T)
    p_mc, err = compare_with_monte_carlo("cluttered 2D", F, G, Q, R0, constraints, n_x=4, dof=2)
    assert 0.3 < p_mc < 0.9
    assert abs(err["truncated"]) <= toy_tolerance(p_mc)
    assert abs(err["truncated"]) < min(abs(err["boole"]), abs(err["lqgmp"]))


def test_truncated_stays_closest_in_a_long_tight_corridor_of_a_smooth_system() -> None:
    # A known weakness, measured rather than hidden: the truncated distribution is re-approximated
    # by a Gaussian whose tails are heavier than the truth, and a double integrator carries that
    # error along the corridor; over 35 tight stages the estimate is low by ≈ 6 points.
    T, th = 35, 0.3
    F, G, Q, R0 = double_integrator(T)
    constraints = [(half_planes([-np.sin(th), 0.0, np.cos(th), 0.0]), [0.6, 0.6])] * (T + 1)
    p_mc, err = compare_with_monte_carlo("long corridor, double integrator", F, G, Q, R0, constraints, 4, 2)
    assert 0.3 < p_mc < 0.9
    assert -0.10 < err["truncated"] < 0.0
    assert abs(err["truncated"]) < min(abs(err["boole"]), abs(err["lqgmp"]))


def test_target_mass_multiplies_the_estimate_and_matches_monte_carlo() -> None:
    T, b, c = 20, 0.6, 0.25
    F, G, Q, R0 = random_walk(1, 0.04, 0.09, T)
    constraints = [(half_planes([1.0]), [b, b])] * (T + 1)

    def mass(mean, cov):  # Gaussian mass of |x_T| ≤ c
        sd = np.sqrt(cov[0, 0])
        return norm.cdf((c - mean[0]) / sd) - norm.cdf((-c - mean[0]) / sd)

    with_target = success_probability_linear(LinearGaussianLoop(F, G, Q, R0, n_x=1), constraints, target=mass)
    without = success_probability_linear(LinearGaussianLoop(F, G, Q, R0, n_x=1), constraints)
    final = mass(without.conditional_means[T], without.conditional_covs[T])
    assert with_target.target_factor == pytest.approx(final, rel=1e-12)
    assert with_target.probability == pytest.approx(without.probability * final, rel=1e-12)
    p_mc, _ = monte_carlo(F, G, Q, R0, constraints, 1, target=lambda x: np.abs(x[:, 0]) <= c)
    # README: with a target the estimate is within 1.5 points (the Gaussian re-approximation of the
    # truncated final state before its target mass): the allowance, plus sampling.
    assert abs(with_target.probability - p_mc) <= rate_tolerance(p_mc, MC_RUNS, allowance=TARGET_CLAIM)


def test_callable_constraints_see_the_current_distribution_and_equal_the_list_form() -> None:
    T = 35
    F, G, Q, R0 = double_integrator(T)
    listed = cluttered_constraints(T)
    seen = []

    def build(t, mean, cov):
        seen.append((t, mean.shape, cov.shape))
        return listed[t]

    for method in METHODS:
        seen.clear()
        by_list = success_probability_linear(LinearGaussianLoop(F, G, Q, R0), listed, method=method)
        by_fn = success_probability_linear(LinearGaussianLoop(F, G, Q, R0), build, method=method)
        assert by_fn.probability == by_list.probability
        np.testing.assert_array_equal(by_fn.conditional_covs, by_list.conditional_covs)
        assert seen == [(t, (4,), (4, 4)) for t in range(T + 1)]


def test_35_stages_of_an_8d_joint_are_estimated_reproducibly_and_boole_is_below_the_rest() -> None:
    """The size of the needle's problem (T = 35, 2n = 8, k = 3 half-planes per stage): every method
    returns the same probability on a repeat and records its time; Boole's bound 1 − Σ P(violation)
    is a lower bound of the probability the truncated estimate approximates, so it is the smallest.
    (The time per estimate is a benchmark's business: benchmarks/estimate.py.)"""
    T = 35
    F, G, Q, R0 = double_integrator(T)
    n = np.array([-np.sin(0.3), 0.0, np.cos(0.3), 0.0])
    constraints = [(np.array([n, -n, [1.0, 0.0, 0.0, 0.0]]), np.array([0.6, 0.6, 0.8]))] * (T + 1)
    p = {}
    for method in METHODS:
        first = success_probability_linear(LinearGaussianLoop(F, G, Q, R0), constraints, method=method)
        again = success_probability_linear(LinearGaussianLoop(F, G, Q, R0), constraints, method=method)
        assert first.probability == again.probability and first.time_s > 0
        p[method] = first.probability
    assert p["boole"] <= p["truncated"]


# --- degenerate and bad input -----------------------------------------------------------------


def deterministic_line(T, offset):
    """1D x_t = x_{t−1} + 0.1 with no noise at all (R0 = 0, Q = 0); n_x = N = 1."""
    F = np.ones((T, 1, 1))
    G = np.zeros((T, 1, 1))
    return F, G, np.zeros((1, 1)), np.zeros((1, 1)), np.array([offset])


@pytest.mark.parametrize("method", METHODS)
def test_without_noise_the_probability_is_exactly_what_the_nominal_says(method: str) -> None:
    T = 5
    F, G, Q, R0, y0 = deterministic_line(T, 0.3)
    inside = [([[1.0], [-1.0]], [0.5, 0.5])] * (T + 1)
    assert (
        success_probability_linear(
            LinearGaussianLoop(F, G, Q, R0, y0=y0, n_x=1), inside, method=method
        ).probability
        == 1.0
    )
    outside = inside[:3] + [([[1.0]], [0.2])] + inside[4:]
    res = success_probability_linear(LinearGaussianLoop(F, G, Q, R0, y0=y0, n_x=1), outside, method=method)
    assert res.probability == 0.0
    assert res.stage_factors[3] == 0.0
    # On the boundary counts as inside (aᵀx ≤ b).
    edge = [([[1.0]], [0.3])] + [None] * T
    assert (
        success_probability_linear(
            LinearGaussianLoop(F, G, Q, R0, y0=y0, n_x=1), edge, method=method
        ).probability
        == 1.0
    )


@pytest.mark.parametrize("method", METHODS)
def test_no_variance_along_the_constraint_decides_by_the_nominal(method: str) -> None:
    # Variance only in x₂, constraint on x₁: the noisy direction must not leak into the decision.
    R0 = np.diag([0.0, 1.0, 0.0, 0.0])
    F, G = np.tile(np.eye(4), (2, 1, 1)), np.zeros((2, 4, 1))
    y0 = np.array([0.2, 0.0, 0.0, 0.0])
    ok = [([[1.0, 0.0]], [0.5])] * 3
    bad = [([[1.0, 0.0]], [0.1])] * 3
    assert (
        success_probability_linear(
            LinearGaussianLoop(F, G, np.eye(1), R0, y0=y0), ok, method=method
        ).probability
        == 1.0
    )
    assert (
        success_probability_linear(
            LinearGaussianLoop(F, G, np.eye(1), R0, y0=y0), bad, method=method
        ).probability
        == 0.0
    )


@pytest.mark.parametrize("method", METHODS)
def test_no_constraints_give_probability_one_or_the_target_mass(method: str) -> None:
    F, G, Q, R0 = random_walk(2, 0.04, 0.09, 10)
    empty = [None] * 5 + [(np.zeros((0, 2)), np.zeros(0))] * 6
    res = success_probability_linear(LinearGaussianLoop(F, G, Q, R0), empty, method=method)
    assert res.probability == 1.0
    np.testing.assert_array_equal(res.stage_factors, np.ones(11))
    res = success_probability_linear(
        LinearGaussianLoop(F, G, Q, R0), empty, method=method, target=lambda m, c: 0.37
    )
    assert res.probability == pytest.approx(0.37, abs=1e-15)


@pytest.mark.parametrize("method", METHODS)
def test_forty_sigmas_outside_gives_zero_not_nan(method: str) -> None:
    F, G, Q, R0 = random_walk(1, 0.04, 0.09, 3)
    R0[0, 0] = 1.0
    constraints = [([[1.0]], [-40.0])] + [([[1.0], [-1.0]], [1.0, 1.0])] * 3
    res = success_probability_linear(LinearGaussianLoop(F, G, Q, R0, n_x=1), constraints, method=method)
    assert res.probability == 0.0
    assert np.all(np.isfinite(res.stage_factors))
    assert np.all(np.isfinite(res.conditional_means)) and np.all(np.isfinite(res.conditional_covs))
    if method == "truncated":
        # E[x | x ≤ −40] ≈ −40 − 1/40, Var ≈ 1/40² (asymptotic Mills ratio).
        assert res.conditional_means[0, 0] == pytest.approx(-40.025, abs=1e-3)
        assert res.conditional_covs[0, 0, 0] == pytest.approx(1 / 1600, rel=0.01)


def test_overlapping_walls_keep_the_covariance_positive_semi_definite() -> None:
    # Both walls at the mean: the summed update alone would remove 127% of the variance.
    R0 = np.diag([1.0, 0.0])
    F, G = np.zeros((0, 2, 2)), np.zeros((0, 2, 1))
    res = success_probability_linear(
        LinearGaussianLoop(F, G, np.eye(1), R0, n_x=1), [([[1.0], [-1.0]], [0.0, 0.0])]
    )
    var = res.conditional_covs[0, 0, 0]
    assert var >= 0.0 and np.isfinite(res.conditional_means[0, 0])
    assert res.probability == pytest.approx(0.25)  # the product of the two factors, as published


def test_boole_option_bounds_each_stage_and_the_boole_method_sums_all_stages() -> None:
    F, G = np.zeros((1, 2, 2)), np.zeros((1, 2, 1))
    F[0, 0, 0] = 1.0
    R0 = np.diag([1.0, 0.0])
    cons = [([[1.0], [-1.0]], [1.0, 1.5]), ([[1.0]], [2.0])]
    miss0, miss1 = norm.sf(1.0) + norm.sf(1.5), norm.sf(2.0)
    per_stage = success_probability_linear(LinearGaussianLoop(F, G, np.eye(1), R0, n_x=1), cons, boole=True)
    assert per_stage.stage_factors[0] == pytest.approx(1 - miss0, rel=1e-12)
    product = success_probability_linear(LinearGaussianLoop(F, G, np.eye(1), R0, n_x=1), cons)
    assert product.stage_factors[0] == pytest.approx(norm.cdf(1.0) * norm.cdf(1.5), rel=1e-12)
    unconditional = success_probability_linear(
        LinearGaussianLoop(F, G, np.eye(1), R0, n_x=1), cons, method="boole"
    )
    assert unconditional.probability == pytest.approx(1 - miss0 - miss1, rel=1e-12)


def bad_input_cases():
    F, G, Q, R0 = random_walk(1, 0.04, 0.09, 3)
    c = [([[1.0]], [1.0])] * 4
    ok = {"F": F, "G": G, "Q": Q, "R0": R0, "constraints": c}
    yield "F", dict(ok, F=F[:, :1])
    yield "F", dict(ok, F=np.where(np.eye(2), np.nan, F))
    yield "G", dict(ok, G=G[:2])
    yield "Q", dict(ok, Q=np.eye(3))
    yield "Q", dict(ok, Q=-np.eye(2))
    yield "Q", dict(ok, Q=np.zeros((2, 2, 2)))
    yield "R0", dict(ok, R0=np.array([[1.0, 2.0], [2.0, 1.0]]))
    yield "R0", dict(ok, R0=np.array([[1.0, 0.5], [0.0, 1.0]]))
    yield "y0", dict(ok, y0=np.zeros(3))
    yield "constraints", dict(ok, constraints=c[:3])
    yield r"constraints\[1\]", dict(ok, constraints=[c[0], ([[1.0, 0.0]], [1.0])] + c[2:])
    yield r"constraints\[2\]", dict(ok, constraints=c[:2] + [([[1.0]], [1.0, 2.0])] + c[3:])
    yield r"constraints\(0", dict(ok, constraints=lambda t, m, s: ([[1.0, 2.0]], [1.0]))
    yield "method", dict(ok, method="exact")
    yield "n_x", dict(ok, n_x=0)
    yield "n_x", dict(ok, F=np.ones((3, 3, 3)), G=np.ones((3, 3, 2)), R0=np.eye(3), constraints=[None] * 4)
    yield "target", dict(ok, target=lambda m, s: float("nan"))
    yield "target", dict(ok, target=lambda m, s: 1.5)


@pytest.mark.parametrize("name, kwargs", list(bad_input_cases()))
def test_bad_input_raises_value_error_naming_the_argument(name: str, kwargs: dict) -> None:
    with pytest.raises(ValueError, match=f"^{name}"):
        estimate_from_arrays(**kwargs)
