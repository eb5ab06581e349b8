"""Probability of success of a closed-loop plan (model §7), generic part.

The closed loop is given as plain arrays in a :class:`LinearGaussianLoop`, as LQG-MP produces them
(model §6): the joint vector ŷ = (x̄, x̂) of the true-state deviation and its estimate, of size N = 2n,

    ŷ_t = F_t ŷ_{t−1} + G_t w_t,   w_t ~ N(0, Q_t),   ŷ_0 ~ N(y0, R0),

and success requires ``a_iᵀ x̄_t ≤ b_i`` for every constraint of every stage t = 0 … T, where
x̄ = Λŷ, Λ = [I 0], is the true-state part; a constraint is lifted to the joint space as ã = [a; 0].
Optionally the final x̄_T must also lie in a target region, whose Gaussian mass the caller integrates.

Three estimates on the same inputs:

``"truncated"``
    Patil, van den Berg, Alterovitz, "Estimating probability of collision for safe motion planning
    under Gaussian motion and sensing uncertainty", ICRA 2012: the joint distribution is propagated
    conditioned on no collision so far, each stage truncated by its constraints (model §7 step 2,
    with the paper's two sign typos corrected) and the stage factors multiplied.
``"boole"``
    Unconditional Boole bound 1 − Σ_t Σ_i P(a_iᵀx̄_t > b_i) on the a-priori distributions.
``"lqgmp"``
    The LQG-MP estimate (van den Berg, Abbeel, Goldberg, RSS 2010 / IJRR 2011): independent stages,
    each scored by the χ-distribution of the number of standard deviations to the nearest constraint.

The needle-specific constraint builder (obstacle polygons, local convexification in the frame of the
tip-position Cholesky factor) passes a callable ``constraints(t, mean, cov)`` so that it can see the
current conditional distribution of x̄_t.

:func:`success_probability_linear` is the loop over the stages: propagate, ask for the stage's
constraints, score them with the method's stage scorer (``_truncated_stage``, ``_boole_stage``,
``_lqgmp_stage``). The scorers share one split of a stage's constraints into those the mean alone
decides (no variance along ã) and the stochastic ones (``_split``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.special import gammainc, log_ndtr, ndtr

from .._util.arrays import float_array, integer
from .._util.choices import METHODS, Method, check_choice
from .._util.sealed import Sealed

#: ``(a (k, n_x), b (k,))`` or None for a stage without constraints.
StageConstraints = tuple[Any, Any] | None
#: ``constraints(t, mean (n_x,), cov (n_x, n_x)) -> (a, b) or None``.
ConstraintFn = Callable[[int, NDArray[np.float64], NDArray[np.float64]], StageConstraints]
#: ``mass(mean (n_x,), cov (n_x, n_x)) -> float`` in [0, 1].
TargetMass = Callable[[NDArray[np.float64], NDArray[np.float64]], float]
#: A stage's checked ``(a (k, n_x), b (k,))``.
_Constraints = tuple[NDArray[np.float64], NDArray[np.float64]]

# Relative tolerance for PSD-ness of the inputs and for "no variance along a" (round-off level).
_PSD_RTOL = 1e-9
_DETERMINISTIC_RTOL = 1e-13
# Below α = −5 the Mills ratio comes from its continued fraction, where 1 − αλ − λ² would cancel.
_ALPHA_CF = -5.0
_CF_TERMS = 60
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class ProbabilityResult(Sealed):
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


@dataclass(frozen=True, eq=False)
class LinearGaussianLoop(Sealed):
    """A linear-Gaussian closed loop as the estimators take it: ŷ_t = F_t ŷ_{t−1} + G_t w_t with
    w_t ~ N(0, Q_t) and ŷ_0 ~ N(y0, R0) (model §6), whose first ``n_x`` entries are the true-state
    deviation x̄ the constraints act on. The arrays are checked when an estimator reads them.

    Attributes
    ----------
    F : (T, N, N)
        Joint transition, N = 2n for ŷ = (x̄, x̂).
    G : (T, N, q)
        Joint noise input.
    Q : (q, q) or (T, q, q)
        Noise covariance, symmetric PSD (model §6: Q = diag(M, N)).
    R0 : (N, N)
        Initial joint covariance, symmetric PSD, typically diag(P_0, 0).
    y0 : (N,), optional
        Initial joint mean; zeros by default (the deviation from the nominal plan).
    n_x : int, optional
        Size of the true-state part x̄ = ŷ[:n_x]; N // 2 by default (N must then be even).
    """

    F: Any
    G: Any
    Q: Any
    R0: Any
    y0: Any = None
    n_x: int | None = None


def success_probability_linear(
    loop: LinearGaussianLoop,
    constraints: Sequence[StageConstraints] | ConstraintFn,
    method: Method = "truncated",
    target: TargetMass | None = None,
    boole: bool = False,
    dof: int = 2,
) -> ProbabilityResult:
    """Probability that a linear-Gaussian closed loop satisfies linear constraints at every stage.

    Parameters
    ----------
    loop : LinearGaussianLoop
        The closed loop: F, G, Q, R0, and optionally y0 and n_x.
    constraints : sequence of T+1 ``(a (k_t, n_x), b (k_t,))`` or None, or a callable
        Stage t (t = 0 is the initial state, constraints there are allowed) succeeds when
        ``a @ x̄_t <= b`` row-wise; k_t may be 0. A callable ``constraints(t, mean, cov)`` is called
        at each stage with the mean (n_x,) and covariance (n_x, n_x) of x̄_t *before* that stage's
        truncation (conditioned on success up to t−1 for ``"truncated"``, a priori otherwise) and
        returns the pair or None.
    method : {"truncated", "boole", "lqgmp"}
        Estimate, see the module docstring.
    target : callable, optional
        ``target(mean (n_x,), cov (n_x, n_x)) -> float``: Gaussian mass of the final distribution of
        x̄_T (conditional for ``"truncated"``) inside the target region, integrated by the caller.
        It multiplies the probability (``"boole"``: its miss probability joins the sum).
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
    RuntimeError
        Finite inputs whose propagated moments overflow (never a probability with NaN moments).

    Notes
    -----
    Per stage and constraint (model §7 step 2): σ₀² = ãᵀRã, α = (b − ãᵀŷ)/σ₀, λ = φ(α)/Φ(α),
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
    check_choice("method", method, METHODS)
    if not isinstance(loop, LinearGaussianLoop):
        raise ValueError(f"loop: expected a LinearGaussianLoop(F, G, Q, R0), got {type(loop).__name__}")
    checked = _closed_loop(loop.F, loop.G, loop.Q, loop.R0, loop.y0, loop.n_x)
    n_x, T = checked.n_x, checked.T
    if method == "lqgmp":
        integer("dof", dof, minimum=1)
    if target is not None and not callable(target):
        raise ValueError("target: expected a callable mass(mean, cov) or None")
    if not isinstance(boole, (bool, np.bool_)):
        raise ValueError(f"boole: expected a bool, got {type(boole).__name__}")
    stage_constraints = _constraint_source(constraints, T, n_x)
    score_stage: Callable[..., _StageScore]
    if method == "truncated":
        score_stage = partial(_truncated_stage, boole=boole)
    elif method == "boole":
        score_stage = _boole_stage
    else:
        score_stage = partial(_lqgmp_stage, dof=dof)

    y, R = checked.y0.copy(), checked.R0.copy()
    factors = np.ones(T + 1)
    means = np.empty((T + 1, n_x))
    covs = np.empty((T + 1, n_x, n_x))
    fail_sum = 0.0  # Σ_t Σ_i (1 − Φ(α_i)) for "boole"
    for t in range(T + 1):
        if t:  # model §6: ŷ_t = F_t ŷ_{t−1}, R_t = F_t R_{t−1} F_tᵀ + G_t Q_t G_tᵀ
            with np.errstate(over="ignore", invalid="ignore"):  # checked just below
                y = checked.F[t - 1] @ y
                R = checked.F[t - 1] @ R @ checked.F[t - 1].T + checked.GQG[t - 1]
            R = 0.5 * (R + R.T)
            _check_moments(t, "propagated", y, R)
        a, b = stage_constraints(t, y, R)
        if a.shape[0]:
            score = score_stage(a, b, y, R, n_x)
            factors[t] = score.factor
            fail_sum += score.miss
            y, R = score.mean, score.cov
            _check_moments(t, "truncated", y, R)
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


