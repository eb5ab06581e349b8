"""Tetrahedral tissue meshes for the 3-D tissue (model §13): a structured box, a mesh from label volumes
(NIfTI masks, each on its own grid), tetra files through meshio, and the closed surfaces of the masks.

>>> from needle_py.tissue.mesh3d import box_mesh
>>> m = box_mesh([0, 0, 0], [10, 8, 6], 2.0)
>>> m.n_tetrahedra, m.n_nodes, m.n_dofs
(360, 120, 360)

Cubes. The box and the label-volume meshes are unions of cubes of the element size on one axis-aligned
grid (RAS millimetres for label volumes), each cube split into the 6 tetrahedra around its diagonal from
its lowest to its highest corner (Kuhn's split). Every face of a cube is then cut along the diagonal from
its lowest to its highest corner whichever cube it belongs to, so any set of cubes gives a conforming mesh
with positively oriented tetrahedra.

Label volumes. Masks are NIfTI volumes, > 0 inside, each with its own affine (voxel index -> RAS+ mm).
Every mask is resampled onto the grid of cube centres through its affine (nearest voxel); a cube whose
centre lies in the tissue mask is tissue, and each tetrahedron is labelled with the first other mask
containing its cube's centre. Only the largest face-connected body of tissue cubes is kept (a piece
held by nothing would make the stiffness singular). Obstacles and the target are not the cubes but the
closed surfaces of their masks (:func:`mask_surface`, marching cubes at each mask's own resolution), so
that the stair-steps of the tissue mesh decide no collision.
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import needle_py._core as _core

from .._util.arrays import float_array, integer, real_number
from .._util.sealed import Sealed
from .anatomy import _TAG_KEYS, _read_meshio, _require

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Largest grid of cubes looked at for a label-volume mesh (cells of its bounding box), before any
#: cube is selected: the grid's arrays stay below a few hundred MB.
MAX_GRID_CELLS = 10 * _core.MAX_NODES

#: Largest mask read, in voxels, refused from its header before its data are read: Med-RAD's
#: largest, the brain vessels' 742 x 744 x 485 at 0.5 mm, is 268 million.
MAX_MASK_VOXELS = 300_000_000


@dataclass(frozen=True)
class TetraMesh(Sealed):
    """A tetrahedral mesh, mm, with a label per tetrahedron.

    Attributes
    ----------
    nodes : (n, 3) float
    tetrahedra : (m, 4) int64
        Positively oriented: det(p1 - p0, p2 - p0, p3 - p0) > 0.
    labels : (m,) int64
        Region of each tetrahedron: 0 for the tissue itself, else the number of the mask (1-based, in
        the order given) or the physical-group tag of a file.
    groups : dict of str to int
        Names of the labels where known (the masks' names, a file's physical groups).
    seconds : float
        Wall time spent meshing.
    """

    nodes: FloatArray
    tetrahedra: IntArray
    labels: IntArray
    groups: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_tetrahedra(self) -> int:
        return int(self.tetrahedra.shape[0])

    @property
    def n_dofs(self) -> int:
        """Displacement dofs, 3 per node (before any is held)."""
        return 3 * self.n_nodes

    def summary(self) -> str:
        """``"57,000 tetrahedra, 10,000 nodes, 30,000 dofs, meshed in 0.41 s"``."""
        return (
            f"{self.n_tetrahedra:,} tetrahedra, {self.n_nodes:,} nodes, {self.n_dofs:,} dofs, "
            f"meshed in {self.seconds:.2f} s"
        )


# --- cubes -> tetrahedra -----------------------------------------------------------------------------

_UNIT = np.eye(3, dtype=np.int64)


def _kuhn_offsets() -> IntArray:
    """(6, 4, 3) corner offsets of the 6 tetrahedra of a unit cube around its (0,0,0)-(1,1,1)
    diagonal, each positively oriented: for the axis permutation (a, b, c) the path 0, e_a, e_a + e_b,
    1; its volume has the permutation's sign, so odd ones swap their middle corners."""
    tets = []
    for perm in itertools.permutations(range(3)):
        a, b, _ = perm
        corners = [np.zeros(3, np.int64), _UNIT[a], _UNIT[a] + _UNIT[b], np.ones(3, np.int64)]
        if np.linalg.det(np.array([corners[1], corners[2], corners[3]], dtype=float)) < 0:
            corners[1], corners[2] = corners[2], corners[1]
        tets.append(corners)
    return np.array(tets)


