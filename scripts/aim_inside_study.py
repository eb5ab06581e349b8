"""The aim-inside study (README, "Plans that aim inside the target"): on the default scene and the
suite, the planner's first 8 plans (seed 0) stopped at the target's rim against the same plans
deepened into it, each validated by 2,000 closed-loop runs with common random numbers (tissue-frame
imaging, persistent model). Prints the change per scene, the mean with its 95% interval over plans,
how many plans got better or worse beyond two standard errors, the final margin and the truncated
estimate's MAE before and after. About 5 minutes on 2 cores.

    .venv/bin/python scripts/aim_inside_study.py
"""

import numpy as np

from needle_py import Scene, Simulator
from needle_py.estimation.constraints import plan_success_probability
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import PlannerSettings, plan_candidates
from needle_py.tissue.scene import suite_scene_names
from needle_py.validation.montecarlo import monte_carlo

diffs, ses, better, worse, m0s, m1s, e0, e1 = [], [], 0, 0, [], [], [], []
N = 2000
for name in ["default"] + suite_scene_names():
    scene = Scene.builtin(name)
    sim = Simulator(scene)
    rim = plan_candidates(scene, PlannerSettings(8, 60, aim_inside=False), seed=0, simulator=sim).plans
    deep = plan_candidates(scene, PlannerSettings(8, 60, aim_inside=True), seed=0, simulator=sim).plans
    d_scene = []
    # Same seed, same tree: a wall-clock budget may stop one planning earlier, leaving a prefix.
    for a, b in zip(rim, deep, strict=False):
        r = []
        for plan in (a, b):
            ctl = design_controller(linearize(sim, plan), scene)
            p = plan_success_probability(ctl, scene).probability
            mc = monte_carlo(sim, plan, ctl, N, seed=1)
            r.append((p, mc.success, float(scene.target.margin(plan.reduced[-1, :2]))))
        (pa, sa, ma), (pb, sb, mb) = r
        d = sb.astype(float) - sa.astype(float)
        diffs.append(d.mean())
        se = d.std(ddof=1) / np.sqrt(N)
        ses.append(se)
        better += d.mean() > 2 * se
        worse += d.mean() < -2 * se
        m0s.append(ma)
        m1s.append(mb)
        e0.append(abs(pa - sa.mean()))
        e1.append(abs(pb - sb.mean()))
        d_scene.append(d.mean())
    print(name, "mean success change", round(100 * np.mean(d_scene), 1), flush=True)
diffs, ses = np.array(diffs), np.array(ses)
mean = diffs.mean()
se_mean = diffs.std(ddof=1) / np.sqrt(len(diffs))
print(
    f"plans {len(diffs)}: success {100 * mean:+.1f} points, 95% [{100 * (mean - 1.96 * se_mean):+.1f}, {100 * (mean + 1.96 * se_mean):+.1f}] (over plans); better beyond 2 SE {better}, worse {worse}"
)
print(
    f"margin {np.mean(m0s):.2f} -> {np.mean(m1s):.2f} mm; truncated MAE {100 * np.mean(e0):.1f} -> {100 * np.mean(e1):.1f}"
)
