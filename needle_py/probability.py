"""Probability of success of a closed-loop plan (DESIGN §7), generic part.

The closed loop is given as plain arrays, as LQG-MP produces them (DESIGN §6): the joint vector
ŷ = (x̄, x̂) of the true-state deviation and its estimate, of size N = 2n,

    ŷ_t = F_t ŷ_{t−1} + G_t w_t,   w_t ~ N(0, Q_t),   ŷ_0 ~ N(y0, R0),

and success requires ``a_iᵀ x̄_t ≤ b_i`` for every constraint of every stage t = 0 … T, where
x̄ = Λŷ, Λ = [I 0], is the true-state part; a constraint is lifted to the joint space as ã = [a; 0].
Optionally the final x̄_T must also lie in a target region, whose Gaussian mass the caller integrates.

Three estimates on the same inputs:

``"truncated"``
    Patil, van den Berg, Alterovitz, "Estimating probability of collision for safe motion planning
    under Gaussian motion and sensing uncertainty", ICRA 2012: the joint distribution is propagated
    conditioned on no collision so far, each stage truncated by its constraints (DESIGN §7 step 2,
    with the paper's two sign typos corrected) and the stage factors multiplied.
``"boole"``
    Unconditional Boole bound 1 − Σ_t Σ_i P(a_iᵀx̄_t > b_i) on the a-priori distributions.
``"lqgmp"``
    The LQG-MP estimate (van den Berg, Abbeel, Goldberg, RSS 2010 / IJRR 2011): independent stages,
    each scored by the χ-distribution of the number of standard deviations to the nearest constraint.

The needle-specific constraint builder (obstacle polygons, local convexification in the frame of the
tip-position Cholesky factor) passes a callable ``constraints(t, mean, cov)`` so that it can see the
current conditional distribution of x̄_t.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.special import gammainc, log_ndtr, ndtr

from ._arrays import float_array

Method = Literal["truncated", "boole", "lqgmp"]

#: ``(a (k, n_x), b (k,))`` or None for a stage without constraints.
StageConstraints = tuple[Any, Any] | None
#: ``constraints(t, mean (n_x,), cov (n_x, n_x)) -> (a, b) or None``.
ConstraintFn = Callable[[int, NDArray[np.float64], NDArray[np.float64]], StageConstraints]
#: ``mass(mean (n_x,), cov (n_x, n_x)) -> float`` in [0, 1].
TargetMass = Callable[[NDArray[np.float64], NDArray[np.float64]], float]

_METHODS = ("truncated", "boole", "lqgmp")
# Relative tolerance for PSD-ness of the inputs and for "no variance along a" (round-off level).
_PSD_RTOL = 1e-9
_DETERMINISTIC_RTOL = 1e-13
# Below α = −5 the Mills ratio comes from its continued fraction, where 1 − αλ − λ² would cancel.
_ALPHA_CF = -5.0
_CF_TERMS = 60
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class ProbabilityResult:
    """Estimated probability of success of a closed-loop plan.

    Attributes
    ----------
    probability : float
        Estimated probability of success, in [0, 1] (never NaN).
    stage_factors : (T+1,)
        Factor of each stage: Π_i Φ(α_i) (``"truncated"``), its Boole form 1 − Σ_i (1 − Φ(α_i))
        (``"boole"``, and ``"truncated"`` with ``boole=True``), or the χ factor (``"lqgmp"``).
        Stage 0 is the initial state.
    method : str
        ``"truncated"``, ``"boole"`` or ``"lqgmp"``.
    time_s : float
        Wall time of the estimate.
    conditional_means : (T+1, n_x)
        Mean of x̄_t after stage t, conditioned on success up to and including t for
        ``"truncated"``; the a-priori mean otherwise.
    conditional_covs : (T+1, n_x, n_x)
        The matching covariances of x̄_t.
    target_factor : float
        Mass of the final distribution inside the target (1.0 without a target).
    """

    probability: float
    stage_factors: NDArray[np.float64]
    method: str
    time_s: float
    conditional_means: NDArray[np.float64]
    conditional_covs: NDArray[np.float64]
    target_factor: float = 1.0


def success_probability_linear(
    F: Any,
    G: Any,
    Q: Any,
    R0: Any,
    constraints: Sequence[StageConstraints] | ConstraintFn,
    y0: Any = None,
    method: Method = "truncated",
    target: TargetMass | None = None,
    n_x: int | None = None,
    boole: bool = False,
    dof: int = 2,
) -> ProbabilityResult:
    """Probability that a linear-Gaussian closed loop satisfies linear constraints at every stage.

    Parameters
    ----------
    F : (T, N, N)
        Joint transition, ŷ_t = F_t ŷ_{t−1} + G_t w_t (DESIGN §6), N = 2n for ŷ = (x̄, x̂).
    G : (T, N, q)
        Joint noise input.
    Q : (q, q) or (T, q, q)
        Noise covariance, symmetric PSD (DESIGN §6: Q = diag(M, N)).
    R0 : (N, N)
        Initial joint covariance, symmetric PSD, typically diag(P_0, 0).
    constraints : sequence of T+1 ``(a (k_t, n_x), b (k_t,))`` or None, or a callable
        Stage t (t = 0 is the initial state, constraints there are allowed) succeeds when
        ``a @ x̄_t <= b`` row-wise; k_t may be 0. A callable ``constraints(t, mean, cov)`` is called
        at each stage with the mean (n_x,) and covariance (n_x, n_x) of x̄_t *before* that stage's
        truncation (conditioned on success up to t−1 for ``"truncated"``, a priori otherwise) and
        returns the pair or None.
    y0 : (N,), optional
        Initial joint mean; zeros by default (the deviation from the nominal plan).
    method : {"truncated", "boole", "lqgmp"}
        Estimate, see the module docstring.
    target : callable, optional
        ``target(mean (n_x,), cov (n_x, n_x)) -> float``: Gaussian mass of the final distribution of
        x̄_T (conditional for ``"truncated"``) inside the target region, integrated by the caller.
        It multiplies the probability (``"boole"``: its miss probability joins the sum).
    n_x : int, optional
        Size of the true-state part x̄ = ŷ[:n_x]; N // 2 by default (N must then be even).
    boole : bool
        ``"truncated"`` only: stage factor 1 − Σ_i (1 − Φ(α_i)) instead of Π_i Φ(α_i).
    dof : int
        ``"lqgmp"`` only: dimension of the constrained (position) subspace, the χ² degrees of freedom.

    Returns
    -------
    ProbabilityResult

    Raises
    ------
    ValueError
        Bad shapes, NaN/inf, a non-PSD covariance, an unknown method, or a constraint or target
        callable returning bad values; the message names the argument.

    Notes
    -----
    Per stage and constraint (DESIGN §7 step 2): σ₀² = ãᵀRã, α = (b − ãᵀŷ)/σ₀, λ = φ(α)/Φ(α),
    μ = ãᵀŷ − λσ₀, σ² = σ₀²(1 − αλ − λ²); with L = Rã/σ₀², Δŷ = L(ãᵀŷ − μ) and
    ΔR = L(σ₀² − σ²)Lᵀ are summed over the stage's constraints and subtracted. The update is exact
    for a single constraint; for several it is the paper's order-independent approximation. If the
    summed update leaves R indefinite (strongly overlapping constraints, e.g. both walls of a narrow
    corridor), the constraints of that stage are applied one after another instead, which always
    keeps R PSD.

    A constraint with no variance along ã (σ₀ at round-off level) is decided by the mean alone:
    factor 1 if ``ãᵀŷ <= b``, else 0, and it does not change the distribution. After a stage with
    factor 0 the probability is 0 and the conditional moments that follow are those of the
    untruncated propagation.
    """
    t_start = time.perf_counter()
    if method not in _METHODS:
        raise ValueError(f"method: expected one of {_METHODS}, got {method!r}")
    R0 = _psd("R0", R0)
    N = R0.shape[0]
    F = float_array("F", F, (None, N, N))
    T = F.shape[0]
    G = float_array("G", G, (T, N, None))
    q = G.shape[2]
    try:
        stacked = T if np.ndim(Q) == 3 else None
    except ValueError:  # ragged; _psd names the argument
        stacked = None
    Q = _psd("Q", Q, stacked=stacked)
    if Q.shape[-1] != q:
        raise ValueError(f"Q: expected {q} x {q} to match G (T, N, {q}), got shape {Q.shape}")
    y = np.zeros(N) if y0 is None else float_array("y0", y0, (N,)).copy()
    if n_x is None:
        if N % 2:
            raise ValueError(f"n_x: the joint size N = {N} is odd, give the true-state size n_x")
        n_x = N // 2
    elif isinstance(n_x, bool) or not isinstance(n_x, (int, np.integer)) or not 1 <= n_x <= N:
        raise ValueError(f"n_x: expected an integer in [1, {N}], got {n_x!r}")
    n_x = int(n_x)
    if method == "lqgmp" and (isinstance(dof, bool) or not isinstance(dof, (int, np.integer)) or dof < 1):
        raise ValueError(f"dof: expected a positive integer, got {dof!r}")
    if target is not None and not callable(target):
        raise ValueError("target: expected a callable mass(mean, cov) or None")
    if callable(constraints):
        fixed = None
        build = constraints
    else:
        if isinstance(constraints, (str, bytes)) or not isinstance(constraints, Sequence):
            # ValueError like every other bad argument here (STYLE: one error type per layer).
            raise ValueError("constraints: expected a sequence of T+1 (a, b) pairs or a callable")  # noqa: TRY004
        if len(constraints) != T + 1:
            raise ValueError(f"constraints: expected T+1 = {T + 1} stages, got {len(constraints)}")
        fixed = [_stage_constraints(f"constraints[{t}]", c, n_x) for t, c in enumerate(constraints)]
        build = None

    # Noise enters the covariance only through G Q Gᵀ: form it for all stages at once.
    GQG = G @ Q @ np.swapaxes(G, 1, 2) if T else np.zeros((0, N, N))
    R = R0.copy()
    factors = np.ones(T + 1)
    means = np.empty((T + 1, n_x))
    covs = np.empty((T + 1, n_x, n_x))
    fail_sum = 0.0  # Σ_t Σ_i (1 − Φ(α_i)) for "boole"
    for t in range(T + 1):
        if t:
            y = F[t - 1] @ y
            R = F[t - 1] @ R @ F[t - 1].T + GQG[t - 1]
            R = 0.5 * (R + R.T)
        if fixed is not None:
            a, b = fixed[t]
        else:
            a, b = _stage_constraints(
                f"constraints({t}, mean, cov)",
                build(t, y[:n_x].copy(), R[:n_x, :n_x].copy()),
                n_x,
            )
        if a.shape[0]:
            if method == "lqgmp":
                factors[t] = _lqgmp_factor(a, b, y, R, n_x, dof)
            else:
                RA = R[:, :n_x] @ a.T  # R ã_i as columns, (N, k)
                var = np.einsum("ij,ji->i", a, RA[:n_x])
                slack = b - a @ y[:n_x]
                stoch = var > _DETERMINISTIC_RTOL * (a * a).sum(axis=1) * max(float(R.diagonal().max()), 0.0)
                all_stoch = bool(stoch.all())
                if not all_stoch and bool((slack[~stoch] < 0.0).any()):
                    factors[t] = 0.0
                    fail_sum += 1.0
                elif all_stoch or stoch.any():
                    if not all_stoch:
                        a, b, RA, var, slack = a[stoch], b[stoch], RA[:, stoch], var[stoch], slack[stoch]
                    s0 = np.sqrt(var)
                    alpha = slack / s0
                    miss = ndtr(-alpha)  # 1 − Φ(α) without cancellation for large α
                    if method == "boole":
                        fail_sum += float(miss.sum())
                        factors[t] = max(0.0, 1.0 - float(miss.sum()))
                    else:
                        factors[t] = (
                            max(0.0, 1.0 - float(miss.sum()))
                            if boole
                            else float(np.exp(log_ndtr(alpha).sum()))
                        )
                        y, R = _truncate(y, R, a, b, RA, s0, alpha)
        means[t] = y[:n_x]
        covs[t] = R[:n_x, :n_x]

    target_factor = 1.0
    if target is not None:
        target_factor = _target_mass(target, means[T].copy(), covs[T].copy())
    if method == "boole":
        probability = 1.0 - fail_sum - (1.0 - target_factor)
    else:
        probability = float(np.prod(factors)) * target_factor
    probability = min(1.0, max(0.0, probability))
    return ProbabilityResult(
        probability=probability,
        stage_factors=factors,
        method=method,
        time_s=time.perf_counter() - t_start,
        conditional_means=means,
        conditional_covs=covs,
        target_factor=target_factor,
    )


def truncated_moments(alpha: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mean and variance reduction of a standard normal truncated from above at α.

    For s ~ N(0, 1) conditioned on s ≤ α: E[s] = −λ and Var[s] = 1 − w with λ = φ(α)/Φ(α) and
    w = λ(λ + α) = αλ + λ² (DESIGN §7 step 2, Patil et al. ICRA 2012, typos corrected).

    Parameters
    ----------
    alpha : (k,)
        Truncation points in standard deviations; any finite value (α = −40 is fine).

    Returns
    -------
    lam : (k,)
        λ ≥ 0, the shift of the mean towards −∞ in standard deviations.
    w : (k,)
        Variance reduction factor in [0, 1]: the truncated variance is 1 − w.
    """
    alpha = np.asarray(alpha, dtype=np.float64)
    # φ/Φ in log space: Φ(α) → 1 and φ(α) → 0 for large α without 0/0.
    if alpha.size and alpha.min() >= _ALPHA_CF:  # the common case, without masking
        lam = np.exp(-0.5 * alpha * alpha - _LOG_SQRT_2PI - log_ndtr(alpha))
        return lam, np.clip(lam * (lam + alpha), 0.0, 1.0)
    lam = np.empty_like(alpha)
    w = np.empty_like(alpha)
    near = alpha >= _ALPHA_CF
    if near.any():
        an = alpha[near]
        ln = np.exp(-0.5 * an * an - _LOG_SQRT_2PI - log_ndtr(an))
        lam[near] = ln
        w[near] = ln * (ln + an)
    far = ~near
    if far.any():
        beta = -alpha[far]
        # Laplace's continued fraction Φ(−β)/φ(β) = 1/(β + t_1), t_k = k/(β + t_{k+1}): then
        # λ = β + t_1 and 1 − w = t_1 (t_2 − t_1), both free of cancellation for large β.
        t3 = np.zeros_like(beta)
        for k in range(_CF_TERMS, 2, -1):
            t3 = k / (beta + t3)
        t2 = 2.0 / (beta + t3)
        t1 = 1.0 / (beta + t2)
        lam[far] = beta + t1
        w[far] = 1.0 - t1 * (beta + 2.0 * t2 - t3) / ((beta + t3) * (beta + t2))
    np.clip(w, 0.0, 1.0, out=w)
    return lam, w