_KUHN = _kuhn_offsets()


def cubes_to_tetrahedra(
    occupied: NDArray[np.bool_], origin: Any, spacing: Any
) -> tuple[FloatArray, IntArray, IntArray]:
    """The conforming tetrahedral mesh of a set of grid cubes.

    Parameters
    ----------
    occupied : (nx, ny, nz) bool
        Which cubes are in the mesh; cube ``[i, j, k]`` spans ``origin + ([i, i+1], [j, j+1], [k, k+1])
        * spacing``.
    origin, spacing : (3,) float
        Corner of cube ``[0, 0, 0]`` and the cube's edge lengths, mm.

    Returns
    -------
    nodes : (n, 3) float
        The corners of occupied cubes only.
    tetrahedra : (6 c, 4) int64
        Positively oriented, six per cube in the order of ``np.argwhere(occupied)``.
    cube : (6 c,) int64
        The index in ``np.argwhere(occupied)`` of each tetrahedron's cube.
    """
    occupied = np.asarray(occupied, dtype=bool)
    shape = np.array(occupied.shape) + 1
    cubes = np.argwhere(occupied)
    corners = cubes[:, None, None, :] + _KUHN[None]  # (c, 6, 4, 3) grid-node indices
    flat = np.ravel_multi_index(tuple(np.moveaxis(corners, -1, 0)), tuple(shape)).reshape(-1, 4)
    used, tetrahedra = np.unique(flat, return_inverse=True)
    ijk = np.column_stack(np.unravel_index(used, tuple(shape)))
    nodes = np.asarray(origin, float) + ijk * np.asarray(spacing, float)
    cube = np.repeat(np.arange(len(cubes), dtype=np.int64), 6)
    return nodes, tetrahedra.reshape(-1, 4).astype(np.int64), cube


def _check_size(nodes: float, element_size: float) -> None:
    if nodes > _core.MAX_NODES:
        raise ValueError(
            f"element_size: too small: the mesh would have {nodes:,.0f} nodes, more than the limit of "
            f"{_core.MAX_NODES:,} (got {element_size} mm)"
        )


def box_mesh(lo: Any, hi: Any, element_size: float) -> TetraMesh:
    """The box [lo, hi] (mm) in cubes of about ``element_size`` (each side divided evenly), each split
    into 6 tetrahedra.

    Raises
    ------
    ValueError
        ``lo`` / ``hi`` not 3 finite numbers or an empty box; ``element_size`` not positive, or so small
        that the mesh would exceed the core's node limit (refused before anything is built).
    """
    start = time.perf_counter()
    lo_ = float_array("lo", lo, (3,))
    hi_ = float_array("hi", hi, (3,))
    h = real_number("element_size", element_size)
    if h <= 0:
        raise ValueError(f"element_size: must be positive, got {h}")
    if np.any(hi_ <= lo_):
        raise ValueError(f"hi: must exceed lo in every coordinate, got lo {lo_}, hi {hi_}")
    counts = np.maximum(np.ceil((hi_ - lo_) / h - 1e-9), 1.0)
    _check_size(float(np.prod(counts + 1)), h)
    shape = tuple(int(c) for c in counts)
    nodes, tets, _ = cubes_to_tetrahedra(np.ones(shape, bool), lo_, (hi_ - lo_) / counts)
    return TetraMesh(nodes, tets, np.zeros(len(tets), np.int64), {"tissue": 0}, time.perf_counter() - start)


# --- label volumes -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelVolume(Sealed):
    """A binary mask on its own grid.

    Attributes
    ----------
    mask : (I, J, K) bool
    affine : (4, 4) float
        Voxel index (i, j, k, 1) -> RAS+ mm.
    name : str
    """

    mask: NDArray[np.bool_]
    affine: FloatArray
    name: str = "mask"

    def world_bounds(self) -> tuple[FloatArray, FloatArray]:
        """RAS corners (lo, hi) of the box around the mask's voxels (voxel centres +- half a voxel)."""
        ijk = np.argwhere(self.mask)
        if len(ijk) == 0:
            raise ValueError(f"{self.name}: the mask is empty")
        corners = np.array(list(itertools.product(*zip(ijk.min(0) - 0.5, ijk.max(0) + 0.5, strict=True))))
        world = corners @ self.affine[:3, :3].T + self.affine[:3, 3]
        return world.min(0), world.max(0)

    def contains(self, points: FloatArray) -> NDArray[np.bool_]:
        """Whether each RAS point (p, 3) lies in a voxel of the mask (nearest voxel centre)."""
        ijk = np.rint((points - self.affine[:3, 3]) @ np.linalg.inv(self.affine[:3, :3]).T).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.mask.shape)), axis=1)
        out = np.zeros(len(points), bool)
        out[inside] = self.mask[tuple(ijk[inside].T)]
        return out


