"""Anatomy in: scenes from a segmentation (a 2-D label image or a slice of a NIfTI label volume) and
tissue meshes from files (gmsh, VTK, ... through meshio).

Entry points: :func:`outlines_from_labels` (the polygons of a label image; ``Scene.from_labels`` makes
the scene of them), :func:`load_label_slice`, :func:`read_mesh` (``Scene.from_mesh`` makes the scene of
its groups) and :func:`orient_triangles`. This module comes before :mod:`needle_py.tissue.scene` in the
import order and knows nothing of scenes: it gives polygons and meshes.

Image coordinates. A label image ``labels (nx, ny)`` has pixel ``[i, j]`` centred at the scene point
``origin + (i * spacing[0], j * spacing[1])`` mm: array axis 0 is scene x, axis 1 is scene y (the
convention of NIfTI voxel indices; show the image with ``imshow(labels.T, origin="lower")``).

Outlines. Each region is traced by marching squares (scikit-image ``find_contours``) on its binary
mask padded with one pixel of background, so that a region at the image border still has a closed
outline; foreground is 4-connected and background 8-connected (``fully_connected="low"``), and
connected components are counted the same way. The tissue's outline is traced at the pixel edges
(level 1/2). Obstacles and the target are traced 1/8 pixel inside their pixel edges (level
:data:`INNER_LEVEL`): two labels that share a border then get outlines 1/4 pixel apart, and a label on
the tissue's edge lies 1/8 pixel inside it, as the scene validator requires (obstacles strictly inside
the tissue, disjoint from each other and from the target). Outlines are simplified by Douglas–Peucker
(``approximate_polygon``) in mm, so that anisotropic pixels are simplified by true distance; where
simplified outlines cross each other or themselves, the tolerance of those outlines is halved until
they do not (the traced outlines themselves never cross).

Regions. The tissue is the largest connected component of the union of the tissue, obstacle and target
labels, its holes filled: the scene's tissue is one polygon. A hole in it (pixels of no named label,
enclosed by the tissue) becomes an obstacle named ``hole-1``, ``hole-2``, ... (largest first): the
needle cannot pass through where there is no tissue. Obstacle labels may have several components,
named ``name``, or ``name-1``, ``name-2``, ... when there are several (largest first); an obstacle's own
holes are filled (the needle could not reach them). The target label must be one region. Regions with an
area (pixel count x pixel area) below ``min_area`` are dropped with a warning naming the label and the
area, as are components outside the tissue.
"""

from __future__ import annotations

import contextlib
import io
import math
import mmap
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

import needle_py._core as _core

from .._util import geometry as geo
from .._util.arrays import integer
from .._util.extras import require
from .._util.sealed import Sealed

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Marching-squares level of obstacle and target outlines on their 0/1 masks: 1/8 pixel inside the
#: pixel edge (level 1/2), so that outlines of labels sharing a border stay apart.
INNER_LEVEL = 0.625
#: Largest |coordinate| of a mesh file's points, mm: the core's limit on polygon coordinates
#: (``MAX_COORDINATE`` in rust/needle-core/src/mesh.rs).
MAX_COORDINATE = 1e6
#: Largest label image (a 2-D array or a NIfTI slice), in pixels: 2048 x 2048. Tracing is about
#: 10 s per million pixels; a larger image is refused from its shape (a NIfTI's from its header).
MAX_LABEL_PIXELS = 2048 * 2048
#: Halvings of the simplification tolerance tried before an outline is used as traced.
_MAX_HALVINGS = 12
#: Largest mesh file read, bytes: meshio parses a whole file before anything can be counted, and a
#: file of the core's limits (``_core.MAX_NODES`` points, ``_core.MAX_TETRAHEDRA`` cells) in ASCII
#: gmsh is under 100 MB.
MAX_MESH_FILE_BYTES = 256 * 2**20
#: Largest number of cells a mesh file may declare (every type counted: tetrahedra or triangles and
#: the boundary triangles, lines and vertices written with them), checked from its header.
MAX_MESH_FILE_CELLS = 2 * _core.MAX_TETRAHEDRA


def _require(module: str) -> Any:
    return require(module, "anatomy", "anatomy input")


# --- label images ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelSlice(Sealed):
    """One 2-D slice of a label volume, placed in the scene plane.

    Attributes
    ----------
    labels : (nx, ny) int64
        Label of each pixel; ``labels[i, j]`` is centred at ``origin + (i, j) * spacing``.
    spacing : (2,)
        Pixel size along scene x and y, mm.
    origin : (2,)
        Scene position of pixel ``[0, 0]``'s centre, mm: its world coordinates along :attr:`axes`.
    axes : (str, str)
        The world (NIfTI RAS+) axes that scene x and y run along, e.g. ``("x", "y")`` for an axial slice.
    axis, index : int
        The voxel axis sliced and the index along it, as given.
    """

    labels: IntArray
    spacing: FloatArray
    origin: FloatArray
    axes: tuple[str, str]
    axis: int
    index: int


_VOXEL_AXES = {"i": 0, "j": 1, "k": 2, "0": 0, "1": 1, "2": 2}


def _integral_labels(data: Any, name: str) -> IntArray:
    arr = np.asarray(data)
    if arr.size > MAX_LABEL_PIXELS:
        raise ValueError(
            f"{name}: {arr.size:,} pixels is above the limit of {MAX_LABEL_PIXELS:,} (MAX_LABEL_PIXELS)"
        )
    if arr.dtype == np.bool_:
        return arr.astype(np.int64)
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"{name}: expected integer labels, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all() or (arr != np.round(arr)).any():
            raise ValueError(f"{name}: expected integer labels, found non-integer values")
        if arr.size and np.abs(arr).max() > 2**53:
            raise ValueError(f"{name}: labels must be within ±2**53 (exact in floating point)")
    elif arr.dtype == np.uint64 and arr.size and int(arr.max()) > np.iinfo(np.int64).max:
        raise ValueError(f"{name}: labels must be below 2**63, found {int(arr.max())}")
    return arr.astype(np.int64)


