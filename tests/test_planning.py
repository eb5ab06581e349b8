"""The RRT planner (model §9): plans replay exactly, seeds reproduce, walled targets end in
"no plan", rigid plans fail in deforming tissue in a stated fraction, plans files round-trip, the
planner object is what the one-call function runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import needle_py
from needle_py import Scene, Simulator
from needle_py.apps.cli import main
from needle_py.planning.planner import (
    PlannerSettings,
    RrtPlanner,
    load_plans,
    path_distance,
    plan_candidates,
    replay,
    save_plans,
)
from needle_py.tissue.scene import Obstacle
from stats import Z_POWER, Z_TEST, assert_rate_agrees


@pytest.fixture(scope="module")
def result(scene: Scene, sim: Simulator):
    return plan_candidates(scene, PlannerSettings(3, 120.0), seed=0, simulator=sim)


def test_plans_replay_bit_identically_and_reach_the_target(scene: Scene, result) -> None:
    """Each plan, replayed in a fresh simulator, gives exactly its stored states and succeeds."""
    assert result.status == "found" and len(result.plans) == 3
    fresh = Simulator(scene)
    for plan in result.plans:
        states = replay(plan, fresh)
        assert len(states) == plan.n_stages + 1 == len(plan.states)
        assert all(a == b for a, b in zip(states, plan.states, strict=True))
        np.testing.assert_array_equal(np.array([fresh.reduced(s) for s in states]), plan.reduced)
        assert states[-1].success
        assert not any(s.collided or s.exited for s in states)
    print(
        f"{len(result.plans)} plans in {result.time_used:.1f} s, first after {result.time_to_first:.2f} s, "
        f"{result.tree_size} nodes in {result.trees} trees"
    )


def test_plans_leave_the_controller_headroom(result, scene: Scene) -> None:
    """Plans keep 20% of each control's half-range free at both bounds for the feedback."""
    for p in result.plans:
        assert np.abs(p.controls[:, 1]).max() <= 0.8 + 1e-12
        assert p.controls[:, 0].min() >= 1.2 - 1e-12 and p.controls[:, 0].max() <= 2.8 + 1e-12


def test_plans_are_distinct(result) -> None:
    paths = [p.path for p in result.plans]
    distances = [path_distance(a, b) for i, a in enumerate(paths) for b in paths[i + 1 :]]
    print("pairwise path distances (mm):", np.round(distances, 2))
    assert min(distances) >= 1.0


def test_path_distance_is_a_metric_on_simple_cases() -> None:
    line = np.c_[np.linspace(0, 10, 6), np.zeros(6)]
    assert path_distance(line, line) == 0.0
    assert path_distance(line, line + [0, 3]) == pytest.approx(3.0)
    # Splitting the stages differently does not make paths different.
    assert path_distance(line, np.c_[np.linspace(0, 10, 11), np.zeros(11)]) == pytest.approx(0.0, abs=1e-12)


def test_same_seed_same_plans(scene: Scene, sim: Simulator) -> None:
    runs = [plan_candidates(scene, PlannerSettings(2, 120.0), seed=7, simulator=sim) for _ in range(2)]
    assert all(r.status == "found" for r in runs)
    for a, b in zip(runs[0].plans, runs[1].plans, strict=True):
        np.testing.assert_array_equal(a.controls, b.controls)
        np.testing.assert_array_equal(a.reduced, b.reduced)
    other = plan_candidates(scene, PlannerSettings(2, 120.0), seed=8, simulator=sim)
    assert not np.array_equal(other.plans[0].controls, runs[0].plans[0].controls)


def test_the_planner_object_is_what_plan_candidates_runs(scene: Scene, sim: Simulator) -> None:
    """``RrtPlanner(sim, settings).solve(seed)`` gives the one-call function's plans, tree and counts."""
    a = plan_candidates(scene, PlannerSettings(2, 120.0, n_controls=3), seed=7, simulator=sim)
    b = RrtPlanner(sim, PlannerSettings(2, 120.0, n_controls=3)).solve(7)
    assert (a.status, a.tree_size, a.trees, a.iterations) == (b.status, b.tree_size, b.trees, b.iterations)
    for p, q in zip(a.plans, b.plans, strict=True):
        np.testing.assert_array_equal(p.controls, q.controls)
        np.testing.assert_array_equal(p.reduced, q.reduced)


