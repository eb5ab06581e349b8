"""3-D plans that aim inside the target (issue 29 item 1): the target margin is the signed distance
inside the target, by hand on the block's sphere and against a brute-force sampling of a mask target's
surface; deepened plans end at least as deep as the planner's own (deeper where it stopped at the rim),
stay successes when replayed independently, keep the control ranges, come no nearer the vessels and the
tissue's faces (measured on the exact cylinders and box) than the stages they replace, honour the plans
to stay apart from, reproduce exactly, and deepen in rigid and in deforming tissue."""

from __future__ import annotations

from dataclasses import replace

import nibabel as nib
import numpy as np
import pytest

from needle_py.planning import PlannerSettings, path_distance
from needle_py.planning.planner3 import Plan3, RrtPlanner3, aim_inside_target3, plan_candidates3
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import DEEPEST_POINT_CELLS, Simulator3

SETTINGS = PlannerSettings(
    n_plans=3, time_budget_s=None, max_iterations=6000, max_tree_iterations=1000, aim_inside=False
)


@pytest.fixture(scope="module")
def block() -> Scene3:
    return Scene3.builtin("block3d")


@pytest.fixture(scope="module")
def case(block: Scene3):
    """The block's rigid simulator, its planner, the plans found without aiming inside (seed 0), each
    deepened alone, and the planner's own result with aiming inside."""
    sim = Simulator3(block, rigid=True)
    planner = RrtPlanner3(sim, SETTINGS)
    rim = plan_candidates3(block, SETTINGS, seed=0, simulator=sim, rigid=True)
    deep = [aim_inside_target3(sim, p, planner.ranges) for p in rim.plans]
    kept = plan_candidates3(block, replace(SETTINGS, aim_inside=True), seed=0, simulator=sim, rigid=True)
    return sim, planner, rim, deep, kept


def _margin(sim: Simulator3, plan: Plan3) -> float:
    return float(sim.target_margin(plan.path[-1])[0])


def _check_valid(sim: Simulator3, planner: RrtPlanner3, plan: Plan3) -> None:
    """A success within the planner's ranges whose states are those of an independent rollout."""
    (lo, hi), m, max_stages = planner.ranges
    assert plan.states[-1].success and not any(s.collided or s.exited for s in plan.states)
    assert plan.n_stages <= max_stages and plan.rigid == sim.rigid
    assert np.all((plan.controls[:, 0] >= lo) & (plan.controls[:, 0] <= hi))
    assert np.all(np.hypot(plan.controls[:, 1], plan.controls[:, 2]) <= m + 1e-12)
    assert not any(s.clamped for s in plan.states[1:])
    again = sim.rollout(sim.initial_state(), plan.controls)
    assert again[-1].success
    np.testing.assert_array_equal([s.tip_material for s in again], plan.path)
    np.testing.assert_array_equal([s.frame for s in again], plan.frames)


def test_sphere_margin_is_radius_less_distance_to_centre(case) -> None:
    sim = case[0]
    c = np.array([64.0, 40.0, 34.0])  # block3d's target, radius 4
    points = [c, c + [1, 0, 0], c + [0, 0, 4], c + [0, 3, 4], c + [2, 2, 2] / np.sqrt(3)]
    np.testing.assert_allclose(sim.target_margin(points), [4, 3, 0, -1, 2], atol=1e-12)
    np.testing.assert_array_equal(sim.target_deepest_point, c)
    assert np.array_equal(sim.target_margin(points) >= 0, sim.regions_at(points)[2])  # a closed ball


def test_deepened_plans_end_deeper_and_stay_valid(case) -> None:
    sim, planner, rim, deep, _ = case
    before = np.array([_margin(sim, p) for p in rim.plans])
    after = np.array([_margin(sim, p) for p in deep])
    print("block3d rigid, seed 0: margins before", before.round(2), "after", after.round(2))
    # The planner stops at the rim: its plans end less than a millimetre inside the 4 mm sphere.
    assert np.all(before < 1.0)
    assert np.all(after >= before) and np.all(after > before + 1.0)
    assert np.all(after <= 4.0 + 1e-12)
    for p in deep:
        _check_valid(sim, planner, p)


