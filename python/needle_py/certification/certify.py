"""Certified success probabilities: simulator runs on chosen draws, with the linear closed loop as a
control variate and importance sampling toward its failure regions, in batches until the interval
is as narrow as asked.

Estimator. Run i of the simulator is driven by standard normals ξ_i (the core's layout, model §8)
drawn from a proposal q; f_i is its success, g_i the success of the linear closed loop on the same
ξ_i (:mod:`needle_py.certification.linear`) and w_i = φ(ξ_i)/q(ξ_i) its likelihood ratio. Batch k's
runs give h_i = w_i f_i − β_k (w_i g_i − μ̂_g) and the estimate is the mean of all h:

* μ̂_g = E_φ[g] from cheap linear runs on their own draws (from φ, or from the same proposal as
  w g or as 1 − w (1 − g), whichever a pilot of each says has the smallest variance:
  :func:`linear_proposal`),
  independent of the simulator runs; its variance joins the interval's. As many as make its
  standard error at most :data:`LINEAR_SHARE` (a tenth) of the requested one, h/z (h the asked
  half-width; for a relative width, that fraction of the linear loop's own failure probability),
  judged on the linear runs' measured variance after each chunk (taken as at least one failure's,
  (1 − 1/m)/m, so that runs that saw no failure do not claim an exact mean; at least
  ``_LINEAR_FIRST``, at most ``linear_samples``): its variance then adds at most 1% (β̄ ≤ 1) to the estimate's, the
  half-width 0.5%, and a loose request does not pay for a tight one's mean;
* β_k = Cov(wf, wg)/Var(wg) over the batches before k (β_0 = 1, the linear loop taken at its
  word), so that β_k is independent of batch k's runs and the estimate is exactly unbiased: no
  in-sample fit;
* the proposal is φ itself (``"plain"``, ``"control_variate"``) or the defensive mixture
  q = α₀ φ + Σ_k α_k φ(· − ξ*_k) around the linear model's design points ξ*_k of its stage
  constraints and target (``"importance"``, ``"importance_control_variate"``), so that
  w = 1/(α₀ + Σ α_k exp(ξ*_kᵀξ − ‖ξ*_k‖²/2)) ≤ 1/α₀: bounded.

The variance of the estimate is V_runs + β̄² Var(μ̂_g), V_runs = Σ_k n_k s²_k / N² plus the
pseudo-runs' below (s²_k the sample variance of h in batch k, β̄ the run-weighted mean of β_k) and
the interval estimate ± z·se (the central limit; a certificate also waits for ``min_failures``
failing simulator runs, so that se is measured on failures, not assumed from their absence);
``"plain"`` reports the Wilson interval.

Stopping. The interval is looked at after every batch from the second on, and the runs stop when
its half-width reaches the request. The first :data:`FIRST_BATCHES` batches have ``first_batch``
runs (100), the later ones ``batch_size`` (250): a plan near p = 1, for which plain Monte Carlo
needs a few hundred runs, can stop after 200, 300 or 400. A sequential stop on an estimated variance
stops preferentially where the variance is underestimated: h departs from its mean only on the runs
whose simulator and linear outcomes disagree (with β = 1), and runs that have seen none have
s² = 0, so that an interval of ±z·se(μ̂_g) (a tenth of the request) would end the certificate at the
first look, however much failure probability the linear loop misses. So, as Agresti–Coull add z²/2
pseudo-failures to a binomial count, the variance counts c z² pseudo-runs (:data:`FLOOR_RUNS`
c = 1/2) departing from the rest by ŵ = max(1, |β̄|) rms(w) (how far a disagreement at a typical
weight moves h), v = c z² ŵ²/N² (:func:`pseudo_variance`):

* for a half-width, V_runs is at least v: with no disagreement seen the half-width is at least
  z² ŵ/(√2 N), and ±1 point at 95% needs at least 272 ŵ runs (plain Monte Carlo's Wilson interval,
  at p̂ = 1, 189). The disagreements seen do not lift it: those near the design points carry small
  weights, and a plan whose runs saw only those claimed ±0.04 point at p̂ = 0.9998 from 200 runs
  where 500 and 650 runs said 0.996 and 0.994 (suite-soft-edge, seed 0, of the efficiency
  benchmark);
* for a relative width (a rare failure, ±15% of q = 10⁻³ asks for a standard error of 1.5·10⁻⁴)
  that floor would ask for about z² ŵ/(√2 · 0.15 q) runs, more than plain Monte Carlo's: the
  pseudo-runs are replaced by the disagreements seen, (1 − D/(c z²))₊ v added, D the runs that
  disagreed (without the control variate, that failed). Such a certificate trusts that the
  linear loop's design points hold the failures; the runs cannot rule out a missed region of
  probability below about 3/(α₀ N).

Measured on stand-ins with an exact truth (400 seeds each, ±1 point at 95%): where the linear loop
misses a failure region of probability 0.003, the interval covered the truth on 100% (33% without
the pseudo-runs, with a median of 200 runs, the first look), stopping at 400 runs; with the
simulator's boundary also tilted against the linear loop's (ξ_0 + 0.1 ξ_2: they disagree near the
design point at small weights; the test, 300 seeds) 100%, 52% without the pseudo-runs and 56% with
them replaced by the disagreements seen; where the missed region is larger (0.01, 0.02) and is
seen, but as a few runs of large weight, 92.8% and 88.5%, against 88.3% and 89.8% with the earlier
rule (batches of 250, the first look after 500 runs, no pseudo-runs): the heavier such a tail, the
more runs its variance needs to be measured, and a stop on an estimated variance cannot know it. To ±15% of q = 2.9·10⁻³ (50 seeds,
the simulator's boundary tilted against the linear loop's), 100% at a median of 2,400 runs.

Few failures. A certificate waits for ``min_failures`` failing runs, which a plan near p = 1 may
never give (a refined plan with no failure in 20,000 runs spent the whole budget). Before that, a
half-width request is also met by an exact bound that assumes nothing of the variance
(:func:`few_failures_bound`): the runs come from q ≥ α₀ φ (α₀ = 1 without importance sampling), so
the nominal failure probability is at most P_q(fail)/α₀, and P_q(fail) ≤ the Clopper–Pearson upper
bound of k failures in N runs at level (1 − confidence)/``min_failures``. The interval is then
[1 − bound, 1], reported as ``failure_bound``, once bound/2 reaches the half-width. Its coverage is
exact: for each k < ``min_failures`` the look at which k failures would stop the runs is fixed in
advance (batches are of fixed sizes and the bound falls with N), and there P(K ≤ k) is at most the
level whenever the failure probability exceeds the bound; the union over k spends 1 − confidence.
With no failure the bound is (1 − 0.005^(1/N))/α₀: ±5 points at 95% are met at the first look (200
runs), ±1 point at 300 runs without design points and at 650 with them (α₀ = 0.5).

Reproducibility. Batch k draws from numpy's PCG64 seeded by SeedSequence((seed, k)), the linear
samples from SeedSequence((seed, ``_LINEAR_STREAM``)) (their pilots from ``_LINEAR_STREAM`` + 1
and + 2); the simulator runs each row in parallel, each deterministic, in chunks that are tasks of :func:`needle_py._util.parallel.run_tasks`: the result
is the same at any thread count, chunking or executor.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy import stats
from scipy.special import logsumexp, ndtri

from .._util.arrays import integer, real_number
from .._util.choices import NOISE_MODELS, SOLVERS, NoiseModel, Solver, check_choice
from .._util.parallel import check_executor, run_tasks
from .._util.sealed import Sealed
from ..contract import System
from ..estimation.controller import PlanController
from ..planning.planner import Plan
from ..tissue.simulator import Simulator
from ..validation.montecarlo import MonteCarloRequest, chunks_of, run_chunk, wilson_interval
from .linear import DesignPoint, LinearClosedLoop, linear_closed_loop

CertificationMethod = Literal["plain", "control_variate", "importance", "importance_control_variate"]
CERTIFICATION_METHODS: tuple[CertificationMethod, ...] = (
    "plain",
    "control_variate",
    "importance",
    "importance_control_variate",
)
#: The linear samples' stream (no batch index reaches it).
_LINEAR_STREAM = 2**62
#: Linear samples drawn at once.
_LINEAR_CHUNK = 16384
#: The first chunk of linear samples, whose variance sizes the rest.
_LINEAR_FIRST = 1000
#: The control variate mean's standard error, at most this fraction of the requested standard error.
LINEAR_SHARE = 0.1
#: Batches of ``first_batch`` runs before those of ``batch_size``.
FIRST_BATCHES = 4
#: Pseudo-runs of the variance, in units of z² (1/2: Agresti–Coull's z²/2 pseudo-failures).
FLOOR_RUNS = 0.5


@dataclass(frozen=True)
class CertificationSettings(Sealed):
    """What :func:`certify` is asked for.

    Attributes
    ----------
    half_width : float or None
        Stop when the interval's half-width on the success probability is at most this (0.01 = ±1
        point), > 0.
    relative_width : float or None
        Or stop when the half-width is at most this fraction of the failure probability 1 − p
        (rare failures), > 0. Exactly one of the two.
    batch_size : int
        Simulator runs per batch after the first two, ≥ 2.
    first_batch : int
        Simulator runs of each of the first :data:`FIRST_BATCHES` batches, ≥ 2 (at most
        ``batch_size``): the first look at the interval comes after two of them (module docstring,
        Stopping).
    max_runs : int
        Run budget, at least the first batch.
    confidence : float
        Of the interval, in (0, 1).
    method : {"plain", "control_variate", "importance", "importance_control_variate"}
    seed : int
    linear_samples : int
        At most this many linear runs for the control variate's mean, ≥ 1000 (fewer when the
        request is loose: module docstring).
    defensive : float
        α₀, the nominal density's share of the mixture, in (0, 1].
    max_components : int
        Design points in the mixture, ≥ 1.
    min_failures : int
        Failing simulator runs a certificate needs, ≥ 0.
    mode : {"persistent", "per_stage"}
        How the runs draw s_p.
    solver : {"condensed", "full"}
    chunk : int
        Runs per task.
    """

    half_width: float | None = 0.01
    relative_width: float | None = None
    batch_size: int = 250
    first_batch: int = 100
    max_runs: int = 20000
    confidence: float = 0.95
    method: CertificationMethod = "importance_control_variate"
    seed: int = 0
    linear_samples: int = 200_000
    defensive: float = 0.5
    max_components: int = 6
    min_failures: int = 10
    mode: NoiseModel = "persistent"
    solver: Solver = "condensed"
    chunk: int = 1024

    def checked(self) -> CertificationSettings:
        """These settings, checked: a ValueError naming the first bad field."""
        if (self.half_width is None) == (self.relative_width is None):
            raise ValueError("half_width, relative_width: give exactly one")
        for name in ("half_width", "relative_width"):
            value = getattr(self, name)
            if value is not None and not real_number(name, value) > 0:
                raise ValueError(f"{name}: must be > 0, got {value:g}")
        integer("batch_size", self.batch_size, minimum=2)
        integer("first_batch", self.first_batch, minimum=2)
        batch = self.batch_runs(0)
        runs = integer("max_runs", self.max_runs, minimum=1)
        if runs < batch:
            raise ValueError(f"max_runs: the budget ({runs}) is less than one batch ({batch})")
        confidence = real_number("confidence", self.confidence)
        if not 0 < confidence < 1:
            raise ValueError(f"confidence: must be in (0, 1), got {confidence:g}")
        check_choice("method", self.method, CERTIFICATION_METHODS)
        check_choice("mode", self.mode, NOISE_MODELS)
        check_choice("solver", self.solver, SOLVERS)
        integer("seed", self.seed, minimum=0)
        integer("linear_samples", self.linear_samples, minimum=1000)
        defensive = real_number("defensive", self.defensive)
        if not 0 < defensive <= 1:
            raise ValueError(f"defensive: must be in (0, 1], got {defensive:g}")
        integer("max_components", self.max_components, minimum=1)
        integer("min_failures", self.min_failures, minimum=0)
        integer("chunk", self.chunk, minimum=1)
        return self

    def batch_runs(self, k: int) -> int:
        """Simulator runs of batch k (before the budget): ``first_batch`` for the first
        :data:`FIRST_BATCHES` (at most ``batch_size``), ``batch_size`` after them."""
        return min(self.first_batch, self.batch_size) if k < FIRST_BATCHES else self.batch_size

    @property
    def z(self) -> float:
        return float(ndtri(0.5 + 0.5 * self.confidence))

    @property
    def uses_control_variate(self) -> bool:
        return self.method in ("control_variate", "importance_control_variate")

    @property
    def uses_importance(self) -> bool:
        return self.method in ("importance", "importance_control_variate")


@dataclass(frozen=True)
class MixtureProposal(Sealed):
    """q = α₀ φ + Σ_k α_k φ(· − ξ*_k) on R^d (φ the standard normal density).

    Attributes
    ----------
    shifts : (K, d)
    alphas : (K + 1,)
        α₀ first; they sum to 1.
    sources : tuple of str
        What each shift is the design point of.
    """

    shifts: NDArray[np.float64] = field(repr=False)
    alphas: NDArray[np.float64]
    sources: tuple[str, ...] = ()

    def sample(self, rng: np.random.Generator, n: int) -> NDArray[np.float64]:
        """n draws (n, d): a component by α, then a standard normal shifted by its ξ*."""
        d = self.shifts.shape[1]
        component = rng.choice(len(self.alphas), size=n, p=self.alphas)
        xi = rng.standard_normal((n, d))
        shifted = component > 0
        xi[shifted] += self.shifts[component[shifted] - 1]
        return xi

    def log_weights(self, xi: NDArray[np.float64]) -> NDArray[np.float64]:
        """ln φ(ξ)/q(ξ), (n,): −ln(α₀ + Σ α_k exp(ξ*_kᵀξ − ‖ξ*_k‖²/2)); a ValueError if any
        overflows (never a silent number)."""
        # Overflow is reported below as a ValueError, not as a warning and a number.
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            log_alpha = np.log(self.alphas)
            terms = np.empty((xi.shape[0], len(self.alphas)))
            terms[:, 0] = log_alpha[0]
            if len(self.shifts):
                terms[:, 1:] = log_alpha[1:] + xi @ self.shifts.T - 0.5 * np.sum(self.shifts**2, axis=1)
            out = -logsumexp(terms, axis=1)
        if not np.all(np.isfinite(out)):
            raise ValueError(
                "weights: the importance weights overflow (the proposal leaves the nominal density)"
            )
        return np.asarray(out, dtype=np.float64)


def nominal_proposal(d: int) -> MixtureProposal:
    """q = φ: every weight 1."""
    return MixtureProposal(np.zeros((0, d)), np.ones(1), ())


def mixture_proposal(
    points: list[DesignPoint], d: int, defensive: float, max_components: int
) -> MixtureProposal:
    """The defensive mixture around the ``max_components`` most likely design points whose nominal
    run passes (β > 0) and whose failure probability Φ(−β) is not 0 in floating point (β < 38: one
    further out carries no weight, and its α would be 0/0), near-duplicates (cosine > 0.99) merged;
    α_k ∝ Φ(−β_k) on the 1 − α₀ left. Just φ when no design point qualifies."""
    chosen: list[DesignPoint] = []
    for p in sorted(points, key=lambda p: p.beta):
        if not p.beta > 0 or not p.probability > 0 or len(chosen) >= max_components:
            continue
        u = p.xi / p.beta
        if any(float(u @ (c.xi / c.beta)) > 0.99 for c in chosen):
            continue
        chosen.append(p)
    if not chosen or defensive >= 1:
        return nominal_proposal(d)
    mass = np.array([p.probability for p in chosen])
    alphas = np.r_[defensive, (1 - defensive) * mass / mass.sum()]
    return MixtureProposal(np.array([p.xi for p in chosen]), alphas, tuple(p.source for p in chosen))


@dataclass(frozen=True)
class CertificationResult(Sealed):
    """A certified success probability.

    Attributes
    ----------
    estimate : float
        Unbiased estimate of the success probability.
    interval : (float, float)
        Its interval at ``confidence`` (clipped to [0, 1]).
    standard_error : float
    runs : int
        Simulator runs used.
    batches : int
    method : str
    ended : {"reached", "budget"}
        The interval reached the request, or the run budget ran out first.
    variance_reduction : float or None
        Plain Monte Carlo's variance on as many runs, p̂(1 − p̂)/N, over the estimate's; None when
        that ratio says nothing (``variance_reduction_note`` says why): p̂ ≥ 1 or ≤ 0 (every run
        succeeded, or none; plain Monte Carlo's variance is then estimated as 0, which would read as
        a factor 0), or the estimate's variance 0.
    variance_reduction_note : str
        Why ``variance_reduction`` is None ("" when it is a number).
    effective_sample_size : float
        (Σw)²/Σw² of the importance weights (N without importance sampling).
    control_mean : float or None
        μ̂_g, the linear loop's success probability from the linear samples.
    control_mean_se : float
    linear_samples : int
        Linear runs μ̂_g was taken from (0 without the control variate).
    coefficients : (batches,)
        β_k of each batch.
    success, linear_success : (runs,) bool
        f and g of every run, in run order.
    log_weights : (runs,)
        ln w of every run.
    proposal : MixtureProposal
    confidence : float
    settings : CertificationSettings
    failure_bound : float or None
        The exact bound on the failure probability the interval [1 − bound, 1] is, when the runs
        stopped on few failures (module docs, "Few failures"); None: the interval is estimate ± z·se.
    """

    estimate: float
    interval: tuple[float, float]
    standard_error: float
    runs: int
    batches: int
    method: str
    ended: str
    variance_reduction: float | None
    effective_sample_size: float
    control_mean: float | None
    control_mean_se: float
    coefficients: NDArray[np.float64] = field(repr=False)
    success: NDArray[np.bool_] = field(repr=False)
    linear_success: NDArray[np.bool_] = field(repr=False)
    log_weights: NDArray[np.float64] = field(repr=False)
    proposal: MixtureProposal = field(repr=False)
    confidence: float = 0.95
    settings: CertificationSettings = field(default_factory=CertificationSettings, repr=False)
    variance_reduction_note: str = ""
    linear_samples: int = 0
    failure_bound: float | None = None

    @property
    def half_width(self) -> float:
        lo, hi = self.interval
        return 0.5 * (hi - lo)

    @property
    def lower(self) -> float:
        return self.interval[0]

    def statement(self) -> str:
        """``"success ≥ 0.873 at 95%"``: the interval's lower end."""
        return f"success ≥ {self.lower:.3f} at {100 * self.confidence:g}%"


