"""Certified probabilities: simulator runs on chosen draws equal the streams' runs exactly, the linear
closed loop on the same draws has the controller's a-priori spread, the certified estimate is
unbiased against plain Monte Carlo with its interval and covers it, for the needle and for a System,
the result does not depend on threads or chunking, and bad requests are refused."""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.special import ndtr, ndtri

import needle_py
from mc_cases import two_cysts_case
from needle_py import Simulator
from needle_py.certification import (
    CertificationSettings,
    MixtureProposal,
    certify,
    linear_closed_loop,
    mixture_proposal,
)
from needle_py.certification.certify import LINEAR_SHARE, certify_runs, linear_proposal, variance_reduction
from needle_py.certification.linear import DesignPoint
from needle_py.contract import (
    default_draw_factors,
    default_draw_run,
    default_draws_from_normals,
    draw_size,
)
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import Plan
from needle_py.validation.montecarlo import MonteCarloRequest, chunks_of, monte_carlo, run_chunk
from stats import Z_TEST, spread_ratio_interval
from system_cases import STRAIGHT, PointRobot

# -- runs on chosen draws


@pytest.mark.parametrize("solver", ["condensed", "full"])
def test_runs_on_the_streams_normals_are_the_streams_runs(solver: str) -> None:
    scene, sim, plan, pc = two_cysts_case()
    request = MonteCarloRequest(sim, plan, pc, 8, seed=5, keep_trajectories=3, solver=solver)
    (chunk,) = chunks_of(request)
    T, n_z = plan.n_stages, pc.controller.model.H.shape[1]
    xi = sim.monte_carlo_normals(5, 0, 8, T, "persistent", pc.sensor)
    assert xi.shape == (8, Simulator.monte_carlo_draw_size(T, "persistent", pc.sensor))
    assert xi.shape[1] == 7 + T * (2 + n_z)
    streams = run_chunk(chunk).columns
    chosen = run_chunk(dataclasses.replace(chunk, normals=xi)).columns
    assert streams.keys() == chosen.keys()
    for key in streams:
        np.testing.assert_array_equal(chosen[key], streams[key], err_msg=key)
    assert 0 < streams["success"].sum() < 8  # the runs differ: the comparison has teeth


def test_runs_on_normals_refuse_rows_of_the_wrong_length() -> None:
    _, sim, plan, pc = two_cysts_case()
    (chunk,) = chunks_of(MonteCarloRequest(sim, plan, pc, 2, seed=0))
    with pytest.raises(ValueError, match="normals"):
        run_chunk(dataclasses.replace(chunk, normals=np.zeros((2, 5))))


def test_a_system_runs_on_its_default_draws_normals_as_on_its_streams() -> None:
    from needle_py.pipeline.workflow import assess_plan

    robot = PointRobot()
    plan = Plan.from_controls(robot, STRAIGHT)
    pc = assess_plan(robot, plan, sensor="position")[0]
    (chunk,) = chunks_of(MonteCarloRequest(robot, plan, pc, 20, seed=4, keep_trajectories=2))
    # The rows default_draw_run makes: PCG64 keyed by (seed, run), its first draw_size normals.
    d = draw_size(robot, plan.n_stages, "persistent", "position")
    xi = np.array(
        [
            np.random.Generator(np.random.PCG64(np.random.SeedSequence((4, run)))).standard_normal(d)
            for run in range(20)
        ]
    )
    streams = run_chunk(chunk).columns
    chosen = run_chunk(dataclasses.replace(chunk, normals=xi)).columns
    for key in streams:
        np.testing.assert_array_equal(chosen[key], streams[key], err_msg=key)


# -- the linear closed loop on the same draws


@functools.lru_cache(maxsize=None)
def tissue_linearization() -> tuple[Any, Simulator, Plan, Any]:
    """The two-cyst scene and gentle plan linearised for the tissue sensor: its linear model has no
    fitted residual noise, so the linear loop on the runs' normals has exactly its a-priori spread."""
    scene, sim, plan, _ = two_cysts_case()
    return scene, sim, plan, linearize(sim, plan, sensor="tissue")