def label_volume(mask: Any, affine: Any, name: str = "mask") -> LabelVolume:
    """A :class:`LabelVolume` from an array (> 0 inside) and its 4x4 affine, checked."""
    data = np.asarray(mask)
    if data.ndim != 3:
        raise ValueError(f"{name}: expected a 3-D mask, got shape {data.shape}")
    if not (np.issubdtype(data.dtype, np.number) or data.dtype == np.bool_):
        raise ValueError(f"{name}: expected a numeric mask, got dtype {data.dtype}")
    a = float_array(f"{name}.affine", affine, (4, 4))
    if abs(np.linalg.det(a[:3, :3])) < 1e-12:
        raise ValueError(f"{name}.affine: singular")
    return LabelVolume(np.ascontiguousarray(data > 0), a, name)


def load_mask(path: str | Path, name: str | None = None, label: int | None = None) -> LabelVolume:
    """A NIfTI mask (``.nii``, ``.nii.gz``; > 0 inside, or equal to ``label``) with its affine
    (nibabel ``img.affine``); a volume of more than :data:`MAX_MASK_VOXELS` is refused from its header."""
    nib = _require("nibabel")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"label volume not found: {path}")
    try:
        img = nib.load(str(path))
    except Exception as err:
        raise ValueError(f"{path}: cannot read a NIfTI image ({err})") from None
    voxels = math.prod(img.shape)
    if voxels > MAX_MASK_VOXELS:
        raise ValueError(
            f"{path}: {voxels:,} voxels, above the limit of {MAX_MASK_VOXELS:,} (MAX_MASK_VOXELS)"
        )
    try:
        data = np.asanyarray(img.dataobj)
    except Exception as err:
        raise ValueError(f"{path}: cannot read a NIfTI image ({err})") from None
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    shown = name or path.name.split(".")[0]
    if label is not None:
        data = np.asarray(data) == label
    return label_volume(data, img.affine, shown)


