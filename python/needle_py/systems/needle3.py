"""The 3-D needle as a :class:`~needle_py.contract.System` (model §12, §14).

:class:`NeedleSystem3` puts a :class:`~needle_py.tissue.simulator.Simulator3` behind the system contract,
so that the method's generic paths — finite differences, LQG, LQG-MP, the truncated estimator, closed-loop
Monte Carlo over ``step`` and selection (:func:`~needle_py.pipeline.workflow.evaluate_plans`) — run in 3-D
unchanged. Nothing of the method is written again for the dimension.

The reduced state is x = (P_tip (3), ξ (3), L), n_x = 7: the tip in material coordinates, ξ the rotation
vector of the tip frame in the chart of the entry frame R₀ (R = R₀ exp([ξ]×)), and the inserted length.
Model §14 writes ξ against the nominal frame R*_t; the two charts differ by R*_t = R₀ exp([ξ*_t]×), so a
deviation in one is a fixed invertible linear map (the right Jacobian of SO(3) at ξ*_t) of the other to
first order: the linear model, the Gaussian of the tip and therefore every probability are the same, only
the tracking cost's weights on ξ are read in another basis. The chart needs |ξ| < π, a turn of half a
circle from the entry, far beyond a needle's curvature over a plan (κ_max · 100 mm ≈ 1.7 rad at 60 mm
radius); a state beyond it is a ValueError, never a wrapped angle.

Controls u = (δ mm, c1, c2) with the curvature vector κ_max (c1 R e1 + c2 R e2), |c| <= 1 (the simulator
scales a longer c onto the disc; :meth:`control_bounds` is the box around it). Parameters s = (E, ν, μ_f,
F_c, e_δ, e_κ1, e_κ2) with coordinates (ln E, ν, ln μ_f, ln F_c, e_δ, e_κ1, e_κ2); the uncertainty is the
scene's (its ``sigma_curvature`` for each curvature error, ``initial_heading`` for each axis of ξ).
Sensors: ``tissue`` sees the tip in material coordinates (3,); ``world`` sees φ(P_tip) and the target's
imaged centre φ(c) (6,), whose image depends on the deformation the whole shaft made (a history sensor:
the design fits its H to the whole-rollout responses, as in 2-D).

Its Monte-Carlo runs go to the core (``needle_core::montecarlo3``: parallel, on a condensed band in
deforming tissue) with the core's ChaCha draws (:meth:`NeedleSystem3.draw_run`), so the generic Monte
Carlo over :meth:`step` is the same runs, slowly: the two are checked run by run. So does its
linearisation (:meth:`NeedleSystem3.linearize`, ``needle_core::linearize3``), checked against the
generic finite differences.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

import needle_py._core as _core

from .._util.choices import check_choice
from ..contract import (
    FiniteDifferenceSteps,
    GoalMass,
    Noise,
    Outcome,
    ParameterModel,
    RunDraws,
    StageConstraints,
)
from ..estimation.constraints3 import NeedleConstraints3, target_mass3
from ..estimation.linearization import Linearization, from_core
from ..planning.planner import Plan
from ..tissue.scene3 import PARAMETER_NAMES_3D
from ..tissue.simulator import DEFAULT_BAND_WIDTH, Simulator3, State3
from .needle import needle_outcome

#: Reduced state and controls of the 3-D needle (model §14).
STATE_NAMES_3D = ("tip_x", "tip_y", "tip_z", "xi_1", "xi_2", "xi_3", "inserted_length")
CONTROL_NAMES_3D = ("insertion", "curvature_1", "curvature_2")
SENSORS_3D = ("tissue", "world")
_FD = _core.FD_STEPS
_X_STEPS = (*(_FD["position"],) * 3, *(_FD["heading"],) * 3, _FD["length"])
_U_STEPS = (_FD["insertion"], _FD["curvature"], _FD["curvature"])
#: LQR weights of the deviation (model §6's, in 3-D): 1/mm² on the tip, 100/rad² on the two heading
#: axes of ξ (a lever arm of 10 mm), none on the roll ξ3 or L; 1/mm² on δ, 0.1 on each curvature.
TRACKING_WEIGHTS_3D = (1.0, 1.0, 1.0, 100.0, 100.0, 0.0, 0.0)
CONTROL_WEIGHTS_3D = (1.0, 0.1, 0.1)


class NeedleSystem3:
    """The 3-D needle simulator behind the system contract (module docs).

    Parameters
    ----------
    sim : Simulator3
    goal_bias : float
        Probability that :meth:`sample` draws inside the target.
    control_margin : float
        Fraction of each control's half-range :meth:`propose` leaves free at both bounds.
    points_per_segment, max_sigma, per_obstacle, sweep
        Of the estimator's :class:`~needle_py.estimation.constraints3.NeedleConstraints3`.
    """

    state_names: tuple[str, ...] = STATE_NAMES_3D
    control_names: tuple[str, ...] = CONTROL_NAMES_3D
    sensors: tuple[str, ...] = SENSORS_3D
    history_sensors: tuple[str, ...] = ("world",)
    #: The tip moves in 3-D: LQG-MP's χ score has three degrees of freedom.
    workspace_dimension = 3

    def __init__(
        self,
        sim: Simulator3,
        goal_bias: float = 0.15,
        control_margin: float = 0.2,
        points_per_segment: int = 4,
        max_sigma: float = 3.5,
        per_obstacle: int = 1,
        sweep: bool = True,
    ) -> None:
        if not isinstance(sim, Simulator3):
            raise ValueError(f"sim: expected a Simulator3, got {type(sim).__name__}")
        if not 0.0 <= goal_bias <= 1.0:
            raise ValueError(f"goal_bias: must be in [0, 1], got {goal_bias!r}")
        if not 0.0 <= control_margin < 1.0:
            raise ValueError(f"control_margin: must be in [0, 1), got {control_margin!r}")
        self.sim, self.scene = sim, sim.scene
        self.goal_bias, self.control_margin = float(goal_bias), float(control_margin)
        self.points_per_segment, self.max_sigma = points_per_segment, max_sigma
        self.per_obstacle, self.sweep = per_obstacle, sweep
        u = sim.scene.uncertainty
        self._parameters = ParameterModel(
            names=PARAMETER_NAMES_3D,
            nominal=np.array(sim.nominal, dtype=np.float64),
            log=np.array([True, False, True, True, False, False, False]),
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
            cov_actuation=np.diag([u.sigma_insertion, u.sigma_curvature, u.sigma_curvature]) ** 2,
            fd_steps=np.array(
                [_FD["log_parameter"], _FD["poisson_ratio"], _FD["log_parameter"], _FD["log_parameter"]]
                + [_FD["insertion_error"]]
                + [_FD["curvature_error"] * sim.scene.needle.max_curvature] * 2
            ),
            bounds=np.array(
                [[0.0, np.inf], [-1.0, 0.5], [0.0, np.inf], [0.0, np.inf], [-1.0, np.inf]]
                + [[-np.inf, np.inf]] * 2
            ),
        )
        self._noise = Noise(
            P0=np.diag([u.initial_position] * 3 + [u.initial_heading] * 3 + [0.0]) ** 2,
            imaging={"tissue": u.imaging_noise**2 * np.eye(3), "world": u.imaging_noise**2 * np.eye(6)},
        )
        self._steps = FiniteDifferenceSteps(x=np.array(_X_STEPS), u=np.array(_U_STEPS))
        self._lo = sim.nodes.min(axis=0)
        self._hi = sim.nodes.max(axis=0)

    # -- dynamics

    def initial_state(self) -> State3:
        return self.sim.initial_state()

    def step(self, y: State3, u: NDArray[np.float64], s: NDArray[np.float64]) -> State3:
        return self.sim.step(y, u, s)

    def reduced(self, y: State3) -> NDArray[np.float64]:
        return self.sim.reduced(y)

    def with_reduced(self, y: State3, x: NDArray[np.float64]) -> State3:
        return self.sim.with_reduced(y, x)

    def observe(self, y: State3, sensor: str) -> NDArray[np.float64]:
        return self.sim.observe(y, check_choice("sensor", sensor, SENSORS_3D))

    def outcome(self, y: State3) -> Outcome:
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
        return np.array([n.insertion_min, -1.0, -1.0]), np.array([n.insertion_max, 1.0, 1.0])

    def clamp_control(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """The control :meth:`step` applies: δ clipped to the insertion range, c scaled onto the unit
        disc keeping its direction (the core's ``clamp_control``)."""
        n = self.sim.scene.needle
        u = np.asarray(u, dtype=np.float64)
        norm = math.hypot(u[1], u[2])
        scale = 1.0 / norm if norm > 1.0 else 1.0
        return np.array([min(max(u[0], n.insertion_min), n.insertion_max), u[1] * scale, u[2] * scale])

    @property
    def fd_steps(self) -> FiniteDifferenceSteps:
        return self._steps

    def draw_run(self, seed: int, run: int, n_stages: int, mode: str, sensor: str) -> RunDraws:
        """The core's ChaCha draws of run ``run`` (``needle_core::montecarlo3::draw_run3``), so that
        the generic Monte Carlo reproduces the core's run for run."""
        s, initial, imaging = self.sim.monte_carlo_draws(seed, run, n_stages, mode, sensor)
        return RunDraws(parameters=s, initial=np.r_[initial, 0.0], imaging=imaging)

    def draws_from_normals(
        self, normals: NDArray[np.float64], n_stages: int, mode: str, sensor: str
    ) -> RunDraws:
        """The core's draws from one row of standard normals (``needle_core::montecarlo3::
        draws_from_normals3``), the map :meth:`draw_run` applies to its stream's: the runs of
        certification's chosen normals, in the core or over :meth:`step`, the same."""
        s, initial, imaging = self.sim.monte_carlo_draws_from_normals(normals, n_stages, mode, sensor)
        return RunDraws(parameters=s, initial=np.r_[initial, 0.0], imaging=imaging)

    def draw_factors(
        self, sensor: str
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The core's map of a run's normals, linear in the coordinates: each is σ times its normal
        (s_p's in (ln E, ν, ln μ_f, ln F_c), ν clipped to its range only beyond it), the initial
        error of (P_tip, ξ) six normals and the inserted length none (L_0 (7, 6))."""
        pm, noise = self._parameters, self._noise
        L0 = np.sqrt(np.diag(noise.P0))[:, None] * np.eye(7, 6)
        n_z = 3 if check_choice("sensor", sensor, SENSORS_3D) == "tissue" else 6
        return (
            np.diag(np.sqrt(np.diag(pm.cov_persistent))),
            np.diag(np.sqrt(np.diag(pm.cov_actuation))),
            L0,
            np.sqrt(noise.imaging[sensor][0, 0]) * np.eye(n_z),
        )

    def linearize(self, plan: Plan, sensor: str, band: _core.Band3 | None = None) -> Linearization:
        """Model §5's finite differences around ``plan`` in the core (``needle_core::linearize3``,
        the contract's optional ``linearize``): the matrices
        :func:`~needle_py.estimation.linearization.finite_differences` computes over :meth:`step`
        (checked equal to 1e-7), in parallel and, in deforming tissue, on the plan's condensed band,
        the one its Monte Carlo solves on. Its steps are unclamped, as the 2-D core's, so the model
        holds on both sides of a control bound; the generic differences clamp, and the two agree
        for controls further than a difference step (1e-3 mm, 1e-4) from the bounds, as the
        planners' margins keep them.

        ``band``: another plan's band to solve on (the refinement keeps its starting plan's across
        its steps, as in 2-D); a run that leaves it falls back to full solves, so the matrices are
        the same to round-off. None: this plan's own."""
        sensor = check_choice("sensor", sensor, SENSORS_3D)
        if len(plan.states) != plan.n_stages + 1:
            raise ValueError("plan: needs its T+1 stored states")
        if band is None:
            band = self.sim.condensed_band(plan.states[-1].shaft_material(), DEFAULT_BAND_WIDTH)
        return from_core(self.sim.linearize(plan.states, plan.controls, sensor, band), plan)

    # -- the estimator's geometry (model §7, §14)

    def stage_constraints(self, x_nominal: NDArray[np.float64]) -> StageConstraints:
        return NeedleConstraints3(
            self.sim, x_nominal, self.points_per_segment, self.max_sigma, self.per_obstacle, self.sweep
        )

    def goal_mass(self, x_final_nominal: NDArray[np.float64]) -> GoalMass:
        return target_mass3(self.sim, x_final_nominal)

    def goal_support(self, directions: NDArray[np.float64]) -> NDArray[np.float64]:
        """The target's support function over the tip (the contract's optional ``goal_support``): a
        sphere's uᵀc + r, a surface's largest uᵀv over its vertices (its convex hull's)."""
        u = np.asarray(directions, dtype=np.float64)
        sphere = self.sim.target_sphere
        if sphere is not None:
            return u @ np.asarray(sphere[0], dtype=np.float64) + float(sphere[1])
        vertices = np.asarray(self.sim.surfaces()[-1][0], dtype=np.float64)
        return np.asarray((u @ vertices.T).max(axis=1), dtype=np.float64)

    def tracking_cost(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return np.diag(TRACKING_WEIGHTS_3D), np.diag(CONTROL_WEIGHTS_3D)

    # -- what a planner needs (the reduced tip)

    def sample(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """A tip position in the target sphere (with probability ``goal_bias``; a surface target by its
        bounding sphere) or in the tissue, as x = (tip, 0, 0, 0, 0): :meth:`distance` reads the tip."""
        if rng.random() < self.goal_bias:
            v = rng.normal(size=3)
            r = self.sim.target_radius * rng.random() ** (1.0 / 3.0)
            p = self.sim.target_center + r * v / np.linalg.norm(v)
        else:
            while True:
                p = rng.uniform(self._lo, self._hi)
                if self.sim.regions_at(p[None, :])[0][0]:
                    break
        return np.r_[p, np.zeros(4)]

    def distance(self, x: NDArray[np.float64], xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Tip distances, mm, from xs (k, 7) to x (7,)."""
        xs = np.asarray(xs, dtype=np.float64).reshape(-1, 7)
        return np.linalg.norm(xs[:, :3] - np.asarray(x)[:3], axis=1)

    def propose(
        self, y: State3, target: NDArray[np.float64], rng: np.random.Generator, k: int
    ) -> NDArray[np.float64]:
        """k controls within the margins: the arc that leaves the tip tangentially through the target's
        tip (the planner's steering control: length d·α/sin α, curvature 2 sin α / d towards it,
        clipped), then random ones uniform in δ and on the curvature disc."""
        needle = self.sim.scene.needle
        half = 0.5 * (needle.insertion_max - needle.insertion_min) * (1.0 - self.control_margin)
        mid = 0.5 * (needle.insertion_max + needle.insertion_min)
        m = 1.0 - self.control_margin
        radius, angle = m * np.sqrt(rng.random(k)), rng.uniform(0.0, 2.0 * math.pi, k)
        controls = np.c_[
            rng.uniform(mid - half, mid + half, k), radius * np.cos(angle), radius * np.sin(angle)
        ]
        frame = np.asarray(y.frame)
        offset = np.asarray(target, dtype=np.float64)[:3] - np.asarray(y.tip_material)
        d = float(np.linalg.norm(offset))
        if d > 0:
            local = frame.T @ offset
            sin_alpha = min(1.0, math.hypot(local[0], local[1]) / d)
            alpha = math.asin(sin_alpha) if local[2] >= 0 else math.pi - math.asin(sin_alpha)
            kappa = 2.0 * math.sin(alpha) / d
            arc = d if alpha < 1e-9 else d * alpha / math.sin(alpha)
            n = math.hypot(local[0], local[1])
            c = min(kappa / needle.max_curvature, m)
            cx, cy = (c * local[0] / n, c * local[1] / n) if n > 0 else (0.0, 0.0)
            controls[0] = [np.clip(arc, mid - half, mid + half), cx, cy]
        return controls

    def __repr__(self) -> str:
        return f"NeedleSystem3({self.sim.scene.name!r}, rigid={self.sim.rigid})"
