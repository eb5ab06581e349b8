"""Cost of estimating one plan's probability of success on the default scene, against sampling.

    python benchmarks/estimate.py [--plans 5]

Prints, per candidate plan: n_x (augmented state of the persistent model), stages, the time to
linearise the plan (Rust, parallel), the time of one truncated-Gaussian estimate (aim < 5 ms; the
published C++ took 14 ms for a 6-D needle state), of the Boole and LQG-MP baselines, and how long
the Monte-Carlo run count that gives the same standard error as the estimate's distance from Monte
Carlo would take (filled in properly once the estimator is accurate on the needle: see issue 5).
"""

from __future__ import annotations

import argparse
import statistics
import time

from needle_py import Scene, Simulator
from needle_py.design import design_controller
from needle_py.montecarlo import monte_carlo
from needle_py.planning import plan_candidates


def median_ms(fn, repeats: int = 20) -> float:
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(out)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--plans", type=int, default=5)
    parser.add_argument("--runs", type=int, default=400)
    args = parser.parse_args()
    scene = Scene.default()
    sim = Simulator(scene)
    plans = plan_candidates(scene, args.plans, 60.0, seed=0, simulator=sim).plans
    print(f"{'plan':>4} {'n_x':>3} {'T':>3} {'linearise':>10} {'truncated':>10} {'boole':>8} {'lqgmp':>8} "
          f"{'p_trunc':>8} {'MC':>6} {'MC ms/run':>10}")
    for i, plan in enumerate(plans):
        t0 = time.perf_counter()
        lin = sim.linearize(plan)
        t_lin = time.perf_counter() - t0
        pc = design_controller(lin, scene, "persistent")
        n_x = pc.model.A.shape[1]

        def estimate(method: str):
            return pc.success_probability(scene, method)

        times = {m: median_ms(lambda m=m: estimate(m)) for m in ("truncated", "boole", "lqgmp")}
        p = estimate("truncated").probability
        t0 = time.perf_counter()
        mc = monte_carlo(sim, plan, pc, args.runs, seed=1)
        t_run = (time.perf_counter() - t0) / args.runs
        print(f"{i:4d} {n_x:3d} {plan.n_stages:3d} {t_lin:9.2f}s {times['truncated']:8.2f}ms {times['boole']:6.2f}ms "
              f"{times['lqgmp']:6.2f}ms {p:8.3f} {mc.success_rate:6.3f} {1e3 * t_run:9.2f}")
        # Runs for a Monte-Carlo standard error equal to 1 point: p(1-p)/0.01².
        n_equiv = mc.success_rate * (1 - mc.success_rate) / 1e-4
        print(f"     one estimate = {times['truncated'] / (1e3 * t_run):.3f} runs; a 1-point MC needs {n_equiv:.0f} runs "
              f"= {n_equiv * t_run:.0f} s, {n_equiv * t_run / (times['truncated'] / 1e3):.0f}x the estimate")


if __name__ == "__main__":
    main()