@dataclass
class _Tally:
    """The runs so far, batch by batch."""

    f: list[NDArray[np.float64]] = field(default_factory=list)
    g: list[NDArray[np.float64]] = field(default_factory=list)
    logw: list[NDArray[np.float64]] = field(default_factory=list)
    beta: list[float] = field(default_factory=list)

    def coefficient(self) -> float:
        """β for the next batch, from the runs before it (1 before any)."""
        if not self.f:
            return 1.0
        w = np.exp(np.concatenate(self.logw))
        wf, wg = w * np.concatenate(self.f), w * np.concatenate(self.g)
        var = float(np.var(wg))
        return float(np.cov(wf, wg, bias=True)[0, 1] / var) if var > 0 else 0.0


def certify(
    sim: Simulator | System,
    plan: Plan,
    controller: PlanController,
    settings: CertificationSettings | None = None,
    executor: Executor | None = None,
) -> CertificationResult:
    """Certify ``plan``'s success probability under ``controller`` in ``sim`` (module docstring):
    batches of simulator runs on chosen draws until the interval meets ``settings`` or the budget
    runs out; the result says which.

    ``sim`` is the needle simulator or any :class:`~needle_py.contract.System` with the default
    draws (no ``draw_run`` of its own): its runs go over its ``step`` on the chosen normals
    (:func:`~needle_py.validation.montecarlo.run_system_chunk`), the control variate is its linear
    closed loop (:func:`~needle_py.certification.linear.system_linear_closed_loop`) and the
    proposal's design points are those of its stage constraints (its goal has none); ``solver`` does
    not apply. Batch k draws from the stream a System's plain Monte Carlo with the same seed gives
    its run k (PCG64 keyed by (seed, k)): compare with a Monte Carlo of another seed."""
    s = (settings if settings is not None else CertificationSettings()).checked()
    check_executor(executor)
    linear = linear_closed_loop(sim, plan, controller, s.mode)
    request = MonteCarloRequest(sim, plan, controller, s.batch_size, s.seed, s.mode, 0, s.chunk, s.solver)
    return certify_runs(linear, lambda xi: simulator_success(request, xi, executor), s)


