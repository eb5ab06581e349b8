"""Closed-loop Monte Carlo (model §8): reproducible at any thread count, exact without noise,
its spread against the LQG-MP a-priori covariance, and against a slow Python loop over sim.step."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import needle_py
from mc_cases import (
    ABOVE_AT,
    BELOW_AT,
    CYST_RADIUS,
    GENTLE,
    assert_same,
    colliding_scene,
    core_runs,
    everything,
    gentle_plan,
    run_case,
)
from needle_py import Scene, Simulator
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import covariances, design_controller
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import Plan
from needle_py.validation.montecarlo import monte_carlo, wilson_interval
from planned import first_candidates
from stats import (
    ACCURACY_CLAIMS,
    FULL_PRECISION,
    Z_POWER,
    Z_TEST,
    assert_rate_agrees,
    assert_spread_ratio,
    detectable_mae,
    detectable_mean_shift,
    detectable_spread_ratio,
    mae_bound,
    mean_error_bounds,
    per_plan_allowance,
    rate_se,
    runs_for_spread,
    runs_for_two_rates,
    two_rate_z,
    two_spread_ratio_interval,
)

# A plan that stays off the curvature bounds (a saturated plan loses half of every correction to
# clamping, which the linear model does not see) and reaches the target.
SMOOTH = np.c_[np.full(34, 2.0), np.r_[[-0.9] * 8, [0.0] * 4, [0.9] * 22]]


@pytest.fixture(scope="module")
def plan(sim: Simulator) -> Plan:
    return Plan.from_controls(sim, SMOOTH)


@pytest.fixture(scope="module")
def controller(sim: Simulator, plan: Plan, scene: Scene):
    return design_controller(linearize(sim, plan), scene, "persistent")


def test_wilson_interval_matches_the_closed_form() -> None:
    lo, hi = wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)


def test_a_wilson_interval_holds_its_rate_at_the_ends() -> None:
    """The score interval always contains the observed rate; at 0 or n successes round-off used to
    put its end an ulp short of it (194 of 1,716 such cases up to n = 3,000 had hi < 1 at k = n)."""
    for n in range(1, 3001, 7):
        for k in {0, 1, n - 1, n}:
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)


def test_same_seed_same_result_other_seed_other_result(sim, plan, controller) -> None:
    a = monte_carlo(sim, plan, controller, 24, seed=5)
    b = monte_carlo(sim, plan, controller, 24, seed=5)
    assert_same(everything(a), everything(b), "same seed")
    c = monte_carlo(sim, plan, controller, 24, seed=6)
    assert not np.array_equal(a.final_deviation, c.final_deviation)


# 40 runs of the two-cyst plan (about half collide, on both cysts) keeping 25 trajectories: with
# chunk=7 the 25th run falls inside the fourth chunk (runs 21-27), where an offset applied twice
# keeps none of runs 21-24.
CHUNK_CASE = dict(n_runs=40, seed=7, keep=25)


@pytest.fixture(scope="module")
def chunk_reference():
    return everything(run_case(chunk=1024, **CHUNK_CASE))


def test_everything_a_monte_carlo_returns_is_independent_of_the_chunking(chunk_reference) -> None:
    """Trajectories, counts, collisions by obstacle and stage, final deviations, rate and interval:
    identical for chunk=7, 1 and 1024 (the regression test of the chunked-trajectory bug: 25 kept
    trajectories, not 21)."""
    ref = chunk_reference
    assert ref["trajectories"].shape == (25, 35, 4)
    assert (
        ref["counts.collided"] > 0 and ref["counts.success"] > 0 and np.all(ref["collisions"].sum(axis=1) > 0)
    )
    for chunk in (7, 1):
        assert_same(everything(run_case(chunk=chunk, **CHUNK_CASE)), ref, f"chunk={chunk}")


def test_per_run_outcomes_of_the_core_do_not_depend_on_how_runs_are_split() -> None:
    """The core's per-run arrays (success, collided, exited, in_target, first collision's obstacle and
    stage, final deviation, trajectories) for runs 0-39 in one call equal those of calls for runs
    0-6, 7-13, ..., each with the same absolute keep_trajectories."""
    from needle_py.estimation.linearization import linearize

    scene = colliding_scene("both")
    sim = Simulator(scene)
    plan = gentle_plan(sim)
    pc = design_controller(linearize(sim, plan), scene, "persistent")
    n, keep = CHUNK_CASE["n_runs"], CHUNK_CASE["keep"]
    whole = core_runs(sim, plan, pc, 7, 0, n, keep)
    parts = [core_runs(sim, plan, pc, 7, first, min(7, n - first), keep) for first in range(0, n, 7)]
    joined = {k: np.concatenate([p[k] for p in parts]) for k in whole}
    assert_same(joined, whole, "core chunks")
    assert (
        whole["trajectories"].shape[0] == keep
        and np.any(whole["collision_obstacle"] == 0)
        and np.any(whole["collision_obstacle"] == 1)
    )


def test_identical_results_with_one_and_two_threads(tmp_path, chunk_reference) -> None:
    """Everything the Monte Carlo returns, in fresh processes with RAYON_NUM_THREADS=1 and 2 (the
    thread pool is sized when a process first uses it, so only a subprocess can change it), equals
    the in-process result, with chunk=7 in both."""
    script = textwrap.dedent(
        """
        import sys, numpy as np
        sys.path.insert(0, sys.argv[2])
        from mc_cases import everything, run_case
        import needle_py
        r = run_case(chunk=7, n_runs=int(sys.argv[3]), seed=int(sys.argv[4]), keep=int(sys.argv[5]))
        np.savez(sys.argv[1], origin=np.array(needle_py.__file__), **everything(r))
        """
    )
    tests_dir = str(Path(__file__).parent)
    for threads in ("1", "2"):
        out = tmp_path / f"mc{threads}.npz"
        env = {**os.environ, "RAYON_NUM_THREADS": threads}
        args = [str(CHUNK_CASE[k]) for k in ("n_runs", "seed", "keep")]
        subprocess.run(
            [sys.executable, "-c", script, str(out), tests_dir, *args], check=True, env=env, cwd=tmp_path
        )
        with np.load(out) as data:
            got = {k: data[k] for k in data.files}
        # The subprocess imported the package under test, not another install.
        assert Path(str(got.pop("origin"))).resolve().parent == Path(needle_py.__file__).resolve().parent
        assert_same(got, chunk_reference, f"RAYON_NUM_THREADS={threads}")


def test_without_noise_every_run_is_the_nominal_replay(scene) -> None:
    quiet = scene.with_changes(
        uncertainty={
            name: 0.0
            for name in (
                "log_sigma_youngs_modulus",
                "sigma_poisson_ratio",
                "log_sigma_friction",
                "log_sigma_cutting_force",
                "sigma_insertion",
                "sigma_curvature",
                "imaging_noise",
                "initial_position",
                "initial_heading",
            )
        }
    )
    sim = Simulator(quiet)
    plan = Plan.from_controls(sim, SMOOTH)
    pc = design_controller(linearize(sim, plan), quiet, "per_stage")
    r = monte_carlo(sim, plan, pc, 6, seed=0, keep_trajectories=2, solver="full")
    assert np.all(r.final_deviation == 0.0)
    np.testing.assert_array_equal(r.trajectories[0], plan.reduced)
    assert r.success_rate == 1.0
    # The condensed solve (model §11) replays it to round-off, not to the bit.
    c = monte_carlo(sim, plan, pc, 6, seed=0, keep_trajectories=2, solver="condensed")
    assert np.abs(c.final_deviation).max() <= 1e-9 and c.success_rate == 1.0 and c.fallbacks == 0


# docs/verification.md: "without obstacles its final tip spread is within 5% of the LQG-MP prediction
# with the tissue sensor". 1,500 runs per noise model (CI) detect a 14% spread error with 90% power;
# NEEDLE_TEST_FULL=1 (stats.FULL_PRECISION) runs 13,172, which detect 8%.
SPREAD_CLAIM = 0.05
SPREAD_RUNS = runs_for_spread(0.08, SPREAD_CLAIM) if FULL_PRECISION else 1500


@pytest.fixture(scope="module")
def open_loop_spreads(scene):
    """Tissue sensor, no obstacles, the gentle plan: per noise model, the controller designed on it,
    SPREAD_RUNS Monte-Carlo runs in the same mode; the final std of x and LQG-MP's prediction of it."""
    open_scene = scene.with_changes(obstacles=())
    sim = Simulator(open_scene)
    plan = Plan.from_controls(sim, GENTLE)
    lin = linearize(sim, plan)
    out = {}
    for model in ("persistent", "per_stage"):
        pc = design_controller(lin, open_scene, model)
        predicted = np.sqrt(np.diag(pc.apriori().cov[-1])[:4])
        r = monte_carlo(sim, plan, pc, SPREAD_RUNS, seed=11, mode=model)
        out[model] = (r.final_std, predicted)
    return out