def _check_moments(t: int, what: str, y: NDArray[np.float64], R: NDArray[np.float64]) -> None:
    """A numerical failure, not a probability, when the moments overflow (finite inputs whose
    products do not fit in a float, e.g. a transition with entries of 1e200)."""
    if not (np.isfinite(y).all() and np.isfinite(R).all()):
        raise RuntimeError(
            f"stage {t}: the {what} mean or covariance is not finite (F, G Q Gᵀ or R0 overflow float64)"
        )


# ---------------------------------------------------------------------------------------------
# One stage scorer per method (model §7)


class _StageScore(NamedTuple):
    """What one stage contributes: its factor, for ``"boole"`` its summed miss probability
    Σ_i (1 − Φ(α_i)) (1 for a certain failure), and the distribution N(mean, cov) of ŷ_t that
    the next stage propagates (truncated for ``"truncated"``, unchanged otherwise)."""

    factor: float
    miss: float
    mean: NDArray[np.float64]
    cov: NDArray[np.float64]


def _truncated_stage(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    y: NDArray[np.float64],
    R: NDArray[np.float64],
    n_x: int,
    boole: bool = False,
) -> _StageScore:
    """Truncated Gaussians (model §7 steps 2-3): factor Π_i Φ(α_i) (or 1 − Σ_i (1 − Φ(α_i)) with
    ``boole``), and N(y, R) conditioned on the stage's constraints."""
    tails = _tails(a, b, y, R, n_x)
    if tails.split.violated:
        return _StageScore(0.0, 1.0, y, R)
    if tails.split.certain:
        return _StageScore(1.0, 0.0, y, R)
    miss = float(ndtr(-tails.alpha).sum())
    factor = max(0.0, 1.0 - miss) if boole else float(np.exp(log_ndtr(tails.alpha).sum()))
    y, R = _truncate(y, R, tails.a, tails.b, tails.RA, tails.s0, tails.alpha)
    return _StageScore(factor, miss, y, R)


