"""The 3-D simulator (model §14) from Python: a slab held in z is the 2-D plane-strain simulator, the
pickle round trip is bit-for-bit, obstacles and the target are read from their closed surfaces, and
bad input is refused naming its field. The analytic needle checks (circle, Webster's helix) and the
codec's corruption checks are the core's own tests (``cargo test``: ``sim3``)."""

from __future__ import annotations

import os
import pickle
import re
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from needle_py import Scene, Simulator, _core
from needle_py.tissue.mesh3d import cubes_to_tetrahedra

W, H = 60.0, 40.0
E, NU, MU, FC, RC = 0.04, 0.45, 0.002, 0.05, 3.0
KAPPA = 1 / 60
TARGET = (45.0, 22.0)
# The 2-D needle's frame in 3-D: tangent +x, bevel (first column) +y, second column +z.
PLANAR_FRAME = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def scene_2d(h: float) -> Scene:
    s = Scene.default().to_dict()
    s["tissue"].update(polygon=[[0, 0], [W, 0], [W, H], [0, H]], element_size=h, fixed_edges=[1])
    s["needle"].update(entry=[0.0, H / 2], heading=0.0, kernel_radius=RC, friction=MU, cutting_force=FC)
    s["obstacles"] = []
    s["target"] = {"center": list(TARGET), "radius": 2.0}
    return Scene.from_dict(s)


def grid_2d(h: float) -> tuple[np.ndarray, np.ndarray]:
    """The W x H rectangle in h-squares, each cut along one diagonal."""
    nx, ny = round(W / h), round(H / h)
    x, y = np.meshgrid(np.linspace(0, W, nx + 1), np.linspace(0, H, ny + 1), indexing="ij")
    nodes = np.column_stack([x.ravel(), y.ravel()])
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    a = (i * (ny + 1) + j).ravel()
    b, c, d = a + ny + 1, a + ny + 2, a + 1
    return nodes, np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def config(thickness: float = 0.0, **changes: object) -> dict[str, object]:
    """The 3-D needle and parameters of :func:`scene_2d`, its loads per unit thickness times the slab's."""
    t = thickness
    c: dict[str, object] = {
        "entry": [0.0, H / 2, t / 2],
        "frame": PLANAR_FRAME.copy(),
        "max_curvature": KAPPA,
        "insertion_min": 1.0,
        "insertion_max": 3.0,
        "kernel_radius": RC,
        "nominal": {
            "youngs_modulus": E,
            "poisson_ratio": NU,
            "friction": MU * t,
            "cutting_force": FC * t,
            "insertion_error": 0.0,
            "curvature_error_1": 0.0,
            "curvature_error_2": 0.0,
        },
        "obstacles": [],
        "target": {"sphere": ([TARGET[0], TARGET[1], t / 2], 2.0)},
    }
    c.update(changes)
    return c


def slab(h: float, t: float, **changes: object) -> _core.Simulator3:
    """The W x H x t slab, one layer of h x h x t cubes, held at x = W and in z everywhere (plane strain:
    every node lies on a z face)."""
    nx, ny = round(W / h), round(H / h)
    nodes, tets, _ = cubes_to_tetrahedra(
        np.ones((nx, ny, 1), bool), np.zeros(3), np.array([W / nx, H / ny, t])
    )
    far = np.flatnonzero(np.isclose(nodes[:, 0], W))
    fixed = np.unique(np.concatenate([3 * np.arange(len(nodes)) + 2, 3 * far, 3 * far + 1]))
    return _core.Simulator3(
        np.asarray(nodes, float), np.asarray(tets, np.int64), fixed.astype(np.int64), config(t, **changes)
    )


def block(h: float = 10.0, rigid: bool = True, **changes: object) -> _core.Simulator3:
    """A 60 x 40 x 40 mm block held at x = 60, entered at the middle of x = 0."""
    n = np.round(np.array([W, H, H]) / h).astype(int)
    nodes, tets, _ = cubes_to_tetrahedra(np.ones(tuple(n), bool), np.zeros(3), np.array([W, H, H]) / n)
    far = np.flatnonzero(np.isclose(nodes[:, 0], W))
    fixed = np.sort(np.concatenate([3 * far, 3 * far + 1, 3 * far + 2]))
    base = config(1.0, entry=[0.0, H / 2, H / 2], target={"sphere": ([45.0, 20.0, 20.0], 3.0)})
    base.update(changes)
    return _core.Simulator3(
        np.asarray(nodes, float), np.asarray(tets, np.int64), fixed.astype(np.int64), base, rigid=rigid
    )


