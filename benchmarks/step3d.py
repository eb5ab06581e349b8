"""Cost of the 3-D tissue (model §13): meshing, assembly and factorisation, and one sparse solve, on a
structured block and on a Med-RAD liver region, side by side in one run.

    python benchmarks/step3d.py [--liver CASE_DIR] [--element-size MM]

The block is 100 x 80 x 80 mm at 4 mm (60,000 tetrahedra). The liver region is the box around the
corridor from a case's start pose to its target, padded by 20 mm, meshed from ``liver.nii.gz`` at the
same element size; the case folder (e.g. a Med-RAD checkout's ``Data/Liver/Patient1``, with
``target.txt`` and ``start1.txt``) is given by ``--liver`` or ``NEEDLE_MEDRAD_LIVER``, and skipped if
absent. For each: the mesh time; ``solve_static`` with the far side held (mesh checks, assembly,
symbolic and numeric Cholesky factorisation and one solve; median of 3); the same call on the 2-D
default scene's mesh as the baseline run here; and the ratio of mesh + factorisation to the aim of 20 s
for 50,000 tetrahedra. Then the 3-D simulator on the block (``_core.Simulator3``, held on its far
face, entered at the middle of the near one): its set-up (surfaces, buckets, factorisation), one
pre-factored solve (median of 5), and a full step (median over a 10-stage rollout; a step solves twice:
the implicit cut's probe and the increment), as a ratio to the solve; the aim is 1.5x.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

from needle_py import Scene, Simulator, _core
from needle_py.tissue.fem import solve_static
from needle_py.tissue.mesh3d import TetraMesh, box_mesh, load_mask, mesh_from_masks

AIM_SECONDS = 20.0


def median_time(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def held_far_side(mesh: TetraMesh, heading: np.ndarray, h: float) -> np.ndarray:
    """Nodes within 2 element sizes of the farthest point along ``heading``: a stand-in for the held
    far side, which the 3-D tissue does not choose yet."""
    depth = mesh.nodes @ heading
    return np.flatnonzero(depth >= depth.max() - 2 * h)


def solve_time(mesh: TetraMesh, heading: np.ndarray, h: float) -> tuple[float, float]:
    """Median seconds of one `solve_static` (check, assemble, factorise, solve) and max |u| (mm) under a
    0.1 N load at the node nearest the entry side."""
    fixed = held_far_side(mesh, heading, h)
    forces = np.zeros_like(mesh.nodes)
    forces[int(np.argmin(mesh.nodes @ heading))] = 0.1 * heading
    u = solve_static(mesh.nodes, mesh.tetrahedra, 0.03, 0.45, fixed, forces)
    return median_time(lambda: solve_static(mesh.nodes, mesh.tetrahedra, 0.03, 0.45, fixed, forces)), float(
        np.abs(u).max()
    )


def report(name: str, mesh: TetraMesh, t_solve: float, t_2d: float) -> None:
    per_50k = (mesh.seconds + t_solve) * 50_000 / mesh.n_tetrahedra
    print(
        f"{name:8s} {mesh.summary()}\n"
        f"         mesh {mesh.seconds:6.2f} s  assemble+factorise+solve {t_solve:6.2f} s "
        f"({t_solve / t_2d:6.0f}x the 2-D default scene's)  "
        f"mesh+factor per 50,000 tets {per_50k:5.2f} s = {per_50k / AIM_SECONDS:.2f}x the aim of {AIM_SECONDS:.0f} s"
    )


def simulator_step(mesh: TetraMesh, h: float) -> None:
    """Set-up, one pre-factored solve and a full step of the 3-D simulator on the block ``mesh``."""
    hi = mesh.nodes.max(axis=0)
    far = np.flatnonzero(mesh.nodes[:, 0] >= hi[0] - 1e-9)
    fixed = np.sort(np.concatenate([3 * far, 3 * far + 1, 3 * far + 2])).astype(np.int64)
    config = {
        "entry": [0.0, hi[1] / 2, hi[2] / 2],
        "frame": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
        "max_curvature": 1 / 60,
        "insertion_min": 1.0,
        "insertion_max": 5.0,
        "kernel_radius": max(2.0, h),
        "nominal": {
            "youngs_modulus": 0.04,
            "poisson_ratio": 0.45,
            "friction": 0.002,
            "cutting_force": 0.05,
            "insertion_error": 0.0,
            "curvature_error_1": 0.0,
            "curvature_error_2": 0.0,
        },
        "obstacles": [],
        "target": {"sphere": ([0.7 * hi[0], hi[1] / 2, hi[2] / 2], 3.0)},
    }
    t0 = time.perf_counter()
    sim = _core.Simulator3(mesh.nodes, mesh.tetrahedra, fixed, config)
    t_setup = time.perf_counter() - t0
    forces = np.zeros_like(mesh.nodes)
    forces[int(np.argmin(mesh.nodes[:, 0]))] = [0.1, 0.0, 0.0]
    t_solve = median_time(lambda: sim.static_displacements(forces), repeats=5)
    y = sim.initial_state()
    steps = []
    for _ in range(10):
        t0 = time.perf_counter()
        y = sim.step(y, np.array([4.0, 0.5, 0.2]))
        steps.append(time.perf_counter() - t0)
    t_step = statistics.median(steps)
    print(
        f"sim3     set-up {t_setup:6.2f} s  one solve {t_solve * 1e3:7.1f} ms  full step {t_step * 1e3:7.1f} ms "
        f"= {t_step / t_solve:.2f}x the solve (aim 1.5x)"
    )


def liver_case(folder: Path, h: float) -> tuple[TetraMesh, np.ndarray]:
    target = np.loadtxt(folder / "target.txt").ravel()
    start = np.loadtxt(folder / "start1.txt").reshape(4, 4)
    entry = start[:3, 3]
    lo, hi = np.minimum(entry, target) - 20.0, np.maximum(entry, target) + 20.0
    mesh = mesh_from_masks(load_mask(folder / "liver.nii.gz"), h, region_of_interest=(lo, hi))
    heading = (target - entry) / np.linalg.norm(target - entry)
    return mesh, heading


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--liver", default=os.environ.get("NEEDLE_MEDRAD_LIVER"))
    parser.add_argument("--element-size", type=float, default=4.0)
    args = parser.parse_args()
    h = args.element_size

    sim = Simulator(Scene.default())
    n2 = len(sim.nodes)
    f2 = np.zeros((n2, 2))
    f2[0] = [0.01, 0.0]
    fixed2 = np.asarray(sim.fixed_nodes)
    nodes2, tris2 = np.asarray(sim.nodes), np.asarray(sim.triangles)
    t_2d = median_time(lambda: solve_static(nodes2, tris2, 0.03, 0.45, fixed2, f2), repeats=5)
    print(
        f"2-D default scene: {n2} nodes, {len(tris2)} triangles: solve_static {t_2d * 1e3:.1f} ms (baseline)"
    )

    block = box_mesh([0, 0, 0], [100, 80, 80], h)
    t_block, u_block = solve_time(block, np.array([1.0, 0.0, 0.0]), h)
    report("block", block, t_block, t_2d)
    print(f"         max |u| {u_block:.3g} mm")
    simulator_step(block, h)

    if args.liver and Path(args.liver, "liver.nii.gz").is_file():
        liver, heading = liver_case(Path(args.liver), h)
        t_liver, u_liver = solve_time(liver, heading, h)
        report("liver", liver, t_liver, t_2d)
        print(
            f"         max |u| {u_liver:.3g} mm; liver / block per tetrahedron "
            f"{(t_liver / liver.n_tetrahedra) / (t_block / block.n_tetrahedra):.2f}"
        )
    else:
        print("liver    skipped (no --liver CASE_DIR or NEEDLE_MEDRAD_LIVER with liver.nii.gz)")


if __name__ == "__main__":
    main()
