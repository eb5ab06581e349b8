"""The manipulation scenario's tissue (model §12): a neo-Hookean slice on scikit-fem that agrees with
linear elasticity for small gripper motions and departs from it for large ones, whose Newton solve
converges or says it did not, whose states restore exactly, and whose reduced state round-trips."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

skfem = pytest.importorskip("skfem", reason="scikit-fem (the 'manipulation' extra) is not installed")

from needle_py.contract import System, check_system  # noqa: E402
from needle_py.systems.manipulation import (  # noqa: E402
    PARAMETER_NAMES,
    ConvergenceError,
    ManipulationScene,
    ManipulationSimulator,
    ManipulationState,
)

PACKAGE_PARENT = str(Path(__file__).resolve().parents[1])


@pytest.fixture(scope="module")
def sim() -> ManipulationSimulator:
    return ManipulationSimulator(ManipulationScene.default())


@pytest.fixture(scope="module")
def homogeneous() -> ManipulationSimulator:
    """No inclusion, so scikit-fem's own linear elasticity with (E, ν) is the reference; controls unclamped."""
    return ManipulationSimulator(
        ManipulationScene.default().with_changes(lesion_stiffness_ratio=1.0, control_max=20.0)
    )


def _nominal(sim: ManipulationSimulator) -> np.ndarray:
    return sim.parameter_model.nominal.copy()


# --- against linear elasticity -----------------------------------------------------------------------


def _linear_reference(sim: ManipulationSimulator, gripper: np.ndarray) -> np.ndarray:
    """scikit-fem's linear elasticity on the same mesh and boundary, with the scene's E and ν."""
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    t, sc = sim.tissue, sim.scene
    lam, mu = lame_parameters(sc.youngs_modulus, sc.poisson_ratio)
    K = linear_elasticity(lam, mu).assemble(t.basis)
    x = np.zeros(t.basis.N)
    x[t.gripper_dofs[:, 0]], x[t.gripper_dofs[:, 1]] = gripper
    return skfem.solve(*skfem.condense(K, np.zeros(t.basis.N), x=x, D=t.dirichlet))


def _heterogeneous_reference(sim: ManipulationSimulator, gripper: np.ndarray, ratio: float) -> np.ndarray:
    """Linear elasticity with the stiffness field built here: scikit-fem's Lamé constants of (E, ν),
    times ``ratio`` at the quadrature points inside the scene's lesion disc, assembled as
    ∫ s (2μ ε(u):ε(v) + λ tr ε(u) tr ε(v)) with skfem's helpers, on the same mesh and boundary."""
    from skfem.helpers import ddot, sym_grad, trace
    from skfem.models.elasticity import lame_parameters

    t, sc = sim.tissue, sim.scene
    lam, mu = lame_parameters(sc.youngs_modulus, sc.poisson_ratio)
    (cx, cy), r = sc.lesion, sc.lesion_radius

    @skfem.BilinearForm
    def elasticity(u, v, w):
        s = np.where((w.x[0] - cx) ** 2 + (w.x[1] - cy) ** 2 <= r**2, ratio, 1.0)
        eu, ev = sym_grad(u), sym_grad(v)
        return s * (2 * mu * ddot(eu, ev) + lam * trace(eu) * trace(ev))

    K = elasticity.assemble(t.basis)
    x = np.zeros(t.basis.N)
    x[t.gripper_dofs[:, 0]], x[t.gripper_dofs[:, 1]] = gripper
    return skfem.solve(*skfem.condense(K, np.zeros(t.basis.N), x=x, D=t.dirichlet))


def _departure(sim: ManipulationSimulator, amplitude: float) -> tuple[float, float]:
    """(‖u_neo-Hookean − u_linear‖ / ‖u_linear‖, the linear solution's largest displacement gradient)."""
    g = amplitude * np.array([-0.6, 0.8])
    y = sim.step(sim.initial_state(), g, _nominal(sim))
    u_lin = _linear_reference(sim, g)
    strain = np.abs(sim.tissue.basis.interpolate(u_lin).grad).max()
    return float(np.linalg.norm(y.displacement - u_lin) / np.linalg.norm(u_lin)), float(strain)


