"""Closed-loop Monte Carlo (DESIGN §8): reproducible at any thread count, exact without noise,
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
from mc_cases import assert_same, colliding_scene, core_runs, everything, gentle_plan, run_case

from needle_py.linearization import linearize
from needle_py import Scene, Simulator
from needle_py.constraints import plan_success_probability
from needle_py.design import covariances, design_controller
from needle_py.montecarlo import monte_carlo, wilson_interval
from needle_py.planning import Plan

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
    assert ref["counts.collided"] > 0 and ref["counts.success"] > 0 and np.all(ref["collisions"].sum(axis=1) > 0)
    for chunk in (7, 1):
        assert_same(everything(run_case(chunk=chunk, **CHUNK_CASE)), ref, f"chunk={chunk}")


def test_per_run_outcomes_of_the_core_do_not_depend_on_how_runs_are_split() -> None:
    """The core's per-run arrays (success, collided, exited, in_target, first collision's obstacle and
    stage, final deviation, trajectories) for runs 0-39 in one call equal those of calls for runs
    0-6, 7-13, ..., each with the same absolute keep_trajectories."""
    from needle_py.linearization import linearize

    scene = colliding_scene("both")
    sim = Simulator(scene)
    plan = gentle_plan(sim)
    pc = design_controller(linearize(sim, plan), scene, "persistent")
    n, keep = CHUNK_CASE["n_runs"], CHUNK_CASE["keep"]
    whole = core_runs(sim, plan, pc, 7, 0, n, keep)
    parts = [core_runs(sim, plan, pc, 7, first, min(7, n - first), keep) for first in range(0, n, 7)]
    joined = {k: np.concatenate([p[k] for p in parts]) for k in whole}
    assert_same(joined, whole, "core chunks")
    assert whole["trajectories"].shape[0] == keep and np.any(whole["collision_obstacle"] == 0) and np.any(whole["collision_obstacle"] == 1)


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
        subprocess.run([sys.executable, "-c", script, str(out), tests_dir, *args], check=True, env=env, cwd=tmp_path)
        with np.load(out) as data:
            got = {k: data[k] for k in data.files}
        # The subprocess imported the package under test, not another install.
        assert Path(str(got.pop("origin"))).resolve().parent == Path(needle_py.__file__).resolve().parent
        assert_same(got, chunk_reference, f"RAYON_NUM_THREADS={threads}")


def test_without_noise_every_run_is_the_nominal_replay(scene) -> None:
    quiet = scene.with_changes(uncertainty={name: 0.0 for name in (
        "log_sigma_youngs_modulus", "sigma_poisson_ratio", "log_sigma_friction", "log_sigma_cutting_force",
        "sigma_insertion", "sigma_curvature", "imaging_noise", "initial_position", "initial_heading")})
    sim = Simulator(quiet)
    plan = Plan.from_controls(sim, SMOOTH)
    pc = design_controller(linearize(sim, plan), quiet, "per_stage")
    r = monte_carlo(sim, plan, pc, 6, seed=0, keep_trajectories=2)
    assert np.all(r.final_deviation == 0.0)
    np.testing.assert_array_equal(r.trajectories[0], plan.reduced)
    assert r.success_rate == 1.0


def test_final_spread_matches_lqgmp_without_obstacles(scene) -> None:
    """Persistent tissue, tissue sensor, no obstacles: the final tip's spread over 1,000 runs is
    within 15% of the LQG-MP a-priori covariance per axis (DESIGN §5: the check that matters)."""
    open_scene = scene.with_changes(obstacles=())
    sim = Simulator(open_scene)
    # Gentle curvature commands leave the controller room on both sides of every command (at
    # |c| = 0.9 clamping already cuts corrections, and the spread is 35% above LQG-MP's).
    gentle = np.c_[np.full(34, 2.0), np.r_[[-0.3] * 10, [0.0] * 4, [0.3] * 20]]
    plan = Plan.from_controls(sim, gentle)
    pc = design_controller(linearize(sim, plan), open_scene, "persistent")
    predicted = np.sqrt(np.diag(pc.apriori().cov[-1])[:2])
    r = monte_carlo(sim, plan, pc, 1000, seed=11)
    measured = r.final_std[:2]
    print(f"final tip std: Monte Carlo {np.round(measured, 3)} mm, LQG-MP {np.round(predicted, 3)} mm, "
          f"ratio {np.round(measured / predicted, 3)}")
    assert np.all(np.abs(measured / predicted - 1) < 0.15)


# The gentle plan of the tissue-sensor spread test, shared by the world-sensor ones.
GENTLE = np.c_[np.full(34, 2.0), np.r_[[-0.3] * 10, [0.0] * 4, [0.3] * 20]]
PERSISTENT_SPREADS = ("log_sigma_youngs_modulus", "sigma_poisson_ratio", "log_sigma_friction", "log_sigma_cutting_force")


def world_spread_ratio(scene: Scene, n_runs: int) -> tuple[np.ndarray, np.ndarray]:
    sim = Simulator(scene)
    plan = Plan.from_controls(sim, GENTLE)
    pc = design_controller(linearize(sim, plan, sensor="world"), scene, "persistent")
    predicted = np.sqrt(np.diag(pc.apriori().cov[-1])[:2])
    r = monte_carlo(sim, plan, pc, n_runs, seed=11)
    return r.final_std[:2], predicted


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
    interquartile range; 1.47 and 1.33 with the one-step H), bounded at 1.45."""
    measured, predicted = world_spread_ratio(scene.with_changes(obstacles=()), 1000)
    ratio = measured / predicted
    print(f"world sensor, final tip std: Monte Carlo {np.round(measured, 3)} mm, LQG-MP {np.round(predicted, 3)} mm, "
          f"ratio {np.round(ratio, 3)}")
    assert abs(ratio[0] - 1) < 0.15
    assert 0.85 < ratio[1] < 1.45


