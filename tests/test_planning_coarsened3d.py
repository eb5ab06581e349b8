"""The 3-D planner's coarsened tissue (PlannerSettings.coarsening, issue 29 item 1): the search solves
the tissue on cubes k times larger that cover the scene's, the tissue still ends where the scene's
mesh does, and only plans that succeed when replayed in the scene's own tissue are kept."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

import needle_py._core as _core
from needle_py.planning import PlannerSettings, RrtPlanner
from needle_py.planning.planner import search_plans
from needle_py.planning.planner3 import Plan3, RrtPlanner3
from needle_py.tissue import Scene
from needle_py.tissue.mesh3d import LabelVolume, mesh_from_masks
from needle_py.tissue.scene3 import Scene3
from needle_py.tissue.simulator import Simulator, Simulator3

nib = pytest.importorskip("nibabel")

BALL_RADIUS = 26.0


def _ball(tmp_path: Path) -> Path:
    """A ball of tissue, radius 26 mm about (32, 32, 32), on a 1 mm grid, as a NIfTI mask."""
    ijk = np.indices((64, 64, 64)).transpose(1, 2, 3, 0) + 0.5
    mask = np.linalg.norm(ijk - 32.0, axis=-1) <= BALL_RADIUS
    path = tmp_path / "ball.nii.gz"
    nib.save(nib.Nifti1Image(mask.astype(np.int16), np.eye(4)), str(path))
    return path


def _ball_scene(tmp_path: Path) -> Scene3:
    """The ball entered on its surface along +x through its centre, a target at the centre."""
    d = Scene3.builtin("block3d").to_dict()
    d.update(
        name="ball", obstacles=[], target={"name": "target", "center": [32.0, 32.0, 32.0], "radius": 4.0}
    )
    d["tissue"] = {**d["tissue"], "masks": [str(_ball(tmp_path))]}
    for key in ("lo", "hi"):
        d["tissue"].pop(key)
    d["needle"] = {**d["needle"], "entry": [32.0 - BALL_RADIUS + 1.0, 32.0, 32.0]}
    return Scene3.from_dict(d)


def _cube_indices(points: np.ndarray, origin: np.ndarray, h: float) -> set[tuple[int, ...]]:
    return {tuple(c) for c in np.floor((points - origin) / h + 1e-9).astype(int)}


def test_a_coarsened_mesh_covers_the_tissue_in_whole_cubes_of_its_cubes() -> None:
    """Every cube of the fine mesh lies in a cube of the coarse one (the coarse mesh covers it), every
    coarse cube holds a fine cube (nothing added beyond), and the coarse mesh is conforming and
    positive. A box coarsened is the same box. Fault: coarse cubes kept only where all their cubes
    are tissue (the first assertion)."""
    centre = np.array([20.0, 20.0, 20.0])
    ijk = np.indices((40, 40, 40)).transpose(1, 2, 3, 0) + 0.5
    tissue = LabelVolume(np.linalg.norm(ijk - centre, axis=-1) <= 15.0, np.eye(4), "ball")
    h, k = 3.0, 2
    fine, coarse = mesh_from_masks(tissue, h), mesh_from_masks(tissue, h, coarsening=k)
    origin = tissue.world_bounds()[0]
    fine_cubes = _cube_indices(fine.nodes[fine.tetrahedra].mean(axis=1), origin, h)
    coarse_cubes = _cube_indices(coarse.nodes[coarse.tetrahedra].mean(axis=1), origin, k * h)
    assert {tuple(np.array(c) // k) for c in fine_cubes} <= coarse_cubes
    assert coarse_cubes <= {tuple(np.array(c) // k) for c in fine_cubes}
    a = coarse.nodes[coarse.tetrahedra]
    volumes = np.einsum("ij,ij->i", np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]), a[:, 3] - a[:, 0]) / 6
    assert np.all(volumes > 0)
    assert volumes.sum() == pytest.approx(len(coarse_cubes) * (k * h) ** 3, rel=1e-12)
    assert len(coarse_cubes) < len(fine_cubes) / 4
    block = Scene3.builtin("block3d")
    box = block.tissue_mesh(coarsening=2)
    np.testing.assert_allclose(box.nodes.min(0), block.tissue.lo)
    np.testing.assert_allclose(box.nodes.max(0), block.tissue.hi)
    assert box.n_tetrahedra * 8 == pytest.approx(block.tissue_mesh().n_tetrahedra, rel=0.3)


def test_the_coarsened_tissue_ends_where_the_scenes_does(tmp_path) -> None:
    """On the ball, points of the coarse mesh beyond the scene's mesh are outside the coarsened
    simulator's tissue, and a straight insertion through the ball exits at the stage it exits in the
    scene's tissue. Fault: the coarse mesh without its domain (built here) holds those points and
    runs on past the scene's far side."""
    scene = _ball_scene(tmp_path)
    fine, coarse = Simulator3(scene), Simulator3(scene, coarsening=2)
    nodes, tets, fixed, config = scene.simulator_inputs(coarsening=2)
    assert "domain" in config
    bare = _core.Simulator3(
        nodes, tets, fixed, {k: v for k, v in config.items() if k not in ("rigid", "domain")}
    )
    assert len(coarse.tetrahedra) < len(fine.tetrahedra) / 4
    line = np.c_[np.linspace(0.0, 64.0, 641), np.full(641, 32.0), np.full(641, 32.0)]
    in_fine, in_coarse, on_bare = (s.regions_at(line)[0] for s in (fine, coarse, bare))
    np.testing.assert_array_equal(in_coarse, in_fine)
    assert np.any(on_bare & ~in_fine), "the coarse mesh reaches beyond the scene's on this line"
    controls = np.tile([2.0, 0.0, 0.0], (30, 1))

    def first_exit(states: list) -> int:
        return next(k for k, st in enumerate(states) if st.exited)

    fine_exit = first_exit(fine.rollout(fine.initial_state(), controls))
    assert first_exit(coarse.rollout(coarse.initial_state(), controls)) == fine_exit
    bare_states = bare.rollout(bare.initial_state(), controls)
    assert not bare_states[fine_exit].exited


