"""The RRT planner in 3-D (issue 29 item 1): plans through the built-in block that reach the target
round its vessels, replay bit for bit, keep the curvature bound, are distinct, come out the same
for a seed at any thread count, and are the same on the growing band as with full steps."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from needle_py.planning import PlannerSettings, path_distance
from needle_py.planning.planner3 import Plan3, RrtPlanner3, load_plans3, plan_candidates3
from needle_py.tissue import Scene
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import BAND_CACHE_BYTES, Simulator3

SETTINGS = PlannerSettings(
    n_plans=3, time_budget_s=None, max_iterations=6000, max_tree_iterations=1000, aim_inside=False
)


@pytest.fixture(scope="module")
def scene() -> Scene3:
    return Scene3.builtin("block3d")


def coarse_block() -> Scene3:
    """The built-in block in 10 mm cubes (1,728 tetrahedra): deforming, and cheap to step fully."""
    d = Scene3.builtin("block3d").to_dict()
    d["tissue"]["element_size"] = 10.0
    return Scene3.from_dict(d)


@pytest.fixture(scope="module")
def rigid_plans(scene: Scene3):
    sim = Simulator3(scene, rigid=True)
    return sim, plan_candidates3(scene, SETTINGS, seed=0, simulator=sim, rigid=True)


@pytest.fixture(scope="module")
def elastic_plans():
    scene = coarse_block()
    sim = Simulator3(scene)
    return sim, plan_candidates3(scene, SETTINGS, seed=1, simulator=sim)


def _turn_per_mm(plan: Plan3) -> np.ndarray:
    """Each stage's turn of the tangent over its insertion: the curvature of its arc, 1/mm."""
    tangents = plan.frames[:, :, 2]
    cos = np.clip(np.einsum("ij,ij->i", tangents[:-1], tangents[1:]), -1.0, 1.0)
    return np.arccos(cos) / plan.controls[:, 0]


@pytest.mark.parametrize("which", ["rigid_plans", "elastic_plans"])
def test_plans_reach_the_target_round_the_vessels_and_replay_bit_for_bit(which, request, scene):
    sim, result = request.getfixturevalue(which)
    assert result.status == "found", result.message
    planner = RrtPlanner3(sim, SETTINGS)
    (lo, hi), m, max_stages = planner.ranges
    for plan in result.plans:
        end = plan.states[-1]
        assert end.success and not any(s.collided or s.exited for s in plan.states)
        again = sim.rollout(sim.initial_state(), plan.controls)
        np.testing.assert_array_equal(np.array([s.tip_material for s in again]), plan.path)
        assert np.all((plan.controls[:, 0] >= lo) & (plan.controls[:, 0] <= hi))
        assert np.all(np.hypot(plan.controls[:, 1], plan.controls[:, 2]) <= m + 1e-12)
        assert plan.n_stages <= max_stages
        # The straight line from the entry to the target crosses vessel-a (the scene's comment):
        # a plan that reaches the target went round it.
        assert np.abs(plan.path[:, 1:] - sim.entry[1:]).max() > 3.0
    for i, a in enumerate(result.plans):
        for b in result.plans[:i]:
            assert path_distance(a.path, b.path) >= SETTINGS.min_path_distance
    if which == "rigid_plans":
        # Rigid tissue: material = world, each stage a circular arc bending max_command κ_max at most.
        limit = m * scene.needle.max_curvature
        assert _turn_per_mm(result.plans[0]).max() <= limit * (1 + 1e-9)


