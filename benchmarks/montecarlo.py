"""Closed-loop Monte-Carlo throughput on a default-scene plan, with 1 and 2 threads: the condensed
tissue (model §11) against the full sparse solve per step, both against the full solver's floor
(n_runs × stages × one full step ÷ threads), and the band's set-up time and memory.

    python benchmarks/montecarlo.py [--runs 400]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

WORKER = r"""
import json, sys, time, statistics
import numpy as np
from needle_py import Scene, Simulator
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.validation.montecarlo import monte_carlo
from needle_py.planning.planner import Plan
runs = int(sys.argv[1])
scene = Scene.default(); sim = Simulator(scene)
u = np.c_[np.full(34, 2.0), np.r_[[-0.9] * 8, [0.0] * 4, [0.9] * 22]]
plan = Plan.from_controls(sim, u)
pc = design_controller(linearize(sim, plan), scene)
monte_carlo(sim, plan, pc, 8, seed=0, solver="full")  # warm up
t = time.perf_counter(); band = sim.condensed_band(plan.states[-1].shaft_material()); setup = time.perf_counter() - t
out = {"setup": setup, "dofs": band.dofs, "nbytes": band.nbytes, "stages": plan.n_stages}
for solver in ("full", "condensed"):
    t = time.perf_counter(); r = monte_carlo(sim, plan, pc, runs, seed=1, solver=solver); out[solver] = time.perf_counter() - t
    out[solver + "_success"] = r.success.tolist(); out["fallbacks"] = r.fallbacks
y = plan.states[17]
steps = []
for _ in range(200):
    t0 = time.perf_counter(); sim.step(y, u[17]); steps.append(time.perf_counter() - t0)
out["step"] = statistics.median(steps)
print(json.dumps(out))
"""


def run(threads: int, runs: int) -> dict:
    env = {**os.environ, "RAYON_NUM_THREADS": str(threads)}
    out = subprocess.run(
        [sys.executable, "-c", WORKER, str(runs)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd="/",
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=400)
    args = parser.parse_args()
    results = {t: run(t, args.runs) for t in (1, 2)}
    for t, r in results.items():
        floor = args.runs * r["stages"] * r["step"] / t
        print(
            f"{t} thread(s): full {args.runs / r['full']:7.1f} runs/s ({r['full'] / floor:.2f}x its floor of "
            f"{floor:.2f} s), condensed {args.runs / r['condensed']:7.1f} runs/s "
            f"({r['full'] / r['condensed']:.1f}x the full solver, {floor / r['condensed']:.1f}x below the old floor); "
            f"{r['fallbacks']} fallbacks"
        )
    r = results[2]
    print(
        f"band: {r['dofs']} dofs, {r['nbytes'] / 2**20:.1f} MiB, set-up {r['setup']:.2f} s at 2 threads "
        f"({results[1]['setup']:.2f} s at 1)"
    )
    for s in ("full", "condensed"):
        print(f"scaling 1 -> 2 threads ({s}): {results[1][s] / results[2][s]:.2f}x")
    same = all(results[t]["full_success"] == results[t]["condensed_success"] for t in (1, 2))
    same_threads = results[1]["condensed_success"] == results[2]["condensed_success"]
    print(f"per-run outcomes equal: condensed vs full {same}, 1 vs 2 threads {same_threads}")
    print(f"10^4 condensed runs would take ~{1e4 / args.runs * r['condensed']:.1f} s at 2 threads")


if __name__ == "__main__":
    main()