def test_small_gripper_motions_agree_with_linear_elasticity(homogeneous: ManipulationSimulator) -> None:
    """The neo-Hookean response is the linear one plus terms quadratic in the displacement gradient ε,
    so the relative difference is O(ε): bounded by ε_max (the largest gradient anywhere, an upper
    bound of the typical one), and halving the amplitude halves it (ratio 2 within 5 %, the O(ε²)
    remainder at ε ~ 1e-3)."""
    rel_1, eps_1 = _departure(homogeneous, 0.05)
    rel_2, eps_2 = _departure(homogeneous, 0.1)
    print(
        f"\nrelative difference from linear elasticity: {rel_1:.3e} at 0.05 mm (ε_max {eps_1:.2e}), "
        f"{rel_2:.3e} at 0.1 mm (ε_max {eps_2:.2e}); ratio {rel_2 / rel_1:.3f}"
    )
    assert rel_1 <= eps_1 and rel_2 <= eps_2
    assert rel_2 / rel_1 == pytest.approx(2.0, rel=0.05)


def test_the_inclusion_is_as_stiff_as_heterogeneous_linear_elasticity(sim: ManipulationSimulator) -> None:
    """The lesion disc's Lamé constants are ``lesion_stiffness_ratio`` (3) times the tissue's: the
    FEM's linearisation (its tangent at u = 0) against linear elasticity with that stiffness field
    built in the test (_heterogeneous_reference) to round-off, 1e-9 of the largest displacement;
    the inclusion changes that solution by about 1%, 10^7 times that (so ignoring it fails);
    and a small neo-Hookean step is the heterogeneous solution plus O(ε), as without inclusion."""
    ratio, nu = sim.scene.lesion_stiffness_ratio, sim.scene.poisson_ratio
    g = np.array([-0.03, 0.04])
    reference = _heterogeneous_reference(sim, g, ratio)
    linear = sim.tissue.linear_displacement(g, ratio, nu)
    assert np.abs(linear - reference).max() <= 1e-9 * np.abs(reference).max()
    soft = _heterogeneous_reference(sim, g, 1.0)
    change = np.linalg.norm(reference - soft) / np.linalg.norm(reference)
    y = sim.step(sim.initial_state(), g, _nominal(sim))
    rel = float(np.linalg.norm(y.displacement - reference) / np.linalg.norm(reference))
    strain = float(np.abs(sim.tissue.basis.interpolate(reference).grad).max())
    print(
        f"\ninclusion changes the linear solution by {100 * change:.1f} %; step vs it {rel:.2e} (ε_max {strain:.1e})"
    )
    assert change > 1e-3
    assert rel <= strain


def test_large_gripper_motions_depart_from_linear_elasticity(homogeneous: ManipulationSimulator) -> None:
    """The departure keeps growing like the strain: at 8 mm (a two-stage plan's gripper travel,
    gradients ~0.3) it is at least half of the 0.1 mm one scaled by 80, and above 1 %."""
    rel_small, _ = _departure(homogeneous, 0.1)
    rel_large, eps = _departure(homogeneous, 8.0)
    print(
        f"\n8 mm gripper motion: neo-Hookean departs from linear elasticity by {100 * rel_large:.2f} % "
        f"(ε_max {eps:.2f}); 0.1 mm: {100 * rel_small:.4f} %"
    )
    assert rel_large > 0.5 * 80 * rel_small
    assert rel_large > 0.01


def _deformed(sim: ManipulationSimulator) -> np.ndarray:
    return np.array(sim.step(sim.initial_state(), [-3.0, 4.0], _nominal(sim)).displacement) + 0.05 * np.sin(
        np.arange(sim.tissue.basis.N)
    )