def load_label_slice(path: str | Path, axis: int | str, index: int) -> LabelSlice:
    """A slice of a NIfTI label volume (``.nii``, ``.nii.gz``), with spacing and orientation from its
    header.

    The slice keeps the voxel axes it has; each is flipped if needed so that it runs along +x, +y or +z of
    the world (RAS+, the header's affine), and scene x is the one of lower world axis: an axial slice
    (through k of an LAS volume, say) gives scene x = world x (right), scene y = world y (anterior). The
    origin is the world position of the slice's first pixel along those axes, so scene coordinates are
    world coordinates. An oblique affine (voxel axes not along world axes) is followed to the nearest
    world axis, with a warning: scene coordinates are then distances along the voxel axes.

    Parameters
    ----------
    path : str or Path
    axis : int or str
        Voxel axis to slice: 0, 1, 2 (or "i", "j", "k").
    index : int
        Voxel index along ``axis``, 0-based, as in the file.

    Raises
    ------
    ValueError
        ``slice: ...`` for an axis or index out of range; ``path: ...`` for a file that is not a 3-D
        integer label volume.
    """
    nib = _require("nibabel")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"label volume not found: {path}")
    key = str(axis).lower()
    if key not in _VOXEL_AXES:
        raise ValueError(f"slice: axis must be 0, 1 or 2 (or i, j, k), got {axis!r}")
    ax = _VOXEL_AXES[key]
    try:
        img = nib.load(str(path))
    except Exception as err:
        raise ValueError(f"{path}: cannot read a NIfTI image ({err})") from None
    shape = tuple(int(n) for n in img.shape)  # from the header: nothing is read yet
    if len(shape) == 4 and shape[3] == 1:
        shape = shape[:3]
    if len(shape) != 3:
        raise ValueError(f"{path}: expected a 3-D label volume, got shape {img.shape}")
    integer("slice: index", index)
    if not 0 <= index < shape[ax]:
        raise ValueError(f"slice: index {index} out of range for axis {ax} (0..{shape[ax] - 1})")
    in_plane = [a for a in range(3) if a != ax]
    pixels = shape[in_plane[0]] * shape[in_plane[1]]
    if pixels > MAX_LABEL_PIXELS:
        raise ValueError(
            f"{path}: a slice of {shape[in_plane[0]]} x {shape[in_plane[1]]} voxels is above the limit of "
            f"{MAX_LABEL_PIXELS:,} pixels (MAX_LABEL_PIXELS)"
        )
    affine = np.asarray(img.affine, dtype=np.float64)
    if not np.all(np.isfinite(affine)):
        raise ValueError(f"{path}: the header's affine has NaN or infinity")
    columns = [affine[:3, a] for a in in_plane]
    world = _world_axes(columns, path)
    plane = _read_slice(img, ax, int(index), (shape[in_plane[0]], shape[in_plane[1]]), path)
    oblique = any(
        np.abs(np.delete(c, w)).max() > 1e-6 * np.linalg.norm(c) for c, w in zip(columns, world, strict=True)
    )
    if oblique:
        warnings.warn(
            f"{path}: the volume is oblique to the world axes; scene coordinates are distances "
            "along its voxel axes",
            stacklevel=2,
        )
    # First voxel of the slice after the flips, in voxel indices of the file.
    first = np.zeros(3)
    first[ax] = index
    for a, c, w in zip(in_plane, columns, world, strict=True):
        if c[w] < 0:
            plane = np.flip(plane, axis=in_plane.index(a))
            first[a] = shape[a] - 1
    spacing = np.array([np.linalg.norm(c) for c in columns])
    if world[0] > world[1]:
        plane, spacing, world = plane.T, spacing[::-1], world[::-1]
    position = affine[:3, :3] @ first + affine[:3, 3]
    return LabelSlice(
        labels=np.ascontiguousarray(plane),
        spacing=spacing,
        origin=position[world],
        axes=("xyz"[world[0]], "xyz"[world[1]]),
        axis=ax,
        index=int(index),
    )


def _read_slice(img: Any, ax: int, index: int, shape: tuple[int, int], path: Path) -> IntArray:
    """Slice ``index`` along voxel axis ``ax`` of a NIfTI image, (shape) integer labels: only the slice
    is read (nibabel's array proxy), never the whole volume; a truncated or corrupt file is a ValueError."""
    index_of: list[Any] = [slice(None)] * len(img.shape)
    index_of[ax] = index
    if len(img.shape) == 4:
        index_of[3] = 0
    try:
        data = np.asarray(img.dataobj[tuple(index_of)]).reshape(shape)
    except Exception as err:  # truncated .nii (OSError) or .nii.gz (EOFError), zlib errors
        raise ValueError(
            f"{path}: cannot read the voxel data, the file is truncated or corrupt ({err})"
        ) from None
    return _integral_labels(data, str(path))