def certify_runs(
    linear: LinearClosedLoop,
    simulate: Callable[[NDArray[np.float64]], NDArray[np.bool_]],
    settings: CertificationSettings,
) -> CertificationResult:
    """:func:`certify` on a linear closed loop and a simulator given as ``simulate`` (rows of ξ
    (n, d) to the simulator's success (n,)): the proposal, the control variate's mean and the
    batches until the interval meets ``settings`` or the budget runs out. :func:`certify` passes
    the plan's; a test may pass a stand-in whose success probability is known exactly."""
    s = settings.checked()
    d = linear.size
    proposal = (
        mixture_proposal(linear.design_points(), d, s.defensive, s.max_components)
        if s.uses_importance
        else nominal_proposal(d)
    )
    mu_g, mu_g_var, m = control_mean(linear, proposal, s) if s.uses_control_variate else (0.0, 0.0, 0)
    tally = _Tally()
    z = s.z
    runs = 0
    bound: float | None = None
    while True:
        k = len(tally.f)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence((s.seed, k))))
        n = min(s.batch_runs(k), s.max_runs - runs)
        xi = proposal.sample(rng, n)
        logw = proposal.log_weights(xi)
        tally.beta.append(tally.coefficient() if s.uses_control_variate else 0.0)
        tally.f.append(np.asarray(simulate(xi), dtype=np.float64))
        tally.g.append(linear.success(xi).astype(np.float64))
        tally.logw.append(logw)
        estimate, se = _estimate(tally, mu_g, mu_g_var, z, s)
        runs += n
        failures = runs - int(sum(f.sum() for f in tally.f))
        half = z * se
        wanted = s.half_width if s.half_width is not None else (s.relative_width or 0.0) * (1 - estimate)
        if k >= 1 and failures >= s.min_failures and half <= wanted:
            ended = "reached"
            break
        if k >= 1 and failures < s.min_failures and s.half_width is not None:
            exact = few_failures_bound(failures, runs, s, proposal)
            if 0.5 * exact <= s.half_width:
                ended, bound = "reached", exact
                break
        if runs >= s.max_runs:
            ended = "budget"
            break
    return dataclasses.replace(
        _result(tally, estimate, se, mu_g, mu_g_var, proposal, s, ended, bound), linear_samples=m
    )