def mesh_from_masks(
    tissue: LabelVolume,
    element_size: float,
    regions: Sequence[LabelVolume] = (),
    region_of_interest: tuple[Any, Any] | None = None,
    include: Any = None,
    coarsening: int = 1,
) -> TetraMesh:
    """The tissue of a mask in cubes of ``element_size`` (mm, RAS axes) split into tetrahedra.

    Parameters
    ----------
    tissue : LabelVolume
        The organ's mask; cubes whose centre lies in it are meshed.
    element_size : float
        Cube edge, mm.
    regions : sequence of LabelVolume
        Masks whose tetrahedra are labelled 1, 2, ... (by cube centre; the first that contains it).
    region_of_interest : (lo (3,), hi (3,)), optional
        RAS box, mm, to crop the mesh to.
    include : (k, 3), optional
        Points in the mask whose cubes are meshed whatever their centres (the needle's entry: on the
        mask's surface, its cube's centre can lie outside it, and the entry then off the mesh; a
        Med-RAD liver start did).
    coarsening : int
        Cubes ``coarsening`` times larger, each made of ``coarsening``³ cubes of ``element_size`` on
        the same grid and kept wherever one of them is, so that the coarse mesh covers the fine one:
        a planner's tissue (model §9, "In three dimensions"). 1: the mesh itself.

    Raises
    ------
    ValueError
        ``element_size`` not positive or too small for the node limit; ``region_of_interest`` that
        meets no tissue; an empty mask.
    """
    start = time.perf_counter()
    h = real_number("element_size", element_size)
    if h <= 0:
        raise ValueError(f"element_size: must be positive, got {h}")
    factor = integer("coarsening", coarsening, minimum=1)
    lo, hi = tissue.world_bounds()
    if region_of_interest is not None:
        r_lo = float_array("region_of_interest", region_of_interest[0], (3,))
        r_hi = float_array("region_of_interest", region_of_interest[1], (3,))
        lo, hi = np.maximum(lo, r_lo), np.minimum(hi, r_hi)
        if np.any(hi <= lo):
            raise ValueError(
                f"region_of_interest: [{r_lo}, {r_hi}] mm does not meet the tissue {tissue.name!r}"
            )
    counts = np.maximum(np.ceil((hi - lo) / h), 1).astype(np.int64)
    if int(np.prod(counts)) > MAX_GRID_CELLS:
        raise ValueError(
            f"element_size: too small: the tissue's box holds {int(np.prod(counts)):,} cubes of {h} mm, "
            f"more than {MAX_GRID_CELLS:,}"
        )
    centres = lo + (np.argwhere(np.ones(tuple(counts), bool)) + 0.5) * h
    occupied = tissue.contains(centres).reshape(tuple(counts))
    if not occupied.any():
        where = "element_size" if region_of_interest is None else "region_of_interest"
        raise ValueError(f"{where}: no cube of {h} mm has its centre in the tissue {tissue.name!r}")
    if include is not None:
        points = float_array("include", include, (None, 3))
        points = points[tissue.contains(points)]
        cell = np.floor((points - lo) / h).astype(np.int64)
        cell = cell[np.all((cell >= 0) & (cell < counts), axis=1)]
        occupied[tuple(cell.T)] = True
    occupied = _largest_body(occupied, tissue.name)
    if factor > 1:
        occupied = _coarsened(occupied, factor)
        h = factor * h
    cubes = np.argwhere(occupied)
    corners = np.unique(
        (cubes[:, None, :] + np.array(list(itertools.product((0, 1), repeat=3)))).reshape(-1, 3), axis=0
    )
    _check_size(len(corners), h)
    nodes, tets, cube = cubes_to_tetrahedra(occupied, lo, np.full(3, h))
    cube_labels = np.zeros(len(cubes), np.int64)
    cube_centres = lo + (cubes + 0.5) * h
    for k, region in enumerate(regions, start=1):
        free = cube_labels == 0
        cube_labels[free] = np.where(region.contains(cube_centres[free]), k, 0)
    groups = {tissue.name: 0} | {r.name: k for k, r in enumerate(regions, start=1)}
    return TetraMesh(nodes, tets, cube_labels[cube], groups, time.perf_counter() - start)


