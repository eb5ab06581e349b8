"""Cost of one simulator step (model §4) on the default scene, side by side with its floors and a baseline.

    python benchmarks/step.py

Prints the median time of one Rust step from a mid-insertion state (stage 15), called one at a time
through ``Simulator.step`` and amortised inside ``Simulator.rollout``; the rigid step (no loads, no
solve); the floor, one pre-factored faer solve of the same stiffness (``Simulator.static_displacements``,
the cached factor the step uses), and for comparison scipy's SuperLU solve of it; the condensed step
(model §11: the tissue on a band of the default width around the same insertion, amortised inside
``Simulator.reduced_rollout``); the numpy/scipy
reference step of ``tests/reference_step.py``; and what one state
costs in memory. Ratios are printed against their targets.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from needle_py import Scene, Simulator
from reference_step import ReferenceSimulator

CONTROLS = np.array([[2.0, 1.0]] * 10 + [[2.0, -0.6]] * 15)
MID = 15
U_NEXT = np.array([2.0, -0.6])


def median_time(fn, repeats: int, inner: int = 1) -> float:
    """Median over `repeats` of the per-call time of `inner` back-to-back calls, s."""
    fn()  # warm caches
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t0) / inner)
    return statistics.median(times)


def fmt(t: float) -> str:
    return f"{t * 1e6:9.1f} us"


def main() -> None:
    scene = Scene.default()
    sim = Simulator(scene)
    rigid = Simulator(scene, rigid=True)
    ref = ReferenceSimulator(sim)
    n = len(sim.nodes)
    print(
        f"default scene: {n} nodes, {len(sim.triangles)} triangles, {len(sim.fixed_nodes)} fixed nodes, "
        f"{ref.free_dofs.size} free dofs"
    )

    y = sim.rollout(sim.initial_state(), CONTROLS[:MID])[-1]
    y_rigid = rigid.rollout(rigid.initial_state(), CONTROLS[:MID])[-1]
    r = ref.rollout(ref.initial(), CONTROLS[:MID])[-1]
    ref_rigid = ReferenceSimulator(rigid)
    r_rigid = ref_rigid.rollout(ref_rigid.initial(), CONTROLS[:MID])[-1]
    tail = np.repeat(U_NEXT[None, :], 10, axis=0)

    t_step = median_time(lambda: sim.step(y, U_NEXT), repeats=400)
    t_roll = median_time(lambda: sim.rollout(y, tail), repeats=60) / len(tail)
    full_path = sim.rollout(sim.initial_state(), np.vstack([CONTROLS[:MID], tail]))[-1].shaft_material()
    t0 = time.perf_counter()
    band = sim.condensed_band(full_path)
    t_band = time.perf_counter() - t0
    t_condensed = median_time(lambda: sim.reduced_rollout(y, tail, band=band), repeats=60) / len(tail)
    _, fell_back = sim.reduced_rollout(y, tail, band=band)
    assert not fell_back, "the benchmark's condensed rollout left its band"
    t_rigid = median_time(lambda: rigid.step(y_rigid, U_NEXT), repeats=400)
    t_rigid_roll = median_time(lambda: rigid.rollout(y_rigid, tail), repeats=60) / len(tail)

    lu = ref.factor(float(sim.nominal_parameters[1]))
    rhs = np.random.default_rng(0).normal(size=ref.free_dofs.size)
    t_solve = median_time(lambda: lu.solve(rhs), repeats=400)
    forces = np.zeros((n, 2))
    forces[np.argmin(np.hypot(*(sim.nodes - [30.0, 40.0]).T))] = [0.05, 0.0]
    t_faer = median_time(lambda: sim.static_displacements(forces), repeats=400)
    t_ref = median_time(lambda: ref.step(r, U_NEXT), repeats=200)
    t_ref_rigid = median_time(lambda: ref_rigid.step(r_rigid, U_NEXT), repeats=200)

    print(f"rust step via Simulator.step (stage {MID}):  {fmt(t_step)}")
    print(
        f"rust step inside Simulator.rollout:      {fmt(t_roll)}   (difference {fmt(t_step - t_roll).strip()}: the Python-call overhead, within timing noise)"
    )
    print(
        f"rust rigid step (no loads, no solve):    {fmt(t_rigid)}   (in rollout {fmt(t_rigid_roll).strip()})"
    )
    print(f"  -> cut refinement + loads + solve + U update in rust: {fmt(t_roll - t_rigid_roll).strip()}")
    print(
        f"condensed step in reduced_rollout:       {fmt(t_condensed)}   (band of {band.dofs} dofs, "
        f"{band.nbytes / 2**20:.0f} MiB, set up in {t_band:.2f} s)"
    )
    print(f"faer solve, same K (the floor):          {fmt(t_faer)}   (Simulator.static_displacements)")
    print(f"scipy SuperLU solve, same reduced K:     {fmt(t_solve)}")
    print(
        f"numpy/scipy reference step:              {fmt(t_ref)}   (its rigid step {fmt(t_ref_rigid).strip()}, "
        f"cut refinement + loads + solve {fmt(t_ref - t_ref_rigid).strip()}, of which SuperLU {fmt(t_solve).strip()})"
    )
    print()
    print(f"rust step / faer solve: {t_step / t_faer:.2f}x (target <= 2x)")
    print(f"rust step in rollout / faer solve: {t_roll / t_faer:.2f}x (target <= 2x)")
    print(f"condensed step / faer solve: {t_condensed / t_faer:.2f}x (target < 1x: below the solve floor)")
    print(
        f"full step / condensed step, both in a rollout: {t_roll / t_condensed:.1f}x (target >= 10x, model §11)"
    )
    print(f"numpy reference step / rust step: {t_ref / t_step:.1f}x (target >= 3x)")
    print(f"numpy reference step / rust step in rollout: {t_ref / t_roll:.1f}x (target >= 3x)")
    print()
    k = len(y.shaft_material())
    shaft_bytes = 56 * k  # per shaft point: position, element, barycentric weights (48 B) and its cut (8 B)
    budget = 20 * n + shaft_bytes
    print(
        f"state.nbytes at stage {MID}: {y.nbytes} B vs 20 B x {n} nodes + shaft ({k} points x 56 B) = {budget} B "
        f"({y.nbytes / budget:.2f}x); U alone is {16 * n} B"
    )


if __name__ == "__main__":
    main()