def few_failures_bound(
    failures: int, runs: int, s: CertificationSettings, proposal: MixtureProposal
) -> float:
    """An upper bound on the nominal failure probability from ``failures`` failing runs of ``runs``
    drawn from ``proposal`` (module docs, "Few failures"): the one-sided Clopper–Pearson bound at
    level (1 − confidence)/``min_failures`` on the proposal's failure rate, over α₀, the nominal
    density's share of the proposal (1 without design points), at most 1."""
    alpha = (1.0 - s.confidence) / max(s.min_failures, 1)
    share = s.defensive if len(proposal.shifts) else 1.0
    upper = 1.0 if failures >= runs else float(stats.beta.ppf(1.0 - alpha, failures + 1, runs - failures))
    return min(1.0, upper / share)


def simulator_success(
    request: MonteCarloRequest, xi: NDArray[np.float64], executor: Executor | None
) -> NDArray[np.bool_]:
    """The simulator's success on each row of ``xi`` (n, d): the request's runs on chosen normals,
    in chunks of ``request.chunk``, one task each."""
    request = dataclasses.replace(request, n_runs=len(xi))
    tasks = [
        dataclasses.replace(c, normals=xi[c.first_run : c.first_run + c.n_runs]) for c in chunks_of(request)
    ]
    parts = run_tasks(run_chunk, tasks, executor)
    return np.concatenate([p.columns["success"] for p in parts]).astype(bool)


