"""
Your own System: a point pushed through a drift
===============================================

The method needs a simulator, its uncertain parameters, a sensor, a start and a goal (model §12).
Any object with the members of :class:`needle_py.contract.System` runs through the same planner,
linearisation, LQG, truncated-Gaussian estimate and Monte Carlo as the needle. ``Drift`` is a point
pushed by a velocity command with an uncertain gain, a wall at y = −0.3 and a disc goal at (5, 0).
"""

import matplotlib.pyplot as plt
import numpy as np

from needle_py import check_system
from needle_py.contract import FiniteDifferenceSteps, Noise, Outcome, ParameterModel
from needle_py.estimation import gaussian_mass_in_disc
from needle_py.pipeline import assess_plan
from needle_py.planning import SystemPlannerSettings, plan_system
from needle_py.validation import monte_carlo


class Drift:
    """p' = p + g (u + e): a point pushed by a velocity command, gain g uncertain, a wall y >= -0.3."""

    state_names, control_names, sensors = ("x", "y"), ("vx", "vy"), ("camera",)
    parameter_model = ParameterModel(
        ("gain", "e_x", "e_y"),
        np.array([1.0, 0, 0]),
        np.array([True, False, False]),
        1,
        np.array([[0.05**2]]),
        0.04**2 * np.eye(2),
        np.full(3, 1e-5),
    )
    noise = Noise(P0=0.03**2 * np.eye(2), imaging={"camera": 0.05**2 * np.eye(2)})
    fd_steps = FiniteDifferenceSteps(x=np.full(2, 1e-5), u=np.full(2, 1e-5))

    def initial_state(self):
        return (0.0, 0.0)

    def step(self, y, u, s):
        return tuple(np.asarray(y) + s[0] * (np.clip(u, -1, 1) + s[1:]))

    def reduced(self, y):
        return np.array(y)

    def with_reduced(self, y, x):
        return tuple(x)

    def observe(self, y, sensor):
        return np.array(y)

    def outcome(self, y):
        return Outcome(y[1] < -0.3, False, np.hypot(y[0] - 5, y[1]) <= 0.4, 0 if y[1] < -0.3 else -1)

    def control_bounds(self):
        return -np.ones(2), np.ones(2)

    def stage_constraints(self, xs):
        return lambda t, m, c: (np.array([[0.0, -1.0]]), np.array([0.3 + xs[t][1]])) if t else None

    def goal_mass(self, xT):
        return lambda m, c: gaussian_mass_in_disc(xT + m, c, (5.0, 0.0), 0.4)

    def tracking_cost(self):
        return np.eye(2), 0.1 * np.eye(2)

    def sample(self, rng):
        return rng.uniform([-1, -1], [6, 1])

    def distance(self, x, xs):
        return np.hypot(*(np.asarray(xs) - x).T)

    def propose(self, y, target, rng, k):
        return np.vstack([np.clip(target - np.array(y), -0.7, 0.7), rng.uniform(-0.7, 0.7, (k - 1, 2))])


# %%
# Check the object against the contract, plan with the generic RRT (a fixed iteration budget, so the
# result does not depend on the machine's speed), then estimate and validate every plan.
system = Drift()
check_system(system)
planning = plan_system(system, SystemPlannerSettings(n_plans=3, max_iterations=2000), seed=0)
fig, ax = plt.subplots(figsize=(8, 3.5))
for k, plan in enumerate(planning.plans):
    controller, estimate, baselines, _ = assess_plan(system, plan, sensor="camera")
    mc = monte_carlo(system, plan, controller, 500, seed=1)
    lo, hi = mc.interval
    print(
        f"plan {k}: {plan.n_stages} stages, estimate {estimate.probability:.3f}, Boole {baselines['boole']:.3f}"
    )
    print(f"        Monte Carlo {mc.success_rate:.3f} [{lo:.3f}, {hi:.3f}]")
    ax.plot(*plan.reduced.T, marker=".", label=f"plan {k}: estimate {estimate.probability:.2f}")
ax.axhline(-0.3, color="k", lw=3, label="wall")
ax.add_patch(plt.Circle((5, 0), 0.4, color="tab:green", alpha=0.4, label="goal"))
ax.set_aspect("equal")
ax.set_xlabel("x")
ax.set_ylabel("y")
ax.legend(loc="upper left", fontsize=8)
