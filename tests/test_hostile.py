"""Hostile input, round two (issue 32): malformed user Systems, pickles, schedulers, mesh files,
label images and NIfTI, sizes and messages — each a one-line ValueError naming the field before
any long work, never a silent wrong number. Every test here is fast (well under a second or two)."""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest

from needle_py.contract import Outcome, check_system
from needle_py.validation.montecarlo import monte_carlo
from system_cases import STRAIGHT, PointRobot

# -- 1. a malformed System: Outcome fields, with_reduced, determinism, picklable states


class _OutcomeOf(PointRobot):
    """A point robot whose outcome fields are replaced by ``fields`` (a function of the good one)."""

    def __init__(self, fields) -> None:
        super().__init__()
        self._fields = fields

    def outcome(self, y):
        return Outcome(*self._fields(super().outcome(y)))


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        (lambda o: (str(o.collided), "False", str(o.reached), o.obstacle), "collided = 'False'"),
        (lambda o: (None, o.exited, o.reached, o.obstacle), "collided = None"),
        (lambda o: (o.collided, float("nan"), o.reached, o.obstacle), "exited = nan"),
        (lambda o: (o.collided, o.exited, 0.7, o.obstacle), "reached = 0.7"),
        (lambda o: (o.collided, o.exited, o.reached, float("nan")), "obstacle = nan"),
        (lambda o: (o.collided, o.exited, o.reached, -2), "obstacle = -2"),
    ],
)
def test_outcome_fields_of_the_wrong_type_are_named(fields, message: str) -> None:
    with pytest.raises(ValueError, match=f"system.outcome: returned {message}"):
        check_system(_OutcomeOf(fields))


def test_numpy_bools_are_accepted_as_outcome_fields() -> None:
    check_system(
        _OutcomeOf(lambda o: (np.bool_(o.collided), np.bool_(o.exited), np.bool_(o.reached), np.int64(-1)))
    )


def test_a_bad_outcome_after_the_first_step_fails_monte_carlo() -> None:
    """Monte Carlo checks every outcome it reads, not only check_system's probes."""
    from needle_py.pipeline.workflow import assess_plan
    from needle_py.planning.planner import Plan

    robot = PointRobot()
    plan = Plan.from_controls(robot, STRAIGHT)
    pc = assess_plan(robot, plan, sensor="position")[0]
    late = _OutcomeOf(lambda o: (o.collided, o.exited, "yes" if o.reached else False, o.obstacle))
    with pytest.raises(ValueError, match="system.outcome: returned reached = 'yes'"):
        monte_carlo(late, plan, pc, 8, seed=1)


class _IgnoresX(PointRobot):
    def with_reduced(self, y, x):
        return y


class _Noisy(PointRobot):
    def __init__(self) -> None:
        super().__init__()
        self._rng = np.random.default_rng(0)

    def step(self, y, u, s):
        y1 = super().step(y, u, s)
        return replace(y1, p=tuple(float(v) for v in np.asarray(y1.p) + 1e-3 * self._rng.standard_normal(2)))


class _LockedState(PointRobot):
    def initial_state(self):
        y = super().initial_state()
        object.__setattr__(y, "lock", threading.Lock())  # a frozen dataclass, still a RobotState
        return y


