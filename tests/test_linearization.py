"""Finite-difference linearisation (model §5): against analytic rigid-mode derivatives, against
the full simulator's response to perturbations, and its whole-rollout parameter sensitivities."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import scipy.linalg

from needle_py import Scene, Simulator
from needle_py.estimation.linearization import linearize
from needle_py.planning.planner import Plan

CURVED = np.c_[np.full(34, 2.0), np.r_[[-1.0] * 8, [0.0] * 4, [1.0] * 22]]


@pytest.fixture(scope="module")
def plan(sim: Simulator) -> Plan:
    return Plan.from_controls(sim, CURVED)


@pytest.fixture(scope="module")
def lin(sim: Simulator, plan: Plan):
    return linearize(sim, plan)


def rigid_step_jacobians(theta: float, u, kappa_max: float):
    """Analytic A, B, V of one rigid-tissue stage from a tip with heading θ; nominal actuation
    errors are zero.

    The cut is ℓ = L + δ(1 + e_δ) − W. A perturbation keeps the slack W − L (zero in rigid
    tissue) as the dynamics do, so neither a moved tip nor a changed L changes the next cut."""
    delta, c = u
    k = c * kappa_max
    ell = delta
    phi = theta + k * ell
    g = np.array([np.sin(phi) - np.sin(theta), np.cos(theta) - np.cos(phi)]) / k
    dg_dl = np.array([np.cos(phi), np.sin(phi)])
    dg_dth = np.array([np.cos(phi) - np.cos(theta), np.sin(phi) - np.sin(theta)]) / k
    dg_dk = ell * np.array([np.cos(phi), np.sin(phi)]) / k - g / k
    # x' = (p + g, θ + κℓ, L + δ(1 + e_δ)); ℓ = δ(1 + e_δ) (the slack stays 0), κ = c κ_max + e_κ.
    dl = {"delta": 1.0, "e_delta": delta}
    A = np.eye(4)
    A[:2, 2] = dg_dth
    B = np.zeros((4, 2))
    B[:2, 0] = dg_dl * dl["delta"]
    B[2, 0] = k * dl["delta"]
    B[3, 0] = 1.0
    B[:2, 1] = dg_dk * kappa_max
    B[2, 1] = ell * kappa_max
    V = np.zeros((4, 2))
    V[:2, 0] = dg_dl * dl["e_delta"]
    V[2, 0] = k * dl["e_delta"]
    V[3, 0] = delta
    V[:2, 1] = dg_dk
    V[2, 1] = ell
    return A, B, V


def test_finite_differences_match_analytic_rigid_kinematics(scene: Scene) -> None:
    rigid = Simulator(scene, rigid=True)
    controls = np.c_[np.r_[np.full(6, 2.0), np.full(6, 2.5)], np.r_[np.full(6, 0.7), np.full(6, -0.4)]]
    plan = Plan.from_controls(rigid, controls)
    lin = linearize(rigid, plan)
    worst = 0.0
    for t in range(1, len(controls)):  # stage t + 1 starts from plan state t (which has a last cut)
        A, B, V = rigid_step_jacobians(plan.states[t].heading, controls[t], scene.needle.max_curvature)
        for fd, exact in ((lin.A[t], A), (lin.B[t], B), (lin.V[t], V)):
            err = np.abs(fd - exact).max() / np.abs(exact).max()
            worst = max(worst, err)
    print(f"largest relative error of A, B, V against the analytic rigid derivatives: {worst:.1e}")
    assert worst < 1e-6


def _pi_a_errors(sim, plan, lin, component: int, sizes=(0.1, 0.02)) -> list[float]:
    """Perturb x[component] at the middle stage, roll the simulator on with the nominal controls
    and compare the final deviation with Π A applied to the perturbation; relative to the
    response."""
    m = plan.n_stages // 2
    prod = np.eye(4)
    for k in range(m, plan.n_stages):
        prod = lin.A[k] @ prod
    errors = []
    for size in sizes:
        dx = np.zeros(4)
        dx[component] = size * (0.1 if component == 2 else 1.0)
        y = sim.with_reduced(plan.states[m], plan.reduced[m] + dx)
        actual = sim.reduced(sim.rollout(y, plan.controls[m:])[-1]) - plan.reduced[-1]
        predicted = prod @ dx
        errors.append(float(np.abs(actual - predicted).max() / np.abs(actual).max()))
    return errors


@pytest.mark.parametrize("component", [0, 1, 2, 3])
def test_product_of_a_follows_the_rigid_simulator_to_first_order(scene, component) -> None:
    """In rigid tissue the reduced state is Markov: Π A predicts a perturbation's effect to second
    order (a 5x smaller perturbation, a 5x smaller relative error)."""
    rigid = Simulator(scene, rigid=True)
    plan = Plan.from_controls(rigid, CURVED)
    errors = _pi_a_errors(rigid, plan, linearize(rigid, plan), component)
    print(f"rigid, x[{component}]: relative error of Π A {errors[0]:.1e} (large) / {errors[1]:.1e} (small)")
    assert errors[1] < 2e-3
    assert errors[1] < errors[0] / 4 or errors[1] < 1e-8


@pytest.mark.parametrize("component", [0, 1, 2, 3])
def test_product_of_a_follows_the_deforming_simulator_approximately(sim, plan, lin, component) -> None:
    """In deforming tissue the displacement field is state the reduced model does not carry (the
    shaft's friction and the tip's dent move with a perturbed path, and the implicit cut's own
    increment with them), so Π A misses the simulator by a first-order fraction, for two
    perturbation sizes: under half, the README's figure (measured 33–43%; the explicit cut of model
    §4, which ignores the stage's own increment, 2–21%)."""
    errors = _pi_a_errors(sim, plan, lin, component)
    print(
        f"deforming, x[{component}]: relative error of Π A {errors[0]:.1%} (large) / {errors[1]:.1%} (small)"
    )
    assert max(errors) < 0.5


