"""LQG-MP a-priori distributions (model §6) against a direct numpy Monte Carlo of the same linear
closed loop, for both noise models, plus hand-checked and degenerate cases.

The Monte Carlo never touches F, G or the noise-model builders: it simulates the physical system
x̄_t = A_t x̄_{t-1} + B_t ū_{t-1} + S_t s̄_p + V_t s_a, z̄_t = H_t x̄_t + H^s_t s̄_p + W_t n_t with the
Kalman filter and LQR control written out, drawing s_p once per run (persistent) or every stage
(per-stage; the observation's s_p independent of the process's, as that model assumes).

Tolerance: each entry of a sample mean within 5 standard errors sqrt(Σ_ii / R), each entry of a sample
covariance within 5 standard errors sqrt((Σ_ii Σ_jj + Σ_ij²) / R) (Gaussian fourth moments), with Σ
the predicted covariance and R runs. Over the ~10³ entries compared per test the largest |z| of
a correct prediction is about 3.5; a fixed seed keeps the test deterministic.
"""

from __future__ import annotations

import numpy as np
import pytest

from needle_py.estimation.lqg import design_lqg, kalman_gains, tissue_cost
from needle_py.estimation.lqgmp import (
    APriori,
    ClosedLoop,
    UncertainLinearization,
    apriori,
    apriori_of,
    closed_loop,
    closed_loop_of,
    per_stage_model,
    persistent_model,
)

RUNS = 20_000
Z_TOL = 5.0


def _needle_like_system(T=15, seed=0):
    """A time-varying 3-state (x, y, Θ) tip model linearised along a curving nominal path, with two
    controls (insertion δ, curvature c), two actuation noises, two persistent parameters and a
    2-D tip observation; all matrices vary with the stage. The fields of an
    :class:`UncertainLinearization`, as a dict of arrays."""
    rng = np.random.default_rng(seed)
    theta = np.linspace(0.0, 0.8, T)
    c, s = np.cos(theta), np.sin(theta)
    step = 2.0
    A = np.zeros((T, 3, 3))
    A[:] = np.eye(3)
    A[:, 0, 2] = -step * s
    A[:, 1, 2] = step * c
    B = np.zeros((T, 3, 2))
    B[:, 0, 0], B[:, 1, 0], B[:, 2, 1] = c, s, 0.3
    V = np.zeros((T, 3, 2))
    V[:, 0, 0], V[:, 1, 0], V[:, 2, 1] = 0.1 * c, 0.1 * s, 0.05
    S = 0.1 * rng.standard_normal((T, 3, 2))
    H = np.zeros((T + 1, 2, 3))
    H[:, :, :2] = np.eye(2)
    H += 0.05 * rng.standard_normal((T + 1, 2, 3))
    Hs = 0.2 * rng.standard_normal((T + 1, 2, 2))
    W = np.eye(2) + 0.2 * rng.standard_normal((T + 1, 2, 2))
    return {
        "A": A,
        "B": B,
        "S": S,
        "V": V,
        "H": H,
        "Hs": Hs,
        "W": W,
        "cov_sp": np.array([[1.0, 0.3], [0.3, 0.5]]),
        "cov_sa": np.diag([1.0, 0.5]),
        "cov_imaging": 0.25 * np.eye(2),
        "P0": np.diag([0.09, 0.09, 3e-4]),
    }


def _lin(sys, **changes):
    """The :class:`UncertainLinearization` of a system dict, with some fields replaced."""
    return UncertainLinearization(**(sys | changes))


MU0 = np.array([0.4, -0.3, 0.02])  # initial mean deviation of the true tip; the estimate starts at 0


def _draw(rng, cov, size):
    return rng.multivariate_normal(np.zeros(len(cov)), cov, size=size, method="eigh")


