"""LQG-MP: the a-priori distributions of the true state and its estimate under LQG feedback
(model §6; van den Berg, Abbeel & Goldberg, "LQG-MP", IJRR 2011), and the two noise models that
turn a linearisation with its uncertainty (:class:`UncertainLinearization`) into a
:class:`~needle_py.estimation.lqg.LinearModel`.

Index convention: that of :mod:`needle_py.estimation.lqg` — stage t = 1..T at array index t-1 for A, B, V,
M, K, S (the s_p sensitivity) and the closed-loop F, G; observation quantities H, H^s, W, N at
index t for t = 0..T; ``L[t]`` drives stage t+1. Stage t of the closed loop therefore uses

    A_t = A[t-1], B_t = B[t-1], L_{t-1} = L[t-1], K_t = K[t-1], H_t = H[t], V_t = V[t-1], W_t = W[t],

because the control applied during stage t was computed from the estimate at t-1, and the
update that closes stage t observes x̄_t.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from .._util.arrays import float_array
from .._util.sealed import Sealed
from .lqg import (
    LinearModel,
    LqgController,
    _observation_noise_map,
    _per_stage,
    _require_finite,
    _stage_array,
    _sym,
    _symmetric_psd,
    check_dynamics,
    check_linear_model,
)

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------
# Closed loop


@dataclass(frozen=True)
class ClosedLoop(Sealed):
    """The joint (true state, estimate) dynamics under LQG feedback (model §6).

    y_t = (x̄_t, x̂_t) evolves as y_t = F_t y_{t-1} + G_t (m_t, n_t) for t = 1..T.

    Attributes
    ----------
    F : (T, 2n, 2n)
        ``F[t-1] = F_t``.
    G : (T, 2n, q+r)
        ``G[t-1] = G_t``; columns: process noise m (q), then observation noise n (r).
    n : int
        State dimension (the joint state has 2n components, x̄ first).
    q : int
        Process-noise size (the first q columns of G); the remaining r columns are observation noise.
    """

    F: Array
    G: Array
    n: int
    q: int

    @property
    def stages(self) -> int:
        """T, the number of stages."""
        return int(self.F.shape[0])


def closed_loop(A: Any, B: Any, V: Any, H: Any, W: Any, L: Any, K: Any) -> ClosedLoop:
    """Closed-loop matrices of the linear model under ū = L x̂ and the Kalman filter (model §6).

        F_t = [[A_t,           B_t L_{t-1}                     ],
               [K_t H_t A_t,   A_t + B_t L_{t-1} − K_t H_t A_t ]]
        G_t = [[V_t,           0      ],
               [K_t H_t V_t,   K_t W_t]]

    which follows from x̄_t = A_t x̄_{t-1} + B_t L_{t-1} x̂_{t-1} + V_t m_t,
    x̂⁻_t = (A_t + B_t L_{t-1}) x̂_{t-1} and x̂_t = x̂⁻_t + K_t (H_t x̄_t + W_t n_t − H_t x̂⁻_t).

    Parameters
    ----------
    A : (T, n, n)
        ``A[t-1] = A_t``.
    B : (T, n, m)
        ``B[t-1] = B_t``.
    V : (T, n, q)
        ``V[t-1] = V_t``.
    H : (T+1, p, n)
        ``H[t] = H_t`` (``H[0]`` unused).
    W : (T+1, p, r), (p, r) or None
        ``W[t] = W_t``; None for the identity.
    L : (T, m, n)
        LQR gains, ``L[t] = L_t``: stage t uses ``L[t-1]``.
    K : (T, n, p)
        Kalman gains, ``K[t-1] = K_t``.

    Returns
    -------
    ClosedLoop
        ``F`` (T, 2n, 2n), ``G`` (T, 2n, q+r).
    """
    A, B, T, n, m = check_dynamics(A, B)
    V = _stage_array("V", V, T)
    if V.shape[1] != n:
        raise ValueError(f"V: expected shape ({T}, {n}, q), got {V.shape}")
    H = _stage_array("H", H, T + 1)
    if H.shape[2] != n:
        raise ValueError(f"H: expected shape ({T + 1}, p, {n}), got {H.shape}")
    p = H.shape[1]
    W = _observation_noise_map(W, T, p)
    L = float_array("L", L, (T, m, n))
    K = float_array("K", K, (T, n, p))
    q, r = V.shape[2], W.shape[2]

    A_t, B_t, V_t, H_t, W_t = A, B, V, H[1:], W[1:]
    BL = B_t @ L  # B_t L_{t-1}
    KH = K @ H_t  # K_t H_t
    KHA = KH @ A_t
    F = np.zeros((T, 2 * n, 2 * n))
    F[:, :n, :n] = A_t
    F[:, :n, n:] = BL
    F[:, n:, :n] = KHA
    F[:, n:, n:] = A_t + BL - KHA
    G = np.zeros((T, 2 * n, q + r))
    G[:, :n, :q] = V_t
    G[:, n:, :q] = KH @ V_t
    G[:, n:, q:] = K @ W_t
    return ClosedLoop(F=F, G=G, n=n, q=q)


def closed_loop_of(controller: LqgController) -> ClosedLoop:
    """:func:`closed_loop` of an :class:`~needle_py.estimation.lqg.LqgController` on the model it was designed
    for."""
    if not isinstance(controller, LqgController):
        raise ValueError(f"controller: expected an LqgController, got {type(controller).__name__}")
    m = controller.model
    return closed_loop(m.A, m.B, m.V, m.H, m.W, controller.L, controller.K)


# ---------------------------------------------------------------------------------------------
# A-priori distributions


@dataclass(frozen=True)
class APriori(Sealed):
    """A-priori (before execution) distributions of the closed loop, stages 0..T.

    Attributes
    ----------
    mean : (T+1, n)
        Mean of the true state deviation x̄_t, Λ ŷ_t (the state itself is x*_t + mean[t]).
    cov : (T+1, n, n)
        Covariance of x̄_t, Λ R_t Λᵀ.
    joint_mean : (T+1, 2n)
        ŷ_t, mean of (x̄_t, x̂_t).
    joint_cov : (T+1, 2n, 2n)
        R_t, covariance of (x̄_t, x̂_t).
    """

    mean: Array
    cov: Array
    joint_mean: Array
    joint_cov: Array

    @property
    def estimate_mean(self) -> Array:
        """(T+1, n) mean of the estimate x̂_t."""
        n = self.mean.shape[1]
        return self.joint_mean[:, n:]

    @property
    def estimate_cov(self) -> Array:
        """(T+1, n, n) covariance of the estimate x̂_t."""
        n = self.mean.shape[1]
        return self.joint_cov[:, n:, n:]

    @property
    def error_cov(self) -> Array:
        """(T+1, n, n) covariance of the estimation error x̄_t − x̂_t (the Kalman P_t when the
        filter's model is the true one)."""
        n = self.mean.shape[1]
        R = self.joint_cov
        return _sym(R[:, :n, :n] - R[:, :n, n:] - R[:, n:, :n] + R[:, n:, n:])


def apriori(closed_loop: ClosedLoop, M: Any, N: Any, P0: Any, ybar0: Any = None) -> APriori:
    """Propagate the joint distribution of (x̄, x̂) through the closed loop (model §6).

        ŷ_t = F_t ŷ_{t-1},   R_t = F_t R_{t-1} F_tᵀ + G_t Q_t G_tᵀ,   Q_t = blockdiag(M_t, N_t),
        R_0 = diag(P_0, 0),

    and the marginal of the true state x̄_t ~ N(Λ ŷ_t, Λ R_t Λᵀ), Λ = [I 0].

    Parameters
    ----------
    closed_loop : ClosedLoop
        From :func:`closed_loop`, with q process-noise and r observation-noise columns in G.
    M : (q, q) or (T, q, q)
        Process-noise covariance, ``M[t-1] = M_t``.
    N : (r, r) or (T+1, r, r)
        Observation-noise covariance, ``N[t] = N_t`` (``N[0]`` unused).
    P0 : (n, n)
        Covariance of x̄_0; the estimate starts at the mean, x̂_0 = 0, so R_0 = diag(P_0, 0).
    ybar0 : (2n,), optional
        ŷ_0, the initial joint mean; default 0 (the plan starts where the nominal does).

    Returns
    -------
    APriori
    """
    if not isinstance(closed_loop, ClosedLoop):
        raise ValueError(f"closed_loop: expected a ClosedLoop, got {type(closed_loop).__name__}")
    F, G, n, T = closed_loop.F, closed_loop.G, closed_loop.n, closed_loop.stages
    q = closed_loop.q
    r = G.shape[2] - q
    M = _per_stage("M", M, T, q, q, psd="semi")
    N = _per_stage("N", N, T + 1, r, r, psd="semi")
    P0 = float_array("P0", P0, (n, n))
    _symmetric_psd("P0", P0[None])
    y = np.zeros(2 * n) if ybar0 is None else float_array("ybar0", ybar0, (2 * n,))

    joint_mean = np.zeros((T + 1, 2 * n))
    joint_cov = np.zeros((T + 1, 2 * n, 2 * n))
    joint_mean[0] = y
    joint_cov[0, :n, :n] = _sym(P0)
    # Overflow (an unstable system over a long horizon) is reported below as a RuntimeError.
    with np.errstate(over="ignore", invalid="ignore"):
        for t in range(1, T + 1):
            f, g = F[t - 1], G[t - 1]
            Q = scipy.linalg.block_diag(M[t - 1], N[t])
            joint_mean[t] = f @ joint_mean[t - 1]
            # Symmetrise each step: rounding otherwise accumulates an antisymmetric part over stages.
            joint_cov[t] = _sym(f @ joint_cov[t - 1] @ f.T + g @ Q @ g.T)
            _require_finite("joint_mean", joint_mean[t])
            _require_finite("joint_cov", joint_cov[t])
    return APriori(
        mean=joint_mean[:, :n].copy(),
        cov=joint_cov[:, :n, :n].copy(),
        joint_mean=joint_mean,
        joint_cov=joint_cov,
    )


def apriori_of(controller: LqgController, ybar0: Any = None) -> APriori:
    """A-priori distributions of an :class:`~needle_py.estimation.lqg.LqgController` on the model it was
    designed for (:func:`closed_loop_of` then :func:`apriori`)."""
    loop = closed_loop_of(controller)  # checks that it is an LqgController
    m = controller.model
    return apriori(loop, m.M, m.N, m.P0, ybar0)


# ---------------------------------------------------------------------------------------------
# Noise models


@dataclass(frozen=True)
class UncertainLinearization(Sealed):
    """A plan's linearisation with the covariances of its uncertainty: what both noise models are
    built from (model §5, §6).

    The constructor takes arrays, checks them and stores them in the layouts below (W and
    ``cov_imaging`` per stage); a wrong shape or covariance raises ValueError naming the field.

    Attributes
    ----------
    A : (T, n, n)
        ``A[t-1] = A_t``.
    B : (T, n, m)
        ``B[t-1] = B_t``.
    S : (T, n, n_p)
        Effect of the persistent-parameter deviation s̄_p on stage t, x̄_t = … + S_t s̄_p;
        ``S[t-1] = S_t = Φ_t − A_t Φ_{t-1}`` with Φ_t = ∂x_t/∂s_p from whole rollouts (model §5,
        which writes the same quantity with stage indices shifted by one).
    V : (T, n, n_a)
        Effect of the actuation noise s_a, ``V[t-1] = V_t``.
    H : (T+1, p, n)
        ``H[t] = H_t``.
    Hs : (T+1, p, n_p) or None
        Direct effect of s̄_p on the observation, z̄_t = H_t x̄_t + H^s_t s̄_p + …,
        ``Hs[t] = Ψ_t − H_t Φ_t`` (model §5); None (the tissue sensor) for zero.
    W : (T+1, p, r)
        Imaging-noise map; given as (p, r) for every stage, or None for the identity.
    cov_sp : (n_p, n_p)
        Covariance of s_p (log-space deviations, model §4).
    cov_sa : (n_a, n_a)
        Covariance of s_a.
    cov_imaging : (T+1, r, r)
        Imaging-noise covariance N; given as (r, r) for every stage.
    P0 : (n, n)
        Initial tip-pose (state) covariance.
    """

    A: Array
    B: Array
    S: Array
    V: Array
    H: Array
    Hs: Array | None
    W: Array | None
    cov_sp: Array
    cov_sa: Array
    cov_imaging: Array
    P0: Array

    def __post_init__(self) -> None:
        A, B, T, n, _ = check_dynamics(self.A, self.B)
        S = _stage_array("S", self.S, T)
        if S.shape[1] != n:
            raise ValueError(f"S: expected shape ({T}, {n}, n_p), got {S.shape}")
        n_p = S.shape[2]
        V = _stage_array("V", self.V, T)
        if V.shape[1] != n:
            raise ValueError(f"V: expected shape ({T}, {n}, n_a), got {V.shape}")
        n_a = V.shape[2]
        H = _stage_array("H", self.H, T + 1)
        if H.shape[2] != n:
            raise ValueError(f"H: expected shape ({T + 1}, p, {n}), got {H.shape}")
        p = H.shape[1]
        Hs = None if self.Hs is None else float_array("Hs", self.Hs, (T + 1, p, n_p))
        W = _observation_noise_map(self.W, T, p)
        r = W.shape[2]
        cov_sp = float_array("cov_sp", self.cov_sp, (n_p, n_p))
        cov_sa = float_array("cov_sa", self.cov_sa, (n_a, n_a))
        cov_imaging = _per_stage("cov_imaging", self.cov_imaging, T + 1, r, r, psd="semi")
        P0 = float_array("P0", self.P0, (n, n))
        _symmetric_psd("P0", P0[None])
        _symmetric_psd("cov_sp", cov_sp[None])
        _symmetric_psd("cov_sa", cov_sa[None])
        checked = {
            "A": A,
            "B": B,
            "S": S,
            "V": V,
            "H": H,
            "Hs": Hs,
            "W": W,
            "cov_sp": cov_sp,
            "cov_sa": cov_sa,
            "cov_imaging": cov_imaging,
            "P0": P0,
        }
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    @property
    def stages(self) -> int:
        """T, the number of stages."""
        return int(self.A.shape[0])

    @property
    def n(self) -> int:
        """Physical state dimension."""
        return int(self.A.shape[1])


def _uncertain(lin: Any) -> UncertainLinearization:
    if not isinstance(lin, UncertainLinearization):
        raise ValueError(f"lin: expected an UncertainLinearization, got {type(lin).__name__}")
    return lin


def per_stage_model(lin: UncertainLinearization) -> LinearModel:
    """The published noise model: s_p treated as noise redrawn at every stage (model §6).

        V_t ← [S_t  V_t],  M = blockdiag(Cov s_p, Cov s_a),
        W_t ← [W_t  H^s_t],  N ← blockdiag(N, Cov s_p),

    so that W N Wᵀ = W N_img Wᵀ + H^s Cov(s_p) H^sᵀ: model §6's N ← N + H^s Cov(s_p) H^sᵀ, written
    so that it holds for any W. The s_p seen by the observation is independent of the one in the
    process noise and of every other stage's (that is what "joins the imaging noise" means).
    Without H^s (the tissue sensor) W and N stay as given.

    Parameters
    ----------
    lin : UncertainLinearization

    Returns
    -------
    LinearModel
        n = n_x (no augmentation), q = n_p + n_a, r += n_p if ``lin.Hs`` is given.
    """
    lin = _uncertain(lin)
    V = np.concatenate([lin.S, lin.V], axis=2)
    M = scipy.linalg.block_diag(lin.cov_sp, lin.cov_sa)
    if lin.Hs is None:
        W, N = lin.W, lin.cov_imaging
    else:
        W = np.concatenate([lin.W, lin.Hs], axis=2)
        N = np.stack([scipy.linalg.block_diag(lin.cov_imaging[t], lin.cov_sp) for t in range(lin.stages + 1)])
    return dataclasses.replace(check_linear_model(lin.A, lin.B, V, lin.H, W, M, N, lin.P0), n_x=lin.n)


def persistent_model(lin: UncertainLinearization) -> LinearModel:
    """The physical noise model: s_p drawn once per insertion and estimated as part of the state
    (model §6).

        x ← [x; s̄_p],  A ← [[A, S], [0, I]],  B ← [B; 0],  V ← [V; 0],  H ← [H, H^s],
        P_0 ← blockdiag(P_0, Cov s_p),  M = Cov s_a,  N = imaging noise.

    Parameters
    ----------
    lin : UncertainLinearization
        Without H^s (the tissue sensor) the parameters are not observed directly: H^s = 0.

    Returns
    -------
    LinearModel
        n = n_x + n_p (``n_x`` records the physical part), q = n_a, r as W.
    """
    lin = _uncertain(lin)
    T, n = lin.stages, lin.n
    n_p, m, n_a, p = lin.S.shape[2], lin.B.shape[2], lin.V.shape[2], lin.H.shape[1]
    A = np.zeros((T, n + n_p, n + n_p))
    A[:, :n, :n] = lin.A
    A[:, :n, n:] = lin.S
    A[:, n:, n:] = np.eye(n_p)
    B = np.concatenate([lin.B, np.zeros((T, n_p, m))], axis=1)
    V = np.concatenate([lin.V, np.zeros((T, n_p, n_a))], axis=1)
    Hs = np.zeros((T + 1, p, n_p)) if lin.Hs is None else lin.Hs
    H = np.concatenate([lin.H, Hs], axis=2)
    P0 = scipy.linalg.block_diag(lin.P0, lin.cov_sp)
    return dataclasses.replace(check_linear_model(A, B, V, H, lin.W, lin.cov_sa, lin.cov_imaging, P0), n_x=n)
