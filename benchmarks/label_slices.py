"""The label path on real anatomy: ``Scene.from_labels`` over axis-aligned slices of Med-RAD cases, each
scene then given to ``Simulator``. Every outcome must be a scene that simulates or a ``ValueError``
naming a field; anything else (a scene the core refuses, another exception) is a failure, listed.

    python benchmarks/label_slices.py [--medrad DATA_DIR] [--step N] [--axes xyz]

DATA_DIR is a Med-RAD checkout's ``Data`` folder (``--medrad`` or ``NEEDLE_MEDRAD``); the run is skipped,
saying so, when it is absent. The data are read from there and never copied. For each case the masks
(each on its own grid) are resampled by nearest neighbour (``LabelVolume.contains``) onto the tissue
mask's voxel size, cropped to the tissue, on every ``--step``-th slice across each axis that crosses the
target; the entry is the tissue outline's point nearest the case's start pose and the heading points
from it to the target's centre. Prints one line per outcome kind with its count, and exits 1 on a failure.
"""

from __future__ import annotations

import argparse
import collections
import math
import os
import re
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from needle_py import Scene, Simulator
from needle_py._util import geometry as geo
from needle_py.tissue.anatomy import outlines_from_labels
from needle_py.tissue.mesh3d import LabelVolume, load_mask

#: (case folder, tissue mask, obstacle masks, target mask, start pose file)
CASES = (
    ("Liver/Patient1", "liver", ("hepaticArtery", "hepaticVein", "portalVein"), "nodule", "start1.txt"),
    (
        "Liver/Patient2",
        "liver",
        ("hepaticArtery", "hepaticVein", "portalVein"),
        "nodule1",
        "target1_start1.txt",
    ),
    (
        "Liver/Patient2",
        "liver",
        ("hepaticArtery", "hepaticVein", "portalVein"),
        "nodule2",
        "target2_start1.txt",
    ),
    (
        "Lungs/TumorTargetEnvironments/Patient1",
        "pleuralBoundary",
        ("bronchialTree", "vessels"),
        "nodule",
        "start1.txt",
    ),
    ("Brain/Patient1", "brain", ("ventricles", "vessels"), "globiPallidi", "start1.txt"),
)
TISSUE, TARGET = 1, 2  # labels; obstacles are 3, 4, ...


def voxel_size(volume: LabelVolume) -> np.ndarray:
    """Voxel size along the RAS axes, mm (the nearest world axis of each voxel axis)."""
    a = np.abs(volume.affine[:3, :3])
    return np.array([np.linalg.norm(a[:, int(np.argmax(a[w]))]) for w in range(3)])


def slices(
    folder: Path, tissue: str, obstacles: tuple[str, ...], target: str, start: str, step: int, axes: str
):
    """(label, label image, spacing, origin, entry, heading) of each slice."""
    vol = load_mask(folder / f"{tissue}.nii.gz")
    others = [load_mask(folder / f"{name}.nii.gz") for name in obstacles]
    goal = load_mask(folder / f"{target}.nii.gz")
    pose = np.loadtxt(folder / start).reshape(4, 4)
    lo, hi = vol.world_bounds()
    glo, ghi = goal.world_bounds()
    size = voxel_size(vol)
    for axis in (("xyz".index(a)) for a in axes):
        plane = [w for w in range(3) if w != axis]
        sp = size[plane]
        for level in np.arange(glo[axis] + 0.5 * size[axis], ghi[axis], step * size[axis]):
            grids = [np.arange(lo[w] + 0.5 * size[w], hi[w], size[w]) for w in plane]
            u, v = np.meshgrid(*grids, indexing="ij")
            points = np.zeros((u.size, 3))
            points[:, plane[0]], points[:, plane[1]], points[:, axis] = u.ravel(), v.ravel(), level
            labels = np.zeros(u.size, np.int64)
            labels[vol.contains(points)] = TISSUE
            for k, other in enumerate(others):
                labels[other.contains(points) & (labels == TISSUE)] = 3 + k
            labels[goal.contains(points) & (labels > 0)] = TARGET
            labels = labels.reshape(u.shape)
            if not (labels == TARGET).any():
                continue
            origin = np.array([grids[0][0], grids[1][0]])
            # The insertion heads for the target's centre in this plane from the start's projection.
            centre = origin + np.argwhere(labels == TARGET).mean(axis=0) * sp
            entry = pose[:3, 3][plane]
            heading = math.atan2(*(centre - entry)[::-1])
            yield (
                f"{folder.name}/{target} {'xyz'[axis]}={level:.1f}",
                labels,
                sp,
                origin,
                entry,
                heading,
                obstacles,
            )


def nearest_on_outline(polygon: np.ndarray, point: np.ndarray) -> np.ndarray:
    start, end = geo.edges(polygon)
    d = end - start
    t = np.clip(np.sum((point - start) * d, axis=1) / np.sum(d * d, axis=1), 0, 1)
    q = start + t[:, None] * d
    return q[int(np.argmin(np.hypot(*(q - point).T)))]


def outcome(labels, sp, origin, entry, heading, obstacles) -> str:
    present = set(np.unique(labels).tolist())
    names = {3 + k: name for k, name in enumerate(obstacles) if 3 + k in present}
    kwargs = dict(tissue=TISSUE, obstacles=names, target=TARGET)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            o = outlines_from_labels(labels, sp, origin, **kwargs)
            on = nearest_on_outline(o.tissue, entry)
            scene = Scene.from_labels(labels, sp, origin, **kwargs, entry=on, heading=heading)
    except ValueError as err:
        return "refused: " + re.sub(r"\b\d+(\.\d+)?\b", "N", str(err))[:150]
    try:
        Simulator(scene)
    except ValueError as err:
        return f"FAILED: Simulator refused a validated scene: {err}"
    return "simulates"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--medrad", default=os.environ.get("NEEDLE_MEDRAD"))
    parser.add_argument("--step", type=int, default=1, help="every N-th slice (default 1)")
    parser.add_argument("--axes", default="xyz", help="slice axes, of x, y, z (default all)")
    args = parser.parse_args()
    if not args.medrad or not Path(args.medrad, "Liver").is_dir():
        print("skipped: no --medrad DATA_DIR or NEEDLE_MEDRAD (a Med-RAD checkout's Data folder)")
        return 0
    counts: collections.Counter[str] = collections.Counter()
    failures = []
    t0 = time.perf_counter()
    for case in CASES:
        folder = Path(args.medrad, case[0])
        if not folder.is_dir():
            print(f"skipped {case[0]}: not found")
            continue
        for name, *rest in slices(folder, *case[1:], args.step, args.axes):
            kind = outcome(*rest)
            counts[kind] += 1
            if kind.startswith("FAILED"):
                failures.append(f"{name}: {kind}")
                print(failures[-1], flush=True)
    total = sum(counts.values())
    print(f"{total} slices in {time.perf_counter() - t0:.0f} s")
    for kind, n in counts.most_common():
        print(f"{n:5d}  {kind}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