def _boole_stage(
    a: NDArray[np.float64], b: NDArray[np.float64], y: NDArray[np.float64], R: NDArray[np.float64], n_x: int
) -> _StageScore:
    """Unconditional Boole bound: the stage's miss probabilities Σ_i (1 − Φ(α_i)) on the a-priori
    distribution, which is left as it is."""
    tails = _tails(a, b, y, R, n_x)
    if tails.split.violated:
        return _StageScore(0.0, 1.0, y, R)
    if tails.split.certain:
        return _StageScore(1.0, 0.0, y, R)
    miss = float(ndtr(-tails.alpha).sum())  # 1 − Φ(α) without cancellation for large α
    return _StageScore(max(0.0, 1.0 - miss), miss, y, R)


def _lqgmp_stage(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    y: NDArray[np.float64],
    R: NDArray[np.float64],
    n_x: int,
    dof: int = 2,
) -> _StageScore:
    """χ factor of LQG-MP: P(‖z‖ ≤ c) for z ~ N(0, I_dof), c = minᵢ (bᵢ − aᵢᵀμ)/√(aᵢᵀΣaᵢ)."""
    var = np.einsum("ij,jk,ik->i", a, R[:n_x, :n_x], a)
    slack = b - a @ y[:n_x]
    split = _split(var, slack, (a * a).sum(axis=1), R)
    if split.certain:
        return _StageScore(0.0 if split.violated else 1.0, 0.0, y, R)
    c = float(np.min(slack[split.stochastic] / np.sqrt(var[split.stochastic])))
    if c <= 0.0:
        return _StageScore(0.0, 0.0, y, R)
    # Regularised lower incomplete gamma Γ(dof/2, c²/2) = chi2.cdf(c², dof), without the
    # per-call overhead of scipy.stats.
    return _StageScore(float(gammainc(0.5 * dof, 0.5 * c * c)), 0.0, y, R)


