"""The system contract (model §12): what the method needs from a simulator of a deformable system.

The published method takes a simulator g, the uncertain parameters s and their distribution, a
sensor model, a start state and a target region; nothing in linearisation, LQG, LQG-MP, the
estimator, Monte Carlo or selection depends on the needle. :class:`System` is that input as a
``typing.Protocol``: the needle :class:`~needle_py.tissue.simulator.Simulator` implements it with its Rust
fast paths, and any object with these members (a SOFA wrapper, a learned model, the scikit-fem
tissue of the manipulation scenario) runs through the same pipeline on the generic Python paths.

Variables, as in model §5: y the full state (opaque to the method, immutable, picklable); x the
reduced state (n_x,) the controller and the estimator work in; u the control (n_u,); s the
parameters in the system's own values (n_s,), persistent ones first then the per-stage (actuation)
ones; z an observation (n_z,). The linear model perturbs the parameters in their *coordinates*
θ = log s where :attr:`ParameterModel.log` says so, else θ = s; the distribution of θ is Gaussian.
"""

from __future__ import annotations

import pickle
import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ._util.sealed import Sealed

#: Constraint rows of one stage on the deviation x̄_t ~ N(mean, cov): (a (k, n_x), b (k,)) meaning
#: ``a @ x̄_t <= b`` is safe, or None when nothing is within reach.
StageConstraints = Callable[
    [int, NDArray[np.float64], NDArray[np.float64]], "tuple[NDArray[np.float64], NDArray[np.float64]] | None"
]
#: Gaussian mass of the goal region for the final deviation: ``mass(mean, cov) -> float in [0, 1]``.
GoalMass = Callable[[NDArray[np.float64], NDArray[np.float64]], float]


