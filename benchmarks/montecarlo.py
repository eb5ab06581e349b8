"""Closed-loop Monte-Carlo throughput on a default-scene plan, with 1 and 2 threads, against its
floor (n_runs × stages × one step ÷ threads).

    python benchmarks/montecarlo.py [--runs 400]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

WORKER = r"""
import json, sys, time, statistics
import numpy as np
from needle_py import Scene, Simulator
from needle_py.design import design_controller
from needle_py.montecarlo import monte_carlo
from needle_py.planning import Plan
runs = int(sys.argv[1])
scene = Scene.default(); sim = Simulator(scene)
u = np.c_[np.full(34, 2.0), np.r_[[-0.9] * 8, [0.0] * 4, [0.9] * 22]]
plan = Plan.from_controls(sim, u)
pc = design_controller(sim.linearize(plan), scene)
monte_carlo(sim, plan, pc, 8, seed=0)  # warm up
t = time.perf_counter(); r = monte_carlo(sim, plan, pc, runs, seed=1); mc = time.perf_counter() - t
y = plan.states[17]
steps = []
for _ in range(200):
    t0 = time.perf_counter(); sim.step(y, u[17]); steps.append(time.perf_counter() - t0)
print(json.dumps({"mc": mc, "step": statistics.median(steps), "stages": plan.n_stages, "rate": r.success_rate}))
"""


def run(threads: int, runs: int) -> dict:
    env = {**os.environ, "RAYON_NUM_THREADS": str(threads)}
    out = subprocess.run([sys.executable, "-c", WORKER, str(runs)], env=env, capture_output=True, text=True, check=True, cwd="/")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=400)
    args = parser.parse_args()
    results = {t: run(t, args.runs) for t in (1, 2)}
    for t, r in results.items():
        floor = args.runs * r["stages"] * r["step"] / t
        print(f"{t} thread(s): {args.runs / r['mc']:7.1f} runs/s ({r['mc']:.2f} s for {args.runs} runs of "
              f"{r['stages']} stages); floor {floor:.2f} s; measured / floor {r['mc'] / floor:.2f}x (target <= 1.3x)")
    print(f"scaling 1 -> 2 threads: {results[1]['mc'] / results[2]['mc']:.2f}x (target >= 1.8x)")
    print(f"success rate {results[2]['rate']:.3f} (identical seeds in both runs: {results[1]['rate'] == results[2]['rate']})")


if __name__ == "__main__":
    main()