def _coarsened(occupied: NDArray[np.bool_], k: int) -> NDArray[np.bool_]:
    """Cubes of k x k x k cubes, occupied where one of theirs is (the grid padded with empty cubes)."""
    shape = -(-np.array(occupied.shape) // k) * k
    padded = np.zeros(tuple(shape), bool)
    padded[tuple(slice(0, n) for n in occupied.shape)] = occupied
    blocks = padded.reshape(shape[0] // k, k, shape[1] // k, k, shape[2] // k, k)
    return np.asarray(blocks.any(axis=(1, 3, 5)), dtype=bool)


def _largest_body(occupied: NDArray[np.bool_], name: str) -> NDArray[np.bool_]:
    """The largest face-connected set of cubes; a warning says how many others were dropped."""
    from scipy import ndimage

    bodies, count = ndimage.label(occupied)
    if count <= 1:
        return occupied
    sizes = np.bincount(bodies.ravel())[1:]
    keep = int(np.argmax(sizes)) + 1
    warnings.warn(
        f"{name}: kept the largest connected body of {sizes[keep - 1]:,} cubes, dropped {count - 1} "
        f"others of {int(sizes.sum() - sizes[keep - 1]):,} cubes",
        stacklevel=3,
    )
    return bodies == keep


# --- surfaces ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Surface(Sealed):
    """A closed triangulated surface, RAS mm, its triangles counter-clockwise seen from outside.

    Attributes
    ----------
    vertices : (v, 3) float
    faces : (f, 3) int64
    name : str
    """

    vertices: FloatArray
    faces: IntArray
    name: str

    def volume(self) -> float:
        """Enclosed volume, mm³ (divergence theorem; positive for outward faces)."""
        a, b, c = (self.vertices[self.faces[:, k]] for k in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


#: The iso-level of a mask's marching cubes, just below 1/2: on a binary mask the saddles of the
#: trilinear interpolant lie exactly at 1/2, where scikit-image's Lewiner tables can leave edges of four
#: faces (voxels touching only along an edge or a corner, as in real vessel masks); below it such
#: voxels are joined, and the surface is manifold. The vertices move by 0.001 voxel.
SURFACE_LEVEL = 0.499


def mask_surface(volume: LabelVolume, step_size: int = 1) -> Surface:
    """The closed boundary of a mask at its own resolution: marching cubes (scikit-image, level
    :data:`SURFACE_LEVEL`) on
    the mask padded with one voxel of background, so that a mask touching its volume's border is closed
    too; vertices mapped by the affine to RAS mm; faces turned outward whatever the affine's handedness.
    ``step_size`` > 1 coarsens the surface (voxels skipped per step)."""
    measure = _require("skimage.measure")
    if not volume.mask.any():
        raise ValueError(f"{volume.name}: the mask is empty")
    padded = np.pad(volume.mask, 1).astype(np.float32)
    verts, faces, _, _ = measure.marching_cubes(
        padded, level=SURFACE_LEVEL, step_size=step_size, allow_degenerate=False
    )
    ijk = verts.astype(np.float64) - 1.0
    world = ijk @ volume.affine[:3, :3].T + volume.affine[:3, 3]
    surface = Surface(world, faces.astype(np.int64), volume.name)
    if surface.volume() < 0:
        surface = Surface(world, np.ascontiguousarray(surface.faces[:, ::-1]), volume.name)
    return surface


# --- files -------------------------------------------------------------------------------------------


def read_tetra_mesh(path: str | Path) -> TetraMesh:
    """Read a tetrahedral mesh with meshio (gmsh ``.msh``, ``.vtu``, ...): its ``tetra`` cells, labelled
    by their physical group (cell data ``gmsh:physical``, ``CellEntityIds``, ...; 0 without tags), the
    3-D physical groups' names in :attr:`TetraMesh.groups`. Lower-dimensional cells are ignored, nodes of
    no tetrahedron dropped; inverted tetrahedra are reoriented with a warning giving their count.

    Raises
    ------
    ValueError
        ``mesh: ...`` for a file without tetrahedra, with other 3-D cells (quadratic tetrahedra,
        hexahedra), or without 3-D points.
    """
    start = time.perf_counter()
    meshio = _require("meshio")
    path = Path(path)
    mesh = _read_meshio(meshio, path)
    blocks = []
    for k, block in enumerate(mesh.cells):
        if block.type == "tetra":
            blocks.append(k)
        elif block.type not in ("vertex", "line", "line3", "triangle", "triangle6", "quad"):
            raise ValueError(f"mesh: {path.name} has {block.type} cells; only linear tetrahedra are read")
    if not blocks or sum(len(mesh.cells[k].data) for k in blocks) == 0:
        raise ValueError(f"mesh: {path.name} has no tetrahedra")
    points = np.asarray(mesh.points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"mesh: expected 3-D points, got shape {points.shape}")
    tets = np.concatenate([np.asarray(mesh.cells[k].data, dtype=np.int64) for k in blocks])
    key = next((k for k in _TAG_KEYS if k in mesh.cell_data), None)
    labels = (
        np.zeros(len(tets), np.int64)
        if key is None
        else np.concatenate([np.asarray(mesh.cell_data[key][k]).astype(np.int64).ravel() for k in blocks])
    )
    used, inverse = np.unique(tets, return_inverse=True)
    nodes = np.ascontiguousarray(points[used])
    tets = inverse.reshape(-1, 4).astype(np.int64)
    tets, reoriented = orient_tetrahedra(nodes, tets)
    if reoriented:
        warnings.warn(
            f"mesh: reoriented {reoriented} inverted tetrahedra of {len(tets)} in {path.name}", stacklevel=2
        )
    groups = {name: int(v[0]) for name, v in mesh.field_data.items() if len(v) >= 2 and int(v[1]) == 3}
    return TetraMesh(nodes, tets, labels, groups, time.perf_counter() - start)


def orient_tetrahedra(nodes: Any, tetrahedra: Any) -> tuple[IntArray, int]:
    """Tetrahedra made positively oriented by swapping the second and third nodes of each inverted one
    (the core's rule); degenerate ones are left for the core to refuse. Returns (tetrahedra, count)."""
    p = np.asarray(nodes, dtype=np.float64)[np.asarray(tetrahedra)]
    det = np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]))
    out = np.array(tetrahedra, dtype=np.int64, copy=True)
    inverted = det < 0
    out[inverted, 1], out[inverted, 2] = out[inverted, 2], out[inverted, 1].copy()
    return out, int(inverted.sum())
