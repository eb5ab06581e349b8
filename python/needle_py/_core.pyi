"""Type stubs of the compiled core (rust/needle-py). Shapes in the docstrings."""

from typing import Any, final

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "mesh_polygon",
    "solve_static",
    "solve_static_tetrahedra",
    "State",
    "Simulator",
    "State3",
    "Simulator3",
    "Linearization",
    "MonteCarloRuns",
    "Band",
    "Band3",
    "PlannerBand",
    "PlannerBand3",
    "TreeSearch",
    "TreeSearch3",
    "reachability",
    "PARAMETER_NAMES",
    "PARAMETER_NAMES_3",
    "PERSISTENT_NAMES",
    "ACTUATION_NAMES",
    "UNCERTAINTY_NAMES",
    "SENSORS",
    "MAX_NODES",
    "MAX_TRIANGLES",
    "MAX_TETRAHEDRA",
    "MAX_THREADS",
    "FD_STEPS",
    "ObstacleGeometry",
]

PARAMETER_NAMES: list[str]
PARAMETER_NAMES_3: list[str]
"""The 3-D needle's parameters (model §14): the 2-D six with curvature_error split into its two
components in the tip's normal plane."""
"""s = (E, ν, μ_f, F_c, e_δ, e_κ), in array order."""
PERSISTENT_NAMES: list[str]
"""Columns of S and H^s: (ln E, ν, ln μ_f, ln F_c)."""
ACTUATION_NAMES: list[str]
"""Columns of V: (e_δ, e_κ)."""
UNCERTAINTY_NAMES: list[str]
"""Fields of the scene's [uncertainty] table the core reads."""
SENSORS: list[str]
MAX_NODES: int
"""Largest mesh the core builds or accepts, in nodes."""
MAX_TRIANGLES: int
"""Largest mesh in triangles."""
MAX_TETRAHEDRA: int
"""Largest tetrahedral mesh, in tetrahedra."""
MAX_THREADS: int
"""Most worker threads ``needle-plan --jobs`` accepts."""
FD_STEPS: dict[str, float]
"""The core's finite-difference steps (``needle_core::linearize::FD_STEPS``), by field: position, heading,
length (x: mm, rad, mm), insertion, curvature (u: mm, command), insertion_error, curvature_error (e_κ as a
fraction of κ_max), log_parameter (ln E, ln μ_f, ln F_c), poisson_ratio (ν, shrunk near its bounds)."""

def mesh_polygon(polygon: NDArray[np.float64], element_size: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(p, 2) polygon -> nodes (n, 2), CCW triangles (m, 3)."""

def solve_static(
    nodes: NDArray[np.float64],
    triangles: NDArray[np.int64],
    youngs_modulus: float,
    poisson_ratio: float,
    fixed_nodes: NDArray[np.int64],
    nodal_forces: NDArray[np.float64],
    fixed_values: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Plane-strain P1 displacements (n, 2)."""

def solve_static_tetrahedra(
    nodes: NDArray[np.float64],
    tetrahedra: NDArray[np.int64],
    youngs_modulus: float,
    poisson_ratio: float,
    fixed_dofs: NDArray[np.int64],
    nodal_forces: NDArray[np.float64],
    fixed_values: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], int]:
    """3-D P1 tetrahedra: displacements (n, 3) with the dofs node * 3 + component in fixed_dofs held,
    and how many inverted tetrahedra were reoriented."""

