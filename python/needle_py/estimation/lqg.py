"""LQG design for a linearised plan: finite-horizon LQR gains and Kalman gains (model §6).

Everything here takes plain numpy arrays, so it works for any time-varying linear system

    x̄_t = A_t x̄_{t-1} + B_t ū_{t-1} + V_t m_t,     m_t ~ N(0, M_t),    t = 1..T
    z̄_t = H_t x̄_t + W_t n_t,                       n_t ~ N(0, N_t),

with deviations x̄ = x − x*, ū = u − u*, z̄ = z − h[x*, 0] from a nominal plan.

Index convention (fixed here, used by :mod:`needle_py.estimation.lqgmp` too)
-----------------------------------------------------------------
Stage t = 1..T maps the deviation at t-1 to t and is stored at array index t-1:
``A[t-1] = A_t``, ``B[t-1] = B_t``, ``V[t-1] = V_t``, ``M[t-1] = M_t``.
Observations exist at t = 0..T and are stored at index t: ``H[t] = H_t``, ``W[t] = W_t``,
``N[t] = N_t``. The control ū_t = L_t x̂_t (t = 0..T-1) is applied after the estimate at t and
moves the state to t+1 through A_{t+1}, B_{t+1}; it is stored at ``L[t]``, so ``L[t]`` is
designed with ``A[t], B[t]`` — the same array index as the dynamics it drives. The Kalman gain
K_t (t = 1..T) is stored at ``K[t-1]``. There is no measurement update at t = 0: the estimate
starts at the mean, x̂_0 = 0 with error covariance P_0 (model §6, R_0 = diag(P_0, 0)), so H_0,
W_0 and N_0 are accepted, for a uniform per-stage layout, but not used.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from .._util.arrays import float_array, integer, real_number
from .._util.sealed import Sealed

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------
# Input checks


def _stage_array(name: str, value: Any, T: int) -> Array:
    """``value`` as (T, a, b), finite; raises ValueError naming ``name``."""
    arr = float_array(name, value, (None, None, None))
    if arr.shape[0] != T:
        raise ValueError(f"{name}: expected {T} stages along the first axis, got shape {arr.shape}")
    return arr


def _per_stage(
    name: str, value: Any, count: int, rows: int, cols: int, psd: Literal["semi", "definite"] | None = None
) -> Array:
    """A matrix that is either constant, (rows, cols), or given per stage, (count, rows, cols);
    returned as (count, rows, cols). ``psd`` also checks it is symmetric positive (semi)definite."""
    try:
        ndim = np.ndim(value)
    except Exception as err:  # ragged lists and the like
        raise ValueError(f"{name}: not an array ({err})") from None
    if ndim == 2:
        arr = float_array(name, value, (rows, cols))
        if psd is not None:
            _symmetric_psd(name, arr[None], definite=psd == "definite")
        return np.ascontiguousarray(np.broadcast_to(arr, (count, rows, cols)))
    if ndim == 3:
        arr = float_array(name, value, (count, rows, cols))
        if psd is not None:
            _symmetric_psd(name, arr, definite=psd == "definite")
        return arr
    raise ValueError(
        f"{name}: expected shape ({rows}, {cols}) or ({count}, {rows}, {cols}), got {np.shape(value)}"
    )


def _symmetric_psd(name: str, mats: Array, *, definite: bool = False) -> None:
    """Raise ValueError naming ``name`` unless every matrix of ``mats`` (k, a, a) is symmetric and
    positive semidefinite (definite: positive definite), up to a tolerance relative to its size."""
    for k, mat in enumerate(mats):
        where = f"{name}[{k}]" if len(mats) > 1 else name
        scale = max(float(np.abs(mat).max(initial=0.0)), np.finfo(float).tiny)
        if not np.allclose(mat, mat.T, rtol=1e-9, atol=1e-12 * scale):
            raise ValueError(f"{where}: not symmetric")
        eig_min = float(np.linalg.eigvalsh(0.5 * (mat + mat.T)).min(initial=np.inf))
        if definite and eig_min <= 1e-12 * scale:
            raise ValueError(f"{where}: not positive definite (smallest eigenvalue {eig_min:.3g})")
        if eig_min < -1e-9 * scale:
            raise ValueError(f"{where}: not positive semidefinite (smallest eigenvalue {eig_min:.3g})")


def _observation_noise_map(W: Any, T: int, p: int) -> Array:
    """W as (T+1, p, r); None means the identity (r = p), a (p, r) matrix the same at every stage."""
    if W is None:
        return np.ascontiguousarray(np.broadcast_to(np.eye(p), (T + 1, p, p)))
    if np.ndim(W) == 2:
        W = float_array("W", W, (p, None))
        return np.ascontiguousarray(np.broadcast_to(W, (T + 1, *W.shape)))
    W = _stage_array("W", W, T + 1)
    if W.shape[1] != p:
        raise ValueError(f"W: expected {p} rows (the observation size of H), got shape {W.shape}")
    return W


def check_dynamics(A: Any, B: Any) -> tuple[Array, Array, int, int, int]:
    """A (T, n, n) and B (T, n, m) of at least one stage, as float arrays, with T, n, m."""
    A = float_array("A", A, (None, None, None))
    T, n = A.shape[0], A.shape[1]
    if T < 1:
        raise ValueError("A: need at least one stage")
    if A.shape[2] != n:
        raise ValueError(f"A: expected square stage matrices (T, n, n), got shape {A.shape}")
    B = _stage_array("B", B, T)
    if B.shape[1] != n:
        raise ValueError(f"B: expected shape ({T}, {n}, m), got {B.shape}")
    return A, B, T, n, B.shape[2]


def _sym(mat: Array) -> Array:
    return 0.5 * (mat + np.swapaxes(mat, -1, -2))


def _require_finite(name: str, value: Array) -> Array:
    # Inputs are finite, so this only trips on overflow (a wildly unstable system over a long horizon).
    if not np.all(np.isfinite(value)):
        raise RuntimeError(
            f"{name}: overflowed to NaN or infinity (is the system unstable over this horizon?)"
        )
    return value


# ---------------------------------------------------------------------------------------------
# The linear model shared by lqg and lqgmp


@dataclass(frozen=True)
class LinearModel(Sealed):
    """A time-varying linear(ised) model with Gaussian noise, in the layout of this module.

    Built by :func:`check_linear_model` (which validates the arrays), e.g. through
    :func:`needle_py.estimation.lqgmp.per_stage_model` or :func:`needle_py.estimation.lqgmp.persistent_model`; consumed
    by :func:`design_lqg` and the LQG-MP functions.

    Attributes
    ----------
    A : (T, n, n)
        ``A[t-1] = A_t``, stage t maps x̄_{t-1} to x̄_t.
    B : (T, n, m)
        ``B[t-1] = B_t``.
    V : (T, n, q)
        Process-noise map, ``V[t-1] = V_t``.
    H : (T+1, p, n)
        Observation matrix, ``H[t] = H_t`` (``H[0]`` unused: no update at t = 0).
    W : (T+1, p, r)
        Observation-noise map, ``W[t] = W_t``.
    M : (T, q, q)
        Process-noise covariance per stage.
    N : (T+1, r, r)
        Observation-noise covariance per stage (``N[0]`` unused).
    P0 : (n, n)
        Covariance of the initial state deviation x̄_0 (its mean is 0).
    n_x : int
        How many leading state components are the physical state, 1 … n; the rest (n − n_x) are
        augmented parameters (the persistent model's s_p).
    """

    A: Array
    B: Array
    V: Array
    H: Array
    W: Array
    M: Array
    N: Array
    P0: Array
    n_x: int

    def __post_init__(self) -> None:
        # The arrays are checked by check_linear_model; n_x also changes by dataclasses.replace.
        integer("n_x", self.n_x, minimum=1, maximum=self.n)

    @property
    def stages(self) -> int:
        """T, the number of stages."""
        return int(self.A.shape[0])

    @property
    def n(self) -> int:
        """State dimension, including augmented parameters."""
        return int(self.A.shape[1])


def check_linear_model(A: Any, B: Any, V: Any, H: Any, W: Any, M: Any, N: Any, P0: Any) -> LinearModel:
    """Validate the arrays of a linear model and return them as a :class:`LinearModel` whose state
    is all physical (``n_x = n``; an augmented model sets ``n_x`` with ``dataclasses.replace``).

    Shapes as in :class:`LinearModel`; additionally M may be (q, q), N (r, r) and W (p, r), the same
    at every stage; W may be None (identity) and B None (no controls, for the filter alone).
    Raises ValueError naming the offending argument.
    """
    A = float_array("A", A, (None, None, None))
    T, n = A.shape[0], A.shape[1]
    if T < 1:
        raise ValueError("A: need at least one stage")
    if A.shape[2] != n:
        raise ValueError(f"A: expected square stage matrices (T, n, n), got shape {A.shape}")
    B = np.zeros((T, n, 0)) if B is None else _stage_array("B", B, T)
    if B.shape[1] != n:
        raise ValueError(f"B: expected shape ({T}, {n}, m), got {B.shape}")
    V = _stage_array("V", V, T)
    if V.shape[1] != n:
        raise ValueError(f"V: expected shape ({T}, {n}, q), got {V.shape}")
    H = _stage_array("H", H, T + 1)
    if H.shape[2] != n:
        raise ValueError(f"H: expected shape ({T + 1}, p, {n}), got {H.shape}")
    W = _observation_noise_map(W, T, H.shape[1])
    q, r = V.shape[2], W.shape[2]
    M = _per_stage("M", M, T, q, q, psd="semi")
    N = _per_stage("N", N, T + 1, r, r, psd="semi")
    P0 = float_array("P0", P0, (n, n))
    _symmetric_psd("P0", P0[None])
    return LinearModel(A=A, B=B, V=V, H=H, W=W, M=M, N=N, P0=P0, n_x=n)


# ---------------------------------------------------------------------------------------------
# LQR


@dataclass(frozen=True)
class LqrGains(Sealed):
    """Finite-horizon LQR solution.

    Attributes
    ----------
    L : (T, m, n)
        Feedback gains, ū_t = L_t x̂_t, ``L[t] = L_t`` for t = 0..T-1 (designed with ``A[t], B[t]``).
    cost_to_go : (T+1, n, n)
        The Riccati cost-to-go matrices S_t of model §6 (not the sensitivity S of §5),
        ``cost_to_go[t] = S_t``; ``cost_to_go[T] = C_T``. The optimal cost from a deviation x̄ at t
        is x̄ᵀ S_t x̄.
    """

    L: Array
    cost_to_go: Array


def lqr_gains(A: Any, B: Any, C: Any, D: Any) -> LqrGains:
    """Time-varying finite-horizon LQR gains by the backward Riccati recursion (model §6).

    Minimises Σ_{t=0}^{T} x̄_tᵀ C_t x̄_t + Σ_{t=0}^{T-1} ū_tᵀ D_t ū_t subject to
    x̄_{t+1} = A_{t+1} x̄_t + B_{t+1} ū_t:

        S_T = C_T,
        L_t = −(B_{t+1}ᵀ S_{t+1} B_{t+1} + D_t)⁻¹ B_{t+1}ᵀ S_{t+1} A_{t+1},
        S_t = C_t + A_{t+1}ᵀ S_{t+1} A_{t+1} + A_{t+1}ᵀ S_{t+1} B_{t+1} L_t.

    Parameters
    ----------
    A : (T, n, n)
        ``A[t-1] = A_t`` (stage t maps the deviation at t-1 to t).
    B : (T, n, m)
        ``B[t-1] = B_t``.
    C : (n, n) or (T+1, n, n)
        State weight, symmetric positive semidefinite; per stage ``C[t]`` weighs x̄_t.
    D : (m, m) or (T, m, m)
        Control weight, symmetric positive definite; per stage ``D[t]`` weighs ū_t.

    Returns
    -------
    LqrGains
        ``L`` (T, m, n) with ``L[t]`` designed from ``A[t], B[t]``, and ``cost_to_go`` (T+1, n, n).

    Raises
    ------
    ValueError
        Wrong shapes, NaN/inf, C not symmetric PSD, D not symmetric PD (the message names the
        argument).
    """
    A, B, T, n, m = check_dynamics(A, B)
    C = _per_stage("C", C, T + 1, n, n, psd="semi")
    D = _per_stage("D", D, T, m, m, psd="definite")

    L = np.zeros((T, m, n))
    S = np.zeros((T + 1, n, n))
    S[T] = _sym(C[T])
    # Overflow (an unstable system over a long horizon) is reported below as a RuntimeError.
    with np.errstate(over="ignore", invalid="ignore"):
        for t in range(T - 1, -1, -1):
            a, b, s_next = A[t], B[t], S[t + 1]
            sb = s_next @ b
            # BᵀSB + D is symmetric PD because S is PSD and D is PD: a Cholesky solve, no inverse.
            L[t] = -scipy.linalg.solve(b.T @ sb + D[t], sb.T @ a, assume_a="pos")
            S[t] = _require_finite("cost_to_go", _sym(C[t] + a.T @ s_next @ a + a.T @ sb @ L[t]))
    return LqrGains(L=_require_finite("L", L), cost_to_go=S)


# ---------------------------------------------------------------------------------------------
# Kalman filter


@dataclass(frozen=True)
class KalmanGains(Sealed):
    """Time-varying Kalman filter gains and error covariances.

    Attributes
    ----------
    K : (T, n, p)
        ``K[t-1] = K_t``, the gain of the update at stage t = 1..T.
    P_prior : (T+1, n, n)
        P⁻_t, error covariance after the prediction of stage t; ``P_prior[0] = P_0``.
    P_post : (T+1, n, n)
        P_t, error covariance after the update of stage t; ``P_post[0] = P_0`` (no update at 0).
    """

    K: Array
    P_prior: Array
    P_post: Array


def _innovation_solve(S_inn: Array, rhs: Array) -> Array:
    """S_inn⁺ rhs for a symmetric PSD innovation covariance.

    A singular innovation covariance (noise-free observations of directions the filter already
    knows exactly, e.g. P_0 = 0 with no measurement noise) has the pseudo-inverse as its correct
    gain: the innovation then lies in S's range almost surely, and K = P⁻Hᵀ S⁺ is the conditional
    mean of a Gaussian with singular covariance. Cholesky first, pseudo-inverse on failure.
    """
    try:
        factor = scipy.linalg.cho_factor(S_inn, lower=True, check_finite=False)
        sol = scipy.linalg.cho_solve(factor, rhs, check_finite=False)
        # A Cholesky of a barely-PD matrix can succeed with a huge, meaningless solve.
        if np.all(np.isfinite(sol)) and np.linalg.cond(S_inn) < 1e12:
            return sol
    except np.linalg.LinAlgError:
        pass
    return scipy.linalg.pinvh(S_inn, rtol=1e-12) @ rhs


def kalman_gains(A: Any, V: Any, M: Any, H: Any, W: Any, N: Any, P0: Any) -> KalmanGains:
    """Time-varying Kalman gains of the linear model (model §6).

    For t = 1..T:

        P⁻_t = A_t P_{t-1} A_tᵀ + V_t M_t V_tᵀ
        K_t  = P⁻_t H_tᵀ (H_t P⁻_t H_tᵀ + W_t N_t W_tᵀ)⁺
        P_t  = (I − K_t H_t) P⁻_t (I − K_t H_t)ᵀ + K_t W_t N_t W_tᵀ K_tᵀ     (Joseph form)

    The Joseph form equals (I − K H) P⁻ for the optimal gain but stays symmetric PSD in floating
    point, which the a-priori distributions downstream need. There is no update at t = 0: the
    estimate starts at the mean with covariance P_0 (model §6, R_0 = diag(P_0, 0)).

    A singular innovation covariance is handled with its pseudo-inverse (see below), so zero
    measurement noise and singular P_0 give finite, correct gains.

    Parameters
    ----------
    A : (T, n, n)
        ``A[t-1] = A_t``.
    V : (T, n, q)
        Process-noise map, ``V[t-1] = V_t``.
    M : (q, q) or (T, q, q)
        Process-noise covariance (symmetric PSD), per stage ``M[t-1] = M_t``.
    H : (T+1, p, n)
        ``H[t] = H_t``; ``H[0]`` is not used.
    W : (T+1, p, r), (p, r) or None
        Observation-noise map, ``W[t] = W_t`` (a (p, r) matrix for all stages); None for the
        identity (r = p).
    N : (r, r) or (T+1, r, r)
        Observation-noise covariance (symmetric PSD), per stage ``N[t] = N_t``.
    P0 : (n, n)
        Initial error covariance (symmetric PSD; may be singular).

    Returns
    -------
    KalmanGains
        ``K`` (T, n, p), ``P_prior`` and ``P_post`` (T+1, n, n).

    Raises
    ------
    ValueError
        Wrong shapes, NaN/inf, non-symmetric or indefinite covariances (naming the argument).
    """
    model = check_linear_model(A, None, V, H, W, M, N, P0)
    A, V, H, W, M, N = model.A, model.V, model.H, model.W, model.M, model.N
    T, n, p = model.stages, model.n, H.shape[1]

    K = np.zeros((T, n, p))
    P_prior = np.zeros((T + 1, n, n))
    P_post = np.zeros((T + 1, n, n))
    P_prior[0] = P_post[0] = _sym(model.P0)
    eye = np.eye(n)
    # Overflow (an unstable system over a long horizon) is reported below as a RuntimeError.
    with np.errstate(over="ignore", invalid="ignore"):
        for t in range(1, T + 1):
            a, v, h, w = A[t - 1], V[t - 1], H[t], W[t]
            prior = _require_finite("P_prior", _sym(a @ P_post[t - 1] @ a.T + v @ M[t - 1] @ v.T))
            obs_noise = _sym(w @ N[t] @ w.T)
            innovation = _sym(h @ prior @ h.T + obs_noise)
            # K = P⁻Hᵀ S⁺, computed as (S⁺ H P⁻)ᵀ with S symmetric.
            gain = _innovation_solve(innovation, h @ prior).T
            i_kh = eye - gain @ h
            K[t - 1] = gain
            P_prior[t] = prior
            P_post[t] = _sym(i_kh @ prior @ i_kh.T + gain @ obs_noise @ gain.T)
    return KalmanGains(
        K=_require_finite("K", K),
        P_prior=_require_finite("P_prior", P_prior),
        P_post=_require_finite("P_post", P_post),
    )


# ---------------------------------------------------------------------------------------------
# Cost weights


class QuadraticCost(NamedTuple):
    """LQR weights: C (n, n) on the state deviation, D (m, m) on the control deviation."""

    C: Array
    D: Array


def tissue_cost(
    n_x: int = 4,
    n_p: int = 0,
    position_weight: float = 1.0,
    heading_weight: float = 100.0,
    control_weights: Any = (1.0, 0.1),
) -> QuadraticCost:
    """LQR weights that make the needle follow its plan in the tissue frame (model §6).

    The reduced state is x = (P_tip (2), Θ, L, …) in the tissue's material frame (model §4);
    C weighs the tip position and heading deviations, and gives no weight to the inserted length
    L, to any further physical components, or to the n_p augmented parameters of the persistent
    model (they cannot be steered; the controller reacts to them only through the tip). The cost
    is dimensionless:

    - ``position_weight`` [1/mm²]: 1 mm of tip deviation costs 1.
    - ``heading_weight`` [1/rad²]: a heading error θ turns into a lateral error of about ℓθ after
      a lever arm ℓ of inserted length; the default 100 = (10 mm)² · 1/mm² uses ℓ = 10 mm, about
      five 2 mm stages, the distance over which a heading error is still correctable.
    - ``control_weights`` (δ [1/mm²], c [1]): a millimetre of extra insertion costs like a
      millimetre of tip error; a full-range curvature swing (``|c̄|`` = 1) costs like a 0.3 mm tip
      error, about the imaging noise, so the controller uses the curvature range on real
      deviations without chasing noise.

    Parameters
    ----------
    n_x : int
        Physical state size, at least 3 (position x, y and heading first).
    n_p : int
        Augmented parameters after the physical state (persistent model), zero weight.
    position_weight, heading_weight : float
        Non-negative weights, see above.
    control_weights : (m,)
        Positive weights of the control deviations, in the order of u (δ mm, c).

    Returns
    -------
    QuadraticCost
        ``C`` (n_x + n_p, n_x + n_p) diagonal PSD, ``D`` (m, m) diagonal PD; unpacks as (C, D).
    """
    integer("n_x", n_x, minimum=3)
    integer("n_p", n_p, minimum=0)
    pw = real_number("position_weight", position_weight)
    hw = real_number("heading_weight", heading_weight)
    if pw < 0:
        raise ValueError(f"position_weight: expected ≥ 0, got {pw}")
    if hw < 0:
        raise ValueError(f"heading_weight: expected ≥ 0, got {hw}")
    cw = float_array("control_weights", control_weights, (None,))
    if cw.size == 0 or np.any(cw <= 0):
        raise ValueError(f"control_weights: expected positive weights, got {cw.tolist()}")
    diag = np.zeros(int(n_x) + int(n_p))
    diag[:3] = (pw, pw, hw)
    return QuadraticCost(C=np.diag(diag), D=np.diag(cw))


# ---------------------------------------------------------------------------------------------
# LQG controller


@dataclass(frozen=True)
class LqgController(Sealed):
    """An LQG controller for one plan: the model it was designed for and its gains.

    ū_t = L_t x̂_t, with x̂ from the Kalman filter x̂⁻_t = A_t x̂_{t-1} + B_t ū_{t-1},
    x̂_t = x̂⁻_t + K_t (z̄_t − H_t x̂⁻_t), x̂_0 = 0.

    Attributes
    ----------
    model : LinearModel
        The model the gains were designed for (A, B, V, H, W, M, N, P0, n_x).
    L : (T, m, n)
        LQR gains, ``L[t] = L_t`` for t = 0..T-1.
    K : (T, n, p)
        Kalman gains, ``K[t-1] = K_t`` for t = 1..T.
    cost_to_go : (T+1, n, n)
        LQR cost-to-go S_t (:attr:`LqrGains.cost_to_go`).
    P_post : (T+1, n, n)
        Kalman posterior error covariances, ``P_post[0] = P0``.
    plan_id : str or None
        Identifier or fingerprint of the plan the model linearises, to catch a controller used
        with the wrong plan.
    """

    model: LinearModel
    L: Array
    K: Array
    cost_to_go: Array
    P_post: Array
    plan_id: str | None = None


def design_lqg(model: LinearModel, C: Any, D: Any, plan_id: str | None = None) -> LqgController:
    """Design the LQG controller of a linear model: LQR gains and Kalman gains (model §6).

    Parameters
    ----------
    model : LinearModel
        From :func:`check_linear_model` or :mod:`needle_py.estimation.lqgmp`'s noise models.
    C : (n, n) or (T+1, n, n)
        LQR state weight, e.g. from :func:`tissue_cost`.
    D : (m, m) or (T, m, m)
        LQR control weight.
    plan_id : str, optional
        Identifier of the plan, stored on the controller.

    Returns
    -------
    LqgController
    """
    if not isinstance(model, LinearModel):
        raise ValueError(f"model: expected a LinearModel, got {type(model).__name__}")
    if plan_id is not None and not isinstance(plan_id, str):
        raise ValueError(f"plan_id: expected a string or None, got {type(plan_id).__name__}")
    lqr = lqr_gains(model.A, model.B, C, D)
    kf = kalman_gains(model.A, model.V, model.M, model.H, model.W, model.N, model.P0)
    return LqgController(
        model=model, L=lqr.L, K=kf.K, cost_to_go=lqr.cost_to_go, P_post=kf.P_post, plan_id=plan_id
    )