@pytest.mark.parametrize("model", ["persistent", "per_stage"])
def test_final_spread_matches_lqgmp_without_obstacles(open_loop_spreads, model) -> None:
    """Gentle curvature commands (|c| <= 0.3: at |c| = 0.9 clamping cuts corrections and the spread is
    35% above LQG-MP's), tissue sensor, no obstacles, both noise models (controller and Monte Carlo
    alike): the final std of the tip (x, y) over 1,500 runs is within the docs' 5% of LQG-MP's
    a-priori prediction plus the χ² interval (±6% at 0.1%): allowed ratio [0.89, 1.11]. Detectable
    with 90% power (stats.detectable_spread_ratio, printed): a ratio off by 14%, not the claim's 5%
    (4,831 runs would detect 10%, three times this test's 30 s). At the claim's precision:
    ``NEEDLE_TEST_FULL=1 pytest tests/test_montecarlo.py -k final_spread_matches`` (13,172 runs per
    model, nine times the CI run: detects 8%, allowed [0.93, 1.07]; measured (x, y) 0.981, 0.999
    persistent and 1.049, 1.005 per-stage, 416 s under a load of 5 on 2 cores).

    Not claimed, and printed only: the inserted length L, whose final std is 14% above LQG-MP's
    (persistent) and 2.2x it (per-stage tissue): the per-stage model misses how a stage's own E,
    μ_f, F_c stretch the shaft's cut."""
    measured, predicted = open_loop_spreads[model]
    print(
        f"{model}: final std (x, y, L): Monte Carlo {np.round(measured[[0, 1, 3]], 3)} mm, LQG-MP "
        f"{np.round(predicted[[0, 1, 3]], 3)} mm, ratio {np.round(measured[[0, 1, 3]] / predicted[[0, 1, 3]], 3)}"
    )
    detectable = detectable_spread_ratio(SPREAD_RUNS, SPREAD_CLAIM)
    print(f"{SPREAD_RUNS} runs: a spread error of {detectable:.1%} is detected with 90% power")
    assert detectable <= (0.08 if FULL_PRECISION else 0.15)
    assert_spread_ratio(
        measured[:2], predicted[:2], SPREAD_RUNS, SPREAD_CLAIM, what=f"{model} final tip spread"
    )


