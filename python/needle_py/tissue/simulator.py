"""The coupled tissue–needle simulator g(y, u, s) of model §4, driven from Python.

The work happens in Rust (``needle_py._core``); this module converts scenes and arrays, checks
inputs and names things. States are immutable, picklable Rust objects.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import os
import threading
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import needle_py._core as _core

from .._util.arrays import float_array, index_array, integer, real_number, seed_of
from .._util.choices import NOISE_MODELS, SENSORS, Sensor, check_choice
from .._util.geometry import TriangleSurface, boundary_faces
from .._util.startup import check_thread_count
from .anatomy import TissueMesh, orient_triangles, read_mesh
from .scene import Scene
from .scene3 import Scene3

log = logging.getLogger(__name__)

State = _core.State
#: A state of the 3-D simulator (model §14): immutable, picklable.
State3 = _core.State3

#: How far (mm) a run's tip may stray from the nominal shaft before it leaves the condensed band
#: and continues with full steps (model §11): about 9x the runs' final lateral spread on the default
#: scene (0.35–0.45 mm); no run of the demo's validated plans leaves it (result.json: fallbacks 0).
DEFAULT_BAND_WIDTH = 4.0


#: Grid cells along a surface target's longest side in which :attr:`Simulator3.target_deepest_point`
#: samples its containment (0.25 mm cells on an 8 mm nodule), and the deepest cells of the distance
#: transform whose exact margins are compared.
DEEPEST_POINT_CELLS = 32
DEEPEST_POINT_CANDIDATES = 16


def band_width(width: Any) -> float:
    """A condensed band's half-width, mm: a finite number > 0."""
    w = real_number("band_width", width)
    if not w > 0:
        raise ValueError(f"band_width: must be > 0 mm, got {w:g}")
    return w


