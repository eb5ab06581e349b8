"""Planner speed on the default scene, side by side with OMPL's control-based RRT driving the same
simulator as its state propagator, with the same budget.

    python benchmarks/planning.py [--budget 30] [--plans 20] [--seed 0] [--repeat 1]

Prints, for needle_py's reachability-guided RRT (the search alone, without deepening the plans into the target) (on its growing condensed band, model §11, and
with full steps as the baseline) and for OMPL's ``oc.RRT``, in deformable and in rigid tissue: time to the first plan, time to N distinct plans (or how many the budget gave),
simulator steps and tree nodes per second. The band and the full steps are timed ``--repeat`` times,
interleaved, with wall and CPU time (this process's threads: ``RAYON_NUM_THREADS`` sets their
number), and compared by the medians. OMPL (PyPI ``ompl``) is a benchmark-only dependency:
``pip install ompl``.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np

from needle_py import Scene, Simulator
from needle_py.planning.planner import PlannerSettings, path_distance, plan_candidates


def ours(
    scene: Scene,
    sim: Simulator,
    n_plans: int,
    budget: float,
    seed: int,
    solver: str = "condensed",
    aim_inside: bool = False,
) -> dict:
    # The search alone by default: deepening the plans into the target (aim_inside) is timed apart.
    cpu = time.process_time()
    settings = PlannerSettings(n_plans, budget, solver=solver, aim_inside=aim_inside)
    r = plan_candidates(scene, settings, seed=seed, rigid=sim.rigid, simulator=sim)
    return {
        "first": r.time_to_first,
        "plans": len(r.plans),
        "time": r.time_used,
        "steps": r.steps,
        "nodes": r.tree_size,
        "cpu": time.process_time() - cpu,
        "controls": [p.controls for p in r.plans],
    }


def ompl_rrt(scene: Scene, sim: Simulator, n_plans: int, budget: float, seed: int) -> dict:
    from ompl import base as ob
    from ompl import control as oc
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_WARN)
    ou.RNG.setSeed(seed + 1)
    lo, hi = np.asarray(scene.tissue.polygon).min(0), np.asarray(scene.tissue.polygon).max(0)
    space = ob.SE2StateSpace()
    bounds = ob.RealVectorBounds(2)
    for k in range(2):
        bounds.setLow(k, float(lo[k]))
        bounds.setHigh(k, float(hi[k]))
    space.setBounds(bounds)
    cspace = oc.RealVectorControlSpace(space, 2)
    cb = ob.RealVectorBounds(2)
    cb.setLow(0, scene.needle.insertion_min)
    cb.setHigh(0, scene.needle.insertion_max)
    cb.setLow(1, -1.0)
    cb.setHigh(1, 1.0)
    cspace.setBounds(cb)
    si = oc.SpaceInformation(space, cspace)
    # OMPL states are (x, y, yaw) of the tip in the tissue frame; the full simulator state of each
    # lives in this store, keyed by the exact values the propagator wrote.
    store: dict[tuple[float, float, float], object] = {}
    steps = 0

    def key(s) -> tuple[float, float, float]:
        return (s.getX(), s.getY(), s.getYaw())

    def valid(s) -> bool:
        y = store.get(key(s))
        return y is not None and not (y.collided or y.exited)

    def propagate(start, control, duration, result) -> None:
        nonlocal steps
        steps += 1
        child = sim.step(store[key(start)], [control[0], control[1]])
        x = sim.reduced(child)
        result.setX(float(x[0]))
        result.setY(float(x[1]))
        result.setYaw(math.atan2(math.sin(x[2]), math.cos(x[2])))
        store[key(result)] = child

    si.setStateValidityChecker(valid)
    si.setStatePropagator(propagate)
    si.setPropagationStepSize(1.0)
    si.setMinMaxControlDuration(1, 1)
    si.setup()
    centre, radius = np.asarray(scene.target.centroid), scene.target.radius or 0.0

    class TargetGoal(ob.GoalRegion):
        """Satisfied when the simulator says the tip reached the (deformed) target."""

        def __init__(self, si_) -> None:
            super().__init__(si_)
            self.setThreshold(0.0)

        def distanceGoal(self, s) -> float:
            y = store.get(key(s))
            if y is not None and y.reached:
                return 0.0
            return max(0.0, math.hypot(s.getX() - centre[0], s.getY() - centre[1]) - radius) + 1e-6

    paths: list[np.ndarray] = []
    first = None
    t0 = time.perf_counter()
    nodes = 0
    while len(paths) < n_plans and time.perf_counter() - t0 < budget:
        pdef = ob.ProblemDefinition(si)
        start = space.allocState()
        start.setX(float(scene.needle.entry[0]))
        start.setY(float(scene.needle.entry[1]))
        start.setYaw(float(scene.needle.heading))
        store[key(start)] = sim.initial_state()
        pdef.addStartState(start)
        pdef.setGoal(TargetGoal(si))
        planner = oc.RRT(si)
        planner.setGoalBias(0.15)
        planner.setProblemDefinition(pdef)
        planner.setup()
        remaining = budget - (time.perf_counter() - t0)
        planner.solve(ob.timedPlannerTerminationCondition(max(remaining, 1e-3)))
        data = ob.PlannerData(si)
        planner.getPlannerData(data)
        nodes += data.numVertices()
        if pdef.hasExactSolution():
            path = pdef.getSolutionPath()
            pts = np.array(
                [[path.getState(i).getX(), path.getState(i).getY()] for i in range(path.getStateCount())]
            )
            if all(path_distance(pts, p) >= 1.0 for p in paths):
                paths.append(pts)
                first = first if first is not None else time.perf_counter() - t0
    return {
        "first": first,
        "plans": len(paths),
        "time": time.perf_counter() - t0,
        "steps": steps,
        "nodes": nodes,
    }


def same_plans(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    """The same plans, in order, their controls (T, 2) within 1e-9."""
    return len(a) == len(b) and all(
        p.shape == q.shape and np.allclose(p, q, rtol=0, atol=1e-9) for p, q in zip(a, b, strict=True)
    )


def report(name: str, r: dict, n_plans: int) -> None:
    first = f"{r['first']:.2f} s" if r["first"] is not None else "none"
    done = f"{r['time']:.1f} s" if r["plans"] >= n_plans else f"only {r['plans']} in {r['time']:.1f} s"
    cpu = f", CPU {r['cpu']:.1f} s" if "cpu" in r else ""
    print(
        f"{name:28s} first plan {first:>9s}; {n_plans} plans: {done:>16s}{cpu}; "
        f"{r['steps'] / r['time']:8.0f} steps/s, {r['nodes'] / r['time']:7.0f} nodes/s"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--budget", type=float, default=30.0)
    parser.add_argument("--plans", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--repeat", type=int, default=1, help="timings of the band and of full steps, interleaved"
    )
    args = parser.parse_args()
    if args.repeat < 1:
        parser.error("--repeat: must be >= 1")
    print(
        f"RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS', 'unset (one per core)')}, {os.cpu_count()} cores"
    )
    scene = Scene.default()
    try:
        import ompl  # noqa: F401

        have_ompl = True
    except ImportError:
        have_ompl = False
        print("ompl not installed (pip install ompl): its rows are skipped")
    for rigid in (False, True):
        sim = Simulator(scene, rigid=rigid)
        tissue = "rigid" if rigid else "deformable"
        print(f"-- {tissue} tissue, budget {args.budget:g} s, {args.plans} distinct plans wanted")
        a = ours(scene, sim, args.plans, args.budget, args.seed)
        report(f"needle_py RRT ({tissue})", a, args.plans)
        if not rigid:
            # The baseline in the same process: the same planner with one full solve per step,
            # interleaved with the band so that both see the same load on the machine.
            bands, fulls = [a], []
            for k in range(args.repeat):
                fulls.append(ours(scene, sim, args.plans, args.budget, args.seed, solver="full"))
                report("needle_py RRT, full steps", fulls[-1], args.plans)
                if k + 1 < args.repeat:
                    bands.append(ours(scene, sim, args.plans, args.budget, args.seed))
                    report(f"needle_py RRT ({tissue})", bands[-1], args.plans)
            f = fulls[0]
            same = all(same_plans(b["controls"], f["controls"]) for b in bands)
            wall, cpu = (
                {k: statistics.median(r[key] for r in runs) for k, runs in (("band", bands), ("full", fulls))}
                for key in ("time", "cpu")
            )
            print(
                f"growing band / full steps (medians of {args.repeat}): {wall['full'] / wall['band']:.2f}x faster in wall "
                f"time, {cpu['full'] / cpu['band']:.2f}x in CPU time (aim >= 3x); the same plans to 1e-9: {same}"
            )
            d = ours(scene, sim, args.plans, args.budget, args.seed, aim_inside=True)
            print(
                f"with the plans deepened into the target (aim_inside, on the band): {d['time']:.1f} s "
                f"(+{d['time'] - a['time']:.1f} s)"
            )
        if have_ompl:
            b = ompl_rrt(scene, sim, args.plans, args.budget, args.seed)
            report(f"OMPL oc.RRT ({tissue})", b, args.plans)
            if a["first"] and b["first"]:
                print(f"time to first plan, OMPL / needle_py: {b['first'] / a['first']:.1f}x")


if __name__ == "__main__":
    main()