def cuboid(lo: list[float], hi: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box as 12 outward triangles."""
    corner = np.array([[[lo, hi][(i >> k) & 1][k] for k in range(3)] for i in range(8)], float)
    quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    tris = [[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads]
    return corner, np.array(tris, np.int64)


def test_a_slab_held_in_z_is_the_2d_simulator_within_mesh_error() -> None:
    """Plane strain is a slab with u_z = 0: the 3-D tip path follows the 2-D one, the tissue's drag of
    the tip and the target's displacement included, far inside the 2-D simulator's own mesh error.
    (Measured: 0.011 mm apart on a tip dragged 2.4 mm, against 0.39 mm between h = 2 and h = 1 in 2-D.)"""
    h, t, stages = 2.0, 0.5, 20
    two = {hh: Simulator(scene_2d(hh), mesh=grid_2d(hh)) for hh in (h, h / 2)}
    path2 = {hh: s.rollout(s.initial_state(), [[2.0, 0.5]] * stages) for hh, s in two.items()}
    s3 = slab(h, t)
    path3 = s3.rollout(s3.initial_state(), np.array([[2.0, 0.5, 0.0]] * stages))
    tip2 = np.array([y.tip_pose[:2] for y in path2[h]])
    tip3 = np.array([y.tip_world for y in path3])
    mesh_error = np.abs(tip2[-1] - path2[h / 2][-1].tip_pose[:2]).max()
    drag = np.linalg.norm(tip2[-1] - path2[h][-1].tip_material)
    assert np.abs(tip3[:, 2] - t / 2).max() < 1e-12, "a slab held in z stays in its plane"
    assert np.abs(tip3[:, :2] - tip2).max() < 0.1 * mesh_error
    assert np.abs(tip3[:, :2] - tip2).max() < 0.02 * drag
    # The world heading of the channel.
    heading3 = np.arctan2(path3[-1].direction_world[1], path3[-1].direction_world[0])
    assert abs(heading3 - path2[h][-1].tip_pose[2]) < 0.01 * abs(path2[h][-1].tip_pose[2])
    # The tissue's displacement at the target: the grid node of both meshes nearest it, the slab's two faces averaged.
    u2 = path2[h][-1].displacements
    nodes2 = two[h].nodes
    k2 = int(np.argmin(np.linalg.norm(nodes2 - TARGET, axis=1)))
    nodes3 = s3.nodes
    at = np.flatnonzero(np.linalg.norm(nodes3[:, :2] - nodes2[k2], axis=1) < 1e-9)
    assert len(at) == 2
    u3 = path3[-1].displacements[at, :2].mean(axis=0)
    assert np.linalg.norm(u3 - u2[k2]) < 0.03 * np.linalg.norm(u2[k2])


def test_the_slab_check_sees_a_wrong_load() -> None:
    """The check above is not loose: a cutting force 10% too large in 3-D moves the tip beyond it."""
    h, t, stages = 2.0, 0.5, 20
    two = Simulator(scene_2d(h), mesh=grid_2d(h))
    tip2 = two.rollout(two.initial_state(), [[2.0, 0.5]] * stages)[-1].tip_pose[:2]
    nominal = dict(config(t)["nominal"])  # type: ignore[call-overload]
    nominal["cutting_force"] *= 1.1
    s3 = slab(h, t, nominal=nominal)
    tip3 = s3.rollout(s3.initial_state(), np.array([[2.0, 0.5, 0.0]] * stages))[-1].tip_world[:2]
    assert np.abs(tip3 - tip2).max() > 0.02


def test_states_pickle_bit_for_bit_and_refuse_corruption_and_other_simulators() -> None:
    sim = block(h=6.0, rigid=False)
    states = sim.rollout(sim.initial_state(), np.array([[3.0, 0.4, -0.3]] * 4))
    y = states[-1]
    back = pickle.loads(pickle.dumps(y))
    assert back == y
    assert back.tip_world.tobytes() == y.tip_world.tobytes()
    assert back.displacements.tobytes() == y.displacements.tobytes()
    assert sim.step(back, np.array([2.0, 0.0, 0.0])) == sim.step(y, np.array([2.0, 0.0, 0.0]))
    data = bytearray(y.__reduce__()[1][0])
    data[len(data) // 2] ^= 1
    with pytest.raises(ValueError, match="state: .*checksum"):
        _core.State3._from_bytes(bytes(data))
    with pytest.raises(ValueError, match="state: .*different simulator"):
        block(h=6.0, rigid=True).step(y, np.array([2.0, 0.0, 0.0]))


def rollout_and_band(s: _core.Simulator3) -> tuple[Any, bytes]:
    """A full rollout's last state and the tips of a condensed rollout on the band around it (whose
    compliance is solved in parallel blocks of columns)."""
    controls = np.array([[3.0, 0.4, -0.3]] * 4)
    y = s.rollout(s.initial_state(), controls)[-1]
    band = s.condensed_band(y.shaft_material(), np.empty((0, 3)), 2.0)
    tips, frames, _ = s.condensed_rollout(s.initial_state(), controls * [1.01, 1.0, 1.0], band)
    return y, tips.tobytes() + frames.tobytes()


def test_the_same_run_at_any_thread_count() -> None:
    """One rollout and one on a condensed band, here and in a process whose pool has one thread: the
    same bytes."""
    code = (
        "import pickle, sys, numpy as np; sys.path[:0] = [sys.argv[1]]; import test_sim3d as t; "
        "sys.stdout.buffer.write(pickle.dumps(t.rollout_and_band(t.block(h=6.0, rigid=False))))"
    )
    mine = pickle.dumps(rollout_and_band(block(h=6.0, rigid=False)))
    env = dict(os.environ, RAYON_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, "-c", code, os.path.dirname(__file__)], env=env, capture_output=True, check=True
    ).stdout
    assert out == mine


def test_a_condensed_rollout_is_the_full_one_run_by_run() -> None:
    """On the band around a plan's shaft (model §11, §14) a rollout with other parameters and controls
    than the plan's, as a Monte-Carlo run draws them, has the full rollout's tips and frames to
    round-off; one that strays beyond the band's margin rebuilds its field and still equals it."""
    sim = block(h=6.0, rigid=False)
    plan = np.array([[3.0, 0.4, -0.3]] * 8)
    y0 = sim.initial_state()
    path = sim.rollout(y0, plan)[-1].shaft_material()
    band = sim.condensed_band(path, np.empty((0, 3)), 2.0)
    n_free = 3 * len(sim.nodes) - len(sim.fixed_dofs)
    assert 0 < band.dofs < n_free
    for k, (scale, error) in enumerate([(1.0, 0.0), (1.3, 3e-4), (0.7, -4e-4)]):
        s = sim.nominal.copy()
        s[0] *= scale
        s[5:] = [error, -error]
        controls = plan * [1.0 + 0.01 * k, 0.97, 1.02]
        full = sim.rollout(y0, controls, s[None, :])
        tips, frames, fell_back = sim.condensed_rollout(y0, controls, band, s[None, :])
        assert not fell_back, k
        moved = np.abs(full[-1].tip_world - full[-1].tip_material).max()
        assert moved > 0.05, f"run {k}: the tissue moved the tip {moved:.3g} mm"
        np.testing.assert_allclose(tips, [y.tip_material for y in full], rtol=0, atol=1e-10)
        np.testing.assert_allclose(frames, [y.frame for y in full], rtol=0, atol=1e-10)
    stray = np.array([[3.0, -1.0, 0.0]] * 8)
    tips, _, fell_back = sim.condensed_rollout(y0, stray, band)
    assert fell_back
    np.testing.assert_allclose(tips, [y.tip_material for y in sim.rollout(y0, stray)], rtol=0, atol=1e-10)