def _truncate(
    y: NDArray[np.float64],
    R: NDArray[np.float64],
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    RA: NDArray[np.float64],
    s0: NDArray[np.float64],
    alpha: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Condition N(y, R) on aᵢᵀx̄ ≤ bᵢ, given RA = R ãᵢ (columns), σ₀ᵢ and αᵢ (DESIGN §7 step 2).

    Δŷ = Σ L_i(ãᵀŷ − μ_i) = Σ R ã_i λ_i/σ₀ᵢ and ΔR = Σ L_i(σ₀ᵢ² − σᵢ²)L_iᵀ = Σ R ã_i w_i ã_iᵀR/σ₀ᵢ².
    """
    lam, w = truncated_moments(alpha)
    if len(s0) > 1 and w.sum() > 1.0:
        # R − ΔR = R^½(I − Σ wᵢuᵢuᵢᵀ)R^½ with unit uᵢ = R^½ãᵢ/σ₀ᵢ: PSD iff the k×k matrix
        # √w (uᵢᵀuⱼ) √w has no eigenvalue above 1, and always when Σw ≤ 1. Overlapping
        # constraints (both walls of a tight corridor) can over-count the reduction; then one
        # constraint at a time, each step exact.
        sw = np.sqrt(w) / s0
        gram = (a @ RA[: a.shape[1]]) * np.outer(sw, sw)
        if np.linalg.eigvalsh(gram)[-1] > 1.0:
            return _truncate_sequential(y, R, a, b)
    y_new = y - RA @ (lam / s0)
    R_new = R - (RA * (w / (s0 * s0))) @ RA.T
    return y_new, 0.5 * (R_new + R_new.T)


def _truncate_sequential(
    y: NDArray[np.float64], R: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The constraints of one stage applied one after another, each on the already truncated R."""
    n_x = a.shape[1]
    for ai, bi in zip(a, b):
        ra = R[:, :n_x] @ ai
        var = float(ai @ ra[:n_x])
        if not var > _DETERMINISTIC_RTOL * float(ai @ ai) * max(float(R.diagonal().max()), 0.0):
            continue
        s0 = math.sqrt(var)
        lam, w = truncated_moments(np.array([(bi - ai @ y[:n_x]) / s0]))
        y = y - ra * (lam[0] / s0)
        R = R - np.outer(ra, ra) * (w[0] / var)
        R = 0.5 * (R + R.T)
    return y, R


def _lqgmp_factor(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    y: NDArray[np.float64],
    R: NDArray[np.float64],
    n_x: int,
    dof: int,
) -> float:
    """χ factor of LQG-MP: P(‖z‖ ≤ c) for z ~ N(0, I_dof), c = minᵢ (bᵢ − aᵢᵀμ)/√(aᵢᵀΣaᵢ)."""
    var = np.einsum("ij,jk,ik->i", a, R[:n_x, :n_x], a)
    slack = b - a @ y[:n_x]
    stoch = var > _DETERMINISTIC_RTOL * (a * a).sum(axis=1) * max(float(R.diagonal().max()), 0.0)
    if np.any(slack[~stoch] < 0.0):
        return 0.0
    if not stoch.any():
        return 1.0
    c = float(np.min(slack[stoch] / np.sqrt(var[stoch])))
    if c <= 0.0:
        return 0.0
    # Regularised lower incomplete gamma Γ(dof/2, c²/2) = chi2.cdf(c², dof), without the
    # per-call overhead of scipy.stats.
    return float(gammainc(0.5 * dof, 0.5 * c * c))


def _stage_constraints(name: str, value: Any, n_x: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    if value is None:
        return np.zeros((0, n_x)), np.zeros(0)
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ValueError(f"{name}: expected a pair (a (k, {n_x}), b (k,)) or None")
    a = float_array(f"{name}[0] (a)", value[0], (None, n_x))
    b = float_array(f"{name}[1] (b)", value[1], (a.shape[0],))
    return a, b


def _psd(name: str, value: Any, stacked: int | None = None) -> NDArray[np.float64]:
    """``value`` as a symmetric PSD matrix (or a stack of ``stacked`` of them), symmetrised."""
    shape: tuple[int | None, ...] = (None, None) if stacked is None else (stacked, None, None)
    M = float_array(name, value, shape)
    if M.shape[-1] != M.shape[-2]:
        raise ValueError(f"{name}: expected square matrices, got shape {M.shape}")
    scale = max(float(np.abs(M).max(initial=0.0)), np.finfo(float).tiny)
    if np.abs(M - np.swapaxes(M, -1, -2)).max(initial=0.0) > _PSD_RTOL * scale:
        raise ValueError(f"{name}: not symmetric")
    M = 0.5 * (M + np.swapaxes(M, -1, -2))
    if M.size and np.linalg.eigvalsh(M).min() < -_PSD_RTOL * scale:
        raise ValueError(f"{name}: not positive semi-definite")
    return M


def _target_mass(target: TargetMass, mean: NDArray[np.float64], cov: NDArray[np.float64]) -> float:
    try:
        mass = float(target(mean, cov))
    except (TypeError, ValueError) as err:
        raise ValueError(f"target: the mass callable failed or returned a non-number ({err})") from None
    if not math.isfinite(mass) or not -1e-12 <= mass <= 1.0 + 1e-12:
        raise ValueError(f"target: expected a mass in [0, 1], got {mass!r}")
    return min(1.0, max(0.0, mass))
