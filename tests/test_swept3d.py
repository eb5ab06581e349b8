"""The 3-D estimator's obstacle geometry (model §7, §14, issue 29): the swept collision rule (the
closest pair of a segment and triangles, a cut that passes an obstacle between the points the points
rule checks) and the start's exact mass inside a branching obstacle beside the entry."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtr

from needle_py._util.geometry import closest_pairs_segment_triangles, closest_points_on_triangles
from needle_py.estimation.constraints3 import NeedleConstraints3
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator3


def test_closest_pairs_of_a_segment_and_triangles_match_dense_sampling() -> None:
    """Against 2,001 points along each segment, each with its nearest triangle point: the pair is on
    the segment at its stated fraction, never farther than the samples' best, and nearer by at most
    the sampling's bound (the distance is 1-Lipschitz along the segment: half a spacing). A segment
    through a triangle gives distance 0 at the crossing. Fault: the edge candidates left out."""
    rng = np.random.default_rng(0)
    a, b, c = (rng.normal(size=(300, 3)) for _ in range(3))
    steps = np.linspace(0.0, 1.0, 2001)
    for _ in range(12):
        p, q = 1.5 * rng.normal(size=3), 1.5 * rng.normal(size=3)
        x, y, s = closest_pairs_segment_triangles(p, q, a, b, c)
        np.testing.assert_allclose(x, p + np.outer(s, q - p), atol=1e-12)
        exact = np.linalg.norm(x - y, axis=1)
        brute = np.full(len(a), np.inf)
        for t in steps:
            point = p + t * (q - p)
            brute = np.minimum(
                brute, np.linalg.norm(closest_points_on_triangles(point, a, b, c) - point, axis=1)
            )
        assert np.all(exact <= brute + 1e-12)
        assert np.all(brute - exact <= 0.5 * np.linalg.norm(q - p) / (len(steps) - 1) + 1e-12)
    tri = np.array([[0.0, 0.0, 0.0]]), np.array([[2.0, 0.0, 0.0]]), np.array([[0.0, 2.0, 0.0]])
    x, y, s = closest_pairs_segment_triangles(np.array([0.5, 0.5, -1.0]), np.array([0.5, 0.5, 3.0]), *tri)
    np.testing.assert_allclose(x, [[0.5, 0.5, 0.0]], atol=1e-15)
    np.testing.assert_allclose(y, x)
    np.testing.assert_allclose(s, [0.25])


def _box_surface(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A box's corners (8, 3) and outward triangles (12, 3)."""
    corners = np.array(
        [[(lo, hi)[i & 1][0], (lo, hi)[i >> 1 & 1][1], (lo, hi)[i >> 2 & 1][2]] for i in range(8)]
    )
    faces = [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4]]
    faces += [[2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]
    return corners, np.array(faces)


def _scene_with(tmp_path, boxes: list[tuple[np.ndarray, np.ndarray]]) -> Simulator3:
    """block3d (rigid) with one obstacle: the boxes as one surface."""
    meshio = pytest.importorskip("meshio")
    parts = [_box_surface(lo, hi) for lo, hi in boxes]
    vertices = np.vstack([v for v, _ in parts])
    faces = np.vstack([f + 8 * k for k, (_, f) in enumerate(parts)])
    meshio.write(tmp_path / "obstacle.obj", meshio.Mesh(vertices, [("triangle", faces)]))
    d = Scene3.builtin("block3d").to_dict()
    d["obstacles"] = [{"name": "obstacle", "surface": str(tmp_path / "obstacle.obj")}]
    return Simulator3(Scene3.from_dict(d), rigid=True)


def _hits_box(start: np.ndarray, end: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Whether each segment (start_i, end_i) meets the box [lo, hi]: the slab test, exact."""
    d = end - start
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - start) / d, (hi - start) / d
    near, far = np.minimum(t0, t1), np.maximum(t0, t1)
    # An axis the segment does not move along: inside its slab or never.
    still = d == 0
    inside = (start >= lo) & (start <= hi)
    near = np.where(still, np.where(inside, -np.inf, np.inf), near)
    far = np.where(still, np.where(inside, np.inf, -np.inf), far)
    enter, leave = np.maximum(near.max(axis=1), 0.0), np.minimum(far.min(axis=1), 1.0)
    return enter <= leave


@pytest.mark.parametrize("sweep", [True, False])
def test_a_cut_that_passes_an_obstacle_between_the_checked_points(tmp_path, sweep) -> None:
    """The stage's cut runs 1 mm below a box whose x-extent lies between two of the points the points
    rule checks (2.2 mm from either), the tip's deviation N(0, I) mm the same all along the cut. The
    swept rule's stage factor is the rate of shifted cuts (from a quarter of the way) that miss the
    box, on 100,000 draws (standard error 0.0012: a 0.006 error fails); the points rule's is 14 points
    above it. Fault: the sweep switched off (the points rule where the sweep is asked)."""
    lo, hi = np.array([12.0, 31.0, 15.0]), np.array([18.0, 40.0, 45.0])
    sim = _scene_with(tmp_path, [(lo, hi)])
    path = np.zeros((2, 7))
    path[:, :3] = [[0.0, 30.0, 30.0], [40.0, 30.0, 30.0]]
    cov = np.zeros((7, 7))
    cov[:3, :3] = np.eye(3)
    cov[3:, 3:] = 1e-4 * np.eye(4)
    rows = NeedleConstraints3(sim, path, points_per_segment=4, sweep=sweep)(1, np.zeros(7), cov)
    assert rows is not None
    a, b = rows
    factor = float(np.prod(ndtr(b / np.sqrt(np.einsum("ij,jk,ik->i", a[:, :3], cov[:3, :3], a[:, :3])))))
    w = np.random.default_rng(1).standard_normal((100_000, 3))
    cut_from = path[0, :3] + 0.25 * (path[1, :3] - path[0, :3])
    free = 1.0 - _hits_box(cut_from + w, path[1, :3] + w, lo, hi).mean()
    if sweep:
        assert abs(factor - free) < 0.006, (factor, free)
    else:
        assert factor - free > 0.1, (factor, free)


def test_the_start_beside_a_branching_obstacle_counts_its_mass_inside(tmp_path) -> None:
    """Two slabs 0.2 mm either side of the entry, one obstacle (a branching surface, as a lung's
    bronchial tree beside its start), the start's spread 0.3 mm per axis: the stage-0 factor is the
    share of starts outside both, 0.495 on 200,000 draws (standard error 0.0011), to the quasi-Monte
    Carlo rule's error (0.01 allowed). Fault: the tangent half-space alone, which sees one slab: 0.748."""
    sim = _scene_with(
        tmp_path,
        [(np.array([-5.0, 30.2, 20.0]), np.array([5.0, 35.0, 40.0])),
         (np.array([-5.0, 25.0, 20.0]), np.array([5.0, 29.8, 40.0]))],
    )  # fmt: skip
    path = np.zeros((2, 7))
    path[:, :3] = [[0.0, 30.0, 30.0], [4.0, 30.0, 30.0]]
    cov = np.zeros((7, 7))
    cov[:3, :3] = 0.09 * np.eye(3)
    cov[3:, 3:] = 1e-4 * np.eye(4)
    rows = NeedleConstraints3(sim, path)(0, np.zeros(7), cov)
    assert rows is not None
    a, b = rows
    assert len(b) == 1
    factor = float(ndtr(b[0] / np.sqrt(a[0, :3] @ cov[:3, :3] @ a[0, :3])))
    starts = path[0, :3] + 0.3 * np.random.default_rng(2).standard_normal((200_000, 3))
    outside = 1.0 - float(sim.regions_at(starts)[1][:, 0].mean())
    assert abs(outside - 0.495) < 0.01  # 1 - 2 (1 - Φ(0.2 / 0.3)): the slabs' own mass
    assert abs(factor - outside) < 0.01, (factor, outside)