def _world_axes(columns: list[FloatArray], path: Path) -> list[int]:
    """The world axes (0, 1, 2 for x, y, z) the slice's two voxel-axis columns of the affine run
    nearest to, different from each other: the pair with the largest summed |component| (a 45°
    rotation in the plane gives x and y, with the oblique warning). A column of zero length or two
    parallel ones (a singular affine) is a ValueError."""
    c0, c1 = columns
    n0, n1 = float(np.linalg.norm(c0)), float(np.linalg.norm(c1))
    if not (n0 > 0 and n1 > 0) or np.linalg.norm(np.cross(c0, c1)) <= 1e-9 * n0 * n1:
        raise ValueError(
            f"{path}: the header's affine is singular (the slice's voxel axes are zero or parallel)"
        )
    pairs = [(w0, w1) for w0 in range(3) for w1 in range(3) if w0 != w1]
    best = max(pairs, key=lambda w: (abs(c0[w[0]]) / n0 + abs(c1[w[1]]) / n1, -w[0], -w[1]))
    return [best[0], best[1]]


def _components(mask: NDArray[np.bool_]) -> list[NDArray[np.bool_]]:
    """4-connected components of ``mask``, largest first."""
    measure = _require("skimage.measure")
    lab, n = measure.label(mask, connectivity=1, return_num=True)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)[1:]
    return [lab == k + 1 for k in np.argsort(-sizes, kind="stable")]


def _holes(mask: NDArray[np.bool_]) -> list[NDArray[np.bool_]]:
    """The 8-connected background components of ``mask`` that do not reach the image border, largest
    first (background as marching squares with ``fully_connected="low"`` sees it)."""
    measure = _require("skimage.measure")
    lab = measure.label(np.pad(~mask, 1, constant_values=True), connectivity=2)
    border = lab[0, 0]
    lab = lab[1:-1, 1:-1]
    sizes = np.bincount(lab.ravel())
    found = [k for k in range(1, len(sizes)) if k != border and sizes[k]]
    return [lab == k for k in sorted(found, key=lambda k: -sizes[k])]


def _trace(
    mask: NDArray[np.bool_],
    level: float,
    spacing: FloatArray,
    origin: FloatArray,
    fully_connected: str = "low",
) -> FloatArray:
    """The outline ``(n, 2)`` of a connected mask without holes, counter-clockwise, in mm."""
    measure = _require("skimage.measure")
    padded = np.pad(mask.astype(np.float64), 1)
    contours = measure.find_contours(padded, level, fully_connected=fully_connected)
    if len(contours) != 1:  # a connected component with its holes filled has one outline
        raise RuntimeError(f"marching squares found {len(contours)} outlines of one region")
    ring = origin + (contours[0][:-1] - 1.0) * spacing  # the contour is closed: its last point repeats
    quantum = _quantum(origin, spacing, mask.shape)
    if quantum > 0:
        ring = np.round(ring / quantum) * quantum
    keep = np.hypot(*(ring - np.roll(ring, 1, axis=0)).T) > 0
    ring = ring[keep]
    return ring if geo.signed_area(ring) > 0 else ring[::-1].copy()


def _quantum(origin: FloatArray, spacing: FloatArray, shape: tuple[int, ...]) -> float:
    """The grid outline vertices are rounded to, mm (:func:`~needle_py._util.geometry.exact_grid` of
    the image's extent); 0 (no rounding) if that grid is not fine against the pixels."""
    far = float(np.abs(np.vstack([origin, origin + np.asarray(shape[:2]) * spacing])).max())
    quantum = geo.exact_grid(far)
    return quantum if quantum <= float(spacing.min()) / 64 else 0.0


def _simplify(ring: FloatArray, tolerance: float) -> FloatArray:
    """Douglas–Peucker simplification of a closed ring ``(n, 2)`` to ``tolerance`` mm (its first vertex
    kept), or the ring itself when that leaves fewer than 3 vertices."""
    if tolerance <= 0:
        return ring
    measure = _require("skimage.measure")
    out = measure.approximate_polygon(np.vstack([ring, ring[:1]]), tolerance)[:-1]
    return out if len(out) >= 3 else ring


def _valid_polygon(poly: FloatArray) -> bool:
    if len(poly) < 3:
        return False
    tol = geo.REL_TOL * geo.extent(poly)
    if geo.max_distance_from_line(poly) <= tol:
        return False
    step = np.hypot(*(np.roll(poly, -1, axis=0) - poly).T)
    return bool((step > tol).all()) and geo.self_intersection(poly) is None


def _boxes_meet(p: FloatArray, q: FloatArray) -> bool:
    return bool((p.min(axis=0) <= q.max(axis=0)).all() and (q.min(axis=0) <= p.max(axis=0)).all())


@dataclass
class _Outline:
    """A traced outline and the tolerance it is simplified to."""

    name: str
    ring: FloatArray
    tolerance: float
    halvings: int = 0

    @property
    def polygon(self) -> FloatArray:
        return _simplify(self.ring, self.tolerance)

    def tighten(self) -> None:
        self.halvings += 1
        self.tolerance = 0.0 if self.halvings >= _MAX_HALVINGS else 0.5 * self.tolerance


