"""Planar tissue manipulation, the RSS 2011 paper's second scenario, on scikit-fem (model §12).

A plane-strain neo-Hookean slice ``[0, width] x [0, height]`` is held along its left edge (x = 0, the
chest wall) and grasped by a gripper over a patch of its top edge (y = height). Each stage the gripper
translates the patch by a bounded displacement u (2,). The task, after robot-assisted breast biopsy:
bring an internal lesion (a material point, inside a stiffer disc) onto the line of a fixed biopsy
needle, within ``goal_tolerance``, while the landmarks of a vessel (material points) stay out of the
needle's corridor (``corridor_half_width`` either side of the line) and the gripper stays in its
workspace box.

The tissue is hyperelastic with the compressible neo-Hookean energy (plane strain, F₃₃ = 1)

    ψ(F) = μ/2 (tr FᵀF − 2) − μ ln J + λ/2 ln² J,   P = μ (F − F⁻ᵀ) + λ ln J F⁻ᵀ,

whose linearisation at F = I is linear elasticity with the same Lamé constants λ, μ of (E, ν). With
only displacement boundary conditions the equilibrium does not depend on E's scale, so the uncertain
material parameters are the lesion's stiffness ratio and ν. Equilibrium is path-independent: a state's
displacement field is the equilibrium for its gripper displacement and the material it records.

Units: mm, MPa (forces N per mm of thickness). scikit-fem is the optional extra ``manipulation``;
it is imported when a simulator is built, never by the core install.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from .._util import toml
from .._util.arrays import float_array, integer
from .._util.extras import require
from .._util.files import write_text
from .._util.sealed import Sealed, sealed, unsealed
from ..contract import FiniteDifferenceSteps, GoalMass, Noise, Outcome, ParameterModel, StageConstraints

FloatArray = NDArray[np.float64]

#: Parameter names of s, persistent first (model §12).
PARAMETER_NAMES = ("lesion_stiffness_ratio", "poisson_ratio", "actuation_x", "actuation_y", "slip")
CONTROL_NAMES = ("gripper_dx", "gripper_dy")
SENSORS = ("image",)


class ConvergenceError(ValueError):
    """Newton's method did not reach the residual tolerance even after the gripper increment was
    bisected ``max_load_bisections`` times (the step is too large, or it would invert elements)."""


def _require_skfem() -> Any:
    return require("skfem", "manipulation", "the manipulation scenario")


# --- the scene ----------------------------------------------------------------------------------------

#: The ``kind`` a manipulation scene file states.
KIND = "manipulation"

#: Most nodes of a manipulation slice's mesh (each Newton iteration factorises 2 x nodes dofs).
MAX_MANIPULATION_NODES = 20_000
#: Bounds of the solver settings: at most this many Newton iterations per load step and halvings of
#: a failing increment, and a relative residual tolerance in [MIN, MAX] (below MIN it is below
#: rounding error, so that Newton never stops before its iteration limit).
MAX_NEWTON_ITERATIONS = 200
MAX_LOAD_BISECTIONS = 30
MIN_NEWTON_TOLERANCE = 1e-14
MAX_NEWTON_TOLERANCE = 1e-2

#: TOML sections of the scene's fields, in the order they are written.
_SECTIONS: dict[str, tuple[str, ...]] = {
    "slice": ("width", "height", "element_size", "youngs_modulus", "poisson_ratio"),
    "lesion": ("lesion", "lesion_radius", "lesion_stiffness_ratio"),
    "vessel": ("landmarks",),
    "needle": ("needle_point", "needle_direction", "corridor_half_width", "goal_tolerance"),
    "gripper": ("gripper_patch", "workspace_low", "workspace_high", "control_max"),
    "uncertainty": (
        "sigma_log_stiffness_ratio",
        "sigma_poisson_ratio",
        "sigma_actuation",
        "sigma_slip",
        "sigma_lesion_position",
        "sigma_landmark_position",
        "sigma_gripper_position",
        "sigma_imaging",
    ),
    "solver": ("newton_tolerance", "max_newton_iterations", "max_load_bisections"),
}


def _vector(value: Any, name: str, n: int | None = None) -> tuple[float, ...]:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be an array of numbers (got {value!r})") from None
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        raise ValueError(f"{name}: must have shape ({n if n is not None else 'k'},) (got {a.shape})")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite (got {value!r})")
    return tuple(float(v) for v in a)


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: must be a number (got {value!r})")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name}: must be finite (got {value!r})")
    return float(value)


@dataclass(frozen=True)
class ManipulationScene(Sealed):
    """A planar manipulation problem, validated at construction (every bad value raises
    ``ValueError`` naming the field). Lengths mm, moduli MPa; points in reference coordinates.

    Attributes
    ----------
    width, height : float
        The slice ``[0, width] x [0, height]``; the left edge is held, the gripper is on the top edge.
    element_size : float
        Target edge length of the structured P1 triangle mesh.
    youngs_modulus, poisson_ratio : float
        E and ν of the healthy tissue (plane strain).
    lesion : (2,)
        The lesion's material point, centre of a stiffer disc of ``lesion_radius``, whose Lamé
        constants are ``lesion_stiffness_ratio`` times the tissue's (1 for no inclusion).
    landmarks : (L, 2)
        Material points of the vessel that must stay out of the needle corridor.
    needle_point, needle_direction : (2,)
        The fixed biopsy needle's world line.
    corridor_half_width : float
        Half-width of the corridor around the needle line no landmark may enter.
    goal_tolerance : float
        The lesion has reached the goal when its distance from the needle line is at most this.
    gripper_patch : (2,)
        The grasped x-range ``(x0, x1)`` of the top edge; the gripper's position is its centre.
    workspace_low, workspace_high : (2,)
        The box the gripper's world position must stay in.
    control_max : float
        Per-stage bound on each component of the gripper's displacement u.
    sigma_log_stiffness_ratio, sigma_poisson_ratio : float
        Standard deviations of ln(stiffness ratio) and ν (persistent).
    sigma_actuation, sigma_slip : float
        Per stage: the gripper's additive actuation error (mm, each axis) and its slip (the fraction
        of the commanded displacement the grasp loses; negative is overshoot).
    sigma_lesion_position, sigma_landmark_position, sigma_gripper_position : float
        Initial position uncertainty (mm, each axis) of the lesion from imaging, of the landmarks
        and of the gripper.
    sigma_imaging : float
        Imaging noise (mm, each axis) of the observed lesion and landmark positions.
    newton_tolerance : float
        Newton stops when the free nodes' largest residual force is at most
        ``newton_tolerance * E * element_size`` (the nodal force of a strain of that size).
    max_newton_iterations, max_load_bisections : int
        Newton iterations per load step, and how often a failing gripper increment is halved before
        :class:`ConvergenceError`.
    """

    name: str = "manipulation"
    width: float = 80.0
    height: float = 50.0
    element_size: float = 4.0
    youngs_modulus: float = 0.02
    poisson_ratio: float = 0.4
    lesion: tuple[float, float] = (44.0, 27.0)
    lesion_radius: float = 5.0
    lesion_stiffness_ratio: float = 3.0
    landmarks: tuple[tuple[float, float], ...] = ((28.0, 25.5), (32.0, 26.0), (36.0, 26.5))
    needle_point: tuple[float, float] = (80.0, 33.0)
    needle_direction: tuple[float, float] = (-1.0, 0.0)
    corridor_half_width: float = 1.5
    goal_tolerance: float = 1.0
    gripper_patch: tuple[float, float] = (44.0, 60.0)
    workspace_low: tuple[float, float] = (40.0, 46.0)
    workspace_high: tuple[float, float] = (72.0, 66.0)
    control_max: float = 4.0
    sigma_log_stiffness_ratio: float = 0.3
    sigma_poisson_ratio: float = 0.015
    sigma_actuation: float = 0.3
    sigma_slip: float = 0.05
    sigma_lesion_position: float = 0.4
    sigma_landmark_position: float = 0.2
    sigma_gripper_position: float = 0.0
    sigma_imaging: float = 0.3
    newton_tolerance: float = 1e-10
    max_newton_iterations: int = 25
    max_load_bisections: int = 6

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name: must be a non-empty string (got {self.name!r})")
        self._check_numbers()
        self._check_arrays()
        self._check_layout()

    def _check_numbers(self) -> None:
        """The scalar fields, checked and stored as float / int."""
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        for k in (
            "width",
            "height",
            "element_size",
            "youngs_modulus",
            "lesion_radius",
            "lesion_stiffness_ratio",
            "corridor_half_width",
            "goal_tolerance",
            "control_max",
            "newton_tolerance",
        ):
            v = _number(getattr(self, k), k)
            if v <= 0:
                raise ValueError(f"{k}: must be > 0 (got {v:g})")
            set_(k, v)
        for k in _SECTIONS["uncertainty"]:
            v = _number(getattr(self, k), k)
            if v < 0:
                raise ValueError(f"{k}: must be >= 0 (got {v:g})")
            set_(k, v)
        set_(
            "max_newton_iterations",
            integer("max_newton_iterations", self.max_newton_iterations, 1, MAX_NEWTON_ITERATIONS),
        )
        set_(
            "max_load_bisections",
            integer("max_load_bisections", self.max_load_bisections, 1, MAX_LOAD_BISECTIONS),
        )
        if not MIN_NEWTON_TOLERANCE <= self.newton_tolerance <= MAX_NEWTON_TOLERANCE:
            raise ValueError(
                f"newton_tolerance: must be in [{MIN_NEWTON_TOLERANCE:g}, {MAX_NEWTON_TOLERANCE:g}] (got "
                f"{self.newton_tolerance:g}; below {MIN_NEWTON_TOLERANCE:g} rounding error never lets Newton stop)"
            )
        nu = _number(self.poisson_ratio, "poisson_ratio")
        if not -1.0 < nu < 0.5:
            raise ValueError(f"poisson_ratio: must be in (-1, 0.5) (got {nu:g})")
        if nu + 5 * self.sigma_poisson_ratio >= 0.5 or nu - 5 * self.sigma_poisson_ratio <= -1.0:
            raise ValueError(
                f"sigma_poisson_ratio: poisson_ratio ± 5 sigma must stay in (-1, 0.5) "
                f"(got {nu:g} ± {5 * self.sigma_poisson_ratio:g})"
            )
        set_("poisson_ratio", nu)
        if self.element_size > min(self.width, self.height) / 2:
            raise ValueError(
                f"element_size: must be at most half the slice's smaller side (got {self.element_size:g})"
            )
        if self.estimated_node_count > MAX_MANIPULATION_NODES:
            raise ValueError(
                f"element_size: too small, the mesh would have about {self.estimated_node_count:,} nodes "
                f"(limit {MAX_MANIPULATION_NODES:,}, MAX_MANIPULATION_NODES) (got {self.element_size:g})"
            )

    @property
    def estimated_node_count(self) -> int:
        """Nodes of the slice's grid, (⌈w / h⌉ + 1)(⌈h / h⌉ + 1) before the patch's ends are added."""
        nx = max(2, math.ceil(self.width / self.element_size))
        ny = max(2, math.ceil(self.height / self.element_size))
        return (nx + 1) * (ny + 1)

    def _check_arrays(self) -> None:
        """The points and landmarks, checked and stored as tuples of floats."""
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        for k in (
            "lesion",
            "needle_point",
            "needle_direction",
            "gripper_patch",
            "workspace_low",
            "workspace_high",
        ):
            set_(k, _vector(getattr(self, k), k, 2))
        try:
            lm = np.asarray(self.landmarks, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"landmarks: must be an (L, 2) array of numbers (got {self.landmarks!r})"
            ) from None
        if lm.ndim != 2 or lm.shape[1] != 2 or lm.shape[0] < 1 or not np.all(np.isfinite(lm)):
            raise ValueError(f"landmarks: must be a finite (L, 2) array with L >= 1 (got shape {lm.shape})")
        set_("landmarks", tuple((float(a), float(b)) for a, b in lm))

    def _check_layout(self) -> None:
        """Where things lie: lesion and landmarks in the slice, the gripper patch on the top edge, the
        workspace round the gripper, the landmarks off the needle corridor."""

        def inside(p: tuple[float, ...], margin: float = 0.0) -> bool:
            return margin <= p[0] <= self.width - margin and margin <= p[1] <= self.height - margin

        if not inside(self.lesion, self.lesion_radius):
            raise ValueError(
                f"lesion: the disc of lesion_radius must lie inside the slice (got {self.lesion})"
            )
        for i, p in enumerate(self.landmarks):
            if not inside(p):
                raise ValueError(f"landmarks: landmark {i} {p} lies outside the slice")
        if np.hypot(*self.needle_direction) == 0:
            raise ValueError("needle_direction: must be non-zero")
        x0, x1 = self.gripper_patch
        if not 0.0 <= x0 < x1 <= self.width or x1 - x0 < self.element_size:
            raise ValueError(
                f"gripper_patch: must be an x-range of the top edge at least one element long (got {self.gripper_patch})"
            )
        lo, hi = np.array(self.workspace_low), np.array(self.workspace_high)
        if not np.all(lo < hi):
            raise ValueError(
                f"workspace_high: must exceed workspace_low in both axes (got {self.workspace_low}, {self.workspace_high})"
            )
        g0 = self.gripper_start
        if not np.all((lo < g0) & (g0 < hi)):
            raise ValueError(f"workspace_low: the workspace box must contain the gripper's start {tuple(g0)}")
        for i, d in enumerate(self.line_offsets(np.array(self.landmarks))):
            if abs(d) < self.corridor_half_width:
                raise ValueError(
                    f"landmarks: landmark {i} starts inside the needle corridor (offset {d:g} mm)"
                )

    # -- geometry

    @property
    def gripper_start(self) -> FloatArray:
        """The gripper's reference position (2,): the centre of the grasped patch."""
        return np.array([(self.gripper_patch[0] + self.gripper_patch[1]) / 2, self.height])

    @property
    def needle_normal(self) -> FloatArray:
        """Unit normal (2,) of the needle line (the direction turned +90°)."""
        d = np.asarray(self.needle_direction) / np.hypot(*self.needle_direction)
        return np.array([-d[1], d[0]])

    def line_offsets(self, points: Any) -> FloatArray:
        """Signed distances (k,) of world points (k, 2) from the needle line."""
        return (np.asarray(points, dtype=np.float64) - np.asarray(self.needle_point)) @ self.needle_normal

    # -- construction and TOML

    @classmethod
    def default(cls) -> ManipulationScene:
        """The built-in scene (``needle-plan run manipulation``)."""
        return cls()

    def with_changes(self, **changes: Any) -> ManipulationScene:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Sections of plain values, as :meth:`from_dict` reads them."""
        out: dict[str, Any] = {"name": self.name}
        for section, keys in _SECTIONS.items():
            out[section] = {k: toml.plain(getattr(self, k)) for k in keys}
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ManipulationScene:
        """Build from :meth:`to_dict`'s layout; an unknown section or key is a ``ValueError`` naming it,
        and a missing one takes the default."""
        kwargs: dict[str, Any] = {}
        for section, body in data.items():
            if section == "name":
                kwargs["name"] = body
                continue
            if section == "kind":
                # What a scene file says it is (`needle-plan run` reads it to tell the scenarios apart).
                if body != KIND:
                    raise ValueError(f"kind: expected {KIND!r}, got {body!r}")
                continue
            if section not in _SECTIONS:
                raise ValueError(f"{section}: unknown section (known: name, {', '.join(_SECTIONS)})")
            if not isinstance(body, Mapping):
                raise ValueError(f"{section}: must be a table")
            for k, v in body.items():
                if k not in _SECTIONS[section]:
                    raise ValueError(f"{section}.{k}: unknown key (known: {', '.join(_SECTIONS[section])})")
                kwargs[k] = v
        return cls(**kwargs)

    def fingerprint(self) -> str:
        """SHA-256 hex digest of the canonical JSON of :meth:`to_dict` without the name, as
        :meth:`needle_py.tissue.scene.Scene.fingerprint` (the pipeline's ``result.json`` records it)."""
        return toml.fingerprint(self.to_dict())

    def to_toml(self) -> str:
        """The scene as a TOML file that says its kind (``kind = "manipulation"``), so that
        ``needle-plan run FILE`` tells it from a needle scene."""
        lines = [f"kind = {toml.toml_value(KIND)}", f"name = {toml.toml_value(self.name)}"]
        for section, values in self.to_dict().items():
            if section == "name":
                continue
            lines += ["", f"[{section}]"] + [f"{k} = {toml.toml_value(v)}" for k, v in values.items()]
        return "\n".join(lines) + "\n"

    def write_toml(self, path: str | Path) -> None:
        write_text(path, self.to_toml())

    @classmethod
    def from_toml(cls, path: str | Path) -> ManipulationScene:
        path = Path(path)
        try:
            data = toml.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: not valid TOML ({e})") from None
        return cls.from_dict(data)


# --- the state ----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ManipulationState:
    """A full state y: immutable (read-only arrays) and picklable; restores exactly.

    Attributes
    ----------
    displacement : (n_dofs,)
        The nodal displacement field (scikit-fem's dof order), in equilibrium for ``gripper`` and
        ``material``.
    gripper : (2,)
        The grasped patch's displacement from its reference position.
    lesion : (2,)
        The lesion's material point.
    landmarks : (L, 2)
        The landmarks' material points.
    material : (2,)
        (stiffness ratio, ν) the displacement field is the equilibrium of.
    stage : int
        Stages taken.
    """

    displacement: FloatArray
    gripper: FloatArray
    lesion: FloatArray
    landmarks: FloatArray
    material: FloatArray
    stage: int = 0

    def __post_init__(self) -> None:
        for k, shape in _STATE_SHAPES.items():
            value = getattr(self, k)
            if k == "landmarks" and np.size(value) == 0:
                value = np.zeros((0, 2))
            a = float_array(f"state.{k}", value, shape).copy()
            a.flags.writeable = False
            object.__setattr__(self, k, a)
        stage = self.stage
        if isinstance(stage, (bool, np.bool_)) or not isinstance(stage, (int, np.integer)) or stage < 0:
            raise ValueError(f"state.stage: must be an int >= 0 (got {stage!r})")
        object.__setattr__(self, "stage", int(stage))

    def __reduce__(self) -> tuple[Any, ...]:
        # Sealed (a flipped bit is a ValueError on load, as for the needle state), and through the
        # constructor, so an unpickled state is checked and read-only too.
        return restored_manipulation_state, sealed(
            (self.displacement, self.gripper, self.lesion, self.landmarks, self.material, self.stage)
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ManipulationState):
            return NotImplemented
        return self.stage == other.stage and all(
            np.array_equal(getattr(self, k), getattr(other, k))
            for k in ("displacement", "gripper", "lesion", "landmarks", "material")
        )

    __hash__ = None  # type: ignore[assignment]


#: Shapes of the state's arrays (None: any length).
_STATE_SHAPES: dict[str, tuple[int | None, ...]] = {
    "displacement": (None,),
    "gripper": (2,),
    "lesion": (2,),
    "landmarks": (None, 2),
    "material": (2,),
}


def restored_manipulation_state(data: bytes, digest: str) -> ManipulationState:
    """A pickled :class:`ManipulationState`, its checksum checked."""
    return ManipulationState(*unsealed("ManipulationState", data, digest))


# --- the tissue on scikit-fem ---------------------------------------------------------------------------


class _Tissue:
    """Mesh, basis, boundary dofs and the neo-Hookean forms of a scene's slice."""

    def __init__(self, scene: ManipulationScene) -> None:
        skfem = _require_skfem()

        self.scene = scene
        nx = max(2, math.ceil(scene.width / scene.element_size))
        ny = max(2, math.ceil(scene.height / scene.element_size))
        xs = np.linspace(0.0, scene.width, nx + 1)
        # The patch ends are mesh lines, so the gripper holds exactly the patch.
        xs = np.unique(np.concatenate([xs, scene.gripper_patch]))
        xs = xs[np.concatenate([[True], np.diff(xs) > 1e-9 * scene.width])]
        self.mesh = skfem.MeshTri.init_tensor(xs, np.linspace(0.0, scene.height, ny + 1))
        self.basis = skfem.Basis(self.mesh, skfem.ElementVector(skfem.ElementTriP1()), intorder=2)
        p = self.mesh.p
        self.nodes = p.T.copy()  # (n_nodes, 2)
        self.triangles = self.mesh.t.T.copy()  # (n_tri, 3)
        self.node_dofs = self.basis.nodal_dofs.T.copy()  # (n_nodes, 2): dof of (node, axis)
        tol = 1e-9 * max(scene.width, scene.height)
        fixed_nodes = np.flatnonzero(p[0] < tol)
        x0, x1 = scene.gripper_patch
        self.gripper_nodes = np.flatnonzero(
            (p[1] > scene.height - tol) & (p[0] > x0 - tol) & (p[0] < x1 + tol)
        )
        self.fixed_dofs = self.node_dofs[fixed_nodes].ravel()
        self.gripper_dofs = self.node_dofs[self.gripper_nodes]  # (k, 2)
        self.dirichlet = np.concatenate([self.fixed_dofs, self.gripper_dofs.ravel()])
        self.free = np.setdiff1d(np.arange(self.basis.N), self.dirichlet)
        q = np.asarray(self.basis.global_coordinates())  # (2, n_tri, n_qp)
        r2 = (q[0] - scene.lesion[0]) ** 2 + (q[1] - scene.lesion[1]) ** 2
        self.inclusion = (r2 <= scene.lesion_radius**2).astype(np.float64)  # (n_tri, n_qp)
        self.force_tolerance = scene.newton_tolerance * scene.youngs_modulus * scene.element_size
        # Affine maps of the reference triangles, for locating material points.
        self._ref_inverse = _triangle_inverses(self.nodes, self.triangles)

        # The weak forms are evaluated on scikit-fem's basis data (basis-function gradients, dx,
        # element dofs) for all basis-function pairs at once: a BilinearForm calls Python once per
        # pair (36 for vector P1), which made the tangent most of a step's time.
        self._grad_phi = np.array(
            [np.asarray(phi[0].grad) for phi in self.basis.basis]
        )  # (6, 2, 2, n_tri, n_qp)
        self._dx = np.asarray(self.basis.dx)  # (n_tri, n_qp)
        dofs = self.basis.element_dofs  # (6, n_tri)
        self._rows = np.broadcast_to(dofs[:, None, :], (dofs.shape[0],) * 2 + dofs.shape[1:]).ravel()
        self._cols = np.broadcast_to(dofs[None, :, :], (dofs.shape[0],) * 2 + dofs.shape[1:]).ravel()
        self._element_dofs = dofs
        self._condense, self._solve = skfem.condense, skfem.solve

    # -- material

    def lame_fields(self, ratio: float, nu: float) -> tuple[FloatArray, FloatArray]:
        """μ, λ at the quadrature points (n_tri, n_qp) for a stiffness ratio and ν."""
        E = self.scene.youngs_modulus
        mu = E / (2 * (1 + nu))
        lam = E * nu / ((1 + nu) * (1 - 2 * nu))
        scale = 1.0 + (ratio - 1.0) * self.inclusion
        return mu * scale, lam * scale

    # -- equilibrium

    def dirichlet_values(self, gripper: FloatArray) -> FloatArray:
        values = np.zeros(self.basis.N)
        values[self.gripper_dofs[:, 0]] = gripper[0]
        values[self.gripper_dofs[:, 1]] = gripper[1]
        return values[self.dirichlet]

    def kinematics(self, u: FloatArray, ratio: float, nu: float) -> dict[str, FloatArray] | None:
        """Quadrature-point fields at u: F⁻¹ "Fi" (2, 2, n_tri, n_qp), "c" = μ − λ ln J, "mu",
        "lam" and the first Piola-Kirchhoff stress "P" = μ (F − F⁻ᵀ) + λ ln J F⁻ᵀ; None where an
        element is inverted (J <= 0) or u is not finite."""
        if not np.all(np.isfinite(u)):
            return None
        G = self.basis.interpolate(u).grad  # (2, 2, n_tri, n_qp)
        F00, F01, F10, F11 = 1 + G[0, 0], G[0, 1], G[1, 0], 1 + G[1, 1]
        J = F00 * F11 - F01 * F10
        if J.min() <= 0.0:
            return None
        Fi = np.array([[F11, -F01], [-F10, F00]]) / J
        FiT = Fi.transpose(1, 0, 2, 3)
        mu, lam = self.lame_fields(ratio, nu)
        lnJ = np.log(J)
        P = mu * (np.array([[F00, F01], [F10, F11]]) - FiT) + lam * lnJ * FiT
        return {"Fi": Fi, "c": mu - lam * lnJ, "mu": mu, "lam": lam, "P": P}

    def assemble_tangent(self, k: dict[str, FloatArray]) -> Any:
        """K_ij = ∫ dP[∇φ_j] : ∇φ_i with dP[dF] : G = μ dF : G + (μ − λ ln J) tr(F⁻¹ dF F⁻¹ G)
        + λ tr(F⁻¹ dF) tr(F⁻¹ G), the derivative of P."""
        from scipy.sparse import csr_matrix

        G = self._grad_phi
        M = np.einsum("abeq,ibceq->iaceq", k["Fi"], G)  # F⁻¹ ∇φ_i
        trM = M[:, 0, 0] + M[:, 1, 1]
        GG = np.einsum("iabeq,jabeq->ijeq", G, G)
        MM = np.einsum("iabeq,jbaeq->ijeq", M, M)
        integrand = k["mu"] * GG + k["c"] * MM + k["lam"] * trM[:, None] * trM[None, :]
        data = np.einsum("ijeq,eq->ije", integrand, self._dx)
        n = self.basis.N
        return csr_matrix((data.ravel(), (self._rows, self._cols)), shape=(n, n))

    def assemble_residual(self, k: dict[str, FloatArray]) -> FloatArray:
        """r_i = ∫ P : ∇φ_i."""
        local = np.einsum("abeq,iabeq,eq->ie", k["P"], self._grad_phi, self._dx)
        r = np.bincount(self._element_dofs.ravel(), weights=local.ravel(), minlength=self.basis.N)
        return r.astype(np.float64, copy=False)  # float64 with weights (numpy's stubs say intp)

    def tangent_matrix(self, u: FloatArray, ratio: float, nu: float) -> Any:
        k = self.kinematics(u, ratio, nu)
        if k is None:
            raise ValueError("u: an element is inverted (J <= 0) or u is not finite")
        return self.assemble_tangent(k)

    def residual_vector(self, u: FloatArray, ratio: float, nu: float) -> FloatArray:
        k = self.kinematics(u, ratio, nu)
        if k is None:
            raise ValueError("u: an element is inverted (J <= 0) or u is not finite")
        return self.assemble_residual(k)

    def _newton(self, u: FloatArray, gripper: FloatArray, ratio: float, nu: float) -> FloatArray | None:
        """Newton from u to the equilibrium with the patch at ``gripper``; None if it fails."""
        target = self.dirichlet_values(gripper)
        for _ in range(self.scene.max_newton_iterations + 1):
            k = self.kinematics(u, ratio, nu)
            if k is None:
                return None
            r = self.assemble_residual(k)
            at_target = np.array_equal(u[self.dirichlet], target)
            if at_target and np.max(np.abs(r[self.free]), initial=0.0) <= self.force_tolerance:
                return u
            du = np.zeros_like(u)
            du[self.dirichlet] = target - u[self.dirichlet]
            du = self._solve(*self._condense(self.assemble_tangent(k), -r, x=du, D=self.dirichlet))
            u = u + du
            u[self.dirichlet] = target  # exactly, so the test above can see it
        return None

    def equilibrium(
        self, u: FloatArray, g_from: FloatArray, g_to: FloatArray, ratio: float, nu: float
    ) -> FloatArray:
        """The equilibrium displacement with the patch at ``g_to``, reached from the equilibrium u at
        ``g_from`` by load steps on the gripper increment, halving a failing one."""
        g_now = np.array(g_from, dtype=np.float64)
        pending = [np.array(g_to, dtype=np.float64)]
        while pending:
            u_next = self._newton(u, pending[-1], ratio, nu)
            if u_next is not None:
                u, g_now = u_next, pending.pop()
                continue
            if len(pending) > self.scene.max_load_bisections:
                raise ConvergenceError(
                    f"u: Newton did not reach the residual tolerance {self.force_tolerance:.3g} N/mm moving the "
                    f"gripper from {g_from} to {g_to} mm, even in 2^{self.scene.max_load_bisections} load steps "
                    "(a step this large inverts elements or leaves Newton's basin)"
                )
            pending.append((g_now + pending[-1]) / 2)
        return u

    def linear_displacement(self, gripper: FloatArray, ratio: float, nu: float) -> FloatArray:
        """Linear elasticity's displacement (the neo-Hookean tangent at u = 0) for the patch at ``gripper``."""
        K = self.tangent_matrix(np.zeros(self.basis.N), ratio, nu)
        x = np.zeros(self.basis.N)
        x[self.dirichlet] = self.dirichlet_values(gripper)
        return self._solve(*self._condense(K, np.zeros(self.basis.N), x=x, D=self.dirichlet))

    # -- material points

    def nodal(self, u: FloatArray) -> FloatArray:
        """Nodal displacements (n_nodes, 2) of the dof vector u."""
        return u[self.node_dofs]

    def world(self, u: FloatArray, material: FloatArray) -> FloatArray:
        """World positions (k, 2) of material points (k, 2)."""
        material = np.atleast_2d(material)
        tri, bary = _locate(self._ref_inverse, self.nodes, self.triangles, material)
        if np.any(tri < 0):
            raise ValueError(f"material point {material[tri < 0][0]} lies outside the slice")
        un = self.nodal(u)
        return material + np.einsum("kj,kjd->kd", bary, un[self.triangles[tri]])

    def material(self, u: FloatArray, world: FloatArray, name: str) -> FloatArray:
        """Material points (k, 2) whose world positions are ``world`` (k, 2): exact, as the P1 map is
        affine on each triangle."""
        world = np.atleast_2d(world)
        deformed = self.nodes + self.nodal(u)
        tri, bary = _locate(_triangle_inverses(deformed, self.triangles), deformed, self.triangles, world)
        if np.any(tri < 0):
            raise ValueError(f"x: {name} world position {world[tri < 0][0]} lies outside the deformed slice")
        return np.einsum("kj,kjd->kd", bary, self.nodes[self.triangles[tri]])


def _triangle_inverses(nodes: FloatArray, triangles: NDArray[np.int64]) -> FloatArray:
    """Inverse edge matrices (n_tri, 2, 2) of the triangles' affine maps."""
    v = nodes[triangles]
    M = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]], axis=2)  # columns are edges
    return np.linalg.inv(M).astype(np.float64, copy=False)  # float64 already (stubs: floating)


