"""Plans that aim inside the target (issue 14): the target margin is the signed distance inside the
target, by hand on a disc, a rectangle and an L whose centroid lies outside it; deepened plans end
at least as deep as the planner's own, stay successes within the control ranges and ``max_stages``,
replay bit-identically, and reproduce by seed; ``aim_inside=False`` keeps the plans that end where
the tip first enters the target; on the default scene the deepened plans gain what the docs say."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_py import Scene, Simulator
from needle_py._util.geometry import distance_to_boundary, pole_of_inaccessibility
from needle_py.planning import planner as planning
from needle_py.planning.planner import (
    ControlRanges,
    Plan,
    PlannerSettings,
    RrtPlanner,
    aim_inside_target,
    plan_candidates,
)
from needle_py.tissue.scene import Target

#: An L of arm width 1: its deepest point is (a, a) with a = √2 (1 − a), equally far from the two outer
#: edges and the inner corner (1, 1); its centroid (2.87, 2.87) lies outside it.
L_SHAPE = [[0, 0], [10, 0], [10, 1], [1, 1], [1, 10], [0, 10]]


def test_disc_margin_is_radius_less_distance_to_centre() -> None:
    disc = Target(center=[10.0, 20.0], radius=2.0)
    points = [[10, 20], [11, 20], [10, 22], [13, 24], [10 + math.sqrt(2), 20 + math.sqrt(2)]]
    np.testing.assert_allclose(disc.margin(points), [2.0, 1.0, 0.0, -3.0, 0.0], atol=1e-12)
    assert disc.margin([11.0, 20.0]).shape == ()
    np.testing.assert_array_equal(disc.deepest_point, [10.0, 20.0])


def test_polygon_margin_is_the_signed_distance_to_the_boundary() -> None:
    rect = Target(polygon=[[0, 0], [4, 0], [4, 2], [0, 2]])
    points = [[2, 1], [1, 0.5], [3.5, 1.2], [5, 1], [2, 3], [5, 3], [4, 1]]
    np.testing.assert_allclose(rect.margin(points), [1, 0.5, 0.5, -1, -1, -math.sqrt(2), 0], atol=1e-12)
    # The deepest point to the pole search's tolerance, 1e-3 of the extent (√20 mm).
    assert rect.margin(rect.deepest_point) == pytest.approx(1.0, abs=1e-3 * math.sqrt(20))
    assert rect.deepest_point[1] == pytest.approx(1.0, abs=1e-3 * math.sqrt(20))
    with pytest.raises(ValueError, match="tolerance"):
        pole_of_inaccessibility(np.asarray(L_SHAPE, dtype=float), tolerance=0.0)


def test_deepest_point_of_a_non_convex_target_is_its_pole_not_its_centroid() -> None:
    ell = Target(polygon=L_SHAPE)
    a = math.sqrt(2) / (1 + math.sqrt(2))
    tol = 1e-3 * math.hypot(10, 10)
    np.testing.assert_allclose(ell.deepest_point, [a, a], atol=2 * tol)
    assert ell.margin(ell.deepest_point) == pytest.approx(a, abs=tol)
    assert ell.margin(ell.centroid) < 0  # the centroid would aim outside the target


@pytest.fixture(scope="module", params=["default", "suite-clamped"])
def case(request):
    """A scene (the default's disc target, a suite scene's polygon target), its simulator, the planner's
    settings, the plans made without aiming inside (seed 0), each of them deepened, and the planner's
    own result with aiming inside."""
    scene = Scene.default() if request.param == "default" else Scene.builtin(request.param)
    sim = Simulator(scene)
    planner = RrtPlanner(sim, PlannerSettings(3, 120.0))
    found = plan_candidates(scene, PlannerSettings(3, 120.0, aim_inside=False), seed=0, simulator=sim)
    rim = found.plans
    deep = [aim_inside_target(sim, p, planner.ranges) for p in rim]
    kept = plan_candidates(scene, PlannerSettings(3, 120.0, aim_inside=True), seed=0, simulator=sim)
    assert (kept.status, kept.iterations, kept.tree_size) == (found.status, found.iterations, found.tree_size)
    return scene, sim, planner, rim, deep, kept


def _check_within_ranges(sim: Simulator, planner: RrtPlanner, p: Plan) -> None:
    (lo, hi), m = planner.insertion_range, planner.max_command
    assert p.states[-1].success and not any(s.collided or s.exited for s in p.states)
    assert p.n_stages <= planner.max_stages and p.rigid == sim.rigid
    assert np.all((p.controls[:, 0] >= lo) & (p.controls[:, 0] <= hi))
    assert np.all(np.abs(p.controls[:, 1]) <= m)
    assert not any(s.clamped for s in p.states[1:])
    # Plans files re-simulate plans and refuse any that do not replay to their stored states.
    np.testing.assert_array_equal(Plan.from_controls(sim, p.controls).reduced, p.reduced)


def test_deepened_plans_end_deeper_and_stay_successes_within_the_ranges(case) -> None:
    scene, sim, planner, rim, deep, _ = case
    before = np.array([float(scene.target.margin(p.path[-1])) for p in rim])
    after = np.array([float(scene.target.margin(p.path[-1])) for p in deep])
    print(scene.name, "margins before", before.round(2), "after", after.round(2))
    # The claim: never shallower, and plans that stopped at the rim end deeper inside.
    assert np.all(after >= before) and after.mean() > before.mean()
    assert np.all(after <= float(scene.target.margin(scene.target.deepest_point)))
    for p in deep:
        _check_within_ranges(sim, planner, p)


def _clearance(scene: Scene, path: np.ndarray) -> float:
    """Nearest approach of a tip path's stage ends and chord midpoints to an obstacle or the tissue
    boundary, mm."""
    points = np.vstack([path, 0.5 * (path[1:] + path[:-1])])
    walls = [o.polygon for o in scene.obstacles] + [scene.tissue.polygon]
    return min(float(distance_to_boundary(points, np.asarray(w)).min()) for w in walls)


def test_deepened_tails_come_no_nearer_the_obstacles_than_what_they_replace(case) -> None:
    scene, _, _, rim, deep, _ = case
    for r, d in zip(rim, deep, strict=True):
        # The two may differ in length: compare the stages they share.
        same = [np.array_equal(a, b) for a, b in zip(r.controls, d.controls, strict=False)]
        keep = same.index(False) if False in same else min(r.n_stages, d.n_stages)
        print(
            scene.name,
            f"kept {keep} of {r.n_stages} stages; clearance of the rest "
            f"{_clearance(scene, r.path[keep:]):.2f} -> {_clearance(scene, d.path[keep:]):.2f} mm",
        )
        assert _clearance(scene, d.path[keep:]) >= _clearance(scene, r.path[keep:])


def test_rim_plans_end_where_the_tip_first_enters_the_target(case) -> None:
    """aim_inside=False: the final state is the first in the target, as before aiming existed."""
    _, _, _, rim, _, _ = case
    for p in rim:
        assert p.states[-1].success and not any(s.in_target for s in p.states[:-1])


def test_planner_keeps_deepened_plans_that_stay_distinct(case) -> None:
    """With aim_inside the planner still finds its plans, each a success within the ranges, and they
    stay ``min_path_distance`` (1 mm) apart after deepening."""
    scene, sim, planner, rim, deep, kept = case
    assert kept.status == "found" and len(kept.plans) == 3
    paths = [p.path for p in kept.plans]
    distances = [planning.path_distance(a, b) for i, a in enumerate(paths) for b in paths[i + 1 :]]
    print(
        scene.name,
        "kept margins",
        [round(float(scene.target.margin(p.path[-1])), 2) for p in kept.plans],
        "pairwise path distances",
        np.round(distances, 2),
    )
    assert min(distances) >= 1.0
    for p in kept.plans:
        _check_within_ranges(sim, planner, p)


def test_planner_deepens_the_plans_it_found_and_reproduces_by_seed(case) -> None:
    """With aim_inside the search is the one without (the fixture checks its iterations, tree and
    status), and its plans are the rim plans of the same seed deepened in turn, each kept apart from
    those before it; equal seeds give equal plans."""
    scene, sim, planner, rim, deep, kept = case
    # The planner tries the tails on its growing band: the same choices as with full steps, the
    # controls equal to round-off (they are steered from reduced states that carry it).
    np.testing.assert_allclose(kept.plans[0].controls, deep[0].controls, rtol=0, atol=1e-9)
    # The same search on a fresh band, then the deepening on that band as the planner does it: a band
    # grown in another order carries other round-off, enough to flip a near-tie between two tails.
    fresh = RrtPlanner(sim, PlannerSettings(3, 120.0, aim_inside=False))
    assert all(np.array_equal(p.controls, q.controls) for p, q in zip(fresh.solve(0).plans, rim, strict=True))
    expected: list[Plan] = []
    for p in rim:
        expected.append(
            aim_inside_target(
                sim,
                p,
                fresh.ranges,
                distinct_from=expected,
                min_path_distance=1.0,
                band=fresh.band,
            )
        )
    for p, q in zip(kept.plans, expected, strict=True):
        np.testing.assert_array_equal(p.controls, q.controls)
        np.testing.assert_array_equal(p.reduced, q.reduced)
    again = plan_candidates(scene, PlannerSettings(3, 120.0, aim_inside=True), seed=0, simulator=sim)
    for p, q in zip(again.plans, kept.plans, strict=True):
        np.testing.assert_array_equal(p.controls, q.controls)
        np.testing.assert_array_equal(p.reduced, q.reduced)


def test_deepening_keeps_away_from_the_plans_given(case) -> None:
    """A plan deepened next to its own deepened self ends elsewhere, at least min_path_distance from
    it, or comes back unchanged."""
    _, sim, planner, rim, deep, _ = case
    again = aim_inside_target(
        sim,
        rim[0],
        planner.ranges,
        distinct_from=[deep[0]],
        min_path_distance=1.0,
    )
    assert again is rim[0] or planning.path_distance(again.path, deep[0].path) >= 1.0
    assert again.n_stages != deep[0].n_stages or not np.array_equal(again.controls, deep[0].controls)


def test_aim_inside_false_never_deepens(monkeypatch, case) -> None:
    scene, sim, _, rim, _, _ = case

    def refuse(*args, **kwargs):
        raise AssertionError("aim_inside_target called with aim_inside=False")

    monkeypatch.setattr(planning, "aim_inside_target", refuse)
    again = plan_candidates(scene, PlannerSettings(1, 120.0, aim_inside=False), seed=0, simulator=sim).plans
    np.testing.assert_array_equal(again[0].controls, rim[0].controls)
    assert PlannerSettings(1, 1.0).aim_inside is True  # on by default (issue 14)
    with pytest.raises(AssertionError, match="aim_inside=False"):
        plan_candidates(scene, PlannerSettings(1, 120.0, aim_inside=True), seed=0, simulator=sim)


def test_rigid_plans_deepen_in_the_rigid_model(scene: Scene) -> None:
    rigid = Simulator(scene, rigid=True)
    planner = RrtPlanner(rigid, PlannerSettings(1, 120.0))
    rim = plan_candidates(
        scene, PlannerSettings(1, 120.0, aim_inside=False), seed=1, simulator=rigid, rigid=True
    ).plans[0]
    deep = aim_inside_target(rigid, rim, planner.ranges)
    assert deep.rigid and deep.states[-1].success
    assert float(scene.target.margin(deep.path[-1])) > float(scene.target.margin(rim.path[-1]))
    np.testing.assert_array_equal(Plan.from_controls(rigid, deep.controls).reduced, deep.reduced)


def test_a_plan_at_max_stages_only_changes_within_them(case) -> None:
    _, sim, planner, rim, _, _ = case
    p = rim[0]
    deep = aim_inside_target(sim, p, planner.ranges._replace(max_stages=p.n_stages), tail_stages=0)
    assert deep is p  # no stage may be added and none replaced
    shorter = aim_inside_target(sim, p, planner.ranges._replace(max_stages=p.n_stages))
    assert shorter.n_stages <= p.n_stages


@pytest.mark.parametrize(
    "change, match",
    [
        ({"insertion_range": (0.5, 2.8)}, "insertion_range"),
        ({"insertion_range": (2.8, 1.2)}, "insertion_range"),
        ({"max_command": 1.5}, "max_command"),
        ({"max_stages": 3}, "max_stages"),
        ({"tail_stages": -1}, "tail_stages"),
    ],
)
def test_bad_arguments_are_value_errors(case, change, match) -> None:
    _, sim, planner, rim, _, _ = case
    args = {"tail_stages": 2, **change}
    ranges = planner.ranges._replace(**{k: args.pop(k) for k in ControlRanges._fields if k in args})
    with pytest.raises(ValueError, match=match):
        aim_inside_target(sim, rim[0], ranges, **args)


def test_a_plan_that_is_not_a_success_is_refused(case) -> None:
    _, sim, planner, rim, _, _ = case
    short = Plan.from_controls(sim, rim[0].controls[:-1])
    with pytest.raises(ValueError, match="plan: its final state is not a success"):
        aim_inside_target(sim, short, planner.ranges)
    with pytest.raises(ValueError, match="aim_inside"):
        PlannerSettings(1, 1.0, aim_inside="yes")  # type: ignore[arg-type]


#: docs/experiments.md ("Plans that aim inside the target"): on the default scene the planner's first
#: 8 plans (seed 0) deepened validate +15.6 points better than the same plans stopped at the rim
#: (2,000 closed-loop runs each with common random numbers, seed 1, tissue-frame imaging, persistent).
DEFAULT_SCENE_GAIN = 0.156
STUDY_RUNS = 2000
#: Runs per plan here (seed 2, not the study's): the paired gain's se is about 0.5 points.
GAIN_RUNS = 500


@pytest.mark.slow
def test_aiming_inside_gains_what_the_docs_say_on_the_default_scene() -> None:
    """The aim-inside gain on the default scene: tests/planned.py's deepened candidates against the
    planner's rim plans of the same seed (aim_inside=False, the same search before the deepening),
    each with its persistent tissue-frame controller, GAIN_RUNS closed-loop runs of each pair on the
    same seed (common random numbers, so the paired difference carries little of each rate's noise).
    The mean gain over the 8 within DEFAULT_SCENE_GAIN ± Z_TEST sd, the sd combining this run's
    paired se and the study's (scaled from it to STUDY_RUNS): a gain off the docs' by about 2.6
    points (printed: (Z_TEST + Z_POWER) sd) fails with 90% power, and no gain at all certainly. Each
    plan's change no worse than −Z_TEST of its se (the docs: none worse)."""
    from needle_py.estimation.controller import design_controller
    from needle_py.estimation.linearization import linearize
    from needle_py.validation.montecarlo import monte_carlo
    from planned import first_candidates, first_controllers
    from stats import Z_POWER, Z_TEST

    scene, sim, deep = first_candidates("default", 8)  # planned once per test run
    rim = plan_candidates(scene, PlannerSettings(8, 120.0, aim_inside=False), seed=0, simulator=sim)
    assert rim.status == "found" and len(rim.plans) == 8
    gains, variances = [], []
    for a, b, cb in zip(rim.plans, deep, first_controllers("default", 8), strict=True):
        ca = design_controller(linearize(sim, a), scene, "persistent")
        d = monte_carlo(sim, b, cb, GAIN_RUNS, seed=2).success.astype(float) - monte_carlo(
            sim, a, ca, GAIN_RUNS, seed=2
        ).success.astype(float)
        gains.append(d.mean())
        variances.append(d.var(ddof=1) / GAIN_RUNS)
        assert d.mean() >= -Z_TEST * math.sqrt(variances[-1]), f"plan {len(gains) - 1} got worse"
    gain = float(np.mean(gains))
    se = math.sqrt(sum(variances)) / len(gains)
    sd = se * math.sqrt(1 + GAIN_RUNS / STUDY_RUNS)
    print(
        f"\naim inside, default scene: gain {100 * gain:+.1f} points (docs {100 * DEFAULT_SCENE_GAIN:+.1f}; "
        f"sd {100 * sd:.2f}, detectable off by {100 * (Z_TEST + Z_POWER) * sd:.1f}); per plan "
        f"{np.round(100 * np.array(gains), 1)}"
    )
    assert abs(gain - DEFAULT_SCENE_GAIN) <= Z_TEST * sd