def test_one_step_parameter_sensitivities_do_not_add_up_to_the_whole_rollout_ones(sim, plan, lin) -> None:
    """Why S comes from whole rollouts (model §5): the one-step sensitivities of each stage to ln E
    (central differences of sim.step from the nominal state, E changed in that step only), carried
    to the end by Π A, miss Φ_T (checked against complete rollouts in the next test) by most of it:
    a step cannot see how E shaped the deformation already present (in the prototype they summed to
    0 while Φ_T was (0.16, 0.38) mm). Required: Φ_T's tip part > 0.05 mm and the one-step sum off by
    more than half of it."""
    nominal = sim.nominal_parameters
    h = 1e-3
    total = np.zeros(4)
    for t in range(lin.n_stages):
        up, down = nominal.copy(), nominal.copy()
        up[0], down[0] = nominal[0] * np.exp(h), nominal[0] * np.exp(-h)
        s1 = (
            sim.reduced(sim.step(plan.states[t], plan.controls[t], up))
            - sim.reduced(sim.step(plan.states[t], plan.controls[t], down))
        ) / (2 * h)
        prod = np.eye(4)
        for k in range(t + 1, lin.n_stages):
            prod = lin.A[k] @ prod
        total += prod @ s1
    whole = lin.Phi[-1][:, 0]
    print(
        f"final tip per ln E: whole rollout {np.round(whole[:2], 3)} mm, one-step sum {np.round(total[:2], 3)} mm"
    )
    assert np.hypot(*whole[:2]) > 0.05
    assert np.hypot(*(total[:2] - whole[:2])) > 0.5 * np.hypot(*whole[:2])
    assert np.all(lin.Phi[0] == 0)


