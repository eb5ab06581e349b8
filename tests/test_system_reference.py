"""Independent references for the generic System paths (issue 27 item 2), on the point robot of
tests/system_cases.py, p' = p + g (clip(u) + e) dt, observed as z = p + n.

1. Its linearisation in closed form (A = B = V = H = I, S_t = u*_{t−1}, Φ_t = Σ u*, H^s = 0; a sheared
   variant with a non-symmetric A = I + F) and its LQG gains from LQR / Kalman recursions written here
   (and python-control's dlqr / dlqe at steady state), against what the package computes.
2. The package's generic closed-loop Monte Carlo against a closed loop written here in numpy from the
   robot's equations (own draws), on each noise model: success rates by a two-proportion test, and the
   per-stage state means, spreads and x-y correlations.
3. docs/systems.md's ``Drift`` example: the figures the page states for its three RRT plans, and their
   Monte Carlo against the numpy loop.
4. The default draws: each component's mean and spread against the declared noise, persistent values
   constant within a run and new across runs, every pair of a run's draws uncorrelated.

Every statistical comparison goes through tests/stats.py and says what it can detect. The faults these
tests were seen to catch are in conftest.py's table.
"""

from __future__ import annotations

import functools
import math
import re
from pathlib import Path
from typing import Any

import control
import numpy as np
import pytest
from numpy.typing import NDArray
from scipy import stats as st

from needle_py.contract import draw_run
from needle_py.estimation.controller import design_controller
from needle_py.estimation.linearization import Linearization, linearize
from needle_py.pipeline.workflow import assess_plan
from needle_py.planning.planner import Plan, SystemPlannerSettings, plan_system
from needle_py.validation.montecarlo import monte_carlo
from stats import (
    Z_POWER,
    Z_TEST,
    assert_spread_ratio,
    runs_for_two_rates,
    two_rate_z,
    two_spread_ratio_interval,
)
from system_cases import DT, STRAIGHT, PointRobot, RobotState
from test_docs_examples import python_blocks

Array = NDArray[np.float64]
EPS = float(np.finfo(float).eps)


class Sheared(PointRobot):
    """The robot with a linear drift, p' = (I + F) p + g (clip(u) + e) dt: a one-step A that is not
    symmetric, so that a transposed A shows (the plain robot's A is I)."""

    F = np.array([[0.0, 0.03], [-0.01, 0.0]])

    def step(self, y, u, s):
        p = np.asarray(y.p) + self.F @ np.asarray(y.p) * DT
        return super().step(RobotState((float(p[0]), float(p[1])), y.collided, y.exited), u, s)


# -- 1. the linearisation and the gains in closed form ------------------------------------------


def exact_linearization(system: Any, plan: Plan, sensor: str = "position") -> Linearization:
    """The robot's linear model by hand: x_t = (I + F dt) x_{t−1} + g dt (u + e), so at g = 1, e = 0
    A = I + F dt, B = V = I dt, S_t = ∂x_t/∂ln g = u*_{t−1} dt, Φ_t = Σ_k A^{t−1−k} S_{k+1}, H = I,
    Ψ = Φ and H^s = 0."""
    F = getattr(system, "F", np.zeros((2, 2)))
    u = np.asarray(plan.controls, dtype=np.float64)
    T = len(u)
    A = np.repeat((np.eye(2) + F * DT)[None], T, 0)
    B = np.repeat(np.eye(2)[None] * DT, T, 0)
    S = (u * DT)[:, :, None]
    Phi = np.zeros((T + 1, 2, 1))
    for t in range(1, T + 1):
        Phi[t] = A[t - 1] @ Phi[t - 1] + S[t - 1]
    H = np.repeat(np.eye(2)[None], T + 1, 0)
    return Linearization(
        A=A,
        B=B,
        V=B.copy(),
        S=S,
        Phi=Phi,
        H=H,
        Hs=np.zeros((T + 1, 2, 1)),
        W=np.eye(2),
        sensor=sensor,  # type: ignore[arg-type]
        x_nominal=np.asarray(plan.reduced, dtype=np.float64),
        u_nominal=u,
        Psi=Phi.copy(),
    )


