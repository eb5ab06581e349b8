"""The coupled simulator (model §4) against analytic kinematics, its own invariants, mesh
refinement and finite differences; bad input gives ValueError."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from needle_py import Scene, Simulator
from needle_py.tissue.fem import mesh_polygon
from needle_py.tissue.simulator import PARAMETER_NAMES

# A curved insertion of the default scene that passes below the vessel and reaches the target
# (found by the kinematic search of tests/test_scene.py).
CURVED = np.c_[np.full(34, 2.0), np.r_[[-1.0] * 8, [0.0] * 4, [1.0] * 22]]
STRAIGHT = np.tile([2.0, 0.0], (34, 1))


@pytest.fixture(scope="module")
def rigid(scene: Scene) -> Simulator:
    return Simulator(scene, rigid=True)


def final_tip(sim: Simulator, controls: np.ndarray, s: np.ndarray | None = None) -> np.ndarray:
    return sim.reduced(sim.rollout(sim.initial_state(), controls, s)[-1])


def test_rigid_tip_follows_the_analytic_arc(rigid: Simulator, scene: Scene) -> None:
    """In rigid tissue the tip moves on circles of radius 1/(c κ_max): checked in closed form."""
    kappa_max = scene.needle.max_curvature
    p, theta = np.array(scene.needle.entry, float), scene.needle.heading
    for y, (delta, c) in zip(rigid.rollout(rigid.initial_state(), CURVED)[1:], CURVED, strict=True):
        k = c * kappa_max
        if k == 0:
            p = p + delta * np.array([np.cos(theta), np.sin(theta)])
        else:
            # Rotate p by the turned angle k δ about the centre of curvature, 1/k to the left.
            centre = p + np.array([-np.sin(theta), np.cos(theta)]) / k
            ang = k * delta
            rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
            p = centre + rot @ (p - centre)
        theta += k * delta
        np.testing.assert_allclose(y.tip_material, p, atol=1e-9)
        assert y.heading == pytest.approx(theta, abs=1e-12)
        np.testing.assert_allclose(y.tip_pose, [*p, theta], atol=1e-9)  # world = material
        assert np.all(y.displacements == 0)


def test_restored_state_steps_bit_identically(sim: Simulator) -> None:
    """A pickled and restored state continues exactly as the original."""
    states = sim.rollout(sim.initial_state(), CURVED[:12])
    restored = pickle.loads(pickle.dumps(states[-1]))
    assert restored == states[-1]
    np.testing.assert_array_equal(restored.displacements, states[-1].displacements)
    np.testing.assert_array_equal(restored.tip_pose, states[-1].tip_pose)
    a = sim.rollout(restored, CURVED[12:])
    b = sim.rollout(states[-1], CURVED[12:])
    np.testing.assert_array_equal(a[-1].displacements, b[-1].displacements)
    np.testing.assert_array_equal(sim.reduced(a[-1]), sim.reduced(b[-1]))
    # And a rollout equals the same steps taken one at a time.
    y = sim.initial_state()
    for u in CURVED[:12]:
        y = sim.step(y, u)
    assert y == states[-1]


def test_needle_is_inextensible(sim: Simulator) -> None:
    """After each step the shaft's world length is L up to the implicit cut's secant error, measured
    from the world points, independently of the simulator's own length routine."""
    states = sim.rollout(sim.initial_state(), CURVED)
    worst = 0.0
    for y in states[1:]:
        after = _world_length(sim, y, under=y)
        assert after == pytest.approx(sim.needle_world_length(y), abs=1e-9)
        worst = max(worst, abs(after - y.inserted_length))
    # The explicit cut (model §4 step 2: the shaft is L long under the field *before* the stage's own
    # increment) leaves that increment, 0.52 mm at stage 2 near the free surface (the first release's
    # figure); the secant through the probed increment takes it back to a tenth of that or less.
    assert worst <= 0.052
    print(f"largest |world length - L| over the insertion: {worst:.3f} mm")


