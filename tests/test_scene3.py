"""The 3-D scene (``needle_py.tissue.scene3``): TOML round trip beside the 2-D scenes, one named error per
kind of bad input, the held far side on a box and on the same box rotated, a Med-RAD case directory
(synthetic, written here in the dataset's layout), the needle's start frame, and the built-in block."""

from __future__ import annotations

import math
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest

from needle_py.apps.cli import main
from needle_py.tissue import Scene, Scene3, builtin_scene3_names, builtin_scene_names, load_scene
from needle_py.tissue.mesh3d import box_mesh
from needle_py.tissue.scene3 import (
    PARAMETER_NAMES_3D,
    Region3,
    cylinder_surface,
    edge_counts,
    held_far_side,
    read_medrad_case,
    start_frame,
)

nib = pytest.importorskip("nibabel")
meshio = pytest.importorskip("meshio")


def block() -> Scene3:
    return Scene3.builtin("block3d")


def box_scene(**needle: object) -> Scene3:
    """A 40 x 30 x 30 mm box at 5 mm entered on its x = 0 face, a sphere target."""
    values = {"entry": [0.0, 15.0, 15.0], "direction": [1.0, 0.0, 0.0], **needle}
    return Scene3.from_dict(
        {
            "dimension": 3,
            "name": "box",
            "tissue": {"lo": [0, 0, 0], "hi": [40, 30, 30], "element_size": 5.0, "youngs_modulus": 0.04,
                       "poisson_ratio": 0.45},
            "needle": {**_NEEDLE, **values},
            "target": {"center": [30.0, 15.0, 15.0], "radius": 3.0},
        }
    )  # fmt: skip


_NEEDLE = {
    "max_curvature": 1 / 60,
    "insertion_min": 1.0,
    "insertion_max": 4.0,
    "friction": 0.01,
    "cutting_force": 0.3,
    "kernel_radius": 3.0,
}


def rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def write_mask(path: Path, mask: np.ndarray, affine: np.ndarray) -> Path:
    nib.save(nib.Nifti1Image(mask.astype(np.int16), affine), str(path))
    return path


def ball(shape: tuple[int, int, int], affine: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    ijk = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), -1)
    world = ijk @ affine[:3, :3].T + affine[:3, 3]
    return np.linalg.norm(world - center, axis=-1) <= radius


def affine(spacing: float, origin: list[float]) -> np.ndarray:
    a = np.diag([spacing, spacing, spacing, 1.0])
    a[:3, 3] = origin
    return a


# --- TOML ---------------------------------------------------------------------------------------------


def test_toml_round_trip(tmp_path) -> None:
    scene = block()
    path = scene.to_toml(tmp_path / "copy.toml", "a comment")
    again = Scene3.from_toml(path)
    assert again == scene and again.fingerprint() == scene.fingerprint()
    assert load_scene(path) == scene
    assert pickle.loads(pickle.dumps(scene)) == scene  # validated again on load
    # A pose needle and a mask obstacle (a path relative to the file) survive too.
    pose = np.eye(4)
    pose[:3, :3] = start_frame([1.0, 0.0, 0.0])
    pose[:3, 3] = [0.0, 30.0, 30.0]
    vessel = write_mask(tmp_path / "vessel.nii.gz", np.ones((3, 3, 3)), affine(1.0, [40, 30, 30]))
    changed = Scene3(
        name="posed",
        tissue=scene.tissue,
        needle=type(scene.needle)(pose=pose, **_NEEDLE),
        obstacles=(Region3(name="vessel", mask=str(vessel), surface_step=2),),
        target=scene.target,
    )
    sub = tmp_path / "sub"
    sub.mkdir()
    written = changed.to_toml(sub / "posed.toml")
    assert 'mask = "../vessel.nii.gz"' in written.read_text()
    assert Scene3.from_toml(written) == changed