def reference_lqr(A: Array, B: Array, C: Array, D: Array) -> Array:
    """L_t of the finite-horizon LQR, in the Joseph-like form S_t = C + LᵀDL + (A + BL)ᵀ S (A + BL)
    (the package uses S_t = C + AᵀSA + AᵀSBL: the same for the optimal L, other round-off)."""
    T = len(A)
    S, L = C.copy(), np.zeros((T, B.shape[2], A.shape[1]))
    for t in range(T - 1, -1, -1):
        a, b = A[t], B[t]
        L[t] = -np.linalg.inv(b.T @ S @ b + D) @ b.T @ S @ a
        closed = a + b @ L[t]
        S = C + L[t].T @ D @ L[t] + closed.T @ S @ closed
    return L


def reference_kalman(A: Array, Q: Array, H: Array, R: Array, P0: Array) -> Array:
    """K_t of the Kalman filter, P⁻ = A P Aᵀ + Q_t, K = P⁻Hᵀ(HP⁻Hᵀ + R)⁻¹, P = (I − KH)P⁻ (the
    package uses the Joseph form and a Cholesky solve)."""
    T, n = len(A), A.shape[1]
    P, K = P0.copy(), np.zeros((T, n, H.shape[1]))
    for t in range(T):
        prior = A[t] @ P @ A[t].T + Q[t]
        K[t] = prior @ H[t + 1].T @ np.linalg.inv(H[t + 1] @ prior @ H[t + 1].T + R)
        P = (np.eye(n) - K[t] @ H[t + 1]) @ prior
    return K


def reference_gains(system: Any, lin: Linearization, noise_model: str) -> tuple[Array, Array, Array]:
    """(L, K, A) of the LQG of ``lin`` on a noise model, from the robot's covariances, written out:
    persistent: x augmented with θ = ln g, A ← [[A, S], [0, 1]], B ← [B; 0], Q = V Cov(e) Vᵀ,
    P0 ← diag(P0, σ_g²), H ← [I, 0]; per stage: Q = S σ_g² Sᵀ + V Cov(e) Vᵀ."""
    pm, noise = system.parameter_model, system.noise
    C, D = system.tracking_cost()
    T = lin.n_stages
    R = noise.imaging[system.sensors[0]]
    if noise_model == "persistent":
        A = np.zeros((T, 3, 3))
        A[:, :2, :2], A[:, :2, 2:], A[:, 2, 2] = lin.A, lin.S, 1.0
        B = np.concatenate([lin.B, np.zeros((T, 1, 2))], axis=1)
        V = np.concatenate([lin.V, np.zeros((T, 1, 2))], axis=1)
        Q = V @ pm.cov_actuation @ V.transpose(0, 2, 1)
        H = np.concatenate([lin.H, np.zeros((T + 1, 2, 1))], axis=2)
        P0 = np.diag([*np.diag(noise.P0), pm.cov_persistent[0, 0]])
        C = np.diag([*np.diag(C), 0.0])
    else:
        A, B, H, P0 = lin.A, lin.B, lin.H, noise.P0
        Q = lin.S @ pm.cov_persistent @ lin.S.transpose(0, 2, 1) + lin.V @ pm.cov_actuation @ lin.V.transpose(
            0, 2, 1
        )
    return reference_lqr(A, B, C, D), reference_kalman(A, Q, H, R, P0), A


def fd_roundoff(h: float, stages: int = 1, scale: float = 12.0) -> float:
    """Round-off bound of a central difference (f₊ − f₋)/2h of an affine step: x ± h and f± each
    rounded by at most eps·|x| (|x| <= 12, the workspace), 4 of them over 2h, one more rounding of
    each f per stage of a whole rollout. With h = 1e-5: 5.3e-10 for one step, 1.1e-8 for 21 stages."""
    return 4 * stages * EPS * scale / (2 * h)