@final
class State:
    """Full simulator state y (model §4); immutable, picklable."""

    @property
    def stage(self) -> int: ...
    @property
    def inserted_length(self) -> float: ...
    @property
    def heading(self) -> float: ...
    @property
    def tip_pose(self) -> NDArray[np.float64]:
        """(3,): world tip position and heading."""
    @property
    def is_partial(self) -> bool:
        """A planner's state on a growing band: its field is exact near the explored region only."""
    @property
    def tip_material(self) -> NDArray[np.float64]:
        """(2,): tip in the tissue frame."""
    @property
    def displacements(self) -> NDArray[np.float64]:
        """(n_nodes, 2)."""
    def shaft_material(self) -> NDArray[np.float64]:
        """(k+1, 2)."""
    def shaft_world(self) -> NDArray[np.float64]:
        """(k+1, 2)."""
    def cut_lengths(self) -> NDArray[np.float64]:
        """(k,): material arc length of each cut."""
    @property
    def collided(self) -> bool: ...
    @property
    def collision_obstacle(self) -> int | None: ...
    @property
    def collision_stage(self) -> int | None: ...
    @property
    def exited(self) -> bool: ...
    @property
    def reached(self) -> bool:
        """The tip ended some stage in the target (sticky)."""
    @property
    def in_target(self) -> bool:
        """The tip lies in the target now."""
    @property
    def success(self) -> bool:
        """No collision, never out of the tissue, the tip in the target (model §7)."""
    @property
    def control(self) -> tuple[float, float] | None: ...
    @property
    def clamped(self) -> bool: ...
    @property
    def nbytes(self) -> int: ...
    @property
    def simulator_id(self) -> int: ...
    def __reduce__(self) -> tuple[Any, tuple[bytes]]: ...
    @staticmethod
    def _from_bytes(data: bytes) -> State:
        """Decodes a pickled state; ValueError if it is corrupted."""

@final
class Linearization:
    """The linear model of one plan (model §5; §14 in 3-D); stage t = 1 … T at index t − 1. In 2-D
    n_x = 4, n_u = n_a = 2; in 3-D n_x = 7, n_u = n_a = 3."""

    @property
    def sensor(self) -> str: ...
    @property
    def stages(self) -> int: ...
    @property
    def A(self) -> NDArray[np.float64]:
        """(T, n_x, n_x)."""
    @property
    def B(self) -> NDArray[np.float64]:
        """(T, n_x, n_u)."""
    @property
    def V(self) -> NDArray[np.float64]:
        """(T, n_x, n_a): response to the stage's actuation errors."""
    @property
    def S(self) -> NDArray[np.float64]:
        """(T, n_x, 4): response to s_p."""
    @property
    def Phi(self) -> NDArray[np.float64]:
        """(T+1, n_x, 4): ∂x_t/∂s_p from whole rollouts."""
    @property
    def H(self) -> NDArray[np.float64]:
        """(T+1, n_z, n_x)."""
    @property
    def Hs(self) -> NDArray[np.float64]:
        """(T+1, n_z, 4): Ψ − HΦ."""
    @property
    def Psi(self) -> NDArray[np.float64]:
        """(T+1, n_z, 4): ∂z_t/∂s_p from whole rollouts."""
    @property
    def Gamma(self) -> NDArray[np.float64] | None:
        """World sensor: (T+1, n_x + n_a T, n_x); None for the tissue sensor."""
    @property
    def Omega(self) -> NDArray[np.float64] | None:
        """World sensor: (T+1, n_x + n_a T, n_z); None for the tissue sensor."""

@final
class Band:
    """Condensed tissue along a plan (model §11)."""

    @property
    def dofs(self) -> int: ...
    @property
    def nodes(self) -> int: ...
    @property
    def nbytes(self) -> int: ...
    @property
    def margin(self) -> float: ...
    @property
    def radius(self) -> float: ...
    @property
    def poisson_ratio(self) -> float: ...

@final
class Band3:
    """Condensed tetrahedral tissue along a 3-D plan (model §11, §14)."""

    @property
    def dofs(self) -> int: ...
    @property
    def nodes(self) -> int: ...
    @property
    def nbytes(self) -> int: ...
    @property
    def margin(self) -> float: ...
    @property
    def radius(self) -> float: ...
    @property
    def poisson_ratio(self) -> float: ...

@final
class PlannerBand:
    """A planner's growing band (model §11)."""

    @property
    def dofs(self) -> int: ...
    @property
    def nbytes(self) -> int: ...
    @property
    def max_bytes(self) -> int: ...
    @property
    def radius(self) -> float: ...

@final
class PlannerBand3:
    """A 3-D planner's growing band (model §11, §14)."""

    @property
    def dofs(self) -> int: ...
    @property
    def nbytes(self) -> int: ...
    @property
    def max_bytes(self) -> int: ...
    @property
    def radius(self) -> float: ...

