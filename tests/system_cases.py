"""A point robot in the plane written against the system contract (model §12): the pure-Python
system of tests/test_system.py, in a module of its own so that worker processes can import it.

The default box ends between stage points of :data:`STRAIGHT` (x = 3.25 … 6.75, its top 0.08 below
the path): the per-stage half-plane is then the box's top face wherever the distribution is beside the
box, and the straight plan succeeds about 2 times in 3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needle_py.contract import FiniteDifferenceSteps, Noise, Outcome, ParameterModel
from needle_py.estimation.constraints import gaussian_mass_in_disc

DT = 1.0
#: 20 stages at 0.5 per stage along y = 0, past the box, into the goal at (10, 0).
STRAIGHT = np.tile([0.5, 0.0], (20, 1))


@dataclass(frozen=True)
class RobotState:
    p: tuple[float, float]
    collided: bool = False
    exited: bool = False


class PointRobot:
    """p' = p + g (u + e) dt: velocity control u (2,) with a persistent gain g (log-normal) and
    per-stage velocity errors e; the tip observed with noise; a box obstacle; a disc goal."""

    state_names = ("x", "y")
    control_names = ("vx", "vy")
    sensors = ("position",)

    def __init__(
        self,
        box=((3.25, -2.0), (6.75, -0.08)),
        goal=((10.0, 0.0), 0.4),
        workspace=((-1.0, -3.0), (12.0, 3.0)),
        sigma_gain=0.05,
        sigma_velocity=0.04,
        imaging=0.05,
        initial=0.03,
        v_max=1.5,
    ):
        self.box = np.asarray(box, dtype=float)
        self.goal_center, self.goal_radius = np.asarray(goal[0], dtype=float), float(goal[1])
        self.workspace = np.asarray(workspace, dtype=float)
        self.v_max = v_max
        self.parameter_model = ParameterModel(
            names=("gain", "e_vx", "e_vy"),
            nominal=np.array([1.0, 0.0, 0.0]),
            log=np.array([True, False, False]),
            n_persistent=1,
            cov_persistent=np.array([[sigma_gain**2]]),
            cov_actuation=sigma_velocity**2 * np.eye(2),
            fd_steps=np.array([1e-5, 1e-5, 1e-5]),
        )
        self.noise = Noise(P0=initial**2 * np.eye(2), imaging={"position": imaging**2 * np.eye(2)})
        self.fd_steps = FiniteDifferenceSteps(x=np.array([1e-5, 1e-5]), u=np.array([1e-5, 1e-5]))

    def initial_state(self):
        return RobotState((0.0, 0.0))

    def _inside_box(self, p):
        (x0, y0), (x1, y1) = self.box
        return x0 <= p[0] <= x1 and y0 <= p[1] <= y1

    def step(self, y, u, s):
        lo, hi = self.control_bounds()
        u = np.clip(np.asarray(u, dtype=float), lo, hi)
        p = np.asarray(y.p) + s[0] * (u + s[1:]) * DT
        (wx0, wy0), (wx1, wy1) = self.workspace
        out = not (wx0 <= p[0] <= wx1 and wy0 <= p[1] <= wy1)
        return RobotState((float(p[0]), float(p[1])), y.collided or self._inside_box(p), y.exited or out)

    def reduced(self, y):
        return np.array(y.p)

    def with_reduced(self, y, x):
        return RobotState((float(x[0]), float(x[1])), y.collided, y.exited)

    def observe(self, y, sensor):
        return np.array(y.p)

    def outcome(self, y):
        reached = math.hypot(*(np.asarray(y.p) - self.goal_center)) <= self.goal_radius
        return Outcome(y.collided, y.exited, reached, 0 if y.collided else -1)

    def control_bounds(self):
        return np.full(2, -self.v_max), np.full(2, self.v_max)

    def stage_constraints(self, x_nominal):
        """Per stage the box face that separates the nominal point from the box (the box is convex:
        its outward half-plane is exact where the distribution does not reach around a corner), and
        the workspace walls."""
        (x0, y0), (x1, y1) = self.box
        (wx0, wy0), (wx1, wy1) = self.workspace
        x_nominal = np.asarray(x_nominal)

        def constraints(t, mean, cov):
            if t == 0:
                return None
            p = x_nominal[t] + mean
            # Separating face: the one with the largest outside distance.
            faces = [
                (np.array([-1.0, 0.0]), -x0),
                (np.array([1.0, 0.0]), x1),
                (np.array([0.0, -1.0]), -y0),
                (np.array([0.0, 1.0]), y1),
            ]
            n, c = max(faces, key=lambda f: f[0] @ p - f[1])
            rows = [(-n, -c)]  # safe: n·p >= c  <=>  -n·p <= -c
            rows += [
                (np.array([1.0, 0.0]), wx1),
                (np.array([-1.0, 0.0]), -wx0),
                (np.array([0.0, 1.0]), wy1),
                (np.array([0.0, -1.0]), -wy0),
            ]
            a = np.array([r[0] for r in rows])
            b = np.array([r[1] for r in rows]) - a @ x_nominal[t]
            return a, b

        return constraints

    def goal_mass(self, x_final_nominal):
        centre, r, x = self.goal_center, self.goal_radius, np.asarray(x_final_nominal)
        return lambda mean, cov: gaussian_mass_in_disc(x + mean, cov, centre, r)

    def tracking_cost(self):
        return np.eye(2), 0.1 * np.eye(2)

    def sample(self, rng):
        if rng.random() < 0.2:
            return self.goal_center + self.goal_radius * rng.uniform(-0.7, 0.7, 2)
        lo, hi = self.workspace
        return rng.uniform(lo, hi)

    def distance(self, x, xs):
        return np.hypot(*(np.asarray(xs) - x).T)

    def propose(self, y, target, rng, k):
        m = 0.7 * self.v_max
        u = rng.uniform(-m, m, (k, 2))
        d = np.asarray(target) - np.asarray(y.p)
        u[0] = d / max(1.0, np.abs(d).max() / m)
        return u