@pytest.mark.parametrize("system", [PointRobot(), Sheared()], ids=["robot", "sheared"])
def test_the_linearisation_is_the_closed_form(system: PointRobot) -> None:
    """A, B, V, H (one step) to the round-off of a central difference of an affine map (fd_roundoff:
    5e-10), S, Φ, Ψ, H^s (whole rollouts) to that of T + 1 stages (1e-8); the log-gain difference
    g e^{±h} adds h²/6 = 2e-11 relative."""
    plan = Plan.from_controls(system, STRAIGHT)
    lin = linearize(system, plan, "position")
    exact = exact_linearization(system, plan)
    h, T = 1e-5, plan.n_stages
    worst = {}
    for name in ("A", "B", "V", "H", "S", "Phi", "Psi", "Hs"):
        got, ref = getattr(lin, name), getattr(exact, name)
        assert got.shape == ref.shape, name
        tol = fd_roundoff(h, 1 if name in ("A", "B", "V", "H") else T + 1)
        worst[name] = float(np.abs(got - ref).max())
        assert worst[name] <= tol, f"{name}: max |package − closed form| {worst[name]:.3g} > {tol:.3g}"
    print({k: f"{v:.2g}" for k, v in worst.items()})


@pytest.mark.parametrize("noise_model", ["persistent", "per_stage"])
@pytest.mark.parametrize("system", [PointRobot(), Sheared()], ids=["robot", "sheared"])
def test_the_lqg_gains_are_the_recursions(system: PointRobot, noise_model: str) -> None:
    """The package's L, K (i) designed on the closed-form linear model against the recursions written
    here, to 1e-12 relative to each gain's largest entry (the same arithmetic in other algebraic forms
    over 20 stages of well-conditioned 2x2 and 3x3 solves: a few hundred ulps at most); (ii) designed
    end to end on its own finite differences, to 1e-7 (the differences' round-off, fd_roundoff, times
    a sensitivity of the gains of order 1-10)."""
    plan = Plan.from_controls(system, STRAIGHT)
    exact = exact_linearization(system, plan)
    L_ref, K_ref, A_ref = reference_gains(system, exact, noise_model)
    on_exact = design_controller(exact, system, noise_model).controller
    end_to_end = design_controller(linearize(system, plan, "position"), system, noise_model).controller
    np.testing.assert_allclose(on_exact.model.A, A_ref, rtol=0, atol=1e-15)
    for name, pc, tol in (("exact model", on_exact, 1e-12), ("finite differences", end_to_end, 1e-7)):
        for gain, got, ref in (("L", pc.L, L_ref), ("K", pc.K, K_ref)):
            err = float(np.abs(got - ref).max() / np.abs(ref).max())
            print(f"{noise_model} {name} {gain}: max rel {err:.2g}")
            assert err <= tol, f"{gain} on the {name}: {err:.3g} > {tol:g}"


def test_far_from_the_horizon_the_gains_are_dlqr_and_dlqe() -> None:
    """The robot's per-stage model is time-invariant on the straight plan (A = B = V = H = I, S = u*):
    far from the end the LQR gain is python-control's dlqr and the last Kalman gain its dlqe (the
    Riccati recursions contract by about 0.01 and 0.1 per stage: 20 stages reach round-off). Closed
    form besides: with C = I, D = 0.1 I the LQR cost-to-go is s I with s² − s − 0.1 = 0, L = −s/(s + 0.1) I.
    To 1e-8 relative: the gains come from the package's finite differences (round-off 1e-10, as above)."""
    robot = PointRobot()
    plan = Plan.from_controls(robot, STRAIGHT)
    pc = design_controller(linearize(robot, plan, "position"), robot, "per_stage").controller
    C, D = robot.tracking_cost()
    I2 = np.eye(2)
    K_dlqr, _, _ = control.dlqr(I2, I2, C, D)
    np.testing.assert_allclose(pc.L[0], -K_dlqr, rtol=1e-8, atol=0)
    s = (1 + math.sqrt(1.4)) / 2
    np.testing.assert_allclose(pc.L[0], -s / (s + 0.1) * I2, rtol=1e-8, atol=0)
    pm, noise = robot.parameter_model, robot.noise
    Sv = np.c_[STRAIGHT[0], I2]
    M = np.diag([pm.cov_persistent[0, 0], *np.diag(pm.cov_actuation)])
    K_dlqe, _, _ = control.dlqe(I2, Sv, I2, M, noise.imaging["position"])  # A = I: predictor = filter gain
    np.testing.assert_allclose(pc.K[-1], K_dlqe, rtol=1e-8, atol=0)