#: block3d's vessels, (end, end, radius) mm, and a third one through its target's centre.
VESSELS = [([30, 34, 8], [30, 34, 52], 3.0), ([48, 8, 22], [48, 52, 22], 2.5)]
THROUGH_TARGET = ([64, 40, 8], [64, 40, 52], 1.0)


def _wall_clearance(path: np.ndarray, vessels=tuple(VESSELS)) -> float:
    """Nearest approach of a tip path's stage ends and chord midpoints to the vessels (the exact
    finite cylinders) and block3d's box faces, mm."""
    points = np.vstack([path, 0.5 * (path[1:] + path[:-1])])
    box = np.minimum(points, np.array([80.0, 60.0, 60.0]) - points).min()
    gaps = [box]
    for a, b, r in vessels:
        a, b = np.array(a, float), np.array(b, float)
        axis = (b - a) / np.linalg.norm(b - a)
        t = (points - a) @ axis
        radial = np.linalg.norm(points - a - np.outer(t, axis), axis=1) - r
        beyond = np.maximum(np.maximum(-t, t - np.linalg.norm(b - a)), 0.0)
        gaps.append(np.where(beyond > 0, np.hypot(np.maximum(radial, 0.0), beyond), radial).min())
    return float(min(gaps))


def _check_clearance(rim: list[Plan3], deep: list[Plan3], vessels=tuple(VESSELS)) -> None:
    for r, d in zip(rim, deep, strict=True):
        same = [np.array_equal(a, b) for a, b in zip(r.controls, d.controls, strict=False)]
        keep = same.index(False) if False in same else min(r.n_stages, d.n_stages)
        before, after = _wall_clearance(r.path[keep:], vessels), _wall_clearance(d.path[keep:], vessels)
        print(f"kept {keep} of {r.n_stages} stages; clearance {before:.2f} -> {after:.2f} mm")
        # The simulator's cylinders have 32 flat sides: 3 mm x (1 - cos(π/32)) = 0.014 mm inside the exact ones.
        assert after >= before - 0.015


def test_deepened_tails_come_no_nearer_the_walls_than_what_they_replace(case) -> None:
    _, _, rim, deep, _ = case
    _check_clearance(rim.plans, deep)


def test_beside_a_vessel_through_the_target_the_tails_keep_their_clearance_and_go_round_it() -> None:
    """A third vessel (1 mm radius) through the target's centre, the deepest point inside it: the tails
    that aim there collide or cut nearer it than the stages they replace, so the deepening keeps only
    collision-free tails no nearer any vessel, and still ends some plans deeper."""
    d = Scene3.builtin("block3d").to_dict()
    d["obstacles"].append(
        {"name": "through-target", "cylinder": THROUGH_TARGET[:2], "radius": THROUGH_TARGET[2]}
    )
    scene = Scene3.from_dict(d)
    sim = Simulator3(scene, rigid=True)
    planner = RrtPlanner3(sim, SETTINGS)
    rim = plan_candidates3(scene, SETTINGS, seed=0, simulator=sim, rigid=True).plans
    deep = [aim_inside_target3(sim, p, planner.ranges) for p in rim]
    before, after = np.array([_margin(sim, p) for p in rim]), np.array([_margin(sim, p) for p in deep])
    print("vessel through the target: margins before", before.round(2), "after", after.round(2))
    assert np.all(after >= before) and np.sum(after - before) > 1.0
    for p in deep:
        _check_valid(sim, planner, p)
    _check_clearance(rim, deep, (*VESSELS, THROUGH_TARGET))