def test_the_residual_is_scikit_fems_form_of_the_neo_hookean_stress(sim: ManipulationSimulator) -> None:
    """The vectorised kernel against a scikit-fem LinearForm written from the formula with skfem's
    helpers, at a deformed state with the inclusion (to round-off: 1e-12 of the largest entry)."""
    from skfem.helpers import ddot, det, grad, identity, inv, transpose

    t = sim.tissue
    ratio, nu = 3.0, 0.4
    mu, lam = t.lame_fields(ratio, nu)

    @skfem.LinearForm
    def residual(v, w):
        F = identity(w["u0"]) + grad(w["u0"])
        FiT = transpose(inv(F))
        return ddot(w["mu"] * (F - FiT) + w["lam"] * np.log(det(F)) * FiT, grad(v))

    u = _deformed(sim)
    ref = residual.assemble(t.basis, u0=t.basis.interpolate(u), mu=mu, lam=lam)
    assert np.abs(t.residual_vector(u, ratio, nu) - ref).max() <= 1e-12 * np.abs(ref).max()


def test_the_tangent_is_the_derivative_of_the_residual(sim: ManipulationSimulator) -> None:
    """K δ against the central difference of r along δ, step h = 1e-5 mm: truncation O(h²) and
    round-off O(ε r / h) are both below 1e-7 of |K δ|."""
    t = sim.tissue
    u = _deformed(sim)
    delta = np.cos(np.arange(t.basis.N) * 0.7)
    h = 1e-5
    fd = (t.residual_vector(u + h * delta, 3.0, 0.4) - t.residual_vector(u - h * delta, 3.0, 0.4)) / (2 * h)
    Kd = t.tangent_matrix(u, 3.0, 0.4) @ delta
    assert np.abs(Kd - fd).max() <= 1e-7 * np.abs(Kd).max()


#: Affine deformation gradients of the patch test: simple shear, a plane-strain stretch, and a
#: general F (rotation, stretch and shear together, J = 1.12).
AFFINE_GRADIENTS = {
    "simple shear": np.array([[1.0, 0.3], [0.0, 1.0]]),
    "stretch": np.array([[1.25, 0.0], [0.0, 1.0]]),
    "general": np.array([[1.1, 0.25], [-0.15, 0.98]]),
}


@pytest.mark.parametrize("name", list(AFFINE_GRADIENTS))
def test_an_affine_patch_carries_the_closed_form_neo_hookean_stress(
    sim: ManipulationSimulator, name: str
) -> None:
    """The patch test at finite strain. Every boundary node of the homogeneous slice (stiffness ratio
    1) held on u = (F − I) X: the equilibrium is that affine field, which P1 elements represent
    exactly, so (a) its residual vanishes at the free dofs to round-off (1e-12 of the boundary
    reactions), (b) Newton on the FEM's residual and tangent from u = 0 reaches it to 1e-10 of its
    size, and (c) the stress at every quadrature point is the closed form's Cauchy stress
    σ = μ/J (B − I) + λ ln J / J I (B = F Fᵀ; simple shear: σ₁₂ = μγ, σ₁₁ = μγ², σ₂₂ = 0; plane
    stretch a: σ₂₂ = λ ln a / a), written in B, not the FEM's P = μ (F − F⁻ᵀ) + λ ln J F⁻ᵀ, to 1e-12.
    μ and λ swapped fails (c) for all three (their σ differ by order μ)."""
    t = sim.tissue
    nu = sim.scene.poisson_ratio
    F = AFFINE_GRADIENTS[name]
    X = t.nodes
    u_exact = np.zeros(t.basis.N)
    u_exact[t.node_dofs] = X @ (F - np.eye(2)).T
    boundary = t.node_dofs[t.mesh.boundary_nodes()].ravel()
    free = np.setdiff1d(np.arange(t.basis.N), boundary)

    r = t.residual_vector(u_exact, 1.0, nu)
    assert np.abs(r[free]).max() <= 1e-12 * np.abs(r[boundary]).max()

    u = np.zeros(t.basis.N)
    for _ in range(20):
        du = np.zeros(t.basis.N)
        du[boundary] = u_exact[boundary] - u[boundary]
        K, r = t.tangent_matrix(u, 1.0, nu), t.residual_vector(u, 1.0, nu)
        u = u + skfem.solve(*skfem.condense(K, -r, x=du, D=boundary))
        if np.abs(u - u_exact).max() <= 1e-13 * np.abs(u_exact).max():
            break
    assert np.abs(u - u_exact).max() <= 1e-10 * np.abs(u_exact).max()

    E = sim.scene.youngs_modulus
    mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
    J = np.linalg.det(F)
    cauchy = mu / J * (F @ F.T - np.eye(2)) + lam * np.log(J) / J * np.eye(2)
    if name == "simple shear":
        gamma = F[0, 1]
        assert cauchy == pytest.approx(
            np.array([[mu * gamma**2, mu * gamma], [mu * gamma, 0.0]]), abs=1e-12 * E
        )
    if name == "stretch":
        assert cauchy[1, 1] == pytest.approx(lam * np.log(F[0, 0]) / F[0, 0], rel=1e-12)
    P = t.kinematics(u_exact, 1.0, nu)["P"]  # (2, 2, n_tri, n_qp)
    sigma = np.einsum("abeq,cb->aceq", P, F) / J
    assert np.abs(sigma - cauchy[:, :, None, None]).max() <= 1e-12 * np.abs(cauchy).max()