# -- 2. the generic Monte Carlo against a closed loop written here ---------------------------------


def robot_task(robot: PointRobot) -> tuple[float, Any, Any, Any]:
    """(v_max, collided(p), exited(p), reached(p)) of the point robot, on points p (n, 2): its box
    and workspace with their faces included, its goal disc."""
    (bx0, by0), (bx1, by1) = robot.box
    (wx0, wy0), (wx1, wy1) = robot.workspace

    def inside(p: Array, x0: float, y0: float, x1: float, y1: float) -> NDArray[np.bool_]:
        return (x0 <= p[:, 0]) & (p[:, 0] <= x1) & (y0 <= p[:, 1]) & (p[:, 1] <= y1)

    return (
        robot.v_max,
        lambda p: inside(p, bx0, by0, bx1, by1),
        lambda p: ~inside(p, wx0, wy0, wx1, wy1),
        lambda p: np.hypot(*(p - robot.goal_center).T) <= robot.goal_radius,
    )


def reference_closed_loop(
    system: Any,
    plan: Plan,
    gains: tuple[Array, ...],
    n: int,
    seed: int,
    task: tuple[float, Any, Any, Any],
    mode: str = "persistent",
) -> tuple[NDArray[np.bool_], Array]:
    """n closed-loop runs of ``plan`` on the equations p' = p + g (clip(u) + e) dt, z = p + n, vectorised
    over runs, with draws of its own (numpy's default generator, not the package's streams): ln g ~
    N(0, σ_g²) once per run (mode "persistent") or every stage ("per_stage"), x_0 = x*_0 + N(0, P0); per stage u = clip(u* + L x̂, ±v_max), p ← p +
    g (u + e) dt with e ~ N(0, Cov e), the collision and exit flags of ``task`` (robot_task) kept, z = p
    + n with n ~ N(0, N), x̂ ← A x̂ + B (u − u*) then + K (z − z* − H x̂⁻). Success: no collision, no exit,
    the final p reached. The system gives only its covariances (diagonal). Returns the successes (n,)
    and the states (n, T+1, 2)."""
    L, K, A, B, H = gains
    v_max, collided_at, exited_at, reached_at = task
    pm, noise = system.parameter_model, system.noise
    rng = np.random.default_rng(seed)
    u_star, x_star = np.asarray(plan.controls), np.asarray(plan.reduced)

    def sd(c: Any) -> Array:
        return np.sqrt(np.diag(c))

    sigma_gain = math.sqrt(pm.cov_persistent[0, 0])
    gain = np.exp(sigma_gain * rng.standard_normal(n))
    p = x_star[0] + sd(noise.P0) * rng.standard_normal((n, 2))
    xhat = np.zeros((n, A.shape[1]))
    collided, exited = np.zeros(n, bool), np.zeros(n, bool)
    states = [p]
    for t in range(len(u_star)):
        if mode == "per_stage" and t > 0:
            gain = np.exp(sigma_gain * rng.standard_normal(n))
        applied = np.clip(u_star[t] + xhat @ L[t].T, -v_max, v_max)
        e = sd(pm.cov_actuation) * rng.standard_normal((n, 2))
        p = p + gain[:, None] * (applied + e) * DT
        collided |= collided_at(p)
        exited |= exited_at(p)
        z = p + sd(noise.imaging[system.sensors[0]]) * rng.standard_normal((n, 2))
        prior = xhat @ A[t].T + (applied - u_star[t]) @ B[t].T
        xhat = prior + (z - x_star[t + 1] - prior @ H[t + 1].T) @ K[t].T
        states.append(p)
    return reached_at(p) & ~collided & ~exited, np.stack(states, axis=1)