def _resolve(tissue: _Outline, inner: list[_Outline]) -> tuple[FloatArray, list[FloatArray]]:
    """Simplified polygons of the tissue and of the regions inside it that the scene validator accepts:
    each simple, the inner ones strictly inside the tissue and pairwise disjoint. Outlines in conflict
    are simplified with half their tolerance until none is (the traced rings are never in conflict)."""
    while True:
        outer = tissue.polygon
        polys = [o.polygon for o in inner]
        bad = {i for i, p in enumerate(polys) if not _valid_polygon(p)}
        tissue_bad = not _valid_polygon(outer)
        for i, p in enumerate(polys):
            if not tissue_bad and geo.polygon_strictly_inside(p, outer) is not None:
                bad.add(i)
                tissue_bad = True
            for j in range(i):
                if _boxes_meet(p, polys[j]) and geo.polygons_intersect(p, polys[j]):
                    bad.update((i, j))
        if not bad and not tissue_bad:
            return outer, polys
        loose = [
            o for o in ([tissue] if tissue_bad else []) + [inner[i] for i in sorted(bad)] if o.tolerance > 0
        ]
        if not loose:  # possible only off the exact grid (_quantum 0: coordinates far from 0 for the pixels)
            names = ", ".join([tissue.name] * tissue_bad + [inner[i].name for i in sorted(bad)])
            raise ValueError(
                f"labels: the traced outlines of {names} are not simple polygons the simulator can take "
                "(their coordinates are too far from 0 for the pixel size: move the origin nearer)"
            )
        for o in loose:
            o.tighten()


def _check_label(labels: IntArray, label: Any, field: str) -> int:
    integer(f"{field}: a label", label)
    if not (labels == label).any():
        present = ", ".join(str(v) for v in np.unique(labels)[:20])
        raise ValueError(f"{field}: label {label} is not in the image (labels present: {present})")
    return int(label)


class Outline(NamedTuple):
    """A named polygon (mm, counter-clockwise): an obstacle outline or a mesh group's boundary."""

    name: str
    polygon: FloatArray


@dataclass(frozen=True)
class LabelOutlines(Sealed):
    """The polygons a label image gives (:func:`outlines_from_labels`), what
    :meth:`needle_py.tissue.scene.Scene.from_labels` makes a scene of.

    Attributes
    ----------
    tissue : (k, 2)
        The tissue outline, counter-clockwise, mm.
    obstacles : tuple of Outline
        Obstacles (named after their labels, ``name-N`` for a label of several regions) and the
        tissue's holes (``hole-N``).
    target : (m, 2)
        The target's outline.
    snap : float
        How far the entry may lie from the tissue outline and still be moved onto it, mm: a pixel
        diagonal plus the tolerance.
    """

    tissue: FloatArray
    obstacles: tuple[Outline, ...]
    target: FloatArray
    snap: float


def outlines_from_labels(
    labels: Any,
    spacing: Any,
    origin: Any = (0.0, 0.0),
    *,
    tissue: int,
    obstacles: Mapping[int, str] | None = None,
    target: int,
    tolerance: float | None = None,
    min_area: float | None = None,
) -> LabelOutlines:
    """The tissue, obstacle and target polygons of a 2-D label image (see the module docstring for
    coordinates, outlines, holes and touching labels); :meth:`needle_py.tissue.scene.Scene.from_labels` makes
    the scene.

    Parameters
    ----------
    labels : (nx, ny) int
        Label image; ``labels[i, j]`` is centred at ``origin + (i, j) * spacing`` mm.
    spacing : float or (2,)
        Pixel size along x and y, mm, > 0.
    origin : (2,)
        Centre of pixel ``[0, 0]``, mm.
    tissue : int
        Label of the tissue; the scene's tissue is the region of this label and the obstacle and target
        labels together, its holes obstacles ``hole-N``.
    obstacles : mapping of label to name, optional
        Labels of the obstacles and their names.
    target : int
        Label of the target: one region, which becomes a polygon target.
    tolerance : float, optional
        Largest distance between a simplified outline and its traced one, mm, >= 0; default a quarter
        of the smaller pixel size, below the corner cut of marching squares (0.35 pixel), so that a
        straight run of pixel edges stays a straight, unskewed edge. Tightened where outlines would
        otherwise touch.
    min_area : float, optional
        Regions smaller than this (mm², counted in pixels) are dropped with a warning; default the area
        of 4 pixels.
    Raises
    ------
    ValueError
        Naming the field: a label not in the image, an empty tissue or target, a target of several
        regions.
    """
    labels = _integral_labels(labels, "labels")
    if labels.ndim != 2:
        raise ValueError(f"labels: expected a 2-D label image, got shape {labels.shape}")
    if min(labels.shape) < 2:
        raise ValueError(f"labels: the image must be at least 2 x 2 pixels, got {labels.shape}")
    sp = _spacing(spacing)
    org = _pair(origin, "origin")
    tol = 0.25 * float(sp.min()) if tolerance is None else _nonnegative(tolerance, "tolerance")
    area_px = float(sp[0] * sp[1])
    min_a = 4 * area_px if min_area is None else _nonnegative(min_area, "min_area")
    if obstacles is not None and not isinstance(obstacles, Mapping):
        raise ValueError(
            f"obstacles: must be a mapping of label to name, e.g. {{2: 'vessel'}} (got {type(obstacles).__name__})"
        )
    obstacles = dict(obstacles or {})
    t_label, g_label, named = _check_labels(labels, tissue, obstacles, target)
    body = _tissue_body(labels, list(named) + [g_label], t_label, min_a, area_px)
    holes = _holes(body)
    filled = np.logical_or.reduce([body, *holes])
    inner: list[_Outline] = []
    for hole in holes:
        if _area(hole, area_px) < min_a:
            warnings.warn(
                f"hole in the tissue (label {t_label}): filled a hole of {_area(hole, area_px):g} mm² "
                f"(below min_area {min_a:g} mm²)",
                stacklevel=2,
            )
            continue
        inner.append(_Outline(f"hole-{len(inner) + 1}", _trace(hole, INNER_LEVEL, sp, org, "high"), tol))
    filled_regions: list[tuple[str, str, NDArray[np.bool_]]] = []  # (field, name, mask, holes filled)
    for label, obstacle_name in obstacles.items():
        comps = _regions(labels, int(label), f"obstacle {obstacle_name!r}", body, min_a, area_px)
        for k, comp in enumerate(comps):
            shown = obstacle_name if len(comps) == 1 else f"{obstacle_name}-{k + 1}"
            filled_regions.append((f"obstacles[{label}]", f"obstacle {shown!r}", comp))
            inner.append(_Outline(shown, _trace(comp, INNER_LEVEL, sp, org), tol))
    targets = _regions(labels, g_label, "target", body, min_a, area_px)
    if not targets:
        raise ValueError(f"target: label {g_label} has no region of at least {min_a:g} mm² in the tissue")
    if len(targets) > 1:
        raise ValueError(
            f"target: label {g_label} has {len(targets)} separate regions "
            f"({', '.join(f'{_area(t, area_px):g}' for t in targets)} mm²); the target must be one"
        )
    _check_not_enclosed([*filled_regions, ("target", f"the target (label {g_label})", targets[0])])
    inner.append(_Outline("target", _trace(targets[0], INNER_LEVEL, sp, org), tol))
    outline = _Outline("tissue", _trace(filled, 0.5, sp, org), tol)
    tissue_poly, polys = _resolve(outline, inner)
    return LabelOutlines(
        tissue_poly,
        tuple(Outline(o.name, p) for o, p in zip(inner[:-1], polys[:-1], strict=True)),
        polys[-1],
        float(np.hypot(*sp)) + tol,
    )


