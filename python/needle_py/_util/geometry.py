"""Small numpy predicates on 2D polygons, used by the scene validator and the target margin.

A polygon is an array ``(n, 2)`` of vertices listed once each (no repeated closing vertex), in either
orientation; edge ``i`` joins vertex ``i`` to vertex ``(i + 1) % n``. Segments are given as two arrays of
end points, ``(m, 2)`` each. Predicates that decide "touching" use a tolerance relative to the size of the
input, so that a vertex placed on an edge in decimal TOML counts as on it.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Relative tolerance for "on the line" decisions, as a fraction of the input's extent.
REL_TOL = 1e-9


def edges(polygon: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Start and end points of the polygon's edges.

    Parameters
    ----------
    polygon : (n, 2)

    Returns
    -------
    start, end : (n, 2) each; edge ``i`` runs from ``start[i]`` to ``end[i]``.
    """
    return polygon, np.roll(polygon, -1, axis=0)


def extent(*arrays: FloatArray) -> float:
    """Diagonal of the bounding box of all given points ``(k, 2)``; 1 if they are all one point."""
    pts = np.concatenate([np.reshape(a, (-1, 2)) for a in arrays])
    diag = float(np.hypot(*(pts.max(axis=0) - pts.min(axis=0))))
    return diag if diag > 0 else 1.0


def signed_area(polygon: FloatArray) -> float:
    """Shoelace area of ``polygon (n, 2)``: positive when the vertices run counter-clockwise."""
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def centroid(polygon: FloatArray) -> FloatArray:
    """Area centroid ``(2,)`` of a simple polygon ``(n, 2)`` of non-zero area."""
    # Shift to the first vertex first: the shoelace sums cancel badly far from the origin.
    p = polygon - polygon[0]
    q = np.roll(p, -1, axis=0)
    cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    area = 0.5 * cross.sum()
    return polygon[0] + ((p + q) * cross[:, None]).sum(axis=0) / (6.0 * area)


def max_distance_from_line(points: FloatArray) -> float:
    """Largest distance of ``points (k, 2)`` from their best-fitting line; 0 when they are collinear."""
    centered = points - points.mean(axis=0)
    normal = np.linalg.svd(centered, full_matrices=False)[2][-1]
    return float(np.abs(centered @ normal).max())


def _orientation_sign(a: FloatArray, b: FloatArray, c: FloatArray, tol: float) -> NDArray[np.int8]:
    """Sign of cross(b - a, c - a), with |value| <= tol * |b - a| counted as 0 (c on the line ab)."""
    ab = b - a
    cross = ab[..., 0] * (c - a)[..., 1] - ab[..., 1] * (c - a)[..., 0]
    return np.where(np.abs(cross) <= tol * np.hypot(ab[..., 0], ab[..., 1]), 0, np.sign(cross)).astype(
        np.int8
    )


def segments_intersect(
    a0: FloatArray, a1: FloatArray, b0: FloatArray, b1: FloatArray, *, proper: bool = False
) -> NDArray[np.bool_]:
    """Pairwise intersection of segments ``a0[i]a1[i]`` with ``b0[j]b1[j]``.

    Parameters
    ----------
    a0, a1 : (m, 2)
    b0, b1 : (k, 2)
    proper : bool
        If True, only crossings at a single point interior to both segments count; touching end points
        and collinear overlaps do not. If False (default) the segments are closed: any common point counts.

    Returns
    -------
    (m, k) bool
    """
    tol = REL_TOL * extent(a0, a1, b0, b1)
    return _segments_meet(a0[:, None, :], a1[:, None, :], b0[None, :, :], b1[None, :, :], tol, proper)