def test_walled_target_ends_with_no_plan_as_a_result() -> None:
    walled = Scene.builtin("walled")
    result = plan_candidates(walled, PlannerSettings(2, 3.0), seed=0, rigid=True)
    assert result.status == "no_plan" and result.plans == []
    assert "no plan" in result.message and result.time_used >= 3.0 and result.iterations > 0


#: docs/experiments.md and docs/verification.md: rigid plans replayed in deforming tissue "end ~0.8 mm
#: off" and "10 of 60 fail" (seeds 0-2, 20 plans each, aiming inside the target).
RIGID_OFFSET_MM, RIGID_FAILED = 0.8, 10 / 60


def test_rigid_plans_fail_in_deforming_tissue_in_a_stated_fraction(scene: Scene, sim: Simulator) -> None:
    """Plans that ignore deformation, replayed in the deformable simulator, end about 0.8 mm off in the
    tissue frame (the tissue drags and stretches under the needle), and some of them fail: the
    documented figures, for the 60 plans they were measured on, each at its stated precision.

    - Replayed in the rigid simulator they were planned in, the same plans end where they say and
      succeed: the offset is the deformation's, not the replay's.
    - Each failure has one reason (collided, exited or ended outside the target), and at least one
      plan fails.
    - The mean offset within the stated 0.8 mm at its precision (± 0.05) plus 3.29 standard errors
      of a mean of 60 offsets (their sd / √60); the failed fraction within the stated 10/60 plus
      3.29 binomial standard errors (stats.assert_rate_agrees: ±15.8 points). Detectable with 90%
      power: a mean offset 0.05 + 4.57 se from 0.8 (printed; about 0.09 mm) and a failed fraction
      22 points from 10/60 (4 or fewer failures are not detectable; none is, by the line above)."""
    rigid_sim = Simulator(scene, rigid=True)
    counts = {"total": 0, "failed": 0, "collided": 0, "exited": 0, "outside": 0, "never_reached": 0}
    offsets = []
    for seed in range(3):
        rigid = plan_candidates(scene, PlannerSettings(20, 120.0), seed=seed, rigid=True)
        assert rigid.status == "found"
        for plan in rigid.plans:
            home = replay(plan, rigid_sim)[-1]
            assert home.success and np.allclose(rigid_sim.reduced(home), plan.reduced[-1], rtol=0, atol=1e-9)
            y = replay(plan, sim)[-1]
            offsets.append(float(np.hypot(*(sim.reduced(y)[:2] - plan.reduced[-1, :2]))))
            counts["total"] += 1
            counts["failed"] += not y.success
            counts["collided"] += y.collided
            counts["exited"] += y.exited and not y.collided
            counts["outside"] += not y.in_target and not y.collided and not y.exited
            counts["never_reached"] += not y.reached and not y.collided
    se = float(np.std(offsets, ddof=1)) / np.sqrt(len(offsets))
    print(
        f"rigid plans replayed in deforming tissue: {counts}; final tip {np.mean(offsets):.3f} mm off on "
        f"average (se {se:.3f}; detectable {0.05 + (Z_TEST + Z_POWER) * se:.2f} mm from {RIGID_OFFSET_MM})"
    )
    assert counts["total"] == 60 and min(offsets) > 0.5
    assert counts["failed"] == counts["collided"] + counts["exited"] + counts["outside"] >= 1
    assert abs(float(np.mean(offsets)) - RIGID_OFFSET_MM) <= 0.05 + Z_TEST * se
    assert_rate_agrees(RIGID_FAILED, counts["failed"], counts["total"], what="documented failed fraction")