# --- Newton ------------------------------------------------------------------------------------------


def test_newton_converges_to_the_stated_residual(sim: ManipulationSimulator) -> None:
    y = sim.step(sim.initial_state(), [-3.0, 4.0], _nominal(sim))
    ratio, nu = y.material
    r = sim.tissue.residual_vector(np.array(y.displacement), ratio, nu)
    worst = np.abs(r[sim.tissue.free]).max()
    sc = sim.scene  # the tolerance the scene states: the nodal force of a strain of newton_tolerance
    assert worst <= sc.newton_tolerance * sc.youngs_modulus * sc.element_size
    # The patch sits exactly where the gripper put it, the held edge exactly at rest.
    nodal = sim.tissue.nodal(np.array(y.displacement))
    assert np.array_equal(
        nodal[sim.tissue.gripper_nodes], np.broadcast_to(y.gripper, (sim.tissue.gripper_nodes.size, 2))
    )
    assert np.array_equal(y.displacement[sim.tissue.fixed_dofs], np.zeros(sim.tissue.fixed_dofs.size))


def test_a_step_too_large_raises_the_convergence_error() -> None:
    """Dragging the patch past the held edge would invert elements: no equilibrium to find."""
    sim = ManipulationSimulator(
        ManipulationScene.default().with_changes(control_max=200.0, max_load_bisections=2)
    )
    with pytest.raises(ConvergenceError, match="Newton did not reach"):
        sim.step(sim.initial_state(), [-100.0, 0.0], _nominal(sim))
    assert issubclass(ConvergenceError, ValueError)


def test_load_bisection_rescues_a_step_newton_alone_cannot_take() -> None:
    """With 3 Newton iterations per load step, 12 mm in one go fails but halving the increment gets
    there, to the equilibrium that 12 small steps reach (path-independent, to the Newton tolerance:
    a residual of 1e-10 E h moves nodes by ~1e-10 of the slice, well below 1e-6 mm)."""
    scene = ManipulationScene.default().with_changes(
        control_max=20.0, max_newton_iterations=3, workspace_low=(0.0, 0.0), workspace_high=(100.0, 100.0)
    )
    sim = ManipulationSimulator(scene)
    s = _nominal(sim)
    u = np.array([-8.0, 9.0])
    with pytest.raises(ConvergenceError):
        ManipulationSimulator(scene.with_changes(max_load_bisections=1)).tissue.equilibrium(
            np.zeros(sim.tissue.basis.N), np.zeros(2), u, s[0], s[1]
        )
    one = sim.step(sim.initial_state(), u, s)
    many = sim.rollout(sim.initial_state(), np.tile(u / 12, (12, 1)), s)[-1]
    assert np.abs(one.displacement - many.displacement).max() < 1e-6


def test_controls_are_clamped_to_the_bounds(sim: ManipulationSimulator) -> None:
    s = _nominal(sim)
    m = sim.scene.control_max
    assert sim.step(sim.initial_state(), [10 * m, -10 * m], s) == sim.step(sim.initial_state(), [m, -m], s)


def test_actuation_error_and_slip_move_the_patch(sim: ManipulationSimulator) -> None:
    s = _nominal(sim)
    s[2:] = [0.5, -0.25, 0.2]
    y = sim.step(sim.initial_state(), [2.0, 3.0], s)
    assert np.allclose(y.gripper, 0.8 * np.array([2.0, 3.0]) + [0.5, -0.25], rtol=0, atol=1e-15)


