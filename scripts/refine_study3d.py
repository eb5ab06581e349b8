"""The 3-D refinement study (model §10, "In 3-D"): the planner's candidates of a 3-D scene (block3d, or
a Med-RAD case directory), each refined by :func:`~needle_py.refinement.sequential_convex3.refine3`,
and each validated before and after by closed-loop Monte Carlo on the same seed. Prints per plan the
estimate before and after, the status, the time and the two validated rates.

    .venv/bin/python scripts/refine_study3d.py [--case DIR] [--plans 6] [--runs 2000] [--seed 1]
                                              [--budget S] [--aim-inside] [--deforming]

Planned in rigid tissue (as ``needle-plan run`` plans 3-D scenes); refined and validated in rigid
tissue unless ``--deforming``. Without ``--aim-inside`` the plans stop at the target's rim. The search
ends on 20,000 expansions (the same plans on any machine), or with ``--budget`` on that many seconds.
"""

from __future__ import annotations

import argparse
import time

from needle_py.planning.planner import Plan, PlannerSettings
from needle_py.planning.planner3 import plan_candidates3
from needle_py.refinement.sequential_convex3 import refine3
from needle_py.systems.needle3 import NeedleSystem3
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3
from needle_py.validation.montecarlo import monte_carlo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", default=None, help="a Med-RAD case directory (default: block3d)")
    parser.add_argument("--plans", type=int, default=6)
    parser.add_argument("--runs", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--budget", type=float, default=None, help="seconds of search (default: 20,000 expansions)"
    )
    parser.add_argument("--aim-inside", action="store_true")
    parser.add_argument("--deforming", action="store_true")
    args = parser.parse_args()
    scene = Scene3.from_medrad(args.case) if args.case else Scene3.builtin("block3d")
    rigid = Simulator3(scene, rigid=True)
    system = NeedleSystem3(Simulator3(scene, rigid=False) if args.deforming else rigid)
    settings = (
        PlannerSettings(
            args.plans, None, max_iterations=20_000, max_tree_iterations=1000, aim_inside=args.aim_inside
        )
        if args.budget is None
        else PlannerSettings(args.plans, args.budget, aim_inside=args.aim_inside)
    )
    found = plan_candidates3(scene, settings, seed=args.seed, simulator=rigid, rigid=True)
    print(f"{scene.name}: {len(rigid.tetrahedra)} tetrahedra, {len(found.plans)} plans ({found.message})")
    for i, p in enumerate(found.plans):
        plan = Plan.from_controls(system, p.controls)
        t0 = time.perf_counter()
        r = refine3(plan, system)
        seconds = time.perf_counter() - t0
        before = monte_carlo(system, r.initial_plan, r.initial_controller, args.runs, seed=3).success_rate
        after = (
            monte_carlo(system, r.plan, r.controller, args.runs, seed=3).success_rate
            if r.accepted
            else before
        )
        print(
            f"plan {i}: estimate {r.initial_probability:.4f} -> {r.probability:.4f} ({r.status}, {r.accepted} "
            f"steps accepted, {seconds:.1f} s); validated {before:.4f} -> {after:.4f} over {args.runs} runs",
            flush=True,
        )


if __name__ == "__main__":
    main()