def control_mean(
    linear: LinearClosedLoop, proposal: MixtureProposal, s: CertificationSettings
) -> tuple[float, float, int]:
    """μ̂_g = mean of w g (or 1 − w (1 − g), or g from φ: :func:`linear_proposal`) over linear
    runs on the linear stream, its variance and the runs it took: as many as
    :func:`linear_samples_needed` asks of the runs so far (at most ``s.linear_samples``)."""
    proposal, complement = linear_proposal(linear, proposal, s)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence((s.seed, _LINEAR_STREAM))))
    total = total2 = 0.0
    m, wanted = 0, _LINEAR_FIRST
    while m < wanted:
        n = min(wanted - m, _LINEAR_CHUNK)
        xi = proposal.sample(rng, n)
        w, g = np.exp(proposal.log_weights(xi)), linear.success(xi)
        wg = 1 - w * (1 - g) if complement else w * g
        total += float(wg.sum())
        total2 += float((wg**2).sum())
        m += n
        mean = total / m
        # Runs that saw no failure do not show a zero variance: at least one failure's is assumed.
        variance = max(total2 / m - mean * mean, (1 - 1 / m) / m)
        wanted = min(max(linear_samples_needed(variance, mean, s), _LINEAR_FIRST), s.linear_samples)
    return mean, variance / m, m


