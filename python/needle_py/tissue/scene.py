"""The scene: tissue, needle, obstacles, target and uncertainty of one steering problem (model §3).

A scene is plain, immutable data. It is written as TOML (the default scene ships in
``needle_py/tissue/scenes/default.toml``) and validated once, at construction: every bad value raises
``ValueError`` with a message that starts with the value's TOML path, e.g.
``"tissue.poisson_ratio: must be < 0.5 (got 0.5)"``.

Units (model §2): lengths mm, forces N per mm of slice thickness, stresses MPa, angles rad, heading from
+x counter-clockwise. Polygons are ``(n, 2)`` float64 arrays in reference (material) coordinates, vertices
listed once each in either orientation; edge ``i`` joins vertex ``i`` to vertex ``(i + 1) % n``.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

import needle_py._core as _core

from .._util import geometry as geo
from .._util import toml
from .._util.files import write_text
from .._util.sealed import Sealed
from .anatomy import LabelOutlines, TissueMesh, outlines_from_labels

FloatArray = NDArray[np.float64]

#: Largest mesh the validator lets through, in estimated nodes (see :attr:`Tissue.estimated_node_count`):
#: the core's limit, which its mesher and every mesh it accepts obey too.
MAX_MESH_NODES: int = _core.MAX_NODES

#: How close ``needle.entry`` must be to the tissue boundary, relative to the tissue's extent.
ENTRY_TOL = 1e-6


# --- value checks: each returns the converted value or raises ValueError naming `path` -------------------


def _describe(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"


def _is_real(value: Any) -> bool:
    # bool is an int subclass; a TOML `true` where a number goes is a mistake, not 1.
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


def _real(
    value: Any,
    path: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> float:
    if not _is_real(value):
        raise ValueError(f"{path}: must be a number (got {_describe(value)})")
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{path}: must be finite (got {x})")
    for op, bound, holds in (
        (">", gt, operator.gt),
        (">=", ge, operator.ge),
        ("<", lt, operator.lt),
        ("<=", le, operator.le),
    ):
        if bound is not None and not holds(x, bound):
            raise ValueError(f"{path}: must be {op} {bound:g} (got {x:g})")
    return x


def _heading(value: Any, path: str) -> float:
    """An angle in radians within [-π, π]; a value that reads as degrees is refused with its radian value."""
    x = _real(value, path)
    if abs(x) > math.pi:
        hint = f"; if {x:g} is degrees, that is {math.radians(x):.6g} rad" if abs(x) <= 360 else ""
        raise ValueError(f"{path}: must be within [-π, π], headings are in radians (got {x:g}{hint})")
    return x


def _string(value: Any, path: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{path}: must be a non-empty string (got {_describe(value)})")
    return value


def _nested_floats(value: Any, path: str) -> Any:
    if isinstance(value, (list, tuple)):
        return [_nested_floats(v, f"{path}[{i}]") for i, v in enumerate(value)]
    if not _is_real(value):
        raise ValueError(f"{path}: must be a number (got {_describe(value)})")
    return float(value)


def _array(value: Any, path: str, ndim: int, what: str) -> FloatArray:
    """A read-only float64 copy of `value`, which must be an array of `ndim` dims of finite numbers."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ValueError(f"{path}: must be {what} of numbers (got dtype {value.dtype})")
        arr = value.astype(np.float64)
    else:
        try:
            arr = np.array(_nested_floats(value, path), dtype=np.float64)
        except ValueError as err:
            if str(err).startswith(path):
                raise
            raise ValueError(f"{path}: must be {what} (got a ragged list)") from None
    if arr.ndim != ndim or (ndim == 1 and arr.shape != (2,)) or (ndim == 2 and arr.shape[1:] != (2,)):
        raise ValueError(f"{path}: must be {what} (got shape {arr.shape})")
    if not np.isfinite(arr).all():
        index = tuple(np.argwhere(~np.isfinite(arr))[0])
        raise ValueError(f"{path}{''.join(f'[{i}]' for i in index)}: must be finite (got {arr[index]})")
    arr.flags.writeable = False
    return arr


def _point(value: Any, path: str) -> FloatArray:
    return _array(value, path, 1, "a point [x, y]")


def _polygon(value: Any, path: str) -> FloatArray:
    """A simple polygon of non-zero area, each vertex listed once."""
    poly = _array(value, path, 2, "a list of [x, y] vertices")
    n = len(poly)
    if n < 3:
        raise ValueError(f"{path}: must have at least 3 vertices (got {n})")
    tol = geo.REL_TOL * geo.extent(poly)
    step = np.hypot(*(np.roll(poly, -1, axis=0) - poly).T)
    if step[-1] <= tol:
        raise ValueError(f"{path}: last vertex repeats the first; list each vertex once")
    if (step <= tol).any():
        k = int(np.flatnonzero(step <= tol)[0])
        raise ValueError(f"{path}: vertices {k} and {k + 1} coincide")
    # A simple polygon has zero area only if its vertices are collinear; a self-intersecting one (a bow
    # tie) can have zero signed area too, and is reported as what it is.
    if geo.max_distance_from_line(poly) <= tol:
        raise ValueError(f"{path}: zero area (all vertices on one line)")
    pair = geo.self_intersection(poly)
    if pair is not None:
        raise ValueError(f"{path}: self-intersecting (edges {pair[0]} and {pair[1]} meet)")
    return poly


