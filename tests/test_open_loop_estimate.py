"""The open-loop estimate (issue 14): the closed-loop estimator on the controller's linear model with
zero gains, against the open-loop Monte Carlo; ``loop="closed"`` as it was.

The claim tested (docs/experiments.md, "Open loop, estimated and chosen"): over the planner's
candidates of the default scene (10) and of the six suite scenes (3 each), seed 0, 1,000 open-loop
runs each (``scripts/open_loop_accuracy.py``), the truncated open-loop estimate's error (estimate −
Monte Carlo) had mean −2.0 points and standard deviation 4.6 points between plans (MAE 4.0, largest
−10.3): conservative, most likely because one half-plane per obstacle and stage excludes more than
the obstacle once the open loop's spread is wide. The closed-loop estimate taken for the open loop
was about 40 points too high on the same plans. Those 28 plans x 1,000 runs are beyond CI time; the
tests below assert the bounds the claim implies for fewer plans, with their power.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from mc_cases import colliding_scene, two_cysts_case
from needle_py.estimation.constraints import (
    NeedleConstraints,
    needle_success_probability,
    plan_success_probability,
)
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.estimation.lqgmp import closed_loop_of
from needle_py.estimation.probability import LinearGaussianLoop
from needle_py.validation.montecarlo import monte_carlo
from planned import first_candidates
from stats import PER_PLAN_Z, Z_POWER, Z_TEST, mean_error_bounds, rate_se

METHODS = ("truncated", "boole", "lqgmp")
#: The claim (module docstring): mean and between-plan standard deviation of estimate − Monte Carlo.
CLAIM_BIAS, CLAIM_SPREAD = -0.020, 0.046
RUNS = 600
MC_SEED = 7


def _two_cysts():
    """The two-cyst plan (tests/mc_cases.py): collides often in closed loop, more in open loop."""
    return two_cysts_case()


@functools.lru_cache(maxsize=None)
def _candidates(name: str, n: int):
    """The planner's first ``n`` candidates of a scene (seed 0, ends on the plan count), each with
    its persistent controller (tissue sensor)."""
    scene, sim, plans = first_candidates(name, n)  # planned once per test run (tests/planned.py)
    return scene, sim, [(p, design_controller(linearize(sim, p), scene, "persistent")) for p in plans]


def test_the_closed_loop_estimate_is_unchanged() -> None:
    """``loop="closed"`` (and the default) is the path from before the option: the controller's own
    gains (closed_loop_of), the same numbers bit for bit, for every method."""
    scene, _, _, pc = _two_cysts()
    before = closed_loop_of(pc.controller)
    for loop in (pc.closed_loop(), pc.closed_loop("closed")):
        np.testing.assert_array_equal(loop[0].F, before.F)
        np.testing.assert_array_equal(loop[0].G, before.G)
    _, Q, R0 = pc.closed_loop()
    for m in METHODS:
        old = needle_success_probability(
            LinearGaussianLoop(before.F, before.G, Q, R0, n_x=before.n),
            NeedleConstraints(scene, pc.x_nominal),
            method=m,
        )
        for new in (
            plan_success_probability(pc, scene, m),
            plan_success_probability(pc, scene, m, loop="closed"),
        ):
            assert new.probability == old.probability, m
            np.testing.assert_array_equal(new.stage_factors, old.stage_factors)


def test_the_open_loop_is_the_zero_gain_loop() -> None:
    """F_t = blockdiag(A_t, A_t), the estimate receives no noise and starts at 0: x̄ evolves as the
    uncontrolled linear model, the same noise and initial covariance as the closed loop."""
    _, _, _, pc = _two_cysts()
    m, n = pc.controller.model, pc.controller.model.n
    (closed, Qc, R0c), (opened, Qo, R0o) = pc.closed_loop("closed"), pc.closed_loop("open")
    np.testing.assert_array_equal(opened.F[:, :n, :n], m.A)
    np.testing.assert_array_equal(opened.F[:, n:, n:], m.A)
    assert not opened.F[:, :n, n:].any() and not opened.F[:, n:, :n].any() and not opened.G[:, n:].any()
    np.testing.assert_array_equal(opened.G[:, :n], closed.G[:, :n])
    np.testing.assert_array_equal(Qo, Qc)
    np.testing.assert_array_equal(R0o, R0c)
    with pytest.raises(ValueError, match="loop"):
        pc.closed_loop("half")
    with pytest.raises(ValueError, match="loop"):
        plan_success_probability(pc, colliding_scene("both"), loop="feedback")


def test_the_open_loop_estimate_reads_no_sensor() -> None:
    """A controller designed for world-frame imaging gives the open-loop estimate of one designed for
    tissue-frame imaging (their linearisations, condensed and full, agree to round-off), while their
    closed-loop estimates differ."""
    scene, sim, plan, tissue = _two_cysts()
    world = design_controller(linearize(sim, plan, sensor="world"), scene, "persistent")
    for m in METHODS:
        a = plan_success_probability(tissue, scene, m, loop="open").probability
        b = plan_success_probability(world, scene, m, loop="open").probability
        assert a == pytest.approx(b, abs=1e-9), m
    closed = [plan_success_probability(pc, scene).probability for pc in (tissue, world)]
    assert abs(closed[0] - closed[1]) > 1e-3


def test_the_open_loop_estimate_agrees_with_the_open_loop_monte_carlo(capsys) -> None:
    """The truncated open-loop estimate against 600 open-loop runs (seed 7, not the claim's) on six
    plans: the default scene's first three candidates, the first suite scene's (suite-hexagon) first
    two, and the two-cyst plan.

    - Per plan: estimate − rate within the claim's bias ± 2.58 spread ± 3.29 se (se <= 2.0 points):
      [−13.8, +9.8] points plus sampling. Detectable with 90% power: one plan's error above about
      +19 or below −23 points (± 4.57 se beyond the claim's range).
    - Over the six: the mean error within the claim's bias ± 3.29 sd (stats.mean_error_bounds, sd
      about 2.0 points, the claim's 4.6-point spread over 6 plans: ±6.7 points). Detectable with
      90% power: a shift of the mean error by 9.3 points (4.57 sd; printed). Taking the closed-loop
      estimate for the open loop (the gains not zeroed) shifts it by about 40 points (caught);
      dropping P_0 from the open loop by about 10, at the edge of that power. Measured: mean error
      −4.5 points.
    """
    cases = [
        (f"{name} #{i}", scene, sim, plan, pc)
        for name, n in (("default", 3), ("suite-hexagon", 2))
        for scene, sim, pairs in [_candidates(name, n)]
        for i, (plan, pc) in enumerate(pairs)
    ]
    cases.append(("two cysts", *_two_cysts()))
    errors, ses = [], []
    for label, scene, sim, plan, pc in cases:
        estimate = plan_success_probability(pc, scene, loop="open").probability
        mc = monte_carlo(sim, plan, None, RUNS, seed=MC_SEED, loop="open")
        se = rate_se(mc.success_rate, RUNS)
        e = estimate - mc.success_rate
        low = CLAIM_BIAS - PER_PLAN_Z * CLAIM_SPREAD - Z_TEST * se
        high = CLAIM_BIAS + PER_PLAN_Z * CLAIM_SPREAD + Z_TEST * se
        with capsys.disabled():
            print(
                f"{label}: open-loop estimate {estimate:.3f}, Monte Carlo {mc.success_rate:.3f} {mc.counts}, "
                f"error {100 * e:+.1f} points (allowed [{100 * low:+.1f}, {100 * high:+.1f}])"
            )
        assert low <= e <= high, (label, estimate, mc.success_rate)
        errors.append(e)
        ses.append(se)
    lo, hi = mean_error_bounds(CLAIM_BIAS, CLAIM_SPREAD, ses)
    mean = float(np.mean(errors))
    detectable = (Z_TEST + Z_POWER) * (hi - lo) / (2 * Z_TEST)
    with capsys.disabled():
        print(
            f"mean error {100 * mean:+.2f} points, allowed [{100 * lo:+.2f}, {100 * hi:+.2f}]; "
            f"detectable shift {100 * detectable:.1f} points"
        )
    assert lo <= mean <= hi