def _check_not_enclosed(regions: list[tuple[str, str, NDArray[np.bool_]]]) -> None:
    """No two of the obstacle and target regions (their holes filled) overlap: a region inside
    another's ring would be inside that obstacle (or target) polygon. ValueError naming the inner one."""
    for i, (field, name, mask) in enumerate(regions):
        for other_field, other, other_mask in regions[:i] + regions[i + 1 :]:
            if (mask & other_mask).any() and mask.sum() <= other_mask.sum():
                raise ValueError(
                    f"{field}: {name} lies inside the ring of {other} ({other_field}); its outline would "
                    "enclose it (give the ring's inside its own label, or remove the ring)"
                )


def _area(mask: NDArray[np.bool_], area_px: float) -> float:
    """A region's area, mm²: its pixel count times the pixel area."""
    return float(mask.sum()) * area_px


def _check_labels(
    labels: IntArray, tissue: Any, obstacles: dict[Any, Any], target: Any
) -> tuple[int, int, dict[int, str]]:
    """The tissue and target labels and what each label of the tissue's region is (for
    :func:`outlines_from_labels`): every label in the image, obstacle names non-empty strings, no
    label given twice."""
    t_label = _check_label(labels, tissue, "tissue")
    named: dict[int, str] = {t_label: "tissue"}
    for label, obstacle_name in obstacles.items():
        _check_label(labels, label, f"obstacles[{label}]")
        if not isinstance(obstacle_name, str) or not obstacle_name:
            raise ValueError(
                f"obstacles[{label}]: the name must be a non-empty string, got {obstacle_name!r}"
            )
        if label in named:
            raise ValueError(f"obstacles[{label}]: label {label} is already the {named[label]}")
        named[int(label)] = f"obstacle {obstacle_name!r}"
    g_label = _check_label(labels, target, "target")
    if g_label in named:
        raise ValueError(f"target: label {g_label} is already the {named[g_label]}")
    return t_label, g_label, named


def _tissue_body(
    labels: IntArray, body_labels: list[int], t_label: int, min_a: float, area_px: float
) -> NDArray[np.bool_]:
    """The largest component of the tissue, obstacle and target labels together, which must hold
    tissue and be at least ``min_a`` mm²; the others are dropped with a warning to the caller of
    :func:`outlines_from_labels`."""
    body_parts = _components(np.isin(labels, body_labels))
    body = body_parts[0]
    if _area(body, area_px) < min_a or not (body & (labels == t_label)).any():
        raise ValueError(
            f"tissue: label {t_label} has no region of at least {min_a:g} mm² "
            f"(largest {_area(body, area_px):g} mm²)"
        )
    for part in body_parts[1:]:
        warnings.warn(
            f"tissue (label {t_label}): dropped a region of {_area(part, area_px):g} mm² "
            "outside the largest one",
            stacklevel=3,
        )
    return body


def _regions(
    labels: IntArray, label: int, what: str, body: NDArray[np.bool_], min_a: float, area_px: float
) -> list[NDArray[np.bool_]]:
    """The components of ``label`` inside ``body`` of at least ``min_a`` mm², their holes filled; the
    others are dropped with a warning to the caller of :func:`outlines_from_labels`."""
    kept = []
    for comp in _components(labels == label):
        if not (comp & body).any():
            warnings.warn(
                f"{what} (label {label}): dropped a region of {_area(comp, area_px):g} mm² "
                "outside the tissue",
                stacklevel=3,
            )
        elif _area(comp, area_px) < min_a:
            warnings.warn(
                f"{what} (label {label}): dropped a region of {_area(comp, area_px):g} mm² (below "
                f"min_area {min_a:g} mm²)",
                stacklevel=3,
            )
        else:
            kept.append(np.logical_or.reduce([comp, *_holes(comp)]))
    return kept


def _spacing(value: Any) -> FloatArray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf" or arr.shape not in ((), (2,)):
        raise ValueError(f"spacing: expected a number or a pair of numbers (mm), got {value!r}")
    arr = np.broadcast_to(arr.astype(np.float64), (2,)).copy()
    if not (np.isfinite(arr).all() and (arr > 0).all()):
        raise ValueError(f"spacing: must be positive finite mm, got {value!r}")
    return arr


