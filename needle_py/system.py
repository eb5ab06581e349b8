"""The system contract (DESIGN §12): what the method needs from a simulator of a deformable system.

The published method takes a simulator g, the uncertain parameters s and their distribution, a
sensor model, a start state and a target region; nothing in linearisation, LQG, LQG-MP, the
estimator, Monte Carlo or selection depends on the needle. :class:`System` is that input as a
``typing.Protocol``: the needle :class:`~needle_py.simulator.Simulator` implements it with its Rust
fast paths, and any object with these members (a SOFA wrapper, a learned model, the scikit-fem
tissue of the manipulation scenario) runs through the same pipeline on the generic Python paths.

Variables, as in DESIGN §5: y the full state (opaque to the method, immutable, picklable); x the
reduced state (n_x,) the controller and the estimator work in; u the control (n_u,); s the
parameters in the system's own values (n_s,), persistent ones first then the per-stage (actuation)
ones; z an observation (n_z,). The linear model perturbs the parameters in their *coordinates*
θ = log s where :attr:`ParameterModel.log` says so, else θ = s; the distribution of θ is Gaussian.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

#: Constraint rows of one stage on the deviation x̄_t ~ N(mean, cov): (a (k, n_x), b (k,)) meaning
#: ``a @ x̄_t <= b`` is safe, or None when nothing is within reach.
StageConstraints = Callable[[int, NDArray[np.float64], NDArray[np.float64]], "tuple[NDArray[np.float64], NDArray[np.float64]] | None"]
#: Gaussian mass of the goal region for the final deviation: ``mass(mean, cov) -> float in [0, 1]``.
GoalMass = Callable[[NDArray[np.float64], NDArray[np.float64]], float]


@dataclass(frozen=True)
class ParameterModel:
    """The uncertain parameters s = (s_p, s_a) and their distribution.

    Attributes
    ----------
    names : (n_s,) str
        Persistent parameters first (drawn once per run, or every stage under the per-stage model),
        then the actuation errors (drawn every stage).
    nominal : (n_s,)
        Nominal values (not coordinates); actuation errors are usually 0.
    log : (n_s,) bool
        Whether the linear model and the distribution use ln s (positive scale parameters).
    n_persistent : int
        How many of ``names`` are persistent.
    cov_persistent : (n_p, n_p)
        Covariance of θ_p around the nominal.
    cov_actuation : (n_a, n_a)
        Covariance of θ_a, each stage, around the nominal.
    fd_steps : (n_s,)
        Central finite-difference half-widths in θ (DESIGN §5).
    """

    names: tuple[str, ...]
    nominal: NDArray[np.float64]
    log: NDArray[np.bool_]
    n_persistent: int
    cov_persistent: NDArray[np.float64]
    cov_actuation: NDArray[np.float64]
    fd_steps: NDArray[np.float64]

    @property
    def persistent_names(self) -> tuple[str, ...]:
        return self.names[: self.n_persistent]

    @property
    def actuation_names(self) -> tuple[str, ...]:
        return self.names[self.n_persistent :]

    def coordinates(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        """θ of values s (..., n_s)."""
        s = np.asarray(s, dtype=np.float64)
        return np.where(self.log, np.log(np.where(self.log, s, 1.0)), s)

    def values(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """s of coordinates θ (..., n_s)."""
        theta = np.asarray(theta, dtype=np.float64)
        return np.where(self.log, np.exp(theta), theta)


@dataclass(frozen=True)
class Outcome:
    """What a state says about the task: ``collided`` (with an obstacle, which one in
    ``obstacle``, −1 if none), ``exited`` (left the workspace), ``reached`` (in the goal region).
    A run succeeds when its final state is ``reached`` and no state on the way ``collided`` or
    ``exited``; a run stops at the first state that collided or exited."""

    collided: bool
    exited: bool
    reached: bool
    obstacle: int = -1


@dataclass(frozen=True)
class FiniteDifferenceSteps:
    """Central finite-difference half-widths of x (n_x,) and u (n_u,); those of s are in
    :attr:`ParameterModel.fd_steps`."""

    x: NDArray[np.float64]
    u: NDArray[np.float64]


@dataclass(frozen=True)
class Noise:
    """The non-parametric uncertainty: the initial reduced state's covariance ``P0`` (n_x, n_x)
    and the imaging noise of each sensor, ``imaging[sensor]`` (n_z, n_z)."""

    P0: NDArray[np.float64]
    imaging: dict[str, NDArray[np.float64]] = field(default_factory=dict)


@runtime_checkable
class System(Protocol):
    """A simulator of a deformable system as the method needs it (DESIGN §12).

    Every method takes and returns numpy float64 arrays of the stated shapes; states are
    immutable. A method that cannot do what is asked raises ``ValueError`` naming its argument.
    """

    #: Names of the reduced-state coordinates, (n_x,), and of the controls, (n_u,).
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    #: Sensor names the system offers; :meth:`observe` takes one.
    sensors: tuple[str, ...]

    # -- dynamics

    def initial_state(self) -> Any:
        """y_0, the nominal start."""

    def step(self, y: Any, u: NDArray[np.float64], s: NDArray[np.float64]) -> Any:
        """y' = g(y, u, s); u is clamped to :meth:`control_bounds` by the system."""

    def reduced(self, y: Any) -> NDArray[np.float64]:
        """x of y, (n_x,)."""

    def with_reduced(self, y: Any, x: NDArray[np.float64]) -> Any:
        """y perturbed consistently so that ``reduced`` gives x (used by finite differences and to
        draw the initial state)."""

    def observe(self, y: Any, sensor: str) -> NDArray[np.float64]:
        """The noise-free observation h(y, 0), (n_z,); the imaging noise adds to it."""

    def outcome(self, y: Any) -> Outcome:
        """Collision, exit and goal of a state."""

    # -- uncertainty and limits

    @property
    def parameter_model(self) -> ParameterModel:
        """The parameters s, their nominal values, coordinates and distribution."""

    @property
    def noise(self) -> Noise:
        """P_0 and the imaging noise per sensor."""

    def control_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(low (n_u,), high (n_u,)): the controls the system accepts."""

    @property
    def fd_steps(self) -> FiniteDifferenceSteps:
        """Finite-difference half-widths of x and u."""

    # -- the estimator's geometry in x-space (DESIGN §7)

    def stage_constraints(self, x_nominal: NDArray[np.float64]) -> StageConstraints:
        """Constraint rows per stage around the nominal reduced states (T+1, n_x)."""

    def goal_mass(self, x_final_nominal: NDArray[np.float64]) -> GoalMass:
        """Gaussian mass of the goal region for the final deviation around x*_T."""

    def tracking_cost(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(C (n_x, n_x), D (n_u, n_u)): the LQR stage weights of the deviation."""

    # -- what a planner needs

    def sample(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """A random reduced state (n_x,) to grow the tree towards (goal-biased if it likes)."""

    def distance(self, x: NDArray[np.float64], xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distances from reduced states xs (k, n_x) to x (n_x,), (k,)."""

    def propose(self, y: Any, target: NDArray[np.float64], rng: np.random.Generator, k: int) -> NDArray[np.float64]:
        """k candidate controls (k, n_u) that steer y towards the reduced state ``target``."""