def test_two_d_scenes_are_unchanged_and_dispatched(tmp_path) -> None:
    assert "block3d" not in builtin_scene_names() and builtin_scene3_names() == ["block3d"]
    small = Scene.builtin("small")
    path = small.to_toml(tmp_path / "small.toml")
    assert isinstance(load_scene(path), Scene) and load_scene(path) == small
    assert Scene.from_dict({**small.to_dict(), "dimension": 2}) == small
    three = block().to_toml(tmp_path / "three.toml")
    with pytest.raises(ValueError, match=r"three.toml: dimension: 3 is a 3-D scene"):
        Scene.from_toml(three)
    with pytest.raises(ValueError, match=r"^dimension: a 3-D scene has dimension = 3"):
        Scene3.from_dict({**block().to_dict(), "dimension": 2})


# --- errors name their fields ------------------------------------------------------------------------


def _data(**changes: object) -> dict:
    data = block().to_dict()
    for key, value in changes.items():
        section, _, name = key.partition("__")
        if name:
            data[section] = {k: v for k, v in {**data[section], name: value}.items() if v is not None}
        else:
            data[section] = value
    return data


def _posed(matrix: np.ndarray) -> dict:
    data = block().to_dict()
    data["needle"] = {**{k: v for k, v in data["needle"].items() if k not in ("entry", "direction", "bevel")},
                      "pose": matrix.tolist()}  # fmt: skip
    return data


def test_pose_that_is_not_a_rotation_is_refused() -> None:
    pose = np.eye(4)
    pose[:3, :3] = start_frame([1.0, 0.0, 0.0])
    pose[:3, 3] = [0.0, 30.0, 30.0]
    assert Scene3.from_dict(_posed(pose)).needle.pose is not None
    for bad in (np.diag([1.0, 1.0, -1.0, 1.0]) @ pose, np.diag([1.0, 1.0, 1.0 + 1e-5, 1.0]) @ pose):
        with pytest.raises(ValueError, match=r"^needle.pose: the rotation part is not a rotation"):
            Scene3.from_dict(_posed(bad))


def test_target_outside_the_tissue_is_refused() -> None:
    with pytest.raises(ValueError, match=r"^target.center: outside the tissue box"):
        Scene3.from_dict(_data(target__center=[90.0, 30.0, 30.0]))
    with pytest.raises(ValueError, match=r"^target.radius: the sphere reaches the tissue boundary"):
        Scene3.from_dict(_data(target__center=[78.0, 30.0, 30.0]))


def test_entry_off_the_tissue_or_heading_out_is_refused() -> None:
    with pytest.raises(ValueError, match=r"^needle.entry: the entry .* is not on or in the tissue"):
        Scene3.from_dict(_data(needle__entry=[-5.0, 30.0, 30.0]))
    with pytest.raises(ValueError, match=r"^needle.direction: the insertion direction .* points out"):
        Scene3.from_dict(_data(needle__direction=[-1.0, 0.0, 0.0]))


def test_absurd_sizes_are_refused_before_meshing() -> None:
    with pytest.raises(ValueError, match=r"^tissue.element_size: too small"):
        Scene3.from_dict(_data(tissue__element_size=0.01))
    with pytest.raises(ValueError, match=r"^tissue.element_size: must be > 0"):
        Scene3.from_dict(_data(tissue__element_size=0.0))


def test_empty_region_of_interest_is_refused(tmp_path) -> None:
    organ = write_mask(tmp_path / "organ.nii.gz", np.ones((20, 20, 20)), affine(2.0, [0, 0, 0]))
    far = _mask_scene(organ)
    far["needle"]["entry"] = [1.0, 20.0, 20.0]
    far["target"] = {"center": [30.0, 20.0, 20.0], "radius": 2.0}
    crop = {**far, "tissue": {**far["tissue"], "region_of_interest": 1.0}}
    assert (
        Scene3.from_dict(far).simulator_inputs()[1].shape[0]
        > Scene3.from_dict(crop).simulator_inputs()[1].shape[0]
    )
    with pytest.raises(ValueError, match=r"^tissue.region_of_interest: must be > 0"):
        Scene3.from_dict({**far, "tissue": {**far["tissue"], "region_of_interest": 0.0}})
    # A slab of tissue 2 mm thick, crossed by a corridor in it, cropped to 0.1 mm around the corridor:
    # the 4 mm cubes of the crop have their centres outside the slab.
    slab = write_mask(tmp_path / "slab.nii.gz", np.ones((1, 20, 20)), affine(2.0, [0, 0, 0]))
    thin = _mask_scene(slab)
    thin["tissue"] = {**thin["tissue"], "region_of_interest": 0.1}
    thin["needle"] = {**thin["needle"], "entry": [0.0, 2.0, 20.0], "direction": [0.0, 1.0, 0.0]}
    thin["target"] = {"center": [0.0, 30.0, 20.0], "radius": 1.0}
    with pytest.raises(ValueError, match=r"^tissue.region_of_interest: no cube of 4.0 mm has its centre"):
        Scene3.from_dict(thin).simulator_inputs()


