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
the implicit cut's probe and the increment), as a ratio to the solve; the aim is 1.5x. Last, the
condensed band (model §11, §14) along a 40-stage plan of 2 mm stages: its set-up (|S| solves), |S| and
its memory, and a 40-stage rollout on it with other parameters than the nominal (as a Monte Carlo run),
against the same rollout in full steps: seconds per rollout and per step (aims 0.1 s and 1 ms), and
the largest difference of their tips (round-off). With ``--liver`` the simulator and band rows are
repeated on the case's scene (``Scene3.from_medrad``'s defaults), the plan as deep as its target.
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
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3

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


def block_simulator(mesh: TetraMesh, h: float) -> tuple[_core.Simulator3, float]:
    """The 3-D simulator on the block ``mesh``, held on its far face, and its set-up time."""
    hi = mesh.nodes.max(axis=0)
    far = np.flatnonzero(mesh.nodes[:, 0] >= hi[0] - 1e-9)
    fixed = np.sort(np.concatenate([3 * far, 3 * far + 1, 3 * far + 2])).astype(np.int64)
    config = {
        "entry": [0.0, hi[1] / 2, hi[2] / 2],
        "frame": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
        "max_curvature": 1 / 60,
        "insertion_min": 1.0,
        # The band reaches 2 insertion_max beyond a tip (the cut's fixed point reads there), so the
        # bound is the plan's stage, not a larger one.
        "insertion_max": 2.5,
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
    return sim, time.perf_counter() - t0


def simulator_step(
    name: str, sim: _core.Simulator3, t_setup: float, stages: int, command: tuple[float, float]
) -> None:
    """One pre-factored solve and a full step of the 3-D simulator ``sim``, then its condensed band
    along a plan of ``stages`` stages of 2 mm at curvature command ``command``."""
    forces = np.zeros_like(sim.nodes)
    entry = sim.initial_state().tip_material
    forces[int(np.argmin(np.linalg.norm(sim.nodes - entry, axis=1)))] = [0.1, 0.0, 0.0]
    t_solve = median_time(lambda: sim.static_displacements(forces), repeats=5)
    y = sim.initial_state()
    steps = []
    for _ in range(10):
        t0 = time.perf_counter()
        y = sim.step(y, np.array([2.0, 0.5, 0.2]))
        steps.append(time.perf_counter() - t0)
    t_step = statistics.median(steps)
    print(
        f"{name:8s} set-up {t_setup:6.2f} s  one solve {t_solve * 1e3:7.1f} ms  full step {t_step * 1e3:7.1f} ms "
        f"= {t_step / t_solve:.2f}x the solve (aim 1.5x)"
    )
    condensed_rollout(sim, stages, command)


def condensed_rollout(sim: _core.Simulator3, stages: int, command: tuple[float, float]) -> None:
    """The band along a plan of ``stages`` stages and a rollout on it against the full rollout."""
    plan = np.tile([2.0, *command], (stages, 1))
    y0 = sim.initial_state()
    nominal = sim.rollout(y0, plan)
    t0 = time.perf_counter()
    band = sim.condensed_band(nominal[-1].shaft_material(), np.empty((0, 3)), 2.0)
    t_band = time.perf_counter() - t0
    s = sim.nominal.copy()
    s[0] *= 1.1  # a stiffer tissue and curvature errors, as a Monte-Carlo run draws them
    s[5:] = [2e-4, -3e-4]
    # Curvature commands off the plan; the depth as planned (a 1% deeper run ends 2 mm past the
    # nominal end, beyond the band's margin, on the 98 mm liver plan: its last step then solves in full).
    controls = plan * [1.0, 0.98, 1.02]
    t0 = time.perf_counter()
    full = sim.rollout(y0, controls, s[None, :])
    t_full = time.perf_counter() - t0
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        tips, _, fell_back = sim.condensed_rollout(y0, controls, band, s[None, :])
        times.append(time.perf_counter() - t0)
    t_cond = statistics.median(times)
    gap = max(float(np.abs(np.asarray(y.tip_material) - t).max()) for y, t in zip(full, tips, strict=True))
    print(
        f"band     {stages}-stage plan: set-up {t_band:6.2f} s, |S| = {band.dofs} dofs ({band.nodes} nodes, "
        f"radius {band.radius:.1f} mm), {band.nbytes / 2**20:.1f} MiB\n"
        f"         rollout: condensed {t_cond * 1e3:7.1f} ms ({t_cond / stages * 1e3:.2f} ms a step; aims 100 ms, 1 ms) "
        f"against full steps {t_full:6.2f} s = {t_full / t_cond:.0f}x; left the band: {fell_back}; "
        f"largest tip difference {gap:.1e} mm"
    )


def liver_case(folder: Path, h: float) -> tuple[TetraMesh, np.ndarray]:
    target = np.loadtxt(folder / "target.txt").ravel()
    start = np.loadtxt(folder / "start1.txt").reshape(4, 4)
    entry = start[:3, 3]
    lo, hi = np.minimum(entry, target) - 20.0, np.maximum(entry, target) + 20.0
    mesh = mesh_from_masks(load_mask(folder / "liver.nii.gz"), h, region_of_interest=(lo, hi))
    heading = (target - entry) / np.linalg.norm(target - entry)
    return mesh, heading


def liver_simulator(folder: Path) -> tuple[_core.Simulator3, float, int]:
    """The 3-D simulator of the case's scene (``Scene3.from_medrad`` with its defaults: 4 mm cubes
    cropped 30 mm around the corridor), its set-up time, and the 2 mm stages that reach the target's
    depth."""
    scene = Scene3.from_medrad(folder)
    t0 = time.perf_counter()
    sim = Simulator3(scene)
    depth = float(np.linalg.norm(sim.target_center - sim.entry))
    return sim._core, time.perf_counter() - t0, max(1, int(depth // 2.0))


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
    block_sim, t_setup = block_simulator(block, h)
    simulator_step("sim3", block_sim, t_setup, 40, (0.4, -0.3))  # 80 mm of the block's 100

    if args.liver and Path(args.liver, "liver.nii.gz").is_file():
        liver, heading = liver_case(Path(args.liver), h)
        t_liver, u_liver = solve_time(liver, heading, h)
        report("liver", liver, t_liver, t_2d)
        print(
            f"         max |u| {u_liver:.3g} mm; liver / block per tetrahedron "
            f"{(t_liver / liver.n_tetrahedra) / (t_block / block.n_tetrahedra):.2f}"
        )
        liver_sim, t_setup, stages = liver_simulator(Path(args.liver))
        print(
            f"liver    the case's scene: {len(liver_sim.nodes):,} nodes, {stages} stages of 2 mm to the target's depth"
        )
        # Nearly straight: the crop leaves 30 mm around the corridor, and a turning plan leaves it.
        simulator_step("sim3", liver_sim, t_setup, stages, (0.1, -0.05))
    else:
        print("liver    skipped (no --liver CASE_DIR or NEEDLE_MEDRAD_LIVER with liver.nii.gz)")


if __name__ == "__main__":
    main()