def _monte_carlo(sys, ctrl, persistent, seed):
    """Closed-loop runs of the physical system; returns samples (RUNS, T+1, d) of the joint
    (true x̄, [s̄_p if persistent], x̂) in the layout of the controller's model."""
    rng = np.random.default_rng(seed)
    A, B, S, V, H, Hs, W = (sys[k] for k in ("A", "B", "S", "V", "H", "Hs", "W"))
    T, n_x = A.shape[0], A.shape[1]
    n = ctrl.model.n  # estimator state (augmented when persistent)
    x = MU0 + _draw(rng, sys["P0"], RUNS)
    sp = _draw(rng, sys["cov_sp"], RUNS)
    xh = np.zeros((RUNS, n))
    out = []

    def record():
        parts = [x, sp, xh] if persistent else [x, xh]
        out.append(np.concatenate(parts, axis=1))

    record()
    for t in range(1, T + 1):
        u = xh @ ctrl.L[t - 1].T  # ū_{t-1} = L_{t-1} x̂_{t-1}
        if persistent:
            sp_proc = sp_obs = sp
        else:
            sp_proc, sp_obs = _draw(rng, sys["cov_sp"], RUNS), _draw(rng, sys["cov_sp"], RUNS)
        sa = _draw(rng, sys["cov_sa"], RUNS)
        x = x @ A[t - 1].T + u @ B[t - 1].T + sp_proc @ S[t - 1].T + sa @ V[t - 1].T
        z = x @ H[t].T + sp_obs @ Hs[t].T + _draw(rng, sys["cov_imaging"], RUNS) @ W[t].T
        # The filter runs on the controller's own model (augmented when persistent).
        xh_prior = xh @ ctrl.model.A[t - 1].T + u @ ctrl.model.B[t - 1].T
        xh = xh_prior + (z - xh_prior @ ctrl.model.H[t].T) @ ctrl.K[t - 1].T
        record()
    assert n_x == 3
    return np.stack(out, axis=1)


def _z_scores(samples, mean, cov):
    """Largest |z| of the sample means and of the sample covariances against the prediction."""
    runs = samples.shape[0]
    m_hat = samples.mean(axis=0)
    dev = samples - m_hat
    c_hat = np.einsum("rti,rtj->tij", dev, dev) / (runs - 1)
    var = np.einsum("tii->ti", cov)
    se_mean = np.sqrt(var / runs)
    se_cov = np.sqrt((var[:, :, None] * var[:, None, :] + cov**2) / runs)
    # Components the model says are deterministic (x̂_0, an unobserved constant) must be exact.
    exact = 1e-9
    z_mean = np.abs(m_hat - mean) / np.maximum(se_mean, exact)
    z_cov = np.abs(c_hat - cov) / np.maximum(se_cov, exact)
    return float(z_mean.max()), float(z_cov.max())


def _controller(model, n_p):
    C, D = tissue_cost(3, n_p=n_p)
    return design_lqg(model, C, D, plan_id="test")


def test_persistent_apriori_matches_persistent_monte_carlo():
    sys = _needle_like_system()
    model = persistent_model(_lin(sys))
    ctrl = _controller(model, n_p=2)
    n = model.n
    ybar0 = np.concatenate([MU0, np.zeros(2), np.zeros(n)])
    pred = apriori_of(ctrl, ybar0)
    samples = _monte_carlo(sys, ctrl, persistent=True, seed=11)
    z_mean, z_cov = _z_scores(samples, pred.joint_mean, pred.joint_cov)
    print(f"persistent: max |z| mean {z_mean:.2f}, cov {z_cov:.2f}")
    assert z_mean < Z_TOL and z_cov < Z_TOL
    # The marginal of the physical tip is the leading block.
    np.testing.assert_array_equal(pred.cov[:, :3, :3], pred.joint_cov[:, :3, :3])