@pytest.fixture(scope="module")
def coarsened_search():
    """The built-in block in 10 mm cubes, searched in 20 mm ones."""
    d = Scene3.builtin("block3d").to_dict()
    d["tissue"]["element_size"] = 10.0
    sim = Simulator3(Scene3.from_dict(d))
    settings = PlannerSettings(
        n_plans=2, time_budget_s=None, max_iterations=6000, max_tree_iterations=1000, aim_inside=False,
        coarsening=2,
    )  # fmt: skip
    planner = RrtPlanner3(sim, settings)
    return sim, planner, planner.solve(0)


def test_a_coarsened_search_keeps_plans_of_the_scenes_own_tissue(coarsened_search) -> None:
    """The plans are the scene's: their states replay bit for bit in the scene's tissue and succeed
    there, while the search stepped on the coarse mesh."""
    sim, planner, result = coarsened_search
    assert planner.search_sim.coarsening == 2 and planner.band is not None
    assert len(planner.search_sim.tetrahedra) < len(sim.tetrahedra) / 4
    assert result.plans, result.message
    for plan in result.plans:
        again = Plan3.from_controls(sim, plan.controls)
        np.testing.assert_array_equal(again.path, plan.path)
        assert plan.states[-1].success
        assert plan.states[-1].displacements.shape == (len(sim.nodes), 3)


def test_a_plan_failing_in_the_scenes_tissue_is_refused(coarsened_search) -> None:
    """A plan whose replay misses the target is None from a coarsened search's ``exact_plan`` (a plan
    from a search in the scene's own tissue), and the search loop counts it and starts a fresh tree.
    Fault: ``exact_plan`` keeping every replay."""
    sim, planner, _ = coarsened_search
    short = np.tile([2.0, 0.0, 0.0], (3, 1))
    assert planner.exact_plan(short) is None
    own = RrtPlanner3(sim, PlannerSettings(n_plans=1, time_budget_s=None, max_iterations=10))
    assert isinstance(own.exact_plan(short), Plan3)

    class Search:
        iterations, trees = 0, 0

        def run(self, limit, seconds):
            self.iterations += 1
            return short, np.zeros((4, 3)) + self.iterations

        def new_tree(self):
            self.trees += 1

    search = Search()
    replies = iter([None, "plan"])
    plans, first, rejected = search_plans(
        search, PlannerSettings(n_plans=1, time_budget_s=None, max_iterations=10), 0.0,
        lambda controls: next(replies), lambda path, kept: True,
    )  # fmt: skip
    assert (plans, rejected, search.trees) == (["plan"], 1, 2) and first is not None


def test_coarsening_is_refused_where_it_cannot_apply(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"^coarsening: "):
        PlannerSettings(n_plans=1, time_budget_s=1.0, coarsening=0)
    with pytest.raises(ValueError, match=r"^coarsening: 3-D only"):
        RrtPlanner(
            Simulator(Scene.builtin("small")), PlannerSettings(n_plans=1, time_budget_s=1.0, coarsening=2)
        )
    mesh = Scene3.builtin("block3d").tissue_mesh()
    import meshio

    path = tmp_path / "block.vtu"
    meshio.write(str(path), meshio.Mesh(mesh.nodes, [("tetra", mesh.tetrahedra)]))
    d = Scene3.builtin("block3d").to_dict()
    d["tissue"] = {k: v for k, v in d["tissue"].items() if k not in ("lo", "hi", "element_size")} | {
        "mesh": str(path)
    }
    with pytest.raises(ValueError, match=r"^coarsening: a tissue read from a mesh file"):
        Simulator3(Scene3.from_dict(d), coarsening=2)


def test_a_coarsened_simulator_pickles_with_its_coarsening(coarsened_search) -> None:
    _, planner, _ = coarsened_search
    restored = pickle.loads(pickle.dumps(planner.search_sim))
    assert restored.coarsening == 2
    np.testing.assert_array_equal(restored.tetrahedra, planner.search_sim.tetrahedra)
    state = restored.rollout(restored.initial_state(), [[2.0, 0.0, 0.0]])[-1]
    planner.search_sim.step(state, [2.0, 0.0, 0.0])  # accepted: the same simulator id


def test_the_plan_command_takes_coarsening_for_3d_scenes_only(tmp_path, capsys) -> None:
    from needle_py.apps.cli import main

    assert main(["plan", "small", "--coarsening", "2", "-o", str(tmp_path / "p.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("needle-plan: error: --coarsening: only for 3-D scenes") and "\n" not in err
    assert main(["plan", "block3d", "--coarsening", "0", "-o", str(tmp_path / "p.npz")]) == 2
    assert "coarsening" in capsys.readouterr().err