def test_whole_rollout_sensitivities_match_an_independent_difference(sim, plan, lin) -> None:
    """Φ_T against a central difference of complete rollouts with a 10x larger step, per parameter."""
    nominal = sim.nominal_parameters
    for j, (index, log) in enumerate([(0, True), (1, False), (2, True), (3, True)]):
        h = 1e-3
        up, down = nominal.copy(), nominal.copy()
        up[index] = up[index] * np.exp(h) if log else up[index] + h
        down[index] = down[index] * np.exp(-h) if log else down[index] - h
        fd = (
            sim.reduced(sim.rollout(sim.initial_state(), plan.controls, up)[-1])
            - sim.reduced(sim.rollout(sim.initial_state(), plan.controls, down)[-1])
        ) / (2 * h)
        # ν enters through 1/(1 − 2ν): the larger step's truncation error is ~1e-3 of the value.
        np.testing.assert_allclose(lin.Phi[-1][:, j], fd, atol=2e-3 * np.abs(fd).max() + 1e-9)
    print("Φ_T (tip x, y, Θ per ln E, ν, ln μ_f, ln F_c):\n", np.round(lin.Phi[-1][:3], 3))


def test_sensor_models(sim, plan, lin) -> None:
    T = plan.n_stages
    assert lin.H.shape == (T + 1, 2, 4)
    np.testing.assert_array_equal(lin.H[5], [[1, 0, 0, 0], [0, 1, 0, 0]])
    assert np.all(lin.Hs == 0)
    world = linearize(sim, plan, sensor="world")
    assert world.H.shape == (T + 1, 4, 4) and world.Hs.shape == (T + 1, 4, 4)
    # The world tip moves with the tissue: the observation depends on s_p beyond x.
    assert np.abs(world.Hs[-1]).max() > 0.1
    # Both linearisations step on the same condensed band: the same one-step differences.
    np.testing.assert_array_equal(world.A, lin.A)


def test_the_linear_model_is_close_to_stable(lin) -> None:
    """Material-frame Jacobians have spectral radius about 1 and their product over the whole plan
    stays of order 1 (model §4: the world-frame alternative grew to 1e4). Measured 1.21 and 2.1 (the
    explicit cut 1.13 and 1.6): bounds 1.3 and 3."""
    radius = max(np.abs(np.linalg.eigvals(a)).max() for a in lin.A)
    prod = np.eye(4)
    for a in lin.A:
        prod = a @ prod
    growth = np.abs(np.linalg.eigvals(prod)).max()
    print(f"largest spectral radius of A_t: {radius:.3f}; of Π A over the plan: {growth:.3f}")
    assert radius < 1.3 and growth < 3.0


def test_equal_results_with_one_and_two_threads(tmp_path) -> None:
    script = textwrap.dedent(
        """
        import sys, numpy as np
        from needle_py import Scene, Simulator
        from needle_py.estimation.linearization import linearize
        from needle_py.planning.planner import Plan
        sim = Simulator(Scene.default())
        u = np.c_[np.full(10, 2.0), np.linspace(-1, 1, 10)]
        st = sim.rollout(sim.initial_state(), u)
        lin = linearize(sim, Plan(u, np.array([sim.reduced(s) for s in st]), st))
        np.savez(sys.argv[1], A=lin.A, B=lin.B, V=lin.V, S=lin.S, Phi=lin.Phi)
        """
    )
    outs = []
    for threads in ("1", "2"):
        out = tmp_path / f"lin{threads}.npz"
        env = {**os.environ, "RAYON_NUM_THREADS": threads}  # inherits PYTHONPATH: the code under test
        subprocess.run([sys.executable, "-c", script, str(out)], check=True, env=env, cwd=tmp_path)
        outs.append(np.load(out))
    for key in ("A", "B", "V", "S", "Phi"):
        np.testing.assert_array_equal(outs[0][key], outs[1][key])


def test_bad_plans_are_rejected(sim, plan, scene) -> None:
    broken = Plan(plan.controls, plan.reduced, plan.states[:-1])
    with pytest.raises(ValueError, match="plan"):
        linearize(sim, broken)
    with pytest.raises(ValueError, match="sensor"):
        linearize(sim, plan, sensor="radar")
    other = Simulator(scene, rigid=True)
    with pytest.raises(ValueError, match="different simulator"):
        linearize(other, plan)