# ---------------------------------------------------------------------------------------------
# The deterministic/stochastic split of a stage's constraints


def _has_variance(var: Any, norm2: Any, R: NDArray[np.float64]) -> Any:
    """σ₀² = ãᵀRã above round-off, relative to |a|² and the largest variance in R: a constraint
    without is decided by the mean alone (Notes of :func:`success_probability_linear`)."""
    return var > _DETERMINISTIC_RTOL * norm2 * max(float(R.diagonal().max()), 0.0)


class _Split(NamedTuple):
    """A stage's constraints split by their variance along ã.

    Attributes
    ----------
    stochastic : (k,) bool
        σ₀ above round-off: scored by its Gaussian tail (and truncated).
    all_stochastic : bool
        ``stochastic.all()``, the common case.
    violated : bool
        A deterministic constraint (σ₀ at round-off level) fails at the mean: the stage fails for
        sure. Deterministic constraints that hold at the mean hold for sure and drop out.
    """

    stochastic: NDArray[np.bool_]
    all_stochastic: bool
    violated: bool

    @property
    def certain(self) -> bool:
        """Nothing left to score: the stage's factor is 0 (violated) or 1."""
        return self.violated or (not self.all_stochastic and not bool(self.stochastic.any()))


def _split(
    var: NDArray[np.float64], slack: NDArray[np.float64], norm2: NDArray[np.float64], R: NDArray[np.float64]
) -> _Split:
    """Split constraints with σ₀² = ``var``, slack b − aᵀμ and |a|² = ``norm2`` (all (k,)) on N(·, R)."""
    stochastic = _has_variance(var, norm2, R)
    every = bool(stochastic.all())
    return _Split(stochastic, every, not every and bool((slack[~stochastic] < 0.0).any()))


class _Tails(NamedTuple):
    """The stochastic constraints of a stage on N(ŷ, R) with what their Gaussian tails need
    (model §7 step 2).

    Attributes
    ----------
    split : _Split
    a : (k, n_x), b : (k,)
        The stochastic constraints (all of the stage's when ``split.certain``).
    RA : (N, k)
        R ã_i as columns.
    s0 : (k,)
        σ₀ᵢ = √(ãᵢᵀRãᵢ).
    alpha : (k,)
        αᵢ = (bᵢ − ãᵢᵀŷ)/σ₀ᵢ.
    """

    split: _Split
    a: NDArray[np.float64]
    b: NDArray[np.float64]
    RA: NDArray[np.float64]
    s0: NDArray[np.float64]
    alpha: NDArray[np.float64]


def _tails(
    a: NDArray[np.float64], b: NDArray[np.float64], y: NDArray[np.float64], R: NDArray[np.float64], n_x: int
) -> _Tails:
    """σ₀ and α of a stage's constraints a x̄ ≤ b on N(y, R), split (``_split``)."""
    RA = R[:, :n_x] @ a.T
    var = np.einsum("ij,ji->i", a, RA[:n_x])
    slack = b - a @ y[:n_x]
    split = _split(var, slack, (a * a).sum(axis=1), R)
    if split.certain:
        return _Tails(split, a, b, RA, np.zeros(0), np.zeros(0))
    if not split.all_stochastic:
        keep = split.stochastic
        a, b, RA, var, slack = a[keep], b[keep], RA[:, keep], var[keep], slack[keep]
    s0 = np.sqrt(var)
    return _Tails(split, a, b, RA, s0, slack / s0)


# ---------------------------------------------------------------------------------------------
# Truncation (model §7 step 2)