@pytest.mark.parametrize("noise_model", ["persistent", "per_stage"])
def test_the_linear_loop_on_the_runs_normals_has_the_controllers_apriori_spread(noise_model: str) -> None:
    """The map ξ → (x̄_0, m_t, n_t) against the controller's a-priori covariance (LQG-MP, model §6),
    runs drawn as the noise model says; 20,000 samples detect a 3% error in a standard deviation."""
    scene, sim, plan, lin = tissue_linearization()
    pc = design_controller(lin, scene, noise_model)  # type: ignore[arg-type]
    linear = linear_closed_loop(sim, plan, pc, noise_model)  # type: ignore[arg-type]
    n = 20000
    xi = np.random.default_rng(1).standard_normal((n, linear.size))
    tips = linear.tip_deviations(xi)
    cov = pc.apriori().cov
    lo, hi = spread_ratio_interval(n)
    for t in (5, plan.n_stages // 2, plan.n_stages):
        for axis in (0, 1):
            ratio = tips[:, t - 1, axis].std(ddof=1) / math.sqrt(cov[t, axis, axis])
            assert lo <= ratio <= hi, (t, axis, ratio)


# -- certify

#: Plain Monte-Carlo runs of the truth (its own seed): at p ≈ 0.48 its standard error is 2.0 points.
TRUTH_RUNS = 600
#: Simulator runs of each certified estimate (two batches, so that β is fitted on the first).
CERTIFIED_RUNS = 300


@functools.lru_cache(maxsize=None)
def truth() -> float:
    _, sim, plan, pc = two_cysts_case()
    return monte_carlo(sim, plan, pc, TRUTH_RUNS, seed=1234).success_rate


def _settings(**changes: Any) -> CertificationSettings:
    base = CertificationSettings(
        half_width=0.001,
        batch_size=CERTIFIED_RUNS // 2,
        first_batch=CERTIFIED_RUNS // 2,
        max_runs=CERTIFIED_RUNS,
        seed=3,
        linear_samples=20_000,
    )
    return dataclasses.replace(base, **changes)


@functools.lru_cache(maxsize=None)
def certified(method: str) -> Any:
    _, sim, plan, pc = two_cysts_case()
    return certify(sim, plan, pc, _settings(method=method))


@pytest.mark.parametrize("method", ["importance", "importance_control_variate"])
def test_certified_estimate_agrees_with_plain_monte_carlo(method: str) -> None:
    """Unbiased: the certified estimate against an independent plain Monte Carlo, within Z_TEST
    standard errors of their difference. With se ≈ 1.5 (certified, control variate) and 2.0 points
    (truth) the tolerance is 8 points and a bias of 11 points fails with 90% probability: an
    importance sample without its weights (the mixture puts half its runs at the cysts' design
    points, where half of them fail) is off by more."""
    c = certified(method)
    p_mc = truth()
    se_mc = math.sqrt(p_mc * (1 - p_mc) / TRUTH_RUNS)
    assert c.ended == "budget" and c.runs == CERTIFIED_RUNS
    assert abs(c.estimate - p_mc) <= Z_TEST * math.hypot(c.standard_error, se_mc), (c, p_mc)
    lo, hi = c.interval
    assert lo <= c.estimate <= hi and c.effective_sample_size <= c.runs


def test_the_control_variates_mean_is_the_linear_loops_not_the_estimators() -> None:
    """μ̂_g must be the linear loop's own success rate: 20,000 linear samples here and there give a
    tolerance of 1.6 points; the truncated estimate is 7 points from it."""
    _, sim, plan, pc = two_cysts_case()
    c = certify(sim, plan, pc, _settings(method="control_variate", batch_size=50, max_runs=50))
    linear = linear_closed_loop(sim, plan, pc)
    n = 20_000
    g = linear.success(np.random.default_rng(77).standard_normal((n, linear.size)))
    se = math.hypot(math.sqrt(g.mean() * (1 - g.mean()) / n), c.control_mean_se)
    assert c.control_mean is not None
    assert abs(c.control_mean - g.mean()) <= Z_TEST * se
    # The check has teeth: the truncated estimate is outside that tolerance.
    assert abs(plan_success_probability(pc, sim.scene).probability - g.mean()) > 2 * Z_TEST * se


def test_every_batch_draws_anew() -> None:
    c = certified("importance_control_variate")
    w = c.log_weights.reshape(2, -1)
    assert not np.array_equal(w[0], w[1])
    assert len(np.unique(c.log_weights)) == c.runs  # every run its own draws
    assert c.batches == 2 and len(c.coefficients) == 2 and c.coefficients[0] == 1.0


def _fields(c: Any) -> dict[str, Any]:
    # failure_bound as NaN when None: npz holds no None.
    return {
        k: np.asarray(np.nan if getattr(c, k) is None else getattr(c, k))
        for k in c.__dataclass_fields__
        if k not in ("proposal", "settings")
    }


def test_same_result_at_any_chunking_and_thread_count(tmp_path: Path) -> None:
    _, sim, plan, pc = two_cysts_case()
    # Four first batches of 15 and one of 30: the schedule of both sizes.
    settings = _settings(
        method="importance_control_variate", batch_size=30, first_batch=15, max_runs=90, linear_samples=5000
    )
    here = _fields(certify(sim, plan, pc, settings))
    chunked = _fields(certify(sim, plan, pc, dataclasses.replace(settings, chunk=7)))
    assert int(here["batches"]) == 5  # the schedule ran: 15, 15, 15, 15, 30
    for key in here:
        np.testing.assert_array_equal(chunked[key], here[key], err_msg=key)
    script = textwrap.dedent(
        """
        import sys, numpy as np
        sys.path.insert(0, sys.argv[2])
        import needle_py
        from mc_cases import two_cysts_case
        from needle_py.certification import CertificationSettings, certify
        _, sim, plan, pc = two_cysts_case()
        s = CertificationSettings(half_width=0.001, batch_size=30, first_batch=15, max_runs=90, seed=3,
                                  linear_samples=5000, method="importance_control_variate", chunk=25)
        c = certify(sim, plan, pc, s)
        np.savez(sys.argv[1], origin=np.array(needle_py.__file__), **{
            k: np.asarray(np.nan if getattr(c, k) is None else getattr(c, k))
            for k in c.__dataclass_fields__ if k not in ("proposal", "settings")})
        """
    )
    out = tmp_path / "one_thread.npz"
    env = {**os.environ, "RAYON_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", script, str(out), str(Path(__file__).parent)], check=True, env=env)
    with np.load(out) as data:
        there = {k: data[k] for k in data.files}
    assert Path(str(there.pop("origin"))).resolve().parent == Path(needle_py.__file__).resolve().parent
    for key in here:
        np.testing.assert_array_equal(there[key], here[key], err_msg=f"one thread: {key}")


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"half_width": 0.0}, "half_width: must be > 0"),
        ({"half_width": -0.01}, "half_width: must be > 0"),
        ({"half_width": None, "relative_width": 0.0}, "relative_width: must be > 0"),
        ({"half_width": None}, "give exactly one"),
        ({"half_width": float("nan")}, "half_width: expected a finite number"),
        ({"max_runs": 100}, "less than one batch"),
        ({"first_batch": 1}, "first_batch"),
        ({"first_batch": 50, "max_runs": 40}, r"max_runs: the budget \(40\) is less than one batch \(50\)"),
        ({"defensive": 0.0}, "defensive"),
        ({"method": "magic"}, "method"),
        ({"confidence": 1.0}, "confidence"),
    ],
)
def test_bad_requests_are_refused(changes: dict[str, Any], message: str) -> None:
    _, sim, plan, pc = two_cysts_case()
    with pytest.raises(ValueError, match=message):
        certify(sim, plan, pc, _settings(**changes))