def linear_proposal(
    linear: LinearClosedLoop, proposal: MixtureProposal, s: CertificationSettings
) -> tuple[MixtureProposal, bool]:
    """How the linear runs of μ̂_g are drawn and read: from φ (g), or from ``proposal`` as w g or as
    1 − w (1 − g) (the complement: the failures weighted, which the mixture's runs at the design
    points are for), whichever has the smallest variance on ``_LINEAR_FIRST`` pilot runs (their own
    streams, then set aside, so that the choice does not bias the mean; φ's taken as at least that
    of one failure among them, since they see none of a rare one). Near p = 1 the mixture's
    w g has variance ≈ 1/α₀ − 1 where φ's g has p(1 − p) and the complement less still.
    Returns (the proposal, whether to read the complement)."""
    if not len(proposal.shifts):
        return proposal, False
    nominal = nominal_proposal(linear.size)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence((s.seed, _LINEAR_STREAM + 1))))
    xi = proposal.sample(rng, _LINEAR_FIRST)
    w, g = np.exp(proposal.log_weights(xi)), linear.success(xi)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence((s.seed, _LINEAR_STREAM + 2))))
    g_nominal = linear.success(nominal.sample(rng, _LINEAR_FIRST))
    # φ's pilot sees no failure of a rare one: its variance is taken as at least one failure's.
    floor = (1 - 1 / _LINEAR_FIRST) / _LINEAR_FIRST
    choices = [
        (max(float(np.var(g_nominal)), floor), nominal, False),
        (float(np.var(w * g)), proposal, False),
        (float(np.var(w * (1 - g))), proposal, True),
    ]
    _, chosen, complement = min(choices, key=lambda c: c[0])
    return chosen, complement


