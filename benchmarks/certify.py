"""Simulator runs a certified interval needs against plain Monte Carlo, on the default scene's plans.

    python benchmarks/certify.py [--plans 5] [--runs 1000] [--half-width 0.01]

Per candidate plan, each method of :func:`needle_py.certification.certify` runs the same budget of
simulator runs (``--runs``, in batches of 250) and reports its estimate, its variance-reduction
factor against plain Monte Carlo on as many runs (VRF), its effective sample size, and the runs it
would need for a ±``--half-width`` interval at 95%: plain Monte Carlo needs z² p(1 − p)/h², a
method with variance-reduction factor VRF that over VRF (its variance scales as 1/N). The last
lines give the medians and the ratio plain/certified of the best method. One process, one seed.
"""

from __future__ import annotations

import argparse
import statistics
import time

from needle_py import Scene, Simulator
from needle_py.certification import CERTIFICATION_METHODS, CertificationSettings, certify
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import PlannerSettings, plan_candidates


def _vrf(vrf: float | None) -> str:
    return f"{vrf:>6.2f}" if vrf is not None else f"{'--':>6}"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--plans", type=int, default=5)
    parser.add_argument("--runs", type=int, default=1000)
    parser.add_argument("--half-width", type=float, default=0.01)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    scene = Scene.default()
    sim = Simulator(scene)
    plans = plan_candidates(scene, PlannerSettings(args.plans, 60.0), seed=args.seed, simulator=sim).plans
    h = args.half_width
    methods = [m for m in CERTIFICATION_METHODS if m != "plain"]
    print(f"{'plan':>4} {'method':>27} {'p':>7} {'±95%':>7} {'VRF':>6} {'ESS':>6} {'runs ±h':>8} {'s':>6}")
    needed: dict[str, list[float]] = {m: [] for m in ["plain", *methods]}
    for i, plan in enumerate(plans):
        pc = design_controller(linearize(sim, plan), scene)
        p_trunc = plan_success_probability(pc, scene).probability
        for method in methods:
            s = CertificationSettings(
                half_width=1e-6, batch_size=250, max_runs=args.runs, method=method, seed=args.seed
            )
            t0 = time.perf_counter()
            c = certify(sim, plan, pc, s)
            dt = time.perf_counter() - t0
            z2 = s.z**2
            plain = z2 * c.estimate * (1 - c.estimate) / h**2
            # No factor when every run succeeded (p̂ ≥ 1): the runs it took are what it needs at most.
            runs = plain / c.variance_reduction if c.variance_reduction is not None else float(c.runs)
            if method == methods[0]:
                needed["plain"].append(plain)
                print(
                    f"{i:>4} {'plain (from p)':>27} {c.estimate:>7.4f} {'':>7} {1.0:>6.2f} {'':>6} {plain:>8.0f}"
                )
            needed[method].append(runs)
            print(
                f"{i:>4} {method:>27} {c.estimate:>7.4f} {c.half_width:>7.4f} {_vrf(c.variance_reduction)} "
                f"{c.effective_sample_size:>6.0f} {runs:>8.0f} {dt:>6.1f}"
            )
        print(f"{i:>4} {'truncated estimate':>27} {p_trunc:>7.4f}")
    print()
    for method, runs in needed.items():
        print(f"median runs for ±{h:g} at 95%, {method}: {statistics.median(runs):.0f}")
    best = min(methods, key=lambda m: statistics.median(needed[m]))
    ratio = statistics.median(p / c for p, c in zip(needed["plain"], needed[best], strict=True))
    print(f"best method {best}: median plain/certified = {ratio:.1f}x")


if __name__ == "__main__":
    main()