def test_a_condensed_band_refuses_bad_input_naming_its_field() -> None:
    sim = block(h=10.0, rigid=False)
    path = np.array([[0.0, 20.0, 20.0], [30.0, 20.0, 20.0]])
    with pytest.raises(ValueError, match="band_width"):
        sim.condensed_band(path, np.empty((0, 3)), 0.0)
    with pytest.raises(ValueError, match="path"):
        sim.condensed_band(path[:, :2], np.empty((0, 3)), 2.0)
    with pytest.raises(ValueError, match="band.path"):
        sim.condensed_band(np.full((1, 3), np.nan), np.empty((0, 3)), 2.0)
    band = sim.condensed_band(path, np.empty((0, 3)), 2.0)
    other = block(h=12.0, rigid=False)
    with pytest.raises(ValueError, match="band: was set up for a different simulator"):
        other.condensed_rollout(other.initial_state(), np.array([[3.0, 0.0, 0.0]]), band)
    with pytest.raises(ValueError, match="rigid"):
        block(h=10.0, rigid=True).condensed_band(path, np.empty((0, 3)), 2.0)


def test_obstacles_and_the_target_are_read_from_their_surfaces() -> None:
    """A box across the straight path is hit at the stage whose cut enters it; the target sphere is
    reached by the straight needle; a box beside the path is not hit."""
    across = cuboid([20.0, 15.0, 15.0], [24.0, 25.0, 25.0])
    beside = cuboid([20.0, 30.0, 15.0], [24.0, 35.0, 25.0])
    sim = block(obstacles=[beside, across])
    path = sim.rollout(sim.initial_state(), np.array([[3.0, 0.0, 0.0]] * 16))
    hit = [y.stage for y in path if y.collided]
    assert path[-1].collision_obstacle == 1
    # The cut from 18 to 21 mm (stage 7 → 8) is the first to enter the box at x = 20.
    assert hit[0] == 7 and path[-1].collision_stage == 6
    assert path[15].reached and path[15].in_target and not path[15].exited
    assert not path[-1].success  # collided
    clear = block(obstacles=[beside])
    y = clear.rollout(clear.initial_state(), np.array([[3.0, 0.0, 0.0]] * 15))[-1]
    assert y.success and y.in_target
    out = clear.rollout(clear.initial_state(), np.array([[3.0, 0.0, 0.0]] * 21))[-1]
    assert out.exited and not out.success


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"frame": np.eye(3) * 2.0}, "needle.frame"),
        ({"frame": np.eye(2)}, "frame"),
        ({"entry": [-5.0, 20.0, 20.0]}, "needle.entry"),
        ({"entry": [0.0, 20.0]}, "entry"),
        ({"max_curvature": -1.0}, "needle.max_curvature"),
        ({"insertion_min": 4.0}, "needle.insertion_min"),
        ({"target": {"sphere": ([1.0, 2.0, 3.0], 0.0)}}, "target.radius"),
        ({"target": {"cube": 1}}, "target"),
        ({"obstacles": [(np.zeros((3, 3)), np.array([[0, 1, 2]]))]}, "obstacles[0]"),
        ({"obstacles": [(np.zeros((3, 3)), np.array([[0, 1, 7]]))]}, "obstacles[0].triangles"),
        ({"nominal": {"youngs_modulus": 1.0}}, "nominal.poisson_ratio"),
        ({"kernel_radius": None}, "kernel_radius"),
    ],
)
def test_bad_configurations_name_their_field(change: dict[str, object], field: str) -> None:
    with pytest.raises(ValueError, match="^" + re.escape(field) + ": "):
        block(**change)