def test_on_the_growing_band_the_planner_finds_the_full_steps_plans(elastic_plans):
    """Deforming tissue: the expansions on the growing band (the default) are the full steps to
    round-off, so the search grows the same trees and keeps the same plans; the band stays within
    its bound."""
    sim, on_band = elastic_plans
    full = plan_candidates3(coarse_block(), replace(SETTINGS, solver="full"), seed=1)
    assert (on_band.iterations, on_band.tree_size, on_band.steps) == (
        full.iterations,
        full.tree_size,
        full.steps,
    )
    assert len(on_band.plans) == len(full.plans) > 0
    for p, q in zip(on_band.plans, full.plans, strict=True):
        np.testing.assert_allclose(p.controls, q.controls, rtol=0, atol=1e-9)
        np.testing.assert_allclose(p.path, q.path, rtol=0, atol=1e-9)
    planner = RrtPlanner3(sim, SETTINGS)
    assert planner.band is not None and planner.band.max_bytes == BAND_CACHE_BYTES
    planner.solve(1)
    assert 0 < planner.band.nbytes <= BAND_CACHE_BYTES
    assert RrtPlanner3(sim, replace(SETTINGS, solver="full")).band is None
    with pytest.raises(ValueError, match="band"):
        sim.tree_search(0, band="not a band")