def _edge_indices(value: Any, path: str, n_edges: int) -> tuple[int, ...]:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{path}: must be a list of edge indices (got {_describe(value)})")
    if not value:
        raise ValueError(f"{path}: must not be empty (the tissue must be held somewhere)")
    seen: set[int] = set()
    for v in value:
        if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)):
            raise ValueError(f"{path}: edge indices must be integers (got {_describe(v)})")
        if not 0 <= v < n_edges:
            raise ValueError(f"{path}: edge {v} out of range (the polygon has edges 0..{n_edges - 1})")
        if v in seen:
            raise ValueError(f"{path}: edge {v} listed twice")
        seen.add(int(v))
    return tuple(sorted(seen))


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)  # frozen dataclasses store their converted fields this way


# --- the sections -------------------------------------------------------------------------------------


def _key(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return (value.shape, value.tobytes())
    if isinstance(value, tuple):
        return tuple(_key(v) for v in value)
    if isinstance(value, _Value):
        return value._key()
    return value


class _Value(Sealed):
    """Equality and hashing by value for frozen dataclasses that hold numpy arrays."""

    def _key(self) -> tuple[Any, ...]:
        return tuple(_key(getattr(self, f.name)) for f in dataclasses.fields(self))  # type: ignore[arg-type]

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())


@dataclass(frozen=True, eq=False)
class Tissue(_Value):
    """The tissue slice: outer boundary, mesh resolution, fixed boundary and material means.

    Parameters
    ----------
    polygon : (n, 2)
        Outer boundary in reference coordinates, mm; either orientation.
    element_size : float
        Target mesh edge length, mm, > 0.
    fixed_edges : tuple of int
        Indices of the polygon edges held fixed (Dirichlet), sorted; edge ``i`` joins vertex ``i`` to
        vertex ``(i + 1) % n``.
    youngs_modulus : float
        Mean Young's modulus E, MPa, > 0.
    poisson_ratio : float
        Mean Poisson ratio ν in (-1, 0.5); plane strain.
    mesh : str or None
        A mesh file (gmsh ``.msh``, VTK, ... read by :func:`needle_py.tissue.anatomy.read_mesh`) the simulator
        uses instead of meshing ``polygon``, which it should cover; None to mesh the polygon. A relative
        path in a TOML file is relative to that file; a loaded scene holds it absolute.
    """

    polygon: FloatArray
    element_size: float
    fixed_edges: tuple[int, ...]
    youngs_modulus: float
    poisson_ratio: float
    mesh: str | None = None

    def __post_init__(self) -> None:
        polygon = _polygon(self.polygon, "tissue.polygon")
        _set(self, "polygon", polygon)
        h = _real(self.element_size, "tissue.element_size", gt=0)
        half_diagonal = 0.5 * geo.extent(polygon)
        if h > half_diagonal:
            raise ValueError(
                f"tissue.element_size: must be <= half the tissue's bounding-box diagonal "
                f"({half_diagonal:g} mm) (got {h:g})"
            )
        _set(self, "element_size", h)
        # A mesh file is not meshed: its own node and triangle counts are checked (read_mesh, the core).
        if self.mesh is None and self.estimated_node_count > MAX_MESH_NODES:
            raise ValueError(
                f"tissue.element_size: too small, the mesh would have about {self.estimated_node_count:,} "
                f"nodes (limit {MAX_MESH_NODES:,}) (got {h:g})"
            )
        _set(self, "fixed_edges", _edge_indices(self.fixed_edges, "tissue.fixed_edges", len(polygon)))
        _set(self, "youngs_modulus", _real(self.youngs_modulus, "tissue.youngs_modulus", gt=0))
        _set(self, "poisson_ratio", _real(self.poisson_ratio, "tissue.poisson_ratio", gt=-1, lt=0.5))
        if self.mesh is not None:
            _set(
                self,
                "mesh",
                _string(str(self.mesh) if isinstance(self.mesh, Path) else self.mesh, "tissue.mesh"),
            )

    @property
    def area(self) -> float:
        """Area of the tissue polygon, mm²."""
        return abs(geo.signed_area(self.polygon))

    @property
    def estimated_node_count(self) -> int:
        """Nodes the mesher makes: about 1.9 A / h² (30° refinement with triangles of at most the
        area of an equilateral one of side ``element_size``; measured on the default scene)."""
        return int(1.9 * self.area / self.element_size**2)


@dataclass(frozen=True, eq=False)
class Needle(_Value):
    """The bevel-tip needle and its actuation (model §4).

    Parameters
    ----------
    entry : (2,)
        Entry point on the tissue boundary, mm.
    heading : float
        Initial heading, rad from +x counter-clockwise; must point into the tissue.
    max_curvature : float
        κ_max, 1/mm, > 0; the command c ∈ [-1, 1] gives curvature c κ_max.
    insertion_min, insertion_max : float
        Insertion length per stage [δ_min, δ_max], mm, 0 < δ_min <= δ_max.
    friction : float
        μ_f, friction force per unit inserted length, N/mm², >= 0.
    cutting_force : float
        F_c, tip cutting force, N/mm, >= 0.
    kernel_radius : float
        r_c, radius of the kernel that spreads F_c around the tip, mm, > 0.
    """

    entry: FloatArray
    heading: float
    max_curvature: float
    insertion_min: float
    insertion_max: float
    friction: float
    cutting_force: float
    kernel_radius: float

    def __post_init__(self) -> None:
        _set(self, "entry", _point(self.entry, "needle.entry"))
        _set(self, "heading", _heading(self.heading, "needle.heading"))
        _check_actuation(self)

    @property
    def direction(self) -> FloatArray:
        """Unit vector ``(2,)`` of the initial heading."""
        return np.array([math.cos(self.heading), math.sin(self.heading)])