def test_per_stage_noise_changes_the_spread_measurably(open_loop_spreads) -> None:
    """Per-stage tissue noise (E, μ_f, F_c drawn afresh every stage) is a promise of the simulator:
    the two Monte Carlos of the gentle plan (1,500 runs each, independent streams) differ in the final
    std of the inserted length L by far more than the F interval of two equal spreads (±9% at 0.1%):
    a Monte Carlo that ignored the mode would fail. (LQG-MP predicts 0.78x for per-stage against
    persistent; the simulator gives about 1.5x: see the L note above.) The tip's (x, y) spreads,
    which the noise models predict within 5% of each other, are not a usable signal."""
    (m_pers, p_pers), (m_ps, p_ps) = open_loop_spreads["persistent"], open_loop_spreads["per_stage"]
    lo, hi = two_spread_ratio_interval(SPREAD_RUNS, SPREAD_RUNS)
    predicted, measured = p_ps[3] / p_pers[3], m_ps[3] / m_pers[3]
    print(
        f"std of final L, per-stage / persistent: LQG-MP {predicted:.3f}, Monte Carlo {measured:.3f} "
        f"(equal-spread F interval [{lo:.3f}, {hi:.3f}])"
    )
    assert not lo <= predicted <= hi  # the noise models themselves differ measurably
    assert not lo <= measured <= hi