def _locate(
    inverses: FloatArray, nodes: FloatArray, triangles: NDArray[np.int64], points: FloatArray
) -> tuple[NDArray[np.int64], FloatArray]:
    """Containing triangle (k,) (−1 if none) and barycentric coordinates (k, 3) of points (k, 2):
    the triangle whose smallest barycentric coordinate is largest."""
    v0 = nodes[triangles[:, 0]]
    rel = points[:, None, :] - v0[None, :, :]  # (k, n_tri, 2)
    ab = np.einsum("tij,ktj->kti", inverses, rel)
    bary = np.concatenate([1 - ab.sum(axis=2, keepdims=True), ab], axis=2)  # (k, n_tri, 3)
    worst = bary.min(axis=2)
    tri = worst.argmax(axis=1)
    k = np.arange(points.shape[0])
    inside = worst[k, tri] >= -1e-9
    return np.where(inside, tri, -1), bary[k, tri]


# --- the system ---------------------------------------------------------------------------------------


class ManipulationSimulator:
    """The manipulation scene as a :class:`~needle_py.contract.System` (model §12).

    Reduced state x (n_x = 4 + 2L,): world positions of the lesion (2), the L landmarks (2L, in
    order) and the gripper (2). Control u (2,): the gripper's displacement in the stage, each
    component within ±``control_max``. Parameters s: (lesion stiffness ratio, ν) persistent, then the
    per-stage actuation error (x, y) and slip; the patch moves by ``(1 − slip) u + actuation``.

    A perturbation of x (:meth:`with_reduced`) means: the gripper moved to its new position and the
    tissue re-solved (with the material the state records), then the lesion and every landmark
    taken to be the material points now at their new world positions (the stiffer disc stays where
    the scene puts it). Pickles as its scene.
    """

    state_names: tuple[str, ...]
    control_names: tuple[str, ...] = CONTROL_NAMES
    sensors: tuple[str, ...] = SENSORS

    def __init__(self, scene: ManipulationScene | None = None) -> None:
        self.scene = ManipulationScene.default() if scene is None else scene
        if not isinstance(self.scene, ManipulationScene):
            raise ValueError(f"scene: must be a ManipulationScene (got {type(scene).__name__})")
        self.tissue = _Tissue(self.scene)
        L = len(self.scene.landmarks)
        self.n_landmarks = L
        self.state_names = (
            ("lesion_x", "lesion_y")
            + tuple(f"landmark{i}_{a}" for i in range(L) for a in "xy")
            + ("gripper_x", "gripper_y")
        )
        self._sensitivity: FloatArray | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {"scene": self.scene}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["scene"])  # type: ignore[misc]

    @property
    def n_x(self) -> int:
        return 4 + 2 * self.n_landmarks

    # -- dynamics

    def initial_state(self) -> ManipulationState:
        sc = self.scene
        return ManipulationState(
            displacement=np.zeros(self.tissue.basis.N),
            gripper=np.zeros(2),
            lesion=np.array(sc.lesion),
            landmarks=np.array(sc.landmarks),
            material=np.array([sc.lesion_stiffness_ratio, sc.poisson_ratio]),
            stage=0,
        )

    def _check_state(self, y: Any) -> None:
        if not isinstance(y, ManipulationState) or y.displacement.shape != (self.tissue.basis.N,):
            raise ValueError(f"y: must be a ManipulationState of this simulator (got {type(y).__name__})")

    def _material(self, s: Any) -> FloatArray:
        s = _array(s, "s", (len(PARAMETER_NAMES),))
        ratio, nu = s[0], s[1]
        if ratio <= 0:
            raise ValueError(f"s: lesion_stiffness_ratio must be > 0 (got {ratio:g})")
        if not -1.0 < nu < 0.5:
            raise ValueError(f"s: poisson_ratio must be in (-1, 0.5) (got {nu:g})")
        return s

    def step(self, y: ManipulationState, u: Any, s: Any) -> ManipulationState:
        """y' = g(y, u, s): move the patch by ``(1 − slip) clip(u) + actuation`` and re-solve.

        Raises
        ------
        ConvergenceError
            Newton failed even after bisecting the increment (never a silent wrong state).
        """
        self._check_state(y)
        lo, hi = self.control_bounds()
        u = np.clip(_array(u, "u", (2,)), lo, hi)
        s = self._material(s)
        moved = y.gripper + (1.0 - s[4]) * u + s[2:4]
        disp = self.tissue.equilibrium(np.array(y.displacement), y.gripper, moved, s[0], s[1])
        return ManipulationState(disp, moved, y.lesion, y.landmarks, s[:2], y.stage + 1)

    def rollout(self, y: ManipulationState, controls: Any, s: Any) -> list[ManipulationState]:
        """States y_0..y_T under controls (T, 2) with s (n_s,) or per stage (T, n_s)."""
        controls = np.atleast_2d(np.asarray(controls, dtype=np.float64))
        s = np.asarray(s, dtype=np.float64)
        s = np.broadcast_to(s, (controls.shape[0], len(PARAMETER_NAMES)))
        out = [y]
        for t in range(controls.shape[0]):
            out.append(self.step(out[-1], controls[t], s[t]))
        return out

    def reduced(self, y: ManipulationState) -> FloatArray:
        self._check_state(y)
        pts = self.tissue.world(y.displacement, np.vstack([y.lesion[None], y.landmarks]))
        return np.concatenate([pts.ravel(), self.scene.gripper_start + y.gripper])

    def with_reduced(self, y: ManipulationState, x: Any) -> ManipulationState:
        """y with reduced state x: the gripper moved and re-solved, the lesion and landmarks the
        material points at their new world positions (see the class docstring)."""
        self._check_state(y)
        x = _array(x, "x", (self.n_x,))
        gripper = x[-2:] - self.scene.gripper_start
        disp = y.displacement
        if not np.array_equal(gripper, y.gripper):
            disp = self.tissue.equilibrium(np.array(disp), y.gripper, gripper, y.material[0], y.material[1])
        pts = x[:-2].reshape(-1, 2)
        lesion = self.tissue.material(disp, pts[:1], "lesion")[0]
        landmarks = self.tissue.material(disp, pts[1:], "landmark")
        return ManipulationState(disp, gripper, lesion, landmarks, y.material, y.stage)

    def observe(self, y: ManipulationState, sensor: str = "image") -> FloatArray:
        """The image (2 + 2L,): world positions of the lesion and the landmarks, noise-free."""
        if sensor not in SENSORS:
            raise ValueError(f"sensor: must be one of {SENSORS} (got {sensor!r})")
        return self.reduced(y)[:-2]

    def outcome(self, y: ManipulationState) -> Outcome:
        x = self.reduced(y)
        sc = self.scene
        offsets = sc.line_offsets(x[:-2].reshape(-1, 2))
        inside = np.flatnonzero(np.abs(offsets[1:]) < sc.corridor_half_width)
        g = x[-2:]
        exited = bool(np.any(g < sc.workspace_low) or np.any(g > sc.workspace_high))
        return Outcome(
            collided=inside.size > 0,
            exited=exited,
            reached=bool(abs(offsets[0]) <= sc.goal_tolerance),
            obstacle=int(inside[0]) if inside.size else -1,
        )

    # -- uncertainty and limits

    @property
    def parameter_model(self) -> ParameterModel:
        sc = self.scene
        return ParameterModel(
            names=PARAMETER_NAMES,
            nominal=np.array([sc.lesion_stiffness_ratio, sc.poisson_ratio, 0.0, 0.0, 0.0]),
            log=np.array([True, False, False, False, False]),
            n_persistent=2,
            cov_persistent=np.diag([sc.sigma_log_stiffness_ratio**2, sc.sigma_poisson_ratio**2]),
            cov_actuation=np.diag([sc.sigma_actuation**2, sc.sigma_actuation**2, sc.sigma_slip**2]),
            fd_steps=np.array([1e-2, 1e-3, 1e-2, 1e-2, 1e-3]),
            bounds=np.array(
                [[0.0, np.inf], [-1.0, 0.5], [-np.inf, np.inf], [-np.inf, np.inf], [-np.inf, 1.0]]
            ),
        )

    @property
    def noise(self) -> Noise:
        sc = self.scene
        L = self.n_landmarks
        p0 = np.concatenate(
            [
                np.full(2, sc.sigma_lesion_position**2),
                np.full(2 * L, sc.sigma_landmark_position**2),
                np.full(2, sc.sigma_gripper_position**2),
            ]
        )
        return Noise(P0=np.diag(p0), imaging={"image": sc.sigma_imaging**2 * np.eye(2 + 2 * L)})

    def control_bounds(self) -> tuple[FloatArray, FloatArray]:
        m = self.scene.control_max
        return np.full(2, -m), np.full(2, m)

    @property
    def fd_steps(self) -> FiniteDifferenceSteps:
        return FiniteDifferenceSteps(x=np.full(self.n_x, 1e-2), u=np.full(2, 1e-2))

    # -- the estimator's geometry in x-space (model §7)

    def stage_constraints(self, x_nominal: Any) -> StageConstraints:
        """Per stage: for each landmark the half-plane on its nominal side of the corridor, and the
        workspace box rows of the gripper, as ``a @ x̄ <= b`` on the deviation x̄."""
        x_nominal = np.asarray(x_nominal, dtype=np.float64)
        if x_nominal.ndim != 2 or x_nominal.shape[1] != self.n_x:
            raise ValueError(f"x_nominal: must have shape (T+1, {self.n_x}) (got {x_nominal.shape})")
        sc, L, n = self.scene, self.n_landmarks, self.n_x
        normal = sc.needle_normal
        lo, hi = np.asarray(sc.workspace_low), np.asarray(sc.workspace_high)

        def rows(t: int, mean: FloatArray, cov: FloatArray) -> tuple[FloatArray, FloatArray]:
            xs = x_nominal[t]
            a = np.zeros((L + 4, n))
            b = np.zeros(L + 4)
            offsets = sc.line_offsets(xs[2 : 2 + 2 * L].reshape(L, 2))
            for j, d in enumerate(offsets):
                side = 1.0 if d >= 0 else -1.0
                # side·n·(x* + x̄ − p) >= w  ⇔  −side·n·x̄ <= side·d − w
                a[j, 2 + 2 * j : 4 + 2 * j] = -side * normal
                b[j] = side * d - sc.corridor_half_width
            g = xs[-2:]
            a[L, n - 2], b[L] = 1.0, hi[0] - g[0]
            a[L + 1, n - 1], b[L + 1] = 1.0, hi[1] - g[1]
            a[L + 2, n - 2], b[L + 2] = -1.0, g[0] - lo[0]
            a[L + 3, n - 1], b[L + 3] = -1.0, g[1] - lo[1]
            return a, b

        return rows

    def goal_mass(self, x_final_nominal: Any) -> GoalMass:
        """Gaussian mass of ``|lesion offset from the needle line|`` <= goal_tolerance: the 1-D normal
        CDF of the projected mean and variance."""
        x_final_nominal = _array(x_final_nominal, "x_final_nominal", (self.n_x,))
        sc = self.scene
        c = np.zeros(self.n_x)
        c[:2] = sc.needle_normal
        d0 = float(sc.line_offsets(x_final_nominal[:2][None])[0])
        tol = sc.goal_tolerance

        def mass(mean: FloatArray, cov: FloatArray) -> float:
            m = d0 + float(c @ mean)
            sd = math.sqrt(max(float(c @ cov @ c), 0.0))
            if sd == 0.0:
                return float(abs(m) <= tol)
            return float(ndtr((tol - m) / sd) - ndtr((-tol - m) / sd))

        return mass

    def tracking_cost(self) -> tuple[FloatArray, FloatArray]:
        """C weights the lesion 1, the landmarks and gripper 0.1; D is 0.1 per control (mm⁻²)."""
        w = np.full(self.n_x, 0.1)
        w[:2] = 1.0
        return np.diag(w), 0.1 * np.eye(2)

    # -- what a planner needs

    def sample(self, rng: np.random.Generator) -> FloatArray:
        """A reduced state to grow towards: the lesion on the needle line near its start with
        probability 0.3, else in a box around its start reaching the line; the gripper uniform in
        its workspace; the landmarks at their start (:meth:`distance` ignores them)."""
        sc = self.scene
        x0 = self._x0()
        les0 = x0[:2]
        d0 = float(sc.line_offsets(les0[None])[0])
        reach = abs(d0) + 3 * sc.goal_tolerance
        if rng.random() < 0.3:
            along = np.array(sc.needle_direction) / np.hypot(*sc.needle_direction)
            lesion = les0 - d0 * sc.needle_normal + along * rng.uniform(-reach, reach)
        else:
            lesion = les0 + rng.uniform(-reach, reach, size=2)
        gripper = rng.uniform(sc.workspace_low, sc.workspace_high)
        return np.concatenate([lesion, x0[2:-2], gripper])

    def _x0(self) -> FloatArray:
        sc = self.scene
        return np.concatenate([np.array(sc.lesion), np.array(sc.landmarks).ravel(), sc.gripper_start])

    def distance(self, x: Any, xs: Any) -> FloatArray:
        """``sqrt(|Δ lesion|² + (|Δ gripper| / 2)²)`` from xs (k, n_x) to x (n_x,): the lesion moves about
        half as far as the gripper; the landmarks follow and are not counted."""
        x = np.asarray(x, dtype=np.float64)
        xs = np.atleast_2d(np.asarray(xs, dtype=np.float64))
        d = xs - x
        return np.sqrt((d[:, :2] ** 2).sum(axis=1) + 0.25 * (d[:, -2:] ** 2).sum(axis=1))

    def propose(self, y: ManipulationState, target: Any, rng: np.random.Generator, k: int) -> FloatArray:
        """k controls (k, 2): the first aims the lesion at the target's through the linear-elastic
        sensitivity of the lesion to the gripper, the rest are uniform. All keep twice the
        finite-difference step from the bounds, so that the central differences of B (model §5) are
        not clamped to one side (which halves them)."""
        lo, hi = self.control_bounds()
        margin = 2.0 * self.fd_steps.u
        lo, hi = lo + margin, hi - margin
        out = rng.uniform(lo, hi, size=(int(k), 2))
        if k >= 1:
            target = _array(target, "target", (self.n_x,))
            les = self.reduced(y)[:2]
            out[0] = np.clip(np.linalg.solve(self.lesion_sensitivity(), target[:2] - les), lo, hi)
        return out

    def lesion_sensitivity(self) -> FloatArray:
        """∂(lesion world position)/∂(gripper displacement) (2, 2) of linear elasticity at the start."""
        if self._sensitivity is None:
            sc = self.scene
            G = np.zeros((2, 2))
            for axis in range(2):
                g = np.zeros(2)
                g[axis] = 1.0
                u = self.tissue.linear_displacement(g, sc.lesion_stiffness_ratio, sc.poisson_ratio)
                G[:, axis] = self.tissue.world(u, np.array(sc.lesion)[None])[0] - np.array(sc.lesion)
            self._sensitivity = G
        return self._sensitivity

    # -- figures

    def deformed_nodes(self, y: ManipulationState) -> FloatArray:
        """World positions (n_nodes, 2) of the mesh nodes."""
        self._check_state(y)
        return self.tissue.nodes + self.tissue.nodal(y.displacement)

    @property
    def triangles(self) -> NDArray[np.int64]:
        return self.tissue.triangles


def _array(value: Any, name: str, shape: tuple[int, ...]) -> FloatArray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be an array of numbers") from None
    if a.shape != shape:
        raise ValueError(f"{name}: must have shape {shape} (got {a.shape})")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite")
    return a