def test_bad_steps_name_their_field() -> None:
    sim = block()
    y = sim.initial_state()
    with pytest.raises(ValueError, match="^u: "):
        sim.step(y, np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="^u: "):
        sim.step(y, np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"^s\.curvature_error_2: "):
        sim.step(y, np.array([1.0, 0.0, 0.0]), np.array([E, NU, MU, FC, 0.0, 0.0, np.inf]))
    with pytest.raises(ValueError, match="^s: "):
        sim.rollout(y, np.array([[1.0, 0.0, 0.0]]), np.zeros((1, 6)))
    # Clamped: |c| onto the unit disc, δ into its bounds.
    z = sim.step(y, np.array([9.0, 3.0, 4.0]))
    assert z.clamped and np.allclose(z.control, (3.0, 0.6, 0.8))


# --- the facade, its files and the command line ---------------------------------------------------------


@pytest.fixture(scope="module")
def block3d() -> Any:
    """The built-in 3-D scene's simulator (27,000 tetrahedra) and a 6-stage rollout on it."""
    from needle_py.tissue import Scene3, Simulator3

    sim = Simulator3(Scene3.builtin("block3d"))
    return sim, sim.rollout(sim.initial_state(), [[4.0, 0.3, 0.6]] * 6)


def test_sphere_surfaces_are_closed_outward_and_on_the_sphere() -> None:
    from needle_py.tissue import sphere_surface

    v, t = sphere_surface([1.0, 2.0, 3.0], 4.0)
    assert len(t) == 320 and np.allclose(np.linalg.norm(v - [1.0, 2.0, 3.0], axis=1), 4.0)
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    assert (np.unique(edges, axis=0, return_counts=True)[1] == 2).all(), "every edge in two triangles"
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    volume = np.einsum("ij,ij->i", a - [1.0, 2.0, 3.0], np.cross(b - a, c - a)).sum() / 6
    assert 0.95 * 4 / 3 * np.pi * 64 < volume < 4 / 3 * np.pi * 64, "outward, inscribed"