def _check_actuation(needle: Any) -> None:
    """The needle's curvature, insertion range, friction, cutting force and kernel radius (2-D and
    3-D alike: only their units differ), converted in place."""
    _set(needle, "max_curvature", _real(needle.max_curvature, "needle.max_curvature", gt=0))
    lo = _real(needle.insertion_min, "needle.insertion_min", gt=0)
    hi = _real(needle.insertion_max, "needle.insertion_max", gt=0)
    if lo > hi:
        raise ValueError(f"needle.insertion_min: must be <= needle.insertion_max (got {lo:g} > {hi:g})")
    _set(needle, "insertion_min", lo)
    _set(needle, "insertion_max", hi)
    _set(needle, "friction", _real(needle.friction, "needle.friction", ge=0))
    _set(needle, "cutting_force", _real(needle.cutting_force, "needle.cutting_force", ge=0))
    _set(needle, "kernel_radius", _real(needle.kernel_radius, "needle.kernel_radius", gt=0))


@dataclass(frozen=True, eq=False)
class Obstacle(_Value):
    """A region the needle must not enter: a simple polygon ``(n, 2)`` strictly inside the tissue, mm.

    Validation messages name the polygon ``obstacle.polygon``; a scene renames them ``obstacles[i]``.
    """

    name: str
    polygon: FloatArray

    def __post_init__(self) -> None:
        _set(self, "name", _string(self.name, "obstacle.name"))
        _set(self, "polygon", _polygon(self.polygon, "obstacle.polygon"))