def test_planner_deepens_the_plans_it_found_in_turn_and_reproduces(case, block) -> None:
    """With aim_inside the search is the one without (same iterations, trees and status), its plans are
    the rim plans deepened in turn, each kept min_path_distance from those before it; a second run and a
    second deepening give the same plans to the bit."""
    sim, planner, rim, deep, kept = case
    assert (kept.status, kept.iterations, kept.tree_size) == (rim.status, rim.iterations, rim.tree_size)
    expected: list[Plan3] = []
    for p in rim.plans:
        expected.append(
            aim_inside_target3(sim, p, planner.ranges, distinct_from=expected, min_path_distance=1.0)
        )
    again = plan_candidates3(block, replace(SETTINGS, aim_inside=True), seed=0, simulator=sim, rigid=True)
    for p, q, r in zip(kept.plans, expected, again.plans, strict=True):
        np.testing.assert_array_equal(p.controls, q.controls)
        np.testing.assert_array_equal(p.controls, r.controls)
        np.testing.assert_array_equal(p.path, q.path)
        _check_valid(sim, planner, p)
    np.testing.assert_array_equal(
        aim_inside_target3(sim, rim.plans[0], planner.ranges).controls, deep[0].controls
    )
    paths = [p.path for p in kept.plans]
    assert min(path_distance(a, b) for i, a in enumerate(paths) for b in paths[i + 1 :]) >= 1.0


def test_deepening_keeps_away_from_the_plans_given(case) -> None:
    """A plan deepened next to its own deepened self ends at least min_path_distance from it, or comes
    back unchanged."""
    sim, planner, rim, deep, _ = case
    for p, d in zip(rim.plans, deep, strict=True):
        again = aim_inside_target3(sim, p, planner.ranges, distinct_from=[d], min_path_distance=1.0)
        assert again is p or path_distance(again.path, d.path) >= 1.0
        assert _margin(sim, again) >= _margin(sim, p)


def test_deforming_plans_deepen_in_the_deforming_model() -> None:
    """The block in 10 mm cubes, deforming: a plan of the planner's deepened with two stages replaced
    ends deeper, a success of the deforming model's independent rollout."""
    d = Scene3.builtin("block3d").to_dict()
    d["tissue"]["element_size"] = 10.0
    scene = Scene3.from_dict(d)
    sim = Simulator3(scene)
    planner = RrtPlanner3(sim, replace(SETTINGS, n_plans=1))
    rim = planner.solve(1).plans[0]
    deep = aim_inside_target3(sim, rim, planner.ranges, tail_stages=2)
    print(f"coarse deforming block, seed 1: margin {_margin(sim, rim):.2f} -> {_margin(sim, deep):.2f} mm")
    assert not deep.rigid and _margin(sim, deep) > _margin(sim, rim) + 1.0
    _check_valid(sim, planner, deep)


@pytest.fixture(scope="module")
def l_target(tmp_path_factory) -> Simulator3:
    """The rigid simulator of :func:`_l_shaped_target`."""
    return Simulator3(_l_shaped_target(tmp_path_factory.mktemp("l_target")), rigid=True)


def _l_shaped_target(tmp_path) -> Scene3:
    """block3d with its sphere replaced by an L of 1 mm voxels (arms 12 x 4 x 4 mm along x and y, their
    voxel centres from (60, 36, 32)) about the sphere's place."""
    mask = np.zeros((16, 16, 8), np.int16)
    mask[2:14, 2:6, 2:6] = 1
    mask[2:6, 2:14, 2:6] = 1
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    affine[:3, 3] = [58.0, 34.0, 30.0]
    path = tmp_path / "target.nii.gz"
    nib.save(nib.Nifti1Image(mask, affine), str(path))
    d = Scene3.builtin("block3d").to_dict()
    d["target"] = {"name": "target", "mask": str(path)}
    return Scene3.from_dict(d)


