"""The estimator in 3-D against closed-loop Monte Carlo (issue 29 item 3): per plan, the truncated
estimate, the Boole and LQG-MP baselines and the rate of closed-loop runs in the simulator with its 95%
interval, on the built-in block and on Med-RAD cases, rigid and deforming tissue.

    python benchmarks/estimator3d.py [--case DIR ...] [--plans 20] [--runs 2000] [--deforming-plans 3]
                                     [--per-obstacle K,...]

Each scene: ``--plans`` candidates from the 3-D RRT (seed 1, rigid planning), each estimated and validated
by ``--runs`` runs (seed 0, persistent parameters, the tissue sensor) in rigid tissue; then the first
``--deforming-plans`` of them replayed, estimated and validated in deforming tissue (the linearisation
and Monte Carlo in the core on each plan's condensed band, whose set-up is the slow part). A case
directory (``Data/Liver/Patient1`` of a Med-RAD checkout, ``DIR@J`` for its start pose J, or
``NEEDLE_MEDRAD_CASES``, ``:``-separated) is read by ``Scene3.from_medrad`` with its defaults. Prints per plan and per scene the MAE (points) of each
estimator and the times; the claim is a truncated MAE <= 3 points. ``--per-obstacle`` estimates the
same plans again with up to K half-spaces per obstacle and stage, and every scene's with the points rule
instead of the swept one (the Monte Carlo run once).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from needle_py.pipeline.settings import EvaluationSettings
from needle_py.pipeline.workflow import evaluate_plans
from needle_py.planning import PlannerSettings
from needle_py.planning.planner import Plan
from needle_py.planning.planner3 import plan_candidates3
from needle_py.systems.needle3 import NeedleSystem3
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3


def table(
    label: str, system: NeedleSystem3, plans: list[Plan], runs: int, sensor: str, per_obstacle: list[int]
) -> None:
    t0 = time.perf_counter()
    result = evaluate_plans(
        system, plans, EvaluationSettings(mc_runs=runs, validate_top=None, seed=0, sensor=sensor)
    )
    wall = time.perf_counter() - t0
    rows = []
    print(f"\n{label}: {len(plans)} plans x {runs} runs, sensor {sensor}")
    # The truncated estimate is its stages' factor (no collision, no exit) times the target's mass:
    # beside each, the Monte Carlo's survival and its in-target rate among the survivors.
    print(
        "plan  stages  truncated  boole   lqgmp   Monte Carlo [95%]        failures (collided/exited/missed)"
        "   stages' factor / MC survival   target factor / MC in target | survived"
    )
    for c in result.candidates:
        v = c.validation
        assert v is not None
        lo, hi = v.interval
        rows.append((c.probability, c.baselines["boole"], c.baselines["lqgmp"], v.success_rate))
        counts = v.counts
        survived = v.n_runs - counts["collided"] - counts["exited"]
        print(
            f"{c.index:4d}  {c.plan.n_stages:6d}  {c.probability:9.3f}  {c.baselines['boole']:6.3f}  "
            f"{c.baselines['lqgmp']:6.3f}  {v.success_rate:6.3f} [{lo:.3f}, {hi:.3f}]    "
            f"{counts['collided']}/{counts['exited']}/{counts['missed']}"
            f"   {np.prod(c.estimate.stage_factors):.3f} / {survived / v.n_runs:.3f}"
            f"   {c.estimate.target_factor:.3f} / {counts['success'] / max(survived, 1):.3f}"
        )
    a = np.array(rows)
    mae = 100 * np.abs(a[:, :3] - a[:, 3:4]).mean(axis=0)
    bias = 100 * (a[:, 0] - a[:, 3]).mean()
    t = result.timings
    print(
        f"MAE (points): truncated {mae[0]:.1f} (bias {bias:+.1f}), boole {mae[1]:.1f}, lqgmp {mae[2]:.1f}; "
        f"wall {wall:.1f} s (linearisation {t['linearisation']:.1f}, estimation {t['estimation']:.1f}, "
        f"baselines {t['baselines']:.1f}, validation {t['validation']:.1f})"
    )
    # The same plans and runs: the estimator with the points rule (model §7) instead of the swept one,
    # and with up to k half-spaces per obstacle and stage.
    rates = a[:, 3]
    variants = [("the points rule", {"sweep": False})]
    variants += [(f"{k} half-spaces per obstacle", {"per_obstacle": k}) for k in per_obstacle]
    for name, options in variants:
        other = NeedleSystem3(system.sim, **options)  # type: ignore[arg-type]
        again = evaluate_plans(
            other,
            [Plan.from_controls(other, c.plan.controls) for c in result.candidates],
            EvaluationSettings(mc_runs=0, seed=0, sensor=sensor),
        )
        est = np.array([c.probability for c in again.candidates])
        print(
            f"  {name}: truncated MAE {100 * np.abs(est - rates).mean():.1f} "
            f"(bias {100 * (est - rates).mean():+.1f}), largest {100 * np.abs(est - rates).max():.1f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    env = os.environ.get("NEEDLE_MEDRAD_CASES", "")
    ap.add_argument("--case", action="append", default=[c for c in env.split(":") if c])
    ap.add_argument("--plans", type=int, default=20)
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--deforming-plans", type=int, default=3)
    ap.add_argument("--sensor", default="tissue")
    ap.add_argument("--budget", type=float, default=120.0)
    ap.add_argument(
        "--per-obstacle",
        default="",
        help="also estimate the same plans with up to K half-spaces per obstacle, e.g. 2,3",
    )
    args = ap.parse_args()
    per_obstacle = [int(k) for k in args.per_obstacle.split(",") if k]
    scenes = [("block3d", Scene3.builtin("block3d"))]
    for case in args.case:  # DIR, or DIR@J for the case's start pose J
        folder, _, start = case.partition("@")
        scenes.append((case, Scene3.from_medrad(folder, start=int(start or 0))))
    settings = PlannerSettings(
        n_plans=args.plans, time_budget_s=args.budget, aim_inside=False, max_tree_iterations=1000
    )
    for name, scene in scenes:
        rigid = Simulator3(scene, rigid=True)
        try:
            found = plan_candidates3(scene, settings, seed=1, simulator=rigid, rigid=True)
        except ValueError as err:
            print(f"\n== {name}: {len(rigid.tetrahedra):,} tetrahedra, no plan: {err}")
            continue
        print(
            f"\n== {name}: {len(rigid.tetrahedra):,} tetrahedra, {len(found.plans)} plans in {found.time_used:.1f} s"
        )
        if not found.plans:
            continue
        system = NeedleSystem3(rigid)
        table(
            f"{name}, rigid tissue",
            system,
            [Plan.from_controls(system, p.controls) for p in found.plans],
            args.runs,
            args.sensor,
            per_obstacle,
        )
        if args.deforming_plans:
            t0 = time.perf_counter()
            elastic = NeedleSystem3(Simulator3(scene))
            setup = time.perf_counter() - t0
            plans = [Plan.from_controls(elastic, p.controls) for p in found.plans[: args.deforming_plans]]
            table(
                f"{name}, deforming tissue (set-up {setup:.1f} s)",
                elastic,
                plans,
                args.runs,
                args.sensor,
                per_obstacle,
            )


if __name__ == "__main__":
    main()