#: A 10-stage plan that dips 0.03 towards the box top (0.08 below y = 0) from x = 1 to x = 9: its
#: success rate is about 0.63, where a two-proportion test has the most power.
DIP = np.tile([1.0, 0.0], (10, 1))
DIP[0, 1], DIP[-1, 1] = -0.03, 0.03
#: Reference runs per package run (the numpy loop is ~100x cheaper), and the rate difference the
#: comparison exists to detect with 90% power at the two-sided 0.1% level.
RATIO, DETECTABLE_RATE = 20, 0.05
PACKAGE_RUNS = runs_for_two_rates(DETECTABLE_RATE, p=0.63, ratio=RATIO)


def loop_reference_gains(system: Any, plan: Plan, noise_model: str = "persistent") -> tuple[Array, ...]:
    """(L, K, A, B, H) of the LQG on the closed-form model, as the loop takes them (the persistent
    model's B and H augmented by the ln g row and column)."""
    exact = exact_linearization(system, plan, system.sensors[0])
    L, K, A = reference_gains(system, exact, noise_model)
    if noise_model == "per_stage":
        return L, K, A, exact.B, exact.H
    T = plan.n_stages
    B = np.concatenate([exact.B, np.zeros((T, 1, 2))], axis=1)
    H = np.concatenate([exact.H, np.zeros((T + 1, 2, 1))], axis=2)
    return L, K, A, B, H


@pytest.fixture(scope="module", params=["persistent", "per_stage"])
def both_loops(request: pytest.FixtureRequest) -> dict[str, Any]:
    """The DIP plan's runs in the package's generic Monte Carlo and in the loop written here, on one
    noise model: the controller designed on it and the runs drawing ln g as it says (once per run, or
    every stage)."""
    mode, robot = request.param, PointRobot()
    plan = Plan.from_controls(robot, DIP)
    pc = design_controller(linearize(robot, plan, "position"), robot, mode)
    mc = monte_carlo(robot, plan, pc, PACKAGE_RUNS, seed=11, mode=mode, keep_trajectories=PACKAGE_RUNS)
    gains = loop_reference_gains(robot, plan, mode)
    ok, states = reference_closed_loop(robot, plan, gains, RATIO * PACKAGE_RUNS, 12, robot_task(robot), mode)
    return dict(mc=mc, ok=ok, states=states, plan=plan)


def test_the_generic_monte_carlo_rate_is_the_hand_written_loops(both_loops: dict[str, Any]) -> None:
    """Independent draws, so a two-proportion z test (stats.two_rate_z) at the two-sided 0.1% level;
    PACKAGE_RUNS (about 2,000) and RATIO x as many reference runs detect a rate difference of 5 points
    with 90% power."""
    mc, ok = both_loops["mc"], both_loops["ok"]
    k1, n1, k2, n2 = mc.counts["success"], mc.n_runs, int(ok.sum()), ok.size
    z = two_rate_z(k1, n1, k2, n2)
    print(f"package {k1 / n1:.4f} (n={n1}), reference {k2 / n2:.4f} (n={n2}), z = {z:.2f}")
    assert 0.3 < k2 / n2 < 0.8  # intermediate: the test has power
    assert z <= Z_TEST, f"success rates {k1 / n1:.4f} (package) and {k2 / n2:.4f} (reference): z = {z:.2f}"