@pytest.mark.parametrize(
    ("system", "message"),
    [
        (_IgnoresX(), r"system\.with_reduced: reduced\(with_reduced\(y, x\)\) is not x"),
        (_Noisy(), "system.step: two steps from the same state, control and parameters differ"),
        (_LockedState(), "system.initial_state: the state must be picklable"),
    ],
)
def test_check_system_probes_the_behaviour(system, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        check_system(system)


def test_the_behaviour_is_probed_once_per_system() -> None:
    """The probes take steps; a pipeline checks its system once per stage and plan."""

    class Counting(PointRobot):
        steps = 0

        def step(self, y, u, s):
            Counting.steps += 1
            return super().step(y, u, s)

    robot = Counting()
    check_system(robot)
    assert Counting.steps == 2
    check_system(robot)
    check_system(robot)
    assert Counting.steps == 2
    check_system(Counting())
    assert Counting.steps == 4


# -- 2. pickles with integrity: Plan, Scene, ManipulationState


def _edited(data: bytes, old: bytes, new: bytes) -> bytes:
    assert data.count(old) >= 1, "the bytes to edit are not in the pickle"
    return data.replace(old, new, 1)


def test_a_pickled_plan_with_an_edited_control_is_refused(sim) -> None:
    import pickle
    import struct

    from needle_py.planning.planner import Plan

    plan = Plan.from_controls(sim, [[2.8, 0.1]] * 3)
    data = pickle.dumps(plan)
    assert pickle.loads(data).controls.tolist() == plan.controls.tolist()
    with pytest.raises(ValueError, match="plan: the pickle is corrupted or was edited"):
        pickle.loads(_edited(data, struct.pack("<d", 2.8), struct.pack("<d", 3.8)))


def test_a_plan_with_swapped_states_is_refused_on_load(sim) -> None:
    import pickle

    from needle_py.planning.planner import Plan

    plan = Plan.from_controls(sim, [[2.0, 0.1]] * 3)
    swapped = Plan(
        plan.controls, plan.reduced, [plan.states[0], plan.states[2], plan.states[1], plan.states[3]]
    )
    with pytest.raises(ValueError, match="plan.states: not the states of stages 0 … T in order"):
        pickle.loads(pickle.dumps(swapped))


def test_a_pickled_scene_is_validated_again(scene) -> None:
    import pickle

    from needle_py._util import toml

    assert pickle.loads(pickle.dumps(scene)).fingerprint() == scene.fingerprint()
    reduce, (data, fingerprint) = scene.__reduce__()
    data["obstacles"][0]["polygon"] = [[x + 1000.0, y] for x, y in data["obstacles"][0]["polygon"]]
    with pytest.raises(ValueError, match="scene: the pickle is corrupted or was edited"):
        reduce(data, fingerprint)
    with pytest.raises(ValueError, match=r"^obstacles\[0\]"):  # re-sealed by hand: still validated
        reduce(data, toml.fingerprint(data))
    del data["uncertainty"]
    with pytest.raises(ValueError, match="scene: the pickle is corrupted or was edited"):
        reduce(data, fingerprint)


def test_a_pickled_manipulation_state_with_a_flipped_bit_is_refused() -> None:
    import pickle

    from needle_py.systems.manipulation import ManipulationState

    y = ManipulationState(
        np.linspace(0.0, 1.0, 50), np.zeros(2), np.ones(2), np.ones((3, 2)), np.array([2.0, 0.4]), 1
    )
    data = bytearray(pickle.dumps(y))
    assert pickle.loads(bytes(data)) == y
    data[len(data) // 2] ^= 0x40
    with pytest.raises(ValueError, match="ManipulationState: the pickle is corrupted or was edited"):
        pickle.loads(bytes(data))
    with pytest.raises(ValueError, match="state.displacement: contains NaN"):
        ManipulationState(np.full(4, np.nan), np.zeros(2), np.ones(2), np.ones((3, 2)), np.ones(2))


# -- 3. --scheduler at a service that is not Dask


@pytest.fixture
def fake_service():
    """A TCP server on a free port that, per connection, sends ``banner`` (b"" = nothing, as an
    HTTP server waiting for a request) and keeps the connection open for 3 s."""
    import socket

    servers = []

    def start(banner: bytes) -> str:
        server = socket.socket()
        server.bind(("127.0.0.1", 0))
        server.listen()
        server.settimeout(5.0)
        servers.append(server)

        def serve() -> None:
            try:
                while True:
                    conn, _ = server.accept()
                    conn.sendall(banner)
                    threading.Timer(3.0, conn.close).start()
            except OSError:
                return

        threading.Thread(target=serve, daemon=True).start()
        return f"tcp://127.0.0.1:{server.getsockname()[1]}"

    yield start
    for server in servers:
        server.close()


@pytest.mark.parametrize("banner", [b"", b"SSH-2.0-OpenSSH_9.6\r\n"])
def test_a_scheduler_that_is_not_dask_is_named_within_the_timeout(fake_service, banner: bytes) -> None:
    import time

    from needle_py._util.cluster import dask_executor

    address = fake_service(banner)
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=f"^scheduler: no Dask scheduler at {address}"):
        with dask_executor(scheduler=address, timeout=0.5):
            pass
    assert time.perf_counter() - t0 < 2.0


def test_run_names_a_scheduler_that_is_not_dask(fake_service, tmp_path, capsys, monkeypatch) -> None:
    from needle_py._util import cluster
    from needle_py.apps.cli import main

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 0.5)
    address = fake_service(b"HTTP/1.1 400 Bad Request\r\n\r\n")
    out = tmp_path / "never"
    assert main(["run", "default", "--scheduler", address, "--out", str(out), "--runs", "10"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--scheduler: no Dask scheduler at {address}" in err[0]
    assert not out.exists()


# -- 7. documented: a needle scene may say kind = "needle"


def test_a_needle_scene_may_say_its_kind(scene, tmp_path) -> None:
    from needle_py import Scene

    data = {"kind": "needle", **scene.to_dict()}
    assert Scene.from_dict(data).fingerprint() == scene.fingerprint()
    with pytest.raises(ValueError, match="^kind: a needle scene has kind = 'needle' or none"):
        Scene.from_dict({**data, "kind": "kettle"})
    path = tmp_path / "needle.toml"
    scene.to_toml(path)
    path.write_text('kind = "needle"\n' + path.read_text())
    assert Scene.from_toml(path).fingerprint() == scene.fingerprint()


# -- 4. corrupt and hostile mesh files

meshio = pytest.importorskip("meshio")


def _square_mesh(n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """An n x n grid of unit squares, two counter-clockwise triangles each."""
    x, y = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0), indexing="ij")
    nodes = np.c_[x.ravel(), y.ravel()]
    tris = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = (
                i * (n + 1) + j,
                (i + 1) * (n + 1) + j,
                (i + 1) * (n + 1) + j + 1,
                i * (n + 1) + j + 1,
            )
            tris += [[a, b, c], [a, c, d]]
    return nodes, np.array(tris)


@pytest.mark.parametrize("suffix", [".msh", ".vtu", ".vtk"])
def test_a_corrupt_mesh_file_is_a_value_error_not_an_exit(tmp_path, suffix: str) -> None:
    from needle_py.tissue.anatomy import read_mesh

    path = tmp_path / f"bad{suffix}"
    path.write_text("hello\n")
    with pytest.raises(ValueError, match=f"^mesh: cannot read {path}"):
        read_mesh(path)


def test_a_scene_on_a_corrupt_mesh_file_exits_2_with_one_line(scene, tmp_path, capsys) -> None:
    from needle_py.apps.cli import main

    (tmp_path / "bad.msh").write_text("hello\n")
    path = tmp_path / "s.toml"
    text = (
        scene.to_toml(tmp_path / "plain.toml")
        .read_text()
        .replace("[tissue]\n", '[tissue]\nmesh = "bad.msh"\n')
    )
    path.write_text(text)
    assert main(["simulate", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mesh: cannot read" in err[0], err


def _write(path, nodes, triangles) -> None:
    meshio.Mesh(np.c_[nodes, np.zeros(len(nodes))], [("triangle", triangles)]).write(path)


def test_a_zero_area_triangle_is_named(tmp_path) -> None:
    from needle_py.tissue.anatomy import read_mesh

    nodes, tris = _square_mesh()
    tris = np.vstack([tris, [[0, 1, 2]]])  # three nodes on the grid edge x = 0
    _write(tmp_path / "flat.vtu", nodes, tris)
    with pytest.raises(ValueError, match="^mesh: triangle 32 of flat.vtu has zero area"):
        read_mesh(tmp_path / "flat.vtu")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda p: p.__setitem__((3, 0), np.nan), "mesh: point 3 of m.vtu is NaN or infinite"),
        (lambda p: p.__setitem__((3, 2), np.nan), "mesh: point 3 of m.vtu is NaN or infinite"),
        (lambda p: p.__setitem__(slice(None), p * 1e7), "mesh: m.vtu has a coordinate of 4e+07 mm, beyond"),
    ],
)
def test_bad_mesh_coordinates_are_named(tmp_path, change, message: str) -> None:
    from needle_py.tissue.anatomy import read_mesh

    nodes, tris = _square_mesh()
    points = np.c_[nodes, np.zeros(len(nodes))]
    change(points)
    meshio.Mesh(points, [("triangle", tris)]).write(tmp_path / "m.vtu")
    with pytest.raises(ValueError, match="^" + message.replace("(", r"\(").replace("+", r"\+")):
        read_mesh(tmp_path / "m.vtu")