def _world_length(sim: Simulator, y, under) -> float:
    """Σ cut arc length × chord stretch of y's shaft, with the displacements of state ``under``."""
    shaft = y.shaft_material()
    world = sim.world_points(under, shaft)
    chord_m = np.hypot(*np.diff(shaft, axis=0).T)
    chord_w = np.hypot(*np.diff(world, axis=0).T)
    return float(np.sum(y.cut_lengths() * chord_w / chord_m))


def mirrored_mesh(half: np.ndarray, axis_y: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """A mesh of ``half`` (a polygon above y = axis_y) and its mirror image, sharing the axis nodes."""
    nodes, tris = mesh_polygon(half, h)
    on_axis = np.abs(nodes[:, 1] - axis_y) < 1e-9
    off = np.flatnonzero(~on_axis)
    image = np.arange(len(nodes))
    image[off] = len(nodes) + np.arange(len(off))
    all_nodes = np.vstack([nodes, nodes[off] * [1, -1] + [0, 2 * axis_y]])
    return all_nodes, np.vstack([tris, image[tris][:, [0, 2, 1]]])


def test_straight_insertion_of_a_symmetric_scene_deforms_symmetrically(scene: Scene) -> None:
    """Tissue, mesh and insertion mirror-symmetric about y = 40, no obstacles: the displacement
    field is mirror-symmetric and the tip stays on the axis, to round-off."""
    nodes, tris = mirrored_mesh(np.array([[0, 40], [100, 40], [100, 80], [0, 80.0]]), 40.0, 2.0)
    symmetric = scene.with_changes(obstacles=(), target={"center": [80.0, 40.0], "radius": 2.0})
    sim = Simulator(symmetric, mesh=(nodes, tris))
    y = sim.rollout(sim.initial_state(), STRAIGHT)[-1]
    u = y.displacements
    mirror_of = {tuple(np.round(p, 9)): i for i, p in enumerate(nodes)}  # pair nodes with images
    image = np.array([mirror_of[tuple(np.round([p[0], 80.0 - p[1]], 9))] for p in nodes])
    scale = np.abs(u).max()
    asym = max(np.abs(u[image, 0] - u[:, 0]).max(), np.abs(u[image, 1] + u[:, 1]).max()) / scale
    print(f"mirror asymmetry {asym:.1e} of max |U| = {scale:.2f} mm; tip at y = {y.tip_pose[1]:.2e} + 40")
    assert asym < 1e-9
    assert abs(y.tip_pose[1] - 40.0) < 1e-9 and abs(y.tip_pose[2]) < 1e-9


def test_on_an_unstructured_mesh_the_asymmetry_is_the_meshes(scene: Scene) -> None:
    """The mesher's own (unsymmetric) mesh breaks the symmetry only by a mesh-sized amount, smaller on
    a mesh four times finer: the tissue is a cantilever fixed at its far edge, so tiny lateral load
    components move it sideways almost rigidly. Measured at h = 2, 1, 0.7, 0.5 mm: 1.6%, 12.0%, 6.5%,
    1.3% (the explicit cut gave 11.7%, 2.0%, 2.4%, 2.3%): erratic between neighbouring sizes, a few
    percent on the finest."""
    symmetric = scene.with_changes(obstacles=(), target={"center": [80.0, 40.0], "radius": 2.0})
    probes = np.array([[x, 40.0 + d] for x in (20.0, 40.0, 60.0, 75.0) for d in (3.0, 8.0, 15.0)])
    mirror = probes * [1, -1] + [0, 80]
    asym = []
    for h in (2.0, 0.5):
        sim = Simulator(symmetric.with_changes(tissue={"element_size": h}))
        y = sim.rollout(sim.initial_state(), STRAIGHT)[-1]
        up, down = sim.world_points(y, probes) - probes, sim.world_points(y, mirror) - mirror
        asym.append(np.abs(up - down * [1, -1]).max() / np.abs(up).max())
    print(f"mirror asymmetry at h = 2, 0.5 mm: {asym[0]:.1%}, {asym[1]:.1%}")
    assert asym[1] < asym[0] and asym[1] < 0.05


def test_deformation_moves_the_target_as_the_readme_says(sim: Simulator) -> None:
    """At nominal parameters a straight insertion as deep as the target drags it 2.19 mm: the figure
    the README prints for `needle-plan simulate` (deterministic, so to its printed precision)."""
    moved = sim.target_displacement(sim.rollout(sim.initial_state(), STRAIGHT)[-1])
    print(f"target moved {moved:.2f} mm on a straight {STRAIGHT[:, 0].sum():.0f} mm insertion")
    assert f"{moved:.2f}" == "2.19"


def test_mesh_converges_at_an_observed_order_and_default_mesh_size_is_in_range(
    scene: Scene, sim: Simulator
) -> None:
    """The target's displacement after a straight insertion at element sizes 4, 2 (default) and 1 mm:
    the successive changes shrink at an observed order p = log2(|d4 − d2| / |d2 − d1|) of at least 1
    (P1 elements converge at order 2 in the displacement for smooth loads; the 2 mm cutting kernel
    is resolved from h = 2 on), and the Richardson estimate of the default mesh's error,
    |d2 − d1| / (2^p − 1), is below 5% of the displacement. The README states the one-halving
    change (3,839 → 14,891 nodes). The default mesh has 1,500–5,000 nodes (and the scene's estimate
    of it is close)."""
    n = len(sim.nodes)
    assert 1_500 <= n <= 5_000
    assert abs(scene.tissue.estimated_node_count - n) < 0.15 * n
    c = np.array([scene.target.centroid])
    d, nodes = {}, {}
    for h in (4.0, 2.0, 1.0):
        level = (
            sim
            if h == scene.tissue.element_size
            else Simulator(scene.with_changes(tissue={"element_size": h}))
        )
        y = level.rollout(level.initial_state(), STRAIGHT)[-1]
        d[h], nodes[h] = level.world_points(y, c)[0] - c[0], len(level.nodes)
    e_coarse, e_fine = np.hypot(*(d[4.0] - d[2.0])), np.hypot(*(d[2.0] - d[1.0]))
    order = np.log2(e_coarse / e_fine)
    richardson = e_fine / (2**order - 1) / np.hypot(*d[1.0])
    change = e_fine / np.hypot(*d[1.0])
    print(
        f"nodes {nodes}: target displacement {np.round(np.hypot(*d[4.0]), 3)}, {np.round(np.hypot(*d[2.0]), 3)}, "
        f"{np.round(np.hypot(*d[1.0]), 3)} mm; changes {e_coarse:.3f}, {e_fine:.3f} mm; observed order {order:.2f}; "
        f"one-halving change {change:.1%}, Richardson error of h = 2 {richardson:.1%}"
    )
    assert order >= 1.0
    assert richardson < 0.05


@pytest.mark.parametrize("name", ["youngs_modulus", "poisson_ratio", "friction", "cutting_force"])
def test_final_state_is_smooth_in_the_parameters(sim: Simulator, name: str) -> None:
    """Central differences of the final tip w.r.t. each persistent parameter agree across three
    step sizes a decade apart (relative steps 1e-2, 1e-3, 1e-4)."""
    i = PARAMETER_NAMES.index(name)
    nominal = sim.nominal_parameters
    derivs = []
    for eps in (1e-2, 1e-3, 1e-4):
        h = eps * (nominal[i] if name != "poisson_ratio" else 0.05)
        up, down = nominal.copy(), nominal.copy()
        up[i] += h
        down[i] -= h
        derivs.append((final_tip(sim, CURVED, up)[:3] - final_tip(sim, CURVED, down)[:3]) / (2 * h))
    derivs = np.array(derivs)
    print(name, derivs)
    scale = np.abs(derivs[-1]).max()
    assert np.abs(derivs[0] - derivs[2]).max() < 1e-2 * scale
    assert np.abs(derivs[1] - derivs[2]).max() < 1e-3 * scale


def test_response_to_one_sigma_is_close_to_linear(sim: Simulator, scene: Scene) -> None:
    """On the curved insertion, the final tip's response to ±1σ of each uncertain parameter is
    within the README's 20% of the central-difference prediction (log space for E, μ_f, F_c,
    model §4; deterministic, so the README's figure is the bound)."""
    u = scene.uncertainty
    spreads = {
        "youngs_modulus": (u.log_sigma_youngs_modulus, True),
        "friction": (u.log_sigma_friction, True),
        "cutting_force": (u.log_sigma_cutting_force, True),
        "insertion_error": (u.sigma_insertion, False),
        "curvature_error": (u.sigma_curvature, False),
    }
    nominal = sim.nominal_parameters
    x0 = final_tip(sim, CURVED)[:2]

    def tip(i: int, z: float, log: bool) -> np.ndarray:
        s = nominal.copy()
        s[i] = s[i] * np.exp(z) if log else s[i] + z
        return final_tip(sim, CURVED, s)[:2]

    worst = 0.0
    for name, (sigma, log) in spreads.items():
        i = PARAMETER_NAMES.index(name)
        h = 1e-3 * sigma
        jac = (tip(i, h, log) - tip(i, -h, log)) / (2 * h)
        for z in (sigma, -sigma):
            response, predicted = tip(i, z, log) - x0, jac * z
            ratio = np.hypot(*(response - predicted)) / np.hypot(*predicted)
            print(
                f"{name:16s} {z:+.3f}: response {np.hypot(*response):.3f} mm, "
                f"off the linear prediction by {ratio:.1%}"
            )
            worst = max(worst, ratio)
    assert worst <= 0.20


def test_clamping_is_reported(sim: Simulator, scene: Scene) -> None:
    y = sim.step(sim.initial_state(), [10.0, 3.0])
    assert y.clamped and y.control == (scene.needle.insertion_max, 1.0)
    y = sim.step(sim.initial_state(), [2.0, 0.5])
    assert not y.clamped and y.control == (2.0, 0.5)
    assert y.inserted_length == pytest.approx(2.0)


def test_flags_are_sticky_and_do_not_stop_the_simulation(sim: Simulator, scene: Scene) -> None:
    """The straight insertion cuts through the vessel, then reaches the target and goes on."""
    states = sim.rollout(sim.initial_state(), np.tile([2.0, 0.0], (60, 1)))
    hit = next(i for i, y in enumerate(states) if y.collided)
    assert all(y.collided for y in states[hit:])
    assert scene.obstacles[states[-1].collision_obstacle].name == "vessel"
    assert states[-1].collision_stage == hit - 1
    assert states[-1].reached  # it passed through the target after the collision
    assert states[-1].exited  # 120 mm leaves the 100 mm slice
    assert states[-1].stage == 60


def test_parameters_by_name_and_nominal(sim: Simulator) -> None:
    base = sim.rollout(sim.initial_state(), CURVED[:8])[-1]
    same = sim.rollout(sim.initial_state(), CURVED[:8], s={"friction": sim.nominal_parameters[2]})[-1]
    assert base == same
    stiffer = sim.rollout(sim.initial_state(), CURVED[:8], s={"youngs_modulus": 0.08})[-1]
    # K is linear in E: doubling E halves the displacements under given loads exactly (a step's
    # loads themselves depend on E through the implicit cut's probe).
    forces = np.zeros((len(sim.nodes), 2))
    forces[np.argmin(np.hypot(*(sim.nodes - [50.0, 40.0]).T))] = [0.05, -0.02]
    one = sim.static_displacements(forces)
    one_stiff = sim.static_displacements(forces, {"youngs_modulus": 0.08})
    assert np.abs(one).max() > 0
    np.testing.assert_allclose(one_stiff, one / 2, rtol=1e-12, atol=1e-15)
    assert stiffer != base


def test_state_size_is_about_16_bytes_per_node(sim: Simulator) -> None:
    y = sim.rollout(sim.initial_state(), CURVED)[-1]
    n, k = len(sim.nodes), len(y.shaft_material())
    print(f"state: {y.nbytes} bytes for {n} nodes and {k} shaft points")
    assert y.nbytes <= 20 * n + 80 * k + 256


BAD_STEPS = {
    "u shape": (lambda sim, y: sim.step(y, [1.0, 2.0, 3.0]), "u: expected shape"),
    "u NaN": (lambda sim, y: sim.step(y, [np.nan, 0.0]), "u: contains NaN"),
    "u strings": (lambda sim, y: sim.step(y, ["a", "b"]), "u: expected real numbers"),
    "s length": (lambda sim, y: sim.step(y, [2.0, 0.0], [1.0, 2.0]), "s: expected shape"),
    "s unknown": (lambda sim, y: sim.step(y, [2.0, 0.0], {"stiffness": 1.0}), "s.stiffness: unknown"),
    "s nu": (lambda sim, y: sim.step(y, [2.0, 0.0], {"poisson_ratio": 0.5}), "s.poisson_ratio"),
    "s E": (lambda sim, y: sim.step(y, [2.0, 0.0], {"youngs_modulus": -1.0}), "s.youngs_modulus"),
    "s NaN": (lambda sim, y: sim.step(y, [2.0, 0.0], {"friction": np.nan}), "s.friction"),
    "controls shape": (lambda sim, y: sim.rollout(y, np.zeros((3, 3))), "controls: expected shape"),
    "controls NaN": (lambda sim, y: sim.rollout(y, [[2.0, 0.0], [np.nan, 0.0]]), "controls: contains NaN"),
    "per-stage s rows": (
        lambda sim, y: sim.rollout(y, np.zeros((3, 2)) + 2, np.ones((2, 6))),
        "s: expected shape",
    ),
    "not a state": (lambda sim, y: sim.step("state", [2.0, 0.0]), "state: expected"),
    "sensor": (lambda sim, y: sim.observe(y, "radar"), "sensor"),
}


@pytest.mark.parametrize("case", BAD_STEPS, ids=BAD_STEPS.keys())
def test_bad_input_is_a_value_error_naming_the_field(sim: Simulator, case: str) -> None:
    call, match = BAD_STEPS[case]
    with pytest.raises(ValueError, match=match):
        call(sim, sim.initial_state())


def test_a_state_from_another_simulator_is_rejected(sim: Simulator, rigid: Simulator) -> None:
    for call in (
        lambda: sim.step(rigid.initial_state(), [2.0, 0.0]),
        lambda: sim.reduced(rigid.initial_state()),
    ):
        with pytest.raises(ValueError, match="different simulator"):
            call()


def test_a_scene_that_is_not_a_scene_is_rejected() -> None:
    with pytest.raises(ValueError, match="scene"):
        Simulator({"tissue": {}})  # type: ignore[arg-type]


def test_observations(sim: Simulator, scene: Scene) -> None:
    y = sim.rollout(sim.initial_state(), CURVED)[-1]
    np.testing.assert_array_equal(sim.observe(y), y.tip_material)
    world = sim.observe(y, "world")
    np.testing.assert_allclose(world[:2], y.tip_pose[:2])
    np.testing.assert_allclose(world[2:], sim.world_points(y, [scene.target.centroid])[0])
    x = sim.reduced(y)
    np.testing.assert_array_equal(x, [*y.tip_material, y.heading, y.inserted_length])


def test_a_tip_starting_just_outside_the_entry_moves_like_one_just_inside(sim) -> None:
    """U is extended continuously outside the tissue: with U = 0 outside, a start 0.01 mm before the
    surface made the first cut's world length include the tissue's whole translation and the tip
    stalled 2.8 mm behind a start 0.01 mm inside (the Monte Carlo's initial pose error does this)."""
    controls = np.c_[np.full(10, 2.8), np.zeros(10)]
    final = {}
    for dx in (-0.01, 0.01):
        states = sim.rollout(sim.with_reduced(sim.initial_state(), [dx, 40.0, 0.0, 0.0]), controls)
        final[dx] = sim.reduced(states[-1])[0]
    print(f"final tip x: start 0.01 mm outside {final[-0.01]:.3f}, 0.01 mm inside {final[0.01]:.3f}")
    assert abs(final[0.01] - final[-0.01]) < 0.05


def test_a_state_from_a_simulator_with_another_target_is_rejected(rigid: Simulator, scene: Scene) -> None:
    """The simulator's fingerprint covers the whole scene: the same tissue with another target (a
    wider disc, or a polygon with the same centroid) makes states that this simulator refuses."""
    c, r = scene.target.centroid, 2.0 * scene.target.radius
    square = np.array([c + [-r, -r], c + [r, -r], c + [r, r], c + [-r, r]])
    for target in (
        {"radius": scene.target.radius + 0.5},
        {"center": None, "radius": None, "polygon": square},
    ):
        other = Simulator(scene.with_changes(target=target), rigid=True)
        assert other.nodes.shape == rigid.nodes.shape
        for call in (
            lambda other=other: rigid.step(other.initial_state(), [2.0, 0.0]),
            lambda other=other: rigid.reduced(other.initial_state()),
        ):
            with pytest.raises(ValueError, match="different simulator"):
                call()


def test_the_core_reads_a_scene_and_its_dict_alike(scene: Scene) -> None:
    from needle_py import _core

    assert _core.Simulator(scene.to_dict(), rigid=True).id == _core.Simulator(scene, rigid=True).id
    with pytest.raises(ValueError, match="needle.kernel_radius"):
        d = scene.to_dict()
        del d["needle"]["kernel_radius"]
        _core.Simulator(d, rigid=True)


def _fnv1a(data: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def test_corrupted_states_are_rejected_never_loaded_as_another(sim: Simulator) -> None:
    """Every flipped bit of a pickled state is caught (checksum), and a payload whose checksum was
    forged but whose lengths are absurd is a ValueError, not a panic or an allocation failure."""
    from needle_py import _core

    y = sim.rollout(sim.initial_state(), CURVED[:4])[-1]
    restore, (payload,) = y.__reduce__()
    assert restore(payload) == y
    rng = np.random.default_rng(16)
    for bit in rng.choice(8 * len(payload), size=800, replace=False):
        corrupt = bytearray(payload)
        corrupt[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ValueError, match="state"):
            _core.State._from_bytes(bytes(corrupt))
    body = bytearray(payload[:-8])
    words = 8  # magic
    for index, value in ((8, 10**9), (9, 2**62), (10, 2**61), (1, 0)):  # n_nodes, |U|, shaft points, sim id
        forged = bytearray(body)
        forged[words + 8 * index : words + 8 * index + 8] = value.to_bytes(8, "little")
        forged += _fnv1a(bytes(forged)).to_bytes(8, "little")
        try:
            bad = _core.State._from_bytes(bytes(forged))
        except ValueError:
            continue
        # Only the forged simulator id decodes (its lengths are consistent): the simulator refuses it.
        with pytest.raises(ValueError, match="different simulator"):
            sim.step(bad, [2.0, 0.0])
    for cut in (0, 7, 8, len(payload) // 2, len(payload) - 1):
        with pytest.raises(ValueError):
            _core.State._from_bytes(payload[:cut])