def _pair(value: Any, field: str) -> FloatArray:
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf" or arr.shape != (2,) or not np.isfinite(arr).all():
        raise ValueError(f"{field}: expected a finite pair of numbers (x, y), got {value!r}")
    return arr.astype(np.float64)


def _nonnegative(value: Any, field: str) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float, np.integer, np.floating))
        or not (math.isfinite(value) and value >= 0)
    ):
        raise ValueError(f"{field}: must be a finite number >= 0, got {value!r}")
    return float(value)


# --- meshes ------------------------------------------------------------------------------------------


def orient_triangles(nodes: Any, triangles: Any) -> tuple[IntArray, int]:
    """Triangles made counter-clockwise: each clockwise one has two vertices swapped.

    Parameters
    ----------
    nodes : (n, 2) float
    triangles : (m, 3) int

    Returns
    -------
    triangles : (m, 3) int64
        The same triangles in the same order, counter-clockwise; degenerate (zero-area) ones are left as
        they are, for the mesh check to reject.
    reoriented : int
        How many were clockwise.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    tris = np.array(triangles, dtype=np.int64, copy=True)
    if tris.size == 0 or tris.min() < 0 or tris.max() >= len(nodes):
        return tris, 0  # the mesh check names what is wrong
    a, b, c = nodes[tris[:, 0]], nodes[tris[:, 1]], nodes[tris[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    clockwise = area < 0
    tris[clockwise, 1], tris[clockwise, 2] = tris[clockwise, 2], tris[clockwise, 1].copy()
    return tris, int(clockwise.sum())


def _boundary_loops(nodes: FloatArray, triangles: IntArray, what: str) -> list[FloatArray]:
    """The boundary of counter-clockwise ``triangles`` as closed loops of node positions, each
    ``(k, 2)`` and counter-clockwise (outer boundaries) or clockwise (holes)."""
    directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    inner = {(int(a), int(b)) for a, b in directed}
    following: dict[int, int] = {}
    for a, b in directed:
        a, b = int(a), int(b)
        if (b, a) not in inner:
            if a in following:
                raise ValueError(f"{what}: the boundary touches itself at node {a} (the region is pinched)")
            following[a] = b
    loops = []
    while following:
        start, loop = next(iter(following)), []
        node = start
        while True:
            loop.append(node)
            if node not in following:
                raise ValueError(
                    f"{what}: the boundary is not closed at node {node} (inconsistent triangles)"
                )
            node = following.pop(node)
            if node == start:
                break
        loops.append(nodes[loop])
    return loops


@dataclass(frozen=True)
class TissueMesh(Sealed):
    """A triangle mesh read from a file, ready for :class:`needle_py.tissue.simulator.Simulator`.

    Attributes
    ----------
    path : Path
    nodes : (n, 2) float
        Node positions, mm; nodes of no triangle dropped.
    triangles : (m, 3) int64
        Counter-clockwise.
    boundary : (b, 2) float
        The mesh's outer boundary, counter-clockwise: the scene's tissue polygon.
    obstacles : tuple of Outline
        The named cell groups asked for, then the mesh's holes (``hole-1``, ...), as polygons along
        their boundary edges.
    target : Outline or None
        The named target group and its boundary (a polygon target).
    reoriented : int
        Clockwise triangles made counter-clockwise.
    unused_nodes : int
        Nodes of no triangle, dropped.
    """

    path: Path
    nodes: FloatArray
    triangles: IntArray
    boundary: FloatArray
    obstacles: tuple[Outline, ...]
    target: Outline | None
    reoriented: int
    unused_nodes: int

    @property
    def mean_edge(self) -> float:
        """Mean length of the triangles' edges, mm."""
        t = self.triangles
        e = self.nodes[np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])]
        return float(np.hypot(*(e[:, 1] - e[:, 0]).T).mean())


#: Cell-data names meshio gives region tags, in the order they are looked for.
_TAG_KEYS = ("gmsh:physical", "CellEntityIds", "medit:ref", "gmsh:geometrical")


#: Mesh files whose reoriented triangles were reported in this process, as (resolved path, size,
#: modification time): a file is reported once however often it is read, and again when rewritten.
_REORIENTATION_REPORTED: set[tuple[str, int, int]] = set()


def _first_report(path: Path) -> bool:
    """True the first time the reorientation of ``path``, as the file is now, is reported."""
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key in _REORIENTATION_REPORTED:
        return False
    _REORIENTATION_REPORTED.add(key)
    return True