# --- states ------------------------------------------------------------------------------------------


def test_states_restore_exactly(sim: ManipulationSimulator) -> None:
    s = _nominal(sim)
    y = sim.step(sim.step(sim.initial_state(), [-2.0, 3.0], s), [1.0, 2.0], s)
    back = pickle.loads(pickle.dumps(y))
    assert back == y and back.stage == 2
    assert not back.displacement.flags.writeable
    assert sim.step(back, [-1.0, 1.0], s) == sim.step(y, [-1.0, 1.0], s)
    # The simulator pickles as its scene and steps identically after.
    other = pickle.loads(pickle.dumps(sim))
    assert other.step(back, [-1.0, 1.0], s) == sim.step(y, [-1.0, 1.0], s)


def test_with_reduced_is_consistent_with_reduced(sim: ManipulationSimulator) -> None:
    s = _nominal(sim)
    y = sim.step(sim.initial_state(), [-2.0, 3.0], s)
    x = sim.reduced(y)
    rng = np.random.default_rng(3)
    for perturb_gripper in (False, True):
        dx = rng.normal(scale=0.3, size=x.size)
        if not perturb_gripper:
            dx[-2:] = 0.0
        z = sim.with_reduced(y, x + dx)
        assert np.allclose(sim.reduced(z), x + dx, rtol=0, atol=1e-12 * np.abs(x).max())
    assert sim.with_reduced(y, x).displacement is not None
    with pytest.raises(ValueError, match="x: lesion world position"):
        sim.with_reduced(y, np.concatenate([[-50.0, 10.0], x[2:]]))


def test_unchanged_reduced_state_changes_nothing(sim: ManipulationSimulator) -> None:
    y = sim.step(sim.initial_state(), [-2.0, 3.0], _nominal(sim))
    z = sim.with_reduced(y, sim.reduced(y))
    assert np.array_equal(z.displacement, y.displacement)
    assert np.allclose(z.lesion, y.lesion, rtol=0, atol=1e-12)


# --- the System contract -------------------------------------------------------------------------------


def test_it_is_a_system(sim: ManipulationSimulator) -> None:
    assert isinstance(sim, System)
    n = len(sim.state_names)
    assert sim.reduced(sim.initial_state()).shape == (n,)
    assert sim.observe(sim.initial_state(), "image").shape == (n - 2,)
    assert sim.parameter_model.names == PARAMETER_NAMES
    assert sim.noise.P0.shape == (n, n)


def test_the_contract_check_passes(sim: ManipulationSimulator) -> None:
    check_system(sim)


def test_outcome_goal_mass_and_constraints_agree(sim: ManipulationSimulator) -> None:
    """The estimator's geometry says what outcome says: at zero deviation and zero covariance the goal
    mass is 1 exactly when the state is reached, and the rows hold exactly when nothing collided
    or exited."""
    s = _nominal(sim)
    n = len(sim.state_names)
    zero, cov0 = np.zeros(n), np.zeros((n, n))
    for plan in ([[-2.0, 4.0], [-1.0, 3.3]], [[0.0, 4.0], [0.0, 3.3]], [[4.0, -4.0]]):
        ys = sim.rollout(sim.initial_state(), plan, s)
        xs = np.array([sim.reduced(y) for y in ys])
        rows = sim.stage_constraints(xs)
        for t, y in enumerate(ys):
            a, b = rows(t, zero, cov0)
            o = sim.outcome(y)
            assert bool(np.all(a @ zero <= b)) == (not o.collided and not o.exited)
        assert sim.goal_mass(xs[-1])(zero, cov0) == float(sim.outcome(ys[-1]).reached)
    # A landmark pushed across its nominal side's edge violates its row.
    a, b = rows(0, zero, cov0)
    dev = np.zeros(n)
    offset = sim.scene.line_offsets(xs[0][2:4][None])[0]
    dev[2:4] = -(offset - np.sign(offset) * 0.5 * sim.scene.corridor_half_width) * sim.scene.needle_normal
    assert a[0] @ dev > b[0]
    assert sim.outcome(sim.with_reduced(ys[0], xs[0] + dev)).collided