@pytest.fixture(scope="module")
def world(sim: Simulator, plan: Plan):
    return linearize(sim, plan, sensor="world")


def test_world_noise_responses_match_independent_rollouts(sim, plan, world) -> None:
    """Γ, Ω (responses of x_t and z_t to one noise source) against central differences of
    complete rollouts with a 10x larger step: the curvature error of stage 11 and the initial
    lateral tip position (its world-tip response differs by 0.3% of its size between difference steps
    3e-4 and 1e-2: the implicit cut's secant is not smooth below that; tolerance 0.5%)."""
    T = plan.n_stages
    assert world.Gamma.shape == (T + 1, 4 + 2 * T, 4) and world.Omega.shape == (T + 1, 4 + 2 * T, 4)
    k, h = 10, 1e-3 * sim.scene.needle.max_curvature
    ends = []
    for sign in (1, -1):
        s = np.tile(sim.nominal_parameters, (T - k, 1))
        s[0, 5] += sign * h
        ends.append(sim.rollout(plan.states[k], plan.controls[k:], s))
    src = 4 + 2 * k + 1
    for j, t in enumerate(range(k, T + 1)):
        dx = (sim.reduced(ends[0][j]) - sim.reduced(ends[1][j])) / (2 * h)
        dz = (sim.observe(ends[0][j], "world") - sim.observe(ends[1][j], "world")) / (2 * h)
        np.testing.assert_allclose(world.Gamma[t, src], dx, atol=2e-3 * np.abs(dx).max() + 1e-9)
        np.testing.assert_allclose(world.Omega[t, src], dz, atol=2e-3 * np.abs(dz).max() + 1e-9)
    assert np.all(world.Gamma[: k + 1, src] == 0)
    x0 = plan.reduced[0]
    ends = [
        sim.rollout(sim.with_reduced(plan.states[0], x0 + [0, sign * 1e-2, 0, 0]), plan.controls)[-1]
        for sign in (1, -1)
    ]
    dz = (sim.observe(ends[0], "world") - sim.observe(ends[1], "world")) / 2e-2
    np.testing.assert_allclose(world.Omega[-1, 1], dz, atol=5e-3 * np.abs(dz).max())


def test_world_observation_fitted_to_the_rollouts_leaves_little_unexplained(scene, world) -> None:
    """The image of the tip depends on the deformation the whole shaft made (not in x): the
    one-step H (tip moved alone) leaves a large part of how z̄_t moves with the noise unexplained,
    the H fitted to the whole-rollout responses (design.world_observation) a small one."""
    from needle_py.estimation.controller import covariances, world_observation

    cov = covariances(scene, 4)
    obs = world_observation(world, cov)
    T = world.n_stages
    C = scipy.linalg.block_diag(cov.P0, *([cov.sa] * T))
    one_step = np.array(
        [np.diag((E := world.Omega[t] - world.Gamma[t] @ world.H[t].T).T @ C @ E) for t in range(1, T + 1)]
    )
    fitted = np.array([np.diag(obs.residual[t]) for t in range(1, T + 1)])
    print(
        "unexplained std of the world tip (x, y) at stages 5, 20, 34, mm: one-step H",
        np.round(np.sqrt(one_step[[4, 19, 33], :2]), 3).tolist(),
        "fitted H",
        np.round(np.sqrt(fitted[[4, 19, 33], :2]), 3).tolist(),
    )
    assert np.all(fitted <= one_step * (1 + 1e-9) + 1e-12)
    assert fitted[:, 1].sum() < 0.2 * one_step[:, 1].sum()
    # H^s keeps the whole-rollout sensitivity of z to s_p: Ψ = H Φ + H^s for either H.
    np.testing.assert_allclose(obs.H @ world.Phi + obs.Hs, world.Psi, atol=1e-9)