PERSISTENT_SPREADS = (
    "log_sigma_youngs_modulus",
    "sigma_poisson_ratio",
    "log_sigma_friction",
    "log_sigma_cutting_force",
)


def world_spread_ratio(scene: Scene, n_runs: int) -> tuple[np.ndarray, np.ndarray]:
    sim = Simulator(scene)
    plan = Plan.from_controls(sim, GENTLE)
    pc = design_controller(linearize(sim, plan, sensor="world"), scene, "persistent")
    predicted = np.sqrt(np.diag(pc.apriori().cov[-1])[:2])
    r = monte_carlo(sim, plan, pc, n_runs, seed=11)
    return r.final_std[:2], predicted


# docs/verification.md: "with the world sensor (0.98, 1.30)" (docs/experiments.md: lateral 1.30x).
WORLD_RATIO_CLAIM = (0.98, 1.30)


def test_world_sensor_final_spread_against_lqgmp_without_obstacles(scene) -> None:
    """The world sensor (tip and target centre in image coordinates) through the same pipeline:
    persistent tissue, no obstacles, 1,000 runs.

    Along the needle the spread is within 15% of LQG-MP's. Laterally it is not: the image of the
    tip depends on the heading through the cutting force's direction (13 mm/rad at the entry,
    2.4 mm/rad at the end), a sensitivity proportional to F_c/E, so the observation is bilinear in
    the state and the tissue parameters, which the linear model cannot carry. In a Python replay of
    this loop (400 runs) the fifth of the runs with ln(F_c/E) more than 0.3 above nominal had a
    lateral spread of 0.50 mm, the rest 0.28 mm against 0.27 predicted. With the parameters known
    the spread matches on both axes (next test); here the lateral ratio is about 1.3 (1.1 on the
    interquartile range; 1.47 and 1.33 with the one-step H).

    Checked against the documented figures (ratio 0.98 along, 1.30 across), each allowed 5% plus the χ²
    interval of 1,000 runs (±7.4% at 0.1%): the lateral gap is a stated model error, not a free bound;
    a lateral ratio of 1.0 or of 1.5 fails."""
    measured, predicted = world_spread_ratio(scene.with_changes(obstacles=()), 1000)
    ratio = measured / predicted
    print(
        f"world sensor, final tip std: Monte Carlo {np.round(measured, 3)} mm, LQG-MP {np.round(predicted, 3)} mm, "
        f"ratio {np.round(ratio, 3)}"
    )
    assert_spread_ratio(
        measured, predicted * np.array(WORLD_RATIO_CLAIM), 1000, 0.05, what="world sensor spread vs README"
    )


def test_world_sensor_final_spread_matches_lqgmp_with_known_tissue(scene) -> None:
    """With the persistent parameters known (their spreads 0) the world sensor's observation is
    linear enough: the final spread is within the README's 5% of LQG-MP's on both axes plus the χ²
    interval of 600 runs (±9.6% at 0.1%), so the gap above is the parameters' and not the filter's or
    the observation model's (the lateral 1.31 of the test above fails here)."""
    known = scene.with_changes(obstacles=(), uncertainty=dict.fromkeys(PERSISTENT_SPREADS, 0.0))
    measured, predicted = world_spread_ratio(known, 600)
    ratio = measured / predicted
    print(
        f"world sensor, known tissue: Monte Carlo {np.round(measured, 3)} mm, LQG-MP {np.round(predicted, 3)} mm, "
        f"ratio {np.round(ratio, 3)}"
    )
    assert_spread_ratio(measured, predicted, 600, 0.05, what="world sensor spread, known tissue")


COLLIDING_RUNS = 600


def colliding_rows(n_runs: int) -> list[dict]:
    rows = []
    for sides, gap in (("below", 0.0), ("above", 0.0), ("both", 0.2)):
        scene = colliding_scene(sides, gap)
        sim = Simulator(scene)
        plan = gentle_plan(sim)
        for sensor in ("tissue", "world"):
            lin = linearize(sim, plan, sensor=sensor)
            for model in ("persistent", "per_stage"):
                pc = design_controller(lin, scene, model)
                estimate = plan_success_probability(pc, scene).probability
                r = monte_carlo(sim, plan, pc, n_runs, seed=3, mode=model)
                rows.append(dict(sides=sides, sensor=sensor, model=model, estimate=estimate, mc=r))
    return rows