def test_too_many_triangles_are_refused_from_the_count(tmp_path, monkeypatch) -> None:
    from needle_py import _core
    from needle_py.tissue import anatomy

    nodes, tris = _square_mesh()
    _write(tmp_path / "m.vtu", nodes, tris)
    monkeypatch.setattr(
        anatomy, "_core", type("core", (), {"MAX_TRIANGLES": 10, "MAX_NODES": _core.MAX_NODES})
    )
    with pytest.raises(ValueError, match=r"^mesh: m.vtu has 32 triangles \(limit 10, _core.MAX_TRIANGLES\)"):
        anatomy.read_mesh(tmp_path / "m.vtu")


@pytest.mark.parametrize(
    ("name", "write", "old", "new", "what"),
    [
        (
            "m.msh",
            {"file_format": "gmsh22", "binary": False},
            b"$Nodes\n25\n",
            b"$Nodes\n502681\n",
            "502,681 points",
        ),
        (
            "m.msh",
            {"file_format": "gmsh", "binary": False},
            b"$Nodes\n1 25 ",
            b"$Nodes\n1 502681 ",
            "502,681 points",
        ),
        ("m.vtu", {}, b'NumberOfPoints="25"', b'NumberOfPoints="502681"', "502,681 points"),
        ("m.vtk", {"binary": False}, b"\nPOINTS 25 ", b"\nPOINTS 502681 ", "502,681 points"),
        (
            "m.msh",
            {"file_format": "gmsh22", "binary": False},
            b"$Elements\n32\n",
            b"$Elements\n9000000\n",
            "9,000,000 cells",
        ),
    ],
)
def test_a_mesh_file_declaring_too_much_is_refused_before_meshio_reads_it(
    tmp_path, monkeypatch, name, write, old, new, what
) -> None:
    from needle_py.tissue import anatomy

    nodes, tris = _square_mesh()
    meshio.Mesh(np.c_[nodes, np.zeros(len(nodes))], [("triangle", tris)]).write(tmp_path / name, **write)
    data = (tmp_path / name).read_bytes()
    assert data.count(old) == 1
    (tmp_path / name).write_bytes(data.replace(old, new))
    monkeypatch.setattr(
        meshio, "read", lambda *a, **k: pytest.fail("meshio read a file refused by its header")
    )
    with pytest.raises(
        ValueError, match=f"^mesh: {name} declares {what} \\(limit [0-9,]+, (_core|anatomy)\\.MAX_"
    ):
        anatomy.read_mesh(tmp_path / name)