def _mask_scene(organ: Path, **target: object) -> dict:
    return {
        "dimension": 3,
        "name": "masks",
        "tissue": {"masks": [str(organ)], "element_size": 4.0, "youngs_modulus": 0.04, "poisson_ratio": 0.45},
        "needle": {**_NEEDLE, "entry": [0.0, 20.0, 20.0], "direction": [1.0, 0.0, 0.0]},
        "target": target or {"center": [20.0, 20.0, 20.0], "radius": 3.0},
    }


def test_mask_on_a_grid_that_misses_the_tissue_is_refused(tmp_path) -> None:
    organ = write_mask(tmp_path / "organ.nii.gz", np.ones((20, 20, 20)), affine(2.0, [0, 0, 0]))
    away = write_mask(tmp_path / "away.nii.gz", np.ones((4, 4, 4)), affine(1.0, [500, 0, 0]))
    data = _mask_scene(organ)
    data["obstacles"] = [{"name": "away", "mask": str(away)}]
    with pytest.raises(ValueError, match=r"^obstacles\[0\].mask: its grid does not overlap the tissue"):
        Scene3.from_dict(data).simulator_inputs()
    with pytest.raises(ValueError, match=r"^tissue.masks\[1\]: its grid does not overlap tissue.masks\[0\]"):
        Scene3.from_dict({**data, "obstacles": [],
                          "tissue": {**data["tissue"], "masks": [str(organ), str(away)]}}).simulator_inputs()  # fmt: skip
    # The target against a mask tissue is checked once the mask is read.
    outside = Scene3.from_dict(_mask_scene(organ, center=[60.0, 20.0, 20.0], radius=2.0))
    with pytest.raises(ValueError, match=r"^target.center: .* is outside the tissue"):
        outside.simulator_inputs()


def test_nothing_held_is_refused() -> None:
    mesh = box_mesh([0, 0, 0], [10, 10, 10], 5.0)
    with pytest.raises(ValueError, match=r"^tissue.fixed_band: nothing is held"):
        # A band of 0 below a far side that is a single node (a corner, along the diagonal).
        held_far_side(mesh, [1.0, 1.0, 1.0], band=0.0)


def test_malformed_sections_name_their_fields() -> None:
    cases = {
        "obstacles[0]: give exactly one of": _data(obstacles=[{"name": "x", "cylinder": [[1, 1, 1], [2, 2, 2]],
                                                               "mask": "m.nii"}]),
        "obstacles[1].radius: missing": _data(obstacles=[{"name": "x", "cylinder": [[30, 30, 10], [30, 30, 20]],
                                                          "radius": 1.0}, {"cylinder": [[1, 1, 1], [2, 2, 2]]}]),
        "needle: give exactly one of direction or pose": _data(needle__direction=None),
        "tissue: give exactly one of": _data(tissue__mesh="x.msh"),
        "needle.bevel: parallel": _data(needle__bevel=[2.0, 0.0, 0.0]),
        "obstacles[1].name: 'vessel-a' already names obstacles[0]": _data(
            obstacles=[{"name": "vessel-a", "cylinder": [[30, 30, 10], [30, 30, 20]], "radius": 1.0}] * 2),
        "target: a target is a sphere, a mask or a surface": _data(
            target={"cylinder": [[30, 30, 10], [30, 30, 20]], "radius": 1.0}),
        "obstacles[0].cylinder: not strictly inside": _data(
            obstacles=[{"name": "x", "cylinder": [[30, 30, -10], [30, 30, 20]], "radius": 1.0}]),
    }  # fmt: skip
    for message, data in cases.items():
        with pytest.raises(ValueError, match="^" + message.replace("[", r"\[").replace("]", r"\]")):
            Scene3.from_dict(data)