def _segments_meet(
    A0: FloatArray, A1: FloatArray, B0: FloatArray, B1: FloatArray, tol: float, proper: bool
) -> NDArray[np.bool_]:
    """:func:`segments_intersect` on segments that broadcast against each other, at tolerance ``tol``."""
    d1 = _orientation_sign(B0, B1, A0, tol)
    d2 = _orientation_sign(B0, B1, A1, tol)
    d3 = _orientation_sign(A0, A1, B0, tol)
    d4 = _orientation_sign(A0, A1, B1, tol)
    if proper:
        return (d1 * d2 < 0) & (d3 * d4 < 0)
    # Not collinear: the closed segments meet iff each one's end points are not strictly on one side of
    # the other's line. Collinear: they meet iff their projections on the common line overlap.
    general = (d1 * d2 <= 0) & (d3 * d4 <= 0)
    collinear = (d1 == 0) & (d2 == 0) & (d3 == 0) & (d4 == 0)
    direction = A1 - A0
    length2 = np.maximum(np.sum(direction * direction, axis=-1), np.finfo(float).tiny)
    t0 = np.sum((B0 - A0) * direction, axis=-1) / length2
    t1 = np.sum((B1 - A0) * direction, axis=-1) / length2
    slack = tol / np.sqrt(length2)
    overlap = (np.maximum(t0, t1) >= -slack) & (np.minimum(t0, t1) <= 1 + slack)
    return np.where(collinear, overlap, general)


#: Candidate edge pairs :func:`self_intersection` tests at once: its memory is O(this), not O(n²).
PAIR_CHUNK = 1 << 20


