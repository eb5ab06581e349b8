"""Cost of chance-constrained plan refinement on the default scene (model §10).

    python benchmarks/refinement.py [--plans 6] [--iterations 8]

Per candidate plan: stages, iterations run and accepted, how the refinement ended, the estimate
before and after, and the wall time per plan split into the set-up (linearise, design and estimate
the initial plan), linearisation of the candidates (Rust, parallel, on the starting plan's
condensed band), the second-order-cone
programmes (chance constraints by local convexification plus clarabel), the rollouts in the full
simulator, and the estimates (controller design, LQG-MP, truncated Gaussians). Then the same per
iteration, as medians over all iterations of all plans. Times are wall times on this machine with
whatever else runs on it; the installed extension is the release build.
"""

from __future__ import annotations

import argparse
import statistics
import time

from needle_py import Scene, Simulator
from needle_py.planning.planner import PlannerSettings, plan_candidates
from needle_py.refinement.sequential_convex import RefinementSettings, refine


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--plans", type=int, default=6)
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    scene = Scene.default()
    sim = Simulator(scene)
    t0 = time.perf_counter()
    plans = plan_candidates(scene, PlannerSettings(args.plans, 300.0), seed=args.seed, simulator=sim).plans
    print(f"{len(plans)} candidate plans in {time.perf_counter() - t0:.1f} s")
    print(
        f"{'plan':>4} {'T':>3} {'iter':>4} {'acc':>3} {'status':>12} {'p before':>8} {'p after':>8} "
        f"{'total':>7} {'setup':>7} {'linear.':>7} {'solve':>7} {'rollout':>7} {'estim.':>7}"
    )
    iterations = []
    totals = []
    statuses = []
    for i, plan in enumerate(plans):
        r = refine(plan, sim, RefinementSettings(max_iterations=args.iterations))
        its = r.iterations
        iterations += its
        totals.append(r.time_s)
        statuses.append(r.status)
        parts = ("linearize_s", "solve_s", "rollout_s", "estimate_s")
        times = (r.time_s, r.setup_s, *(sum(getattr(t, k) for t in its) for k in parts))
        print(
            f"{i:4d} {plan.n_stages:3d} {len(its):4d} {r.accepted:3d} {r.status:>12} "
            f"{r.initial_probability:8.3f} {r.probability:8.3f} " + " ".join(f"{x:6.3f}s" for x in times)
        )
    if not iterations:
        return
    rolled = [t for t in iterations if t.rollout == "ok"]

    def med(values: list[float]) -> float:
        return statistics.median(values) if values else float("nan")

    print(f"\nper plan: median {med(totals):.2f} s over {len(totals)} plans")
    lin = med([t.linearize_s for t in rolled])
    prog = 1e3 * med([t.solve_s for t in iterations])
    clar = 1e3 * med([t.clarabel_s for t in iterations])
    roll = 1e3 * med([t.rollout_s for t in rolled])
    est = 1e3 * med([t.estimate_s for t in rolled])
    total = med([t.time_s for t in iterations])
    print(
        f"per iteration (median over {len(iterations)}): total {total:.3f} s = "
        f"linearisation {lin:.3f} s + programme {prog:.1f} ms (clarabel {clar:.1f} ms) + "
        f"rollout {roll:.1f} ms + estimate {est:.1f} ms"
    )
    size = med([t.n_constraints for t in iterations])
    print(
        f"programme size: median {size:.0f} obstacle/tissue constraints "
        f"(+ target, bounds, trust region), {2 * plans[0].n_stages} controls"
    )
    # The baseline in the same process: the same refinements with a full solve per step.
    full = [
        refine(plan, sim, RefinementSettings(max_iterations=args.iterations, solver="full")) for plan in plans
    ]
    same = all(f.status == c_status for f, c_status in zip(full, statuses, strict=True))
    print(
        f"full solves: median {med([f.time_s for f in full]):.2f} s per plan; condensed band "
        f"{med([f.time_s for f in full]) / med(totals):.1f}x faster (same statuses: {same})"
    )


if __name__ == "__main__":
    main()
