"""Type stubs of the compiled core (rust/needle-py). Shapes in the docstrings."""

from typing import Any

import numpy as np
from numpy.typing import NDArray

PARAMETER_NAMES: list[str]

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

class State:
    """Full simulator state y (DESIGN §4); immutable, picklable."""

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
    def reached(self) -> bool: ...
    @property
    def control(self) -> tuple[float, float] | None: ...
    @property
    def clamped(self) -> bool: ...
    @property
    def nbytes(self) -> int: ...
    @property
    def simulator_id(self) -> int: ...
    @staticmethod
    def _from_bytes(data: bytes) -> State: ...

class Simulator:
    def __init__(
        self,
        tissue: NDArray[np.float64],
        element_size: float,
        fixed_edges: list[int],
        entry: list[float],
        heading: float,
        max_curvature: float,
        insertion_min: float,
        insertion_max: float,
        kernel_radius: float,
        nominal: list[float],
        obstacles: list[NDArray[np.float64]],
        target_center: list[float],
        target_radius: float | None = None,
        target_polygon: NDArray[np.float64] | None = None,
        rigid: bool = False,
        mesh_nodes: NDArray[np.float64] | None = None,
        mesh_triangles: NDArray[np.int64] | None = None,
    ) -> None: ...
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
    def static_displacements(self, forces: NDArray[np.float64], s: NDArray[np.float64] | None = None) -> NDArray[np.float64]: ...
    def expand(self, state: State, controls: NDArray[np.float64], s: NDArray[np.float64] | None = None) -> list[State]: ...
    def with_reduced(self, state: State, x: NDArray[np.float64]) -> State: ...
    def linearize(
        self, states: list[State], controls: NDArray[np.float64], s: NDArray[np.float64] | None, world_sensor: bool
    ) -> dict[str, NDArray[np.float64]]:
        """A, B, V, S, Phi, H, Hs (and Gamma, Omega, Psi for the world sensor) as arrays."""
    def monte_carlo(
        self, start: State, x_nominal: NDArray[np.float64], z_nominal: NDArray[np.float64],
        controls: NDArray[np.float64], l: NDArray[np.float64], k: NDArray[np.float64], a: NDArray[np.float64],
        b: NDArray[np.float64], h: NDArray[np.float64], uncertainty: list[float], persistent: bool,
        world_sensor: bool, seed: int, first_run: int, n_runs: int, keep_trajectories: int,
    ) -> dict[str, NDArray[Any]]:
        """Runs first_run … first_run + n_runs − 1: outcome arrays per run (success, collided, …)."""
    def reduced(self, state: State) -> NDArray[np.float64]: ...
    def observe(self, state: State, world: bool) -> NDArray[np.float64]: ...
    def deformed_nodes(self, state: State) -> NDArray[np.float64]: ...
    def world_points(self, state: State, points_: NDArray[np.float64]) -> NDArray[np.float64]: ...
    def needle_world_length(self, state: State) -> float: ...

class ObstacleGeometry:
    """Obstacle polygons and the tissue outline for local convexification (DESIGN §7)."""
    def __init__(self, obstacles: list[NDArray[np.float64]], tissue: NDArray[np.float64] | None = None) -> None: ...
    @property
    def n_obstacles(self) -> int: ...
    def convexify(
        self, mean: NDArray[np.float64], cov: NDArray[np.float64], max_sigma: float = 3.5, include_tissue: bool = True
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """-> a (k,2) unit normals, b (k,), source (k,) obstacle index or -1 for tissue, sigmas (k,), fraction (k,)."""
    def segment_constraints(
        self,
        start: NDArray[np.float64],
        end: NDArray[np.float64],
        deviation_mean: NDArray[np.float64],
        cov: NDArray[np.float64],
        points_per_segment: int = 4,
        max_sigma: float = 3.5,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """Same tuple; a x̄ <= b on the stage-t tip deviation."""