@dataclass(frozen=True, eq=False)
class Target(_Value):
    """The region to reach: a disc (``center`` and ``radius``) or a polygon, never both.

    Parameters
    ----------
    center : (2,) or None
        Disc centre, mm; None for a polygon target (see :attr:`centroid`).
    radius : float or None
        Disc radius, mm, > 0; None for a polygon target.
    polygon : (m, 2) or None
        Simple polygon, mm; None for a disc target.
    """

    center: FloatArray | None = None
    radius: float | None = None
    polygon: FloatArray | None = None

    def __post_init__(self) -> None:
        if self.polygon is not None:
            if self.center is not None or self.radius is not None:
                raise ValueError("target: give either center and radius (a disc) or polygon, not both")
            _set(self, "polygon", _polygon(self.polygon, "target.polygon"))
            return
        if self.center is None:
            raise ValueError("target.center: missing (give center and radius for a disc, or polygon)")
        if self.radius is None:
            raise ValueError("target.radius: missing (a disc target needs center and radius)")
        _set(self, "center", _point(self.center, "target.center"))
        _set(self, "radius", _real(self.radius, "target.radius", gt=0))

    @property
    def is_disc(self) -> bool:
        """True for a disc target, False for a polygon."""
        return self.polygon is None

    @property
    def centroid(self) -> FloatArray:
        """The disc centre, or the area centroid of the polygon; ``(2,)``, mm."""
        return self.center if self.polygon is None else geo.centroid(self.polygon)  # type: ignore[return-value]

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Which points lie in the target (the disc is closed).

        Parameters
        ----------
        points : (k, 2) or (2,)

        Returns
        -------
        (k,) bool, or a 0-d bool array for a single point.
        """
        pts = np.asarray(points, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        if self.polygon is None:
            assert self.center is not None and self.radius is not None  # a disc (__post_init__)
            inside = np.hypot(*(flat - self.center).T) <= self.radius
        else:
            inside = geo.points_in_polygon(flat, self.polygon)
        return inside.reshape(pts.shape[:-1])

    def margin(self, points: ArrayLike) -> NDArray[np.float64]:
        """The target margin of points: their signed distance inside the target, mm — positive
        inside, negative outside, 0 on the boundary (disc: radius − distance to the centre; polygon:
        distance to the nearest edge, signed by :meth:`contains`).

        Parameters
        ----------
        points : (k, 2) or (2,)

        Returns
        -------
        (k,), or a 0-d array for a single point.
        """
        pts = np.asarray(points, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        if self.polygon is None:
            assert self.center is not None and self.radius is not None  # a disc (__post_init__)
            margin = self.radius - np.hypot(*(flat - self.center).T)
        else:
            margin = geo.signed_distance_inside(flat, self.polygon)
        return margin.reshape(pts.shape[:-1])

    @property
    def deepest_point(self) -> FloatArray:
        """The point of largest :meth:`margin`, ``(2,)``, mm: the disc centre, or the polygon's pole of
        inaccessibility (which the centroid of a non-convex polygon need not be, nor even lie inside)."""
        if self.polygon is None:
            return self.center  # type: ignore[return-value]
        return geo.pole_of_inaccessibility(self.polygon)


@dataclass(frozen=True, eq=False)
class Uncertainty(_Value):
    """Spread of the uncertain parameters S around their nominal values (model §3); all >= 0.

    Parameters
    ----------
    log_sigma_youngs_modulus, log_sigma_friction, log_sigma_cutting_force : float
        Standard deviations of ln E, ln μ_f, ln F_c (log-normal, nominal value as median).
    sigma_poisson_ratio : float
        Standard deviation of ν (normal); 0 keeps ν fixed.
    sigma_insertion : float
        Standard deviation of the relative insertion error e_δ, drawn anew each stage.
    sigma_curvature : float
        Standard deviation of the curvature error e_κ, 1/mm, drawn anew each stage.
    imaging_noise : float
        Standard deviation per axis of the tip position measurement, mm.
    initial_position : float
        Standard deviation per axis of the initial tip position, mm.
    initial_heading : float
        Standard deviation of the initial heading, rad.
    """

    log_sigma_youngs_modulus: float = 0.2
    sigma_poisson_ratio: float = 0.0
    log_sigma_friction: float = 0.25
    log_sigma_cutting_force: float = 0.25
    sigma_insertion: float = 0.05
    sigma_curvature: float = 0.002
    imaging_noise: float = 0.5
    initial_position: float = 0.3
    initial_heading: float = math.radians(1.0)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _set(self, f.name, _real(getattr(self, f.name), f"uncertainty.{f.name}", ge=0))


_SECTIONS = {"tissue": Tissue, "needle": Needle, "target": Target, "uncertainty": Uncertainty}


#: The ``kind`` a needle scene file may state (it is the default; see ``needle-plan run``).
NEEDLE_KIND = "needle"


# --- the scene ----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Scene(_Value):
    """One needle-steering problem: tissue, needle, obstacles, target and uncertainty.

    Constructing a scene validates each section and how they fit together (entry on the boundary and
    heading into the tissue, obstacles strictly inside and disjoint, target strictly inside and clear
    of the obstacles); a violation raises ``ValueError`` naming the TOML path of the field.
    """

    name: str
    tissue: Tissue
    needle: Needle
    obstacles: tuple[Obstacle, ...]
    target: Target
    uncertainty: Uncertainty = dataclasses.field(default_factory=Uncertainty)

    def __post_init__(self) -> None:
        _set(self, "name", _string(self.name, "name"))
        for key, cls in _SECTIONS.items():
            if not isinstance(getattr(self, key), cls):
                raise ValueError(f"{key}: must be a {cls.__name__} (got {type(getattr(self, key)).__name__})")
        if not isinstance(self.obstacles, Sequence) or isinstance(self.obstacles, str):
            raise ValueError(f"obstacles: must be a sequence of Obstacle (got {_describe(self.obstacles)})")
        _set(self, "obstacles", tuple(self.obstacles))
        for i, obstacle in enumerate(self.obstacles):
            if not isinstance(obstacle, Obstacle):
                raise ValueError(f"obstacles[{i}]: must be an Obstacle (got {type(obstacle).__name__})")
        _check_layout(self)

    def __reduce__(self) -> tuple[Any, tuple[dict[str, Any], str]]:
        """Pickled as its :meth:`to_dict` and fingerprint: on load (:func:`restored_scene`) the
        fingerprint is checked and the scene validated again, so an edited pickle is a ValueError,
        never a scene the constructor would refuse."""
        data = self.to_dict()
        return restored_scene, (data, toml.fingerprint(data))

    # -- loading

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], name: str = "scene", base: str | Path | None = None) -> Scene:
        """Build a scene from the parsed TOML document ``data``.

        Parameters
        ----------
        data : mapping
            Tables ``tissue``, ``needle``, ``target`` (required), ``obstacles`` (array of tables) and
            ``uncertainty`` (optional), and an optional string ``name``.
        name : str
            Name used when ``data`` has none.
        base : str or Path, optional
            Directory a relative ``tissue.mesh`` is relative to (the TOML file's); the file must exist.
            Without it the path is kept as given.
        """
        _check_keys(
            data,
            "",
            required=("tissue", "needle", "target"),
            allowed=("dimension", "kind", "name", "tissue", "needle", "obstacles", "target", "uncertainty"),
        )
        dimension = data.get("dimension", 2)
        if dimension == 3 and not isinstance(dimension, bool):
            raise ValueError(
                "dimension: 3 is a 3-D scene; read it with needle_py.tissue.load_scene or Scene3.from_toml"
            )
        if dimension != 2 or isinstance(dimension, bool):
            raise ValueError(f"dimension: a 2-D scene has dimension = 2 or none (got {_describe(dimension)})")
        if data.get("kind", NEEDLE_KIND) != NEEDLE_KIND:
            raise ValueError(
                f"kind: a needle scene has kind = {NEEDLE_KIND!r} or none (got {data['kind']!r})"
            )
        tables = {key: data.get(key, {}) for key in _SECTIONS}
        if (
            base is not None
            and isinstance(tables["tissue"], Mapping)
            and isinstance(tables["tissue"].get("mesh"), str)
        ):
            mesh = Path(os.path.abspath(Path(base) / tables["tissue"]["mesh"]))
            if not mesh.is_file():
                raise ValueError(f"tissue.mesh: no such file: {mesh}")
            tables["tissue"] = {**tables["tissue"], "mesh": str(mesh)}
        sections = {key: _build(sec, tables[key], key) for key, sec in _SECTIONS.items()}
        raw_obstacles = data.get("obstacles", [])
        if not isinstance(raw_obstacles, list):
            raise ValueError(f"obstacles: must be an array of tables (got {_describe(raw_obstacles)})")
        obstacles = []
        for i, raw in enumerate(raw_obstacles):
            path = f"obstacles[{i}]"
            try:
                obstacles.append(_build(Obstacle, raw, path, defaults={"name": f"obstacle{i}"}))
            except ValueError as err:
                # An Obstacle knows no index; put it into the path.
                message = str(err)
                if message.startswith("obstacle."):
                    message = path + message.removeprefix("obstacle")
                raise ValueError(message) from None
        return cls(name=data.get("name", name), obstacles=tuple(obstacles), **sections)

    @classmethod
    def from_toml(cls, path: str | Path) -> Scene:
        """Load and validate a TOML scene file; the scene's name defaults to the file's stem.

        Raises
        ------
        FileNotFoundError
            If there is no such file.
        ValueError
            If the TOML is malformed or the scene invalid; the message starts with the file name.
        """
        path = Path(path)
        return _from_toml_bytes(path.read_bytes(), str(path), path.stem, base=path.parent)

    @classmethod
    def from_labels(
        cls,
        labels: Any,
        spacing: Any,
        origin: Any = (0.0, 0.0),
        *,
        tissue: int,
        obstacles: Mapping[int, str] | None = None,
        target: int,
        entry: Any,
        heading: float,
        tolerance: float | None = None,
        min_area: float | None = None,
        fixed_band: float | None = None,
        name: str = "labels",
        **options: Any,
    ) -> Scene:
        """A validated scene from a 2-D label image: its outlines by
        :func:`needle_py.tissue.anatomy.outlines_from_labels` (marching squares, simplified to ``tolerance``
        mm, holes as obstacles ``hole-N``, specks below ``min_area`` mm² dropped with a warning).

        ``labels[i, j]`` is centred at ``origin + (i, j) * spacing`` mm. ``entry`` (mm) is moved to
        the nearest point of the tissue outline (at most a pixel diagonal plus the tolerance away);
        ``heading`` is in rad. The tissue is held along its far side as seen along the heading: the
        edges within ``fixed_band`` mm (default a tenth of its depth) of its farthest point whose
        outward normal is within 60° of the heading. ``**options``: ``element_size``,
        ``youngs_modulus``, ``poisson_ratio``, ``max_curvature``, ``insertion_min``,
        ``insertion_max``, ``friction``, ``cutting_force``, ``kernel_radius``, ``uncertainty`` (an
        :class:`Uncertainty` or a mapping of its fields), each defaulting to the default scene's.
        """
        o = outlines_from_labels(
            labels,
            spacing,
            origin,
            tissue=tissue,
            obstacles=obstacles,
            target=target,
            tolerance=tolerance,
            min_area=min_area,
        )
        return _assemble(o, entry, heading, o.snap, fixed_band, name, None, options)

    @classmethod
    def from_mesh(
        cls,
        mesh: TissueMesh,
        *,
        entry: Any,
        heading: float,
        fixed_band: float | None = None,
        name: str | None = None,
        **options: Any,
    ) -> Scene:
        """A validated scene on a mesh read by :func:`needle_py.tissue.anatomy.read_mesh`: its boundary is
        the tissue polygon, its groups the obstacles and target, ``tissue.mesh`` its file, and
        ``element_size`` its mean edge. ``entry`` is moved to the nearest point of the boundary, at
        most one mean edge away; the rest as for :meth:`from_labels`."""
        if not isinstance(mesh, TissueMesh):
            raise ValueError(f"mesh: expected a mesh from read_mesh, got {type(mesh).__name__}")
        if mesh.target is None:
            raise ValueError("target: the mesh was read without a target group (read_mesh(..., target=NAME))")
        options = {"element_size": min(mesh.mean_edge, 0.5 * geo.extent(mesh.boundary)), **options}
        outlines = LabelOutlines(mesh.boundary, mesh.obstacles, mesh.target.polygon, mesh.mean_edge)
        return _assemble(
            outlines,
            entry,
            heading,
            mesh.mean_edge,
            fixed_band,
            name or mesh.path.stem,
            str(mesh.path.resolve()),
            options,
        )

    @classmethod
    def builtin(cls, name: str) -> Scene:
        """Load the scene ``needle_py/tissue/scenes/{name}.toml`` shipped with the package."""
        resource = resources.files("needle_py.tissue") / "scenes" / f"{name}.toml"
        if not resource.is_file():
            raise ValueError(f"no built-in scene {name!r} (have: {', '.join(builtin_scene_names())})")
        return _from_toml_bytes(resource.read_bytes(), f"needle_py/tissue/scenes/{name}.toml", name)

    @classmethod
    def default(cls) -> Scene:
        """The default scene, ``needle_py/tissue/scenes/default.toml``."""
        return cls.builtin("default")

    # -- export

    def to_dict(self) -> dict[str, Any]:
        """The scene as plain TOML-shaped data (lists, floats, ints, strings); ``from_dict`` inverts it."""
        return {
            "name": self.name,
            "tissue": _plain(self.tissue),
            "needle": _plain(self.needle),
            "obstacles": [_plain(o) for o in self.obstacles],
            "target": _plain(self.target),
            "uncertainty": _plain(self.uncertainty),
        }

    def to_toml(self, path: str | Path, comment: str | None = None) -> Path:
        """Write the scene as a TOML file that :meth:`from_toml` reads back equal (floats in their
        shortest round-trip form), whole or not at all; ``tissue.mesh`` is written relative to the
        file's directory; ``comment`` heads the file, each of its lines as a ``#`` comment. Returns
        the path."""
        path = Path(path)
        data = self.to_dict()
        if "mesh" in data["tissue"]:
            data["tissue"]["mesh"] = os.path.relpath(data["tissue"]["mesh"], os.path.abspath(path.parent))
        lines = [f"# {line}".rstrip() for line in (comment.splitlines() if comment else [])]
        lines += [f"name = {toml.toml_value(data['name'])}", ""]
        for key in ("tissue", "needle"):
            lines += [f"[{key}]", *(f"{k} = {toml.toml_value(v)}" for k, v in data[key].items()), ""]
        for obstacle in data["obstacles"]:
            lines += ["[[obstacles]]", *(f"{k} = {toml.toml_value(v)}" for k, v in obstacle.items()), ""]
        for key in ("target", "uncertainty"):
            lines += [f"[{key}]", *(f"{k} = {toml.toml_value(v)}" for k, v in data[key].items()), ""]
        write_text(path, "\n".join(lines))
        return path

    def fingerprint(self) -> str:
        """SHA-256 hex digest of the canonical JSON of :meth:`to_dict`, without the name.

        Scenes that describe the same problem have the same fingerprint whatever they are called, so it
        can key caches and results.
        """
        return toml.fingerprint(self.to_dict())

    # -- variants

    def with_changes(self, **changes: Any) -> Scene:
        """A validated copy with some sections replaced.

        Each keyword is a scene field. For ``tissue``, ``needle``, ``target`` and ``uncertainty`` the value
        is either a whole section or a mapping of that section's fields to change; ``obstacles`` takes a
        sequence of :class:`Obstacle`, ``name`` a string.

        Examples
        --------
        >>> soft = Scene.default().with_changes(tissue={"youngs_modulus": 0.02})
        """
        new: dict[str, Any] = {}
        for key, value in changes.items():
            if key in _SECTIONS and isinstance(value, Mapping):
                section = getattr(self, key)
                names = {f.name for f in dataclasses.fields(section)}
                for field_name in value:
                    if field_name not in names:
                        raise ValueError(f"{key}.{field_name}: unknown key")
                if key == "target":
                    # Giving one kind's fields drops the other kind's, so a disc can become a polygon.
                    other = ("center", "radius") if value.get("polygon") is not None else ("polygon",)
                    value = {**dict.fromkeys(other), **value}
                value = dataclasses.replace(section, **value)
            elif key not in {f.name for f in dataclasses.fields(self)}:
                raise ValueError(f"{key}: unknown key")
            new[key] = value
        return dataclasses.replace(self, **new)

    def replace_tissue(self, **changes: Any) -> Scene:
        """Shorthand for ``with_changes(tissue=changes)``, e.g. ``replace_tissue(youngs_modulus=0.02)``."""
        return self.with_changes(tissue=changes)

    def replace_needle(self, **changes: Any) -> Scene:
        """Shorthand for ``with_changes(needle=changes)``."""
        return self.with_changes(needle=changes)

    def replace_uncertainty(self, **changes: Any) -> Scene:
        """Shorthand for ``with_changes(uncertainty=changes)``."""
        return self.with_changes(uncertainty=changes)


def builtin_scene_names() -> list[str]:
    """Names of the 2-D scenes shipped in ``needle_py/tissue/scenes``, sorted (the 3-D ones, with
    ``dimension = 3``, are :func:`needle_py.tissue.scene3.builtin_scene3_names`)."""
    folder = resources.files("needle_py.tissue") / "scenes"
    return sorted(
        p.name[: -len(".toml")]
        for p in folder.iterdir()
        if p.name.endswith(".toml") and toml.loads(p.read_text()).get("dimension", 2) == 2
    )


def suite_scene_names() -> list[str]:
    """Names of the scene suite's built-in scenes (``needle_py/tissue/scenes/suite-*.toml``, issue 14), in the
    fixed order experiments run and report them."""
    return [
        "suite-hexagon",
        "suite-clamped",
        "suite-soft-edge",
        "suite-stiff-passage",
        "suite-s-bend",
        "suite-angled",
    ]


# --- helpers ------------------------------------------------------------------------------------------


def _from_toml_bytes(data: bytes, label: str, stem: str, base: Path | None = None, cls: Any = None) -> Any:
    """The scene (a :class:`Scene`, or of ``cls``) of a TOML file's bytes, messages prefixed by ``label``."""
    try:
        document = toml.loads(data.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{label}: malformed TOML: {err}") from err
    try:
        return (cls or Scene).from_dict(document, name=stem, base=base)
    except ValueError as err:
        raise ValueError(f"{label}: {err}") from err


def _check_keys(table: Any, path: str, *, required: Sequence[str], allowed: Sequence[str]) -> None:
    prefix = f"{path}." if path else ""
    if not isinstance(table, Mapping):
        raise ValueError(f"{path or 'scene'}: must be a table (got {_describe(table)})")
    for key in table:
        if key not in allowed:
            raise ValueError(f"{prefix}{key}: unknown key")
    for key in required:
        if key not in table:
            raise ValueError(f"{prefix}{key}: missing")


def _build(cls: type, table: Any, path: str, defaults: Mapping[str, Any] | None = None) -> Any:
    fields = dataclasses.fields(cls)
    defaults = dict(defaults or {})
    required = [
        f.name
        for f in fields
        if f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
        and f.name not in defaults
    ]
    _check_keys(table, path, required=required, allowed=[f.name for f in fields])
    return cls(**{**defaults, **table})


def _plain(section: _Value) -> dict[str, Any]:
    """A section's fields as plain data; None fields (the unused half of a Target) left out."""
    fields = ((f.name, getattr(section, f.name)) for f in dataclasses.fields(section))  # type: ignore[arg-type]
    return {name: toml.plain(value) for name, value in fields if value is not None}


def _check_layout(scene: Scene) -> None:
    """The checks that involve more than one section."""
    _check_entry(scene)
    _check_obstacles(scene)
    _check_target(scene)


def _check_entry(scene: Scene) -> None:
    """The needle enters on the tissue boundary, heading into the tissue."""
    tissue, needle = scene.tissue.polygon, scene.needle
    size = geo.extent(tissue)
    gap = geo.distance_to_boundary(needle.entry[None], tissue)[0]
    if gap > ENTRY_TOL * size:
        raise ValueError(f"needle.entry: must lie on the tissue boundary (it is {gap:g} mm away)")
    # A step much shorter than any feature but far above the entry tolerance.
    probe = needle.entry + 1e-3 * size * needle.direction
    if not (
        geo.points_in_polygon(probe[None], tissue)[0]
        and geo.distance_to_boundary(probe[None], tissue)[0] > geo.REL_TOL * size
    ):
        raise ValueError(
            f"needle.heading: points out of the tissue at needle.entry (got {needle.heading:g} rad)"
        )


def _check_obstacles(scene: Scene) -> None:
    """Obstacles have distinct names, lie strictly inside the tissue, apart, and not on the entry."""
    tissue, needle = scene.tissue.polygon, scene.needle
    names: dict[str, int] = {}
    for i, obstacle in enumerate(scene.obstacles):
        path = f"obstacles[{i}]"
        if obstacle.name in names:
            raise ValueError(
                f"{path}.name: {obstacle.name!r} already names obstacles[{names[obstacle.name]}]"
            )
        names[obstacle.name] = i
        reason = geo.polygon_strictly_inside(obstacle.polygon, tissue)
        if reason is not None:
            raise ValueError(f"{path}.polygon: not strictly inside the tissue ({reason})")
        for j, other in enumerate(scene.obstacles[:i]):
            if geo.polygons_intersect(obstacle.polygon, other.polygon):
                raise ValueError(f"{path}.polygon: overlaps or touches obstacles[{j}] ({other.name!r})")
        # Implied by the checks above for a valid scene; kept so the message is direct if they change.
        if geo.points_in_polygon(needle.entry[None], obstacle.polygon)[0]:
            raise ValueError(f"needle.entry: inside {path} ({obstacle.name!r})")


def _check_target(scene: Scene) -> None:
    """The target lies strictly inside the tissue and overlaps no obstacle."""
    tissue, target = scene.tissue.polygon, scene.target
    if target.is_disc:
        center, radius = target.center[None], target.radius  # type: ignore[index]
        if not geo.points_in_polygon(center, tissue)[0]:
            raise ValueError("target.center: outside the tissue")
        clearance = geo.distance_to_boundary(center, tissue)[0]
        if clearance <= radius:
            raise ValueError(
                f"target.radius: the disc reaches the tissue boundary (centre {clearance:g} mm from it, "
                f"radius {radius:g})"
            )
    else:
        reason = geo.polygon_strictly_inside(target.polygon, tissue)  # type: ignore[arg-type]
        if reason is not None:
            raise ValueError(f"target.polygon: not strictly inside the tissue ({reason})")
    for i, obstacle in enumerate(scene.obstacles):
        if target.is_disc:
            overlaps = bool(
                geo.points_in_polygon(center, obstacle.polygon)[0]
                or geo.distance_to_boundary(center, obstacle.polygon)[0] <= radius
            )
        else:
            overlaps = geo.polygons_intersect(target.polygon, obstacle.polygon)  # type: ignore[arg-type]
        if overlaps:
            raise ValueError(f"target: overlaps obstacles[{i}] ({obstacle.name!r})")


# --- a scene from outlines (Scene.from_labels, Scene.from_mesh) ----------------------------------------

_TISSUE_OPTIONS = ("element_size", "youngs_modulus", "poisson_ratio")
_NEEDLE_OPTIONS = (
    "max_curvature",
    "insertion_min",
    "insertion_max",
    "friction",
    "cutting_force",
    "kernel_radius",
)


def _snap_entry(polygon: FloatArray, entry: FloatArray, snap: float) -> tuple[FloatArray, FloatArray]:
    """The polygon with the point of its boundary nearest ``entry`` as a vertex, and that point."""
    start, end = geo.edges(polygon)
    d = end - start
    t = np.clip(np.sum((entry - start) * d, axis=1) / np.sum(d * d, axis=1), 0.0, 1.0)
    foot = start + t[:, None] * d
    gap = np.hypot(*(foot - entry).T)
    k = int(np.argmin(gap))
    if gap[k] > snap:
        raise ValueError(
            f"entry: ({entry[0]:g}, {entry[1]:g}) is {gap[k]:.3g} mm from the tissue outline "
            f"(at most {snap:.3g} mm)"
        )
    # On the outlines' exact grid (geo.exact_grid), so the core sees the split edge as the tracer made it.
    quantum = geo.exact_grid(float(np.abs(polygon).max()))
    point = np.round(foot[k] / quantum) * quantum
    close = 1e-6 * geo.extent(polygon)
    for v in (k, (k + 1) % len(polygon)):
        if np.hypot(*(polygon[v] - point)) <= close:
            return polygon, polygon[v].copy()
    return np.insert(polygon, k + 1, point, axis=0), point


def _far_edges(polygon: FloatArray, entry: FloatArray, heading: float, band: float | None) -> list[int]:
    direction = np.array([math.cos(heading), math.sin(heading)])
    depth = (polygon - entry) @ direction
    width = 0.1 * float(depth.max() - depth.min()) if band is None else _real(band, "fixed_band", ge=0.0)
    far = depth >= depth.max() - width
    # Facing away from the entry: outward normal (of a counter-clockwise polygon) within 60° of the heading.
    start, end = geo.edges(polygon)
    d = end - start
    facing = (d[:, 1] * direction[0] - d[:, 0] * direction[1]) > 0.5 * np.hypot(d[:, 0], d[:, 1])
    fixed = [i for i in range(len(polygon)) if far[i] and far[(i + 1) % len(polygon)] and facing[i]]
    if not fixed:
        v = int(np.argmax(depth))
        fixed = sorted({(v - 1) % len(polygon), v})
    return fixed


def _assemble(
    outlines: LabelOutlines,
    entry: Any,
    heading: Any,
    snap: float,
    fixed_band: float | None,
    name: str,
    mesh: str | None,
    options: Mapping[str, Any],
) -> Scene:
    """The scene of these outlines, with the entry on the tissue outline, the far side held and the
    other values from ``options`` or the default scene (:meth:`Scene.from_labels`, :meth:`Scene.from_mesh`)."""
    allowed = (*_TISSUE_OPTIONS, *_NEEDLE_OPTIONS, "uncertainty")
    for key in options:
        if key not in allowed:
            raise ValueError(f"{key}: unknown scene option (have {', '.join(allowed)})")
    entry = np.array(_point(entry, "entry"))
    heading = _heading(heading, "heading")
    polygon, entry = _snap_entry(outlines.tissue, entry, snap)
    default = Scene.default()
    tissue_values = {k: options.get(k, getattr(default.tissue, k)) for k in _TISSUE_OPTIONS}
    needle_values = {k: options.get(k, getattr(default.needle, k)) for k in _NEEDLE_OPTIONS}
    uncertainty = options.get("uncertainty", default.uncertainty)
    if isinstance(uncertainty, Mapping):
        known = _fields(default.uncertainty)
        for key in uncertainty:
            if key not in known:
                raise ValueError(f"uncertainty.{key}: unknown key")
        uncertainty = Uncertainty(**{**known, **uncertainty})
    elif not isinstance(uncertainty, Uncertainty):
        raise ValueError(
            f"uncertainty: must be an Uncertainty or a mapping of its fields (got {_describe(uncertainty)})"
        )
    return Scene(
        name=name,
        tissue=Tissue(
            polygon=polygon,
            fixed_edges=tuple(_far_edges(polygon, entry, float(heading), fixed_band)),
            mesh=mesh,
            **tissue_values,
        ),
        needle=Needle(entry=entry, heading=float(heading), **needle_values),
        obstacles=tuple(Obstacle(o.name, o.polygon) for o in outlines.obstacles),
        target=Target(polygon=outlines.target),
        uncertainty=uncertainty,
    )


def _fields(section: Any) -> dict[str, Any]:
    return {f.name: getattr(section, f.name) for f in dataclasses.fields(section)}


def restored_scene(data: Any, fingerprint: Any) -> Scene:
    """A pickled :class:`Scene`: its fingerprint checked, then validated as :meth:`Scene.from_dict` does."""
    _check_pickled(data, fingerprint)
    return Scene.from_dict(data, name=data["name"])


def _check_pickled(data: Any, fingerprint: Any) -> None:
    """ValueError unless ``data`` is a scene's data whose fingerprint is ``fingerprint``."""
    if not isinstance(data, dict) or not isinstance(data.get("name"), str):
        raise ValueError("scene: the pickle is corrupted or was edited (not a scene's data)")
    try:
        intact = toml.fingerprint(data) == fingerprint
    except (TypeError, ValueError):
        intact = False
    if not intact:
        raise ValueError("scene: the pickle is corrupted or was edited (its fingerprint does not match)")