def test_a_mesh_file_above_the_size_limit_is_refused_unread(tmp_path, monkeypatch) -> None:
    from needle_py.tissue import anatomy

    nodes, tris = _square_mesh()
    _write(tmp_path / "m.vtu", nodes, tris)
    monkeypatch.setattr(anatomy, "MAX_MESH_FILE_BYTES", 100)
    monkeypatch.setattr(meshio, "read", lambda *a, **k: pytest.fail("meshio read a file above the limit"))
    with pytest.raises(
        ValueError, match=r"^mesh: m.vtu is [0-9,]+ bytes, above the limit of 100 \(anatomy.MAX_MESH"
    ):
        anatomy.read_mesh(tmp_path / "m.vtu")


# -- 5. sizes bounded before the work


def test_self_intersection_is_linear_in_memory_on_a_ragged_outline() -> None:
    """12,000 vertices of a star-shaped ragged ring: the pairwise test would need 12,000² booleans
    several times over (GBs); the sweep tests only edges whose boxes overlap."""
    import time

    from needle_py._util.geometry import self_intersection

    n = 12_000
    angle = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    radius = 100.0 + 0.3 * (np.arange(n) % 2)
    ring = np.c_[radius * np.cos(angle), radius * np.sin(angle)]
    t0 = time.perf_counter()
    assert self_intersection(ring) is None
    crossed = ring.copy()
    crossed[[100, 5000]] = crossed[[5000, 100]]
    assert self_intersection(crossed) is not None
    assert time.perf_counter() - t0 < 5.0


