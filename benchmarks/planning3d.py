"""The RRT planner in 3-D (issue 29 item 1): time to the first plan and to ten distinct plans, in rigid
tissue (the kinematic setting of UNC's planners, the baseline run here) and in deforming tissue, on the
built-in block and on a Med-RAD liver case, side by side in one run.

    python benchmarks/planning3d.py [--liver CASE_DIR] [--plans 10] [--seeds 3] [--budget 60]
                                    [--band-mib MIB] [--full] [--coarsening 2,3] [--skip-deform]

The liver case (a Med-RAD checkout's ``Data/Liver/Patient1``) is given by ``--liver`` or
``NEEDLE_MEDRAD_LIVER`` and skipped if absent; its scene is ``Scene3.from_medrad`` with its defaults
(4 mm cubes cropped 30 mm around the corridor). Per scene and tissue model, over ``--seeds`` seeds:
the simulator's set-up, the median time to the first plan and to ``--plans`` distinct plans (a run that
spends ``--budget`` s first counts as not reaching it), iterations and simulator steps per plan, and the
deforming planner's times as ratios to the rigid one's. Aims (liver, deforming, 2 cores): first plan
<= 2 s, ten plans <= 20 s. Deforming expansions step on the growing band (model §11; bounded to
``--band-mib``, by default the planner's 3-D bound; its dofs and memory at the end of the last seed are printed); ``--full`` adds the
deforming planner with full steps (one sparse solve a child, the baseline the band replaces);
``--coarsening`` adds the deforming planner searching in cubes K times larger
(``PlannerSettings.coarsening``; each plan replayed with full steps in the scene's tissue, counted
in the times, and kept only if it succeeds there: ``rejected`` per seed, summed); ``--skip-deform``
leaves out the deforming planner in the scene's own mesh (minutes on the liver).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

from needle_py.planning import PlannerSettings
from needle_py.planning.planner3 import RrtPlanner3
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3

AIM_FIRST_S, AIM_TEN_S = 2.0, 20.0


def measure(
    scene: Scene3,
    rigid: bool,
    solver: str,
    plans: int,
    seeds: int,
    budget: float,
    band_bytes: int | None,
    coarsening: int = 1,
) -> dict[str, float]:
    t0 = time.perf_counter()
    sim = Simulator3(scene, rigid=rigid)
    setup = time.perf_counter() - t0
    firsts, alls, iterations, steps, found, rejected = [], [], [], [], [], 0
    band = (0, 0)
    for seed in range(seeds):
        s = PlannerSettings(
            n_plans=plans,
            time_budget_s=budget,
            aim_inside=False,
            max_tree_iterations=1000,
            solver=solver,
            band_bytes=band_bytes,
            coarsening=coarsening,
        )
        planner = RrtPlanner3(sim, s)
        r = planner.solve(seed)
        rejected += r.rejected
        if planner.band is not None:
            band = (planner.band.dofs, planner.band.nbytes)
        firsts.append(r.time_to_first if r.time_to_first is not None else float("inf"))
        alls.append(r.time_used if len(r.plans) >= plans else float("inf"))
        found.append(len(r.plans))
        iterations.append(r.iterations / max(len(r.plans), 1))
        steps.append(r.steps / max(len(r.plans), 1))
    return {
        "rejected": rejected,
        "search_tets": len(planner.search_sim.tetrahedra),
        "tets": len(sim.tetrahedra),
        "setup": setup,
        "first": statistics.median(firsts),
        "all": statistics.median(alls),
        "found": min(found),
        "iterations": statistics.median(iterations),
        "steps": statistics.median(steps),
        "band_dofs": band[0],
        "band_mib": band[1] / 2**20,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--liver", default=os.environ.get("NEEDLE_MEDRAD_LIVER"))
    ap.add_argument("--plans", type=int, default=10)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--budget", type=float, default=60.0)
    ap.add_argument("--band-mib", type=float, default=None)
    ap.add_argument("--full", action="store_true", help="also the deforming planner with full steps")
    ap.add_argument(
        "--coarsening", default="", help="comma-separated K: also the deforming search in K-times cubes"
    )
    ap.add_argument("--skip-deform", action="store_true", help="leave out the deforming planner at K = 1")
    a = ap.parse_args()
    band_bytes = None if a.band_mib is None else int(a.band_mib * 2**20)
    scenes = {"block3d": Scene3.builtin("block3d")}
    if a.liver and Path(a.liver).is_dir():
        scenes["liver"] = Scene3.from_medrad(a.liver)
    else:
        print("liver: skipped (no --liver or NEEDLE_MEDRAD_LIVER)")
    print(f"{a.plans} plans wanted, {a.seeds} seeds, budget {a.budget:g} s, medians over seeds")
    header = "scene     tissue        tets    set-up  first    ten     found  iter/plan  steps/plan  band"
    print(header)
    runs = [("rigid", True, "full", 1)] + ([] if a.skip_deform else [("deform", False, "condensed", 1)])
    if a.full:
        runs.append(("deform/full", False, "full", 1))
    runs += [(f"deform/k={k}", False, "condensed", int(k)) for k in a.coarsening.split(",") if k]
    for name, scene in scenes.items():
        rows = {}
        for label, rigid, solver, k in runs:
            m = measure(scene, rigid, solver, a.plans, a.seeds, a.budget, band_bytes, k)
            rows[label] = m
            band = f"{m['band_dofs']} dofs, {m['band_mib']:.0f} MiB" if m["band_dofs"] else ""
            if k > 1:
                band += f"; searched on {m['search_tets']} tets, {m['rejected']} rejected"
            print(
                f"{name:9} {label:12} {m['tets']:7d} {m['setup']:6.2f}s "
                f"{m['first']:6.2f}s {m['all']:7.2f}s {m['found']:5d} {m['iterations']:9.0f} "
                f"{m['steps']:10.0f}  {band}",
                flush=True,
            )
        r = rows["rigid"]
        for label, d in rows.items():
            if label.startswith("deform") and label != "deform/full":
                print(
                    f"  {label}: first {d['first']:.2f} s against {AIM_FIRST_S:g} s "
                    f"({'met' if d['first'] <= AIM_FIRST_S else 'missed'}), ten {d['all']:.2f} s against "
                    f"{AIM_TEN_S:g} s ({'met' if d['all'] <= AIM_TEN_S else 'missed'}); "
                    f"{d['first'] / r['first']:.0f}x and {d['all'] / r['all']:.0f}x the rigid planner's"
                )
        if "deform/full" in rows and "deform" in rows:
            d, f = rows["deform"], rows["deform/full"]
            print(
                f"  full steps / band: first {f['first'] / d['first']:.1f}x, ten {f['all'] / d['all']:.1f}x"
            )


if __name__ == "__main__":
    main()