def read_mesh(
    path: str | Path, obstacles: Sequence[str | int] | None = None, target: str | int | None = None
) -> TissueMesh:
    """Read a 2-D triangle mesh with meshio (gmsh ``.msh``, ``.vtk``, ``.vtu``, ...).

    Triangles are kept and other cells of lower dimension (lines, vertices: gmsh's boundary groups)
    ignored; clockwise triangles are reoriented, with a warning saying how many the first time the file
    is read in the process (the simulator reads a scene's ``tissue.mesh`` again after
    :meth:`~needle_py.tissue.scene.Scene.from_mesh` has read it); nodes of no triangle are dropped.
    Points may be 3-D if every z is 0.

    Parameters
    ----------
    path : str or Path
    obstacles : sequence of str or int, optional
        Cell groups that are obstacles: gmsh physical-group names (``field_data``) or tag numbers of the
        cell data (``gmsh:physical``, ``CellEntityIds``, ...). Each group must be one region without
        holes; its boundary is the obstacle polygon, named after the group (``tag-N`` for a number).
    target : str or int, optional
        The cell group that is the target (a polygon target), the same way.

    Raises
    ------
    ValueError
        ``mesh: ...`` for a mesh without triangles, with cells of 2-D types other than triangles or 3-D
        cells, with non-zero z, or a pinched boundary; ``obstacles: ...`` / ``target: ...`` for a group
        that is not there or not one region.
    """
    if obstacles is not None and (isinstance(obstacles, (str, bytes)) or not isinstance(obstacles, Sequence)):
        raise ValueError(f"obstacles: must be a sequence of group names or tags (got {obstacles!r})")
    meshio = _require("meshio")
    path = Path(path)
    mesh = _read_meshio(meshio, path)
    blocks = _triangle_blocks(mesh, path.name)
    n_triangles = sum(len(mesh.cells[k].data) for k in blocks)
    if n_triangles > _core.MAX_TRIANGLES:
        raise ValueError(
            f"mesh: {path.name} has {n_triangles:,} triangles (limit {_core.MAX_TRIANGLES:,}, _core.MAX_TRIANGLES)"
        )
    points = _planar_points(mesh, path.name)
    triangles = np.concatenate([np.asarray(mesh.cells[k].data, dtype=np.int64) for k in blocks])
    if triangles.min() < 0 or triangles.max() >= len(points):
        raise ValueError(
            f"mesh: {path.name} has triangles with node indices outside its {len(points)} points"
        )
    used = np.unique(triangles)
    renumber = np.full(len(points), -1, dtype=np.int64)
    renumber[used] = np.arange(len(used))
    nodes = np.ascontiguousarray(points[used])
    if len(nodes) > _core.MAX_NODES:
        raise ValueError(
            f"mesh: {path.name} has {len(nodes):,} nodes (limit {_core.MAX_NODES:,}, _core.MAX_NODES)"
        )
    triangles, reoriented = orient_triangles(nodes, renumber[triangles])
    if reoriented and _first_report(path):
        warnings.warn(
            f"mesh: reoriented {reoriented} clockwise triangles of {len(triangles)} in {path.name}",
            stacklevel=2,
        )
    a, b, c = nodes[triangles[:, 0]], nodes[triangles[:, 1]], nodes[triangles[:, 2]]
    flat = np.flatnonzero(
        (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) == (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    )
    if flat.size:
        raise ValueError(
            f"mesh: triangle {int(flat[0])} of {path.name} has zero area ({flat.size} such triangles)"
        )

    def group(spec: str | int, field: str) -> tuple[str, FloatArray]:
        return _mesh_group(mesh, blocks, nodes, triangles, path.name, spec, field)

    loops = _boundary_loops(nodes, triangles, "mesh")
    areas = [geo.signed_area(loop) for loop in loops]
    outer = int(np.argmax(areas))
    if sum(a > 0 for a in areas) != 1:
        raise ValueError(
            f"mesh: {path.name} is {sum(a > 0 for a in areas)} separate regions; the tissue must be one"
        )
    found = [Outline(*group(spec, "obstacles")) for spec in (obstacles or ())]
    holes = sorted(
        (loop[::-1].copy() for k, loop in enumerate(loops) if k != outer), key=geo.signed_area, reverse=True
    )
    found += [Outline(f"hole-{k + 1}", hole) for k, hole in enumerate(holes)]
    goal = None if target is None else Outline(*group(target, "target"))
    return TissueMesh(
        path=path,
        nodes=nodes,
        triangles=triangles,
        boundary=loops[outer],
        obstacles=tuple(found),
        target=goal,
        reoriented=reoriented,
        unused_nodes=len(points) - len(used),
    )


def _read_meshio(meshio: Any, path: Path) -> Any:
    """The mesh ``meshio`` reads from ``path``; FileNotFoundError if there is no such file, ValueError
    if meshio cannot read it."""
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    _check_declared_size(path)
    said = io.StringIO()
    try:
        # meshio prints to the terminal and ends the process (sys.exit) on some corrupt files: what it
        # says goes into the message, and ending the process is the caller's to decide.
        with contextlib.redirect_stderr(said), contextlib.redirect_stdout(said):
            return meshio.read(str(path))
    except (Exception, SystemExit) as err:
        text = " ".join(said.getvalue().split())
        detail = (
            (text or f"meshio exited with status {err.code}") if isinstance(err, SystemExit) else str(err)
        )
        raise ValueError(f"mesh: cannot read {path} ({detail})") from None


def _check_declared_size(path: Path) -> None:
    """Refuse a mesh file too large to read before meshio parses it: its size in bytes
    (:data:`MAX_MESH_FILE_BYTES`), then the points and cells its header declares (gmsh ``$Nodes`` /
    ``$Elements``, VTK ``POINTS`` / ``CELLS``, VTU ``NumberOfPoints`` / ``NumberOfCells``) against
    ``_core.MAX_NODES`` and :data:`MAX_MESH_FILE_CELLS`. A format without such counts is bounded by
    its size alone."""
    size = path.stat().st_size
    if size > MAX_MESH_FILE_BYTES:
        raise ValueError(
            f"mesh: {path.name} is {size:,} bytes, above the limit of {MAX_MESH_FILE_BYTES:,} "
            "(anatomy.MAX_MESH_FILE_BYTES)"
        )
    if size == 0:
        return
    with path.open("rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
        points, cells = _declared_counts(data, path.suffix.lower())
    for count, what, limit, name in (
        (points, "points", _core.MAX_NODES, "_core.MAX_NODES"),
        (cells, "cells", MAX_MESH_FILE_CELLS, "anatomy.MAX_MESH_FILE_CELLS"),
    ):
        if count > limit:
            raise ValueError(
                f"mesh: {path.name} declares {count:,} {what} (limit {limit:,}, {name}); "
                "refused before reading"
            )


def _declared_counts(data: Any, suffix: str) -> tuple[int, int]:
    """(points, cells) a mesh file's header declares, 0 where it declares none."""
    if suffix in (".vtu", ".vtk"):
        keys = (b"NumberOfPoints", b"NumberOfCells") if suffix == ".vtu" else (b"POINTS", b"CELLS")
        form = rb'%s="\s*(\d+)' if suffix == ".vtu" else rb"(?m)^%s[ \t]+(\d+)"
        points, cells = (sum(int(n) for n in re.findall(form % key, data)) for key in keys)
        return points, cells
    if suffix != ".msh":
        return 0, 0
    header = re.search(rb"\$MeshFormat\r?\n\s*(\d+)(?:\.\d+)?[ \t]+(\d+)[ \t]+(\d+)", data)
    if header is None:
        return 0, 0
    version, binary, word = (int(g) for g in header.groups())
    counts = []
    for section in (b"$Nodes", b"$Elements"):
        at = data.find(section + b"\n", header.end())
        if at < 0:
            counts.append(0)
            continue
        at += len(section) + 1
        if version >= 4 and binary and word in (4, 8):
            # gmsh 4 binary: numEntityBlocks, numNodes/numElements as size_t
            raw = data[at : at + 2 * word]
            counts.append(int.from_bytes(raw[word:], "little") if len(raw) == 2 * word else 0)
            continue
        line = re.match(rb"[ \t]*(\d+)(?:[ \t]+(\d+))?", data[at : at + 200])
        if line is None:
            counts.append(0)
        else:  # gmsh 2: the count; gmsh 4 ASCII: numEntityBlocks then the count
            counts.append(int(line.group(2) if version >= 4 and line.group(2) else line.group(1)))
    return counts[0], counts[1]


def _triangle_blocks(mesh: Any, name: str) -> list[int]:
    """Indices of the mesh's triangle cell blocks; lower-dimensional cells are ignored, any other
    cell type is refused, and so is a mesh without triangles."""
    blocks = []
    for k, block in enumerate(mesh.cells):
        if block.type == "triangle":
            blocks.append(k)
        elif block.type not in ("vertex", "line", "line3"):
            raise ValueError(f"mesh: {name} has {block.type} cells; only linear triangles are read")
    if not blocks or sum(len(mesh.cells[k].data) for k in blocks) == 0:
        raise ValueError(f"mesh: {name} has no triangles")
    return blocks


def _planar_points(mesh: Any, name: str) -> FloatArray:
    """The mesh's points as (n, 2), finite and within ±:data:`MAX_COORDINATE` mm: 3-D points must have
    z = 0 (to 1e-9 of the mesh's extent)."""
    points = np.asarray(mesh.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise ValueError(f"mesh: expected 2-D or 3-D points, got shape {points.shape}")
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1))
    if bad.size:
        raise ValueError(f"mesh: point {int(bad[0])} of {name} is NaN or infinite ({bad.size} such points)")
    far = np.abs(points).max(initial=0.0)
    if far > MAX_COORDINATE:
        raise ValueError(
            f"mesh: {name} has a coordinate of {far:g} mm, beyond the limit of ±{MAX_COORDINATE:g} mm"
        )
    if points.shape[1] == 3:
        size = geo.extent(points[:, :2])
        z = np.abs(points[:, 2]).max(initial=0.0)
        if not z <= 1e-9 * size:
            raise ValueError(f"mesh: points must lie in the plane z = 0 (|z| up to {z:g})")
        points = points[:, :2]
    return points


def _mesh_tags(mesh: Any, blocks: list[int], name: str) -> NDArray[np.int64]:
    """The region tag of each triangle of ``blocks``, from the first cell-data key of :data:`_TAG_KEYS`
    the mesh has."""
    for key in _TAG_KEYS:
        if key in mesh.cell_data:
            return np.concatenate(
                [np.asarray(mesh.cell_data[key][k]).astype(np.int64).ravel() for k in blocks]
            )
    raise ValueError(f"mesh: {name} has no cell tags (looked for {', '.join(_TAG_KEYS)})")


def _mesh_group(
    mesh: Any,
    blocks: list[int],
    nodes: FloatArray,
    triangles: IntArray,
    name: str,
    spec: str | int,
    field: str,
) -> tuple[str, FloatArray]:
    """The name and boundary polygon of the cell group ``spec`` (a 2-D physical-group name or a tag
    number) of the mesh ``name``, which must be one region without holes; errors name ``field``."""
    cell_tags = _mesh_tags(mesh, blocks, name)
    if isinstance(spec, str):
        entry = mesh.field_data.get(spec)
        if entry is None or (len(entry) > 1 and int(entry[1]) != 2):
            names = sorted(n for n, v in mesh.field_data.items() if len(v) < 2 or int(v[1]) == 2)
            raise ValueError(
                f"{field}: no 2-D physical group {spec!r} in {name} (have: {', '.join(names) or 'none'})"
            )
        tag, shown = int(entry[0]), spec
    elif isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
        tag, shown = int(spec), f"tag-{spec}"
    else:
        raise ValueError(f"{field}: a group is a name or a tag number, got {spec!r}")
    chosen = triangles[cell_tags == tag]
    if len(chosen) == 0:
        raise ValueError(f"{field}: group {shown!r} has no triangles")
    loops = _boundary_loops(nodes, chosen, f"{field}: group {shown!r}")
    if len(loops) != 1:
        raise ValueError(
            f"{field}: group {shown!r} is not one region without holes ({len(loops)} boundary loops)"
        )
    return shown, loops[0]