@final
class MonteCarloRuns:
    """Outcomes of a range of closed-loop runs, one entry per run."""

    @property
    def success(self) -> NDArray[np.bool_]: ...
    @property
    def collided(self) -> NDArray[np.bool_]: ...
    @property
    def exited(self) -> NDArray[np.bool_]: ...
    @property
    def in_target(self) -> NDArray[np.bool_]: ...
    @property
    def collision_obstacle(self) -> NDArray[np.int64]:
        """(n,): first obstacle hit, -1 without a collision."""
    @property
    def collision_stage(self) -> NDArray[np.int64]:
        """(n,): stage of the first collision, -1 without one."""
    @property
    def final_deviation(self) -> NDArray[np.float64]:
        """(n, 4): x_T − x*_T."""
    @property
    def fell_back(self) -> NDArray[np.bool_]:
        """(n,): runs that left the condensed band and finished with full steps."""
    @property
    def trajectories(self) -> NDArray[np.float64]:
        """(k, T+1, 4): the kept runs' reduced states."""

@final
class TreeSearch:
    """The planner's search (needle-core ``planner``): a reachability-guided RRT, resumable."""

    def __new__(
        cls,
        simulator: Simulator,
        seed: int,
        *,
        n_controls: int,
        goal_bias: float,
        n_candidates: int,
        max_tree_iterations: int,
        insertion_range: tuple[float, float],
        max_command: float,
        max_stages: int,
        band: PlannerBand | None = None,
    ) -> TreeSearch: ...
    def run(self, max_iterations: int, seconds: float) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """Until a plan (controls (T, 2), tip path (T+1, 2)), ``max_iterations`` in all, or ``seconds``."""
    def new_tree(self) -> None: ...
    @property
    def iterations(self) -> int: ...
    @property
    def trees(self) -> int: ...
    @property
    def steps(self) -> int: ...
    @property
    def tree_size(self) -> int: ...

@final
class TreeSearch3:
    """The planner's search in 3-D (needle-core ``planner3``), on a growing band or with full steps, resumable."""

    def __new__(
        cls,
        simulator: Simulator3,
        seed: int,
        *,
        n_controls: int,
        goal_bias: float,
        n_candidates: int,
        max_tree_iterations: int,
        insertion_range: tuple[float, float],
        max_command: float,
        max_stages: int,
        band: PlannerBand3 | None = None,
    ) -> TreeSearch3: ...
    def run(self, max_iterations: int, seconds: float) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """Until a plan (controls (T, 3), tip path (T+1, 3)), ``max_iterations`` in all, or ``seconds``."""
    def new_tree(self) -> None: ...
    @property
    def iterations(self) -> int: ...
    @property
    def trees(self) -> int: ...
    @property
    def steps(self) -> int: ...
    @property
    def tree_size(self) -> int: ...

