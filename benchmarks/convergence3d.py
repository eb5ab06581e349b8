"""Mesh convergence of the 3-D simulator with the kernel resolved, and a cropped organ against the whole
one (issue 28): how far the figures the planner and the estimator read move with the mesh.

    python benchmarks/convergence3d.py [--sizes 5 4 2.5 2] [--kernel-radius 8] [--liver CASE_DIR]

Convergence: the 60 x 40 x 40 mm block held on its far face x = 60, entered at the middle of x = 0
along +x, 15 stages of 2 mm with a constant curvature command (0.5, 0) — 30 mm, the tip a kernel radius
and more from the far face — and r_c = ``--kernel-radius`` (default 8 mm, so that every element size
of ``--sizes`` is at most r_c / 1.6). Per element size h: the tetrahedra, the tip's drag (its world
position less its material one, mm), the displacement of the material point (45, 20, 20) ahead of the
tip, and the tip's material position; then the change of each between successive sizes and the
observed order p of a least-squares fit Q(h) = Q* + C h^p over all sizes (with Q* its extrapolated
value), run with and without friction (friction is a line load, whose displacement on the line grows
like log(1/h) in 3-D: it need not converge at the tip).

Crop: a Med-RAD liver case (``--liver``, or ``NEEDLE_MEDRAD_LIVER``; skipped if absent) as
``Scene3.from_medrad`` builds it cropped 30 mm around the corridor and as the whole organ, at 4 mm:
a straight insertion as deep as the target, and the target centre's displacement and the tip's drag
in each, with the meshes' sizes and times.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np

from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3

STAGES, STAGE_MM, COMMAND = 15, 2.0, (0.5, 0.0)
PROBE = np.array([[45.0, 20.0, 20.0]])


def block(h: float, kernel_radius: float, friction: float) -> Scene3:
    d = Scene3.builtin("block3d").to_dict()
    d["tissue"] = {
        "lo": [0.0, 0.0, 0.0],
        "hi": [60.0, 40.0, 40.0],
        "element_size": h,
        "youngs_modulus": 0.04,
        "poisson_ratio": 0.45,
        "fixed_band": 0.0,
    }
    d["needle"].update(
        entry=[0.0, 20.0, 20.0],
        kernel_radius=kernel_radius,
        friction=friction,
        insertion_max=max(4.0, STAGE_MM),
    )
    d["obstacles"] = []
    d["target"] = {"name": "target", "center": [50.0, 20.0, 20.0], "radius": 3.0}
    return Scene3.from_dict(d)


def run(scene: Scene3, controls: np.ndarray, probe: np.ndarray) -> dict[str, float | np.ndarray]:
    t0 = time.perf_counter()
    sim = Simulator3(scene)
    setup = time.perf_counter() - t0
    states = sim.rollout(sim.initial_state(), controls)
    y = states[-1]
    return {
        "tets": len(sim.tetrahedra),
        "setup": setup,
        "time": time.perf_counter() - t0,
        "drag": np.asarray(y.tip_world) - np.asarray(y.tip_material),
        "probe": (sim.world_points(y, probe) - probe)[0],
        "tip": np.asarray(y.tip_material),
    }


def observed_order(h: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """p and Q* of the least-squares fit Q(h) = Q* + C h^p (p scanned on a grid, Q* and C linear)."""
    best = (math.inf, math.nan, math.nan)
    for p in np.linspace(0.1, 4.0, 391):
        a = np.column_stack([np.ones_like(h), h**p])
        coef, *_ = np.linalg.lstsq(a, q, rcond=None)
        r = float(np.sum((a @ coef - q) ** 2))
        if r < best[0]:
            best = (r, float(p), float(coef[0]))
    return best[1], best[2]


def convergence(sizes: list[float], kernel_radius: float) -> None:
    controls = np.tile([STAGE_MM, *COMMAND], (STAGES, 1))
    for friction in (0.01, 0.0):
        print(
            f"\nblock 60 x 40 x 40 mm, r_c {kernel_radius:g} mm, friction {friction:g} N/mm, {STAGES} x {STAGE_MM:g} mm"
        )
        rows = []
        for h in sizes:
            r = run(block(h, kernel_radius, friction), controls, PROBE)
            rows.append(r)
            print(
                f"  h {h:4.2f} ({kernel_radius / h:4.1f} h per r_c): {r['tets']:7d} tets, {r['time']:5.1f} s; "
                f"|tip drag| {np.linalg.norm(r['drag']):.5f} mm, |U(45,20,20)| {np.linalg.norm(r['probe']):.5f} mm, "
                f"tip y {r['tip'][1]:.5f} mm"
            )
        h = np.array(sizes)
        for name, key in (("tip drag", "drag"), ("U(45,20,20)", "probe"), ("tip (material)", "tip")):
            q = np.array([np.linalg.norm(r[key]) if key != "tip" else r[key][1] for r in rows])
            steps = "  ".join(
                f"{a:g}->{b:g}: {abs(y - x):.2e}" for a, b, x, y in zip(h, h[1:], q, q[1:], strict=False)
            )
            fit = ""
            if len(h) >= 3:
                p, limit = observed_order(h, q)
                fit = f"; observed order {p:.2f}, extrapolated {limit:.5f}"
            print(f"  {name:15} changes {steps}{fit}")


def crop(case: Path) -> None:
    print(f"\ncrop against the whole organ: {case}")
    results = {}
    for label, roi in (("cropped 30 mm", 30.0), ("whole organ", None)):
        scene = Scene3.from_medrad(case, region_of_interest=roi)
        sim = Simulator3(scene, rigid=True)
        depth = float(np.dot(sim.target_center - sim.entry, sim.frame[:, 2]))
        controls = np.tile([2.0, 0.0, 0.0], (max(1, math.ceil(depth / 2.0)), 1))
        r = run(scene, controls, sim.target_center[None, :])
        results[label] = r
        print(
            f"  {label:14} {r['tets']:7d} tets, set-up {r['setup']:5.1f} s, {len(controls)} stages in {r['time']:5.1f} s; "
            f"target centre moved {np.linalg.norm(r['probe']):.4f} mm, tip drag {np.linalg.norm(r['drag']):.4f} mm"
        )
    a, b = results["cropped 30 mm"], results["whole organ"]
    print(
        f"  crop - whole: target displacement {np.linalg.norm(a['probe'] - b['probe']):.4f} mm "
        f"({np.linalg.norm(a['probe'] - b['probe']) / max(np.linalg.norm(b['probe']), 1e-12):.1%}), "
        f"tip {np.linalg.norm(a['tip'] - b['tip']):.4f} mm"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[5.0, 4.0, 2.5, 2.0])
    ap.add_argument("--kernel-radius", type=float, default=8.0)
    ap.add_argument("--liver", default=os.environ.get("NEEDLE_MEDRAD_LIVER"))
    a = ap.parse_args()
    convergence(sorted(a.sizes, reverse=True), a.kernel_radius)
    if a.liver and Path(a.liver).is_dir():
        crop(Path(a.liver))
    else:
        print("\ncrop: skipped (no --liver or NEEDLE_MEDRAD_LIVER)")


if __name__ == "__main__":
    main()