def test_proposals_keep_the_finite_difference_margin_from_the_bounds(sim: ManipulationSimulator) -> None:
    """A control at a bound would clamp one side of B's central difference and halve it."""
    lo, hi = sim.control_bounds()
    far = sim.reduced(sim.initial_state()) + 100.0  # the aimed control saturates
    u = sim.propose(sim.initial_state(), far, np.random.default_rng(0), 64)
    margin = 2.0 * sim.fd_steps.u
    assert np.all(u >= lo + margin) and np.all(u <= hi - margin)
    assert np.allclose(u[0], hi - margin)


def test_goal_mass_is_the_normal_mass_of_the_band(sim: ManipulationSimulator) -> None:
    from scipy.stats import norm

    n = len(sim.state_names)
    x = sim.reduced(sim.initial_state())
    d0 = sim.scene.line_offsets(x[:2][None])[0]
    mean = np.zeros(n)
    mean[:2] = -d0 * sim.scene.needle_normal  # onto the line
    cov = np.diag(np.full(n, 0.7**2))
    tol = sim.scene.goal_tolerance
    assert sim.goal_mass(x)(mean, cov) == pytest.approx(norm.cdf(tol / 0.7) - norm.cdf(-tol / 0.7), rel=1e-12)


# --- the scene -----------------------------------------------------------------------------------------


def test_the_scene_round_trips_through_toml(tmp_path: Path) -> None:
    scene = ManipulationScene.default().with_changes(
        lesion_stiffness_ratio=2.5, landmarks=((10.0, 10.0), (12.0, 11.0))
    )
    path = tmp_path / "m.toml"
    scene.write_toml(path)
    assert ManipulationScene.from_toml(path) == scene
    assert path.read_text().startswith('kind = "manipulation"')
    with pytest.raises(ValueError, match="kind"):
        ManipulationScene.from_dict({**scene.to_dict(), "kind": "needle"})


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"width": -1.0}, "width"),
        ({"poisson_ratio": 0.5}, "poisson_ratio"),
        ({"sigma_poisson_ratio": 0.05}, "sigma_poisson_ratio"),
        ({"lesion": (2.0, 25.0)}, "lesion"),
        ({"landmarks": ((30.0, 33.0),)}, "landmarks"),
        ({"landmarks": ((30.0,),)}, "landmarks"),
        ({"needle_direction": (0.0, 0.0)}, "needle_direction"),
        ({"gripper_patch": (60.0, 44.0)}, "gripper_patch"),
        ({"workspace_high": (50.0, 60.0)}, "workspace_low"),
        ({"sigma_slip": -0.1}, "sigma_slip"),
        ({"max_newton_iterations": 0}, "max_newton_iterations"),
        ({"goal_tolerance": float("nan")}, "goal_tolerance"),
        ({"element_size": 40.0}, "element_size"),
    ],
)
def test_bad_scene_input_names_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"^{field}:"):
        ManipulationScene.default().with_changes(**changes)


def test_a_name_with_quotes_and_backslashes_round_trips_through_toml(tmp_path: Path) -> None:
    """The name is written as an escaped TOML string (it was written raw, which broke the file)."""
    scene = ManipulationScene.default().with_changes(name='a "quoted" \\ name\tand a tab')
    path = tmp_path / "m.toml"
    scene.write_toml(path)
    back = ManipulationScene.from_toml(path)
    assert back.name == scene.name and back == scene
    assert back.fingerprint() == scene.fingerprint()


def test_unknown_toml_keys_are_named() -> None:
    with pytest.raises(ValueError, match=r"^lesion\.stiffness: unknown key"):
        ManipulationScene.from_dict({"lesion": {"stiffness": 2.0}})


def test_bad_step_input_names_the_argument(sim: ManipulationSimulator) -> None:
    y, s = sim.initial_state(), _nominal(sim)
    with pytest.raises(ValueError, match="^u:"):
        sim.step(y, [np.nan, 0.0], s)
    with pytest.raises(ValueError, match="^s:"):
        sim.step(y, [0.0, 0.0], s[:3])
    bad = s.copy()
    bad[1] = 0.5
    with pytest.raises(ValueError, match="^s: poisson_ratio"):
        sim.step(y, [0.0, 0.0], bad)
    with pytest.raises(ValueError, match="^y:"):
        sim.step("state", [0.0, 0.0], s)


