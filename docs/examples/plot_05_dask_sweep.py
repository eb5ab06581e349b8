"""
A sweep on a local Dask cluster
===============================

The closed-loop Monte Carlos take most of an experiment's time, and they run on any
``concurrent.futures.Executor``, a Dask cluster's included, with the same numbers as on one machine
(each run draws from its own stream keyed by the seed and the run's index; model §8). Here one plan
of the ``small`` scene is replayed in tissue of three stiffnesses, and each estimate is checked
against a Monte Carlo on a local cluster of two in-process workers. For a real cluster use
``needle_py.validation.dask_executor(scheduler="tcp://host:8786")`` (see the cluster page).
"""

import matplotlib.pyplot as plt
from distributed import Client, LocalCluster

from needle_py import Plan, PlannerSettings, Scene, Simulator, plan_candidates
from needle_py.pipeline import assess_plan
from needle_py.validation import monte_carlo

scene = Scene.builtin("small")
nominal = plan_candidates(scene, PlannerSettings(n_plans=1, time_budget_s=60), seed=0).plans[0]

rows = []
with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
    with Client(cluster) as client:
        executor = client.get_executor(pure=False)
        for factor in (0.5, 1.0, 2.0):
            E = factor * scene.tissue.youngs_modulus
            sim = Simulator(scene.replace_tissue(youngs_modulus=E))
            plan = Plan.from_controls(sim, nominal.controls)  # the same controls in this tissue
            controller, estimate, _, _ = assess_plan(sim, plan, sensor="tissue")
            mc = monte_carlo(sim, plan, controller, 300, seed=1, executor=executor)
            rows.append((E, estimate.probability, mc.success_rate, mc.interval))
            lo, hi = mc.interval
            print(f"E = {E:.3f} MPa: estimate {estimate.probability:.3f},", end=" ")
            print(f"Monte Carlo {mc.success_rate:.3f} [{lo:.3f}, {hi:.3f}]")

# %%
# The estimate against the Monte Carlo, with the 95 % Wilson intervals.
fig, ax = plt.subplots(figsize=(6, 4))
Es = [r[0] for r in rows]
ax.plot(Es, [r[1] for r in rows], "o-", label="truncated estimate")
ax.errorbar(
    Es,
    [r[2] for r in rows],
    yerr=[[r[2] - r[3][0] for r in rows], [r[3][1] - r[2] for r in rows]],
    fmt="s",
    capsize=4,
    label="Monte Carlo (300 runs)",
)
ax.set_xscale("log")
ax.set_xlabel("Young's modulus E (MPa)")
ax.set_ylabel("probability of success")
ax.legend()