def reachability(
    positions: NDArray[np.float64], headings: NDArray[np.float64], sample: tuple[float, float]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Distance to ``sample`` and curvature of the arc through it from each tip (k, 2) with heading (k,)."""

@final
class Simulator:
    def __new__(
        cls, scene: Any, *, rigid: bool = False, mesh: tuple[NDArray[np.float64], NDArray[np.int64]] | None = None
    ) -> Simulator:
        """``scene``: a needle_py Scene or its to_dict(); ``mesh``: (nodes (n, 2), triangles (m, 3))."""
    @property
    def nodes(self) -> NDArray[np.float64]: ...
    @property
    def triangles(self) -> NDArray[np.int64]: ...
    @property
    def fixed_nodes(self) -> NDArray[np.int64]: ...
    @property
    def rigid(self) -> bool: ...
    @property
    def id(self) -> int: ...
    @property
    def parameter_names(self) -> list[str]: ...
    @property
    def nominal(self) -> NDArray[np.float64]: ...
    def initial_state(self) -> State: ...
    def step(self, state: State, u: NDArray[np.float64], s: NDArray[np.float64] | None = None) -> State: ...
    def rollout(self, state: State, controls: NDArray[np.float64], s: NDArray[np.float64] | None = None) -> list[State]: ...
    def reduced_rollout(self, state: State, controls: NDArray[np.float64], band: Band, s: NDArray[np.float64] | None = None) -> tuple[NDArray[np.float64], bool]:
        """Reduced states (T + 1, 4), the start's first, of a rollout on a condensed band, and whether
        it fell back."""
    def static_displacements(self, forces: NDArray[np.float64], s: NDArray[np.float64] | None = None) -> NDArray[np.float64]: ...
    def expand(self, state: State, controls: NDArray[np.float64], s: NDArray[np.float64] | None = None, band: PlannerBand | None = None) -> list[State]: ...
    def planner_band(self, max_bytes: int) -> PlannerBand: ...
    def with_reduced(self, state: State, x: NDArray[np.float64]) -> State: ...
    def linearize(
        self, states: list[State], controls: NDArray[np.float64], sensor: str, band: Band | None = None
    ) -> Linearization: ...
    def monte_carlo(
        self,
        start: State,
        x_nominal: NDArray[np.float64],
        z_nominal: NDArray[np.float64],
        controls: NDArray[np.float64],
        L: NDArray[np.float64],
        K: NDArray[np.float64],
        A: NDArray[np.float64],
        B: NDArray[np.float64],
        H: NDArray[np.float64],
        *,
        mode: str,
        sensor: str,
        seed: int,
        first_run: int,
        n_runs: int,
        keep_trajectories: int,
        band: Band | None = None,
    ) -> MonteCarloRuns:
        """Runs first_run … first_run + n_runs − 1; trajectories of runs with index < keep_trajectories."""
    def monte_carlo_on_normals(
        self,
        start: State,
        x_nominal: NDArray[np.float64],
        z_nominal: NDArray[np.float64],
        controls: NDArray[np.float64],
        L: NDArray[np.float64],
        K: NDArray[np.float64],
        A: NDArray[np.float64],
        B: NDArray[np.float64],
        H: NDArray[np.float64],
        *,
        mode: str,
        sensor: str,
        normals: NDArray[np.float64],
        keep_trajectories: int,
        band: Band | None = None,
    ) -> MonteCarloRuns:
        """monte_carlo's runs on chosen standard normals (n_runs, d), a row per run (the layout of
        monte_carlo_normals); trajectories of the first keep_trajectories rows."""
    def monte_carlo_normals(
        self, *, seed: int, first_run: int, n_runs: int, n_stages: int, mode: str, sensor: str
    ) -> NDArray[np.float64]:
        """The standard normals (n_runs, d) monte_carlo maps to the draws of runs first_run … first_run + n_runs − 1."""
    @staticmethod
    def monte_carlo_draw_size(n_stages: int, mode: str, sensor: str) -> int:
        """d, the standard normals one run consumes: 4 + 3 + T (2 + n_z), plus 4 (T − 1) per stage."""
    def monte_carlo_draws(
        self, *, seed: int, run: int, n_stages: int, mode: str, sensor: str
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Run ``run``'s draws as monte_carlo makes them: s (T, 6) per stage, the initial tip-pose
        error (3,), the imaging noise (T, n_z) added to each stage's observation."""
    def condensed_band(self, path: NDArray[np.float64], extra: NDArray[np.float64], width: float) -> Band:
        """Compliance C_SS of the dofs near a nominal shaft path (k, 2) and extra points (m, 2)."""
    def reduced(self, state: State) -> NDArray[np.float64]: ...
    def observe(self, state: State, sensor: str) -> NDArray[np.float64]: ...
    def deformed_nodes(self, state: State) -> NDArray[np.float64]: ...
    def world_points(self, state: State, points: NDArray[np.float64]) -> NDArray[np.float64]: ...
    def needle_world_length(self, state: State) -> float: ...