def test_per_stage_apriori_matches_per_stage_monte_carlo():
    sys = _needle_like_system()
    model = per_stage_model(_lin(sys))
    ctrl = _controller(model, n_p=0)
    ybar0 = np.concatenate([MU0, np.zeros(3)])
    pred = apriori_of(ctrl, ybar0)
    samples = _monte_carlo(sys, ctrl, persistent=False, seed=12)
    z_mean, z_cov = _z_scores(samples, pred.joint_mean, pred.joint_cov)
    print(f"per-stage: max |z| mean {z_mean:.2f}, cov {z_cov:.2f}")
    assert z_mean < Z_TOL and z_cov < Z_TOL


def test_per_stage_model_does_not_describe_persistent_parameters():
    # Power of the Monte-Carlo comparison: the per-stage prediction is far outside the
    # persistent Monte Carlo's sampling error at the final stage (s_p acts coherently over stages).
    sys = _needle_like_system()
    pers = persistent_model(_lin(sys))
    ctrl_pers = _controller(pers, n_p=2)
    final = _monte_carlo(sys, ctrl_pers, persistent=True, seed=13)[:, -1, :3]
    wrong = apriori_of(_controller(per_stage_model(_lin(sys)), n_p=0)).cov[-1]
    var = np.diag(wrong)
    se = np.sqrt((var[:, None] * var[None, :] + wrong**2) / RUNS)
    z = np.abs(np.cov(final.T) - wrong) / se
    assert z.max() > 20  # measured 72


def test_estimation_error_covariance_is_the_kalman_posterior():
    # Separation: under the filter's own model, Cov(x̄_t − x̂_t) from the joint R_t is P_t,
    # whatever the control gains.
    sys = _needle_like_system(T=8, seed=3)
    for model, n_p in ((per_stage_model(_lin(sys)), 0), (persistent_model(_lin(sys)), 2)):
        ctrl = _controller(model, n_p)
        pred = apriori_of(ctrl)
        kf = kalman_gains(model.A, model.V, model.M, model.H, model.W, model.N, model.P0)
        np.testing.assert_allclose(pred.error_cov, kf.P_post, rtol=1e-9, atol=1e-12)


