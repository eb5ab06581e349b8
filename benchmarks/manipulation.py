"""The manipulation scenario (model §12, scikit-fem neo-Hookean tissue) through the generic paths:
steps per second, linearisation time per plan, Monte-Carlo runs per second with 1 and 2 worker
processes (the same runs either way: checked), and optionally the estimators against Monte Carlo.

    python benchmarks/manipulation.py [--plans 4] [--runs 256]
    python benchmarks/manipulation.py --accuracy --plans 8 --runs 1000     # the README's table

Needs the `manipulation` extra (scikit-fem). Times are wall times on this machine with whatever else
runs on it; the ratios are what the aims are stated in (2-worker scaling aim >= 1.8x).
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import SystemPlannerSettings, plan_system
from needle_py.systems.manipulation import ManipulationScene, ManipulationSimulator
from needle_py.validation.montecarlo import MonteCarloRequest, monte_carlo_many


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--plans", type=int, default=4)
    parser.add_argument("--runs", type=int, default=256)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--accuracy", action="store_true", help="also print the estimate-vs-Monte-Carlo table"
    )
    args = parser.parse_args()
    sim = ManipulationSimulator(ManipulationScene.default())
    s = sim.parameter_model.nominal

    y = sim.initial_state()
    times = []
    for k in range(20):
        t0 = time.perf_counter()
        y = sim.step(y, np.array([-1.0, 1.5] if k < 10 else [1.0, -1.5]), s)
        times.append(time.perf_counter() - t0)
    step = statistics.median(times)
    print(f"step (one Newton solve, {sim.tissue.basis.N} dofs): {1e3 * step:.1f} ms = {1 / step:.0f} steps/s")

    t0 = time.perf_counter()
    settings = SystemPlannerSettings(
        n_plans=args.plans, max_iterations=1000, max_stages=6, n_controls=4, min_final_distance=0.5
    )
    planning = plan_system(sim, settings, seed=args.seed)
    print(f"planning: {planning.message} in {time.perf_counter() - t0:.1f} s")
    rows, requests = [], []
    for i, plan in enumerate(planning.plans):
        t0 = time.perf_counter()
        lin = linearize(sim, plan, sensor="image")
        t_lin = time.perf_counter() - t0
        pc = design_controller(lin, sim, "persistent")
        est = {
            m: plan_success_probability(pc, sim, method=m).probability
            for m in ("truncated", "boole", "lqgmp")
        }
        rows.append({"plan": i, "stages": plan.n_stages, "linearisation_s": t_lin, **est})
        requests.append(MonteCarloRequest(sim, plan, pc, args.runs, args.seed + 6, "persistent", 0, 64))
    for r in rows:
        print(
            f"plan {r['plan']}: {r['stages']} stages, linearised in {r['linearisation_s']:.2f} s "
            f"({r['linearisation_s'] / r['stages']:.2f} s per stage)"
        )

    rates, results = {}, {}
    for workers in (1, 2):
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=context) as executor:
            executor.submit(int, 0).result()  # start the workers before the clock
            t0 = time.perf_counter()
            results[workers] = monte_carlo_many(requests, executor)
            rates[workers] = args.runs * len(requests) / (time.perf_counter() - t0)
        print(f"Monte Carlo, {workers} worker process(es): {rates[workers]:.1f} runs/s")
    same = all(
        np.array_equal(a.success, b.success) and np.array_equal(a.final_deviation, b.final_deviation)
        for a, b in zip(results[1], results[2], strict=True)
    )
    print(f"2 workers / 1 worker: {rates[2] / rates[1]:.2f}x (aim >= 1.8x); identical runs: {same}")

    if args.accuracy:
        print(f"\n| plan | stages | Monte Carlo ({args.runs} runs) | truncated | Boole | LQG-MP |")
        print("|---|---|---|---|---|---|")
        errors = {m: [] for m in ("truncated", "boole", "lqgmp")}
        for r, mc in zip(rows, results[2], strict=True):
            for m in errors:
                errors[m].append(abs(r[m] - mc.success_rate))
            print(
                f"| {r['plan']} | {r['stages']} | {100 * mc.success_rate:.1f} % | {100 * r['truncated']:.1f} % | "
                f"{100 * r['boole']:.1f} % | {100 * r['lqgmp']:.1f} % |"
            )
        print(
            "| mean abs error (points) | | | "
            + " | ".join(f"{100 * np.mean(e):.2f}" for e in errors.values())
            + " |"
        )


if __name__ == "__main__":
    main()