def _band_budget() -> int:
    """4 GiB, or a quarter of the machine's memory if that is less."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        total = 16 * 2**30
    return int(min(4 * 2**30, total // 4))


#: Memory the bands kept per simulator may hold, bytes (each a dense ``|S|``² compliance: ~10–40 MB on
#: the default scene, ~340 MB a plan on a Med-RAD liver), so that a 3-D run's ten candidates keep
#: theirs from estimation to validation; the least recently used go first, the newest always stays.
BAND_CACHE_BYTES = _band_budget()

#: A 2-D planner's growing band's default memory bound, bytes (a 3-D one's is :data:`BAND_CACHE_BYTES`).
PLANAR_BAND_BYTES = 256 * 2**20


class _BandCache:
    """A simulator's condensed bands by (path hash, width), the least recently used dropped beyond
    :data:`BAND_CACHE_BYTES`; a band asked for by several threads at once is built once."""

    def __init__(self) -> None:
        self._kept: dict[tuple[str, float], Any] = {}
        self._building: dict[tuple[str, float], threading.Lock] = {}
        self._lock = threading.Lock()

    def get(self, path: NDArray[np.float64], width: float, build: Any) -> Any:
        key = (hashlib.sha256(np.ascontiguousarray(path).tobytes()).hexdigest(), width)
        while True:
            with self._lock:
                if key in self._kept:
                    band = self._kept.pop(key)
                    self._kept[key] = band  # the most recently used last
                    return band
                pending = self._building.get(key)
                if pending is None:
                    pending = self._building[key] = threading.Lock()
                    pending.acquire()
                    break
            with pending:  # another thread builds it: wait, then look again
                pass
        try:
            band = build()
            with self._lock:
                self._kept[key] = band
                while len(self._kept) > 1 and sum(b.nbytes for b in self._kept.values()) > BAND_CACHE_BYTES:
                    self._kept.pop(next(iter(self._kept)))
            return band
        finally:
            with self._lock:
                del self._building[key]
            pending.release()


#: The largest nodal displacement, as a fraction of the tissue's smaller bounding-box side, within the
#: small-strain model's range: model §4's prototype left the linear range when a point moved 24 mm in
#: its 80 mm slice (0.30). The first `suite-soft-edge` (held at one edge, the path along its free
#: side) reached 0.98 on a straight insertion and its estimates missed Monte Carlo by 30 points.
SMALL_DISPLACEMENT_LIMIT = 0.25

#: Uncertain parameters s = (s_p, s_a) in array order (model §4).
PARAMETER_NAMES: tuple[str, ...] = tuple(_core.PARAMETER_NAMES)


class Simulator:
    """Finite-element tissue coupled with a bevel-tip needle, for one scene.

    Parameters
    ----------
    scene : Scene
        The problem; its tissue is meshed and, unless ``rigid``, the stiffness factorised once.
    rigid : bool
        Switch deformation off: the "plan ignoring deformation" baseline.
    mesh : (nodes (n, 2), triangles (m, 3)), path or TissueMesh, optional
        Use this mesh of the tissue instead of meshing its polygon (an imported mesh, or a
        mirror-symmetric one): arrays, a mesh file (read by :func:`needle_py.tissue.anatomy.read_mesh`) or
        what that returns; default the scene's ``tissue.mesh`` if it has one. It should cover the
        tissue polygon; the fixed nodes are those on the scene's fixed edges. Clockwise triangles
        are reoriented, with a warning saying how many.

    Examples
    --------
    >>> sim = Simulator(Scene.default())
    >>> states = sim.rollout(sim.initial_state(), [[2.0, 0.5]] * 10)
    >>> sim.reduced(states[-1]).round(1)  # (x, y, heading, L) in the tissue frame
    array([19.6, 41.6,  0.2, 20. ])
    """

    def __init__(
        self, scene: Scene, rigid: bool = False, mesh: tuple[Any, Any] | str | Path | TissueMesh | None = None
    ) -> None:
        if not isinstance(scene, Scene):
            raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")
        self.scene = scene
        check_thread_count()  # the variable may have been set after import; the pool starts later
        if mesh is None:
            mesh = scene.tissue.mesh
        self._core = _core.Simulator(scene, rigid=bool(rigid), mesh=self._mesh_arrays(mesh))
        self._bands = _BandCache()
        self._given_mesh = mesh is not None
        log.debug(
            "simulator of scene %r: %d nodes, %d triangles%s",
            scene.name,
            len(self.nodes),
            len(self.triangles),
            ", rigid" if self.rigid else "",
        )

    def __reduce__(
        self,
    ) -> tuple[Any, tuple[Scene, bool, tuple[NDArray[np.float64], NDArray[np.int64]] | None]]:
        """Pickled as (scene, rigid, mesh): a worker process rebuilds it (once per process, see
        :func:`restored_simulator`) and its states are accepted there, the fingerprint being equal."""
        return restored_simulator, (
            self.scene,
            self.rigid,
            (self.nodes, self.triangles) if self._given_mesh else None,
        )

    @staticmethod
    def _mesh_arrays(mesh: Any) -> tuple[NDArray[np.float64], NDArray[np.int64]] | None:
        if mesh is None:
            return None
        if isinstance(mesh, (str, Path)):
            mesh = read_mesh(mesh)
        if isinstance(mesh, TissueMesh):
            return mesh.nodes, mesh.triangles
        if not isinstance(mesh, (tuple, list)) or len(mesh) != 2:
            raise ValueError("mesh: expected (nodes, triangles), a mesh file or a TissueMesh")
        nodes = float_array("mesh.nodes", mesh[0], (None, 2))
        triangles, reoriented = orient_triangles(nodes, index_array("mesh.triangles", mesh[1], (None, 3)))
        if reoriented:
            warnings.warn(
                f"mesh: reoriented {reoriented} clockwise triangles of {len(triangles)}", stacklevel=3
            )
        return nodes, triangles

    # -- the mesh and the parameters

    @property
    def rigid(self) -> bool:
        return self._core.rigid

    @property
    def nodes(self) -> NDArray[np.float64]:
        """Reference node positions, (n, 2), mm."""
        return self._core.nodes

    @property
    def triangles(self) -> NDArray[np.int64]:
        """Triangles, (m, 3), counter-clockwise."""
        return self._core.triangles

    @property
    def fixed_nodes(self) -> NDArray[np.int64]:
        """Indices of the Dirichlet nodes."""
        return self._core.fixed_nodes

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return PARAMETER_NAMES

    @property
    def nominal_parameters(self) -> NDArray[np.float64]:
        """The scene's nominal s, (6,), in :attr:`parameter_names` order (e_δ = e_κ = 0)."""
        return self._core.nominal

    def parameters(
        self, s: Mapping[str, float] | Sequence[float] | NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """s as a (6,) array: None → nominal; a dict overrides the named entries of the nominal."""
        if s is None:
            return self.nominal_parameters
        if isinstance(s, Mapping):
            out = self.nominal_parameters.copy()
            for key, value in s.items():
                if key not in PARAMETER_NAMES:
                    raise ValueError(f"s.{key}: unknown parameter (have {', '.join(PARAMETER_NAMES)})")
                out[PARAMETER_NAMES.index(key)] = real_number(f"s.{key}", value)
            return out
        return float_array("s", s, (len(PARAMETER_NAMES),))

    # -- stepping

    def initial_state(self) -> State:
        """Tip at the entry, nothing inserted, no deformation."""
        return self._core.initial_state()

    def _check_state(self, state: Any) -> None:
        if not isinstance(state, State):
            raise ValueError(f"state: expected a needle_py State, got {type(state).__name__}")

    def step(self, state: State, u: Any, s: Any = None) -> State:
        """One stage y' = g(y, u, s).

        Parameters
        ----------
        state : State
        u : (2,)
            (δ, c): insertion length (mm) and curvature command; clamped to [δ_min, δ_max] and
            [-1, 1], which the new state reports as ``clamped`` (``control`` is what was applied).
        s : dict, (6,) or None
            Parameter values (not deviations); None for nominal.
        """
        self._check_state(state)
        return self._core.step(state, float_array("u", u, (2,)), self.parameters(s))

    def rollout(self, state: State, controls: Any, s: Any = None) -> list[State]:
        """Run controls (T, 2) from ``state`` in one Rust call (GIL released).

        ``s`` is None (nominal), a dict or (6,) for every stage, or (T, 6) per stage.
        Returns the T + 1 states, ``state`` first.
        """
        self._check_state(state)
        controls = float_array("controls", controls, (None, 2))
        return self._core.rollout(state, controls, self._schedule(s, controls.shape[0]))

    def _schedule(self, s: Any, n_stages: int) -> NDArray[np.float64]:
        """s as parameter rows: (1, 6) for every stage, or (T, 6) per stage."""
        if s is None or isinstance(s, Mapping) or np.ndim(s) == 1:
            return self.parameters(s)[None, :]
        return float_array("s", s, (n_stages, len(PARAMETER_NAMES)))

    def reduced_rollout(
        self, state: State, controls: Any, s: Any = None, band: Any = None
    ) -> tuple[NDArray[np.float64], bool]:
        """The reduced states (T+1, 4), ``state``'s first, of :meth:`rollout` with the tissue solved on
        a condensed ``band`` (:meth:`condensed_band`; equal to the full rollout to round-off), and
        whether the rollout left the band and finished with full steps. Only reduced states come
        back, because a condensed field is exact on the band alone."""
        self._check_state(state)
        controls = float_array("controls", controls, (None, 2))
        if band is None or not isinstance(band, _core.Band):
            raise ValueError(f"band: expected a condensed band of this simulator, got {type(band).__name__}")
        per_stage = self._schedule(s, controls.shape[0])
        xs, fell_back = self._core.reduced_rollout(state, controls, band, per_stage)
        return xs, bool(fell_back)

    def static_displacements(self, forces: Any, s: Any = None) -> NDArray[np.float64]:
        """Displacements (n, 2) of the tissue at rest under nodal forces (n, 2), N/mm, with the
        simulator's cached factorisation (fixed nodes as in the scene)."""
        n = len(self.nodes)
        return self._core.static_displacements(float_array("forces", forces, (n, 2)), self.parameters(s))

    def expand(self, state: State, controls: Any, s: Any = None, band: Any = None) -> list[State]:
        """One step from ``state`` for each of k candidate controls (k, 2): one Rust call, the
        candidates stepped in parallel (results independent of the thread count).

        With a planner ``band`` (:meth:`planner_band`) the band first takes in what a step from
        ``state`` reads, then the children step on it (model §11, equal to full steps to round-off)
        and come out *partial* states (``is_partial``): exact near the explored region, their whole
        field rebuilt with one solve wherever the simulator reads it, refused by ``displacements``
        and pickling."""
        self._check_state(state)
        if band is not None and not isinstance(band, _core.PlannerBand):
            raise ValueError(f"band: expected a planner band of this simulator, got {type(band).__name__}")
        return self._core.expand(
            state, float_array("controls", controls, (None, 2)), self.parameters(s), band
        )

    def planner_band(self, max_bytes: int = PLANAR_BAND_BYTES) -> Any:
        """An empty band that grows with a planner's explored region (model §11): a node's
        expansion first takes in the dofs within reach of its tip, each compliance column solved
        once and shared by every node; at most ``max_bytes`` of compliance (then nodes it does not
        cover are expanded with full steps). None in rigid tissue."""
        max_bytes = integer("max_bytes", max_bytes, minimum=0)
        return None if self.rigid else self._core.planner_band(max_bytes)

    def tree_search(self, seed: int, band: Any = None, **options: Any) -> _core.TreeSearch:
        """The core's RRT search from the initial state (``_core.TreeSearch``, model §9), seeded by
        ``seed`` (an integer >= 0), expanding on a planner ``band`` (:meth:`planner_band`) or with full
        steps (None). ``options`` are the search's keywords (n_controls, goal_bias, n_candidates,
        max_tree_iterations, insertion_range, max_command, max_stages), as
        :class:`~needle_py.planning.planner.RrtPlanner` derives and checks them from its settings."""
        seed = seed_of(seed)
        if band is not None and not isinstance(band, _core.PlannerBand):
            raise ValueError(f"band: expected a planner band of this simulator, got {type(band).__name__}")
        return _core.TreeSearch(self._core, seed, band=band, **options)

    def linearize(self, states: Sequence[State], controls: Any, sensor: Sensor, band: Any = None) -> Any:
        """The core's linearisation (model §5) along a nominal run: ``states`` its T+1 states,
        ``controls`` (T, 2), observed by ``sensor``; the tissue solved on a condensed ``band``
        (:meth:`condensed_band`) or with full steps (None). Returns the core's matrices (A, B, V, S,
        Phi, H, Hs, Psi, Gamma, Omega); :func:`~needle_py.estimation.linearization.linearize` is the
        function to call."""
        check_choice("sensor", sensor, SENSORS)
        if band is not None and not isinstance(band, _core.Band):
            raise ValueError(f"band: expected a condensed band of this simulator, got {type(band).__name__}")
        controls = float_array("controls", controls, (len(states) - 1, 2))
        return self._core.linearize(list(states), controls, sensor, band)

    def monte_carlo(
        self, start: State, nominal: Sequence[Any], gains: Sequence[Any], band: Any = None, **runs: Any
    ) -> Any:
        """The core's closed-loop runs (model §8), in parallel on this process's threads.

        ``start`` is the nominal initial state, ``nominal`` the plan's (reduced (T+1, 4), nominal
        observations z*, controls (T, 2)), ``gains`` its controller's (L, K, A, B, H); the tissue is
        solved on a condensed ``band`` (:meth:`condensed_band`) or with full steps (None). ``runs``
        are the core's keywords (mode, sensor, seed, first_run, n_runs, keep_trajectories), checked
        by :class:`~needle_py.validation.montecarlo.MonteCarloRequest`. Returns the core's run table.
        """
        self._check_state(start)
        if band is not None and not isinstance(band, _core.Band):
            raise ValueError(f"band: expected a condensed band of this simulator, got {type(band).__name__}")
        return self._core.monte_carlo(start, *nominal, *gains, band=band, **runs)

    def monte_carlo_on_normals(
        self, start: State, nominal: Sequence[Any], gains: Sequence[Any], band: Any = None, **runs: Any
    ) -> Any:
        """:meth:`monte_carlo`'s closed-loop runs driven by chosen standard normals: ``runs`` are
        the core's keywords (mode, sensor, ``normals`` (n_runs, d) a row per run in the layout of
        :meth:`monte_carlo_normals`, keep_trajectories). Row i gives the run :meth:`monte_carlo`
        makes from a stream whose normals are that row, exactly; importance sampling and control
        variates choose the rows."""
        self._check_state(start)
        if band is not None and not isinstance(band, _core.Band):
            raise ValueError(f"band: expected a condensed band of this simulator, got {type(band).__name__}")
        return self._core.monte_carlo_on_normals(start, *nominal, *gains, band=band, **runs)

    def monte_carlo_normals(
        self, seed: int, first_run: int, n_runs: int, n_stages: int, mode: str, sensor: Sensor
    ) -> NDArray[np.float64]:
        """The standard normals (n_runs, d) of runs ``first_run …`` of the streams keyed by
        ``seed``: what :meth:`monte_carlo` maps to those runs' draws (d of
        :meth:`monte_carlo_draw_size`)."""
        check_choice("mode", mode, NOISE_MODELS)
        check_choice("sensor", sensor, SENSORS)
        return self._core.monte_carlo_normals(
            seed=integer("seed", seed, minimum=0),
            first_run=integer("first_run", first_run, minimum=0),
            n_runs=integer("n_runs", n_runs, minimum=0),
            n_stages=integer("n_stages", n_stages, minimum=0),
            mode=mode,
            sensor=sensor,
        )

    @staticmethod
    def monte_carlo_draw_size(n_stages: int, mode: str, sensor: Sensor) -> int:
        """d, how many standard normals one run of ``n_stages`` stages consumes, in the order the
        core reads them: s_p (ln E, ν, ln μ_f, ln F_c), the initial (x, y, Θ) error, then per stage
        s_p again (mode ``"per_stage"``, after the first stage), s_a (e_δ, e_κ) and the imaging
        noise (n_z)."""
        check_choice("mode", mode, NOISE_MODELS)
        check_choice("sensor", sensor, SENSORS)
        return int(
            _core.Simulator.monte_carlo_draw_size(integer("n_stages", n_stages, minimum=0), mode, sensor)
        )

    def monte_carlo_draws(
        self, seed: int, run: int, n_stages: int, mode: str, sensor: Sensor
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The core's ChaCha draws of Monte-Carlo run ``run`` of ``seed`` (``needle_core::montecarlo::
        draw_run``) for ``n_stages`` stages: the parameters, the initial-state deviation and the
        imaging noise, as :meth:`monte_carlo` draws them."""
        check_choice("mode", mode, NOISE_MODELS)
        check_choice("sensor", sensor, SENSORS)
        return self._core.monte_carlo_draws(
            seed=seed_of(seed),
            run=integer("run", run, minimum=0),
            n_stages=integer("n_stages", n_stages, minimum=0),
            mode=mode,
            sensor=sensor,
        )

    def with_reduced(self, state: State, x: Any) -> State:
        """``state`` with its reduced state replaced by x (4,): the tip's material point moves with
        L held, Θ turns the channel's tangent, L changes only L (the perturbations of model §5)."""
        self._check_state(state)
        return self._core.with_reduced(state, float_array("x", x, (4,)))

    def condensed_band(self, path: Any, width: float = DEFAULT_BAND_WIDTH) -> Any:
        """The condensed tissue (model §11) around a nominal shaft ``path`` (k, 2), material frame:
        the compliance between the dofs within reach of a tip that stays within ``width`` mm of the
        path, and of the target centre (the world sensor reads it). Set up once (``|S|`` solves,
        parallel) and cached per (path, width) on this simulator; None in rigid tissue."""
        if self.rigid:
            return None
        path = float_array("path", path, (None, 2))
        width = band_width(width)
        centre = np.asarray(self.scene.target.centroid, dtype=np.float64)[None, :]
        return self._bands.get(path, width, lambda: self._core.condensed_band(path, centre, width))

    # -- what the rest of the pipeline reads

    def reduced(self, state: State) -> NDArray[np.float64]:
        """x = (P_tip, Θ, L): tip position and heading in the tissue frame, inserted length; (4,)."""
        self._check_state(state)
        return self._core.reduced(state)

    def observe(self, state: State, sensor: Sensor | str = "tissue") -> NDArray[np.float64]:
        """Noise-free observation h(y, 0).

        ``"tissue"``: the tip in the tissue frame, (2,). ``"world"``: the tip's and the target
        centre's world positions, (4,).
        """
        self._check_state(state)
        return self._core.observe(state, check_choice("sensor", sensor, SENSORS))

    def deformed_nodes(self, state: State) -> NDArray[np.float64]:
        """World node positions φ(X) = X + U(X), (n, 2)."""
        self._check_state(state)
        return self._core.deformed_nodes(state)

    def world_points(self, state: State, points: Any) -> NDArray[np.float64]:
        """World positions of material points (k, 2) (obstacle vertices, the target)."""
        self._check_state(state)
        return self._core.world_points(state, float_array("points", points, (None, 2)))

    def needle_world_length(self, state: State) -> float:
        """World length of the shaft under the state's deformation, mm."""
        self._check_state(state)
        return self._core.needle_world_length(state)

    def displacement_fraction(self, state: State) -> float:
        """The largest nodal ``|U|`` over the smaller side of the tissue's bounding box: above
        :data:`SMALL_DISPLACEMENT_LIMIT` the linear-elastic tissue is outside its range."""
        self._check_state(state)
        extent = np.ptp(self.nodes, axis=0).min()
        return float(np.hypot(*state.displacements.T).max() / extent)

    def target_displacement(self, state: State) -> float:
        """How far the target centre has moved in the world, mm."""
        c = np.asarray(self.scene.target.centroid)[None, :]
        return float(np.hypot(*(self.world_points(state, c)[0] - c[0])))


#: Simulators rebuilt from pickles in this process, by scene, mode and mesh: a worker that receives
#: many tasks of one scene meshes and factorises it once (and keeps its condensed bands).
_RESTORED: dict[tuple[str, str, bool, str], Simulator] = {}
_RESTORED_LOCK = threading.Lock()
#: Restored simulators kept per process (each holds a factorisation and its bands, up to BAND_CACHE_BYTES).
_MAX_RESTORED = 4
_RESTORED3: dict[tuple[str, str, bool, int], Simulator3] = {}


def restored_simulator(scene: Scene, rigid: bool, mesh: tuple[Any, Any] | None) -> Simulator:
    """The simulator of (scene, rigid, mesh) in this process, built on first use: how a pickled
    :class:`Simulator` is restored."""
    digest = hashlib.sha256()
    if mesh is not None:
        for a in mesh:
            digest.update(np.ascontiguousarray(a).tobytes())
    key = (scene.fingerprint(), scene.name, bool(rigid), digest.hexdigest() if mesh is not None else "")
    with _RESTORED_LOCK:
        if key not in _RESTORED:
            if len(_RESTORED) >= _MAX_RESTORED:
                _RESTORED.pop(next(iter(_RESTORED)))
            _RESTORED[key] = Simulator(scene, rigid=rigid, mesh=mesh)
        return _RESTORED[key]


def _volume_centroid(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> NDArray[np.float64]:
    """The centroid of the volume a closed outward surface encloses (the core's ``Surface::centroid``):
    the volume-weighted centroids of the tetrahedra each triangle makes with the origin."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return np.asarray((volume[:, None] * (a + b + c) / 4.0).sum(axis=0) / volume.sum(), dtype=np.float64)


def restored_simulator3(scene: Scene3, rigid: bool, coarsening: int = 1) -> Simulator3:
    """The 3-D simulator of (scene, rigid, coarsening) in this process, built on first use: how a
    pickled :class:`Simulator3` is restored."""
    key = (scene.fingerprint(), scene.name, bool(rigid), int(coarsening))
    with _RESTORED_LOCK:
        if key not in _RESTORED3:
            if len(_RESTORED3) >= _MAX_RESTORED:
                _RESTORED3.pop(next(iter(_RESTORED3)))
            _RESTORED3[key] = Simulator3(scene, rigid=rigid, coarsening=coarsening)
        return _RESTORED3[key]


def sphere_surface(
    center: Any, radius: float, subdivisions: int = 2
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A closed outward triangulation of a sphere: an icosahedron subdivided ``subdivisions`` times, its
    vertices put on the sphere (320 triangles at 2)."""
    t = (1 + 5**0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t]]
    v += [[t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2]]
    f += [[10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5]]
    f += [[2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    points = [np.asarray(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        middle: dict[tuple[int, int], int] = {}
        faces = [tri for a, b, c in faces for tri in _split_triangle(a, b, c, points, middle)]
    return np.asarray(center, float) + radius * np.array(points), np.array(faces, np.int64)


def _split_triangle(
    a: int, b: int, c: int, points: list[NDArray[np.float64]], middle: dict[tuple[int, int], int]
) -> list[list[int]]:
    """The 4 triangles of (a, b, c) cut at its edges' midpoints, pushed onto the unit sphere (each
    midpoint made once, shared with the neighbour across its edge)."""

    def mid(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in middle:
            m = points[i] + points[j]
            points.append(m / np.linalg.norm(m))
            middle[key] = len(points) - 1
        return middle[key]

    ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
    return [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]


class Simulator3:
    """The coupled 3-D tissue-needle simulator of a :class:`~needle_py.tissue.scene3.Scene3` (model §14).

    Parameters
    ----------
    scene : Scene3
        The problem: its tissue is meshed, its far side held, its obstacles and target made closed
        surfaces, and, unless ``rigid``, the stiffness factorised once.
    rigid : bool
        Switch deformation off (the kinematic setting).
    coarsening : int
        Solve the tissue on cubes this many times larger, covering the scene's
        (:meth:`~needle_py.tissue.scene3.Scene3.tissue_mesh`), the tissue still ending where the
        scene's mesh does (a tip beyond it has exited): a planner's tissue
        (:attr:`~needle_py.planning.PlannerSettings.coarsening`). 1: the scene's mesh.

    Examples
    --------
    >>> sim = Simulator3(Scene3.builtin("block3d"), rigid=True)
    >>> states = sim.rollout(sim.initial_state(), [[4.0, 0.0, 0.5]] * 5)
    >>> round(states[-1].inserted_length, 6)
    20.0
    """

    def __init__(self, scene: Scene3, rigid: bool = False, coarsening: int = 1) -> None:
        if not isinstance(scene, Scene3):
            raise ValueError(f"scene: expected a Scene3, got {type(scene).__name__}")
        self.scene = scene
        #: The tissue's cubes merged by this factor (1: the scene's mesh).
        self.coarsening = integer("coarsening", coarsening, minimum=1)
        check_thread_count()
        nodes, tetrahedra, fixed_dofs, config = scene.simulator_inputs(rigid=rigid, coarsening=coarsening)
        domain = config.get("domain")
        config = {k: v for k, v in config.items() if k not in ("rigid", "domain")}
        self._surfaces = [(np.asarray(v, float), np.asarray(t, np.int64)) for v, t in config["obstacles"]]
        target = config["target"]
        self._surfaces.append(sphere_surface(*target["sphere"]) if "sphere" in target else target["surface"])
        self._core = _core.Simulator3(nodes, tetrahedra, fixed_dofs, config, rigid=bool(rigid), domain=domain)
        self._bands = _BandCache()
        self._uncertainty = np.array(
            [float(getattr(scene.uncertainty, name)) for name in _core.UNCERTAINTY_NAMES], dtype=np.float64
        )
        self.entry = np.asarray(config["entry"], float)
        self.frame = np.asarray(config["frame"], float)
        v, t = self._surfaces[-1]
        #: The target's centre and its radius (a surface's: the farthest vertex from its mean), mm.
        self.target_center = (
            np.asarray(target["sphere"][0], float) if "sphere" in target else _volume_centroid(v, t)
        )
        #: The target sphere (centre (3,), radius) when the target is one, else None (a surface).
        self.target_sphere: tuple[NDArray[np.float64], float] | None = (
            (np.asarray(target["sphere"][0], float), float(target["sphere"][1]))
            if "sphere" in target
            else None
        )
        self.target_radius = float(
            target["sphere"][1]
            if "sphere" in target
            else np.linalg.norm(v - self.target_center, axis=1).max()
        )
        self._target_distance: TriangleSurface | None = None
        self._walls: list[TriangleSurface] | None = None
        self._deepest: NDArray[np.float64] | None = None

    def __reduce__(self) -> tuple[Any, tuple[Scene3, bool, int]]:
        """Pickled as (scene, rigid, coarsening): a worker process rebuilds it once
        (:func:`restored_simulator3`) and accepts its states there, the simulator's id being a hash
        of its inputs."""
        return restored_simulator3, (self.scene, self.rigid, self.coarsening)

    def coarsened(self, coarsening: int) -> Simulator3:
        """This scene's simulator in the same tissue model, its cubes merged by ``coarsening``
        (itself at 1)."""
        if integer("coarsening", coarsening, minimum=1) == self.coarsening:
            return self
        return Simulator3(self.scene, rigid=self.rigid, coarsening=coarsening)

    @property
    def nodes(self) -> NDArray[np.float64]:
        """Reference node positions (n, 3), mm."""
        return self._core.nodes

    @property
    def tetrahedra(self) -> NDArray[np.int64]:
        """(m, 4), positively oriented."""
        return self._core.tetrahedra

    @property
    def fixed_dofs(self) -> NDArray[np.int64]:
        """The held dofs, node * 3 + component."""
        return self._core.fixed_dofs

    @property
    def rigid(self) -> bool:
        return self._core.rigid

    @property
    def parameter_names(self) -> list[str]:
        return self._core.parameter_names

    @property
    def nominal(self) -> NDArray[np.float64]:
        """The nominal parameters (7,) in :attr:`parameter_names` order."""
        return self._core.nominal

    def surfaces(self) -> list[tuple[NDArray[np.float64], NDArray[np.int64]]]:
        """The obstacles' closed surfaces in scene order, then the target's (a sphere triangulated),
        each (vertices (k, 3), triangles (t, 3)) in material coordinates."""
        return list(self._surfaces)

    def initial_state(self) -> State3:
        return self._core.initial_state()

    def step(self, state: State3, u: Any, s: Any = None) -> State3:
        """One stage with control u = (δ mm, c1, c2), with c1² + c2² <= 1, and parameters s (7,) or None (nominal)."""
        u_ = float_array("u", u, (3,))
        s_ = None if s is None else float_array("s", s, (7,))
        return self._core.step(state, u_, s_)

    def rollout(self, state: State3, controls: Any, s: Any = None) -> list[State3]:
        """The T + 1 states of controls (T, 3) from ``state`` (itself first); s (7,) for every stage,
        (T, 7) per stage, or None (nominal)."""
        c = np.asarray(controls, dtype=float)
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"controls: expected shape (T, 3), got {c.shape}")
        rows = None if s is None else np.atleast_2d(np.asarray(s, dtype=float))
        return self._core.rollout(state, c, rows)

    def expand(self, state: State3, controls: Any, s: Any = None) -> list[State3]:
        """One stage from ``state`` under each control (k, 3), in parallel: k states (a planner's
        expansion)."""
        c = float_array("controls", controls, (None, 3))
        s_ = None if s is None else float_array("s", s, (7,))
        return self._core.expand(state, c, s_)

    def planner_band(self, max_bytes: int = BAND_CACHE_BYTES) -> _core.PlannerBand3 | None:
        """An empty band that grows with a 3-D planner's explored region (model §11, §14), as
        :meth:`Simulator.planner_band`: at most ``max_bytes`` of compliance (the default
        :data:`BAND_CACHE_BYTES`: a 3-D tree's band is large). None in rigid tissue."""
        max_bytes = integer("max_bytes", max_bytes, minimum=0)
        return None if self.rigid else self._core.planner_band(max_bytes)

    def tree_search(self, seed: int, band: Any = None, **options: Any) -> _core.TreeSearch3:
        """The core's RRT search in 3-D from the initial state (``_core.TreeSearch3``, model §9),
        seeded by ``seed`` (an integer >= 0), expanding on a planner ``band`` (:meth:`planner_band`)
        or with full steps (None); ``options`` as for :meth:`Simulator.tree_search`, as
        :class:`~needle_py.planning.planner3.RrtPlanner3` derives them."""
        seed = seed_of(seed)
        if band is not None and not isinstance(band, _core.PlannerBand3):
            raise ValueError(
                f"band: expected a 3-D planner band of this simulator, got {type(band).__name__}"
            )
        return _core.TreeSearch3(self._core, seed, band=band, **options)

    def condensed_band(self, path: Any, width: float = DEFAULT_BAND_WIDTH) -> _core.Band3 | None:
        """The condensed tissue (model §11, §14) around a nominal shaft ``path`` (k, 3), material
        frame: the compliance between the dofs within reach of a tip that stays within ``width`` mm
        of the path, and of the target centre. ``|S|`` solves, parallel, once per (path, width) on
        this simulator (cached); None in rigid tissue."""
        if self.rigid:
            return None
        path_ = float_array("path", path, (None, 3))
        width = band_width(width)
        return self._bands.get(
            path_, width, lambda: self._core.condensed_band(path_, self.target_center[None, :], width)
        )

    def observe(self, state: State3, sensor: str = "tissue") -> NDArray[np.float64]:
        """The noise-free observation (model §14): ``"tissue"`` the tip in material coordinates (3,),
        ``"world"`` the images of the tip and of the target centre (6,)."""
        return self._core.observe(state, check_choice("sensor", sensor, SENSORS))

    def monte_carlo(
        self,
        start: State3,
        nominal: tuple[Any, Any, Any],
        gains: tuple[Any, ...],
        band: _core.Band3 | None,
        **options: Any,
    ) -> _core.MonteCarloRuns:
        """The core's closed-loop runs of a 3-D plan (model §8, §14), in parallel: ``nominal`` = (x*
        (T+1, 7) in the entry frame's chart, z* (T+1, n_z), u* (T, 3)), ``gains`` = (L, K, A, B, H),
        on ``band`` or with full steps; ``options``: ``mode``, ``sensor``, ``seed``, ``first_run``,
        ``n_runs``, ``keep_trajectories``. The draws come from the scene's uncertainty."""
        return self._closed_loop(self._core.monte_carlo, start, nominal, gains, band, options)

    def monte_carlo_on_normals(
        self,
        start: State3,
        nominal: tuple[Any, Any, Any],
        gains: tuple[Any, ...],
        band: _core.Band3 | None,
        **options: Any,
    ) -> _core.MonteCarloRuns:
        """:meth:`monte_carlo`'s runs driven by chosen standard normals: ``options`` are ``mode``,
        ``sensor``, ``normals`` (n_runs, d) a row per run in the streams' layout
        (:meth:`monte_carlo_draw_size`), ``keep_trajectories`` (the first rows'). Row i gives the
        run :meth:`monte_carlo` makes from a stream whose normals are that row, exactly."""
        return self._closed_loop(self._core.monte_carlo_on_normals, start, nominal, gains, band, options)

    def _closed_loop(
        self,
        runs: Any,
        start: State3,
        nominal: tuple[Any, Any, Any],
        gains: tuple[Any, ...],
        band: _core.Band3 | None,
        options: dict[str, Any],
    ) -> _core.MonteCarloRuns:
        """The core's closed-loop ``runs`` (a method of the core simulator) of a plan, in the entry
        frame's chart and the scene's uncertainty."""
        x, z, u = (np.ascontiguousarray(a, dtype=np.float64) for a in nominal)
        return runs(  # type: ignore[no-any-return]
            start, x, z, u, *gains, chart=np.ascontiguousarray(self.frame), uncertainty=self._uncertainty,
            band=band, **options,
        )  # fmt: skip

    @staticmethod
    def monte_carlo_draw_size(n_stages: int, mode: str, sensor: str) -> int:
        """d, how many standard normals one 3-D run of ``n_stages`` stages consumes, in the order the
        core reads them: s_p (ln E, ν, ln μ_f, ln F_c), the initial error of (P_tip, ξ) (6), then per
        stage s_p again (mode ``"per_stage"``, after the first stage), s_a (e_δ, e_κ1, e_κ2) and the
        imaging noise (n_z: 3 tissue, 6 world)."""
        check_choice("mode", mode, NOISE_MODELS)
        check_choice("sensor", sensor, SENSORS)
        return int(
            _core.Simulator3.monte_carlo_draw_size(integer("n_stages", n_stages, minimum=0), mode, sensor)
        )

    def monte_carlo_draws(
        self, seed: int, run: int, n_stages: int, mode: str, sensor: str
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The draws of run ``run`` of the stream keyed by ``seed``, exactly as :meth:`monte_carlo`
        makes them: (s (T, 7), initial error of (P_tip, ξ) (6,), imaging (T, n_z))."""
        return self._core.monte_carlo_draws(
            seed=seed_of(seed),
            run=int(run),
            n_stages=int(n_stages),
            mode=check_choice("mode", mode, NOISE_MODELS),
            sensor=check_choice("sensor", sensor, SENSORS),
            uncertainty=self._uncertainty,
        )

    def monte_carlo_draws_from_normals(
        self, normals: Any, n_stages: int, mode: str, sensor: str
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The draws :meth:`monte_carlo_on_normals` makes from one row of standard normals (d,), as
        :meth:`monte_carlo_draws` returns them."""
        T = integer("n_stages", n_stages, minimum=0)
        d = self.monte_carlo_draw_size(T, mode, sensor)
        xi = float_array("normals", normals, (d,))
        return self._core.monte_carlo_draws_from_normals(
            np.ascontiguousarray(xi), n_stages=T, mode=mode, sensor=sensor, uncertainty=self._uncertainty
        )

    def condensed_rollout(
        self, state: State3, controls: Any, band: _core.Band3, s: Any = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """:meth:`rollout` with the tissue solved on ``band`` (equal to it to round-off): the tips
        (T+1, 3) and frames (T+1, 3, 3), material frame, ``state``'s first, and whether the run left
        the band and finished with full steps. No states come back: a condensed field is exact on
        the band alone."""
        if not isinstance(band, _core.Band3):
            raise ValueError(f"band: expected a Band3 of this simulator, got {type(band).__name__}")
        c = float_array("controls", controls, (None, 3))
        rows = None if s is None else np.atleast_2d(np.asarray(s, dtype=float))
        tips, frames, fell_back = self._core.condensed_rollout(state, c, band, rows)
        return tips, frames, bool(fell_back)

    def linearize(
        self, states: Sequence[Any], controls: Any, sensor: str, band: _core.Band3 | None = None
    ) -> _core.Linearization:
        """Model §5's finite differences around a plan's T+1 states and T controls, ξ in the entry
        frame's chart (:meth:`reduced`), in the core: in parallel, GIL released, on ``band``
        (condensed, equal to full solves to round-off) or with full solves."""
        if band is not None and not isinstance(band, _core.Band3):
            raise ValueError(f"band: expected a Band3 of this simulator, got {type(band).__name__}")
        c = float_array("controls", controls, (None, 3))
        return self._core.linearize(list(states), c, np.ascontiguousarray(self.frame), sensor, band)

    def reduced(self, state: State3, nominal_frame: Any = None) -> NDArray[np.float64]:
        """x = (P_tip, ξ, L) (7,), material frame: ξ the rotation vector with R = R* exp([ξ]×) against
        ``nominal_frame`` (3, 3) (default the entry frame)."""
        frame = self.frame if nominal_frame is None else float_array("nominal_frame", nominal_frame, (3, 3))
        return self._core.reduced(state, np.ascontiguousarray(frame))

    def with_reduced(self, state: State3, x: Any, nominal_frame: Any = None, s: Any = None) -> State3:
        """``state`` with its reduced state replaced by x (7,) in the chart of :meth:`reduced`: the tip
        moved, the frame turned, L changed, the slack kept and (deforming) the tip's loads moved with it
        by one solve (model §14)."""
        frame = self.frame if nominal_frame is None else float_array("nominal_frame", nominal_frame, (3, 3))
        x_ = float_array("x", x, (7,))
        s_ = None if s is None else float_array("s", s, (7,))
        return self._core.with_reduced(state, x_, np.ascontiguousarray(frame), s_)

    def regions_at(self, points: Any) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
        """Which regions hold material points (k, 3): (in the tissue (k,), in each obstacle (k,
        n_obstacles), in the target (k,)), the simulator's own queries."""
        p = float_array("points", points, (None, 3))
        return self._core.regions_at(np.ascontiguousarray(p))

    def target_margin(self, points: Any) -> NDArray[np.float64]:
        """The signed distance of material points (k, 3) inside the target, (k,) mm: positive inside,
        negative outside, the 3-D form of :meth:`~needle_py.tissue.scene.Target.margin`. A sphere's
        r − ‖p − c‖; a surface's (a mask's marching-cubes surface, a surface file) distance to its
        triangles (:class:`~needle_py._util.geometry.TriangleSurface`), signed by the simulator's own
        containment (:meth:`regions_at`), so that a point is inside exactly when the core's success rule
        says the tip is in the target."""
        p = float_array("points", np.atleast_2d(np.asarray(points, dtype=float)), (None, 3))
        if self.target_sphere is not None:
            centre, radius = self.target_sphere
            return np.asarray(radius - np.linalg.norm(p - centre, axis=1), dtype=np.float64)
        if self._target_distance is None:
            self._target_distance = TriangleSurface(*self._surfaces[-1])
        d = self._target_distance.distance(p)
        return np.where(self.regions_at(p)[2], d, -d)

    def wall_distance(self, points: Any) -> NDArray[np.float64]:
        """Distance (k,) of material points (k, 3) to the nearest obstacle surface or boundary face of
        the tissue mesh, mm (unsigned: a point inside an obstacle has collided)."""
        p = float_array("points", np.atleast_2d(np.asarray(points, dtype=float)), (None, 3))
        if self._walls is None:
            nodes = np.asarray(self.nodes)
            walls = [TriangleSurface(v, t) for v, t in self._surfaces[:-1]]
            self._walls = [*walls, TriangleSurface(nodes, boundary_faces(self.tetrahedra, nodes))]
        return np.asarray(np.min([wall.distance(p) for wall in self._walls], axis=0), dtype=np.float64)

    @property
    def target_deepest_point(self) -> NDArray[np.float64]:
        """The target's point farthest inside it (3,), material frame, mm: a sphere's centre; a
        surface's from a distance transform of the simulator's containment sampled on a grid of
        :data:`DEEPEST_POINT_CELLS` cells along the surface's longest side (the deepest of its
        deepest cells by exact margin), then a compass search on the exact margin (26 directions,
        the step halved from half a cell to 1/64 of one): on an L of 4 mm arms, 2 mm deep less 2 µm."""
        if self._deepest is None:
            if self.target_sphere is not None:
                self._deepest = np.array(self.target_sphere[0], dtype=np.float64)
            else:
                self._deepest = self._surface_deepest_point()
            self._deepest.flags.writeable = False
        return self._deepest

    def _surface_deepest_point(self) -> NDArray[np.float64]:
        from scipy.ndimage import distance_transform_edt

        vertices = self._surfaces[-1][0]
        lo, hi = vertices.min(axis=0), vertices.max(axis=0)
        h = float((hi - lo).max()) / DEEPEST_POINT_CELLS
        axes = [np.arange(a - h, b + 1.5 * h, h) for a, b in zip(lo, hi, strict=True)]  # a cell outside
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        inside = self.regions_at(grid.reshape(-1, 3))[2].reshape(grid.shape[:3])
        if not inside.any():
            raise ValueError("target: no point of a grid over its surface is inside it")
        depth = distance_transform_edt(inside, sampling=h).reshape(-1)
        best = np.argsort(depth, kind="stable")[::-1][:DEEPEST_POINT_CANDIDATES]
        points = grid.reshape(-1, 3)[best]
        margins = self.target_margin(points)
        point, margin = points[int(np.argmax(margins))], float(margins.max())
        # Then a compass search on the exact margin, the step halved down to 1/64 of a cell: a grid
        # point lies up to half a cell off a ridge of equal depth (an arm's axis), which only diagonal
        # moves climb where two or three faces are equally near.
        moves = np.array([m for m in itertools.product((-1.0, 0.0, 1.0), repeat=3) if any(m)])
        step = 0.5 * h
        while step > h / 64:
            trial = point + step * moves
            depth = self.target_margin(trial)
            if depth.max() > margin:
                point, margin = trial[int(np.argmax(depth))], float(depth.max())
            else:
                step *= 0.5
        return np.array(point, dtype=np.float64)

    def world_points(self, state: State3, points: Any) -> NDArray[np.float64]:
        """Material points (k, 3) where the state's field has carried them, mm."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return self._core.world_points(state, p)

    def needle_world_length(self, state: State3) -> float:
        return self._core.needle_world_length(state)