def test_missing_files_are_named(tmp_path) -> None:
    (tmp_path / "s.toml").write_text(
        block().to_toml(tmp_path / "t.toml").read_text().replace("[[obstacles]]\n", '[[obstacles]]\nmask = "none.nii.gz"\n', 1)
        .replace('cylinder = [[30.0, 34.0, 8.0], [30.0, 34.0, 52.0]]\nradius = 3.0\n', "")
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"s.toml: obstacles\[0\].mask: no such file"):
        Scene3.from_toml(tmp_path / "s.toml")


# --- the held far side --------------------------------------------------------------------------------


def test_far_side_of_a_box_is_its_far_face() -> None:
    for needle, axis, side in (
        ({}, 0, 40.0),
        ({"entry": [20.0, 30.0, 15.0], "direction": [0.0, -1.0, 0.0]}, 1, 0.0),
        ({"entry": [20.0, 15.0, 0.0], "direction": [0.1, 0.0, 1.0]}, 2, 30.0),
        # Two faces within 60 degrees of the heading (x at 53, z at 37): the box holds the one nearer.
        ({"entry": [10.0, 15.0, 0.0], "direction": [0.6, 0.0, 0.8]}, 2, 30.0),
    ):
        scene = box_scene(**needle)
        nodes, _, fixed, _ = scene.simulator_inputs()
        assert np.array_equal(fixed.reshape(-1, 3) % 3, np.tile([0, 1, 2], (len(fixed) // 3, 1)))
        held = np.unique(fixed // 3)
        face = np.flatnonzero(np.isclose(nodes[:, axis], side))
        assert np.array_equal(held, face), (axis, side)


def test_far_side_rotates_with_the_scene(tmp_path) -> None:
    scene = box_scene()
    nodes, tets, fixed, _ = scene.simulator_inputs()
    r = rotation(3)
    moved = nodes @ r.T + [100.0, -50.0, 20.0]
    path = tmp_path / "rotated.vtu"
    meshio.write(str(path), meshio.Mesh(moved, [("tetra", tets)]))
    rotated = Scene3.from_dict(
        {
            "dimension": 3,
            "tissue": {"mesh": str(path), "youngs_modulus": 0.04, "poisson_ratio": 0.45},
            "needle": {**_NEEDLE, "entry": (r @ [0.0, 15.0, 15.0] + [100.0, -50.0, 20.0]).tolist(),
                       "direction": (r @ [1.0, 0.0, 0.0]).tolist()},
            "target": {"center": (r @ [30.0, 15.0, 15.0] + [100.0, -50.0, 20.0]).tolist(), "radius": 3.0},
        }
    )  # fmt: skip
    nodes2, tets2, fixed2, config = rotated.simulator_inputs()
    assert np.allclose(nodes2, moved) and np.array_equal(tets2, tets)
    # A mesh file's far side is found by the band rule; the box's by its face: the same nodes.
    assert np.array_equal(fixed2, fixed)
    assert np.allclose(config["frame"][:, 2], r @ [1.0, 0.0, 0.0])
    # The faces facing the heading but near the entry are not held: turning the heading round holds
    # the other end.
    flipped = held_far_side(rotated.tissue_mesh(), -(r @ [1.0, 0.0, 0.0]))
    assert np.allclose(((nodes2[flipped] - [100.0, -50.0, 20.0]) @ r)[:, 0], 0.0)


# --- frames -------------------------------------------------------------------------------------------


def test_start_frame_is_a_rotation_with_e3_the_insertion() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        d, b = rng.normal(size=3), rng.normal(size=3)
        for frame in (start_frame(d), start_frame(d, b)):
            assert np.allclose(frame.T @ frame, np.eye(3), atol=1e-12)
            assert math.isclose(np.linalg.det(frame), 1.0, abs_tol=1e-12)
            assert np.allclose(frame[:, 2], d / np.linalg.norm(d))
            assert np.allclose(frame[:, 1], np.cross(frame[:, 2], frame[:, 0]))
        # e1 is the bevel's part normal to e3.
        e1 = b - (b @ d) * d / (d @ d)
        assert np.allclose(start_frame(d, b)[:, 0], e1 / np.linalg.norm(e1))
    config = block().simulator_inputs()[3]
    assert np.allclose(config["frame"], [[0, 0, 1], [1, 0, 0], [0, 1, 0]])  # e1 = +y, e2 = +z, e3 = +x


# --- Med-RAD ------------------------------------------------------------------------------------------


def write_case(root: Path, paired: bool = False) -> tuple[Path, np.ndarray, np.ndarray]:
    """A synthetic case in Med-RAD's layout: an organ ball, a nodule half outside it (as in the liver
    cases, where the organ's mask leaves the tumour out), a vessel on a grid of its own, a target
    point and a start pose outside the organ whose third column points at the target."""
    case = root / "Liver" / "Patient9"
    case.mkdir(parents=True)
    a = affine(2.0, [-40.0, -40.0, -40.0])
    write_mask(case / "liver.nii.gz", ball((41, 41, 41), a, np.zeros(3), 30.0), a)
    write_mask(case / "nodule.nii.gz", ball((41, 41, 41), a, np.array([28.0, 0.0, 0.0]), 6.0), a)
    b = affine(1.0, [-20.0, -5.0, -60.0])  # longer than the organ: cropped to the mesh's box
    vessel = np.zeros((10, 10, 120), bool)
    vessel[3:7, 3:7, :] = True
    write_mask(case / "portalVein.nii.gz", vessel, b)
    target = np.array([28.0, 0.0, 0.0])
    start = np.array([-36.0, 6.0, 0.0])
    frame = start_frame(target - start)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = frame, start
    np.savetxt(case / ("target1.txt" if paired else "target.txt"), target)
    np.savetxt(case / ("target1_start1.txt" if paired else "start1.txt"), pose)
    if paired:
        np.savetxt(case / "target2.txt", [0.0, 10.0, 0.0])
        other = np.eye(4)
        other[:3, :3], other[:3, 3] = start_frame([0.0, 1.0, 0.0]), [0.0, -35.0, 0.0]
        np.savetxt(case / "target2_start1.txt", other)
        np.savetxt(case / "target2_start2.txt", pose)
    return case, target, pose


def test_from_medrad_on_a_synthetic_case(tmp_path) -> None:
    case, target, pose = write_case(tmp_path)
    scene = Scene3.from_medrad(case, target=0, start=0, element_size=4.0)
    assert [Path(m).name for m in scene.tissue.masks] == ["liver.nii.gz", "nodule.nii.gz"]
    assert [o.name for o in scene.obstacles] == ["portalVein"]
    assert np.allclose(scene.target.center, target)
    frame = scene.frame
    assert np.allclose(frame, pose[:3, :3])
    # The entry is moved along the insertion onto the organ (the ball of radius 30 about 0).
    entry = scene.needle.start
    assert np.allclose(np.cross(entry - pose[:3, 3], frame[:, 2]), 0.0, atol=1e-9)
    assert 29.0 <= np.linalg.norm(entry) <= 30.5
    nodes, tets, fixed, config = scene.simulator_inputs()
    vertices, triangles = config["obstacles"][0]
    assert len(tets) > 0 and len(fixed) > 0 and np.all(edge_counts(triangles) == 2)
    # The vessel's surface is cut to the mesh's box grown by one element (4 mm), closed across it.
    assert np.all(vertices[:, 2] >= nodes[:, 2].min() - 5.0) and np.all(
        vertices[:, 2] <= nodes[:, 2].max() + 5.0
    )
    assert vertices[:, 2].max() - vertices[:, 2].min() > nodes[:, 2].max() - nodes[:, 2].min()
    # The nodule outside the organ's mask is tissue: the target's cube is meshed.
    assert np.linalg.norm(nodes - target, axis=1).min() < 4.0
    # Written as TOML referencing the masks by a path relative to the file, and read back equal.
    out = tmp_path / "out"
    out.mkdir()
    text = scene.to_toml(out / "case.toml").read_text()
    assert '"../Liver/Patient9/liver.nii.gz"' in text
    assert Scene3.from_toml(out / "case.toml") == scene


def test_a_whole_organ_scene_warns_that_it_is_held_on_a_cap(tmp_path) -> None:
    case, _, _ = write_case(tmp_path)
    with pytest.warns(UserWarning, match="region_of_interest: None meshes the whole organ"):
        scene = Scene3.from_medrad(case, element_size=4.0, region_of_interest=None)
    assert scene.tissue.region_of_interest is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Scene3.from_medrad(case, element_size=4.0)


def test_from_medrad_pairs_targets_and_starts(tmp_path) -> None:
    case, _, pose = write_case(tmp_path, paired=True)
    read = read_medrad_case(case)
    assert sorted(read.targets) == [1, 2] and sorted(read.starts) == [(1, 1), (2, 1), (2, 2)]
    point, chosen = read.choose(1, 1)
    assert np.allclose(point, [0.0, 10.0, 0.0]) and np.allclose(chosen, pose)
    with pytest.raises(ValueError, match=r"^start: must be an index in \[0, 1\]"):
        read.choose(1, 2)
    with pytest.raises(ValueError, match=r"^target: index 2 out of range"):
        read.choose(2, 0)
    bad = pose.copy()
    bad[:3, :3] *= 1.01
    np.savetxt(case / "target1_start1.txt", bad)
    with pytest.raises(
        ValueError, match=r"^start \(target1_start1.txt\): the rotation part is not a rotation"
    ):
        read_medrad_case(case)


def test_cli_scene_from_medrad_writes_a_toml_that_references_the_masks(tmp_path, capsys) -> None:
    case, _, _ = write_case(tmp_path)
    out = tmp_path / "scene.toml"
    assert main(["scene", "from-medrad", str(case), "--target", "0", "--start", "0", "-o", str(out)]) == 0
    scene = load_scene(out)
    assert isinstance(scene, Scene3) and scene.tissue.region_of_interest == 30.0
    assert not list(tmp_path.glob("*.nii*"))  # referenced, never copied
    missing = tmp_path / "missing.toml"
    assert main(["scene", "from-medrad", str(case), "--start", "3", "-o", str(missing)]) == 2
    assert "--start: must be an index" in capsys.readouterr().err
    assert not missing.exists()  # nothing written on failure


# --- the built-in block ------------------------------------------------------------------------------


def _arc(p: np.ndarray, tau: np.ndarray, k: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and tangent after ``s`` mm of the circle of curvature vector ``k`` (normal to tau)."""
    kappa = float(np.linalg.norm(k))
    if kappa < 1e-12:
        return p + s * tau, tau
    n = k / kappa
    return (p + math.sin(kappa * s) / kappa * tau + (1 - math.cos(kappa * s)) / kappa * n,
            math.cos(kappa * s) * tau + math.sin(kappa * s) * n)  # fmt: skip


def _clearance(points: np.ndarray, cylinder: np.ndarray, radius: float) -> float:
    a, b = cylinder
    t = np.clip((points - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    return float(np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1).min() - radius)


def test_builtin_block_inputs_are_consistent() -> None:
    scene = block()
    nodes, tets, fixed, config = scene.simulator_inputs()
    assert nodes.dtype == np.float64 and tets.dtype == np.int64 and fixed.dtype == np.int64
    assert set(config) == {"entry", "frame", "max_curvature", "insertion_min", "insertion_max", "kernel_radius",
                           "nominal", "obstacles", "target", "rigid"}  # fmt: skip
    assert (
        config["entry"].shape == (3,)
        and config["frame"].shape == (3, 3)
        and config["frame"].dtype == np.float64
    )
    assert all(type(v) is float for v in config["nominal"].values())
    assert scene.simulator_inputs(rigid=True)[3]["rigid"] is True
    assert nodes.shape == (21 * 16 * 16, 3) and tets.shape == (20 * 15 * 15 * 6, 4)
    lo, hi = nodes.min(0), nodes.max(0)
    assert np.allclose(lo, 0) and np.allclose(hi, [80, 60, 60])
    entry = config["entry"]
    assert entry[0] == lo[0] and np.all((entry > lo - 1e-12) & (entry <= hi))
    center, radius = config["target"]["sphere"]
    assert np.all(center - radius > lo) and np.all(center + radius < hi)
    assert set(config["nominal"]) == set(PARAMETER_NAMES_3D) and config["rigid"] is False
    assert np.array_equal(np.unique(nodes[fixed // 3, 0]), [80.0])
    assert len(config["obstacles"]) == 2
    for (vertices, triangles), obstacle in zip(config["obstacles"], scene.obstacles, strict=True):
        assert vertices.dtype == np.float64 and triangles.dtype == np.int64
        assert np.all((vertices > lo) & (vertices < hi))
        assert np.all(edge_counts(triangles) == 2)  # closed: every edge in exactly two triangles
        a, b, c = (vertices[triangles[:, k]] for k in range(3))
        volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
        exact = math.pi * obstacle.radius**2 * np.linalg.norm(obstacle.cylinder[1] - obstacle.cylinder[0])
        assert 0.97 * exact < volume < exact  # outward, and inscribed in the cylinder
        assert _clearance(center[None], obstacle.cylinder, obstacle.radius) > radius


def test_builtin_block_needs_curvature_to_reach_its_target() -> None:
    """The straight line to the target crosses vessel-a; two arcs of curvature <= κ_max reach the
    target's centre clear of both vessels (a search over the curvature vectors' directions)."""
    scene = block()
    center = np.asarray(scene.target.center)
    entry, tau0 = scene.needle.start, scene.frame[:, 2]
    vessels = [(np.asarray(o.cylinder), o.radius) for o in scene.obstacles]
    line = entry + np.linspace(0, 1, 400)[:, None] * (center - entry)
    assert _clearance(line, *vessels[0]) < 0
    kmax = scene.needle.max_curvature
    best = math.inf
    for phi1 in np.linspace(0, 2 * math.pi, 24, endpoint=False):
        for s1 in np.arange(10.0, 60.0, 2.5):
            n1 = np.array([0.0, math.cos(phi1), math.sin(phi1)])
            p, tau = _arc(entry, tau0, kmax * n1, s1)
            first = np.array([_arc(entry, tau0, kmax * n1, s)[0] for s in np.linspace(0, s1, 30)])
            if min(_clearance(first, *v) for v in vessels) < 1.0:
                continue
            # Second arc: the curvature vector towards the target's centre, |k| chosen to pass through it.
            d = center - p
            along = d @ tau
            lateral = d - along * tau
            h = float(np.linalg.norm(lateral))
            kappa = 2 * h / (d @ d)
            if kappa > kmax or along <= 0:
                continue
            n2 = lateral / h
            s2 = math.atan2(kappa * along, 1 - kappa * h) / kappa if kappa > 0 else along
            second = np.array([_arc(p, tau, kappa * n2, s)[0] for s in np.linspace(0, s2, 40)])
            if min(_clearance(second, *v) for v in vessels) < 1.0 or second[:, 0].max() >= 80:
                continue
            best = min(best, float(np.linalg.norm(second[-1] - center)))
    assert best < 0.1  # reached the centre, 1 mm clear of both vessels


def test_cylinder_surface_is_closed_and_outward() -> None:
    s = cylinder_surface([0, 0, 0], [0, 0, 10], 2.0, segments=64)
    assert np.all(edge_counts(s.faces) == 2)
    assert math.isclose(s.volume(), 0.5 * 64 * 4.0 * math.sin(2 * math.pi / 64) * 10, rel_tol=1e-12)