def truncated_moments(alpha: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mean and variance reduction of a standard normal truncated from above at α.

    For s ~ N(0, 1) conditioned on s ≤ α: E[s] = −λ and Var[s] = 1 − w with λ = φ(α)/Φ(α) and
    w = λ(λ + α) = αλ + λ² (model §7 step 2, Patil et al. ICRA 2012, typos corrected).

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
    """Condition N(y, R) on aᵢᵀx̄ ≤ bᵢ, given RA = R ãᵢ (columns), σ₀ᵢ and αᵢ (model §7 step 2).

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
    for ai, bi in zip(a, b, strict=True):
        ra = R[:, :n_x] @ ai
        var = float(ai @ ra[:n_x])
        if not _has_variance(var, float(ai @ ai), R):
            continue
        s0 = math.sqrt(var)
        lam, w = truncated_moments(np.array([(bi - ai @ y[:n_x]) / s0]))
        y = y - ra * (lam[0] / s0)
        R = R - np.outer(ra, ra) * (w[0] / var)
        R = 0.5 * (R + R.T)
    return y, R


# ---------------------------------------------------------------------------------------------
# Inputs


@dataclass(frozen=True)
class _ClosedLoop:
    """The checked closed loop ŷ_t = F_t ŷ_{t−1} + G_t w_t, its noise as G_t Q_t G_tᵀ.

    Attributes
    ----------
    F : (T, N, N)
    GQG : (T, N, N)
    R0 : (N, N)
        Symmetrised.
    y0 : (N,)
    n_x : int
        Size of the true-state part x̄ = ŷ[:n_x].
    """

    F: NDArray[np.float64]
    GQG: NDArray[np.float64]
    R0: NDArray[np.float64]
    y0: NDArray[np.float64]
    n_x: int

    @property
    def T(self) -> int:
        return int(self.F.shape[0])


def _closed_loop(F: Any, G: Any, Q: Any, R0: Any, y0: Any, n_x: int | None) -> _ClosedLoop:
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
    else:
        integer("n_x", n_x, minimum=1, maximum=N)
    # Noise enters the covariance only through G Q Gᵀ: form it for all stages at once.
    with np.errstate(over="ignore", invalid="ignore"):  # checked just below
        GQG = G @ Q @ np.swapaxes(G, 1, 2) if T else np.zeros((0, N, N))
    if not np.isfinite(GQG).all():
        t = int(np.flatnonzero(~np.isfinite(GQG).reshape(T, -1).all(axis=1))[0]) + 1
        raise RuntimeError(f"stage {t}: the noise covariance G Q Gᵀ is not finite (G or Q overflow float64)")
    return _ClosedLoop(F, GQG, R0, y, int(n_x))


def _constraint_source(
    constraints: Sequence[StageConstraints] | ConstraintFn, T: int, n_x: int
) -> Callable[[int, NDArray[np.float64], NDArray[np.float64]], _Constraints]:
    """``stage(t, ŷ, R) -> (a, b)``, checked: a fixed list is checked once, a callable's answer at
    every stage (it sees the mean and covariance of x̄_t, copies)."""
    if callable(constraints):
        build = constraints

        def from_callable(t: int, y: NDArray[np.float64], R: NDArray[np.float64]) -> _Constraints:
            return _stage_constraints(
                f"constraints({t}, mean, cov)", build(t, y[:n_x].copy(), R[:n_x, :n_x].copy()), n_x
            )

        return from_callable
    if isinstance(constraints, (str, bytes)) or not isinstance(constraints, Sequence):
        # ValueError like every other bad argument here (STYLE: one error type per layer).
        raise ValueError("constraints: expected a sequence of T+1 (a, b) pairs or a callable")  # noqa: TRY004
    if len(constraints) != T + 1:
        raise ValueError(f"constraints: expected T+1 = {T + 1} stages, got {len(constraints)}")
    fixed = [_stage_constraints(f"constraints[{t}]", c, n_x) for t, c in enumerate(constraints)]
    return lambda t, y, R: fixed[t]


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