@dataclass(frozen=True)
class ParameterModel(Sealed):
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
        Central finite-difference half-widths in θ (model §5).
    bounds : (n_s, 2), optional
        Open interval (low, high) of admissible values of each parameter that is not ``log``
        (±inf where unbounded; ignored for ``log`` ones, whose coordinates are unbounded). A
        central difference near a bound shrinks to a tenth of the distance to it
        (:meth:`fd_half_widths`), as the needle core does for ν in (−1, 0.5).
    """

    names: tuple[str, ...]
    nominal: NDArray[np.float64]
    log: NDArray[np.bool_]
    n_persistent: int
    cov_persistent: NDArray[np.float64]
    cov_actuation: NDArray[np.float64]
    fd_steps: NDArray[np.float64]
    bounds: NDArray[np.float64] | None = None

    @property
    def n_parameters(self) -> int:
        return len(self.names)

    @property
    def n_actuation(self) -> int:
        return len(self.names) - self.n_persistent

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

    def shifted(self, s: NDArray[np.float64], j: int, eps: float) -> NDArray[np.float64]:
        """s (n_s,) with coordinate θ_j moved by ``eps``: s_j e^eps for a log parameter (a relative
        change, computed so as the needle core computes it), s_j + eps otherwise."""
        out = np.array(s, dtype=np.float64)
        out[j] = out[j] * np.exp(eps) if self.log[j] else out[j] + eps
        return out

    def fd_half_widths(self, j: int) -> tuple[float, float]:
        """The sides (h₊, h₋) of the central difference in θ_j around the nominal: ``fd_steps[j]``,
        for a bounded non-log parameter no more than a tenth of the distance from the nominal to
        either bound (the response's derivatives grow near a bound, model §5)."""
        h = float(self.fd_steps[j])
        if self.bounds is not None and not self.log[j]:
            low, high = (float(b) for b in self.bounds[j])
            v = float(self.nominal[j])
            h = min(h, 0.1 * (high - v), 0.1 * (v - low))
        return h, h


@dataclass(frozen=True)
class Outcome(Sealed):
    """What a state says about the task: ``collided`` (with an obstacle, which one in
    ``obstacle``, −1 if none), ``exited`` (left the workspace), ``reached`` (in the goal region).
    A run succeeds when its final state is ``reached`` and no state on the way ``collided`` or
    ``exited``; a run stops at the first state that collided or exited."""

    collided: bool
    exited: bool
    reached: bool
    obstacle: int = -1


@dataclass(frozen=True)
class FiniteDifferenceSteps(Sealed):
    """Central finite-difference half-widths of x (n_x,) and u (n_u,); those of s are in
    :attr:`ParameterModel.fd_steps`."""

    x: NDArray[np.float64]
    u: NDArray[np.float64]


@dataclass(frozen=True)
class Noise(Sealed):
    """The non-parametric uncertainty: the initial reduced state's covariance ``P0`` (n_x, n_x)
    and the imaging noise of each sensor, ``imaging[sensor]`` (n_z, n_z)."""

    P0: NDArray[np.float64]
    imaging: dict[str, NDArray[np.float64]] = field(default_factory=dict)


@dataclass(frozen=True)
class RunDraws(Sealed):
    """Every random number one closed-loop Monte-Carlo run uses (model §8).

    Attributes
    ----------
    parameters : (T, n_s)
        Parameter values s of stage t = 1 … T (index t − 1): the persistent ones (equal across
        stages in mode ``"persistent"``) and that stage's actuation errors.
    initial : (n_x,)
        Error of the initial reduced state, x_0 = x*_0 + initial.
    imaging : (T, n_z)
        Imaging noise added to the observation after stage t = 1 … T.
    """

    parameters: NDArray[np.float64]
    initial: NDArray[np.float64]
    imaging: NDArray[np.float64]


@runtime_checkable
class System(Protocol):
    """A simulator of a deformable system as the method needs it (model §12).

    Every method takes and returns numpy float64 arrays of the stated shapes; states are
    immutable. A method that cannot do what is asked raises ``ValueError`` naming its argument.
    :func:`check_system` checks an object against this before long work, and the generic paths
    check what each method returns (:func:`checked_reduced`, :func:`checked_observation`, ...),
    so a wrong shape or a NaN is a ``ValueError`` naming the method, never a wrong result.

    Eight members are optional (:data:`OPTIONAL_MEMBERS`), read through :func:`history_sensors`,
    :func:`draw_run`, :func:`draws_from_normals`, :func:`draw_factors`, :func:`clamped_control`,
    :func:`workspace_dimension`, :func:`goal_support` and
    :func:`~needle_py.estimation.linearization.linearize`:

    ``history_sensors : tuple[str, ...]``
        The sensors whose noise-free observation is *not* a function of x alone (the needle's
        world sensor sees the deformation the whole shaft made). For these the linearisation adds
        the whole-rollout noise responses Γ, Ω (model §5) and the design fits H to them. Default:
        none (every sensor observes through x, and the one-step H is exact).
    ``draw_run(seed, run, n_stages, mode, sensor) -> RunDraws``
        The random draws of Monte-Carlo run ``run`` of the stream keyed by ``seed``. Default
        (:func:`default_draw_run`): numpy's PCG64 keyed by (seed, run), θ Gaussian around the
        nominal coordinates. The needle overrides it with the Rust core's ChaCha draws, so that the
        generic Monte Carlo reproduces the Rust one run for run.
    ``draws_from_normals(normals, n_stages, mode, sensor) -> RunDraws`` and ``draw_factors(sensor)``
        A system with its own ``draw_run`` gives these two to be run on chosen standard normals
        (certification's importance sampling and control variate, :mod:`needle_py.certification`):
        its draws from one row of :func:`draw_size` normals, in the default layout (θ_p, the initial
        error, per stage θ_p again in mode ``"per_stage"``, θ_a and the imaging noise), and the
        linear factors (L_p (n_p, n_p), L_a (n_a, n_a), L_0 (n_x, k_0), L_N (n_z, n_z)) by which
        they map those normals to the coordinates' deviations (L_0's k_0 ≤ n_x columns are the
        initial error's normals: the 3-D needle's inserted length has none). Default: the map of
        the default draws (Cholesky-like factors of the covariances, k_0 = n_x).
    ``clamp_control(u) -> u``
        The control :meth:`step` applies for a requested u, when the admissible controls are not
        the box of :meth:`control_bounds` (the 3-D needle's curvature vector lies on a disc). The
        closed loop's filter is told the control that was applied. Default: u clipped to the box.
    ``workspace_dimension : int``
        The dimension of the space the constraints bound (the tip's position: 3 for the 3-D needle),
        the degrees of freedom of LQG-MP's χ score. Default 2.
    ``goal_support(directions) -> h``
        The support function h(u) = max over the goal region of uᵀp, (k,), for unit directions u
        (k, d) over the first d = ``workspace_dimension`` reduced coordinates (of the region's convex
        hull where it is not convex). Certification's proposal takes the goal's design points from
        its tangent half-planes (:mod:`needle_py.certification`), so that runs that miss the goal
        are drawn where the linear loop misses it. Default: none (the goal gives no design points).
    ``linearize(plan, sensor) -> Linearization``
        The system's own computation of model §5's scheme around ``plan``, the same matrices as
        :func:`~needle_py.estimation.linearization.finite_differences` (the 3-D needle's runs in the
        core, in parallel, on a condensed band). Default: :func:`finite_differences`.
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

    # -- the estimator's geometry in x-space (model §7)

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

    def propose(
        self, y: Any, target: NDArray[np.float64], rng: np.random.Generator, k: int
    ) -> NDArray[np.float64]:
        """k candidate controls (k, n_u) that steer y towards the reduced state ``target``."""


# -- checking a system and what it returns ----------------------------------------------------

#: Members every system has (attributes and properties first, then methods).
REQUIRED_ATTRIBUTES: tuple[str, ...] = (
    "state_names",
    "control_names",
    "sensors",
    "parameter_model",
    "noise",
    "fd_steps",
)
REQUIRED_METHODS: tuple[str, ...] = (
    "initial_state",
    "step",
    "reduced",
    "with_reduced",
    "observe",
    "outcome",
    "control_bounds",
    "stage_constraints",
    "goal_mass",
    "tracking_cost",
    "sample",
    "distance",
    "propose",
)
#: Members a system may have; see :class:`System`.
OPTIONAL_MEMBERS: tuple[str, ...] = (
    "history_sensors",
    "draw_run",
    "draws_from_normals",
    "draw_factors",
    "clamp_control",
    "workspace_dimension",
    "goal_support",
    "linearize",
)


def checked_vector(method: str, value: Any, n: int, what: str = "x") -> NDArray[np.float64]:
    """What ``system.<method>`` returned, as a finite float64 vector (n,), else ValueError
    naming the method: "system.step: returned x of shape (3,), expected (4,)"."""
    return checked_matrix(method, value, (n,), what)


def checked_matrix(method: str, value: Any, shape: tuple[int, ...], what: str) -> NDArray[np.float64]:
    """As :func:`checked_vector` for an array of a fixed ``shape``."""
    try:
        arr = np.asarray(value)
    except Exception as err:  # ragged lists and the like
        raise ValueError(f"system.{method}: returned {what} that is not an array ({err})") from None
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise ValueError(f"system.{method}: returned {what} of dtype {arr.dtype}, expected real numbers")
    if arr.shape != shape:
        raise ValueError(f"system.{method}: returned {what} of shape {arr.shape}, expected {shape}")
    arr = np.array(arr, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"system.{method}: returned NaN or infinity in {what}")
    return arr


def n_x_of(system: Any) -> int:
    return len(system.state_names)


def n_u_of(system: Any) -> int:
    return len(system.control_names)


def checked_reduced(system: Any, y: Any, method: str = "reduced") -> NDArray[np.float64]:
    """x (n_x,) of y, checked; ``method`` names the call that made y (a wrong x after a step is
    the step's fault once :func:`check_system` has checked ``reduced`` on the initial state)."""
    return checked_vector(method, system.reduced(y), n_x_of(system))


def checked_step(
    system: Any, y: Any, u: NDArray[np.float64], s: NDArray[np.float64]
) -> tuple[Any, NDArray[np.float64]]:
    """(y', x') of one step, x' checked."""
    y1 = system.step(y, u, s)
    return y1, checked_reduced(system, y1, "step")


def checked_observation(system: Any, y: Any, sensor: str, n_z: int) -> NDArray[np.float64]:
    return checked_vector("observe", system.observe(y, sensor), n_z, "z")


def checked_outcome(system: Any, y: Any) -> Outcome:
    """``system.outcome(y)`` with every field checked: ``collided``, ``exited`` and ``reached``
    bools (Python or numpy), ``obstacle`` an int >= -1; a ValueError naming the field otherwise
    (a string "False" is truthy, and would make every run a collision)."""
    o = system.outcome(y)
    if not isinstance(o, Outcome):
        raise ValueError(f"system.outcome: returned {type(o).__name__}, expected an Outcome")
    flags = {}
    for name in ("collided", "exited", "reached"):
        value = getattr(o, name)
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(
                f"system.outcome: returned {name} = {value!r} ({type(value).__name__}), expected a bool"
            )
        flags[name] = bool(value)
    obstacle = o.obstacle
    if isinstance(obstacle, (bool, np.bool_)) or not isinstance(obstacle, (int, np.integer)) or obstacle < -1:
        raise ValueError(
            f"system.outcome: returned obstacle = {obstacle!r}, expected an int >= -1 (-1 for none)"
        )
    return Outcome(flags["collided"], flags["exited"], flags["reached"], int(obstacle))


def history_sensors(system: Any) -> tuple[str, ...]:
    """The sensors of ``system`` whose observation is not a function of x alone (default none)."""
    names = tuple(getattr(system, "history_sensors", ()))
    unknown = [n for n in names if n not in system.sensors]
    if unknown:
        raise ValueError(
            f"system.history_sensors: {unknown} are not among system.sensors {tuple(system.sensors)}"
        )
    return names


def _check_parameter_model(pm: Any, n_x: int) -> None:
    if not isinstance(pm, ParameterModel):
        raise ValueError(f"system.parameter_model: expected a ParameterModel, got {type(pm).__name__}")
    n_s = len(pm.names)
    if not 0 <= pm.n_persistent <= n_s:
        raise ValueError(f"system.parameter_model.n_persistent: must be in [0, {n_s}], got {pm.n_persistent}")
    n_p, n_a = pm.n_persistent, n_s - pm.n_persistent
    for name, value, shape in (
        ("nominal", pm.nominal, (n_s,)),
        ("fd_steps", pm.fd_steps, (n_s,)),
        ("cov_persistent", pm.cov_persistent, (n_p, n_p)),
        ("cov_actuation", pm.cov_actuation, (n_a, n_a)),
    ):
        checked_matrix(f"parameter_model.{name}", value, shape, name)
    if np.shape(pm.log) != (n_s,):
        raise ValueError(f"system.parameter_model.log: expected shape ({n_s},), got {np.shape(pm.log)}")
    if np.any(np.asarray(pm.log) & ~(np.asarray(pm.nominal) > 0)):
        raise ValueError("system.parameter_model.nominal: a log parameter must be > 0")
    if not np.all(np.asarray(pm.fd_steps) > 0):
        raise ValueError("system.parameter_model.fd_steps: must be > 0")
    if pm.bounds is not None:
        b = np.asarray(pm.bounds, dtype=np.float64)
        if b.shape != (n_s, 2) or np.isnan(b).any():
            raise ValueError(f"system.parameter_model.bounds: expected (low, high) pairs of shape ({n_s}, 2)")
        lin = ~np.asarray(pm.log)
        if np.any(lin & ~((b[:, 0] < pm.nominal) & (pm.nominal < b[:, 1]))):
            raise ValueError("system.parameter_model.bounds: the nominal must lie inside them")
    for name in ("cov_persistent", "cov_actuation"):
        c = np.asarray(getattr(pm, name), dtype=np.float64)
        if c.size and (
            np.abs(c - c.T).max() > 1e-12 * max(np.abs(c).max(), 1e-300)
            or np.linalg.eigvalsh(c).min() < -1e-12 * np.abs(c).max()
        ):
            raise ValueError(f"system.parameter_model.{name}: not a symmetric positive semi-definite matrix")


def check_system(system: Any) -> None:
    """Check ``system`` against the contract before long work: every member present, the
    parameter model, noise, bounds, finite-difference steps and tracking cost of consistent
    shapes, the initial state's x and observations finite, and three cheap probes of the
    behaviour the method relies on (:func:`_probe_behaviour`): the state picklable,
    ``reduced(with_reduced(y, x)) == x``, and one step deterministic. A ValueError names the
    first member or method that fails ("system: has no method 'propose'").

    What no probe can show, the system must guarantee: ``step`` is a deterministic function of
    (y, u, s) everywhere, not only at the probed point, and ``outcome`` says what the task means."""
    _check_members(system)
    n_x, n_u = n_x_of(system), n_u_of(system)
    history_sensors(system)
    _check_parameter_model(system.parameter_model, n_x)
    noise = _checked_noise(system, n_x)
    steps = _check_fd_steps(system, n_x, n_u)
    low, high = _check_bounds_and_cost(system, n_x, n_u)
    y0 = system.initial_state()
    x0 = checked_reduced(system, y0)
    _check_observations(system, noise, y0)
    checked_outcome(system, y0)
    if not _was_probed(system):
        _probe_behaviour(system, y0, x0, steps, 0.5 * (low + high))
        _remember_probed(system)


#: Systems whose behaviour :func:`_probe_behaviour` has checked, by id (weak references: a system
#: that cannot be weakly referenced is probed every time). The probes take steps, and a pipeline
#: checks its system once per stage and plan.
_PROBED: dict[int, weakref.ref[Any]] = {}


def _was_probed(system: Any) -> bool:
    ref = _PROBED.get(id(system))
    return ref is not None and ref() is system


def _remember_probed(system: Any) -> None:
    key = id(system)
    try:
        _PROBED[key] = weakref.ref(system, lambda _: _PROBED.pop(key, None))
    except TypeError:  # not weakly referenceable
        pass


#: The round trip ``reduced(with_reduced(y, x))`` may miss x by this fraction of the probe's offset
#: (a system that solves for x iteratively meets it to its solver's tolerance, one that ignores x
#: misses it by the whole offset).
ROUND_TRIP_TOLERANCE = 1e-3
#: The probe's offset from x_0, in finite-difference steps of x.
ROUND_TRIP_OFFSET_STEPS = 100.0
#: Two steps from the same (y, u, s) may differ by this, relative to the size of x.
DETERMINISM_TOLERANCE = 1e-9


def _probe_behaviour(
    system: Any, y0: Any, x0: NDArray[np.float64], steps: FiniteDifferenceSteps, u: Any
) -> None:
    """The probes of :func:`check_system`: y_0 picklable (the workers receive states), x_0 +
    offset survives ``with_reduced`` then ``reduced``, and two steps from y_0 at the middle control
    and the nominal parameters give the same x and an Outcome of the right types."""
    try:
        pickle.dumps(y0)
    except Exception as err:
        raise ValueError(
            f"system.initial_state: the state must be picklable (workers receive states): {err}"
        ) from None
    offset = ROUND_TRIP_OFFSET_STEPS * np.asarray(steps.x, dtype=np.float64)
    x = x0 + offset
    back = checked_reduced(system, system.with_reduced(y0, x), "with_reduced")
    if np.any(np.abs(back - x) > ROUND_TRIP_TOLERANCE * offset):
        j = int(np.argmax(np.abs(back - x) / offset))
        raise ValueError(
            f"system.with_reduced: reduced(with_reduced(y, x)) is not x (coordinate {j}: "
            f"{back[j]:.6g} for {x[j]:.6g}); with_reduced must set x"
        )
    s = np.asarray(system.parameter_model.nominal, dtype=np.float64)
    y1, x1 = checked_step(system, y0, u, s)
    _, x2 = checked_step(system, y0, u, s)
    if np.any(np.abs(x1 - x2) > DETERMINISM_TOLERANCE * np.maximum(1.0, np.abs(x1))):
        raise ValueError(
            "system.step: two steps from the same state, control and parameters differ; step must be "
            "deterministic (draw randomness from the parameters s, not inside step)"
        )
    checked_outcome(system, y1)


def _check_members(system: Any) -> None:
    """The contract's attributes and methods present, and its name lists non-empty sequences of str."""
    for name in REQUIRED_ATTRIBUTES:
        if not hasattr(system, name):
            raise ValueError(f"system: has no attribute {name!r} (see needle_py.contract.System)")
    for name in REQUIRED_METHODS:
        if not callable(getattr(system, name, None)):
            raise ValueError(f"system: has no method {name!r} (see needle_py.contract.System)")
    for name in ("draw_run", "draws_from_normals", "draw_factors", "goal_support"):
        if name in dir(system) and not callable(getattr(system, name)):
            raise ValueError(f"system.{name}: must be a method")
    if ("draws_from_normals" in dir(system)) != ("draw_factors" in dir(system)):
        raise ValueError("system.draws_from_normals, system.draw_factors: give both or neither")
    for name in ("state_names", "control_names", "sensors"):
        names = getattr(system, name)
        if (
            isinstance(names, str)
            or not isinstance(names, (tuple, list))
            or not all(isinstance(n, str) for n in names)
            or not names
        ):
            raise ValueError(f"system.{name}: expected a non-empty sequence of names")


def _checked_noise(system: Any, n_x: int) -> Noise:
    noise = system.noise
    if not isinstance(noise, Noise):
        raise ValueError(f"system.noise: expected a Noise, got {type(noise).__name__}")
    checked_matrix("noise.P0", noise.P0, (n_x, n_x), "P0")
    return noise


def _check_fd_steps(system: Any, n_x: int, n_u: int) -> FiniteDifferenceSteps:
    steps = system.fd_steps
    if not isinstance(steps, FiniteDifferenceSteps):
        raise ValueError(f"system.fd_steps: expected FiniteDifferenceSteps, got {type(steps).__name__}")
    for name, value, n in (("x", steps.x, n_x), ("u", steps.u, n_u)):
        if not np.all(checked_vector(f"fd_steps.{name}", value, n, name) > 0):
            raise ValueError(f"system.fd_steps.{name}: must be > 0")
    return steps


def _check_bounds_and_cost(
    system: Any, n_x: int, n_u: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    bounds = system.control_bounds()
    if not isinstance(bounds, tuple) or len(bounds) != 2:
        raise ValueError("system.control_bounds: expected (low (n_u,), high (n_u,))")
    low = checked_vector("control_bounds", bounds[0], n_u, "low")
    high = checked_vector("control_bounds", bounds[1], n_u, "high")
    if not np.all(low <= high):
        raise ValueError("system.control_bounds: low must be <= high")
    cost = system.tracking_cost()
    if not isinstance(cost, tuple) or len(cost) != 2:
        raise ValueError("system.tracking_cost: expected (C (n_x, n_x), D (n_u, n_u))")
    checked_matrix("tracking_cost", cost[0], (n_x, n_x), "C")
    checked_matrix("tracking_cost", cost[1], (n_u, n_u), "D")
    return low, high


def _check_observations(system: Any, noise: Noise, y0: Any) -> None:
    """Each sensor's observation of ``y0`` a finite vector with an imaging covariance of its size."""
    for sensor in system.sensors:
        z = np.asarray(system.observe(y0, sensor))
        checked_vector("observe", z, z.size if z.ndim == 1 else -1, "z")
        if sensor not in noise.imaging:
            raise ValueError(f"system.noise.imaging: has no covariance for sensor {sensor!r}")
        checked_matrix(f"noise.imaging[{sensor!r}]", noise.imaging[sensor], (z.size, z.size), "N")


def observation_size(system: Any, sensor: str) -> int:
    """n_z of ``sensor`` (its imaging-noise covariance is n_z × n_z)."""
    if sensor not in system.sensors:
        raise ValueError(f"sensor: {sensor!r} is not one of the system's sensors {tuple(system.sensors)}")
    return int(np.shape(system.noise.imaging[sensor])[0])


# -- the random draws of a Monte-Carlo run ------------------------------------------------------


def default_draw_run(system: Any, seed: int, run: int, n_stages: int, mode: str, sensor: str) -> RunDraws:
    """The draws of run ``run`` of the stream keyed by ``seed`` for a system without its own
    ``draw_run``: numpy's PCG64 seeded by SeedSequence((seed, run)), so that runs are
    independent and their draws do not depend on which worker runs them; its first
    :func:`draw_size` standard normals mapped by :func:`draws_from_normals`."""
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence((int(seed), int(run)))))
    normals = rng.standard_normal(draw_size(system, n_stages, mode, sensor))
    return draws_from_normals(system, normals, n_stages, mode, sensor)


def draw_size(system: Any, n_stages: int, mode: str, sensor: str) -> int:
    """How many standard normals one run consumes: n_p + k_0 + T (n_a + n_z), plus n_p (T − 1) in
    mode ``"per_stage"``; k_0 = n_x for the default draws, the columns of L_0 for a system that maps
    normals itself (:func:`draw_factors`)."""
    k0 = draw_factors(system, sensor)[2].shape[1] if runs_on_own_normals(system) else len(system.noise.P0)
    return _layout_size(system, k0, n_stages, mode, sensor)


def _layout_size(system: Any, k0: int, n_stages: int, mode: str, sensor: str) -> int:
    """The normals of one run whose initial error takes k0 of them: n_p + k0 + T (n_a + n_z), plus
    n_p (T − 1) in mode ``"per_stage"``."""
    pm = system.parameter_model
    n_p, n_a, n_z = pm.n_persistent, pm.n_actuation, observation_size(system, sensor)
    redraws = n_p * max(n_stages - 1, 0) if mode == "per_stage" else 0
    return n_p + k0 + n_stages * (n_a + n_z) + redraws


def runs_on_own_normals(system: Any) -> bool:
    """Whether ``system`` maps standard normals to its draws itself (its own ``draws_from_normals``
    and ``draw_factors``)."""
    return getattr(system, "draws_from_normals", None) is not None


def runs_on_normals(system: Any) -> bool:
    """Whether ``system``'s runs can be driven by chosen standard normals: its draws are the
    default ones, or it maps normals itself (:func:`runs_on_own_normals`)."""
    return getattr(system, "draw_run", None) is None or runs_on_own_normals(system)


def check_runs_on_normals(system: Any) -> None:
    """A ValueError naming ``system.draw_run`` unless :func:`runs_on_normals`."""
    if not runs_on_normals(system):
        raise ValueError(
            "system.draw_run: a system with its own draws runs on chosen normals only if it also "
            "gives draws_from_normals and draw_factors (see needle_py.contract.System)"
        )


def draws_from_normals(system: Any, normals: Any, n_stages: int, mode: str, sensor: str) -> RunDraws:
    """The draws of a run from its standard normals ξ (:func:`draw_size` of them): the system's own
    ``draws_from_normals`` (checked), else :func:`default_draws_from_normals`."""
    xi = np.asarray(normals, dtype=np.float64)
    size = draw_size(system, n_stages, mode, sensor)
    if xi.shape != (size,) or not np.all(np.isfinite(xi)):
        raise ValueError(f"normals: expected {size} finite standard normals per run, got shape {xi.shape}")
    if runs_on_own_normals(system):
        check_runs_on_normals(system)
        return checked_draws(system, system.draws_from_normals(xi, n_stages, mode, sensor), n_stages, sensor)
    return default_draws_from_normals(system, xi, n_stages, mode, sensor)


def default_draws_from_normals(system: Any, normals: Any, n_stages: int, mode: str, sensor: str) -> RunDraws:
    """The default draws of a run from its standard normals ξ (:func:`draw_size` of them), in order:
    θ_p = θ*_p + L_p ξ (again every stage after the first in mode ``"per_stage"``), the initial
    error L_0 ξ (L_0 L_0ᵀ = P0), then per stage θ_a = θ*_a + L_a ξ and the imaging noise L_N ξ, the
    factors :func:`default_draw_factors`. Values of bounded parameters are clipped into their bounds'
    inner 99.8%."""
    pm, noise = system.parameter_model, system.noise
    n_p, n_a = pm.n_persistent, pm.n_actuation
    xi = np.asarray(normals, dtype=np.float64)
    size = _layout_size(system, len(noise.P0), n_stages, mode, sensor)
    if xi.shape != (size,) or not np.all(np.isfinite(xi)):
        raise ValueError(f"normals: expected {size} finite standard normals per run, got shape {xi.shape}")
    theta0 = pm.coordinates(pm.nominal)
    Lp, La, Lx, Lz = default_draw_factors(system, sensor)
    N = np.asarray(noise.imaging[sensor], dtype=np.float64)
    at = 0

    def take(k: int) -> NDArray[np.float64]:
        nonlocal at
        at += k
        return xi[at - k : at]

    theta_p = theta0[:n_p] + Lp @ take(n_p)
    initial = Lx @ take(len(noise.P0))
    theta = np.empty((n_stages, n_p + n_a))
    imaging = np.empty((n_stages, N.shape[0]))
    for t in range(n_stages):
        if mode == "per_stage" and t > 0:
            theta_p = theta0[:n_p] + Lp @ take(n_p)
        theta[t, :n_p] = theta_p
        theta[t, n_p:] = theta0[n_p:] + La @ take(n_a)
        imaging[t] = Lz @ take(N.shape[0])
    s = pm.values(theta)
    if pm.bounds is not None:
        b = np.asarray(pm.bounds, dtype=np.float64)
        finite = np.isfinite(b).all(axis=1) & ~np.asarray(pm.log)
        margin = np.where(finite, 1e-3 * (b[:, 1] - b[:, 0]), 0.0)
        s = np.clip(s, b[:, 0] + margin, b[:, 1] - margin)
    return RunDraws(parameters=s, initial=initial, imaging=imaging)


def draw_factors(
    system: Any, sensor: str
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The factors (L_p, L_a, L_0, L_N) with L Lᵀ = Cov θ_p, Cov θ_a, P0 and the imaging noise of
    ``sensor``, by which :func:`draws_from_normals` maps a run's standard normals (the linear closed
    loop of :mod:`needle_py.certification` maps them by the same); a system's own ``draw_factors``
    (checked: L_0 (n_x, k_0), k_0 ≤ n_x, the others square, each L Lᵀ the covariance it factors)."""
    pm, noise = system.parameter_model, system.noise
    own = getattr(system, "draw_factors", None)
    if own is not None:
        factors = own(sensor)
        if not isinstance(factors, tuple) or len(factors) != 4:
            raise ValueError("system.draw_factors: expected (L_p, L_a, L_0, L_N)")
        n_x = len(noise.P0)
        L0 = np.asarray(factors[2], dtype=np.float64)
        if L0.ndim != 2 or L0.shape[0] != n_x or L0.shape[1] > n_x:
            raise ValueError(f"system.draw_factors: L_0 must have shape ({n_x}, k_0 <= {n_x})")
        out = []
        for name, L, cov in zip(
            ("L_p", "L_a", "L_0", "L_N"),
            factors,
            (pm.cov_persistent, pm.cov_actuation, noise.P0, noise.imaging[sensor]),
            strict=True,
        ):
            cov = np.asarray(cov, dtype=np.float64)
            shape = L0.shape if name == "L_0" else cov.shape
            L = checked_matrix("draw_factors", L, shape, name)
            if not np.allclose(L @ L.T, cov, rtol=1e-12, atol=1e-15):
                raise ValueError(f"system.draw_factors: {name} {name}ᵀ is not the covariance it factors")
            out.append(L)
        return out[0], out[1], out[2], out[3]
    return default_draw_factors(system, sensor)


def default_draw_factors(
    system: Any, sensor: str
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The factors of the default draws: Cholesky-like factors (:func:`_cholesky`) of Cov θ_p,
    Cov θ_a, P0 and the imaging noise of ``sensor``."""
    pm, noise = system.parameter_model, system.noise
    return (
        _cholesky(pm.cov_persistent),
        _cholesky(pm.cov_actuation),
        _cholesky(noise.P0),
        _cholesky(noise.imaging[sensor]),
    )


def _cholesky(c: Any) -> NDArray[np.float64]:
    """A factor L with L Lᵀ = c for a PSD c (zero rows and columns allowed)."""
    c = np.asarray(c, dtype=np.float64)
    if not c.size:
        return np.zeros((0, 0))
    w, v = np.linalg.eigh(0.5 * (c + c.T))
    return v * np.sqrt(np.clip(w, 0.0, None))


def workspace_dimension(system: Any) -> int:
    """``system.workspace_dimension`` (an int >= 1) if it has one, else 2."""
    d = getattr(system, "workspace_dimension", 2)
    if isinstance(d, (bool, np.bool_)) or not isinstance(d, (int, np.integer)) or d < 1:
        raise ValueError(f"system.workspace_dimension: expected an int >= 1, got {d!r}")
    return int(d)


def goal_support(system: Any, directions: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """``system.goal_support(directions)`` checked, a finite (k,) for unit directions (k, d), d =
    :func:`workspace_dimension`; None when the system has none."""
    support = getattr(system, "goal_support", None)
    if support is None:
        return None
    u = np.asarray(directions, dtype=np.float64)
    return checked_matrix("goal_support", support(u), (len(u),), "h")


def clamped_control(system: Any, u: NDArray[np.float64]) -> NDArray[np.float64]:
    """The control ``system.step`` applies for u (n_u,): ``system.clamp_control(u)`` if it has one
    (checked: finite, of u's shape, within the box of ``control_bounds``), else u clipped to that box."""
    low, high = (np.asarray(b, dtype=np.float64) for b in system.control_bounds())
    own = getattr(system, "clamp_control", None)
    if own is None:
        return np.clip(u, low, high)
    applied = checked_vector("clamp_control", own(np.array(u, dtype=np.float64)), len(u), "u")
    span = np.maximum(np.abs(low), np.abs(high))
    if np.any(applied < low - 1e-12 * span) or np.any(applied > high + 1e-12 * span):
        raise ValueError("system.clamp_control: returned a control outside control_bounds()")
    return applied


def draw_run(system: Any, seed: int, run: int, n_stages: int, mode: str, sensor: str) -> RunDraws:
    """The draws of one run: ``system.draw_run`` if it has one, else :func:`default_draw_run`;
    checked (shapes, finite), a ValueError naming ``system.draw_run`` otherwise."""
    own = getattr(system, "draw_run", None)
    d = (
        own(seed, run, n_stages, mode, sensor)
        if own is not None
        else default_draw_run(system, seed, run, n_stages, mode, sensor)
    )
    return checked_draws(system, d, n_stages, sensor, "draw_run")


def checked_draws(
    system: Any, d: Any, n_stages: int, sensor: str, method: str = "draws_from_normals"
) -> RunDraws:
    """What ``system.<method>`` returned, as RunDraws of the stated shapes, finite, else a
    ValueError naming it."""
    if not isinstance(d, RunDraws):
        raise ValueError(f"system.{method}: returned {type(d).__name__}, expected RunDraws")
    n_s, n_x, n_z = len(system.parameter_model.names), n_x_of(system), observation_size(system, sensor)
    return RunDraws(
        parameters=checked_matrix(method, d.parameters, (n_stages, n_s), "parameters"),
        initial=checked_vector(method, d.initial, n_x, "initial"),
        imaging=checked_matrix(method, d.imaging, (n_stages, n_z), "imaging"),
    )