def test_a_seed_gives_the_same_plans_at_any_thread_count(scene):
    script = (
        "import numpy as np, sys\n"
        "from needle_py.planning.planner3 import plan_candidates3\n"
        "from test_planning3d import SETTINGS, coarse_block\n"
        "from dataclasses import replace\n"
        "r = plan_candidates3(coarse_block(), replace(SETTINGS, n_plans=1), seed=2)\n"
        "sys.stdout.write(repr([p.controls.tolist() for p in r.plans]) + repr(r.iterations))\n"
    )
    out = {}
    for threads in ("1", "2"):
        env = {
            **os.environ,
            "RAYON_NUM_THREADS": threads,
            "PYTHONPATH": os.pathsep.join([os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")]),
        }
        out[threads] = subprocess.run(
            [sys.executable, "-c", script], env=env, check=True, capture_output=True, text=True
        ).stdout
    assert out["1"] == out["2"] and out["1"].startswith("[[")


def test_plans_pickle_sealed(rigid_plans):
    _, result = rigid_plans
    plan = result.plans[0]
    back = pickle.loads(pickle.dumps(plan))
    np.testing.assert_array_equal(back.controls, plan.controls)
    np.testing.assert_array_equal(back.path, plan.path)
    data = bytearray(pickle.dumps(plan))
    data[len(data) // 2] ^= 0x01
    with pytest.raises(ValueError, match="plan"):
        pickle.loads(bytes(data))


def test_bad_requests_name_their_field(scene, rigid_plans):
    sim, _ = rigid_plans
    with pytest.raises(ValueError, match="scene"):
        plan_candidates3(Scene.builtin("small"), SETTINGS, seed=0)
    with pytest.raises(ValueError, match="simulator"):
        plan_candidates3(scene, SETTINGS, seed=0, simulator=sim, rigid=False)
    with pytest.raises(ValueError, match="seed"):
        plan_candidates3(scene, SETTINGS, seed=-1, simulator=sim, rigid=True)
    with pytest.raises(ValueError, match="controls"):
        sim.expand(sim.initial_state(), np.zeros((2, 2)))
    # The target's nearest point 61 mm away: out of reach of 10 stages of at most 4 mm (the block's diagonal 117 mm
    # allows 11.7 mm more), refused before the search; 30 stages reach it.
    with pytest.raises(ValueError, match="target: out of reach"):
        RrtPlanner3(sim, replace(SETTINGS, max_stages=10)).solve(0)
    assert RrtPlanner3(sim, replace(SETTINGS, max_stages=30, n_plans=1)).solve(0).plans


def test_plans_files_round_trip_and_refuse_edits(tmp_path, scene, rigid_plans):
    from needle_py.planning import load_plans
    from needle_py.planning.planner3 import save_plans3
    from needle_py.tissue import Simulator

    sim, result = rigid_plans
    path = save_plans3(tmp_path / "plans.npz", result.plans, scene)
    back = load_plans3(path, sim)
    assert len(back) == len(result.plans)
    for a, b in zip(back, result.plans, strict=True):
        np.testing.assert_array_equal(a.controls, b.controls)
        np.testing.assert_array_equal(a.reduced, b.reduced)
    # The reduced state's frame part: ξ = 0 at the entry, L the inserted length.
    plan = result.plans[0]
    np.testing.assert_array_equal(plan.reduced[0, 3:6], 0.0)
    np.testing.assert_allclose(plan.reduced[-1, 6], plan.controls[:, 0].sum(), rtol=1e-12)
    with np.load(path) as data:
        arrays = dict(data)
    arrays["controls_0"] = arrays["controls_0"] + 1e-3
    edited = tmp_path / "edited.npz"
    np.savez(edited, **arrays)
    with pytest.raises(ValueError, match="does not replay"):
        load_plans3(edited, sim)
    with pytest.raises(ValueError):
        load_plans(path, Simulator(Scene.builtin("small")))
    with pytest.raises(ValueError, match="another|scene"):
        load_plans3(path, Simulator3(coarse_block(), rigid=True))


def test_plans_leave_as_slicer_curves_and_vtk(tmp_path, rigid_plans):
    import json

    import meshio

    from needle_py.output.vtk import write_markups_curve, write_plans_vtk

    _, result = rigid_plans
    paths = [p.path for p in result.plans]
    curve = json.loads(write_markups_curve(tmp_path / "p.mrk.json", paths[0], "plan0").read_text())
    (markup,) = curve["markups"]
    assert markup["type"] == "Curve" and markup["coordinateSystem"] == "RAS"
    np.testing.assert_array_equal([c["position"] for c in markup["controlPoints"]], paths[0])
    mesh = meshio.read(write_plans_vtk(tmp_path / "plans.vtu", paths))
    np.testing.assert_array_equal(mesh.points, np.concatenate(paths))
    assert len(mesh.cells_dict["line"]) == sum(len(p) - 1 for p in paths)
    np.testing.assert_array_equal(np.bincount(mesh.point_data["plan"]), [len(p) for p in paths])
    with pytest.raises(ValueError, match="path"):
        write_markups_curve(tmp_path / "p.json", paths[0])
    with pytest.raises(ValueError, match="points"):
        write_markups_curve(tmp_path / "q.mrk.json", paths[0][:1])
    assert not (tmp_path / "q.mrk.json").exists()


def test_the_plan_command_plans_a_3d_scene(tmp_path):
    from needle_py.apps import cli

    out = tmp_path / "plans.npz"
    args = ["plan", "block3d", "--rigid", "-q", "-o", str(out), "--n-plans", "2", "--max-iterations", "6000"]
    assert cli.main(args) == 0
    assert (
        out.is_file() and (tmp_path / "plans.vtu").is_file() and (tmp_path / "plans.png").stat().st_size > 0
    )
    assert sorted(p.name for p in tmp_path.glob("*.mrk.json")) == [
        "plans_plan0.mrk.json",
        "plans_plan1.mrk.json",
    ]
    # Deepened into the target by default (PlannerSettings.aim_inside), as in 2-D; --no-aim-inside stops
    # the plans at the rim.
    sim = Simulator3(Scene3.builtin("block3d"), rigid=True)
    deep = load_plans3(out, sim)
    assert cli.main([*args, "--no-aim-inside"]) == 0
    rim = load_plans3(out, sim)
    margins = [[float(sim.target_margin(p.path[-1])[0]) for p in plans] for plans in (rim, deep)]
    assert all(d >= r for r, d in zip(*margins, strict=True)) and sum(margins[1]) > sum(margins[0])


def test_an_entry_inside_an_obstacle_is_refused_naming_it():
    """As on the Med-RAD lung case's first two start poses, whose entries lie 0.25 mm inside the
    bronchial tree: no first stage is free, and the error says why."""
    d = Scene3.builtin("block3d").to_dict()
    d["tissue"]["element_size"] = 10.0
    d["needle"]["entry"] = [5.0, 30.0, 30.0]  # inside the block, as a Med-RAD entry moved onto the organ
    d["obstacles"].append(
        {"name": "at-entry", "cylinder": [[5.0, 30.0, 20.0], [5.0, 30.0, 40.0]], "radius": 2.0}
    )
    scene = Scene3.from_dict(d)
    with pytest.raises(ValueError, match="the entry lies inside obstacle 'at-entry'"):
        plan_candidates3(scene, SETTINGS, seed=0, simulator=Simulator3(scene, rigid=True), rigid=True)