def _box_overlapping_pairs(
    start: FloatArray, end: FloatArray, slack: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Pairs (i, j), i < j, of edges whose bounding boxes, grown by ``slack``, overlap: a sweep over x
    (edges sorted by their left end, each paired with those starting before its right end), then a y
    test, in chunks of :data:`PAIR_CHUNK` pairs. A simple polygon's edges overlap few others, so
    this is about O(n log n) in time and O(n) in memory."""
    lo = np.minimum(start, end) - slack
    hi = np.maximum(start, end) + slack
    order = np.argsort(lo[:, 0], kind="stable")
    n = len(order)
    stop = np.searchsorted(lo[order, 0], hi[order, 0], side="right")
    counts = np.maximum(stop - np.arange(n) - 1, 0)
    ends = np.cumsum(counts)
    found_i, found_j = [], []
    first = 0
    while first < n:
        last = int(np.searchsorted(ends, ends[first] - counts[first] + PAIR_CHUNK, side="right"))
        last = max(last, first + 1)
        p = np.repeat(np.arange(first, last), counts[first:last])
        offsets = np.arange(len(p)) - np.repeat(
            ends[first:last] - counts[first:last] - (ends[first] - counts[first]), counts[first:last]
        )
        q = p + 1 + offsets
        i, j = order[p], order[q]
        keep = (lo[i, 1] <= hi[j, 1]) & (lo[j, 1] <= hi[i, 1])
        found_i.append(np.minimum(i, j)[keep])
        found_j.append(np.maximum(i, j)[keep])
        first = last
    if not found_i:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(found_i).astype(np.int64), np.concatenate(found_j).astype(np.int64)


def exact_grid(bound: float) -> float:
    """The power of two, mm, that gives coordinates up to ``bound`` mm 20 significant bits: on that
    grid the core's segment test (sums of 4 products of coordinate differences) is exact, so edges
    on one line are seen as collinear, not as crossing through rounding (:func:`_core_false_meets`)."""
    return 2.0 ** (math.ceil(math.log2(max(bound, 1e-300))) - 20)


def _core_false_meets(start: FloatArray, end: FloatArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Non-adjacent edge pairs ``(i, j)``, ``i < j``, on one slanted line but apart, that the core's
    polygon check (parry's ``segments_intersection2d``, exact, in ``check_simple_polygon``) reports as
    meeting: for such a pair its denominator is rounding noise but not zero, so s and t are noise and
    may fall in [0, 1]. Its arithmetic is repeated here term for term, on the pairs of slanted edges
    whose lines agree to 1e-9 (bucketed by angle and offset); axis-parallel lines give an exact zero
    denominator, which the core handles exactly."""
    n = len(start)
    d = end - start
    idx = np.flatnonzero((d[:, 0] != 0) & (d[:, 1] != 0))
    none = np.zeros(0, dtype=np.int64)
    if len(idx) < 2:
        return none, none
    u = d[idx] / np.hypot(d[idx, 0], d[idx, 1])[:, None]
    u[u[:, 0] < 0] *= -1
    angle = np.arctan2(u[:, 1], u[:, 0])
    offset = u[:, 0] * start[idx, 1] - u[:, 1] * start[idx, 0]
    keys = np.c_[np.floor(angle / 1e-9), np.floor(offset / (1e-9 * extent(start, end)))].astype(np.int64)
    buckets: dict[tuple[int, int], list[int]] = {}
    for k, key in zip(idx.tolist(), map(tuple, keys.tolist()), strict=True):
        buckets.setdefault(key, []).append(k)
    found: set[tuple[int, int]] = set()
    for (qa, qo), members in buckets.items():
        near = [
            m
            for da, do in ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1))
            for m in buckets.get((qa + da, qo + do), [])
        ]
        found.update((min(p, q), max(p, q)) for p in members for q in near if p != q)
    if not found:
        return none, none
    i, j = np.array(sorted(found), dtype=np.int64).T
    keep = (j - i >= 2) & ~((i == 0) & (j == n - 1))
    i, j = i[keep], j[keep]
    a, b, c, e = start[i], end[i], start[j], end[j]
    denom = a[:, 0] * (e[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - e[:, 1]) + e[:, 0] * (b[:, 1] - a[:, 1])
    denom = denom + c[:, 0] * (a[:, 1] - b[:, 1])
    general = np.abs(denom) > np.finfo(float).eps  # the core's ulps_eq!(denom, 0.0) is the parallel case
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (
            a[:, 0] * (e[:, 1] - c[:, 1]) + c[:, 0] * (a[:, 1] - e[:, 1]) + e[:, 0] * (c[:, 1] - a[:, 1])
        ) / denom
        t = (
            -(a[:, 0] * (c[:, 1] - b[:, 1]) + b[:, 0] * (a[:, 1] - c[:, 1]) + c[:, 0] * (b[:, 1] - a[:, 1]))
            / denom
        )
    meet = general & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    return i[meet], j[meet]


def self_intersection(polygon: FloatArray) -> tuple[int, int] | None:
    """First pair of edges ``(i, j)``, ``i < j``, that make ``polygon (n, 2)`` non-simple, or None.

    Non-adjacent edges must not share any point; adjacent edges must not overlap (fold back on each
    other). Coincident consecutive vertices are not detected here. Only edges whose bounding boxes
    overlap are tested (:func:`_box_overlapping_pairs`), so memory stays O(n). Pairs the core would
    also refuse are reported (:func:`_core_false_meets`): what this accepts, the simulator meshes.
    """
    n = len(polygon)
    start, end = edges(polygon)
    tol = REL_TOL * extent(start, end)
    i, j = _box_overlapping_pairs(start, end, 2 * tol)
    candidate = (j - i >= 2) & ~((i == 0) & (j == n - 1))
    i, j = i[candidate], j[candidate]
    hits = np.zeros(len(i), dtype=bool)
    for k in range(0, len(i), PAIR_CHUNK):
        sl = slice(k, k + PAIR_CHUNK)
        hits[sl] = _segments_meet(start[i[sl]], end[i[sl]], start[j[sl]], end[j[sl]], tol, False)
    ci, cj = _core_false_meets(start, end)
    i, j = np.concatenate([i[hits], ci]), np.concatenate([j[hits], cj])
    if len(i):
        bad = np.lexsort((j, i))[0]
        return int(i[bad]), int(j[bad])
    # Adjacent edges meet at their shared vertex only, unless they are collinear and turn back.
    d = end - start
    d_next = np.roll(d, -1, axis=0)
    cross = d[:, 0] * d_next[:, 1] - d[:, 1] * d_next[:, 0]
    dot = np.sum(d * d_next, axis=1)
    norms = np.hypot(d[:, 0], d[:, 1]) * np.hypot(d_next[:, 0], d_next[:, 1])
    folds = np.flatnonzero((np.abs(cross) <= REL_TOL * norms) & (dot < 0))
    if folds.size:
        k = int(folds[0])
        return tuple(sorted((k, (k + 1) % n)))  # type: ignore[return-value]
    return None


def points_in_polygon(points: FloatArray, polygon: FloatArray) -> NDArray[np.bool_]:
    """Even-odd point-in-polygon test.

    Parameters
    ----------
    points : (k, 2)
    polygon : (n, 2)

    Returns
    -------
    (k,) bool
        True inside. Points on the boundary may go either way: combine with :func:`distance_to_boundary`
        where it matters.
    """
    return points_inside_edges(points, *edges(polygon))


def points_inside_edges(points: FloatArray, start: FloatArray, end: FloatArray) -> NDArray[np.bool_]:
    """:func:`points_in_polygon` with the polygon given by its :func:`edges`, for callers that test
    the same polygon many times (the planner's rejection sampling)."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0, x1, y1 = start[:, 0], start[:, 1], end[:, 0], end[:, 1]
    straddles = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.logical_xor.reduce(straddles & (x < x_cross), axis=1)


def distance_to_boundary(points: FloatArray, polygon: FloatArray) -> FloatArray:
    """Distance ``(k,)`` from each of ``points (k, 2)`` to the nearest edge of ``polygon (n, 2)``."""
    start, end = edges(polygon)
    d = end - start
    rel = points[:, None, :] - start[None, :, :]
    t = np.clip(np.sum(rel * d, axis=-1) / np.maximum(np.sum(d * d, axis=-1), np.finfo(float).tiny), 0.0, 1.0)
    gap = rel - t[..., None] * d
    return np.sqrt(np.sum(gap * gap, axis=-1)).min(axis=1)


def polygons_intersect(p: FloatArray, q: FloatArray) -> bool:
    """True if the closed regions of simple polygons ``p (n, 2)`` and ``q (m, 2)`` share any point."""
    if segments_intersect(*edges(p), *edges(q)).any():
        return True
    # Boundaries disjoint: the regions meet only if one contains the other.
    return bool(points_in_polygon(p[:1], q)[0] or points_in_polygon(q[:1], p)[0])


def polygon_strictly_inside(inner: FloatArray, outer: FloatArray) -> str | None:
    """Why simple polygon ``inner (n, 2)`` is not in the open region of ``outer (m, 2)``; None if it is."""
    tol = REL_TOL * extent(outer)
    inside = points_in_polygon(inner, outer) & (distance_to_boundary(inner, outer) > tol)
    if not inside.all():
        k = int(np.flatnonzero(~inside)[0])
        return f"vertex {k} ({inner[k, 0]:g}, {inner[k, 1]:g}) is not strictly inside"
    crossing = segments_intersect(*edges(inner), *edges(outer)).any(axis=1)
    if crossing.any():
        return f"edge {int(np.flatnonzero(crossing)[0])} touches or crosses the boundary"
    return None


def signed_distance_inside(points: FloatArray, polygon: FloatArray) -> FloatArray:
    """Signed distance ``(k,)`` of ``points (k, 2)`` to the boundary of ``polygon (n, 2)``: positive
    inside, negative outside, 0 on the boundary."""
    d = distance_to_boundary(points, polygon)
    return np.where(points_in_polygon(points, polygon), d, -d)


def pole_of_inaccessibility(polygon: FloatArray, tolerance: float | None = None) -> FloatArray:
    """The point ``(2,)`` inside ``polygon (n, 2)`` farthest from its boundary, to within ``tolerance``
    (default ``1e-3`` of the polygon's extent, a few µm on a target; a finer one only multiplies the cells
    along a ridge of equal depth): the cell-subdivision search of Mapbox's polylabel
    (Agafonkin 2016). A square cell of half-size h centred at c holds no point deeper than
    d(c) + h√2, so cells that cannot beat the best found by more than the tolerance are dropped."""
    lo, hi = polygon.min(axis=0), polygon.max(axis=0)
    tol = 1e-3 * extent(polygon) if tolerance is None else tolerance
    if not tol > 0:
        raise ValueError(f"tolerance: must be > 0, got {tolerance!r}")
    half = 0.5 * float(np.min(hi - lo))

    def depth(points: FloatArray) -> FloatArray:
        return signed_distance_inside(points, polygon)

    xs = np.arange(lo[0] + half, hi[0] + half, 2 * half)
    ys = np.arange(lo[1] + half, hi[1] + half, 2 * half)
    centres = np.array([(x, y) for x in xs for y in ys])
    start = np.vstack((centroid(polygon), 0.5 * (lo + hi)))
    d_start = depth(start)
    best, best_depth = start[int(np.argmax(d_start))], float(d_start.max())
    heap: list[tuple[float, float, float, float, float]] = []  # (-bound, depth, x, y, half-size)

    def push(cells: FloatArray, h: float) -> None:
        for (x, y), d in zip(cells, depth(cells), strict=True):
            heapq.heappush(heap, (-(d + h * np.sqrt(2.0)), float(d), float(x), float(y), h))

    push(centres, half)
    while heap:
        neg_bound, d, x, y, h = heapq.heappop(heap)
        if d > best_depth:
            best, best_depth = np.array([x, y]), d
        if -neg_bound - best_depth <= tol:
            break  # the heap is ordered by bound: no cell left can beat the best by more than tol
        h /= 2
        push(np.array([(x - h, y - h), (x + h, y - h), (x - h, y + h), (x + h, y + h)]), h)
    return np.asarray(best, dtype=np.float64)


# --- triangles in 3-D ----------------------------------------------------------------------------------


def closest_points_on_triangles(p: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """The point of each triangle (a_i, b_i, c_i) (m, 3 each) nearest to p (3,), or to p_i (m, 3), (m, 3).

    Ericson, *Real-Time Collision Detection* (2005) §5.1.5: the Voronoi region of p among the
    triangle's vertices, edges and face decides the feature; vectorised over the triangles.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        # Edges (the order below gives vertices precedence over edges, as the regions nest).
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        on = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out[on] = (a + ab * t_ab[:, None])[on]
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        on = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out[on] = (a + ac * t_ac[:, None])[on]
        t_bc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
        on = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out[on] = (b + (c - b) * t_bc[:, None])[on]
    on = (d1 <= 0) & (d2 <= 0)
    out[on] = a[on]
    on = (d3 >= 0) & (d4 <= d3)
    out[on] = b[on]
    on = (d6 >= 0) & (d5 <= d6)
    out[on] = c[on]
    return out


def closest_pairs_segment_triangles(
    p: FloatArray, q: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The closest pair between the segment [p, q] (3,) each and each triangle (a_i, b_i, c_i)
    (m, 3 each): the points x_i on the segment and y_i on the triangle, (m, 3) each, and x_i's
    fraction along the segment (m,).

    Without an intersection the pair is an end of the segment against the triangle or a point of
    the segment against one of its edges (a segment parallel to the face attains its distance at an
    end too), so the nearest of those five candidates; where the segment crosses the triangle both
    points are the crossing (distance 0). Ericson, *Real-Time Collision Detection* (2005) §5.1.5,
    §5.1.9, and Möller–Trumbore for the crossing; vectorised over the triangles.
    """
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    m = len(a)
    d1 = q - p
    seg_len2 = float(d1 @ d1)
    cands_x, cands_y, cands_s = [], [], []
    for end, s_end in ((p, 0.0), (q, 1.0)):
        cands_y.append(closest_points_on_triangles(end, a, b, c))
        cands_x.append(np.broadcast_to(end, (m, 3)))
        cands_s.append(np.full(m, s_end))
    for e0, e1 in ((a, b), (b, c), (c, a)):
        d2 = e1 - e0
        r = p - e0
        e = np.einsum("ij,ij->i", d2, d2)
        f = np.einsum("ij,ij->i", d2, r)
        with np.errstate(divide="ignore", invalid="ignore"):
            if seg_len2 <= 1e-300:
                s = np.zeros(m)
                t = np.clip(np.where(e > 0, f / e, 0.0), 0.0, 1.0)
            else:
                cc = r @ d1
                bb = d2 @ d1
                denom = seg_len2 * e - bb * bb
                s = np.clip(np.where(denom > 0, (bb * f - cc * e) / denom, 0.0), 0.0, 1.0)
                t = np.where(e > 0, (bb * s + f) / e, 0.0)
                low, high = t < 0.0, t > 1.0
                s = np.where(low, np.clip(-cc / seg_len2, 0.0, 1.0), s)
                s = np.where(high, np.clip((bb - cc) / seg_len2, 0.0, 1.0), s)
                t = np.clip(t, 0.0, 1.0)
        cands_x.append(p + np.outer(s, d1))
        cands_y.append(e0 + d2 * t[:, None])
        cands_s.append(s)
    xs, ys, ss = np.stack(cands_x), np.stack(cands_y), np.stack(cands_s)
    best = np.argmin(((xs - ys) ** 2).sum(axis=2), axis=0)
    rows = np.arange(m)
    x, y, frac = xs[best, rows], ys[best, rows], ss[best, rows]
    # The segment through the triangle (Möller–Trumbore): the crossing is the pair, at distance 0.
    ab, ac = b - a, c - a
    h = np.cross(d1, ac)
    det = np.einsum("ij,ij->i", ab, h)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(det != 0.0, 1.0 / det, 0.0)
        tv = p - a
        u = inv * np.einsum("ij,ij->i", tv, h)
        qv = np.cross(tv, ab)
        v = inv * (qv @ d1)
        w = inv * np.einsum("ij,ij->i", ac, qv)
    cross = (det != 0.0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (w >= 0) & (w <= 1)
    if cross.any():
        hit = p + np.outer(w[cross], d1)
        x[cross], y[cross], frac[cross] = hit, hit, w[cross]
    return x, y, frac


def boundary_faces(tetrahedra: NDArray[np.int64], nodes: FloatArray) -> NDArray[np.int64]:
    """The faces of a tetrahedral mesh that belong to one tetrahedron only, (f, 3), each ordered
    counter-clockwise seen from outside (its normal points away from the tetrahedron's fourth node)."""
    tets = np.asarray(tetrahedra, dtype=np.int64)
    local = np.array([[1, 2, 3, 0], [0, 3, 2, 1], [0, 1, 3, 2], [0, 2, 1, 3]])
    faces = tets[:, local].reshape(-1, 4)  # (a, b, c, opposite)
    key = np.sort(faces[:, :3], axis=1)
    _, index, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    once = faces[index[counts == 1]]
    p = np.asarray(nodes, dtype=np.float64)
    a, b, c, d = (p[once[:, k]] for k in range(4))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) > 0
    tri = once[:, :3].copy()
    tri[inward] = tri[inward][:, [0, 2, 1]]
    return tri


class TriangleSurface:
    """A triangle surface's corners, for the distance of points to it (:meth:`distance`).

    Parameters
    ----------
    vertices : (n, 3)
    triangles : (m, 3)
        Vertex indices, m >= 1.
    """

    def __init__(self, vertices: FloatArray, triangles: NDArray[np.int64]) -> None:
        from scipy.spatial import cKDTree

        v = np.asarray(vertices, dtype=np.float64)
        t = np.asarray(triangles, dtype=np.int64)
        if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
            raise ValueError(f"triangles: expected (m, 3) with m >= 1, got shape {t.shape}")
        self.a, self.b, self.c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
        centre = (self.a + self.b + self.c) / 3.0
        self.reach = float(
            np.sqrt(max(((q - centre) ** 2).sum(axis=1).max() for q in (self.a, self.b, self.c)))
        )
        self.tree = cKDTree(centre)

    def distance(self, points: FloatArray) -> FloatArray:
        """Distance ``(k,)`` from each of ``points (k, 3)`` to the nearest point of the surface, mm.

        Exact: a triangle's centroid lies on it, so the nearest centroid's distance d₀ bounds the
        answer, and only triangles whose centroid is within d₀ plus the largest centroid-to-corner
        distance can be nearer; of those :func:`closest_points_on_triangles` finds the nearest."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        bound, _ = self.tree.query(p)
        near = self.tree.query_ball_point(p, bound + self.reach)
        counts = np.array([len(n) for n in near])
        tri = np.concatenate(near).astype(np.int64)
        q = np.repeat(p, counts, axis=0)  # every (point, nearby triangle) pair in one batch
        gap = closest_points_on_triangles(q, self.a[tri], self.b[tri], self.c[tri]) - q
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        return np.asarray(np.sqrt(np.minimum.reduceat((gap * gap).sum(axis=1), starts)), dtype=np.float64)
