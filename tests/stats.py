"""Statistical comparisons shared by the tests: every comparison of a rate or a spread with a
Monte Carlo goes through here, so that each states the error it allows and the error it can detect.

Conventions. A test compares a quantity with a Monte-Carlo measurement of it. The allowed gap is a
*stated bias allowance* (a model error the claim under test permits, from the README or the model (docs/model.md), or
zero where the two sides compute the same thing) plus ``z`` standard errors of the measurement. With
``z = Z_TEST`` (two-sided 0.1%) and the seeds fixed, a correct implementation fails with probability
below 0.1% per comparison when the seeds are changed; the *detectable difference* is the true gap that
fails the test with probability ``POWER`` (90%): ``allowance + (Z_TEST + Z_POWER) * se``. Run counts
are chosen with :func:`runs_for_rate` / :func:`runs_for_spread` so that the detectable difference is
the error the test exists to catch, and each test says which one.

Spreads: the sample standard deviation s of n roughly Gaussian values has s²/σ² ~ χ²(n−1)/(n−1), so
s/σ lies in ``spread_ratio_interval(n)`` (about 1 ± z/√(2(n−1))). Two independent samples: s₁²/s₂²
follows F(n₁−1, n₂−1) under equal variances (:func:`two_spread_ratio_interval`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
from scipy import stats as _st

#: Two-sided 0.1% critical value: the false-failure rate of one comparison, were the seeds changed.
Z_TEST = float(_st.norm.ppf(1 - 0.001 / 2))
#: One-sided 90% power.
POWER = 0.9
Z_POWER = float(_st.norm.ppf(POWER))


#: ``NEEDLE_TEST_FULL=1`` runs the tests whose CI run counts fall short of their claim's precision
#: with the run counts that reach it (minutes each, not in CI); each such test says what it changes.
FULL_PRECISION = os.environ.get("NEEDLE_TEST_FULL", "") == "1"


def detectable_spread_ratio(n: int, allowance: float = 0.0, z: float = Z_TEST, power: float = POWER) -> float:
    """The std ratio error (s/σ = 1 + this) that fails :func:`assert_spread_ratio` over n runs with
    probability ``power``: the inverse of :func:`runs_for_spread`."""
    zz = z + float(_st.norm.ppf(power))
    return (1 + allowance) * math.exp(zz / math.sqrt(2 * (n - 1))) - 1


def rate_se(p: float, n: int) -> float:
    """Standard error of a binomial rate p estimated from n runs (p clipped to [1/n, 1−1/n], so that a
    rate of 0 or 1 does not claim zero error)."""
    if n <= 0:
        raise ValueError("n: must be > 0")
    q = min(max(p, 1.0 / n), 1.0 - 1.0 / n) if n > 1 else 0.5
    return math.sqrt(q * (1 - q) / n)


def rate_tolerance(p: float, n: int, allowance: float = 0.0, z: float = Z_TEST) -> float:
    """Allowed |estimate − rate|: ``allowance`` (a stated model error) + z standard errors."""
    return allowance + z * rate_se(p, n)


def detectable_rate_difference(
    p: float, n: int, allowance: float = 0.0, z: float = Z_TEST, power: float = POWER
) -> float:
    """The true |estimate − rate| that fails the comparison with probability ``power``."""
    return allowance + (z + float(_st.norm.ppf(power))) * rate_se(p, n)


def runs_for_rate(
    detectable: float, p: float = 0.5, allowance: float = 0.0, z: float = Z_TEST, power: float = POWER
) -> int:
    """Runs needed so that a true gap of ``detectable`` (probability units) fails the comparison
    ``|estimate − rate| <= allowance + z·se`` with probability ``power``."""
    margin = detectable - allowance
    if margin <= 0:
        raise ValueError("detectable: must exceed the allowance")
    zz = z + float(_st.norm.ppf(power))
    return int(math.ceil(p * (1 - p) * (zz / margin) ** 2))


def assert_rate_agrees(
    estimate: float, successes: int, n: int, allowance: float = 0.0, z: float = Z_TEST, what: str = "estimate"
) -> float:
    """Fail unless |estimate − successes/n| <= allowance + z·se; returns the gap in standard errors
    beyond the allowance (for printing)."""
    rate = successes / n
    se = rate_se(rate, n)
    gap = abs(estimate - rate)
    tol = allowance + z * se
    assert gap <= tol, (
        f"{what} {estimate:.4f} vs Monte Carlo {rate:.4f} (n={n}): gap {gap:.4f} > allowance "
        f"{allowance:.4f} + {z:.2f} x se {se:.4f} = {tol:.4f}"
    )
    return (gap - allowance) / se


def two_rate_z(k1: int, n1: int, k2: int, n2: int) -> float:
    """Pooled two-proportion z statistic of k1/n1 against k2/n2."""
    pooled = (k1 + k2) / (n1 + n2)
    var = pooled * (1 - pooled) * (1 / n1 + 1 / n2)
    if var == 0.0:
        return 0.0 if k1 * n2 == k2 * n1 else math.inf
    return abs(k1 / n1 - k2 / n2) / math.sqrt(var)


def runs_for_two_rates(
    detectable: float, p: float = 0.5, ratio: float = 1.0, z: float = Z_TEST, power: float = POWER
) -> int:
    """Runs n1 of the first sample (the second has ratio·n1) so that two rates ``detectable`` apart
    give a two-proportion z above ``z`` with probability ``power``."""
    zz = z + float(_st.norm.ppf(power))
    return int(math.ceil(p * (1 - p) * (1 + 1 / ratio) * (zz / detectable) ** 2))


def spread_ratio_interval(n: int, z: float = Z_TEST) -> tuple[float, float]:
    """Two-sided interval of s/σ for n Gaussian values (χ²(n−1)) at the level of ``z``."""
    alpha = 2 * _st.norm.sf(z)
    df = n - 1
    return math.sqrt(_st.chi2.ppf(alpha / 2, df) / df), math.sqrt(_st.chi2.ppf(1 - alpha / 2, df) / df)


def two_spread_ratio_interval(n1: int, n2: int, z: float = Z_TEST) -> tuple[float, float]:
    """Two-sided interval of s₁/s₂ for two independent Gaussian samples of equal σ (F(n₁−1, n₂−1))."""
    alpha = 2 * _st.norm.sf(z)
    return math.sqrt(_st.f.ppf(alpha / 2, n1 - 1, n2 - 1)), math.sqrt(
        _st.f.ppf(1 - alpha / 2, n1 - 1, n2 - 1)
    )


def spread_ratio_bounds(n: int, allowance: float = 0.0, z: float = Z_TEST) -> tuple[float, float]:
    """Allowed range of s/σ_predicted: the model may be off by the factor (1 ± allowance), and the
    sample s by its χ² interval."""
    lo, hi = spread_ratio_interval(n, z)
    return (1 - allowance) * lo, (1 + allowance) * hi


def assert_spread_ratio(
    measured: float | Sequence[float],
    predicted: float | Sequence[float],
    n: int,
    allowance: float = 0.0,
    z: float = Z_TEST,
    what: str = "spread",
) -> np.ndarray:
    """Fail unless every measured/predicted std ratio lies in :func:`spread_ratio_bounds`; returns the ratios."""
    ratio = np.atleast_1d(np.asarray(measured, dtype=float) / np.asarray(predicted, dtype=float))
    lo, hi = spread_ratio_bounds(n, allowance, z)
    assert np.all((ratio >= lo) & (ratio <= hi)), (
        f"{what}: std ratio {np.round(ratio, 4)} outside [{lo:.4f}, {hi:.4f}] (n={n}, allowance {allowance:.0%})"
    )
    return ratio


def runs_for_spread(
    detectable: float, allowance: float = 0.0, z: float = Z_TEST, power: float = POWER
) -> int:
    """Runs n so that a true std ratio 1 + ``detectable`` (or 1 − it) fails :func:`assert_spread_ratio`
    with probability ``power`` (the sd of s/σ is about 1/√(2(n−1)))."""
    margin = math.log1p(detectable) - math.log1p(allowance)
    if margin <= 0:
        raise ValueError("detectable: must exceed the allowance")
    zz = z + float(_st.norm.ppf(power))
    # log(s/σ) has sd ≈ 1/√(2(n−1)).
    return int(math.ceil((zz / margin) ** 2 / 2 + 1))


def mean_error_bounds(
    claim_mean: float, claim_spread: float, ses: Sequence[float], z: float = Z_TEST
) -> tuple[float, float]:
    """Allowed range of the mean signed error (estimate − Monte-Carlo rate) over k plans, when the claim
    is that per-plan errors have mean ``claim_mean`` and standard deviation ``claim_spread`` between
    plans, and each Monte-Carlo rate has standard error ``ses[i]``."""
    ses = np.asarray(ses, dtype=float)
    k = len(ses)
    sd = math.sqrt((claim_spread**2 + float(np.mean(ses**2))) / k)
    return claim_mean - z * sd, claim_mean + z * sd


def mae_bound(claim_mae: float, claim_spread: float, ses: Sequence[float], z: float = Z_TEST) -> float:
    """Largest mean |estimate − Monte-Carlo rate| over k plans consistent with a claimed MAE: the
    claim, plus what the Monte-Carlo noise adds to each |error| (at most E|ε| = se·√(2/π)), plus z
    standard errors of a mean of k |errors| (the sd of |e| of a Gaussian error of sd ``claim_spread``
    is √(1 − 2/π)·claim_spread; the noise adds its se in quadrature)."""
    ses = np.asarray(ses, dtype=float)
    k = len(ses)
    noise = math.sqrt(2 / math.pi) * float(np.mean(ses))
    sd = math.sqrt(((1 - 2 / math.pi) * claim_spread**2 + float(np.mean(ses**2))) / k)
    return claim_mae + noise + z * sd


def mae_range(
    claim_mae: float, claim_spread: float, ses: Sequence[float], z: float = Z_TEST
) -> tuple[float, float]:
    """Two-sided range of the mean |error| over k plans consistent with a claimed MAE: below, the
    claim less z standard deviations of a mean of k |errors| (the noise only adds to |e|); above,
    :func:`mae_bound`."""
    ses = np.asarray(ses, dtype=float)
    sd = math.sqrt(((1 - 2 / math.pi) * claim_spread**2 + float(np.mean(ses**2))) / len(ses))
    return claim_mae - z * sd, mae_bound(claim_mae, claim_spread, ses, z)


def detectable_mae(
    claim_mae: float, claim_spread: float, ses: Sequence[float], z: float = Z_TEST, power: float = POWER
) -> float:
    """The mean |error| over k plans that exceeds :func:`mae_bound` with probability ``power``: the
    bound plus ``Z_POWER`` standard deviations of a mean of k |errors| (the same sd as the bound's)."""
    ses = np.asarray(ses, dtype=float)
    sd = math.sqrt(((1 - 2 / math.pi) * claim_spread**2 + float(np.mean(ses**2))) / len(ses))
    return mae_bound(claim_mae, claim_spread, ses, z) + float(_st.norm.ppf(power)) * sd


def detectable_mean_shift(
    claim_spread: float, ses: Sequence[float], z: float = Z_TEST, power: float = POWER
) -> float:
    """The shift of the mean signed error over k plans from the claimed bias that leaves
    :func:`mean_error_bounds` with probability ``power``: (z + Z_POWER) sd of the mean."""
    ses = np.asarray(ses, dtype=float)
    sd = math.sqrt((claim_spread**2 + float(np.mean(ses**2))) / len(ses))
    return (z + float(_st.norm.ppf(power))) * sd


# -- the estimator's documented accuracy -------------------------------------------------------------

#: docs/experiments.md's figures for the truncated estimate against the simulator over planned
#: candidates, in probability units, keyed by (sensor, noise model of controller and Monte Carlo):
#: mean |error| ``mae``, standard deviation between plans ``spread`` and mean error ``bias``. Tissue
#: sensor: the accuracy table (20 candidates x 10^4 runs), "persistent / persistent" 1.6 (2.3, +0.7)
#: and "per-stage / per-stage" 1.8 (2.5, +1.1). World sensor: "The estimator across the suite" (60
#: plans x 10^4 runs), MAE 2.5, bias +2.0, no spread stated: taken as MAE·√(π/2), that of a
#: zero-mean Gaussian error with that MAE (with the bias 2.3 would do; the larger is the looser).
ACCURACY_CLAIMS: dict[tuple[str, str], dict[str, float]] = {
    ("tissue", "persistent"): dict(mae=0.016, spread=0.023, bias=0.007),
    ("tissue", "per_stage"): dict(mae=0.018, spread=0.025, bias=0.011),
    ("world", "persistent"): dict(mae=0.025, spread=0.025 * math.sqrt(math.pi / 2), bias=0.020),
    ("world", "per_stage"): dict(mae=0.025, spread=0.025 * math.sqrt(math.pi / 2), bias=0.020),
}
#: docs/experiments.md's accuracy table, the baselines' MAE against the simulator on the same plans
#: (persistent controller and Monte Carlo, tissue-frame imaging): Boole 10.7, LQG-MP 20.1 points.
BASELINE_CLAIMS: dict[str, float] = {"boole": 0.107, "lqgmp": 0.201}
#: Per plan, a claim allows |bias| + 2.58 spread: 99% of plans, reading it as a Gaussian error
#: between plans (6.6 points for the tissue sensor, close to the table's largest error, 7.7).
PER_PLAN_Z = 2.576


def per_plan_allowance(claim: dict[str, float]) -> float:
    """The error one plan's estimate may have under a claim of :data:`ACCURACY_CLAIMS`'s form."""
    return abs(claim["bias"]) + PER_PLAN_Z * claim["spread"]