def test_single_stage_by_hand():
    # T = 1: ū_0 = L_0 x̂_0 = 0, so x̄_1 = A_1 x̄_0 + V_1 m_1 and Cov x̄_1 = A P0 Aᵀ + V M Vᵀ;
    # x̂_1 = K_1 z̄_1, Cov x̂_1 = K (H P⁻ Hᵀ + W N Wᵀ) Kᵀ; Cov(x̄_1, x̂_1) = P⁻ Hᵀ Kᵀ.
    rng = np.random.default_rng(7)
    n, m, q, p = 3, 1, 2, 2
    A = np.eye(n)[None] + 0.3 * rng.standard_normal((1, n, n))
    B = rng.standard_normal((1, n, m))
    V = rng.standard_normal((1, n, q))
    H = rng.standard_normal((2, p, n))
    W = rng.standard_normal((2, p, p))
    M, N, P0 = np.diag([0.5, 0.2]), np.diag([0.3, 0.1]), np.diag([1.0, 0.5, 0.0])
    L = rng.standard_normal((1, m, n))
    K = rng.standard_normal((1, n, p))  # any gain: the formulas hold for a suboptimal filter too
    pred = apriori(closed_loop(A, B, V, H, W, L, K), M, N, P0)
    a, v, h, w, k = A[0], V[0], H[1], W[1], K[0]
    prior = a @ P0 @ a.T + v @ M @ v.T
    np.testing.assert_allclose(pred.cov[1], prior, rtol=1e-12)
    np.testing.assert_allclose(pred.estimate_cov[1], k @ (h @ prior @ h.T + w @ N @ w.T) @ k.T, rtol=1e-12)
    np.testing.assert_allclose(pred.joint_cov[1, :n, n:], prior @ h.T @ k.T, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(pred.cov[0], P0)
    np.testing.assert_array_equal(pred.mean, 0.0)


def test_noise_free_closed_loop_is_deterministic_and_finite():
    # No noise at all and P0 = 0: zero covariances (no NaN from the singular innovation), and the
    # mean is the deterministic closed loop from x̄_0 = μ with x̂ held at 0 (the filter, seeing no
    # uncertainty, never moves the estimate, so ū = 0 and x̄_t = A_t … A_1 μ).
    sys = _needle_like_system(T=6)
    T = 6
    zero = dict(
        sys,
        cov_sp=np.zeros((2, 2)),
        cov_sa=np.zeros((2, 2)),
        cov_imaging=np.zeros((2, 2)),
        P0=np.zeros((3, 3)),
    )
    for model, n_p in ((per_stage_model(_lin(zero)), 0), (persistent_model(_lin(zero)), 2)):
        ctrl = _controller(model, n_p)
        assert np.all(np.isfinite(ctrl.K)) and np.all(np.isfinite(ctrl.L))
        y0 = np.zeros(2 * model.n)
        y0[:3] = MU0
        pred = apriori_of(ctrl, y0)
        np.testing.assert_array_equal(pred.joint_cov, 0.0)
        x = MU0.copy()
        for t in range(1, T + 1):
            x = sys["A"][t - 1] @ x
            np.testing.assert_allclose(pred.mean[t, :3], x, rtol=1e-12, atol=1e-14)


def test_noise_models_have_the_design_structure():
    sys = _needle_like_system(T=4)
    T = 4
    pers = persistent_model(_lin(sys))
    assert pers.n == 5 and pers.n_x == 3 and pers.stages == T
    np.testing.assert_array_equal(pers.A[:, :3, 3:], sys["S"])
    np.testing.assert_array_equal(pers.A[:, 3:, 3:], np.broadcast_to(np.eye(2), (T, 2, 2)))
    np.testing.assert_array_equal(pers.A[:, 3:, :3], 0.0)
    np.testing.assert_array_equal(pers.B[:, 3:], 0.0)
    np.testing.assert_array_equal(pers.V[:, 3:], 0.0)
    np.testing.assert_array_equal(pers.H[:, :, 3:], sys["Hs"])
    np.testing.assert_array_equal(pers.P0[3:, 3:], sys["cov_sp"])
    np.testing.assert_array_equal(pers.M[0], sys["cov_sa"])

    per = per_stage_model(_lin(sys))
    assert per.n == 3 and per.V.shape == (T, 3, 4)
    np.testing.assert_array_equal(per.V[:, :, :2], sys["S"])
    # Model §6's N ← N + H^s Cov(s_p) H^sᵀ, in observation space.
    for t in range(T + 1):
        w = sys["W"][t]
        want = w @ sys["cov_imaging"] @ w.T + sys["Hs"][t] @ sys["cov_sp"] @ sys["Hs"][t].T
        np.testing.assert_allclose(per.W[t] @ per.N[t] @ per.W[t].T, want, rtol=1e-12)
    # The tissue sensor (H^s = 0) leaves the imaging noise as given.
    tissue = per_stage_model(_lin(sys, Hs=None, W=None))
    assert tissue.W.shape == (T + 1, 2, 2)
    np.testing.assert_array_equal(tissue.N[1], sys["cov_imaging"])
    assert np.all(persistent_model(_lin(sys, Hs=None)).H[:, :, 3:] == 0.0)


@pytest.mark.parametrize(
    "name, bad",
    [
        ("S", np.zeros((5, 3, 2))),  # wrong number of stages
        ("S", np.zeros((4, 2, 2))),
        ("Hs", np.zeros((5, 3, 2))),
        ("Hs", np.zeros((4, 2, 2))),
        ("cov_sp", np.eye(3)),
        ("cov_sp", -np.eye(2)),
        ("cov_sa", np.full((2, 2), np.nan)),
        ("P0", np.eye(2)),
        ("W", np.ones((5, 3, 2))),
        ("H", np.ones((5, 2, 4))),
    ],
)
def test_noise_model_inputs_reject_mismatched_shapes(name, bad):
    # Both noise models take their inputs checked once, by the UncertainLinearization.
    sys = _needle_like_system(T=4)
    with pytest.raises(ValueError, match=f"^{name}"):
        _lin(sys, **{name: bad})
    for build in (per_stage_model, persistent_model):
        with pytest.raises(ValueError, match="^lin"):
            build(sys)


def test_closed_loop_and_apriori_reject_mismatched_shapes():
    T, n, m, q, p = 3, 2, 1, 1, 1
    args = {
        "A": np.repeat(np.eye(n)[None], T, 0),
        "B": np.ones((T, n, m)),
        "V": np.ones((T, n, q)),
        "H": np.ones((T + 1, p, n)),
        "W": None,
        "L": np.zeros((T, m, n)),
        "K": np.zeros((T, n, p)),
    }
    loop = closed_loop(**args)
    assert (
        isinstance(loop, ClosedLoop)
        and loop.F.shape == (T, 2 * n, 2 * n)
        and loop.G.shape == (T, 2 * n, q + p)
    )
    for name, bad in [
        ("L", np.zeros((T - 1, m, n))),
        ("K", np.zeros((T, n, 2))),
        ("H", np.ones((T, p, n))),
        ("B", np.ones((T, 3, m))),
    ]:
        with pytest.raises(ValueError, match=f"^{name}"):
            closed_loop(**{**args, name: bad})
    assert isinstance(apriori(loop, np.eye(q), np.eye(p), np.eye(n)), APriori)
    for kw, name in [
        ({"M": np.eye(2)}, "M"),
        ({"N": np.ones((T, p, p))}, "N"),
        ({"P0": np.eye(3)}, "P0"),
        ({"ybar0": np.zeros(n)}, "ybar0"),
    ]:
        full = {"M": np.eye(q), "N": np.eye(p), "P0": np.eye(n)} | kw
        with pytest.raises(ValueError, match=f"^{name}"):
            apriori(loop, **full)
    with pytest.raises(ValueError, match="^closed_loop"):
        apriori(loop.F, np.eye(q), np.eye(p), np.eye(n))


def test_closed_loop_of_a_controller_uses_its_model_and_gains():
    ctrl = _controller(persistent_model(_lin(_needle_like_system(T=4))), n_p=2)
    m = ctrl.model
    loop, direct = closed_loop_of(ctrl), closed_loop(m.A, m.B, m.V, m.H, m.W, ctrl.L, ctrl.K)
    np.testing.assert_array_equal(loop.F, direct.F)
    np.testing.assert_array_equal(loop.G, direct.G)
    with pytest.raises(ValueError, match="^controller"):
        closed_loop_of(m)


def test_apriori_overflow_is_a_clear_error_not_nan():
    T = 6
    A = np.repeat(np.array([[[1e80]]]), T, 0)
    ones = np.ones((T, 1, 1))
    loop = closed_loop(A, ones, ones, np.ones((T + 1, 1, 1)), None, np.zeros((T, 1, 1)), np.zeros((T, 1, 1)))
    with pytest.raises(RuntimeError, match="^joint_"):
        apriori(loop, np.eye(1), np.eye(1), np.eye(1), ybar0=[1.0, 0.0])


def test_constant_observation_noise_map_equals_the_per_stage_one():
    # The linearisation stores W as one (p, r) matrix; it must mean the same at every stage.
    sys = _needle_like_system(T=5)
    w = np.array([[1.0, 0.2], [0.0, 0.8]])
    const = persistent_model(_lin(sys, W=w))
    staged = persistent_model(_lin(sys, W=np.repeat(w[None], 6, 0)))
    np.testing.assert_array_equal(const.W, staged.W)
    np.testing.assert_array_equal(
        apriori_of(_controller(const, 2)).cov, apriori_of(_controller(staged, 2)).cov
    )