@pytest.mark.slow
def test_estimate_agrees_with_monte_carlo_on_plans_that_collide_often() -> None:
    """The truncated estimate against 600 closed-loop runs on 3 plans that collide 25-50% of the
    time (one or two cysts 0.2 mm from the nominal path, tests/mc_cases.py), both sensors, both noise
    models (controller and Monte Carlo alike): 12 comparisons, 7,200 runs.

    The claims (stats.ACCURACY_CLAIMS, docs/experiments.md) are over the planner's candidates with
    10^4 runs each; these grazing plans are harder, and 12 x 600 runs cannot reproduce a 1.6-point
    MAE: what is asserted is the bound the claims imply for them, with the power stated.

    Per plan: |estimate − rate| <= |bias| + 2.58 spread of the claim + Z_TEST se (se <= 2.0 points):
    13-17 points. Over the 12: the mean |error| within the claimed MAE (2.1 on average over the
    rows) plus sampling (stats.mae_bound: 6.2 points here) and the mean signed error within the
    claimed bias (+1.45 on average) ± 3.29 sd (stats.mean_error_bounds, sd ≈ 1.0 point:
    [−1.8, +4.7]). Detectable with 90% power (the printed figures): a per-plan error of 16-19
    points, an MAE of 7.2 points, a shift of the mean error by 4.5 points. The claim's own
    plan-to-plan spread (2.3-3.1 points) over 12 plans is what limits this; a bias of the
    estimator itself is caught by tests/test_probability.py's exact checks. Measured (seed 3):
    MAE 5.3 points, mean error +1.6 (docs/verification.md's figures). More runs barely help (at
    2,400 a plan, four times these 40 s, the detectable MAE is still about 5 points); the claimed
    1.6-2.5 points at their precision are the planner's candidates', ``needle-plan experiment
    accuracy --seed 0 --sensors tissue,world`` (20 x 10^4 runs each).
    """
    rows = colliding_rows(COLLIDING_RUNS)
    for row in rows:
        r = row["mc"]
        print(
            f"{row['sides']:5s} {row['sensor']:6s} {row['model']:10s} estimate {row['estimate']:.3f}, Monte Carlo "
            f"{r.success_rate:.3f} [{r.interval[0]:.3f}, {r.interval[1]:.3f}], {r.counts}"
        )
    errors, ses = [], []
    for row in rows:
        r, claim = row["mc"], ACCURACY_CLAIMS[(row["sensor"], row["model"])]
        assert 0.25 <= r.success_rate <= 0.75 and r.counts["collided"] >= 0.2 * r.n_runs
        allowance = per_plan_allowance(claim)
        assert_rate_agrees(
            row["estimate"],
            r.counts["success"],
            r.n_runs,
            allowance,
            what=f"{row['sides']}/{row['sensor']}/{row['model']}",
        )
        errors.append(row["estimate"] - r.success_rate)
        ses.append(rate_se(r.success_rate, r.n_runs))
    errors = np.array(errors)
    mae = float(np.mean(np.abs(errors)))
    claim_mae = float(np.mean([ACCURACY_CLAIMS[(r["sensor"], r["model"])]["mae"] for r in rows]))
    claim_spread = float(np.mean([ACCURACY_CLAIMS[(r["sensor"], r["model"])]["spread"] for r in rows]))
    claim_bias = float(np.mean([ACCURACY_CLAIMS[(r["sensor"], r["model"])]["bias"] for r in rows]))
    bound = mae_bound(claim_mae, claim_spread, ses)
    lo, hi = mean_error_bounds(claim_bias, claim_spread, ses)
    # The power (stats.detectable_mae, stats.detectable_mean_shift): Z_TEST + Z_POWER sd of the mean
    # |error| and of the mean error over the 12 beyond the claim.
    print(f"errors (points): {np.round(100 * errors, 1)}")
    print(
        f"MAE {100 * mae:.2f} points (claim {100 * claim_mae:.2f}, bound {100 * bound:.2f}, detectable "
        f"{100 * detectable_mae(claim_mae, claim_spread, ses):.1f}), mean error {100 * errors.mean():+.2f} (claim "
        f"{100 * claim_bias:+.2f}, allowed [{100 * lo:+.2f}, {100 * hi:+.2f}], detectable shift "
        f"{100 * detectable_mean_shift(claim_spread, ses):.1f})"
    )
    assert mae <= bound
    assert lo <= errors.mean() <= hi


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    t = float(np.clip(np.dot(p - a, d) / max(np.dot(d, d), 1e-300), 0.0, 1.0))
    return float(np.hypot(*(a + t * d - p)))


