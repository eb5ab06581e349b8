"""The Rust step agrees with an independent numpy/scipy implementation of model §4 (tests/reference_step.py).

Both run the same S-shaped insertion (c = +1 for 10 stages, then −0.6; δ = 2 mm) on the same mesh; every
stage is compared. The two share only the mesh and the scene, so agreement to round-off checks the Rust
assembly, factorisation, point location, kernel quadrature, averaged deformation gradient, friction
quadrature, arc and shaft world length at once.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from needle_py import Scene, Simulator
from reference_step import ReferenceSimulator, ReferenceState, arc, dunavant5, kernel_rule

#: The S-shaped control sequence: 25 stages of δ = 2 mm, curving left then right.
CONTROLS = np.array([[2.0, 1.0]] * 10 + [[2.0, -0.6]] * 15)

U_REL_TOL = 1e-8  # max |ΔU| / max |U|
SHAFT_TOL = 1e-9  # mm
ANGLE_TOL = 1e-10  # rad (1e-9 mm of cut at κ ≈ 0.02/mm is 2e-11 rad; soft cases amplify round-off)
LENGTH_TOL = 1e-12  # mm


def run_both(sim: Simulator, ref: ReferenceSimulator, s=None):
    """Rust and reference states after each stage (start state first), parameters (6,) or (T, 6)."""
    rust = sim.rollout(sim.initial_state(), CONTROLS, s)
    per_stage = np.broadcast_to(
        sim.parameters(None) if s is None else np.asarray(s, float), (len(CONTROLS), 6)
    )
    mine = [ref.initial()]
    for u, si in zip(CONTROLS, per_stage, strict=True):
        mine.append(ref.step(mine[-1], u, si))
    return rust, mine


@pytest.fixture(scope="module")
def deformable():
    sim = Simulator(Scene.default())
    ref = ReferenceSimulator(sim)
    return sim, ref, *run_both(sim, ref)


@pytest.fixture(scope="module")
def rigid():
    sim = Simulator(Scene.default(), rigid=True)
    ref = ReferenceSimulator(sim)
    return sim, ref, *run_both(sim, ref)


def assert_states_agree(sim, ref, rust, mine):
    assert len(rust) == len(mine) == len(CONTROLS) + 1
    for t, (a, b) in enumerate(zip(rust, mine, strict=True)):
        u_rust = a.displacements.ravel()
        scale = np.abs(u_rust).max()
        err = np.abs(u_rust - b.U).max()
        assert err <= U_REL_TOL * scale, f"stage {t}: max |ΔU| = {err:.3e}, max |U| = {scale:.3e}"
        np.testing.assert_allclose(
            a.shaft_material(), b.shaft, rtol=0, atol=SHAFT_TOL, err_msg=f"stage {t}: shaft"
        )
        assert abs(a.heading - b.heading) <= ANGLE_TOL, f"stage {t}: heading"
        assert abs(a.inserted_length - b.L) <= LENGTH_TOL, f"stage {t}: L"
        assert abs(sim.needle_world_length(a) - ref.world_length(b)) <= SHAFT_TOL, f"stage {t}: world length"
        # World quantities inherit the error of U.
        np.testing.assert_allclose(
            a.tip_pose,
            ref.tip_pose(b),
            rtol=0,
            atol=SHAFT_TOL + U_REL_TOL * scale,
            err_msg=f"stage {t}: tip pose",
        )
        if hasattr(a, "cut_lengths"):
            np.testing.assert_allclose(
                a.cut_lengths(), b.cuts, rtol=0, atol=SHAFT_TOL, err_msg=f"stage {t}: cuts"
            )


def test_the_meshes_are_the_same_problem(deformable):
    sim, ref, rust, _ = deformable
    assert ref.free_dofs.size == 2 * (len(sim.nodes) - len(sim.fixed_nodes))
    # The default scene holds the far edge x = 100.
    assert np.allclose(sim.nodes[sim.fixed_nodes, 0], 100.0)
    # The comparison is not trivial: the tissue moves by millimetres and the needle bends both ways.
    assert np.abs(rust[-1].displacements).max() > 1.0
    headings = [y.heading for y in rust]
    assert max(headings) > 0.1 and headings[-1] < max(headings) - 0.1


def test_deformable_step_agrees_with_the_reference(deformable):
    assert_states_agree(*deformable)


def test_rigid_step_agrees_with_the_reference(rigid):
    sim, ref, rust, mine = rigid
    assert_states_agree(sim, ref, rust, mine)
    assert all(np.all(y.displacements == 0.0) for y in rust)
    # Rigid tissue: every cut is the commanded δ, the needle world length is L.
    np.testing.assert_allclose(mine[-1].cuts, 2.0, rtol=0, atol=1e-12)


def test_off_nominal_parameters_agree_including_where_the_explicit_cut_stalls():
    """Per-stage actuation errors, another ν (a second factorisation), and soft tissue (E = 0.01) where the
    dragged tissue takes up whole insertions under the explicit cut (cuts floored at 0): the implicit cut
    still cuts every stage there."""
    sim = Simulator(Scene.default())
    ref = ReferenceSimulator(sim)
    explicit = ReferenceSimulator(sim, implicit_cut=False)
    rng = np.random.default_rng(7)
    for e_mod in (0.03, 0.01):
        s = np.tile([e_mod, 0.42, 0.0025, 0.06, 0.0, 0.0], (len(CONTROLS), 1))
        s[:, 4] = rng.normal(0.0, 0.05, len(CONTROLS))
        s[:, 5] = rng.normal(0.0, 0.002, len(CONTROLS))
        rust, mine = run_both(sim, ref, s)
        assert_states_agree(sim, ref, rust, mine)
        if e_mod == 0.01:
            stalled = explicit.rollout(explicit.initial(), CONTROLS, s[0])
            assert np.min(stalled[-1].cuts) == 0.0, "the explicit cut should stall at least once here"
            assert np.min(mine[-1].cuts) > 0.25 * CONTROLS[0, 0]


def test_rust_shaft_after_each_stage_is_as_long_as_the_insertion(deformable):
    """Step 2's inextensibility, checked on the Rust states alone: the shaft after the stage, measured
    under U_{t+1} by the reference's world length, is L_{t+1} long up to the secant's error, at most a
    tenth of what the explicit cut leaves (one stage's increment: 0.52 mm here; the implicit cut 0.04)."""
    sim, ref, rust, _ = deformable
    if not hasattr(rust[1], "cut_lengths"):
        pytest.skip("this build does not expose State.cut_lengths")
    explicit = ReferenceSimulator(sim, implicit_cut=False)
    drift = max(
        abs(explicit.world_length(y) - y.L) for y in explicit.rollout(explicit.initial(), CONTROLS)[1:]
    )
    worst = 0.0
    for y in rust[1:]:
        shaft = y.shaft_material()
        el, w = ref.locate(shaft)
        cuts = y.cut_lengths()
        assert cuts[-1] > 0 and np.all(el >= 0)
        after = ReferenceState(
            U=y.displacements.ravel(),
            shaft=shaft,
            elements=el,
            weights=w,
            cuts=cuts,
            heading=y.heading,
            L=y.inserted_length,
        )
        worst = max(worst, abs(ref.world_length(after) - y.inserted_length))
    print(f"|world length - L| after a stage: implicit {worst:.3f} mm, explicit {drift:.3f} mm")
    assert worst <= 0.1 * drift


# --- the reference's own ingredients, against analytic values ------------------------------------------


def test_kernel_rule_integrates_quintics_exactly():
    # ∫_T λ1^a λ2^b λ3^c dA / |T| = 2 a! b! c! / (a+b+c+2)!
    from math import factorial

    for rule in (dunavant5(), kernel_rule()):
        lam, w = rule
        assert abs(w.sum() - 1.0) < 1e-14
        for a, b, c in [(5, 0, 0), (2, 2, 1), (3, 1, 1), (1, 1, 0), (4, 0, 1)]:
            exact = 2 * factorial(a) * factorial(b) * factorial(c) / factorial(a + b + c + 2)
            got = np.sum(w * lam[:, 0] ** a * lam[:, 1] ** b * lam[:, 2] ** c)
            assert abs(got - exact) < 1e-14
    assert len(kernel_rule()[1]) == 28


def test_arc_lies_on_its_circle_and_has_a_straight_limit():
    p, th = arc(np.array([1.0, 2.0]), 0.3, 1 / 60, 20.0)
    centre = np.array([1.0 - 60 * np.sin(0.3), 2.0 + 60 * np.cos(0.3)])
    assert abs(np.hypot(*(p - centre)) - 60.0) < 1e-12
    assert abs(th - (0.3 + 20 / 60)) < 1e-15
    q, _ = arc(np.zeros(2), 0.7, 0.0, 5.0)
    np.testing.assert_allclose(q, 5.0 * np.array([np.cos(0.7), np.sin(0.7)]), atol=1e-14)


def test_reference_stiffness_has_the_rigid_modes_in_its_kernel(deformable):
    _, ref, _, _ = deformable
    k = ref.stiffness(0.45)
    x, y = ref.nodes[:, 0], ref.nodes[:, 1]
    for mode in (np.c_[np.ones_like(x), 0 * x], np.c_[0 * x, np.ones_like(x)], np.c_[-y, x]):
        assert np.abs(k @ mode.ravel()).max() < 1e-10 * abs(k).max() * np.abs(mode).max()
    assert abs(k - k.T).max() < 1e-14 * abs(k).max()