@final
class ObstacleGeometry:
    """Obstacle polygons and the tissue outline for local convexification (model §7)."""
    def __new__(cls, obstacles: list[NDArray[np.float64]], tissue: NDArray[np.float64] | None = None) -> ObstacleGeometry: ...
    @property
    def n_obstacles(self) -> int: ...
    def convexify(
        self, mean: NDArray[np.float64], cov: NDArray[np.float64], max_sigma: float = ..., include_tissue: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """-> a (k,2) unit normals, b (k,), source (k,) obstacle index or -1 for tissue, sigmas (k,), fraction (k,).
        max_sigma defaults to the core's DEFAULT_MAX_SIGMA (3.5)."""
    def segment_constraints(
        self,
        start: NDArray[np.float64],
        end: NDArray[np.float64],
        deviation_mean: NDArray[np.float64],
        cov: NDArray[np.float64],
        points_per_segment: int = ...,
        max_sigma: float = ...,
        sweep: bool = True,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """Same tuple; a x̄ <= b on the stage-t tip deviation, the obstacles swept along the cut
        (sweep=True) or convexified at points_per_segment points. Defaults: the core's
        DEFAULT_POINTS_PER_SEGMENT (4) and DEFAULT_MAX_SIGMA (3.5)."""


@final
class State3:
    """A 3-D simulator state (model §14); immutable, picklable."""

    @property
    def stage(self) -> int: ...
    @property
    def inserted_length(self) -> float: ...
    @property
    def frame(self) -> NDArray[np.float64]:
        """(3, 3): the tip frame in the tissue frame, columns e1 (bevel), e2, the tangent."""
    @property
    def tip_material(self) -> NDArray[np.float64]:
        """(3,): tip in the tissue frame."""
    @property
    def tip_world(self) -> NDArray[np.float64]:
        """(3,): the tip's world position."""
    @property
    def direction_world(self) -> NDArray[np.float64]:
        """(3,): the channel's world direction at the tip."""
    @property
    def displacements(self) -> NDArray[np.float64]:
        """(n_nodes, 3)."""
    def shaft_material(self) -> NDArray[np.float64]:
        """(k+1, 3)."""
    def shaft_world(self) -> NDArray[np.float64]:
        """(k+1, 3)."""
    def cut_lengths(self) -> NDArray[np.float64]:
        """(k,): material arc length of each cut."""
    @property
    def collided(self) -> bool: ...
    @property
    def collision_obstacle(self) -> int | None: ...
    @property
    def collision_stage(self) -> int | None: ...
    @property
    def exited(self) -> bool: ...
    @property
    def reached(self) -> bool: ...
    @property
    def in_target(self) -> bool: ...
    @property
    def success(self) -> bool: ...
    @property
    def control(self) -> tuple[float, float, float] | None: ...
    @property
    def clamped(self) -> bool: ...
    @property
    def simulator_id(self) -> int: ...
    def __reduce__(self) -> tuple[Any, tuple[bytes]]: ...
    @staticmethod
    def _from_bytes(data: bytes) -> State3:
        """Decodes a pickled state; ValueError if it is corrupted."""

@final
class Simulator3:
    """The coupled 3-D tissue-needle simulator (model §14) on a tetrahedral mesh."""

    def __new__(
        cls,
        nodes: NDArray[np.float64],
        tetrahedra: NDArray[np.int64],
        fixed_dofs: NDArray[np.int64],
        config: dict[str, Any],
        *,
        rigid: bool = False,
        domain: tuple[NDArray[np.float64], NDArray[np.int64]] | None = None,
    ) -> Simulator3: ...
    @property
    def nodes(self) -> NDArray[np.float64]: ...
    @property
    def tetrahedra(self) -> NDArray[np.int64]: ...
    @property
    def fixed_dofs(self) -> NDArray[np.int64]: ...
    @property
    def rigid(self) -> bool: ...
    @property
    def id(self) -> int: ...
    @property
    def parameter_names(self) -> list[str]: ...
    @property
    def nominal(self) -> NDArray[np.float64]: ...
    def initial_state(self) -> State3: ...
    def step(self, state: State3, u: NDArray[np.float64], s: NDArray[np.float64] | None = None) -> State3: ...
    def expand(self, state: State3, controls: NDArray[np.float64], s: NDArray[np.float64] | None = None) -> list[State3]:
        """One stage from ``state`` for each control (k, 3), in parallel."""
    def rollout(
        self, state: State3, controls: NDArray[np.float64], s: NDArray[np.float64] | None = None
    ) -> list[State3]: ...
    def planner_band(self, max_bytes: int) -> PlannerBand3: ...
    def condensed_band(self, path: NDArray[np.float64], extra: NDArray[np.float64], width: float) -> Band3:
        """The band of half-width ``width`` mm around ``path`` (k, 3) plus the nodes near ``extra`` (m, 3)."""
    def condensed_rollout(
        self, state: State3, controls: NDArray[np.float64], band: Band3, s: NDArray[np.float64] | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """Tips (T+1, 3), frames (T+1, 3, 3) of a rollout on ``band`` and whether it left the band."""
    def linearize(
        self,
        states: list[State3],
        controls: NDArray[np.float64],
        chart: NDArray[np.float64],
        sensor: str,
        band: Band3 | None = None,
    ) -> Linearization:
        """The linear model around a plan's T+1 states and T controls, ξ against ``chart`` (model §14)."""
    def static_displacements(
        self, forces: NDArray[np.float64], s: NDArray[np.float64] | None = None
    ) -> NDArray[np.float64]:
        """(n, 3) under nodal forces (n, 3) with the cached factorisation."""
    def world_points(self, state: State3, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """(k, 3): material points (k, 3) where the state's field has carried them."""
    def needle_world_length(self, state: State3) -> float: ...
    def reduced(self, state: State3, nominal_frame: NDArray[np.float64]) -> NDArray[np.float64]: ...
    def with_reduced(
        self,
        state: State3,
        x: NDArray[np.float64],
        nominal_frame: NDArray[np.float64],
        s: NDArray[np.float64] | None = None,
    ) -> State3: ...
    def regions_at(
        self, points: NDArray[np.float64]
    ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]: ...
    def observe(self, state: State3, sensor: str) -> NDArray[np.float64]: ...
    def monte_carlo(
        self,
        start: State3,
        x_nominal: NDArray[np.float64],
        z_nominal: NDArray[np.float64],
        controls: NDArray[np.float64],
        L: NDArray[np.float64],
        K: NDArray[np.float64],
        A: NDArray[np.float64],
        B: NDArray[np.float64],
        H: NDArray[np.float64],
        *,
        chart: NDArray[np.float64],
        uncertainty: NDArray[np.float64],
        mode: str,
        sensor: str,
        seed: int,
        first_run: int,
        n_runs: int,
        keep_trajectories: int,
        band: Band3 | None = None,
    ) -> MonteCarloRuns: ...
    def monte_carlo_on_normals(
        self,
        start: State3,
        x_nominal: NDArray[np.float64],
        z_nominal: NDArray[np.float64],
        controls: NDArray[np.float64],
        L: NDArray[np.float64],
        K: NDArray[np.float64],
        A: NDArray[np.float64],
        B: NDArray[np.float64],
        H: NDArray[np.float64],
        *,
        chart: NDArray[np.float64],
        uncertainty: NDArray[np.float64],
        mode: str,
        sensor: str,
        normals: NDArray[np.float64],
        keep_trajectories: int,
        band: Band3 | None = None,
    ) -> MonteCarloRuns:
        """monte_carlo's runs on chosen standard normals (n_runs, d), a row per run."""
    @staticmethod
    def monte_carlo_draw_size(n_stages: int, mode: str, sensor: str) -> int:
        """d, the standard normals one 3-D run consumes: 4 + 6 + T (3 + n_z), plus 4 (T − 1) per stage."""
    def monte_carlo_draws(
        self,
        *,
        seed: int,
        run: int,
        n_stages: int,
        mode: str,
        sensor: str,
        uncertainty: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]: ...
    def monte_carlo_draws_from_normals(
        self,
        normals: NDArray[np.float64],
        *,
        n_stages: int,
        mode: str,
        sensor: str,
        uncertainty: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The draws monte_carlo_on_normals makes from one row of standard normals (d,)."""
