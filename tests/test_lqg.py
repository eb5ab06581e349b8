"""LQR and Kalman gains (model §6) against independent references: the algebraic Riccati solutions
(scipy, python-control), hand-solved scalar cases, and batch least squares / Gaussian conditioning
over the whole horizon for time-varying systems."""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest
import scipy.linalg

from needle_py.estimation.lqg import (
    LinearModel,
    LqgController,
    check_linear_model,
    design_lqg,
    kalman_gains,
    lqr_gains,
    tissue_cost,
)

PHI = (1 + 5**0.5) / 2


def _time_varying_system(rng, T, n, m, q, p):
    A = np.eye(n) + 0.15 * rng.standard_normal((T, n, n))
    B = rng.standard_normal((T, n, m))
    V = 0.5 * rng.standard_normal((T, n, q))
    H = rng.standard_normal((T + 1, p, n))
    return A, B, V, H


# ---------------------------------------------------------------------------------------------
# LQR


def test_lqr_long_horizon_converges_to_dare_and_dlqr():
    rng = np.random.default_rng(1)
    n, m, T = 3, 2, 400
    A0 = np.eye(n) + 0.3 * rng.standard_normal((n, n))
    B0 = rng.standard_normal((n, m))
    C = np.diag([1.0, 2.0, 0.5])
    D = np.array([[1.0, 0.2], [0.2, 0.5]])
    gains = lqr_gains(np.repeat(A0[None], T, 0), np.repeat(B0[None], T, 0), C, D)
    X = scipy.linalg.solve_discrete_are(A0, B0, C, D)
    K_dlqr, S_dlqr, _ = control.dlqr(A0, B0, C, D)
    np.testing.assert_allclose(gains.cost_to_go[0], X, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(gains.cost_to_go[0], S_dlqr, rtol=1e-9, atol=1e-9)
    # dlqr's convention is u = −K x; ours is ū = L x̂.
    np.testing.assert_allclose(gains.L[0], -K_dlqr, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(gains.cost_to_go[-1], C)


def test_lqr_scalar_cost_to_go_is_fibonacci_ratio_and_tends_to_golden_ratio():
    # A = B = C = D = 1: S ← 1 + S − S²/(S+1) = (2S+1)/(S+1), from S_T = 1: 1, 3/2, 8/5, 21/13, …
    # (ratios of Fibonacci numbers) → φ, the positive root of S² = S + 1; L = −S/(S+1) → −1/φ.
    T = 60
    ones = np.ones((T, 1, 1))
    gains = lqr_gains(ones, ones, np.eye(1), np.eye(1))
    S = gains.cost_to_go[:, 0, 0]
    L = gains.L[:, 0, 0]
    np.testing.assert_allclose(S[[-1, -2, -3, -4]], [1, 3 / 2, 8 / 5, 21 / 13], rtol=1e-15)
    np.testing.assert_allclose(L[[-1, -2, -3]], [-1 / 2, -3 / 5, -8 / 13], rtol=1e-15)
    assert S[0] == pytest.approx(PHI, rel=1e-14)
    assert L[0] == pytest.approx(-1 / PHI, rel=1e-14)


def test_lqr_time_varying_matches_batch_least_squares_over_the_horizon():
    # Independent reference: stack x̄_1..x̄_T = Φ x̄_0 + Γ ū and minimise the quadratic cost over all
    # controls at once; the optimum must be the closed loop ū_t = L_t x̄_t with cost x̄_0ᵀ S_0 x̄_0.
    rng = np.random.default_rng(2)
    T, n, m = 7, 3, 2
    A, B, _, _ = _time_varying_system(rng, T, n, m, 1, 1)
    Cs = np.array([np.diag(rng.uniform(0.1, 2.0, n)) for _ in range(T + 1)])
    Ds = np.array([np.diag(rng.uniform(0.1, 2.0, m)) for _ in range(T)])
    x0 = rng.standard_normal(n)

    Phi = np.zeros(((T + 1) * n, n))
    Gam = np.zeros(((T + 1) * n, T * m))
    Phi[:n] = np.eye(n)
    for t in range(1, T + 1):  # x̄_t = A_t x̄_{t-1} + B_t ū_{t-1}, A_t = A[t-1]
        Phi[t * n : (t + 1) * n] = A[t - 1] @ Phi[(t - 1) * n : t * n]
        Gam[t * n : (t + 1) * n] = A[t - 1] @ Gam[(t - 1) * n : t * n]
        Gam[t * n : (t + 1) * n, (t - 1) * m : t * m] = B[t - 1]
    Cbar = scipy.linalg.block_diag(*Cs)
    Dbar = scipy.linalg.block_diag(*Ds)
    u_opt = -np.linalg.solve(Gam.T @ Cbar @ Gam + Dbar, Gam.T @ Cbar @ Phi @ x0)
    x_opt = Phi @ x0 + Gam @ u_opt
    cost_opt = x_opt @ Cbar @ x_opt + u_opt @ Dbar @ u_opt

    gains = lqr_gains(A, B, Cs, Ds)
    x = x0
    for t in range(T):
        u = gains.L[t] @ x
        np.testing.assert_allclose(u, u_opt[t * m : (t + 1) * m], rtol=1e-9, atol=1e-12)
        x = A[t] @ x + B[t] @ u
    assert x0 @ gains.cost_to_go[0] @ x0 == pytest.approx(cost_opt, rel=1e-10)


def test_lqr_rejects_bad_weights_and_shapes():
    A = np.ones((3, 2, 2)) * 0.5
    B = np.ones((3, 2, 1))
    with pytest.raises(ValueError, match="^C"):
        lqr_gains(A, B, np.array([[1.0, 1.0], [0.0, 1.0]]), np.eye(1))  # not symmetric
    with pytest.raises(ValueError, match="^C"):
        lqr_gains(A, B, np.diag([1.0, -1.0]), np.eye(1))  # indefinite
    with pytest.raises(ValueError, match="^D"):
        lqr_gains(A, B, np.eye(2), np.zeros((1, 1)))  # not positive definite
    with pytest.raises(ValueError, match="^B"):
        lqr_gains(A, np.ones((2, 2, 1)), np.eye(2), np.eye(1))  # wrong number of stages
    with pytest.raises(ValueError, match="^C"):
        lqr_gains(A, B, np.eye(3), np.eye(1))
    with pytest.raises(ValueError, match="^D"):
        lqr_gains(A, B, np.eye(2), np.ones((4, 1, 1)))  # D per stage needs T entries
    with pytest.raises(ValueError, match="^A"):
        lqr_gains(np.full((3, 2, 2), np.nan), B, np.eye(2), np.eye(1))
    with pytest.raises(ValueError, match="^A"):
        lqr_gains(np.zeros((0, 2, 2)), np.zeros((0, 2, 1)), np.eye(2), np.eye(1))


def test_lqr_single_stage_and_zero_state_weight():
    # T = 1: L_0 = −(BᵀCB + D)⁻¹BᵀCA by hand; with C = 0 the optimal control is zero.
    A = np.array([[[1.0, 0.5], [0.0, 1.0]]])
    B = np.array([[[0.0], [1.0]]])
    C = np.diag([1.0, 3.0])
    D = np.array([[2.0]])
    gains = lqr_gains(A, B, C, D)
    b, a = B[0], A[0]
    np.testing.assert_allclose(gains.L[0], -np.linalg.solve(b.T @ C @ b + D, b.T @ C @ a))
    zero = lqr_gains(A, B, np.zeros((2, 2)), D)
    np.testing.assert_array_equal(zero.L, 0.0)
    assert np.all(np.isfinite(zero.cost_to_go))


# ---------------------------------------------------------------------------------------------
# Kalman


def test_kalman_long_horizon_converges_to_dlqe():
    rng = np.random.default_rng(3)
    n, q, p, T = 3, 2, 2, 400
    A0 = np.eye(n) + 0.3 * rng.standard_normal((n, n))
    V0 = rng.standard_normal((n, q))
    H0 = rng.standard_normal((p, n))
    M = np.array([[1.0, 0.3], [0.3, 0.5]])
    N = np.diag([0.2, 0.4])
    kf = kalman_gains(
        np.repeat(A0[None], T, 0),
        np.repeat(V0[None], T, 0),
        M,
        np.repeat(H0[None], T + 1, 0),
        None,
        N,
        np.eye(n),
    )
    # dlqe gives the predictor gain A K∞ and the a-priori (predicted) covariance P⁻∞.
    L_dlqe, P_dlqe, _ = control.dlqe(A0, V0, H0, M, N)
    np.testing.assert_allclose(kf.P_prior[-1], P_dlqe, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(A0 @ kf.K[-1], L_dlqe, rtol=1e-9, atol=1e-10)
    # The dual DARE, independently of python-control.
    X = scipy.linalg.solve_discrete_are(A0.T, H0.T, V0 @ M @ V0.T, N)
    np.testing.assert_allclose(kf.K[-1], X @ H0.T @ np.linalg.inv(H0 @ X @ H0.T + N), rtol=1e-9, atol=1e-10)


def test_kalman_scalar_gain_is_fibonacci_ratio_and_tends_to_inverse_golden_ratio():
    # A = V = M = H = N = 1, P_0 = 0: P⁻ = P + 1, K = P⁻/(P⁻+1), P = K. K_1 = 1/2, K_2 = 3/5, K_3 = 8/13,
    # … → 1/φ; P⁻ → φ.
    T = 60
    ones = np.ones((T, 1, 1))
    kf = kalman_gains(ones, ones, np.eye(1), np.ones((T + 1, 1, 1)), None, np.eye(1), np.zeros((1, 1)))
    np.testing.assert_allclose(kf.K[:3, 0, 0], [1 / 2, 3 / 5, 8 / 13], rtol=1e-15)
    np.testing.assert_allclose(kf.P_post[:4, 0, 0], [0, 1 / 2, 3 / 5, 8 / 13], rtol=1e-15)
    assert kf.K[-1, 0, 0] == pytest.approx(1 / PHI, rel=1e-14)
    assert kf.P_prior[-1, 0, 0] == pytest.approx(PHI, rel=1e-14)


def _batch_conditioning(A, V, M, H, Wt, N, P0, t):
    """Joint Gaussian of (x_t, z_1..z_t) built from scratch; returns Cov(x_t | z_1..t) and the
    coefficient of z_t in E[x_t | z_1..t] (which is K_t for the recursive filter)."""
    n = A.shape[1]
    # x_k = Π x_0 + Σ_j Π_{j<i≤k} A_i V_j m_j: linear maps from (x_0, m_1..m_t, n_1..n_t).
    q, r, p = V.shape[2], Wt.shape[2], H.shape[1]
    dim = n + t * q + t * r
    cov_w = scipy.linalg.block_diag(
        P0, *[M[j - 1] for j in range(1, t + 1)], *[N[j] for j in range(1, t + 1)]
    )
    maps = [np.zeros((n, dim))]
    maps[0][:, :n] = np.eye(n)
    for k in range(1, t + 1):
        nxt = A[k - 1] @ maps[-1]
        nxt[:, n + (k - 1) * q : n + k * q] += V[k - 1]
        maps.append(nxt)
    Z = np.zeros((t * p, dim))
    for k in range(1, t + 1):
        Z[(k - 1) * p : k * p] = H[k] @ maps[k]
        Z[(k - 1) * p : k * p, n + t * q + (k - 1) * r : n + t * q + k * r] += Wt[k]
    X = maps[t]
    Sxz = X @ cov_w @ Z.T
    Szz = Z @ cov_w @ Z.T
    coef = Sxz @ np.linalg.pinv(Szz)
    return X @ cov_w @ X.T - coef @ Sxz.T, coef[:, -p:]


def test_kalman_time_varying_matches_batch_gaussian_conditioning():
    rng = np.random.default_rng(4)
    T, n, q, p, r = 6, 4, 2, 2, 3
    A, _, V, H = _time_varying_system(rng, T, n, 1, q, p)
    W = rng.standard_normal((T + 1, p, r))
    M = np.array([np.diag(rng.uniform(0.2, 1.0, q)) for _ in range(T)])
    N = 0.3 * np.eye(r)
    P0 = np.diag([1.0, 0.5, 0.2, 0.0])  # singular on purpose
    kf = kalman_gains(A, V, M, H, W, N, P0)
    for t in range(1, T + 1):
        cov_ref, gain_ref = _batch_conditioning(A, V, M, H, W, np.repeat(N[None], T + 1, 0), P0, t)
        np.testing.assert_allclose(kf.P_post[t], cov_ref, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(kf.K[t - 1], gain_ref, rtol=1e-8, atol=1e-10)


def test_kalman_noise_free_observation_pins_the_observed_state():
    # x = (position, velocity), position observed without noise: after the first update the
    # position is known exactly and the filter trusts the observation (K H = 1 on it).
    T = 5
    A = np.repeat(np.array([[[1.0, 1.0], [0.0, 1.0]]]), T, 0)
    V = np.repeat(np.array([[[0.0], [1.0]]]), T, 0)
    H = np.repeat(np.array([[[1.0, 0.0]]]), T + 1, 0)
    kf = kalman_gains(A, V, 0.1 * np.eye(1), H, None, np.zeros((1, 1)), np.eye(2))
    assert np.all(np.isfinite(kf.K)) and np.all(np.isfinite(kf.P_post))
    np.testing.assert_allclose(kf.P_post[1:, 0, :], 0.0, atol=1e-12)
    np.testing.assert_allclose(kf.K[:, 0, 0], 1.0, rtol=1e-12)
    for t in range(1, T + 1):
        cov_ref, _gain_ref = _batch_conditioning(
            A,
            V,
            np.repeat(0.1 * np.eye(1)[None], T, 0),
            H,
            np.repeat(np.eye(1)[None], T + 1, 0),
            np.zeros((T + 1, 1, 1)),
            np.eye(2),
            t,
        )
        np.testing.assert_allclose(kf.P_post[t], cov_ref, atol=1e-9)


def test_kalman_singular_innovation_uses_pseudo_inverse_and_stays_finite():
    # Nothing uncertain (P_0 = 0, no noise): the innovation covariance is exactly 0; the
    # pseudo-inverse gives K = 0 (nothing to learn) rather than NaN.
    T = 4
    A = np.repeat(np.eye(3)[None], T, 0)
    V = np.zeros((T, 3, 2))
    H = np.repeat(np.eye(3)[:2][None], T + 1, 0)
    kf = kalman_gains(A, V, np.eye(2), H, None, np.zeros((2, 2)), np.zeros((3, 3)))
    np.testing.assert_array_equal(kf.K, 0.0)
    np.testing.assert_array_equal(kf.P_post, 0.0)
    # Rank-deficient but nonzero: two identical noise-free sensors of the same coordinate.
    H2 = np.repeat(np.array([[[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]]), T + 1, 0)
    kf2 = kalman_gains(A, V, np.eye(2), H2, None, np.zeros((2, 2)), np.eye(3))
    assert np.all(np.isfinite(kf2.K))
    np.testing.assert_allclose(kf2.K[0] @ H2[1], np.diag([1.0, 0.0, 0.0]), atol=1e-12)
    np.testing.assert_allclose(kf2.P_post[1], np.diag([0.0, 1.0, 1.0]), atol=1e-12)


def test_kalman_rejects_bad_shapes_and_covariances():
    T = 3
    A = np.repeat(np.eye(2)[None], T, 0)
    V = np.ones((T, 2, 1))
    H = np.ones((T + 1, 1, 2))
    ok = {"A": A, "V": V, "M": np.eye(1), "H": H, "W": None, "N": np.eye(1), "P0": np.eye(2)}
    kalman_gains(**ok)
    for name, bad in [
        ("V", np.ones((T, 3, 1))),
        ("H", np.ones((T, 1, 2))),  # needs T+1 observation stages
        ("M", np.eye(2)),
        ("M", -np.eye(1)),
        ("N", np.array([[np.inf]])),
        ("P0", np.array([[1.0, 2.0], [2.0, 1.0]])),  # indefinite
        ("W", np.ones((T + 1, 2, 1))),
    ]:
        with pytest.raises(ValueError, match=f"^{name}"):
            kalman_gains(**{**ok, name: bad})


# ---------------------------------------------------------------------------------------------
# Cost and controller


def test_tissue_cost_weighs_tip_pose_only():
    C, D = tissue_cost(4, n_p=2)
    assert C.shape == (6, 6) and D.shape == (2, 2)
    np.testing.assert_array_equal(np.diag(C), [1.0, 1.0, 100.0, 0.0, 0.0, 0.0])
    assert np.all(np.linalg.eigvalsh(D) > 0)
    C2, D2 = tissue_cost(3, position_weight=2.0, heading_weight=0.0, control_weights=[0.5, 0.5, 1.0])
    np.testing.assert_array_equal(np.diag(C2), [2.0, 2.0, 0.0])
    assert D2.shape == (3, 3)
    with pytest.raises(ValueError, match="^n_x"):
        tissue_cost(2)
    with pytest.raises(ValueError, match="^control_weights"):
        tissue_cost(4, control_weights=(1.0, 0.0))
    with pytest.raises(ValueError, match="^heading_weight"):
        tissue_cost(4, heading_weight=-1.0)


def test_design_lqg_combines_lqr_and_kalman_gains_and_keeps_the_model():
    rng = np.random.default_rng(5)
    T, n, m, q, p = 5, 4, 2, 2, 2
    A, B, V, H = _time_varying_system(rng, T, n, m, q, p)
    C, D = tissue_cost(n)
    model = check_linear_model(A, B, V, H, None, np.eye(q), 0.25 * np.eye(p), 0.1 * np.eye(n))
    ctrl = design_lqg(model, C, D, plan_id="plan-7")
    assert isinstance(ctrl, LqgController) and ctrl.plan_id == "plan-7" and ctrl.model is model
    assert isinstance(model, LinearModel) and model.n_x == n
    lqr = lqr_gains(A, B, C, D)
    np.testing.assert_array_equal(ctrl.L, lqr.L)
    np.testing.assert_array_equal(ctrl.cost_to_go, lqr.cost_to_go)
    kf = kalman_gains(A, V, np.eye(q), H, None, 0.25 * np.eye(p), 0.1 * np.eye(n))
    np.testing.assert_array_equal(ctrl.K, kf.K)
    np.testing.assert_array_equal(ctrl.P_post, kf.P_post)
    assert model.W.shape == (T + 1, p, p) and model.M.shape == (T, q, q) and model.N.shape == (T + 1, p, p)
    with pytest.raises(ValueError, match="^plan_id"):
        design_lqg(model, C, D, plan_id=7)
    with pytest.raises(ValueError, match="^model"):
        design_lqg((A, B, V, H), C, D)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ctrl.plan_id = "other"  # type: ignore[misc]


def test_overflow_of_an_unstable_system_is_a_clear_error_not_nan():
    T = 6
    A = np.repeat(np.array([[[1e80]]]), T, 0)
    ones = np.ones((T, 1, 1))
    with pytest.raises(RuntimeError, match="^cost_to_go"):
        lqr_gains(A, ones, np.eye(1), np.eye(1))
    with pytest.raises(RuntimeError, match="^P_prior"):
        # Unobserved (H = 0), so nothing holds the covariance back.
        kalman_gains(A, ones, np.eye(1), np.zeros((T + 1, 1, 1)), None, np.eye(1), np.eye(1))
