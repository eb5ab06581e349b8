"""The 3-D scene: a tetrahedral tissue, a bevel-tip needle in SO(3), obstacles and a target as closed
surfaces, and the uncertainty of one steering problem (model §13), up to the arrays the 3-D simulator
takes (:meth:`Scene3.simulator_inputs`).

>>> from needle_py.tissue.scene3 import Scene3
>>> scene = Scene3.builtin("block3d")
>>> nodes, tetrahedra, fixed_dofs, config = scene.simulator_inputs()
>>> nodes.shape[1], tetrahedra.shape[1], sorted(config["target"])
(3, 4, ['sphere'])

A TOML file with ``dimension = 3`` is a 3-D scene (:func:`load_scene` reads either kind). Lengths are RAS
millimetres, forces N (friction N per mm of inserted shaft), stresses MPa; relative paths in a file are
relative to that file. The tissue is one of: a box (``lo``, ``hi``), label volumes (``masks``: NIfTI
paths, the union of the tissue masks, optionally only voxels equal to ``label``) or a tetra mesh file
(``mesh``). Obstacles are masks, surface files (meshio) or cylinders; the target is a sphere, a mask or a
surface file. The needle enters at ``entry`` along ``direction`` (with an optional ``bevel``) or with a
4x4 ``pose`` whose third rotation column is the insertion direction and first the bevel's.

Checks that need only the file are made at construction; those that need the volumes (a mask's grid
against the tissue, the entry and target against a mask or mesh tissue, the region of interest) are
made by :meth:`Scene3.simulator_inputs` after reading the files and before any meshing. Each raises
``ValueError`` starting with the field's TOML path.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import needle_py._core as _core

from .._util import toml
from .._util.arrays import integer
from .._util.files import write_text
from .anatomy import _read_meshio, _require
from .mesh3d import (
    LabelVolume,
    Surface,
    TetraMesh,
    box_mesh,
    load_mask,
    mask_surface,
    mesh_from_masks,
    read_tetra_mesh,
)
from .scene import (
    ENTRY_TOL,
    MAX_MESH_NODES,
    Uncertainty,
    _build,
    _check_actuation,
    _check_keys,
    _check_pickled,
    _describe,
    _from_toml_bytes,
    _real,
    _set,
    _string,
    _Value,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: The nominal parameters of the 3-D simulator, in its order: E (MPa), ν, friction (N/mm), cutting
#: force (N), the relative insertion error and the two components of the curvature error (1/mm).
PARAMETER_NAMES_3D: tuple[str, ...] = tuple(_core.PARAMETER_NAMES_3)

#: A held face's outward normal is within this angle of the insertion direction (the 2-D rule's 60°).
HOLD_ANGLE = math.radians(60.0)

#: Tolerance of a start pose's rotation: ``|R^T R - I|`` and ``|det R - 1|``.
ROTATION_TOL = 1e-6

#: Segments around a cylinder obstacle's surface.
CYLINDER_SEGMENTS = 32

#: The kind a 3-D scene file states.
DIMENSION = 3


# --- values -------------------------------------------------------------------------------------------


def _vector(value: Any, path: str, length: int = 3) -> FloatArray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: must be {length} numbers (got {_describe(value)})") from None
    if arr.shape != (length,) or isinstance(value, str) or _has_bool(value):
        raise ValueError(f"{path}: must be {length} numbers (got {_describe(value)})")
    if not np.isfinite(arr).all():
        raise ValueError(f"{path}: must be finite (got {arr.tolist()})")
    arr.flags.writeable = False
    return arr


def _has_bool(value: Any) -> bool:
    if isinstance(value, (list, tuple)):
        return any(_has_bool(v) for v in value)
    return isinstance(value, (bool, np.bool_))


def _unit(value: Any, path: str) -> FloatArray:
    v = _vector(value, path)
    norm = float(np.linalg.norm(v))
    if norm <= 1e-12:
        raise ValueError(f"{path}: must not be zero")
    out = v / norm
    out.flags.writeable = False
    return out


def _matrix(value: Any, path: str) -> FloatArray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: must be a 4x4 matrix (got {_describe(value)})") from None
    if arr.shape != (4, 4) or _has_bool(value):
        raise ValueError(f"{path}: must be a 4x4 matrix (got shape {arr.shape})")
    if not np.isfinite(arr).all():
        raise ValueError(f"{path}: must be finite")
    if np.abs(arr[3] - [0, 0, 0, 1]).max() > ROTATION_TOL:
        raise ValueError(f"{path}: last row must be [0, 0, 0, 1] (got {arr[3].tolist()})")
    r = arr[:3, :3]
    off = float(np.abs(r.T @ r - np.eye(3)).max())
    det = float(np.linalg.det(r))
    if off > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise ValueError(
            f"{path}: the rotation part is not a rotation (|R^T R - I| = {off:.3g}, det R = {det:.9g}; "
            f"tolerance {ROTATION_TOL:g})"
        )
    arr.flags.writeable = False
    return arr


def _path(value: Any, path: str) -> str:
    return _string(str(value) if isinstance(value, Path) else value, path)


def _label(value: Any, path: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{path}: must be an integer label (got {_describe(value)})")
    return int(value)


def _step(value: Any, path: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{path}: must be an integer >= 1 (got {_describe(value)})")
    return int(value)


def _paths(value: Any, path: str) -> tuple[str, ...]:
    if isinstance(value, (str, Path)):
        value = [value]
    if not isinstance(value, (list, tuple)) or not value:
        raise ValueError(f"{path}: must be a non-empty list of mask files (got {_describe(value)})")
    return tuple(_path(v, f"{path}[{i}]") for i, v in enumerate(value))


def _only_one(path: str, given: Mapping[str, bool]) -> str:
    kinds = [k for k, v in given.items() if v]
    if len(kinds) != 1:
        names = " or ".join(given)
        what = "none" if not kinds else " and ".join(kinds)
        raise ValueError(f"{path}: give exactly one of {names} (got {what})")
    return kinds[0]


# --- sections -----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False, kw_only=True)
class Tissue3(_Value):
    """The 3-D tissue: its shape, mesh resolution, the held far side and material means.

    Parameters
    ----------
    lo, hi : (3,) or None
        A box's corners, mm.
    masks : tuple of str or None
        NIfTI label volumes (each on its own grid) whose union is the tissue.
    label : int or None
        With ``masks``: the voxel value that is tissue; None for every voxel > 0.
    mesh : str or None
        A tetra mesh file (gmsh ``.msh``, ``.vtu``) read by meshio.
    element_size : float or None
        Cube edge of a box or mask mesh, mm; None only with ``mesh``.
    region_of_interest : float or None
        With a box or masks: mesh only the box around the corridor from entry to target grown by this
        margin, mm; None for the whole tissue.
    fixed_band : float or None
        Depth, mm, of the held far side below the tissue's farthest point along the insertion; None for
        a tenth of the tissue's depth.
    youngs_modulus : float
        Mean E, MPa.
    poisson_ratio : float
        Mean ν in (-1, 0.5).
    """

    lo: FloatArray | None = None
    hi: FloatArray | None = None
    masks: tuple[str, ...] | None = None
    label: int | None = None
    mesh: str | None = None
    element_size: float | None = None
    region_of_interest: float | None = None
    fixed_band: float | None = None
    youngs_modulus: float
    poisson_ratio: float

    def __post_init__(self) -> None:
        kind = _only_one(
            "tissue",
            {"lo/hi": self.lo is not None or self.hi is not None, "masks": self.masks is not None,
             "mesh": self.mesh is not None},
        )  # fmt: skip
        _set(self, "youngs_modulus", _real(self.youngs_modulus, "tissue.youngs_modulus", gt=0))
        _set(self, "poisson_ratio", _real(self.poisson_ratio, "tissue.poisson_ratio", gt=-1, lt=0.5))
        if kind != "mesh" and self.element_size is None:
            raise ValueError("tissue.element_size: missing (a box or masks are meshed in cubes of it)")
        if self.element_size is not None:
            _set(self, "element_size", _real(self.element_size, "tissue.element_size", gt=0))
        if kind == "lo/hi":
            lo = _vector(self.lo, "tissue.lo")
            hi = _vector(self.hi, "tissue.hi")
            if np.any(hi <= lo):
                raise ValueError(f"tissue.hi: must exceed tissue.lo in every coordinate (got {lo}, {hi})")
            _set(self, "lo", lo)
            _set(self, "hi", hi)
            assert self.element_size is not None
            counts = np.maximum(np.ceil((hi - lo) / self.element_size - 1e-9), 1.0)
            if float(np.prod(counts + 1)) > MAX_MESH_NODES:
                raise ValueError(
                    f"tissue.element_size: too small, the box's mesh would have {float(np.prod(counts + 1)):,.0f} "
                    f"nodes (limit {MAX_MESH_NODES:,}) (got {self.element_size:g})"
                )
        if kind == "masks":
            _set(self, "masks", _paths(self.masks, "tissue.masks"))
        if self.label is not None:
            if kind != "masks":
                raise ValueError("tissue.label: only with tissue.masks")
            _set(self, "label", _label(self.label, "tissue.label"))
        if kind == "mesh":
            _set(self, "mesh", _path(self.mesh, "tissue.mesh"))
        if self.region_of_interest is not None:
            if kind == "mesh":
                raise ValueError(
                    "tissue.region_of_interest: only with a box or masks (a mesh file is meshed)"
                )
            _set(
                self, "region_of_interest", _real(self.region_of_interest, "tissue.region_of_interest", gt=0)
            )
        if self.fixed_band is not None:
            _set(self, "fixed_band", _real(self.fixed_band, "tissue.fixed_band", ge=0))

    @property
    def kind(self) -> str:
        """``"box"``, ``"masks"`` or ``"mesh"``."""
        return "box" if self.lo is not None else "masks" if self.masks is not None else "mesh"


@dataclass(frozen=True, eq=False, kw_only=True)
class Needle3(_Value):
    """The bevel-tip needle in 3-D: its start and actuation.

    Parameters
    ----------
    entry : (3,) or None
        Entry point on or in the tissue, mm; None with ``pose`` (its translation).
    direction : (3,) or None
        Insertion direction (normalised); None with ``pose``.
    bevel : (3,) or None
        Bevel direction with ``direction`` (its part normal to the insertion is used); None for the
        world axis least aligned with the insertion, made normal to it.
    pose : (4, 4) or None
        Start pose: rotation columns (bevel, e3 × bevel, insertion), translation the entry.
    max_curvature : float
        κ_max, 1/mm.
    insertion_min, insertion_max : float
        Insertion per stage, mm.
    friction : float
        Friction force per mm of inserted shaft, N/mm, >= 0.
    cutting_force : float
        Tip cutting force, N, >= 0.
    kernel_radius : float
        Radius of the kernel spreading the cutting force, mm.
    """

    entry: FloatArray | None = None
    direction: FloatArray | None = None
    bevel: FloatArray | None = None
    pose: FloatArray | None = None
    max_curvature: float
    insertion_min: float
    insertion_max: float
    friction: float
    cutting_force: float
    kernel_radius: float

    def __post_init__(self) -> None:
        kind = _only_one("needle", {"direction": self.direction is not None, "pose": self.pose is not None})
        if kind == "pose":
            if self.entry is not None or self.bevel is not None:
                raise ValueError(
                    "needle.pose: gives the entry and the bevel; leave needle.entry and needle.bevel out"
                )
            _set(self, "pose", _matrix(self.pose, "needle.pose"))
        else:
            if self.entry is None:
                raise ValueError("needle.entry: missing (give entry and direction, or pose)")
            _set(self, "entry", _vector(self.entry, "needle.entry"))
            direction = _unit(self.direction, "needle.direction")
            _set(self, "direction", direction)
            if self.bevel is not None:
                bevel = _unit(self.bevel, "needle.bevel")
                if float(np.linalg.norm(bevel - (bevel @ direction) * direction)) < 1e-6:
                    raise ValueError("needle.bevel: parallel to needle.direction")
                _set(self, "bevel", bevel)
        _check_actuation(self)

    @property
    def start(self) -> FloatArray:
        """The entry point (3,), mm."""
        return self.pose[:3, 3].copy() if self.pose is not None else np.array(self.entry)

    @property
    def frame(self) -> FloatArray:
        """(3, 3) rotation whose columns are e1 (bevel), e2 = e3 × e1 and e3 (insertion direction)."""
        if self.pose is not None:
            return np.array(self.pose[:3, :3])
        return start_frame(self.direction, self.bevel)


def start_frame(direction: Any, bevel: Any = None) -> FloatArray:
    """The needle's start frame (3, 3), columns e1, e2 = e3 × e1, e3 = ``direction`` (normalised); e1 is
    ``bevel`` (or the world axis least aligned with e3, the first of a tie) made normal to e3."""
    e3 = np.asarray(direction, float) / np.linalg.norm(direction)
    a = np.eye(3)[int(np.argmin(np.abs(e3)))] if bevel is None else np.asarray(bevel, float)
    e1 = a - (a @ e3) * e3
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(e3, e1), e3])


@dataclass(frozen=True, eq=False)
class Region3(_Value):
    """A closed region in the tissue's material coordinates: an obstacle, or the target.

    One of: ``mask`` (NIfTI, > 0 inside or equal to ``label``; its marching-cubes surface at the mask's
    own resolution, every ``surface_step`` voxels), ``surface`` (a closed triangle surface file read by
    meshio), ``cylinder`` (axis end points, with ``radius``) or, for the target only, a sphere
    (``center`` and ``radius``). Messages name the field ``region.*``; a scene renames them.
    """

    name: str
    mask: str | None = None
    label: int | None = None
    surface_step: int = 1
    surface: str | None = None
    cylinder: FloatArray | None = None
    center: FloatArray | None = None
    radius: float | None = None

    def __post_init__(self) -> None:
        _set(self, "name", _string(self.name, "region.name"))
        kind = _only_one(
            "region",
            {"mask": self.mask is not None, "surface": self.surface is not None,
             "cylinder": self.cylinder is not None, "center": self.center is not None},
        )  # fmt: skip
        if kind in ("mask", "surface"):
            _set(self, kind, _path(getattr(self, kind), f"region.{kind}"))
        if self.label is not None:
            if kind != "mask":
                raise ValueError("region.label: only with region.mask")
            _set(self, "label", _label(self.label, "region.label"))
        _set(self, "surface_step", _step(self.surface_step, "region.surface_step"))
        if kind == "cylinder":
            ends = np.array([_vector(p, f"region.cylinder[{i}]") for i, p in enumerate(_pair(self.cylinder))])
            if np.linalg.norm(ends[1] - ends[0]) <= 1e-9:
                raise ValueError("region.cylinder: its two end points coincide")
            ends.flags.writeable = False
            _set(self, "cylinder", ends)
        if kind == "center":
            _set(self, "center", _vector(self.center, "region.center"))
        if kind in ("cylinder", "center"):
            if self.radius is None:
                raise ValueError(
                    f"region.radius: missing (a {'sphere' if kind == 'center' else kind} needs it)"
                )
            _set(self, "radius", _real(self.radius, "region.radius", gt=0))
        elif self.radius is not None:
            raise ValueError(f"region.radius: only with a sphere or a cylinder (this region is a {kind})")

    @property
    def kind(self) -> str:
        """``"mask"``, ``"surface"``, ``"cylinder"`` or ``"sphere"``."""
        for kind in ("mask", "surface", "cylinder"):
            if getattr(self, kind) is not None:
                return kind
        return "sphere"


def _pair(value: Any) -> list[Any]:
    if not isinstance(value, (list, tuple, np.ndarray)) or len(value) != 2:
        raise ValueError(
            f"region.cylinder: must be two end points [[x, y, z], [x, y, z]] (got {_describe(value)})"
        )
    return list(value)


_SECTIONS3 = {"tissue": Tissue3, "needle": Needle3, "uncertainty": Uncertainty}

_PATH_FIELDS = ("masks", "mask", "surface", "mesh")


# --- the scene ----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Scene3(_Value):
    """One 3-D needle-steering problem: tissue, needle, obstacles, target and uncertainty.

    Construction validates every section and, for a box tissue, how they fit (entry on or in the box
    and heading into it, the target and cylinders inside it); the checks against files are made by
    :meth:`simulator_inputs` before it meshes. A violation raises ``ValueError`` naming the TOML path.
    """

    name: str
    tissue: Tissue3
    needle: Needle3
    obstacles: tuple[Region3, ...]
    target: Region3
    uncertainty: Uncertainty = dataclasses.field(default_factory=Uncertainty)

    def __post_init__(self) -> None:
        _set(self, "name", _string(self.name, "name"))
        for key, cls in (*_SECTIONS3.items(), ("target", Region3)):
            if not isinstance(getattr(self, key), cls):
                raise ValueError(f"{key}: must be a {cls.__name__} (got {type(getattr(self, key)).__name__})")
        if not isinstance(self.obstacles, Sequence) or isinstance(self.obstacles, str):
            raise ValueError(f"obstacles: must be a sequence of Region3 (got {_describe(self.obstacles)})")
        _set(self, "obstacles", tuple(self.obstacles))
        names: dict[str, int] = {}
        for i, obstacle in enumerate(self.obstacles):
            if not isinstance(obstacle, Region3):
                raise ValueError(f"obstacles[{i}]: must be a Region3 (got {type(obstacle).__name__})")
            if obstacle.kind == "sphere":
                raise ValueError(
                    f"obstacles[{i}]: an obstacle is a mask, a surface or a cylinder, not a sphere"
                )
            if obstacle.name in names:
                raise ValueError(
                    f"obstacles[{i}].name: {obstacle.name!r} already names obstacles[{names[obstacle.name]}]"
                )
            names[obstacle.name] = i
        if self.target.kind == "cylinder":
            raise ValueError("target: a target is a sphere, a mask or a surface, not a cylinder")
        if self.tissue.kind == "box":
            _check_box_layout(self)

    def __reduce__(self) -> tuple[Any, tuple[dict[str, Any], str]]:
        """Pickled as its :meth:`to_dict` and fingerprint, validated again on load."""
        data = self.to_dict()
        return restored_scene3, (data, toml.fingerprint(data))

    # -- loading

    @classmethod
    def from_dict(
        cls, data: Mapping[str, Any], name: str = "scene", base: str | Path | None = None
    ) -> Scene3:
        """A 3-D scene from a parsed TOML document (``dimension = 3``; tables ``tissue``, ``needle``,
        ``target``, optional ``obstacles`` and ``uncertainty``). ``base`` is the directory relative paths
        are relative to; with it every named file must exist (and paths are held absolute)."""
        _check_keys(
            data,
            "",
            required=("dimension", "tissue", "needle", "target"),
            allowed=("dimension", "kind", "name", "tissue", "needle", "obstacles", "target", "uncertainty"),
        )
        if data["dimension"] != DIMENSION or isinstance(data["dimension"], bool):
            raise ValueError(f"dimension: a 3-D scene has dimension = 3 (got {_describe(data['dimension'])})")
        if data.get("kind", "needle") != "needle":
            raise ValueError(f"kind: a needle scene has kind = 'needle' or none (got {data['kind']!r})")
        sections = {
            key: _build(sec, _resolved(data.get(key, {}), key, base), key) for key, sec in _SECTIONS3.items()
        }
        raw = data.get("obstacles", [])
        if not isinstance(raw, list):
            raise ValueError(f"obstacles: must be an array of tables (got {_describe(raw)})")
        obstacles = tuple(
            _region(_resolved(table, f"obstacles[{i}]", base), f"obstacles[{i}]", f"obstacle{i}")
            for i, table in enumerate(raw)
        )
        target = _region(_resolved(data["target"], "target", base), "target", "target")
        return cls(name=data.get("name", name), obstacles=obstacles, target=target, **sections)

    @classmethod
    def from_toml(cls, path: str | Path) -> Scene3:
        """Load and validate a 3-D TOML scene; its name defaults to the file's stem, relative paths are
        the file's. ValueError messages start with the file name."""
        path = Path(path)
        return _scene3_from_bytes(path.read_bytes(), str(path), path.stem, path.parent)

    @classmethod
    def builtin(cls, name: str) -> Scene3:
        """The 3-D scene ``needle_py/tissue/scenes/{name}.toml`` shipped with the package."""
        if name not in builtin_scene3_names():
            raise ValueError(f"no built-in 3-D scene {name!r} (have: {', '.join(builtin_scene3_names())})")
        resource = resources.files("needle_py.tissue") / "scenes" / f"{name}.toml"
        return _scene3_from_bytes(resource.read_bytes(), f"needle_py/tissue/scenes/{name}.toml", name, None)

    @classmethod
    def from_medrad(
        cls,
        case_dir: str | Path,
        *,
        target: int | Any = 0,
        start: int = 0,
        target_radius: float = 5.0,
        element_size: float = 4.0,
        region_of_interest: float | None = 30.0,
        name: str | None = None,
        **options: Any,
    ) -> Scene3:
        """The scene of a Med-RAD case directory (:func:`read_medrad_case`): the organ's mask with the
        masks holding a target (nodules) as the tissue, the other structures as obstacles, a sphere of
        ``target_radius`` mm at the target point, and the start pose's frame.

        Parameters
        ----------
        case_dir : path
            A case folder (``liver.nii.gz``, ``target1.txt``, ``target1_start1.txt``, ...).
        target : int or (3,)
            Index into the case's targets (sorted by number) or a RAS point, mm.
        start : int
            Index of the start pose: into the poses paired with that target where the case pairs them
            (``targetN_startM.txt``), else into all its ``start*.txt``.
        element_size, region_of_interest : float
            The tissue's cube edge and crop margin around the corridor (None: the whole organ), mm.
        **options
            ``youngs_modulus``, ``poisson_ratio``, ``max_curvature``, ``insertion_min``,
            ``insertion_max``, ``friction``, ``cutting_force``, ``kernel_radius``, ``fixed_band``,
            ``uncertainty`` (a mapping of its fields); the rest are the built-in 3-D scene's.

        The entry is the start pose's translation moved along its insertion direction to the first point
        inside the tissue where it starts outside (Med-RAD's starts lie outside or on the organ).
        """
        case = read_medrad_case(case_dir)
        point, pose = case.choose(target, start)
        default = cls.builtin("block3d")
        allowed = {"youngs_modulus", "poisson_ratio", "fixed_band", "uncertainty", *_NEEDLE_OPTIONS}
        for key in options:
            if key not in allowed:
                raise ValueError(f"{key}: unknown scene option (have {', '.join(sorted(allowed))})")
        in_target = [
            m for m in case.structures if _load_region_volume(m, None, "target").contains(point[None])[0]
        ]
        tissue_masks = (case.organ, *[m for m in case.structures if m in in_target or _is_nodule(m)])
        union = _union(
            [_load_region_volume(m, None, f"tissue.masks[{k}]") for k, m in enumerate(tissue_masks)]
        )
        if not union.contains(point[None])[0]:
            raise ValueError(f"target: {point.tolist()} is outside the tissue of {case.directory}")
        entry = _enter(union, pose[:3, 3], pose[:3, 2], max(float(np.linalg.norm(point - pose[:3, 3])), 1.0))
        moved = np.array(pose)
        moved[:3, 3] = entry
        uncertainty = options.pop("uncertainty", {})
        if region_of_interest is None:
            warnings.warn(
                "region_of_interest: None meshes the whole organ and holds it only on its far side along the "
                "insertion, a small cap: the organ can swing about it (Med-RAD liver Patient1: the target "
                "moved 138 mm under one straight insertion, against 0.19 mm cropped 30 mm and 3.5 mm with "
                "fixed_band 60); crop it (region_of_interest) or hold more of it (fixed_band, mm)",
                UserWarning,
                stacklevel=2,
            )
        tissue = Tissue3(
            masks=tuple(str(m) for m in tissue_masks),
            element_size=element_size,
            region_of_interest=region_of_interest,
            youngs_modulus=options.pop("youngs_modulus", default.tissue.youngs_modulus),
            poisson_ratio=options.pop("poisson_ratio", default.tissue.poisson_ratio),
            fixed_band=options.pop("fixed_band", None),
        )
        needle_values = {k: options.get(k, getattr(default.needle, k)) for k in _NEEDLE_OPTIONS}
        obstacles = tuple(
            Region3(name=_stem(m), mask=str(m)) for m in case.structures if m not in tissue_masks
        )
        return cls(
            name=name or f"{case.directory.parent.name}-{case.directory.name}".lower(),
            tissue=tissue,
            needle=Needle3(pose=moved, **needle_values),
            obstacles=obstacles,
            target=Region3(name="target", center=point, radius=target_radius),
            uncertainty=dataclasses.replace(default.uncertainty, **dict(uncertainty)),
        )

    # -- export

    def to_dict(self) -> dict[str, Any]:
        """The scene as plain TOML-shaped data (``dimension = 3``); :meth:`from_dict` inverts it."""
        return {
            "dimension": DIMENSION,
            "name": self.name,
            "tissue": _plain3(self.tissue),
            "needle": _plain3(self.needle),
            "obstacles": [_plain3(o) for o in self.obstacles],
            "target": _plain3(self.target),
            "uncertainty": _plain3(self.uncertainty),
        }

    def to_toml(self, path: str | Path, comment: str | None = None) -> Path:
        """Write the scene as TOML that :meth:`from_toml` reads back equal, whole or not at all; file
        paths written relative to the file's directory (masks are referenced, never copied)."""
        path = Path(path)
        data = self.to_dict()
        here = os.path.abspath(path.parent)

        def rel(table: dict[str, Any]) -> dict[str, Any]:
            out = dict(table)
            for key in _PATH_FIELDS:
                if key in out:
                    value = out[key]
                    out[key] = (
                        [os.path.relpath(os.path.abspath(v), here) for v in value]
                        if isinstance(value, list)
                        else os.path.relpath(os.path.abspath(value), here)
                    )
            return out

        lines = [f"# {line}".rstrip() for line in (comment.splitlines() if comment else [])]
        lines += [f"dimension = {DIMENSION}", f"name = {toml.toml_value(data['name'])}", ""]
        for key in ("tissue", "needle"):
            lines += [f"[{key}]", *(f"{k} = {toml.toml_value(v)}" for k, v in rel(data[key]).items()), ""]
        for obstacle in data["obstacles"]:
            lines += ["[[obstacles]]", *(f"{k} = {toml.toml_value(v)}" for k, v in rel(obstacle).items()), ""]
        for key in ("target", "uncertainty"):
            lines += [f"[{key}]", *(f"{k} = {toml.toml_value(v)}" for k, v in rel(data[key]).items()), ""]
        write_text(path, "\n".join(lines))
        return path

    def fingerprint(self) -> str:
        """SHA-256 of the canonical JSON of :meth:`to_dict` without the name."""
        return toml.fingerprint(self.to_dict())

    # -- the simulator's inputs

    @property
    def frame(self) -> FloatArray:
        """The needle's start frame (3, 3): columns e1 (bevel), e2 = e3 × e1, e3 (insertion)."""
        return self.needle.frame

    def tissue_mesh(self, coarsening: int = 1) -> TetraMesh:
        """The tetrahedral mesh of the tissue (a box, the masks' cubes cropped to the region of interest,
        or the mesh file), after the checks against the files; with ``coarsening`` > 1 in cubes that
        many times larger, covering it (:func:`~needle_py.tissue.mesh3d.mesh_from_masks`; a box's
        is the same box), a planner's tissue."""
        return _Inputs(self).mesh(coarsening)

    def simulator_inputs(
        self, rigid: bool = False, coarsening: int = 1
    ) -> tuple[FloatArray, IntArray, IntArray, dict[str, Any]]:
        """What the 3-D simulator takes: ``(nodes, tetrahedra, fixed_dofs, config)``, its tissue meshed
        as :meth:`tissue_mesh` with ``coarsening``; above 1 ``config["domain"]`` is the scene's own
        mesh (nodes, tetrahedra), where the tissue ends.

        Returns
        -------
        nodes : (n, 3) float64
            Material coordinates, RAS mm.
        tetrahedra : (m, 4) int64
            Positively oriented.
        fixed_dofs : (k,) int64
            Held dofs ``node * 3 + component``, sorted: all three of every node of the held far side.
        config : dict
            ``entry`` (3,) mm; ``frame`` (3, 3), columns e1 (bevel), e2 = e3 × e1, e3 (insertion), a
            rotation; ``max_curvature`` 1/mm; ``insertion_min``, ``insertion_max``, ``kernel_radius``
            mm; ``nominal`` {the names of :data:`PARAMETER_NAMES_3D`: float}; ``obstacles`` a list of
            (vertices (v, 3) float64, triangles (t, 3) int64), closed, triangles counter-clockwise
            seen from outside; ``target`` ``{"sphere": (center (3,), radius)}`` or ``{"surface":
            (vertices, triangles)}``; ``rigid`` the argument (the tissue does not deform).

        Raises
        ------
        ValueError
            Naming the field: a mask whose grid does not meet the tissue, the entry not on or in the
            tissue or heading out of it, the target outside the tissue, an empty region of interest,
            a mesh beyond the size limits, nothing held; ``coarsening`` not a positive integer, or
            above 1 with a tissue read from a mesh file.
        """
        return _Inputs(self).all(rigid=bool(rigid), coarsening=coarsening)


