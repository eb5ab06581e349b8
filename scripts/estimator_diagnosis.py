"""Why the truncated estimate misses Monte Carlo on a scene (README, "The estimator across the suite"):
the planner's first N plans (seed 0) with one sensor's persistent-model controller, each against
2,000 closed-loop runs, (1) as the scene is and (2) with the tissue parameters E, μ_f, F_c known
(their uncertainty zero): the MAE and the median Monte-Carlo ÷ LQG-MP final tip spread of each; and,
with ``--linear-loop``, (3) the estimate against 40,000 samples of its own linear closed loop with the
scene's true polygons (tests/mc_cases.linear_loop_rate: convex obstacles, a rectangular slice), for the
swept collision rule (the default) and model §7's points rule (``sweep=False``).

    .venv/bin/python scripts/estimator_diagnosis.py suite-hexagon --plans 4 --sensor world
    .venv/bin/python scripts/estimator_diagnosis.py suite-angled --plans 4 --linear-loop
"""

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from needle_py import Scene, Simulator
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import Plan, PlannerSettings, plan_candidates
from needle_py.validation.montecarlo import monte_carlo

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("scene")
parser.add_argument("--plans", type=int, default=4)
parser.add_argument("--sensor", choices=("tissue", "world"), default="tissue")
parser.add_argument("--runs", type=int, default=2000)
parser.add_argument("--linear-loop", action="store_true")
args = parser.parse_args()

base = Scene.builtin(args.scene)
plans = plan_candidates(base, PlannerSettings(args.plans, 60), seed=0, simulator=Simulator(base)).plans
u = base.uncertainty
known = dataclasses.replace(
    base,
    uncertainty=dataclasses.replace(
        u, log_sigma_youngs_modulus=0.0, log_sigma_friction=0.0, log_sigma_cutting_force=0.0
    ),
)
for label, scene in (("as the scene is", base), ("E, mu_f, F_c known", known)):
    sim = Simulator(scene)
    errors, ratios, linear = [], [], []
    for i, p in enumerate(plans):
        plan = Plan.from_controls(sim, p.controls)
        ctl = design_controller(linearize(sim, plan, sensor=args.sensor), scene)
        estimate = plan_success_probability(ctl, scene).probability
        mc = monte_carlo(sim, plan, ctl, args.runs, seed=1)
        predicted = np.sqrt(np.diag(ctl.apriori().cov[-1])[:2])
        errors.append(estimate - mc.success_rate)
        ratios.append(mc.final_std[:2] / predicted)
        if args.linear_loop and scene is base:
            sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
            from mc_cases import linear_loop_rate

            rate, _ = linear_loop_rate(ctl, scene, plan, 40_000, seed=i)
            points = plan_success_probability(ctl, scene, sweep=False).probability
            linear.append((estimate - rate, rate - mc.success_rate, points - rate))
        print(
            f"  plan {i}: estimate {estimate:.3f}, Monte Carlo {mc.success_rate:.3f} {mc.counts}", flush=True
        )
    e = np.array(errors)
    print(
        f"{args.scene}, {args.sensor} sensor, {label}: MAE {100 * np.abs(e).mean():.1f} points, bias "
        f"{100 * e.mean():+.1f}, final spread Monte Carlo / prediction (x, y) {np.round(np.median(ratios, axis=0), 2)}"
    )
    if linear:
        d = np.mean(linear, axis=0)
        print(
            f"  estimate - its linear loop {100 * d[0]:+.1f} points (points rule {100 * d[2]:+.1f}), "
            f"linear loop - Monte Carlo {100 * d[1]:+.1f}"
        )