def test_the_generic_monte_carlo_states_are_the_hand_written_loops(both_loops: dict[str, Any]) -> None:
    """Per stage t = 1 … T the state's distribution in both loops: each coordinate's mean (two-sample z,
    se from both samples), each coordinate's std (the F interval of stats.two_spread_ratio_interval)
    and the x-y correlation (Fisher's atanh r, se √(1/(n₁−3) + 1/(n₂−3))), at the 0.1% level for the
    family of 5T comparisons (Bonferroni: z_B = 4.26). Detectable with 90% power: a mean difference of
    (z_B + Z_POWER) se (0.13 of the state's std), a std ratio off 1 by about
    (z_B + Z_POWER) √(1/(2n₁) + 1/(2n₂)) (9%), a correlation difference of 0.13. The initial states:
    x*_0 + N(0, P0) in the package's runs (stats.assert_spread_ratio)."""
    mc, states = both_loops["mc"], both_loops["states"]
    pkg = mc.trajectories
    n1, n2, T = len(pkg), len(states), pkg.shape[1] - 1
    z_b = float(st.norm.isf(0.001 / 2 / (5 * T)))
    a, b = pkg[:, 1:], states[:, 1:]  # (n, T, 2)
    m1, m2 = a.mean(0), b.mean(0)
    s1, s2 = a.std(0, ddof=1), b.std(0, ddof=1)
    se = np.sqrt(s1**2 / n1 + s2**2 / n2)
    lo, hi = two_spread_ratio_interval(n1, n2, z_b)

    def correlation(x: Array) -> Array:
        return np.array([np.corrcoef(x[:, t].T)[0, 1] for t in range(T)])

    r1, r2 = correlation(a), correlation(b)
    fisher = np.abs(np.arctanh(r1) - np.arctanh(r2)) / math.sqrt(1 / (n1 - 3) + 1 / (n2 - 3))
    print(
        f"max mean gap {np.max(np.abs(m1 - m2) / se):.2f} se; std ratios in "
        f"[{(s1 / s2).min():.3f}, {(s1 / s2).max():.3f}]; correlations {np.round(r1, 3)} vs "
        f"{np.round(r2, 3)}, max Fisher z {fisher.max():.2f} (z_B {z_b:.2f})"
    )
    assert np.all(np.abs(m1 - m2) <= z_b * se), f"stage means differ: {np.round((m1 - m2) / se, 2).T} se"
    assert np.all((lo <= s1 / s2) & (s1 / s2 <= hi)), (
        f"std ratios {np.round(s1 / s2, 3).T} outside [{lo:.3f}, {hi:.3f}]"
    )
    assert np.all(fisher <= z_b), (
        f"x-y correlations {np.round(r1, 3)} (package), {np.round(r2, 3)} (reference)"
    )
    assert_spread_ratio(pkg[:, 0].std(0, ddof=1), [0.03, 0.03], n1, what="initial state")


# -- 3. docs/systems.md's Drift: the numbers the page states ------------------------------------

SYSTEMS_PAGE = Path(__file__).resolve().parents[1] / "docs" / "systems.md"
#: The page's sentence with the Drift plans' figures: the estimates to 3 decimals, the Monte-Carlo
#: seed, and the rates of 2,000 runs to 4 (exact: k/2000).
DRIFT_FIGURES = re.compile(
    r"`plan_system\(Drift\(\), SystemPlannerSettings\(n_plans=3, max_iterations=2000\), seed=0\)`\s+"
    r"estimate ([\d.]+), ([\d.]+) and ([\d.]+), and 2,000 runs each \(`monte_carlo` as above, seed (\d+)\) "
    r"give ([\d.]+),\s+([\d.]+) and ([\d.]+)\."
)


@pytest.fixture(scope="module")
def drift() -> dict[str, Any]:
    """The page's Drift class (its python block, run as test_docs_examples runs it), its three RRT
    plans and the figures the page gives for them."""
    namespace: dict[str, Any] = {"__name__": "docs_systems"}
    block = next(code for _, code in python_blocks(SYSTEMS_PAGE) if "class Drift" in code)
    exec(compile(block, str(SYSTEMS_PAGE), "exec"), namespace)
    system = namespace["Drift"]()
    figures = DRIFT_FIGURES.search(SYSTEMS_PAGE.read_text())
    assert figures is not None, "docs/systems.md: the sentence with the Drift plans' figures moved"
    values = [float(v) for v in figures.groups()]
    estimates, seed, rates = values[:3], int(values[3]), values[4:]
    planning = plan_system(system, SystemPlannerSettings(n_plans=3, max_iterations=2000), seed=0)
    assert planning.status == "found" and len(planning.plans) == 3
    return dict(system=system, plans=planning.plans, estimates=estimates, seed=seed, rates=rates)