def builtin_scene3_names() -> list[str]:
    """Names of the 3-D scenes shipped in ``needle_py/tissue/scenes`` (``dimension = 3``), sorted."""
    folder = resources.files("needle_py.tissue") / "scenes"
    return sorted(
        p.name[: -len(".toml")]
        for p in folder.iterdir()
        if p.name.endswith(".toml") and toml.loads(p.read_text()).get("dimension", 2) == DIMENSION
    )


def load_scene(path: str | Path) -> Any:
    """A scene file of either dimension: :class:`Scene3` for ``dimension = 3``, else
    :class:`~needle_py.tissue.scene.Scene`."""
    from .scene import Scene

    path = Path(path)
    data = path.read_bytes()
    try:
        document = toml.loads(data.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: malformed TOML: {err}") from err
    if document.get("dimension", 2) == DIMENSION:
        return _scene3_from_bytes(data, str(path), path.stem, path.parent)
    return Scene.from_toml(path)


def restored_scene3(data: Any, fingerprint: Any) -> Scene3:
    """A pickled :class:`Scene3`: its fingerprint checked, then validated as :meth:`Scene3.from_dict`."""
    _check_pickled(data, fingerprint)
    return Scene3.from_dict(data, name=data["name"])


# --- loading helpers ----------------------------------------------------------------------------------

_NEEDLE_OPTIONS = (
    "max_curvature",
    "insertion_min",
    "insertion_max",
    "friction",
    "cutting_force",
    "kernel_radius",
)


def _scene3_from_bytes(data: bytes, label: str, stem: str, base: Path | None) -> Scene3:
    return _from_toml_bytes(data, label, stem, base, cls=Scene3)  # type: ignore[no-any-return]


def _resolved(table: Any, path: str, base: str | Path | None) -> Any:
    """The table with its file fields made absolute against ``base`` and checked to exist."""
    if base is None or not isinstance(table, Mapping):
        return table
    out = dict(table)
    for key in _PATH_FIELDS:
        value = out.get(key)
        if isinstance(value, str):
            out[key] = _existing(Path(base) / value, f"{path}.{key}")
        elif isinstance(value, list) and all(isinstance(v, str) for v in value):
            out[key] = [_existing(Path(base) / v, f"{path}.{key}[{i}]") for i, v in enumerate(value)]
    return out


def _existing(path: Path, field: str) -> str:
    full = Path(os.path.abspath(path))
    if not full.is_file():
        raise ValueError(f"{field}: no such file: {full}")
    return str(full)


def _region(table: Any, path: str, default_name: str) -> Region3:
    try:
        return _build(Region3, table, path, defaults={"name": default_name})  # type: ignore[no-any-return]
    except ValueError as err:
        message = str(err)
        if message.startswith("region"):
            message = path + message.removeprefix("region")
        raise ValueError(message) from None


def _plain3(section: _Value) -> dict[str, Any]:
    """A section's fields as plain data, None fields and a default ``surface_step`` left out."""
    out = {}
    for f in dataclasses.fields(section):  # type: ignore[arg-type]
        value = getattr(section, f.name)
        if value is None or (f.name == "surface_step" and value == 1):
            continue
        out[f.name] = toml.plain(value)
    return out


def _check_box_layout(scene: Scene3) -> None:
    """A box tissue: the entry on or in it, heading in; the target and cylinders strictly inside."""
    tissue = scene.tissue
    lo, hi = np.asarray(tissue.lo), np.asarray(tissue.hi)
    box = _Box(lo, hi)
    _check_entry(box, scene.needle)
    target = scene.target
    if target.kind == "sphere":
        assert target.center is not None and target.radius is not None
        clearance = box.clearance(np.asarray(target.center)[None])[0]
        if clearance <= 0:
            raise ValueError(f"target.center: outside the tissue box [{lo.tolist()}, {hi.tolist()}]")
        if clearance <= target.radius:
            raise ValueError(
                f"target.radius: the sphere reaches the tissue boundary (centre {clearance:g} mm from it, "
                f"radius {target.radius:g})"
            )
    for i, obstacle in enumerate(scene.obstacles):
        if obstacle.kind == "cylinder":
            assert obstacle.cylinder is not None and obstacle.radius is not None
            if box.clearance(np.asarray(obstacle.cylinder)).min() <= obstacle.radius:
                raise ValueError(f"obstacles[{i}].cylinder: not strictly inside the tissue box")


# --- shapes of the tissue: containment for the checks ------------------------------------------------


class _Box:
    def __init__(self, lo: FloatArray, hi: FloatArray) -> None:
        self.lo, self.hi = lo, hi

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        return self.lo, self.hi

    def clearance(self, points: FloatArray) -> FloatArray:
        """Distance inside the box to its boundary (negative outside)."""
        return np.minimum(points - self.lo, self.hi - points).min(axis=1)

    def contains(self, points: FloatArray) -> NDArray[np.bool_]:
        return self.clearance(points) >= -ENTRY_TOL * float(np.linalg.norm(self.hi - self.lo))

    def extent(self) -> float:
        return float(np.linalg.norm(self.hi - self.lo))


class _Volume:
    def __init__(self, volume: LabelVolume) -> None:
        self.volume = volume
        self._bounds = volume.world_bounds()

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        return self._bounds

    def contains(self, points: FloatArray) -> NDArray[np.bool_]:
        return self.volume.contains(points)

    def extent(self) -> float:
        return float(np.linalg.norm(self._bounds[1] - self._bounds[0]))


class _Mesh:
    def __init__(self, mesh: TetraMesh) -> None:
        self.mesh = mesh
        p = mesh.nodes[mesh.tetrahedra]
        self._origin = p[:, 0]
        self._inverse = np.linalg.inv(np.stack([p[:, k] - p[:, 0] for k in (1, 2, 3)], axis=2))

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        return self.mesh.nodes.min(0), self.mesh.nodes.max(0)

    def contains(self, points: FloatArray) -> NDArray[np.bool_]:
        out = np.zeros(len(points), bool)
        for k, q in enumerate(points):
            b = np.einsum("mij,mj->mi", self._inverse, q - self._origin)
            out[k] = bool(np.any((b >= -1e-9).all(1) & (b.sum(1) <= 1 + 1e-9)))
        return out

    def extent(self) -> float:
        lo, hi = self.bounds()
        return float(np.linalg.norm(hi - lo))


def _check_entry(shape: Any, needle: Needle3, reach: float | None = None) -> None:
    """The entry lies on or in the tissue and the insertion direction goes into it: some point of the
    first ``reach`` mm (default a thousandth of the tissue's extent) along e3 is inside."""
    entry, e3 = needle.start, needle.frame[:, 2]
    size = shape.extent()
    field = "needle.pose" if needle.pose is not None else "needle.entry"
    near = reach if reach is not None else 1e-3 * size
    along = entry + np.linspace(0.0, near, 9)[:, None] * e3
    back = entry - np.linspace(0.0, near, 9)[:, None] * e3
    inside = shape.contains(along)
    if not inside.any() and not shape.contains(back).any():
        raise ValueError(f"{field}: the entry {entry.tolist()} is not on or in the tissue")
    if not inside[1:].any():
        which = "needle.pose" if needle.pose is not None else "needle.direction"
        raise ValueError(
            f"{which}: the insertion direction {e3.tolist()} points out of the tissue at the entry"
        )


def _enter(volume: LabelVolume, start: FloatArray, direction: FloatArray, length: float) -> FloatArray:
    """The first point inside ``volume`` along the ray from ``start`` (``start`` itself if inside), at
    0.1 mm steps over ``length``; ValueError if the ray meets no tissue."""
    s = np.arange(0.0, length, 0.1)
    inside = volume.contains(start + s[:, None] * direction)
    if not inside.any():
        raise ValueError(f"start: the ray from {start.tolist()} along {direction.tolist()} meets no tissue")
    return start + s[int(np.argmax(inside))] * direction  # type: ignore[no-any-return]


def _load_region_volume(path: str | Path, label: int | None, field: str) -> LabelVolume:
    """A NIfTI mask (:func:`~needle_py.tissue.mesh3d.load_mask`), its errors naming ``field``."""
    try:
        volume = load_mask(path, label=label)
    except (FileNotFoundError, ValueError) as err:
        raise ValueError(f"{field}: {err}") from None
    if not volume.mask.any():
        raise ValueError(f"{field}: the mask is empty{'' if label is None else f' (no voxel = {label})'}")
    return volume


def _stem(path: str | Path) -> str:
    return Path(path).name.split(".")[0]


def _index_block(volume: LabelVolume, lo: FloatArray, hi: FloatArray) -> tuple[slice, ...] | None:
    """The block of ``volume``'s voxels (slices) whose centres may lie in the RAS box [lo, hi], or None."""
    corners = np.array(list(product(*zip(lo, hi, strict=True))))
    to_index = np.linalg.inv(volume.affine)
    ijk = corners @ to_index[:3, :3].T + to_index[:3, 3]
    start = np.clip(np.floor(ijk.min(0)).astype(np.int64), 0, volume.mask.shape)
    stop = np.clip(np.ceil(ijk.max(0)).astype(np.int64) + 1, 0, volume.mask.shape)
    if np.any(stop <= start):
        return None
    return tuple(slice(int(a), int(b)) for a, b in zip(start, stop, strict=True))


def _union(volumes: Sequence[LabelVolume]) -> LabelVolume:
    """The union of masks on the first one's grid (the others sampled at its voxel centres, nearest
    voxel, only in the block of its voxels that the other's box covers)."""
    first = volumes[0]
    mask = first.mask.copy()
    for other in volumes[1:]:
        block = _index_block(first, *other.world_bounds())
        if block is None:
            continue
        grid = np.stack(np.meshgrid(*(np.arange(b.start, b.stop) for b in block), indexing="ij"), -1)
        world = grid.reshape(-1, 3) @ first.affine[:3, :3].T + first.affine[:3, 3]
        mask[block] |= other.contains(world).reshape(grid.shape[:3])
    return LabelVolume(mask, first.affine, first.name)


def _cropped(volume: LabelVolume, lo: FloatArray, hi: FloatArray) -> LabelVolume:
    """``volume`` cut to the voxels of the box [lo, hi] (its affine moved to the block's corner), or
    whole if none of its voxels is there: its surface is then that of the mask inside the box, closed
    across the box's faces."""
    block = _index_block(volume, lo, hi)
    if block is None or not volume.mask[block].any():
        return volume
    corner = np.array([b.start for b in block], dtype=np.float64)
    affine = volume.affine.copy()
    affine[:3, 3] = volume.affine[:3, :3] @ corner + volume.affine[:3, 3]
    return LabelVolume(np.ascontiguousarray(volume.mask[block]), affine, volume.name)


def _overlaps(a: tuple[FloatArray, FloatArray], b: tuple[FloatArray, FloatArray]) -> bool:
    return bool(np.all(np.minimum(a[1], b[1]) > np.maximum(a[0], b[0])))


# --- surfaces -----------------------------------------------------------------------------------------


def cylinder_surface(start: Any, end: Any, radius: float, segments: int = CYLINDER_SEGMENTS) -> Surface:
    """A closed triangulated cylinder, mm: ``segments`` quads around the axis from ``start`` to ``end``,
    split into triangles, and two capped fans; triangles counter-clockwise seen from outside."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    axis = (b - a) / np.linalg.norm(b - a)
    u = start_frame(axis)[:, 0]
    v = np.cross(axis, u)
    t = 2 * np.pi * np.arange(segments) / segments
    ring = radius * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)
    vertices = np.vstack([a + ring, b + ring, a, b])
    k = np.arange(segments)
    n = (k + 1) % segments
    top, bottom = 2 * segments, 2 * segments + 1
    side = np.vstack(
        [np.column_stack([k, n, segments + n]), np.column_stack([k, segments + n, segments + k])]
    )
    caps = np.vstack([np.column_stack([np.full(segments, top), n, k]),
                      np.column_stack([np.full(segments, bottom), segments + k, segments + n])])  # fmt: skip
    surface = Surface(vertices, np.vstack([side, caps]).astype(np.int64), "cylinder")
    return _outward(surface)


def _outward(surface: Surface) -> Surface:
    if surface.volume() < 0:
        return Surface(surface.vertices, np.ascontiguousarray(surface.faces[:, ::-1]), surface.name)
    return surface


def edge_counts(triangles: Any) -> NDArray[np.int64]:
    """How many triangles share each undirected edge of ``triangles`` (t, 3): a closed manifold surface
    has every count 2."""
    t = np.asarray(triangles, np.int64)
    edges = np.sort(np.vstack([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return counts  # type: ignore[no-any-return]


def read_surface(path: str | Path, field: str) -> Surface:
    """A closed triangle surface from a file meshio reads (``.stl``, ``.obj``, ``.ply``, ``.vtk``, ...),
    faces turned outward; ValueError naming ``field`` if it has no triangles or is not closed."""
    meshio = _require("meshio")
    try:
        mesh = _read_meshio(meshio, Path(path))
    except (FileNotFoundError, ValueError) as err:
        raise ValueError(f"{field}: {err}") from None
    tris = [np.asarray(c.data, np.int64) for c in mesh.cells if c.type == "triangle"]
    if not tris:
        raise ValueError(f"{field}: {path} has no triangles")
    points = np.asarray(mesh.points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{field}: expected 3-D points, got shape {points.shape}")
    faces = np.concatenate(tris)
    # STL repeats vertices per triangle: merge equal points so that the edges are shared.
    points, inverse = np.unique(points, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    if not np.all(edge_counts(faces) == 2):
        raise ValueError(f"{field}: {path} is not a closed surface (an edge not in exactly two triangles)")
    return _outward(Surface(points, faces, _stem(path)))


# --- the inputs, built in order: read, check, then mesh ----------------------------------------------


class _Inputs:
    """The files of a scene read once, checked, then the mesh and surfaces built."""

    def __init__(self, scene: Scene3) -> None:
        self.scene = scene
        tissue = scene.tissue
        self.volumes: dict[str, LabelVolume] = {}
        self.tet_mesh: TetraMesh | None = None
        if tissue.kind == "box":
            self.shape: Any = _Box(np.asarray(tissue.lo), np.asarray(tissue.hi))
        elif tissue.kind == "masks":
            assert tissue.masks is not None
            volumes = [
                _load_region_volume(m, tissue.label, f"tissue.masks[{k}]") for k, m in enumerate(tissue.masks)
            ]
            for k, v in enumerate(volumes[1:], start=1):
                if not _overlaps(v.world_bounds(), volumes[0].world_bounds()):
                    raise ValueError(f"tissue.masks[{k}]: its grid does not overlap tissue.masks[0]")
            self.tissue_volume = _union(volumes)
            self.shape = _Volume(self.tissue_volume)
        else:
            assert tissue.mesh is not None
            try:
                self.tet_mesh = read_tetra_mesh(tissue.mesh)
            except (FileNotFoundError, ValueError) as err:
                raise ValueError(f"tissue.mesh: {err}") from None
            self.shape = _Mesh(self.tet_mesh)
        self._check()

    def _region_volume(self, region: Region3, field: str) -> LabelVolume:
        assert region.mask is not None
        if field not in self.volumes:
            volume = _load_region_volume(region.mask, region.label, f"{field}.mask")
            if not _overlaps(volume.world_bounds(), self.shape.bounds()):
                raise ValueError(f"{field}.mask: its grid does not overlap the tissue")
            self.volumes[field] = volume
        return self.volumes[field]

    def _check(self) -> None:
        scene = self.scene
        reach = scene.tissue.element_size or 1e-3 * self.shape.extent()
        _check_entry(self.shape, scene.needle, reach=reach if scene.tissue.kind != "box" else None)
        for i, obstacle in enumerate(scene.obstacles):
            if obstacle.kind == "mask":
                self._region_volume(obstacle, f"obstacles[{i}]")
        target = scene.target
        if target.kind == "sphere":
            assert target.center is not None
            if not self.shape.contains(np.asarray(target.center)[None])[0]:
                raise ValueError(f"target.center: {target.center.tolist()} is outside the tissue")
        elif target.kind == "mask":
            volume = self._region_volume(target, "target")
            centre = np.argwhere(volume.mask).mean(0) @ volume.affine[:3, :3].T + volume.affine[:3, 3]
            if (
                not _overlaps(volume.world_bounds(), self.shape.bounds())
                or not self.shape.contains(centre[None])[0]
            ):
                raise ValueError("target.mask: the target's centre is outside the tissue")
        self.roi = self._region_of_interest()

    def _region_of_interest(self) -> tuple[FloatArray, FloatArray] | None:
        tissue = self.scene.tissue
        if tissue.region_of_interest is None:
            return None
        entry = self.scene.needle.start
        goal = self._target_centre()
        margin = tissue.region_of_interest
        lo = np.minimum(entry, goal) - margin
        hi = np.maximum(entry, goal) + margin
        t_lo, t_hi = self.shape.bounds()
        if np.any(np.minimum(hi, t_hi) <= np.maximum(lo, t_lo)):
            raise ValueError(
                f"tissue.region_of_interest: the box [{lo.tolist()}, {hi.tolist()}] mm meets no tissue"
            )
        return lo, hi

    def _target_centre(self) -> FloatArray:
        target = self.scene.target
        if target.kind == "sphere":
            return np.asarray(target.center)
        return self.target_surface().vertices.mean(0)  # type: ignore[no-any-return]

    def target_surface(self) -> Surface:
        target = self.scene.target
        if target.kind == "surface":
            assert target.surface is not None
            surface = read_surface(target.surface, "target.surface")
            if not self.shape.contains(surface.vertices.mean(0)[None])[0]:
                raise ValueError("target.surface: the target's centre is outside the tissue")
            return surface
        return mask_surface(self._region_volume(target, "target"), step_size=target.surface_step)

    def mesh(self, coarsening: int = 1) -> TetraMesh:
        tissue = self.scene.tissue
        factor = integer("coarsening", coarsening, minimum=1)
        if self.tet_mesh is not None:
            if factor > 1:
                raise ValueError(
                    f"coarsening: a tissue read from a mesh file is not made of cubes to merge (got {factor}); "
                    "use 1"
                )
            return self.tet_mesh
        assert tissue.element_size is not None
        if tissue.kind == "box":
            lo, hi = np.asarray(tissue.lo), np.asarray(tissue.hi)
            if self.roi is not None:
                lo, hi = np.maximum(lo, self.roi[0]), np.minimum(hi, self.roi[1])
            return _named(lambda: box_mesh(lo, hi, factor * tissue.element_size))  # type: ignore[operator]
        entry = np.asarray(self.scene.needle.start, dtype=np.float64)[None, :]
        return _named(
            lambda: mesh_from_masks(
                self.tissue_volume,
                tissue.element_size,  # type: ignore[arg-type]
                (),
                self.roi,
                entry,
                coarsening=factor,
            )
        )

    def surfaces(self, mesh: TetraMesh) -> list[Surface]:
        """The obstacles' closed surfaces; a mask's only within the mesh's box grown by one element
        (beyond it the needle has left the tissue), closed across the box's faces."""
        grow = self.scene.tissue.element_size or 1.0
        lo, hi = mesh.nodes.min(0) - grow, mesh.nodes.max(0) + grow
        out = []
        for i, obstacle in enumerate(self.scene.obstacles):
            if obstacle.kind == "mask":
                volume = _cropped(self._region_volume(obstacle, f"obstacles[{i}]"), lo, hi)
                out.append(mask_surface(volume, obstacle.surface_step))
            elif obstacle.kind == "surface":
                assert obstacle.surface is not None
                out.append(read_surface(obstacle.surface, f"obstacles[{i}].surface"))
            else:
                assert obstacle.cylinder is not None and obstacle.radius is not None
                out.append(cylinder_surface(obstacle.cylinder[0], obstacle.cylinder[1], obstacle.radius))
        return out

    def all(self, rigid: bool, coarsening: int = 1) -> tuple[FloatArray, IntArray, IntArray, dict[str, Any]]:
        scene = self.scene
        mesh = self.mesh(coarsening)
        nodes = held_far_side(
            mesh, scene.needle.frame[:, 2], scene.tissue.fixed_band, box=scene.tissue.kind == "box"
        )
        fixed = (3 * nodes[:, None] + np.arange(3)).ravel().astype(np.int64)
        target = scene.target
        if target.kind == "sphere":
            assert target.center is not None and target.radius is not None
            target_config: dict[str, Any] = {"sphere": (np.array(target.center), float(target.radius))}
        else:
            surface = self.target_surface()
            target_config = {"surface": (surface.vertices, surface.faces)}
        n = scene.needle
        config = {
            "entry": n.start,
            "frame": n.frame,
            "max_curvature": n.max_curvature,
            "insertion_min": n.insertion_min,
            "insertion_max": n.insertion_max,
            "kernel_radius": n.kernel_radius,
            "nominal": nominal_parameters(scene),
            "obstacles": [(s.vertices, s.faces) for s in self.surfaces(mesh)],
            "target": target_config,
            "rigid": rigid,
        }
        if coarsening != 1:
            fine = self.mesh()
            config["domain"] = (
                np.ascontiguousarray(fine.nodes, np.float64),
                np.ascontiguousarray(fine.tetrahedra, np.int64),
            )
        return (
            np.ascontiguousarray(mesh.nodes, np.float64),
            np.ascontiguousarray(mesh.tetrahedra, np.int64),
            fixed,
            config,
        )


def _named(build: Any) -> TetraMesh:
    """The mesh ``build()`` makes, its ValueErrors' fields named as the scene's ``tissue.*``."""
    try:
        return build()  # type: ignore[no-any-return]
    except ValueError as err:
        message = str(err)
        raise ValueError(message if message.startswith("tissue.") else f"tissue.{message}") from None


def nominal_parameters(scene: Scene3) -> dict[str, float]:
    """The scene's nominal parameters by :data:`PARAMETER_NAMES_3D` (the actuation errors' are 0)."""
    return {
        "youngs_modulus": scene.tissue.youngs_modulus,
        "poisson_ratio": scene.tissue.poisson_ratio,
        "friction": scene.needle.friction,
        "cutting_force": scene.needle.cutting_force,
        "insertion_error": 0.0,
        "curvature_error_1": 0.0,
        "curvature_error_2": 0.0,
    }


# --- the held far side --------------------------------------------------------------------------------

#: The four faces of a tetrahedron, each with the node opposite it.
_TET_FACES = np.array([[1, 2, 3, 0], [0, 3, 2, 1], [0, 1, 3, 2], [0, 2, 1, 3]])


def boundary_faces(mesh: TetraMesh) -> tuple[IntArray, FloatArray]:
    """The faces of ``mesh`` in one tetrahedron only, (f, 3) node indices, and their unit outward
    normals (f, 3)."""
    tets = mesh.tetrahedra
    faces = tets[:, _TET_FACES[:, :3]].reshape(-1, 3)
    opposite = tets[:, _TET_FACES[:, 3]].reshape(-1)
    _, index, counts = np.unique(np.sort(faces, axis=1), axis=0, return_index=True, return_counts=True)
    once = index[counts == 1]
    faces, opposite = faces[once], opposite[once]
    p = mesh.nodes[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    # Outward: away from the tetrahedron's fourth node.
    flip = np.einsum("ij,ij->i", normal, mesh.nodes[opposite] - p[:, 0]) > 0
    normal[flip] *= -1
    return faces, normal


def held_far_side(
    mesh: TetraMesh, direction: Any, band: float | None = None, *, box: bool = False
) -> IntArray:
    """The nodes held on the tissue's far side as seen along ``direction`` (sorted): of the boundary
    faces whose outward normal is within 60° of the direction, those whose nodes all lie within
    ``band`` mm (default a tenth of the tissue's depth) of its farthest point. For a box (``box``), its
    whole face whose normal is closest to the direction.

    Raises
    ------
    ValueError
        ``tissue.fixed_band`` if no face qualifies.
    """
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    faces, normal = boundary_faces(mesh)
    cosine = normal @ d
    facing = cosine >= math.cos(HOLD_ANGLE) - 1e-12
    if box:
        # The box's faces are its boundary triangles grouped by normal; the one most along d is held.
        best = cosine.max()
        chosen = facing & (cosine >= best - 1e-9)
    else:
        depth = mesh.nodes @ d
        width = 0.1 * float(depth.max() - depth.min()) if band is None else float(band)
        far = depth >= depth.max() - width - 1e-9 * max(1.0, float(np.abs(depth).max()))
        chosen = facing & far[faces].all(axis=1)
    if not chosen.any():
        raise ValueError(
            "tissue.fixed_band: nothing is held: no boundary face within the band of the far side faces "
            "within 60° of the insertion direction (widen tissue.fixed_band)"
        )
    return np.unique(faces[chosen]).astype(np.int64)


# --- Med-RAD cases ------------------------------------------------------------------------------------

#: Organ masks of Med-RAD cases, by file stem.
MEDRAD_ORGANS = ("liver", "brain", "pleuralBoundary", "lungs", "prostate", "kidney")


@dataclass(frozen=True)
class MedradCase:
    """A Med-RAD case directory as read: its organ mask, other structures' masks, targets and poses.

    Attributes
    ----------
    directory : Path
    organ : Path
        The organ's mask (a file stem of :data:`MEDRAD_ORGANS`).
    structures : tuple of Path
        The other ``.nii``/``.nii.gz`` masks, sorted.
    targets : dict of int to (3,)
        RAS target points by number (``target.txt`` is 1).
    starts : dict of (int or None, int) to (4, 4)
        Start poses by (target number or None, start number): ``targetN_startM.txt`` is (N, M),
        ``startM.txt`` (None, M).
    """

    directory: Path
    organ: Path
    structures: tuple[Path, ...]
    targets: dict[int, FloatArray]
    starts: dict[tuple[int | None, int], FloatArray]

    def choose(self, target: Any, start: int) -> tuple[FloatArray, FloatArray]:
        """The target point (3,) and start pose (4, 4) of ``target`` (an index into the sorted target
        numbers, or a RAS point) and ``start`` (an index into the poses paired with that target, or all
        the unpaired ones)."""
        numbers = sorted(self.targets)
        if isinstance(target, (int, np.integer)) and not isinstance(target, bool):
            if not 0 <= target < len(numbers):
                raise ValueError(f"target: index {target} out of range (the case has {len(numbers)} targets)")
            number: int | None = numbers[int(target)]
            point = self.targets[numbers[int(target)]]
        else:
            point = _vector(target, "target")
            number = None
        poses = self._poses(number)
        if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or not 0 <= start < len(poses):
            raise ValueError(
                f"start: must be an index in [0, {len(poses) - 1}] of {len(poses)} start poses (got {start!r})"
            )
        return point, self.starts[poses[int(start)]]

    def _poses(self, number: int | None) -> list[tuple[int | None, int]]:
        """The start poses of target ``number`` (None: a target given as a point): those paired with
        it, else the unpaired ones, else all."""
        paired = sorted(k for k in self.starts if k[0] is not None and k[0] == number)
        poses = paired or sorted((k for k in self.starts if k[0] is None), key=lambda k: k[1])
        return poses or sorted(self.starts, key=lambda k: (k[0] or 0, k[1]))

    def pairs(self) -> list[tuple[int, int]]:
        """Every (target, start) index pair :meth:`choose` takes, targets in number order."""
        return [(i, j) for i, n in enumerate(sorted(self.targets)) for j in range(len(self._poses(n)))]


def _numbers(path: Path, count: int, field: str) -> FloatArray:
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{field}: cannot read {count} numbers from {path} ({err})") from None
    if values.size != count or not np.isfinite(values).all():
        raise ValueError(f"{field}: {path} must hold {count} finite numbers (got {values.size})")
    return values


def read_medrad_case(case_dir: str | Path) -> MedradCase:
    """Read a Med-RAD case directory: ``*.nii.gz`` masks, ``target*.txt`` (3 numbers, RAS mm) and
    ``*start*.txt`` (a 4x4 RAS pose, whitespace-separated), checked.

    Raises
    ------
    ValueError
        ``case_dir`` not a directory, without an organ mask, targets or start poses; a file that
        does not parse (``target``, ``start``: naming the file); a pose that is not a rotation.
    """
    directory = Path(case_dir)
    if not directory.is_dir():
        raise ValueError(f"case_dir: not a directory: {directory}")
    masks = sorted(p for p in directory.iterdir() if p.name.endswith((".nii", ".nii.gz")))
    organs = [p for p in masks if _stem(p) in MEDRAD_ORGANS]
    if len(organs) != 1:
        raise ValueError(
            f"case_dir: expected one organ mask ({', '.join(MEDRAD_ORGANS)}) in {directory}, found "
            f"{[p.name for p in organs] or 'none'}"
        )
    import re

    targets: dict[int, FloatArray] = {}
    starts: dict[tuple[int | None, int], FloatArray] = {}
    for p in sorted(directory.glob("*.txt")):
        if m := re.fullmatch(r"target(\d*)\.txt", p.name):
            targets[int(m.group(1) or 1)] = _numbers(p, 3, "target")
        elif m := re.fullmatch(r"(?:target(\d*)_)?start(\d*)\.txt", p.name):
            key = (int(m.group(1) or 1) if m.group(1) is not None else None, int(m.group(2) or 1))
            starts[key] = _matrix(_numbers(p, 16, "start").reshape(4, 4), f"start ({p.name})")
    if not targets:
        raise ValueError(f"case_dir: no target*.txt in {directory}")
    if not starts:
        raise ValueError(f"case_dir: no start*.txt in {directory}")
    return MedradCase(directory, organs[0], tuple(p for p in masks if p != organs[0]), targets, starts)


def _is_nodule(path: Path) -> bool:
    return _stem(path).lower().startswith(("nodule", "tumor", "tumour", "lesion"))
