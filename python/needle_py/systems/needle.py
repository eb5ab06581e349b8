"""The needle as a :class:`~needle_py.contract.System` (model §12), through the Python API.

:class:`NeedleSystem` wraps a :class:`~needle_py.tissue.simulator.Simulator` and a scene (whose
obstacles, target and uncertainty the estimator reads; the simulator's own by default). It exists
so that the generic paths — Python finite differences, Monte Carlo over ``step``, the generic
RRT — can be checked against the Rust fast paths on the same simulator, and as the worked example
of the contract; the pipeline keeps running a bare ``Simulator`` on the Rust paths.

The parameters are s = (E, ν, μ_f, F_c, e_δ, e_κ) with coordinates (ln E, ν, ln μ_f, ln F_c, e_δ,
e_κ) and the finite-difference steps the core exports (``needle_py._core.FD_STEPS``, the core's
``linearize::FD_STEPS``): one step per parameter coordinate, e_κ's as a fraction of κ_max, ν's
shrunk near its bounds (−1, 0.5) by the generic differencer; one per x and u component.
Its Monte-Carlo draws are the core's ChaCha draws (:meth:`~needle_py.tissue.simulator.Simulator.monte_carlo_draws`), so the
generic Monte Carlo reproduces the Rust one run for run.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

import needle_py._core as _core

from .._util.choices import NOISE_MODELS, SENSORS, check_choice
from .._util.geometry import points_in_polygon
from ..contract import (
    FiniteDifferenceSteps,
    GoalMass,
    Noise,
    Outcome,
    ParameterModel,
    RunDraws,
    StageConstraints,
)
from ..estimation.constraints import NeedleConstraints, target_mass
from ..estimation.lqg import tissue_cost
from ..tissue.scene import Scene
from ..tissue.simulator import PARAMETER_NAMES, Simulator, State

#: Reduced state and controls of the needle (model §4).
STATE_NAMES = ("tip_x", "tip_y", "heading", "inserted_length")
CONTROL_NAMES = ("insertion", "curvature")
#: Half-widths of the core's central differences (linearize.rs ``Steps::default``).
_FD = _core.FD_STEPS
_X_STEPS = (_FD["position"], _FD["position"], _FD["heading"], _FD["length"])
_U_STEPS = (_FD["insertion"], _FD["curvature"])


def needle_outcome(y: Any) -> Outcome:
    """A needle state's outcome by the core's rule (2-D or 3-D): collided and exited are sticky,
    reached is "in the target now"."""
    o = y.collision_obstacle
    return Outcome(
        collided=y.collided, exited=y.exited, reached=y.in_target, obstacle=-1 if o is None else int(o)
    )


class NeedleSystem:
    """The needle simulator behind the system contract.

    Parameters
    ----------
    sim : Simulator
    scene : Scene, optional
        Obstacles, target and uncertainty model of the task (default ``sim.scene``): a plan made
        in one tissue model can be judged in another, as in :func:`needle_py.pipeline.workflow.assess_plan`.
    goal_bias : float
        Probability that :meth:`sample` draws inside the target.
    control_margin : float
        Fraction of each control's half-range :meth:`propose` leaves free at both bounds (the
        planner's, :class:`~needle_py.planning.planner.PlannerSettings`).
    """

    state_names = STATE_NAMES
    control_names = CONTROL_NAMES
    sensors = SENSORS
    history_sensors = ("world",)

    def __init__(
        self, sim: Simulator, scene: Scene | None = None, goal_bias: float = 0.15, control_margin: float = 0.2
    ) -> None:
        if not isinstance(sim, Simulator):
            raise ValueError(f"sim: expected a Simulator, got {type(sim).__name__}")
        scene = sim.scene if scene is None else scene
        if not isinstance(scene, Scene):
            raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")
        if not 0.0 <= goal_bias <= 1.0:
            raise ValueError(f"goal_bias: must be in [0, 1], got {goal_bias!r}")
        if not 0.0 <= control_margin < 1.0:
            raise ValueError(f"control_margin: must be in [0, 1), got {control_margin!r}")
        self.sim, self.scene = sim, scene
        self.goal_bias, self.control_margin = float(goal_bias), float(control_margin)
        u, needle = scene.uncertainty, sim.scene.needle
        nominal = sim.nominal_parameters
        self._parameters = ParameterModel(
            names=PARAMETER_NAMES,
            nominal=nominal,
            log=np.array([True, False, True, True, False, False]),
            n_persistent=4,
            cov_persistent=np.diag(
                [
                    u.log_sigma_youngs_modulus,
                    u.sigma_poisson_ratio,
                    u.log_sigma_friction,
                    u.log_sigma_cutting_force,
                ]
            )
            ** 2,
            cov_actuation=np.diag([u.sigma_insertion, u.sigma_curvature]) ** 2,
            fd_steps=np.array(
                [_FD["log_parameter"], _FD["poisson_ratio"], _FD["log_parameter"], _FD["log_parameter"]]
                + [_FD["insertion_error"], _FD["curvature_error"] * needle.max_curvature]
            ),
            bounds=np.array(
                [[0.0, np.inf], [-1.0, 0.5], [0.0, np.inf], [0.0, np.inf], [-1.0, np.inf], [-np.inf, np.inf]]
            ),
        )
        self._noise = Noise(
            P0=np.diag([u.initial_position, u.initial_position, u.initial_heading, 0.0]) ** 2,
            imaging={"tissue": u.imaging_noise**2 * np.eye(2), "world": u.imaging_noise**2 * np.eye(4)},
        )
        self._steps = FiniteDifferenceSteps(x=np.array(_X_STEPS), u=np.array(_U_STEPS))
        self._polygon = np.asarray(scene.tissue.polygon, dtype=np.float64)

    # -- dynamics

    def initial_state(self) -> State:
        return self.sim.initial_state()

    def step(self, y: State, u: NDArray[np.float64], s: NDArray[np.float64]) -> State:
        return self.sim.step(y, u, s)

    def reduced(self, y: State) -> NDArray[np.float64]:
        return self.sim.reduced(y)

    def with_reduced(self, y: State, x: NDArray[np.float64]) -> State:
        return self.sim.with_reduced(y, x)

    def observe(self, y: State, sensor: str) -> NDArray[np.float64]:
        return self.sim.observe(y, check_choice("sensor", sensor, SENSORS))

    def outcome(self, y: State) -> Outcome:
        return needle_outcome(y)

    # -- uncertainty and limits

    @property
    def parameter_model(self) -> ParameterModel:
        return self._parameters

    @property
    def noise(self) -> Noise:
        return self._noise

    def control_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        n = self.sim.scene.needle
        return np.array([n.insertion_min, -1.0]), np.array([n.insertion_max, 1.0])

    @property
    def fd_steps(self) -> FiniteDifferenceSteps:
        return self._steps

    def draw_run(self, seed: int, run: int, n_stages: int, mode: str, sensor: str) -> RunDraws:
        """The core's ChaCha draws of run ``run`` (``needle_core::montecarlo::draw_run``) of the
        scene the simulator was built with."""
        if self.scene is not self.sim.scene and self.scene.uncertainty != self.sim.scene.uncertainty:
            raise ValueError(
                "scene: the core draws from the simulator's uncertainty; use a NeedleSystem of that scene"
            )
        check_choice("mode", mode, NOISE_MODELS)  # before the sensor, as monte_carlo_draws checks them
        s, initial, imaging = self.sim.monte_carlo_draws(
            seed, run, n_stages, mode, check_choice("sensor", sensor, SENSORS)
        )
        return RunDraws(parameters=s, initial=np.r_[initial, 0.0], imaging=imaging)

    # -- the estimator's geometry (model §7)

    def stage_constraints(self, x_nominal: NDArray[np.float64]) -> StageConstraints:
        return NeedleConstraints(self.scene, x_nominal)

    def goal_mass(self, x_final_nominal: NDArray[np.float64]) -> GoalMass:
        return target_mass(self.scene, x_final_nominal)

    def tracking_cost(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        C, D = tissue_cost(n_x=4)
        return C, D

    # -- what a planner needs (the reduced tip)

    def sample(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """A tip position (goal-biased: uniform in the target disc or polygon, else in the tissue),
        as x = (tip, 0, 0): :meth:`distance` reads only the tip."""
        target = self.scene.target
        if rng.random() < self.goal_bias:
            if target.center is not None and target.radius is not None:  # a disc (else a polygon)
                r, a = target.radius * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
                p = np.asarray(target.center) + r * np.array([math.cos(a), math.sin(a)])
            else:
                lo, hi = np.asarray(target.polygon).min(0), np.asarray(target.polygon).max(0)
                while True:
                    p = rng.uniform(lo, hi)
                    if target.contains(p):
                        break
        else:
            lo, hi = self._polygon.min(0), self._polygon.max(0)
            while True:
                p = rng.uniform(lo, hi)
                if points_in_polygon(p[None, :], self._polygon)[0]:
                    break
        return np.array([p[0], p[1], 0.0, 0.0])

    def distance(self, x: NDArray[np.float64], xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Tip distances, mm, from xs (k, 4) to x (4,)."""
        xs = np.asarray(xs, dtype=np.float64).reshape(-1, 4)
        return np.hypot(xs[:, 0] - x[0], xs[:, 1] - x[1])

    def propose(
        self, y: State, target: NDArray[np.float64], rng: np.random.Generator, k: int
    ) -> NDArray[np.float64]:
        """k controls within the margins: the arc that leaves the tip tangentially through the
        target's tip (its curvature clipped, its length clipped to the insertion range), then
        random ones (as the needle planner's search does)."""
        needle = self.sim.scene.needle
        half = 0.5 * (needle.insertion_max - needle.insertion_min) * (1.0 - self.control_margin)
        mid = 0.5 * (needle.insertion_max + needle.insertion_min)
        lo, hi, m = mid - half, mid + half, 1.0 - self.control_margin
        controls = np.c_[rng.uniform(lo, hi, k), rng.uniform(-m, m, k)]
        x = self.reduced(y)
        d, curvature = _core.reachability(x[None, :2], x[2:3], (float(target[0]), float(target[1])))
        c = (
            float(np.clip(curvature[0], -m * needle.max_curvature, m * needle.max_curvature))
            if np.isfinite(curvature[0])
            else 0.0
        )
        half_turn = 0.5 * c * float(d[0])
        arc = float(d[0]) if abs(half_turn) < 1e-9 else float(d[0]) * half_turn / math.sin(half_turn)
        controls[0] = [np.clip(arc, lo, hi), c / needle.max_curvature]
        return controls

    def __repr__(self) -> str:
        return f"NeedleSystem({self.scene.name!r}, rigid={self.sim.rigid})"