def test_mask_target_margin_against_a_brute_force_reference(l_target) -> None:
    """The distance to a mask target's surface against the nearest of points sampled densely on every
    one of its triangles (at most the sampling's spacing above the exact distance, never below), signed by
    containment; the deepest point as deep as the deepest of a brute-force grid."""
    sim = l_target
    vertices, triangles = sim.surfaces()[-1]
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    n = 12
    w = np.array([(i, j) for i in range(n + 1) for j in range(n + 1 - i)], float) / n
    samples = (a[:, None] + w[None, :, :1] * (b - a)[:, None] + w[None, :, 1:] * (c - a)[:, None]).reshape(
        -1, 3
    )
    spacing = max(np.linalg.norm(b - a, axis=1).max(), np.linalg.norm(c - a, axis=1).max()) / n
    rng = np.random.default_rng(0)
    lo, hi = vertices.min(axis=0) - 2.0, vertices.max(axis=0) + 2.0
    points = rng.uniform(lo, hi, size=(60, 3))
    margin = sim.target_margin(points)
    reference = np.array([np.linalg.norm(samples - p, axis=1).min() for p in points])
    assert np.all(np.abs(margin) <= reference + 1e-12) and np.all(np.abs(margin) >= reference - spacing)
    assert np.array_equal(margin > 0, sim.regions_at(points)[2]) and (margin > 0).sum() >= 3
    # On the axis of the x arm (the surface halfway between voxel centres in and out: y in [35.5, 39.5],
    # z in [31.5, 35.5], moved out by 1 µm as the iso-level is just below 1/2: mesh3d.SURFACE_LEVEL), 2 mm
    # from its four long faces; and well outside.
    np.testing.assert_allclose(sim.target_margin([[66.0, 37.5, 33.5]]), [2.0], atol=1.5e-3)
    assert sim.target_margin([[75.0, 50.0, 34.0]])[0] < -5.0
    # The deepest point: no point of a 0.5 mm grid over the L (its arms' axes on it) is deeper, to the
    # search's resolution.
    deepest = sim.target_deepest_point
    axes = [np.arange(x, y, 0.5) for x, y in zip(lo + 2.0, hi - 2.0, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = grid[sim.regions_at(grid)[2]]
    best = sim.target_margin(inside).max()
    print(
        f"L target: deepest point {deepest.round(3)} margin {sim.target_margin(deepest)[0]:.4f}, grid best {best:.4f}"
    )
    # The compass search ends at steps of 1/64 of a cell (0.375 mm here).
    cell = float((vertices.max(axis=0) - vertices.min(axis=0)).max()) / DEEPEST_POINT_CELLS
    assert sim.target_margin(deepest)[0] >= best - cell / 32


def test_plans_into_a_mask_target_deepen_towards_its_deepest_point(l_target) -> None:
    """The L's plans end at its rim (within 0.2 mm of it) and deepen by more than half its arms'
    2 mm, each a success within the ranges."""
    sim = l_target
    planner = RrtPlanner3(sim, replace(SETTINGS, n_plans=1))
    rim = planner.solve(0).plans[0]
    deep = aim_inside_target3(sim, rim, planner.ranges)
    print(f"L target, seed 0: margin {_margin(sim, rim):.2f} -> {_margin(sim, deep):.2f} mm")
    assert _margin(sim, rim) < 0.2 and _margin(sim, deep) > 1.0
    _check_valid(sim, planner, deep)


def test_bad_arguments_are_value_errors(case) -> None:
    sim, planner, rim, _, _ = case
    plan = rim.plans[0]
    with pytest.raises(ValueError, match="sim"):
        aim_inside_target3(object(), plan, planner.ranges)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="plan"):
        aim_inside_target3(sim, object(), planner.ranges)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="insertion_range"):
        aim_inside_target3(sim, plan, planner.ranges._replace(insertion_range=(0.5, 2.0)))
    with pytest.raises(ValueError, match="tail_stages"):
        aim_inside_target3(sim, plan, planner.ranges, tail_stages=-1)
    with pytest.raises(ValueError, match="not a success"):
        aim_inside_target3(sim, Plan3.from_controls(sim, plan.controls[:-1]), planner.ranges)
    with pytest.raises(ValueError, match="rigid"):
        aim_inside_target3(sim, Plan3(plan.controls, plan.states, rigid=False), planner.ranges)