def test_plans_file_round_trips(tmp_path, scene: Scene, sim: Simulator, result) -> None:
    path = save_plans(tmp_path / "plans.npz", result.plans, scene)
    assert [p.name for p in tmp_path.iterdir()] == ["plans.npz"]
    loaded = load_plans(path, sim)
    for a, b in zip(loaded, result.plans, strict=True):
        np.testing.assert_array_equal(a.controls, b.controls)
        np.testing.assert_array_equal(a.reduced, b.reduced)
        assert a.states[-1] == b.states[-1]
    other = scene.with_changes(tissue={"youngs_modulus": 0.05})
    with pytest.raises(ValueError, match="made for scene"):
        load_plans(path, Simulator(other))
    # The replay check: a stored nominal state that the controls do not reproduce is refused.
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    tampered = dict(arrays, reduced_1=arrays["reduced_1"] + np.r_[0.0, 1e-9, 0.0, 0.0])
    np.savez(tmp_path / "tampered.npz", **tampered)
    with pytest.raises(ValueError, match="plan 1 does not replay"):
        load_plans(tmp_path / "tampered.npz", sim)
    # The format checks: another format version, a missing plan array, no meta.
    meta = json.loads(str(arrays["meta"]))
    np.savez(tmp_path / "v2.npz", **dict(arrays, meta=np.array(json.dumps({**meta, "format": 99}))))
    with pytest.raises(ValueError, match="plans format 99"):
        load_plans(tmp_path / "v2.npz", sim)
    np.savez(tmp_path / "short.npz", **{k: v for k, v in arrays.items() if k != "controls_2"})
    with pytest.raises(ValueError, match="not a plans file"):
        load_plans(tmp_path / "short.npz", sim)
    np.savez(tmp_path / "nometa.npz", **{k: v for k, v in arrays.items() if k != "meta"})
    with pytest.raises(ValueError, match="not a plans file"):
        load_plans(tmp_path / "nometa.npz", sim)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a plans file"):
        load_plans(junk, sim)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_plans": 0}, "n_plans"),
        ({"n_plans": 1.5}, "n_plans"),
        ({"time_budget_s": -1.0}, "time_budget_s"),
        ({"time_budget_s": float("nan")}, "time_budget_s"),
        ({"goal_bias": 2.0}, "goal_bias"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"control_margin": 1.0}, "control_margin"),
    ],
)
def test_bad_arguments_are_value_errors(scene: Scene, kwargs, match) -> None:
    args = {"n_plans": 1, "time_budget_s": 1.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        plan_candidates(scene, PlannerSettings(**args), seed=0, rigid=True)
    with pytest.raises(ValueError, match=match):
        PlannerSettings(**{"n_plans": 1, "time_budget_s": 1.0, **kwargs})


def test_a_scene_without_a_reachable_entry_is_rejected(scene: Scene) -> None:
    wall = Obstacle("wall", np.array([[0.5, 20.0], [4.0, 20.0], [4.0, 60.0], [0.5, 60.0]]))
    blocked = scene.with_changes(obstacles=(wall,))
    with pytest.raises(ValueError, match="needle.entry: no reachable entry"):
        plan_candidates(blocked, PlannerSettings(1, 1.0), seed=0, rigid=True)


def test_parallel_expansion_gives_identical_plans_at_one_and_two_threads(tmp_path) -> None:
    """The planner expands each node's controls in parallel (Rust, rayon): fresh processes with
    RAYON_NUM_THREADS=1 and 2 (the pool is sized once per process) give the same plans, tree and
    iteration count for the same seed, on the small scene."""
    script = textwrap.dedent(
        """
        import sys, numpy as np
        import needle_py
        from needle_py import Scene
        from needle_py.planning.planner import PlannerSettings, plan_candidates
        r = plan_candidates(Scene.builtin("small"), PlannerSettings(3, 120.0), seed=3)
        arrays = {f"controls_{i}": p.controls for i, p in enumerate(r.plans)}
        arrays.update({f"reduced_{i}": p.reduced for i, p in enumerate(r.plans)})
        np.savez(sys.argv[1], origin=np.array(needle_py.__file__),
                 counts=np.array([len(r.plans), r.tree_size, r.trees, r.iterations]), **arrays)
        """
    )
    got = []
    for threads in ("1", "2"):
        out = tmp_path / f"plans{threads}.npz"
        subprocess.run(
            [sys.executable, "-c", script, str(out)],
            check=True,
            cwd=tmp_path,
            env={**os.environ, "RAYON_NUM_THREADS": threads},
        )
        with np.load(out) as data:
            got.append({k: data[k] for k in data.files})
    assert Path(str(got[0]["origin"])).resolve().parent == Path(needle_py.__file__).resolve().parent
    assert got[0]["counts"][0] == 3
    assert got[0].keys() == got[1].keys()
    for k in got[0]:
        np.testing.assert_array_equal(got[0][k], got[1][k], err_msg=k)


def test_plan_command_writes_a_plans_file(tmp_path, capsys) -> None:
    out = tmp_path / "plans.npz"
    assert main(["plan", "--rigid", "--n-plans", "2", "--budget", "30", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "found 2 distinct plans" in printed and out.is_file()
    assert main(["plan", "-o", str(tmp_path / "plans.txt")]) == 2


def test_the_core_search_refuses_bad_input_by_name(scene: Scene, sim: Simulator) -> None:
    from needle_py._core import TreeSearch

    planner = RrtPlanner(sim, PlannerSettings(n_plans=1, time_budget_s=1.0))
    with pytest.raises(ValueError, match="seed"):
        planner.solve(-1)
    search = planner.search(0)
    with pytest.raises(ValueError, match="seconds"):
        search.run(10, float("nan"))
    good = dict(
        n_controls=2,
        goal_bias=0.1,
        n_candidates=8,
        max_tree_iterations=10,
        insertion_range=(1.0, 2.0),
        max_command=0.8,
        max_stages=5,
    )
    for field, bad in (
        ("n_controls", 0),
        ("goal_bias", 1.5),
        ("insertion_range", (2.0, 1.0)),
        ("max_command", 0.0),
        ("max_stages", 0),
    ):
        with pytest.raises(ValueError, match=field):
            TreeSearch(sim._core, 0, **{**good, field: bad})
    other = Simulator(Scene.builtin("small"))
    with pytest.raises(ValueError, match="different simulator"):
        TreeSearch(sim._core, 0, **good, band=other.planner_band(2**20))


# -- a target out of reach is said before the budget is spent


def test_reach_lower_bound_is_the_dubins_length_to_a_point() -> None:
    """Ahead: the distance; on the turning circle's far side: half its circumference, either side;
    behind, far: about πr plus the distance (arc, then the tangent back)."""
    from needle_py.planning.planner import reach_lower_bound

    r = 60.0
    got = reach_lower_bound((5.0, -3.0), 0.5, 1 / r, [(5.0 + 100 * np.cos(0.5), -3.0 + 100 * np.sin(0.5))])
    assert got[0] == pytest.approx(100.0)
    side = reach_lower_bound((0.0, 0.0), 0.0, 1 / r, [(0.0, 2 * r), (0.0, -2 * r), (-1e4, 0.0)])
    assert side[:2] == pytest.approx([np.pi * r, np.pi * r])
    assert side[2] == pytest.approx(np.pi * r + 1e4, rel=1e-3)


def test_an_unreachable_target_is_refused_before_the_budget() -> None:
    """A needle that barely bends (radius 10 m) cannot turn 40 mm aside within 30 mm of depth: a one-line
    ValueError naming the target, the curvature and the longest insertion, in well under the budget."""
    import time

    scene = Scene.default().replace_needle(max_curvature=1e-4)
    scene = Scene.from_dict({**scene.to_dict(), "target": {"center": [30.0, 75.0], "radius": 2.0}})
    t0 = time.perf_counter()
    with pytest.raises(
        ValueError, match=r"^target: out of reach: .*curvature limit \(radius 10000 mm\).*max_stages"
    ):
        plan_candidates(scene, PlannerSettings(n_plans=1, time_budget_s=60.0), seed=0, rigid=True)
    assert time.perf_counter() - t0 < 5.0