def linear_samples_needed(variance: float, mean: float, s: CertificationSettings) -> int:
    """Linear runs whose mean has standard error ≤ :data:`LINEAR_SHARE` · h/z, for runs of
    variance ``variance`` (of w g) and mean ``mean``: h the requested half-width, or for a relative
    width that fraction of the linear loop's failure probability 1 − ``mean`` (module docstring)."""
    h = s.half_width if s.half_width is not None else (s.relative_width or 0.0) * max(1.0 - mean, 0.0)
    if not h > 0:
        return s.linear_samples
    return int(min(math.ceil(variance * (s.z / (LINEAR_SHARE * h)) ** 2), s.linear_samples))


def _estimate(
    tally: _Tally, mu_g: float, mu_g_var: float, z: float, s: CertificationSettings
) -> tuple[float, float]:
    """The estimate and its standard error (module docstring), the simulator runs' share of the
    variance with :func:`pseudo_variance`."""
    N = sum(len(f) for f in tally.f)
    total, var = 0.0, 0.0
    for f, g, logw, beta in zip(tally.f, tally.g, tally.logw, tally.beta, strict=True):
        w = np.exp(logw)
        h = w * f - beta * (w * g - mu_g)
        total += float(h.sum())
        var += len(h) * float(np.var(h, ddof=1))
    beta_bar = sum(len(f) * b for f, b in zip(tally.f, tally.beta, strict=True)) / N
    runs_var = pseudo_variance(var / N**2, tally, beta_bar, z, s)
    return total / N, math.sqrt(runs_var + beta_bar**2 * mu_g_var)


