"""Cost of estimating one plan's probability of success on the default scene, against sampling.

    python benchmarks/estimate.py [--plans 5] [--runs 2000] [--accuracy out/experiment-accuracy/result.json]

Prints, per candidate plan: n_x (augmented state of the persistent model), stages, the time to
linearise the plan (Rust, parallel), the time of one truncated-Gaussian estimate (aim < 5 ms; the
published C++ took 14 ms for a 6-D needle state), of the Boole and LQG-MP baselines, and the
Monte-Carlo rate. Then the speed-up of estimating over sampling: the number of closed-loop runs whose
expected absolute error, sqrt(2/π)·sqrt(p(1−p)/n), equals the estimator's mean absolute error against
Monte Carlo, and how long those runs take against one estimate. The error comes from the accuracy
experiment's result.json when given (10⁴ runs per plan), else from this run's own Monte Carlo.
Last, linearisation per sensor with the full solver, with the condensed one including its band's
set-up (a fresh simulator: what the pipeline pays per candidate), and on a band already built (what
refinement and a plan validated first pay); ``linearize(..., solver=None)`` picks per sensor.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from functools import partial

from needle_py import Scene, Simulator
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import PlannerSettings, plan_candidates
from needle_py.validation.montecarlo import monte_carlo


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
    parser.add_argument("--runs", type=int, default=2000)
    parser.add_argument("--accuracy", help="result.json of `needle-plan experiment accuracy` (for the error)")
    args = parser.parse_args()
    scene = Scene.default()
    sim = Simulator(scene)
    plans = plan_candidates(scene, PlannerSettings(args.plans, 60.0), seed=0, simulator=sim).plans
    print(
        f"{'plan':>4} {'n_x':>3} {'T':>3} {'linearise':>10} {'truncated':>10} {'boole':>8} {'lqgmp':>8} "
        f"{'p_trunc':>8} {'MC':>6} {'MC ms/run':>10}"
    )
    errors, variances, t_runs, t_estimates = [], [], [], []
    for i, plan in enumerate(plans):
        t0 = time.perf_counter()
        lin = linearize(sim, plan)
        t_lin = time.perf_counter() - t0
        pc = design_controller(lin, scene, "persistent")
        n_x = pc.controller.model.n
        times = {
            m: median_ms(partial(plan_success_probability, pc, scene, m))
            for m in ("truncated", "boole", "lqgmp")
        }
        p = plan_success_probability(pc, scene).probability
        t0 = time.perf_counter()
        mc = monte_carlo(sim, plan, pc, args.runs, seed=1)
        t_run = (time.perf_counter() - t0) / args.runs
        print(
            f"{i:4d} {n_x:3d} {plan.n_stages:3d} {t_lin:9.2f}s {times['truncated']:8.2f}ms {times['boole']:6.2f}ms "
            f"{times['lqgmp']:6.2f}ms {p:8.3f} {mc.success_rate:6.3f} {1e3 * t_run:9.2f}"
        )
        errors.append(abs(p - mc.success_rate))
        variances.append(mc.success_rate * (1 - mc.success_rate))
        t_runs.append(t_run)
        t_estimates.append(times["truncated"] / 1e3)
    mae, source = statistics.fmean(errors), f"{len(plans)} plans x {args.runs} runs here"
    if args.accuracy:
        with open(args.accuracy) as f:
            table = json.load(f)["summary"]
        row = next(
            r
            for r in table
            if (r["noise_model"], r["mc_mode"], r["method"]) == ("persistent", "persistent", "truncated")
        )
        mae, source = row["mae"], f"the accuracy experiment ({row['n']} plans)"
    pq = statistics.fmean(variances)
    n_equiv = (2 / math.pi) * pq / mae**2
    t_run, t_est = statistics.fmean(t_runs), statistics.fmean(t_estimates)
    print(
        f"truncated estimate's mean absolute error {100 * mae:.1f} points (from {source}); mean p(1-p) {pq:.3f}"
    )
    print(
        f"Monte Carlo with the same expected error needs {n_equiv:.0f} runs = {n_equiv * t_run:.2f} s "
        f"= {n_equiv * t_run / t_est:.0f}x one estimate ({1e3 * t_est:.2f} ms)"
    )
    for sensor in ("tissue", "world"):
        full = statistics.fmean(_seconds(partial(linearize, sim, p, sensor, "full")) for p in plans)
        # A fresh simulator per plan, built before the clock starts.
        fresh = statistics.fmean(
            _seconds(partial(linearize, Simulator(scene), p, sensor, "condensed")) for p in plans
        )
        # Each plan's band built just before (the simulator keeps only a few bands).
        cached = statistics.fmean(
            _seconds(partial(linearize, sim, p, sensor, "condensed"))
            for p in plans
            if sim.condensed_band(p.states[-1].shaft_material()) is not None
        )
        print(
            f"linearisation, {sensor} sensor: full {full:.3f} s; condensed {fresh:.3f} s with the band's set-up "
            f"({full / fresh:.1f}x), {cached:.3f} s on a band already built ({full / cached:.1f}x) per plan"
        )


def _seconds(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