def test_world_sensor_final_spread_matches_lqgmp_with_known_tissue(scene) -> None:
    """With the persistent parameters known (their spreads 0) the world sensor's observation is
    linear enough: the final spread is within 15% of LQG-MP's on both axes, so the gap above is the
    parameters' and not the filter's or the observation model's."""
    known = scene.with_changes(obstacles=(), uncertainty=dict.fromkeys(PERSISTENT_SPREADS, 0.0))
    measured, predicted = world_spread_ratio(known, 600)
    ratio = measured / predicted
    print(f"world sensor, known tissue: Monte Carlo {np.round(measured, 3)} mm, LQG-MP {np.round(predicted, 3)} mm, "
          f"ratio {np.round(ratio, 3)}")
    assert np.all(np.abs(ratio - 1) < 0.15)


def test_world_sensor_success_estimate_agrees_with_monte_carlo_with_obstacles(scene) -> None:
    """The world-sensor controller's own success estimate (truncated Gaussians) against 1,000
    closed-loop runs on a plan between the obstacles that ends at the target's edge: within 0.06
    (the 95% interval is about ±0.03; the rest allows for the lateral spread the linear model
    misses, see above). The tissue sensor on the same plan for comparison."""
    sim = Simulator(scene)
    plan = Plan.from_controls(sim, np.c_[np.full(34, 2.0), np.r_[[-0.8] * 8, [0.0] * 4, [0.8] * 22]])
    for sensor in ("tissue", "world"):
        pc = design_controller(linearize(sim, plan, sensor=sensor), scene, "persistent")
        estimate = plan_success_probability(pc, scene).probability
        r = monte_carlo(sim, plan, pc, 1000, seed=3)
        print(f"{sensor} sensor: estimate {estimate:.3f}, Monte Carlo {r.success_rate:.3f} "
              f"[{r.interval[0]:.3f}, {r.interval[1]:.3f}], {r.counts}")
        assert abs(estimate - r.success_rate) < 0.06


def test_collisions_are_counted_on_the_cut_segment(scene, sim, controller, plan) -> None:
    """Collision counts by obstacle and stage add up to the collided runs."""
    r = monte_carlo(sim, plan, controller, 200, seed=2)
    assert r.collisions.sum() == r.counts["collided"]
    assert sum(r.counts.values()) == 200
    print(f"success {r.success_rate:.3f} [{r.interval[0]:.3f}, {r.interval[1]:.3f}], counts {r.counts}")


def python_reference_rate(sim: Simulator, plan: Plan, pc, n: int, seed: int) -> float:
    """The same closed loop written in Python over sim.step, with its own random numbers."""
    rng = np.random.default_rng(seed)
    u = sim.scene.uncertainty
    c = pc.controller
    m = c.model
    nominal = sim.nominal_parameters
    ok = 0
    for _ in range(n):
        s = nominal.copy()
        s[0] *= math.exp(u.log_sigma_youngs_modulus * rng.standard_normal())
        s[2] *= math.exp(u.log_sigma_friction * rng.standard_normal())
        s[3] *= math.exp(u.log_sigma_cutting_force * rng.standard_normal())
        x0 = plan.reduced[0] + np.r_[u.initial_position * rng.standard_normal(2), u.initial_heading * rng.standard_normal(), 0.0]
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
        ok += bool(sim.scene.target.contains(final[:2]) and not y.collided and not y.exited)
    return ok / n


def test_success_rate_agrees_with_a_python_reference_loop(sim, plan, controller) -> None:
    n = 150
    ref = python_reference_rate(sim, plan, controller, n, seed=4)
    r = monte_carlo(sim, plan, controller, 600, seed=4)
    # Two-proportion z-test at the 0.1% level.
    pooled = (ref * n + r.success_rate * r.n_runs) / (n + r.n_runs)
    z = abs(ref - r.success_rate) / math.sqrt(pooled * (1 - pooled) * (1 / n + 1 / r.n_runs) + 1e-12)
    print(f"Rust {r.success_rate:.3f} (n={r.n_runs}) vs Python loop {ref:.3f} (n={n}): z = {z:.2f}")
    assert z < 3.3


def test_bad_input(sim, plan, controller, scene) -> None:
    with pytest.raises(ValueError, match="n_runs"):
        monte_carlo(sim, plan, controller, 0, seed=0)
    other = Plan.from_controls(sim, SMOOTH[:20])
    with pytest.raises(ValueError, match="another plan"):
        monte_carlo(sim, other, controller, 4, seed=0)
    import dataclasses

    broken = dataclasses.replace(controller, controller=dataclasses.replace(controller.controller, L=controller.controller.L * np.nan))
    with pytest.raises(ValueError, match="controller.L"):
        monte_carlo(sim, plan, broken, 4, seed=0)
    with pytest.raises(ValueError, match="mode"):
        monte_carlo(sim, plan, controller, 4, seed=0, mode="sometimes")


def test_covariances_follow_the_scene(scene) -> None:
    cov = covariances(scene)
    u = scene.uncertainty
    assert cov.sp[0, 0] == pytest.approx(u.log_sigma_youngs_modulus**2)
    assert cov.P0[3, 3] == 0.0 and cov.imaging.shape == (2, 2)