def pseudo_variance(
    runs_var: float, tally: _Tally, beta_bar: float, z: float, s: CertificationSettings
) -> float:
    """The runs' variance ``runs_var`` with the pseudo-runs' (module docstring, Stopping): c z² of
    them (c = :data:`FLOOR_RUNS`) departing by ŵ = max(1, |β̄|) rms(w) (such a run moves h by w or
    β w), v = c z² ŵ²/N². For a half-width, max(runs_var, v); for a relative width, runs_var +
    (1 − D/(c z²))₊ v, D the runs seen on which h departs from the rest (the simulator and the
    linear loop disagree; without the control variate, the simulator fails)."""
    w2 = np.exp(2 * np.concatenate(tally.logw))
    v = FLOOR_RUNS * z * z * max(1.0, abs(beta_bar)) ** 2 * float(w2.mean()) / len(w2) ** 2
    if s.half_width is not None:
        return max(runs_var, v)
    f = np.concatenate(tally.f)
    seen = int(np.sum(f != np.concatenate(tally.g))) if s.uses_control_variate else int(np.sum(f == 0))
    return runs_var + max(0.0, 1 - seen / (FLOOR_RUNS * z * z)) * v


def variance_reduction(estimate: float, se: float, runs: int, failures: int) -> tuple[float | None, str]:
    """p̂(1 − p̂)/N over se², or None and why it says nothing (:class:`CertificationResult`)."""
    if not 0 < estimate < 1:
        return None, (
            f"undefined: the estimate is {estimate:.4g} ({failures} of {runs} runs failed), so plain "
            "Monte Carlo's variance p(1 − p)/N is estimated as 0 or less; the interval is the measure"
        )
    if not se > 0:
        return None, "undefined: the estimate's variance is 0"
    return estimate * (1 - estimate) / runs / se**2, ""


def _result(
    tally: _Tally,
    estimate: float,
    se: float,
    mu_g: float,
    mu_g_var: float,
    proposal: MixtureProposal,
    s: CertificationSettings,
    ended: str,
    failure_bound: float | None = None,
) -> CertificationResult:
    f = np.concatenate(tally.f)
    logw = np.concatenate(tally.logw)
    N = len(f)
    w = np.exp(logw)
    if failure_bound is not None:  # stopped on few failures: the exact bound (module docs)
        interval = (min(1.0 - failure_bound, estimate), 1.0)
    elif s.method == "plain":
        interval = wilson_interval(int(f.sum()), N, s.z)
    else:
        interval = (max(0.0, estimate - s.z * se), min(1.0, estimate + s.z * se))
    vrf, note = variance_reduction(estimate, se, N, N - int(f.sum()))
    return CertificationResult(
        estimate=estimate,
        interval=interval,
        standard_error=se,
        runs=N,
        batches=len(tally.f),
        method=s.method,
        ended=ended,
        variance_reduction=vrf,
        variance_reduction_note=note,
        effective_sample_size=float(w.sum() ** 2 / (w**2).sum()),
        control_mean=mu_g if s.uses_control_variate else None,
        control_mean_se=math.sqrt(mu_g_var),
        coefficients=np.array(tally.beta),
        success=f.astype(bool),
        linear_success=np.concatenate(tally.g).astype(bool),
        log_weights=logw,
        proposal=proposal,
        confidence=s.confidence,
        settings=s,
        failure_bound=failure_bound,
    )