def test_the_facade_reads_the_field_where_the_tissue_carried_it(block3d: Any) -> None:
    """At a node φ(X) = X + U(X) exactly; the target's surface is the scene's sphere."""
    sim, states = block3d
    y = states[-1]
    k = np.array([7, 1000, 4321])
    assert np.allclose(sim.world_points(y, sim.nodes[k]), sim.nodes[k] + y.displacements[k], atol=1e-12)
    assert np.abs(y.displacements).max() > 0.05, "the insertion moved the tissue"
    centre, radius = sim.target_center, sim.target_radius
    v, _ = sim.surfaces()[-1]
    assert np.allclose(np.linalg.norm(v - centre, axis=1), radius)
    assert len(sim.surfaces()) == 3  # two vessels and the target
    with pytest.raises(ValueError, match="^u: "):
        sim.step(y, [1.0, 0.0])
    with pytest.raises(ValueError, match="^controls: "):
        sim.rollout(y, [[1.0, 0.0]])


def test_a_vtk_series_paraview_and_slicer_read(block3d: Any, tmp_path: Any) -> None:
    meshio = pytest.importorskip("meshio")
    from needle_py.output import write_vtk_series

    sim, states = block3d
    pvd = write_vtk_series(sim, states, tmp_path)
    tissue = meshio.read(tmp_path / "insertion_tissue_0006.vtu")
    u = states[-1].displacements
    assert np.allclose(tissue.points, sim.nodes + u)
    assert np.allclose(tissue.point_data["displacement_magnitude"], np.linalg.norm(u, axis=1))
    assert (tissue.cells_dict["tetra"] == sim.tetrahedra).all()
    needle = meshio.read(tmp_path / "insertion_needle_0006.vtu")
    assert np.allclose(needle.points, states[-1].shaft_world()) and len(needle.cells_dict["line"]) == 6
    surfaces = meshio.read(tmp_path / "insertion_surfaces_0006.vtu")
    assert set(np.unique(surfaces.point_data["surface"])) == {0, 1, 2}
    text = pvd.read_text()
    assert text.count("<DataSet ") == 3 * len(states) and 'timestep="6"' in text
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no temporary file left"


def test_simulate_on_a_3d_scene_writes_its_series_and_figure(tmp_path: Any) -> None:
    controls = tmp_path / "controls.txt"
    np.savetxt(controls, [[4.0, 0.0, 0.8]] * 5)
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "needle_py",
            "simulate",
            "block3d",
            "--rigid",
            "--controls",
            str(controls),
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "outcome: " in run.stdout and (tmp_path / "out" / "vtk" / "insertion.pvd").is_file()
    assert (tmp_path / "out" / "simulation.png").stat().st_size > 10_000
    np.savetxt(controls, [[4.0, 0.0]] * 5)
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "needle_py",
            "simulate",
            "block3d",
            "--controls",
            str(controls),
            "--out",
            str(tmp_path / "bad"),
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "(insertion mm, c1, c2)" in bad.stderr