@pytest.mark.parametrize(
    "polygon",
    [
        [[0, 0], [2, 0], [0, 2], [2, 2]],  # a bow tie
        [[0, 0], [4, 0], [4, 4], [2, 0], [0, 4]],  # a vertex on an edge
        [[0, 0], [2, 0], [1, 0], [1, 1]],  # folds back
        [[0, 0], [1, 0], [1, 1], [0, 1]],  # simple
    ],
)
def test_the_sweep_finds_the_pairs_the_pairwise_test_finds(polygon) -> None:
    from needle_py._util import geometry as geo

    p = np.asarray(polygon, dtype=float)
    start, end = geo.edges(p)
    hits = geo.segments_intersect(start, end, start, end)
    n = len(p)
    i, j = np.triu_indices(n, k=2)
    pairs = [
        (int(a), int(b)) for a, b in zip(i, j, strict=True) if hits[a, b] and not (a == 0 and b == n - 1)
    ]
    found = geo.self_intersection(p)
    if pairs:
        assert found == pairs[0]
    else:
        assert found is None or found[1] == (found[0] + 1) % n or found == (0, n - 1)


def test_absurd_run_counts_are_refused_before_any_chunk(sim, capsys, tmp_path) -> None:
    from needle_py.apps.cli import main
    from needle_py.planning.planner import Plan
    from needle_py.validation.montecarlo import MAX_RUNS

    plan = Plan.from_controls(sim, [[2.0, 0.0]] * 3)
    with pytest.raises(ValueError, match=f"^n_runs: must be an integer in \\[1, {MAX_RUNS}\\]"):
        monte_carlo(sim, plan, None, 10**12, seed=0)
    assert main(["run", "default", "--runs", str(10**12), "--out", str(tmp_path / "o")]) == 2
    assert "--runs: must be <=" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("seed", [-1, 1.5, 2**64])
def test_bad_seeds_are_named(sim, seed) -> None:
    from needle_py.planning.planner import Plan, SystemPlannerSettings, plan_system

    plan = Plan.from_controls(sim, [[2.0, 0.0]] * 3)
    with pytest.raises(ValueError, match="^seed: must be an integer in"):
        monte_carlo(sim, plan, None, 10, seed=seed)
    with pytest.raises(ValueError, match="^seed: must be an integer in"):
        plan_system(PointRobot(), SystemPlannerSettings(max_iterations=1), seed=seed)


def test_a_manipulation_scene_bounds_its_mesh_and_its_solver() -> None:
    from needle_py.systems.manipulation import ManipulationScene

    base = ManipulationScene.default()
    with pytest.raises(
        ValueError, match=r"^element_size: too small, the mesh would have about .* nodes \(limit"
    ):
        base.with_changes(element_size=0.02)
    with pytest.raises(ValueError, match=r"^max_newton_iterations: must be an integer in \[1, 200\]"):
        base.with_changes(max_newton_iterations=10**9)
    with pytest.raises(ValueError, match=r"^newton_tolerance: must be in \[1e-14, 0.01\]"):
        base.with_changes(newton_tolerance=1e-300)
    with pytest.raises(ValueError, match=r"^max_load_bisections: must be an integer in \[1, 30\]"):
        base.with_changes(max_load_bisections=10**6)


# -- label images and NIfTI: sizes from the header, truncated files, labels, affines

nib = pytest.importorskip("nibabel")
pytest.importorskip("skimage")


def _nifti(path, data, affine=None) -> None:
    nib.save(nib.Nifti1Image(data, np.diag([1.0, 1.0, 1.0, 1.0]) if affine is None else affine), path)


def test_a_nifti_whose_header_claims_a_huge_slice_is_refused_before_reading(tmp_path) -> None:
    from needle_py.tissue.anatomy import MAX_LABEL_PIXELS, load_label_slice

    path = tmp_path / "huge.nii.gz"
    _nifti(path, np.ones((4, 4, 4), dtype=np.uint8))
    img = nib.load(path)
    img.header.set_data_shape((4000, 4000, 400))
    raw = img.header.binaryblock + b"\0" * 4  # a 352-byte header and no data at all
    import gzip

    path.write_bytes(gzip.compress(raw))
    with pytest.raises(
        ValueError, match=f"a slice of 4000 x 4000 voxels is above the limit of {MAX_LABEL_PIXELS:,}"
    ):
        load_label_slice(path, 2, 0)
    assert load_label_slice.__module__  # (the header alone was read)


@pytest.mark.parametrize("name", ["cut.nii", "cut.nii.gz"])
def test_a_truncated_nifti_is_a_one_line_value_error(tmp_path, name: str) -> None:
    from needle_py.tissue.anatomy import load_label_slice

    path = tmp_path / name
    _nifti(path, np.random.default_rng(0).integers(0, 50, (30, 30, 4)).astype(np.int16))  # incompressible
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(ValueError, match=f"^{path}: cannot "):
        load_label_slice(path, 2, 3)