def test_collisions_are_counted_on_the_cut_segment() -> None:
    """On the two-cyst plan (about half the runs collide): each run's first collision (obstacle,
    stage) is where its own tissue-frame tip path first comes within the cyst's radius, checked from
    the trajectory with the cyst geometry written here (a 16-gon inscribed in a circle of radius R:
    entering it means a chord within R + the arc's sagitta, 0.01 mm; before that every chord stays
    beyond R cos(π/16)); runs that did not collide never come that close; the aggregated counts and
    collisions by obstacle and stage are the histogram of the per-run records."""
    from needle_py.estimation.linearization import linearize

    scene = colliding_scene("both")
    sim = Simulator(scene)
    plan = gentle_plan(sim)
    pc = design_controller(linearize(sim, plan), scene, "persistent")
    n = 200
    runs = core_runs(sim, plan, pc, 2, 0, n, n)
    centres = [
        np.array([BELOW_AT[0], BELOW_AT[1] - 0.2 - CYST_RADIUS]),
        np.array([ABOVE_AT[0], ABOVE_AT[1] + 0.2 + CYST_RADIUS]),
    ]
    inner = CYST_RADIUS * math.cos(math.pi / 16) - 0.01
    for i in range(n):
        path = runs["trajectories"][i][:, :2]
        o, t = int(runs["collision_obstacle"][i]), int(runs["collision_stage"][i])
        dist = np.array(
            [[_segment_distance(c, path[k], path[k + 1]) for k in range(plan.n_stages)] for c in centres]
        )
        if runs["collided"][i]:
            assert dist[o, t] <= CYST_RADIUS + 0.01, (i, o, t, dist[o, t])
            assert np.all(dist[:, :t] > inner), (i, o, t)
        else:
            assert o < 0 and np.all(dist > inner), i
    r = monte_carlo(sim, plan, pc, n, seed=2)
    hist = np.zeros_like(r.collisions)
    for o, t in zip(runs["collision_obstacle"], runs["collision_stage"], strict=True):
        if o >= 0:
            hist[o, t] += 1
    np.testing.assert_array_equal(r.collisions, hist)
    assert r.collisions.sum() == r.counts["collided"] == runs["collided"].sum() and np.all(
        r.collisions.sum(axis=1) > 0
    )
    assert sum(r.counts.values()) == n and r.counts["success"] == runs["success"].sum()
    print(
        f"success {r.success_rate:.3f}, counts {r.counts}, collisions by obstacle {r.collisions.sum(axis=1)}"
    )


def python_reference_loop(sim: Simulator, plan: Plan, pc, n: int, seed: int) -> tuple[float, np.ndarray]:
    """The same closed loop written in Python over sim.step, with its own random numbers."""
    rng = np.random.default_rng(seed)
    u = sim.scene.uncertainty
    c = pc.controller
    m = c.model
    nominal = sim.nominal_parameters
    ok = 0
    deviations = []
    for _ in range(n):
        s = nominal.copy()
        s[0] *= math.exp(u.log_sigma_youngs_modulus * rng.standard_normal())
        s[2] *= math.exp(u.log_sigma_friction * rng.standard_normal())
        s[3] *= math.exp(u.log_sigma_cutting_force * rng.standard_normal())
        x0 = (
            plan.reduced[0]
            + np.r_[
                u.initial_position * rng.standard_normal(2), u.initial_heading * rng.standard_normal(), 0.0
            ]
        )
        y = sim.with_reduced(plan.states[0], x0)
        xhat = np.zeros(m.n)
        for t in range(plan.n_stages):
            s[4] = u.sigma_insertion * rng.standard_normal()
            s[5] = u.sigma_curvature * rng.standard_normal()
            y = sim.step(y, plan.controls[t] + c.L[t] @ xhat, s)
            du = np.asarray(y.control) - plan.controls[t]
            prior = m.A[t] @ xhat + m.B[t] @ du
            z = sim.observe(y) + u.imaging_noise * rng.standard_normal(2)
            xhat = prior + c.K[t] @ (z - plan.reduced[t + 1][:2] - m.H[t + 1] @ prior)
        final = sim.reduced(y)
        deviations.append(final - plan.reduced[-1])
        ok += bool(sim.scene.target.contains(final[:2]) and not y.collided and not y.exited)
    return ok / n, np.array(deviations)