def test_weights_that_overflow_are_refused_not_returned() -> None:
    d = 3
    proposal = MixtureProposal(np.array([[1e200, 0.0, 0.0]]), np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="weights"):
        proposal.log_weights(np.array([[-1e200, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    # A defensive mixture keeps every weight ≤ 1/α₀ however far its shifts.
    safe = MixtureProposal(np.array([[50.0, 0.0, 0.0]]), np.array([0.25, 0.75]))
    xi = np.random.default_rng(0).standard_normal((1000, d)) * 10
    assert np.all(safe.log_weights(xi) <= math.log(4) + 1e-12)


class _MissedRegion:
    """A stand-in plan on R^3 whose success probability is known exactly: its linear loop fails where
    ξ_0 > b (its one design point, at which the mixture puts half its draws); its simulator where
    ξ_0 + t ξ_2 > b (``tilt`` t: the two disagree near the design point, at small weights) and also
    where ξ_1 > b_1, a failure region the linear loop misses (as the linear loop of small #4 passed
    621 of the runs the simulator failed: docs/benchmarks.md). p = Φ(b/√(1 + t²)) Φ(b_1)."""

    size = 3

    def __init__(
        self, fail: float = 0.01, missed: float = 0.003, tilt: float = 0.0, shift: float | None = None
    ) -> None:
        self.b, self.b1, self.tilt = float(ndtri(1 - fail)), float(ndtri(1 - missed)), tilt
        self.shift = self.b if shift is None else shift
        self.truth = float(ndtr(self.b / math.sqrt(1 + tilt**2))) * (1 - missed)

    def success(self, xi: Any) -> Any:
        return np.asarray(xi)[:, 0] <= self.b

    def simulate(self, xi: Any) -> Any:
        xi = np.asarray(xi)
        return (xi[:, 0] + self.tilt * xi[:, 2] <= self.b) & (xi[:, 1] <= self.b1)

    def design_points(self) -> list[DesignPoint]:
        xi = np.array([self.shift, 0.0, 0.0])
        return [DesignPoint(xi, self.shift, float(ndtr(-self.shift)), "stage 1 obstacle 0")]


#: Certificates of the stand-in in the coverage test.
COVERAGE_SEEDS = 300


def test_small_first_batches_stop_early_and_the_interval_still_covers() -> None:
    """A plan near p = 1 (0.987) whose linear loop misses a failure region of probability 0.003 and
    whose simulator's boundary is tilted against the linear loop's (tilt 0.1): at ±1 point the
    certificate's runs rarely see a run in the missed region, so their estimated variance is often
    0 or only that of the disagreements near the design point, at small weights. The 95% interval
    must cover the exact truth on at least 95% of COVERAGE_SEEDS certificates, less Z_TEST binomial
    standard errors (300 seeds: ≥ 90.9%; a rule that covers 88.7% fails with 90% probability).
    Covered: 100%; without the pseudo-runs (module docstring, Stopping) 157 of 300, with them
    replaced by the disagreements seen (as for a relative width) 168. And it stops before the 500
    runs of the earlier two batches of 250, which plain Monte Carlo's 189–750 runs at p̂ ≥ 0.98
    undercut (docs/benchmarks.md): at 400 runs (272 ŵ, ŵ ≈ 1.3)."""
    case = _MissedRegion(tilt=0.1)
    covered, runs = 0, []
    for seed in range(COVERAGE_SEEDS):
        c = certify_runs(case, case.simulate, CertificationSettings(seed=seed))  # type: ignore[arg-type]
        covered += c.interval[0] <= case.truth <= c.interval[1]
        runs.append(c.runs)
        assert c.half_width <= 0.01 or c.ended == "budget"
    se = math.sqrt(0.95 * 0.05 / COVERAGE_SEEDS)
    assert covered / COVERAGE_SEEDS >= 0.95 - Z_TEST * se, (covered, runs)
    assert np.median(runs) < 500, runs


#: Certificates of the stand-in in the unbiasedness test, 200 runs each.
UNBIASED_SEEDS = 100


def test_the_default_certificate_is_unbiased_where_the_weights_matter() -> None:
    """The default method (importance sampling with the control variate) on the tilted stand-in
    (p = 0.942): the mean of UNBIASED_SEEDS certificates of 200 runs each (10,000 linear samples)
    against the exact truth, within Z_TEST standard errors of that mean (se 0.08 point from the
    estimates' spread of 0.78 point; a bias of 0.36 point fails with 90% probability). With the
    weights left uncorrected (w = 1 on the mixture's draws) the mean was 1.3 points low (8 se): the
    control variate hides most of that bias, and the two-cyst agreement test catches it only without
    the control variate (its ``importance`` case)."""
    case = _MissedRegion(fail=0.05, missed=0.0, tilt=0.3)
    settings = CertificationSettings(half_width=1e-6, max_runs=200, linear_samples=10_000)
    estimates = np.array(
        [
            certify_runs(case, case.simulate, dataclasses.replace(settings, seed=seed)).estimate  # type: ignore[arg-type]
            for seed in range(UNBIASED_SEEDS)
        ]
    )
    se = estimates.std(ddof=1) / math.sqrt(UNBIASED_SEEDS)
    assert abs(estimates.mean() - case.truth) <= Z_TEST * se, (estimates.mean(), case.truth, se)


def test_a_certificate_whose_runs_all_agree_does_not_claim_the_linear_means_precision() -> None:
    """Runs that all agree with the linear loop (the missed region made rare, 1e-6) have a sample
    variance of 0: the interval must still be at least the floor's, z² ŵ/(√2 N) (module docstring),
    not ±z se(μ̂_g), a tenth of the request."""
    case = _MissedRegion(missed=1e-6)
    c = certify_runs(case, case.simulate, CertificationSettings(seed=0))  # type: ignore[arg-type]
    assert np.array_equal(c.success, c.linear_success)  # none disagreed: s² = 0
    rms_w = math.sqrt(float(np.exp(2 * c.log_weights).mean()))
    z = c.settings.z
    assert c.half_width >= z * z * rms_w / (math.sqrt(2) * c.runs) > 10 * z * c.control_mean_se


def test_a_rare_failure_is_not_held_to_the_pseudo_runs() -> None:
    """A rare failure (the tilted stand-in at q = 2.9e-3) to ±15% of q: its runs near the design point
    disagree often, at small weights, so the pseudo-runs are replaced within the first batch and the
    certificate reaches the width (2,400 runs, the median of 50 seeds, at most 3,400; plain Monte
    Carlo needs z²(1 − q)/(0.15² q) = 58,000). Pseudo-runs kept whatever was seen (a floor of
    z²/2 runs at the rms weight) would need about 8,600 runs and end on the budget of 6,000."""
    case = _MissedRegion(fail=0.002, missed=0.0, tilt=0.3)
    settings = CertificationSettings(seed=0, half_width=None, relative_width=0.15, max_runs=6000)
    c = certify_runs(case, case.simulate, settings)  # type: ignore[arg-type]
    assert c.ended == "reached", c
    assert c.interval[0] <= case.truth <= c.interval[1]


def test_a_design_point_too_far_out_to_matter_is_left_out_not_a_nan() -> None:
    """A design point at β = 10^200 (Φ(−β) = 0 in floating point): its mixture weight would be 0/0
    and its shift overflow every weight. It is left out (the proposal is φ), and the certificate is
    a number from finite weights, not numpy's "Probabilities contain NaN"."""
    case = _MissedRegion(shift=1e200)
    assert len(mixture_proposal(case.design_points(), 3, 0.5, 6).shifts) == 0
    c = certify_runs(case, case.simulate, CertificationSettings(seed=0))  # type: ignore[arg-type]
    assert np.all(c.log_weights == 0) and 0 <= c.lower <= c.estimate


class _NeverFailsLinearly:
    """A stand-in whose linear loop never fails (no design point unless ``design_at``: then one at
    that β, where the linear loop fails beyond it) and whose simulator fails with probability
    ``missed`` in a region the linear loop does not see (ξ_1 > Φ⁻¹(1 − missed)): a plan near p = 1."""

    size = 3

    def __init__(self, missed: float = 0.0, design_at: float | None = None) -> None:
        self.b1 = math.inf if missed == 0 else float(ndtri(1 - missed))
        self.design_at = design_at
        self.truth = 1 - missed

    def success(self, xi: Any) -> Any:
        xi = np.asarray(xi)
        return np.ones(len(xi), dtype=bool) if self.design_at is None else xi[:, 0] <= self.design_at

    def simulate(self, xi: Any) -> Any:
        return np.asarray(xi)[:, 1] <= self.b1

    def design_points(self) -> list[DesignPoint]:
        if self.design_at is None:
            return []
        xi = np.array([self.design_at, 0.0, 0.0])
        return [DesignPoint(xi, self.design_at, float(ndtr(-self.design_at)), "stage 1 obstacle 0")]


def _first_look_within(settings: CertificationSettings, share: float) -> tuple[int, float]:
    """The runs at the first look (from the second batch on) where no failure's exact bound,
    1 − α^(1/N) over ``share`` with α = (1 − confidence)/min_failures, is within twice the
    half-width, and that bound: written from the module docs' rule, not read from the code."""
    alpha = (1 - settings.confidence) / settings.min_failures
    runs = 0
    for k in range(1000):
        runs += settings.batch_runs(k)
        bound = (1 - alpha ** (1 / runs)) / share
        if k >= 1 and bound / 2 <= settings.half_width:
            return runs, bound
    raise AssertionError("no look meets the request")


@pytest.mark.parametrize("design_at", [None, 2.5])
def test_a_plan_that_never_fails_stops_on_the_exact_bound(design_at: float | None) -> None:
    """No run fails: before ``min_failures`` failures the certificate cannot measure a variance, and
    used to spend its whole budget (a refined 3-D plan: 20,000 runs). The exact bound (module docs,
    "Few failures") ends it at the first look where 1 − α^(1/N), over α₀ = 0.5 when the proposal has a
    design point, is within twice the half-width: 200 runs (the first look) for ±5 points with or
    without a design point, 300 for ±1 point without and 650 with one; the interval is [1 − bound, 1]. Faults: the bound without α₀
    (the mixture's runs are not the nominal density's) stops the design-point cases early; the old
    rule spends the budget."""
    case = _NeverFailsLinearly(design_at=design_at)
    share = 1.0 if design_at is None else 0.5
    for half_width in (0.05, 0.01):
        settings = CertificationSettings(seed=0, half_width=half_width, max_runs=5000)
        c = certify_runs(case, case.simulate, settings)  # type: ignore[arg-type]
        runs, bound = _first_look_within(settings, share)
        assert c.ended == "reached" and c.runs == runs, (c.runs, runs)
        assert c.failure_bound == pytest.approx(bound, rel=1e-9)
        assert c.interval == pytest.approx((1 - bound, 1.0)) and c.half_width <= half_width
        assert c.statement() == f"success ≥ {1 - bound:.3f} at 95%"


#: Certificates of the stand-in whose failures the linear loop misses entirely.
EXACT_BOUND_SEEDS = 400


def test_the_exact_bound_covers_a_failure_the_linear_loop_never_sees() -> None:
    """A plan whose simulator fails 3% of the time where the linear loop sees nothing (no design
    point, β = 1: the control variate is the constant 1), certified to ±5 points: the runs stop on the
    exact bound with fewer than ``min_failures`` failures (at 200 runs, one failure expected in six),
    and the interval [1 − bound, 1] covers the truth 0.97 on at least 95% less Z_TEST binomial
    standard errors of EXACT_BOUND_SEEDS certificates (≥ 91.4%). It misses only when no run of 200
    failed (0.97^200 = 0.2%). Fault: the Clopper–Pearson lower bound taken for the upper (an interval
    [0.99997, 1] at no failure) covers 0 of them."""
    case = _NeverFailsLinearly(missed=0.03)
    covered, bounded = 0, 0
    for seed in range(EXACT_BOUND_SEEDS):
        c = certify_runs(case, case.simulate, CertificationSettings(seed=seed, half_width=0.05))  # type: ignore[arg-type]
        covered += c.interval[0] <= case.truth <= c.interval[1]
        bounded += c.failure_bound is not None
    se = math.sqrt(0.95 * 0.05 / EXACT_BOUND_SEEDS)
    assert covered / EXACT_BOUND_SEEDS >= 0.95 - Z_TEST * se, covered
    assert bounded >= EXACT_BOUND_SEEDS // 2, bounded  # the exact bound is what ended most


# -- what a certificate reports


def test_no_variance_reduction_factor_when_every_run_succeeded() -> None:
    """p̂ ≥ 1 (or ≤ 0) estimates plain Monte Carlo's variance as 0: the factor is None with the
    reason, never a 0 that reads as "worse than plain Monte Carlo"."""
    for estimate, failures in ((1.0, 0), (1.0004, 1), (0.0, 300)):
        vrf, note = variance_reduction(estimate, 0.002, 300, failures)
        assert vrf is None and "undefined" in note and f"{failures} of 300 runs failed" in note
    vrf, note = variance_reduction(0.9, 0.01, 300, 30)
    assert vrf == pytest.approx(0.9 * 0.1 / 300 / 0.01**2) and note == ""
    assert variance_reduction(0.5, 0.0, 300, 150)[0] is None


@pytest.mark.parametrize("half_width", [0.2, 0.001])
def test_the_control_mean_takes_as_many_linear_runs_as_the_request_needs(half_width: float) -> None:
    """Its standard error at most LINEAR_SHARE of the requested h/z: a loose request (±20 points,
    p ≈ 0.5) takes the ≈ 0.25 (z/(0.1 h))² ≈ 2,400 runs that gives, not the 20,000 allowed; a tight
    one (±0.1 point, which would need millions) takes all 20,000."""
    _, sim, plan, pc = two_cysts_case()
    s = _settings(method="control_variate", half_width=half_width, batch_size=20, max_runs=20)
    c = certify(sim, plan, pc, s)
    wanted = LINEAR_SHARE * half_width / s.z
    if half_width == 0.2:
        assert 1000 < c.linear_samples < 5000, c.linear_samples
        # It meets the share, and not by much more than it needs (se ∝ 1/√m).
        assert 0.9 * wanted < c.control_mean_se <= wanted, (c.control_mean_se, wanted)
    else:
        assert c.linear_samples == s.linear_samples and c.control_mean_se > wanted


# -- a System: the generic path

#: Plain Monte-Carlo runs of the point robot's truth: at p ≈ 0.65 its standard error is 2.4 points.
SYSTEM_TRUTH_RUNS = 400


@functools.lru_cache(maxsize=None)
def robot_case() -> tuple[PointRobot, Plan, Any]:
    """The point robot's straight plan past the box (p ≈ 2/3), its persistent controller."""
    from needle_py.pipeline.workflow import assess_plan

    robot = PointRobot()
    plan = Plan.from_controls(robot, STRAIGHT)
    return robot, plan, assess_plan(robot, plan, sensor="position")[0]


@functools.lru_cache(maxsize=None)
def system_truth() -> float:
    robot, plan, pc = robot_case()
    return monte_carlo(robot, plan, pc, SYSTEM_TRUTH_RUNS, seed=1234).success_rate


@functools.lru_cache(maxsize=None)
def system_certified(method: str) -> Any:
    robot, plan, pc = robot_case()
    return certify(robot, plan, pc, _settings(method=method, linear_samples=5000))


@pytest.mark.parametrize("method", ["control_variate", "importance_control_variate"])
def test_a_systems_certificate_agrees_with_its_plain_monte_carlo(method: str) -> None:
    """The System's own closed loop on chosen normals, its linear closed loop as the control variate:
    unbiased against an independent plain Monte Carlo of the System (its default streams, another
    seed), within Z_TEST standard errors of the difference. With se ≈ 1.0–1.4 points (certified,
    300 runs) and 2.4 (truth) the tolerance is about 9 points and a bias of 12 fails with 90%
    probability; the mixture's runs without their weights are 15–18 points off."""
    c = system_certified(method)
    p_mc = system_truth()
    se_mc = math.sqrt(p_mc * (1 - p_mc) / SYSTEM_TRUTH_RUNS)
    assert c.ended == "budget" and c.runs == CERTIFIED_RUNS and c.control_mean is not None
    assert abs(c.estimate - p_mc) <= Z_TEST * math.hypot(c.standard_error, se_mc), (c, p_mc)
    assert c.interval[0] <= c.estimate <= c.interval[1]
    if method == "importance_control_variate":  # the proposal's centres are the System's rows
        assert c.proposal.sources and all("row" in source for source in c.proposal.sources)


def test_a_systems_linear_loop_runs_on_the_same_draws_as_its_simulator() -> None:
    """g and f on the same normals: the linear loop agreed with the robot's runs on 97.7% of 300
    (the box's face and the goal disc are nearly linear in the deviation); it must on at least 90%.
    A linear loop that read the normals in another order than the System's default draws (say the
    imaging noise for the actuation errors) has the same spread and mean but is independent of f
    run by run, and agrees on ≈ p² + (1 − p)² ≈ 55% (a planted swap agreed on 48%)."""
    c = system_certified("control_variate")
    agreement = float(np.mean(c.success == c.linear_success))
    assert agreement >= 0.9, agreement
    assert c.variance_reduction is not None and c.variance_reduction > 2


def test_a_system_with_its_own_draws_is_refused() -> None:
    robot, plan, pc = robot_case()

    class OwnDraws(PointRobot):
        def draw_run(self, seed, run, n_stages, mode, sensor):  # type: ignore[no-untyped-def]
            raise AssertionError("not called")

    with pytest.raises(ValueError, match="^system.draw_run: .* draws_from_normals and draw_factors"):
        certify(OwnDraws(), plan, pc, _settings())


class _OwnDrawsAndMap(PointRobot):
    """The point robot with draws and a normals map of its own: the default ones, so that its
    runs, linear loop and certificate must be the plain robot's exactly; ``scale`` plants a fault."""

    def __init__(self, scale: float = 1.0) -> None:
        super().__init__()
        self.scale = scale

    def draw_run(self, seed, run, n_stages, mode, sensor):  # type: ignore[no-untyped-def]
        return default_draw_run(self, seed, run, n_stages, mode, sensor)

    def draws_from_normals(self, normals, n_stages, mode, sensor):  # type: ignore[no-untyped-def]
        return default_draws_from_normals(self, self.scale * normals, n_stages, mode, sensor)

    def draw_factors(self, sensor):  # type: ignore[no-untyped-def]
        return default_draw_factors(self, sensor)


def test_a_system_that_maps_normals_itself_is_certified_through_its_map() -> None:
    """A System with its own draw_run is certified when it gives draws_from_normals and
    draw_factors (the contract's optional pair, as the 3-D needle does): the default draws given as
    its own give the plain robot's certificate bit for bit; the same map with the normals doubled
    (a planted fault) does not."""
    robot, plan, pc = robot_case()
    plain = certify(robot, plan, pc, _settings(method="control_variate", linear_samples=5000))
    own = certify(_OwnDrawsAndMap(), plan, pc, _settings(method="control_variate", linear_samples=5000))
    assert (own.estimate, own.standard_error, own.runs) == (plain.estimate, plain.standard_error, plain.runs)
    np.testing.assert_array_equal(own.success, plain.success)
    doubled = certify(
        _OwnDrawsAndMap(2.0), plan, pc, _settings(method="control_variate", linear_samples=5000)
    )
    assert not np.array_equal(doubled.success, plain.success)


class _OnlyMap(PointRobot):
    def draws_from_normals(self, normals, n_stages, mode, sensor):  # type: ignore[no-untyped-def]
        raise AssertionError("not called")


@pytest.mark.parametrize(
    "change, message",
    [
        ("only_map", "^system.draws_from_normals, system.draw_factors: give both or neither"),
        ("bad_factor", "^system.draw_factors: L_a L_aᵀ is not the covariance it factors"),
        ("bad_shape", r"^system.draw_factors: L_0 must have shape \(2, k_0 <= 2\)"),
    ],
)
def test_a_systems_own_normals_map_is_checked(change: str, message: str) -> None:
    _, plan, pc = robot_case()
    system: Any = _OnlyMap() if change == "only_map" else _OwnDrawsAndMap()
    if change != "only_map":
        good = default_draw_factors(system, "position")
        bad = list(good)
        if change == "bad_factor":
            bad[1] = 2 * good[1]
        else:
            bad[2] = good[2][:1]
        system.draw_factors = lambda sensor: tuple(bad)
    with pytest.raises(ValueError, match=message):
        certify(system, plan, pc, _settings())


class _HalfSpaceLoop:
    """A stand-in linear loop on R^3 that fails where ξ_0 > b: all linear_proposal reads of one."""

    size = 3

    def __init__(self, b: float) -> None:
        self.b = b

    def success(self, xi: Any) -> Any:
        return np.asarray(xi)[:, 0] <= self.b


def test_the_control_mean_is_drawn_and_read_as_has_the_smallest_variance() -> None:
    """A rare failure (ξ_0 > 3.5 on R^3, the mixture's shift at its design point): the mixture's
    failures weighted, 1 − w (1 − g), have variance ≈ 1e-7 against φ's Φ(−3.5) ≈ 2e-4 and the
    mixture's w g ≈ 1 (its runs near ξ* carry w ≈ 0, the others w ≈ 2); the complement is chosen.
    An even failure (ξ_0 > 0, the mixture shifted far from it) leaves φ the best."""
    s = CertificationSettings(seed=2)
    mixture = MixtureProposal(np.array([[3.5, 0.0, 0.0]]), np.array([0.5, 0.5]))
    chosen, complement = linear_proposal(_HalfSpaceLoop(3.5), mixture, s)  # type: ignore[arg-type]
    assert chosen is mixture and complement
    far = MixtureProposal(np.array([[0.0, 6.0, 0.0]]), np.array([0.5, 0.5]))
    chosen, complement = linear_proposal(_HalfSpaceLoop(0.0), far, s)  # type: ignore[arg-type]
    assert len(chosen.shifts) == 0 and not complement