def drift_task() -> tuple[float, Any, Any, Any]:
    """Drift as the page states it: controls clipped to ±1, a wall at y = −0.3 (collided below it),
    no workspace, the goal the disc of radius 0.4 around (5, 0)."""
    return (
        1.0,
        lambda p: p[:, 1] < -0.3,
        lambda p: np.zeros(len(p), bool),
        lambda p: np.hypot(p[:, 0] - 5.0, p[:, 1]) <= 0.4,
    )


@pytest.mark.parametrize("index", [0, 1, 2])
def test_the_drift_example_gives_the_pages_figures(drift: dict[str, Any], index: int) -> None:
    """Plan ``index`` of the page's plan_system call: its truncated estimate and its 2,000-run Monte
    Carlo (the seed the sentence names, 1 as in the page's block) are the page's figures: the
    estimate to its 3 decimals (within half a unit of the last), the rate exactly (k/2000 has 4); and that
    Monte Carlo agrees with RATIO x 2,000 runs of the closed loop written here (two-proportion z at
    the 0.1% level: detects a gap of 3.4 points at p = 0.88, 5.2 at p = 0.54, with 90% power)."""
    system, plan = drift["system"], drift["plans"][index]
    pc, estimate, _, _ = assess_plan(system, plan, sensor="camera")
    mc = monte_carlo(system, plan, pc, 2000, seed=drift["seed"])
    ok, _ = reference_closed_loop(
        system, plan, loop_reference_gains(system, plan), RATIO * mc.n_runs, 20 + index, drift_task()
    )
    z = two_rate_z(mc.counts["success"], mc.n_runs, int(ok.sum()), ok.size)
    page = (drift["estimates"][index], drift["rates"][index])
    print(
        f"plan {index}: estimate {estimate.probability:.4f}, Monte Carlo {mc.success_rate:.4f} (page {page}); "
        f"reference {ok.mean():.4f} (n={ok.size}), z = {z:.2f}"
    )
    wrong = [
        f"{what} {got:.4f}, the page {stated}"
        for what, got, stated, half_unit in (
            ("estimate", estimate.probability, page[0], 0.0005),
            ("Monte Carlo", mc.success_rate, page[1], 0.0),
        )
        if abs(got - stated) > half_unit + 1e-12
    ]
    if z > Z_TEST:
        wrong.append(
            f"Monte Carlo {mc.success_rate:.4f} against the reference loop's {ok.mean():.4f}: z = {z:.2f}"
        )
    assert not wrong, f"Drift plan {index}: " + "; ".join(wrong)


# -- 4. the default draws against the declared noise -------------------------------------------

#: Runs and stages of the draw tests. With n = 2000 a component's pooled mean may be off by
#: Z_TEST σ/√N (N = n for the gain and the initial error, n T = 12,000 for what is drawn each stage),
#: and one off by (Z_TEST + Z_POWER) σ/√N (0.10 σ; 0.042 σ) fails with 90% power; its std lies in
#: the χ² interval (±5.2%; ±2.1%), and a std off by 7.5% (3.0%) fails with 90% power.
DRAW_RUNS, DRAW_STAGES = 2000, 6


@functools.cache
def draw_table(mode: str) -> tuple[dict[str, Array], Array]:
    """The draws of DRAW_RUNS runs of seed 4 by name, and every run's draws as one row: ln g (per
    stage), the initial error, then per stage e and the imaging noise."""
    robot = PointRobot()
    runs = [draw_run(robot, 4, i, DRAW_STAGES, mode, "position") for i in range(DRAW_RUNS)]
    parts = {
        "ln_gain": np.log([d.parameters[:, 0] for d in runs]),  # (n, T)
        "initial": np.array([d.initial for d in runs]),  # (n, 2)
        "actuation": np.array([d.parameters[:, 1:] for d in runs]),  # (n, T, 2)
        "imaging": np.array([d.imaging for d in runs]),  # (n, T, 2)
    }
    rows = np.hstack(
        [
            parts["ln_gain"],
            parts["initial"],
            *(parts[k].reshape(DRAW_RUNS, -1) for k in ("actuation", "imaging")),
        ]
    )
    return parts, rows