@pytest.fixture(scope="module")
def small_case() -> tuple[Simulator, Plan, object]:
    """The small scene's first candidate (seed 0) and its persistent controller: a coarse mesh, so
    that the Python loop over sim.step affords enough runs to be a sharp reference."""
    scene, sim, plans = first_candidates("small", 1)  # planned once per test run (tests/planned.py)
    return sim, plans[0], design_controller(linearize(sim, plans[0]), scene, "persistent")


def test_success_rate_agrees_with_a_python_reference_loop(small_case) -> None:
    """The Rust Monte Carlo and an independent Python loop over sim.step (its own random numbers):
    success rates by a two-proportion z test at 0.1% (850 against 8,000 runs: at p ≈ 0.9 a difference
    of 5 points is detected with 90% power, stats.runs_for_two_rates), and the final std of x, y
    and L by the F interval of the two samples (a ratio off by 13% is detected with 90% power)."""
    sim, plan, controller = small_case
    n, n_rust = 850, 8000
    assert runs_for_two_rates(0.05, p=0.9, ratio=n_rust / n) <= n
    lo, hi = two_spread_ratio_interval(n, n_rust)
    # 90% power against a ratio of 1.13: the F interval's upper end sits Z_POWER of its own
    # standard errors (on the log scale) below it.
    assert math.log(1.13) - math.log(hi) >= Z_POWER * (math.log(hi) / Z_TEST)
    ref, ref_dev = python_reference_loop(sim, plan, controller, n, seed=4)
    r = monte_carlo(sim, plan, controller, n_rust, seed=4)
    z = two_rate_z(round(ref * n), n, r.counts["success"], n_rust)
    ratio = ref_dev.std(axis=0, ddof=1)[[0, 1, 3]] / r.final_std[[0, 1, 3]]
    print(
        f"Rust {r.success_rate:.3f} (n={n_rust}) vs Python loop {ref:.3f} (n={n}): z = {z:.2f}; "
        f"final std ratio (x, y, L) {np.round(ratio, 3)} in [{lo:.3f}, {hi:.3f}]"
    )
    assert z < Z_TEST
    assert np.all((lo <= ratio) & (ratio <= hi))


def test_bad_input(sim, plan, controller, scene) -> None:
    with pytest.raises(ValueError, match="n_runs"):
        monte_carlo(sim, plan, controller, 0, seed=0)
    other = Plan.from_controls(sim, SMOOTH[:20])
    with pytest.raises(ValueError, match="another plan"):
        monte_carlo(sim, other, controller, 4, seed=0)
    import dataclasses

    broken = dataclasses.replace(
        controller, controller=dataclasses.replace(controller.controller, L=controller.controller.L * np.nan)
    )
    with pytest.raises(ValueError, match="controller.L"):
        monte_carlo(sim, plan, broken, 4, seed=0)
    with pytest.raises(ValueError, match="mode"):
        monte_carlo(sim, plan, controller, 4, seed=0, mode="sometimes")


def test_covariances_follow_the_scene(scene) -> None:
    cov = covariances(scene)
    u = scene.uncertainty
    assert cov.sp[0, 0] == pytest.approx(u.log_sigma_youngs_modulus**2)
    assert cov.P0[3, 3] == 0.0 and cov.imaging.shape == (2, 2)