@pytest.mark.parametrize(
    ("affine", "message"),
    [
        (np.diag([1.0, 0.0, 1.0, 1.0]), "the header's affine is singular"),
        (
            np.array([[1.0, 1.0, 0, 0], [1.0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]),
            "the header's affine is singular",
        ),
        (np.diag([np.nan, 1.0, 1.0, 1.0]), "the header's affine has NaN or infinity"),
    ],
)
def test_bad_affines_are_named_as_such(tmp_path, affine, message: str) -> None:
    from needle_py.tissue.anatomy import load_label_slice

    path = tmp_path / "a.nii"
    img = nib.Nifti1Image(np.ones((6, 6, 2), dtype=np.int16), affine=None)
    img.header.set_qform(None, code=0)
    img.header.set_sform(affine, code=1)
    nib.save(img, path)
    with pytest.raises(ValueError, match=message):
        load_label_slice(path, 2, 0)


def test_a_45_degree_affine_slices_with_the_oblique_warning(tmp_path) -> None:
    from needle_py.tissue.anatomy import load_label_slice

    c = np.cos(np.pi / 4)
    affine = np.array([[c, -c, 0, 0], [c, c, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    path = tmp_path / "r.nii"
    _nifti(path, np.ones((6, 5, 2), dtype=np.int16), affine)
    with pytest.warns(UserWarning, match="oblique"):
        s = load_label_slice(path, 2, 0)
    assert s.axes == ("x", "y") and s.labels.shape in ((6, 5), (5, 6))


def test_uint64_labels_beyond_int64_are_named_not_negative() -> None:
    from needle_py.tissue.anatomy import outlines_from_labels

    labels = np.ones((8, 8), dtype=np.uint64)
    labels[2:4, 2:4] = 2**63 + 5
    with pytest.raises(ValueError, match=r"^labels: labels must be below 2\*\*63, found 9223372036854775813"):
        outlines_from_labels(labels, 1.0, tissue=1, target=2**63 + 5)


def test_a_label_image_above_the_limit_is_refused_from_its_shape(monkeypatch) -> None:
    from needle_py.tissue import anatomy

    monkeypatch.setattr(anatomy, "MAX_LABEL_PIXELS", 100)
    with pytest.raises(ValueError, match=r"^labels: 121 pixels is above the limit of 100"):
        anatomy.outlines_from_labels(np.ones((11, 11), dtype=np.int16), 1.0, tissue=1, target=1)


def test_a_target_inside_an_obstacle_ring_is_named() -> None:
    from needle_py.tissue.anatomy import outlines_from_labels

    labels = np.ones((40, 40), dtype=np.int16)
    labels[10:30, 10:30] = 2  # a ring of obstacle ...
    labels[14:26, 14:26] = 1
    labels[18:22, 18:22] = 3  # ... around the target
    with pytest.raises(
        ValueError, match=r"^target: the target \(label 3\) lies inside the ring of obstacle 'ring'"
    ):
        outlines_from_labels(labels, 1.0, tissue=1, obstacles={2: "ring"}, target=3)


def test_bad_obstacles_and_uncertainty_arguments_are_value_errors() -> None:
    from needle_py import Scene
    from needle_py.tissue.anatomy import outlines_from_labels

    labels = np.ones((20, 20), dtype=np.int16)
    labels[5:9, 5:9] = 2
    labels[12:16, 12:16] = 3
    with pytest.raises(ValueError, match="^obstacles: must be a mapping of label to name"):
        outlines_from_labels(labels, 1.0, tissue=1, obstacles=[2], target=3)
    for bad, message in (
        ({"imaging": 1.0}, "^uncertainty.imaging: unknown key"),
        (5, "^uncertainty: must be"),
    ):
        with pytest.raises(ValueError, match=message):
            Scene.from_labels(
                labels, 1.0, tissue=1, target=3, entry=(-0.5, 10.0), heading=0.0, uncertainty=bad
            )


# -- one-line errors where a traceback was


def test_deeply_nested_toml_is_a_one_line_error(tmp_path) -> None:
    from needle_py import Scene

    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 50_000 + "]" * 50_000 + "\n")
    with pytest.raises(ValueError, match="nested too deeply"):
        Scene.from_toml(path)


def test_a_huge_rayon_thread_count_is_one_line_from_the_command(tmp_path) -> None:
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(sys.executable).parent / "needle-plan"
    commands = [[sys.executable, "-m", "needle_py"]] + ([[str(script)]] if script.exists() else [])
    env = {**os.environ, "RAYON_NUM_THREADS": "100000"}
    for command in commands:
        r = subprocess.run(
            [*command, "simulate", "default", "--out", str(tmp_path / "o")],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().splitlines() == [r.stderr.strip()] and "RAYON_NUM_THREADS" in r.stderr


@pytest.mark.parametrize("value", ["3000", "abc", "-1", "1e3", "4 threads"])
def test_a_bad_rayon_thread_count_set_after_import_is_refused_before_the_pool_starts(
    scene, monkeypatch, value: str
) -> None:
    """The library path: set after import (rayon's pool starts at the first parallel call and would
    spawn 3,000 threads there, or ignore "abc"), it is refused when a Simulator is made."""
    from needle_py import Simulator

    monkeypatch.setenv("RAYON_NUM_THREADS", value)
    with pytest.raises(
        ValueError, match=r"^RAYON_NUM_THREADS: must be a thread count from 0 \(all cores\) to 256"
    ):
        Simulator(scene)


def test_an_unparsable_rayon_thread_count_is_refused_at_import(monkeypatch) -> None:
    import importlib

    from needle_py._util import startup

    monkeypatch.setenv("RAYON_NUM_THREADS", "abc")
    with pytest.raises(ValueError, match="^RAYON_NUM_THREADS: must be a thread count"):
        importlib.reload(startup)
    monkeypatch.setenv("RAYON_NUM_THREADS", "0")  # rayon's "all cores"
    importlib.reload(startup)


def test_a_300_character_out_name_is_one_line(tmp_path, capsys) -> None:
    from needle_py.apps.cli import main

    assert main(["simulate", "default", "--out", str(tmp_path / ("o" * 300))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("needle-plan: error: --out: cannot create output directory"), (
        err
    )


def test_a_long_file_name_still_gets_a_temporary_name(tmp_path) -> None:
    from needle_py._util.files import write_text

    path = tmp_path / ("n" * 250 + ".md")
    write_text(path, "whole")
    assert path.read_text() == "whole" and len(list(tmp_path.iterdir())) == 1


def test_an_output_name_that_is_a_directory_is_found_before_any_file(tmp_path, capsys) -> None:
    from needle_py.apps.cli import main

    out = tmp_path / "out"
    (out / "report.md").mkdir(parents=True)
    assert main(["run", "default", "--out", str(out), "--runs", "0", "--n-plans", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "report.md: is a directory" in err[0], err
    assert sorted(p.name for p in out.iterdir()) == ["report.md"]


# -- found by the fuzzing (tests/test_fuzz.py)


@pytest.mark.parametrize("value", [None, 3, {"x": 1}])
def test_a_system_whose_names_are_not_a_sequence_is_named(value) -> None:
    from needle_py.contract import check_system

    robot = PointRobot()
    robot.state_names = value
    with pytest.raises(ValueError, match="^system.state_names: expected a non-empty sequence of names"):
        check_system(robot)


def test_a_non_bool_boole_flag_is_named() -> None:
    from mc_cases import estimate_from_arrays

    F, G = np.tile(np.eye(2), (2, 1, 1)), np.zeros((2, 2, 1))
    with pytest.raises(ValueError, match="^boole: expected a bool, got ndarray"):
        estimate_from_arrays(F, G, np.eye(1), np.eye(2), [None] * 3, n_x=1, boole=np.array([]))


def test_a_pickled_setting_with_an_edited_number_is_refused() -> None:
    """Every public value class is sealed (needle_py._util.sealed.Sealed): an edited n_candidates in a
    PipelineSettings pickle was loaded as a different setting."""
    import pickle

    from needle_py import PipelineSettings

    data = pickle.dumps(PipelineSettings(n_candidates=4))
    edited = bytearray(data)
    edited[len(data) // 2] ^= 1  # inside the payload
    with pytest.raises(ValueError, match="^PipelineSettings: the pickle is corrupted or was edited"):
        pickle.loads(bytes(edited))
    assert pickle.loads(data) == PipelineSettings(n_candidates=4)