@pytest.mark.parametrize("mode", ["persistent", "per_stage"])
def test_the_draws_have_the_declared_means_and_spreads(mode: str) -> None:
    """ln g ~ N(0, 0.05²), initial error ~ N(0, 0.03² I), e ~ N(0, 0.04² I) and imaging noise ~
    N(0, 0.05² I) each stage (PointRobot's declaration), pooled over runs (and stages where the
    component is drawn each stage, which the correlation test below shows independent); the mean within
    Z_TEST standard errors of 0, the std in stats' χ² interval (DRAW_RUNS states what they detect).
    Persistent mode: ln g equal at every stage of a run, and new in every run."""
    robot = PointRobot()
    pm, noise = robot.parameter_model, robot.noise
    parts, _ = draw_table(mode)
    gains = parts["ln_gain"] if mode == "per_stage" else parts["ln_gain"][:, :1]
    declared = {
        "ln_gain": (gains, math.sqrt(pm.cov_persistent[0, 0])),
        "initial": (parts["initial"], np.sqrt(np.diag(noise.P0))),
        "actuation": (parts["actuation"].reshape(-1, 2), np.sqrt(np.diag(pm.cov_actuation))),
        "imaging": (parts["imaging"].reshape(-1, 2), np.sqrt(np.diag(noise.imaging["position"]))),
    }
    for name, (values, sigma) in declared.items():
        values = values.reshape(-1, values.shape[-1]) if name != "ln_gain" else values.reshape(-1, 1)
        N = len(values)
        mean, std = values.mean(0), values.std(0, ddof=1)
        print(f"{mode} {name}: N={N}, mean/σ {np.round(mean / sigma, 4)}, std/σ {np.round(std / sigma, 4)}")
        assert np.all(np.abs(mean) <= Z_TEST * sigma / math.sqrt(N)), (
            f"{name}: mean {mean} (σ {sigma}, N={N})"
        )
        assert_spread_ratio(std, np.broadcast_to(sigma, std.shape), N, what=name)
    if mode == "persistent":
        assert np.all(parts["ln_gain"] == parts["ln_gain"][:, :1]), "ln g changes within a run"
        assert len(np.unique(parts["ln_gain"][:, 0])) == DRAW_RUNS, "two runs share ln g"
        assert len(np.unique(parts["initial"][:, 0])) == DRAW_RUNS, "two runs share an initial error"


@pytest.mark.parametrize("mode", ["persistent", "per_stage"])
def test_the_draws_are_uncorrelated_across_stages_and_components(mode: str) -> None:
    """Every pair of a run's draws (ln g per stage, the initial error, e and the imaging noise of each
    stage: d values, d (d − 1)/2 pairs) uncorrelated over DRAW_RUNS runs: Fisher's atanh r √(n − 3) ~
    N(0, 1) under independence, within z_B, the two-sided 0.1% level for the family of pairs
    (Bonferroni, over 351 or 496 pairs): |r| <= 0.104 (0.106); a correlation of 0.133 (0.134) fails with 90% power, and a
    stage reusing stage 0's draws has r = 1. In persistent mode ln g's stages are one value and count
    once."""
    _, rows = draw_table(mode)
    if mode == "persistent":
        rows = rows[:, DRAW_STAGES - 1 :]  # ln g once
    d = rows.shape[1]
    pairs = np.triu_indices(d, 1)
    r = np.corrcoef(rows.T)[pairs]
    z_b = float(st.norm.isf(0.001 / 2 / len(pairs[0])))
    bound = math.tanh(z_b / math.sqrt(DRAW_RUNS - 3))
    detectable = math.tanh((z_b + Z_POWER) / math.sqrt(DRAW_RUNS - 3))
    worst = int(np.argmax(np.abs(r)))
    print(
        f"{mode}: {len(r)} pairs, max |r| {abs(r[worst]):.4f}, bound {bound:.4f}, detectable {detectable:.3f}"
    )
    assert abs(r[worst]) <= bound, (
        f"draws {pairs[0][worst]} and {pairs[1][worst]} correlated: r = {r[worst]:.3f}"
    )