def test_the_core_install_does_not_import_scikit_fem() -> None:
    code = "import sys, needle_py, needle_py.systems.manipulation; print('skfem' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": PACKAGE_PARENT}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd="/", check=True
    )
    assert out.stdout.strip() == "False"


def test_the_state_is_read_only(sim: ManipulationSimulator) -> None:
    y = sim.initial_state()
    assert isinstance(y, ManipulationState)
    with pytest.raises(ValueError):
        y.displacement[0] = 1.0


def test_the_figure_is_written_and_reads_back(sim: ManipulationSimulator, tmp_path: Path) -> None:
    from matplotlib.image import imread

    from needle_py.output import plots

    ys = sim.rollout(sim.initial_state(), [[-2.0, 4.0], [-1.0, 3.3]], _nominal(sim))
    path = plots.save_manipulation_figure(tmp_path / "m.png", sim, ys[-1], path_states=ys)
    assert imread(path).shape[2] in (3, 4)
    with pytest.raises(ValueError, match="^y:"):
        plots.save_manipulation_figure(tmp_path / "bad.png", sim, "state")
    assert not (tmp_path / "bad.png").exists()


# --- through the generic pipeline ----------------------------------------------------------------------


def test_the_generic_pipeline_estimates_a_plan_as_its_monte_carlo_says(sim: ManipulationSimulator) -> None:
    """plan → linearise → LQG → estimate → Monte Carlo on the manipulation system, one two-stage plan.
    The claim (docs/systems.md) is a truncated estimate within 1.38 points of 1,000 runs on average
    over 8 candidates, largest error 4.0: the test allows the issue's 3 points per plan plus
    Z_TEST standard errors of 240 runs (stats.assert_rate_agrees; se ≈ 2.3 points at 85%).
    Detectable with 90% power (stats.detectable_rate_difference, printed): an estimate about 13.5
    points off, ten times the claimed MAE. At the claim's precision this needs the 8 x 1,000 runs of
    docs/systems.md's table (its "Reproduce" recipe, about 6 min with 2 workers), beyond CI time:
    a step is ~11 ms and a run two stages of Newton solves, so even 1,000 runs of this one plan
    (detectable 8.2 points) would add ~30 s. The runs are identical at 1 and 2 process workers."""
    from concurrent.futures import ProcessPoolExecutor

    from needle_py.estimation.constraints import plan_success_probability
    from needle_py.estimation.controller import design_controller
    from needle_py.estimation.linearization import linearize
    from needle_py.planning.planner import Plan
    from needle_py.validation.montecarlo import monte_carlo
    from stats import assert_rate_agrees, detectable_rate_difference, rate_se

    plan = Plan.from_controls(sim, [[-2.0, 4.0], [-1.0, 3.3]])
    pc = design_controller(linearize(sim, plan, sensor="image"), sim, "persistent")
    estimate = plan_success_probability(pc, sim).probability
    n, allowance = 240, 0.03
    mc = monte_carlo(sim, plan, pc, n, seed=3, chunk=60)
    print(
        f"\nmanipulation plan: truncated estimate {100 * estimate:.1f} %, Monte Carlo {100 * mc.success_rate:.1f} % "
        f"of {n} (se {100 * rate_se(mc.success_rate, n):.1f} points; detectable with 90% power "
        f"{100 * detectable_rate_difference(mc.success_rate, n, allowance):.1f} points)"
    )
    assert_rate_agrees(estimate, int(np.sum(mc.success)), n, allowance, what="manipulation estimate")
    with ProcessPoolExecutor(2) as pool:
        two = monte_carlo(sim, plan, pc, 8, seed=3, chunk=4, executor=pool)
    one = monte_carlo(sim, plan, pc, 8, seed=3, chunk=8)
    assert np.array_equal(one.success, two.success)
    assert np.array_equal(one.final_deviation, two.final_deviation)
    assert np.array_equal(one.success, mc.success[:8])
