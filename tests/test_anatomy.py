"""Anatomy in: scenes from label images and NIfTI volumes, tissue meshes from files, the
``scene from-labels`` command."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

# The anatomy extra is part of the test extra: a missing one is an error here, not a skipped module.
import meshio
import nibabel as nib
import numpy as np
import pytest
import skimage  # noqa: F401 - scikit-image, imported where used

import needle_py
from needle_py._util import geometry as geo
from needle_py.apps.cli import main
from needle_py.tissue.anatomy import (
    load_label_slice,
    orient_triangles,
    read_mesh,
)
from needle_py.tissue.fem import solve_static
from needle_py.tissue.scene import Scene
from needle_py.tissue.simulator import Simulator

# --- a synthetic label image with analytic outlines -----------------------------------------------------

#: Anisotropic pixels (aspect 1.25) and an origin off zero, so that axis order and offsets show.
SPACING = np.array([0.5, 0.4])
ORIGIN = np.array([10.0, -5.0])
SHAPE = (120, 110)  # 60 x 44 mm
TOLERANCE = 0.2
DISCS = {"vessel": ((30.0, 20.0), 4.0), "bone": ((46.0, 28.0), 5.0)}
HOLE = ((28.0, 30.0), 3.0)
#: A quadrilateral target whose left edge touches the bone disc's label (labels sharing a border).
TARGET = np.array([[50.0, 10.0], [60.0, 12.0], [58.0, 22.0], [49.0, 24.0]])


def _pixel_centres() -> np.ndarray:
    i, j = np.meshgrid(np.arange(SHAPE[0]), np.arange(SHAPE[1]), indexing="ij")
    return ORIGIN + np.stack([i, j], axis=-1) * SPACING


def _synthetic_labels() -> np.ndarray:
    """Tissue 1 everywhere, obstacles 2 (vessel) and 3 (bone), target 4, a hole of label 0: each pixel
    takes the label of the shape its centre lies in (the target drawn last, over the bone's edge)."""
    p = _pixel_centres()
    labels = np.ones(SHAPE, dtype=np.int32)
    for value, (centre, radius) in zip((2, 3), DISCS.values(), strict=True):
        labels[np.hypot(*(p - centre).transpose(2, 0, 1)) < radius] = value
    labels[np.hypot(*(p - HOLE[0]).transpose(2, 0, 1)) < HOLE[1]] = 0
    inside = geo.points_in_polygon(p.reshape(-1, 2), TARGET).reshape(SHAPE)
    labels[inside] = 4
    return labels


def _densify(polygon: np.ndarray, step: float = 0.01) -> np.ndarray:
    ring = np.vstack([polygon, polygon[:1]])
    parts = [
        a + np.linspace(0, 1, max(2, int(np.hypot(*(b - a)) / step)), endpoint=False)[:, None] * (b - a)
        for a, b in zip(ring[:-1], ring[1:], strict=True)
    ]
    return np.vstack(parts)


def _hausdorff_to_disc(polygon: np.ndarray, centre, radius: float) -> float:
    """Symmetric Hausdorff distance between a polygon's boundary and a circle."""
    on_polygon = np.abs(np.hypot(*(_densify(polygon) - centre).T) - radius).max()
    a = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    circle = np.asarray(centre) + radius * np.c_[np.cos(a), np.sin(a)]
    return max(on_polygon, geo.distance_to_boundary(circle, polygon).max())


def _hausdorff_to_polygon(polygon: np.ndarray, truth: np.ndarray) -> float:
    return max(
        geo.distance_to_boundary(_densify(polygon), truth).max(),
        geo.distance_to_boundary(_densify(truth), polygon).max(),
    )


@pytest.fixture(scope="module")
def synthetic() -> Scene:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing here is a speck
        return Scene.from_labels(
            _synthetic_labels(),
            SPACING,
            ORIGIN,
            tissue=1,
            obstacles={2: "vessel", 3: "bone"},
            target=4,
            entry=(9.7, 17.0),
            heading=0.0,
            tolerance=TOLERANCE,
            youngs_modulus=0.03,
            uncertainty={"imaging_noise": 0.25},
        )


def test_outlines_are_within_the_tolerance_of_the_true_shapes(synthetic: Scene) -> None:
    """Bound: tolerance + half a pixel diagonal. A traced vertex lies on the segment joining the centres
    of a pixel inside and one outside (halfway for the tissue, 3/8 of the way from the inside one for the
    others), which the true outline crosses, so it is within 5/8 of a pixel side of it; with these pixels
    (aspect 1.25) that is at most half a pixel diagonal (0.320 mm), and between vertices both the traced
    segment and the curve (radius >= 12 pixels) are nearly straight. Douglas–Peucker then moves the
    outline by at most the tolerance, and tightening only lowers it."""
    bound = TOLERANCE + 0.5 * float(np.hypot(*SPACING))
    by_name = {o.name: o.polygon for o in synthetic.obstacles}
    assert sorted(by_name) == ["bone", "hole-1", "vessel"]
    measured = {name: _hausdorff_to_disc(by_name[name], *DISCS[name]) for name in DISCS}
    measured["hole-1"] = _hausdorff_to_disc(by_name["hole-1"], *HOLE)
    measured["target"] = _hausdorff_to_polygon(synthetic.target.polygon, TARGET)
    lo, hi = ORIGIN, ORIGIN + (np.array(SHAPE) - 1) * SPACING
    frame = (
        np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
        + [[-1, -1], [1, -1], [1, 1], [-1, 1]] * SPACING / 2
    )
    measured["tissue"] = _hausdorff_to_polygon(synthetic.tissue.polygon, frame)
    assert all(d <= bound for d in measured.values()), (measured, bound)
    # Not trivially loose: the outlines are simplified (far fewer vertices than traced pixels).
    assert len(by_name["bone"]) < 40


def test_polygons_are_counter_clockwise_and_the_touching_labels_apart(synthetic: Scene) -> None:
    for polygon in [
        synthetic.tissue.polygon,
        synthetic.target.polygon,
        *(o.polygon for o in synthetic.obstacles),
    ]:
        assert geo.signed_area(polygon) > 0
    bone = next(o.polygon for o in synthetic.obstacles if o.name == "bone")
    # The labels share a border; their outlines keep a gap (the scene validator demands one).
    gap = geo.distance_to_boundary(_densify(bone, 0.05), synthetic.target.polygon).min()
    assert 0 < gap < 2 * SPACING.max()
    # The far side (x = 69.75) is held; the entry was moved onto the outline (x = 9.75).
    held = synthetic.tissue.polygon[list(synthetic.tissue.fixed_edges)]
    assert np.allclose(held[:, 0], ORIGIN[0] + (SHAPE[0] - 0.5) * SPACING[0], atol=SPACING.max() + TOLERANCE)
    assert synthetic.needle.entry[0] == pytest.approx(ORIGIN[0] - 0.5 * SPACING[0], abs=TOLERANCE)


def test_labels_that_touch_each_other_or_the_tissue_edge_get_disjoint_outlines() -> None:
    """Two obstacles sharing a border, the target sharing one with the second, a third obstacle on the
    image's edge: the scene validates, each outline is within the bound of its pixel rectangle, and the
    shared borders keep a gap."""
    labels = np.ones((60, 50), dtype=int)
    labels[10:20, 10:30] = 2
    labels[20:30, 10:30] = 3
    labels[30:35, 10:30] = 4
    labels[40:50, 0:5] = 5
    tol = 0.3
    scene = Scene.from_labels(
        labels,
        1.0,
        tissue=1,
        obstacles={2: "a", 3: "b", 5: "edge"},
        target=4,
        entry=(-0.5, 35.0),
        heading=0.0,
        tolerance=tol,
    )
    polygons = {o.name: o.polygon for o in scene.obstacles} | {"target": scene.target.polygon}
    # Pixel centres i0..i1-1 cover [i0 - 1/2, i1 - 1/2]; the bound as in the test above (square pixels).
    boxes = {"a": (10, 20, 10, 30), "b": (20, 30, 10, 30), "target": (30, 35, 10, 30), "edge": (40, 50, 0, 5)}
    for name, (i0, i1, j0, j1) in boxes.items():
        box = np.array([[i0, j0], [i1, j0], [i1, j1], [i0, j1]]) - 0.5
        assert _hausdorff_to_polygon(polygons[name], box) <= tol + 0.5 * math.sqrt(2), name
    for first, second in (("a", "b"), ("b", "target")):
        gap = geo.distance_to_boundary(_densify(polygons[first], 0.05), polygons[second]).min()
        assert gap > 0.1, (first, second, gap)  # 1/4 pixel traced, less after simplification


def test_outlines_that_simplification_would_make_cross_are_simplified_less() -> None:
    """A disc hugged by a half ring, simplified to 1.5 pixels: alone, each outline's chords would cut
    into the other; together, the scene validates and the disc keeps its bound."""
    i, j = np.meshgrid(np.arange(60), np.arange(60), indexing="ij")
    r = np.hypot(i - 30, j - 30)
    labels = np.ones((60, 60), dtype=int)
    labels[r < 10] = 2
    labels[(r >= 10) & (r < 14) & (i > 30)] = 3
    labels[(abs(i - 50) < 3) & (abs(j - 50) < 3)] = 4
    args = dict(tissue=1, target=4, entry=(-0.5, 30.0), heading=0.0, tolerance=1.5)
    alone = Scene.from_labels(labels, 1.0, obstacles={2: "core"}, **args).obstacles[0].polygon
    together = Scene.from_labels(labels, 1.0, obstacles={2: "core", 3: "shell"}, **args)
    core, shell = (o.polygon for o in together.obstacles)
    assert geo.polygons_intersect(alone, shell)  # the conflict is real
    assert not geo.polygons_intersect(core, shell)
    assert _hausdorff_to_disc(core, (30.0, 30.0), 10.0) <= 1.5 + 0.5 * math.sqrt(2)


def test_the_scene_writes_to_toml_and_reads_back_equal(synthetic: Scene, tmp_path) -> None:
    path = synthetic.to_toml(tmp_path / "labels.toml")
    assert Scene.from_toml(path) == synthetic
    default = Scene.default()
    assert Scene.from_toml(default.to_toml(tmp_path / "default.toml")) == default


def test_specks_are_dropped_with_a_warning_naming_label_and_area() -> None:
    labels = _synthetic_labels()
    labels[100, 20] = 2  # one pixel of "vessel": 0.2 mm²
    with pytest.warns(UserWarning, match=r"'vessel' \(label 2\): dropped a region of 0.2 mm²"):
        scene = Scene.from_labels(
            labels,
            SPACING,
            ORIGIN,
            tissue=1,
            obstacles={2: "vessel", 3: "bone"},
            target=4,
            entry=(9.7, 17.0),
            heading=0.0,
            tolerance=TOLERANCE,
        )
    assert [o.name for o in scene.obstacles].count("vessel") == 1


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"tissue": 7}, "tissue: label 7 is not in the image"),
        ({"target": 9}, "target: label 9 is not in the image"),
        ({"obstacles": {8: "nerve"}}, "obstacles[8]: label 8 is not in the image"),
        ({"obstacles": {4: "nerve"}}, "target: label 4 is already the obstacle 'nerve'"),
        ({"entry": (30.0, 17.0)}, "entry: (30, 17) is"),
        ({"tolerance": -1.0}, "tolerance: must be"),
        ({"heading": math.pi}, "needle.heading: points out of the tissue"),
    ],
)
def test_bad_label_input_is_a_value_error_naming_the_field(change, field) -> None:
    args = dict(
        tissue=1, obstacles={2: "vessel"}, target=4, entry=(9.7, 17.0), heading=0.0, tolerance=TOLERANCE
    )
    args.update(change)
    with pytest.raises(ValueError) as err:
        Scene.from_labels(_synthetic_labels(), SPACING, ORIGIN, **args)
    assert str(err.value).startswith(field)


def test_a_tissue_island_in_a_hole_is_dropped_and_the_hole_kept_whole() -> None:
    """The island is a region of its own, outside the tissue's largest: dropped with a warning, and the
    hole, the tissue's background, includes it."""
    labels = _synthetic_labels()
    i, j = np.round((np.array(HOLE[0]) - ORIGIN) / SPACING).astype(int)
    labels[i - 1 : i + 2, j - 1 : j + 2] = 1  # 3 x 3 pixels of tissue in the middle of the hole
    with pytest.warns(
        UserWarning, match=r"tissue \(label 1\): dropped a region of 1.8 mm² outside the largest"
    ):
        scene = Scene.from_labels(
            labels,
            SPACING,
            ORIGIN,
            tissue=1,
            obstacles={2: "vessel", 3: "bone"},
            target=4,
            entry=(9.7, 17.0),
            heading=0.0,
            tolerance=TOLERANCE,
        )
    hole = next(o.polygon for o in scene.obstacles if o.name == "hole-1")
    assert _hausdorff_to_disc(hole, *HOLE) <= TOLERANCE + 0.5 * float(np.hypot(*SPACING))


def test_an_empty_tissue_and_a_split_target_are_refused() -> None:
    labels = np.zeros((30, 30), dtype=int)
    labels[10, 10] = 1
    labels[20, 20] = 2
    with pytest.raises(ValueError, match=r"^tissue: label 1 has no region"):
        Scene.from_labels(labels, 1.0, tissue=1, target=2, entry=(0, 10), heading=0.0)
    labels = np.ones((30, 30), dtype=int)
    labels[5:9, 5:9] = labels[20:24, 20:24] = 2
    with pytest.raises(ValueError, match=r"^target: label 2 has 2 separate regions"):
        Scene.from_labels(labels, 1.0, tissue=1, target=2, entry=(-0.5, 10), heading=0.0)


# --- NIfTI ----------------------------------------------------------------------------------------------

#: Voxel i runs along world +y (1.2 mm), j along world -x (0.8 mm), k along +z (2.5 mm).
AFFINE = np.array(
    [[0.0, -0.8, 0.0, 20.0], [1.2, 0.0, 0.0, -30.0], [0.0, 0.0, 2.5, 7.0], [0.0, 0.0, 0.0, 1.0]]
)


def _volume() -> np.ndarray:
    """Labels by world position: tissue 1, a disc 2 of radius 5 mm at world (0, -10), a disc 3 of radius
    4 mm at (-10, -5), in every k slice."""
    i, j, k = np.meshgrid(*(np.arange(n) for n in (40, 50, 6)), indexing="ij")
    world = (
        np.einsum("ab,b...->a...", AFFINE[:3, :3], np.stack([i, j, k]).astype(float))
        + AFFINE[:3, 3, None, None, None]
    )
    labels = np.ones(i.shape, dtype=np.int16)
    labels[np.hypot(world[0] - 0.0, world[1] + 10.0) < 5.0] = 2
    labels[np.hypot(world[0] + 10.0, world[1] + 5.0) < 4.0] = 3
    return labels


def test_a_nifti_slice_keeps_its_spacing_and_orientation(tmp_path) -> None:
    volume = _volume()
    path = tmp_path / "labels.nii.gz"
    nib.save(nib.Nifti1Image(volume, AFFINE), path)
    s = load_label_slice(path, "k", 3)
    assert s.axes == ("x", "y")
    assert np.allclose(s.spacing, [0.8, 1.2], rtol=1e-7)
    # Every voxel of the slice is where the header puts it: origin + index * spacing is its world (x, y),
    # to the float32 precision the header stores the affine in (6e-8 relative, 3e-6 mm at 50 mm).
    i, j = np.meshgrid(np.arange(40), np.arange(50), indexing="ij")
    world = (
        AFFINE[:2, 0, None, None] * i
        + AFFINE[:2, 1, None, None] * j
        + (AFFINE[:2, 2] * 3 + AFFINE[:2, 3])[:, None, None]
    )
    index = np.rint((world - s.origin[:, None, None]) / s.spacing[:, None, None]).astype(int)
    assert np.allclose(s.origin[:, None, None] + index * s.spacing[:, None, None], world, rtol=0, atol=1e-5)
    assert (s.labels[index[0], index[1]] == volume[:, :, 3]).all()
    # And a scene made from it has the disc where the world has it.
    scene = Scene.from_labels(
        s.labels,
        s.spacing,
        s.origin,
        tissue=1,
        obstacles={2: "vessel"},
        target=3,
        entry=(s.origin[0], 0.0),
        heading=0.0,
        tolerance=0.1,
    )
    vessel = scene.obstacles[0].polygon
    assert np.allclose(geo.centroid(vessel), [0.0, -10.0], atol=0.2)
    assert np.allclose(scene.target.centroid, [-10.0, -5.0], atol=0.2)
    # A slice through i keeps j (world -x, flipped) and k (world z).
    assert load_label_slice(path, 0, 0).axes == ("x", "z")


def test_a_slice_out_of_range_names_the_slice(tmp_path) -> None:
    path = tmp_path / "labels.nii"
    nib.save(nib.Nifti1Image(_volume(), AFFINE), path)
    with pytest.raises(ValueError, match=r"^slice: index 6 out of range for axis 2 \(0..5\)"):
        load_label_slice(path, "k", 6)
    with pytest.raises(ValueError, match=r"^slice: axis must be"):
        load_label_slice(path, "w", 0)


# --- a real image that ships with a dependency ------------------------------------------------------------

ANATOMICAL = Path(nib.__file__).parent / "tests" / "data" / "anatomical.nii"


def _anatomical_labels(tmp_path: Path) -> Path:
    """nibabel's sample T1 MRI (33 x 41 x 25, 2 mm, LAS), slice k = 12 segmented by thresholds: the
    ventricles (the dark component at voxel (16, 25)) an obstacle, a bright deep grey-matter component
    (at voxel (8, 19)) the target, the rest tissue. Written back with the image's own affine."""
    from skimage import measure

    image = nib.load(ANATOMICAL)
    intensity = np.asanyarray(image.dataobj).astype(float)[:, :, 12]
    labels = np.ones(intensity.shape, dtype=np.int16)
    dark = measure.label(intensity < 5000, connectivity=1)
    labels[dark == dark[16, 25]] = 2
    bright = measure.label(intensity > 10500, connectivity=1)
    labels[bright == bright[8, 19]] = 3
    volume = np.ones(image.shape, dtype=np.int16)
    volume[:, :, 12] = labels
    path = tmp_path / "anatomical_labels.nii.gz"
    nib.save(nib.Nifti1Image(volume, image.affine), path)
    return path


def test_a_segmented_mri_slice_plans_end_to_end(tmp_path) -> None:
    """The only end-to-end test on a real image: it does not skip. nibabel's wheels ship the image
    (nibabel/tests/data); without it this fails, naming the file."""
    from needle_py.pipeline import PipelineSettings
    from needle_py.pipeline.workflow import plan_under_uncertainty

    assert ANATOMICAL.is_file(), (
        f"{ANATOMICAL}: nibabel's sample MRI is missing (reinstall nibabel from its wheel)"
    )
    s = load_label_slice(_anatomical_labels(tmp_path), "k", 12)
    assert s.axes == ("x", "y") and np.allclose(s.spacing, 2.0)
    assert np.allclose(s.origin, [-32.0, -40.0])  # LAS: voxel i = 32 is the leftmost, world x = -32
    scene = Scene.from_labels(
        s.labels,
        s.spacing,
        s.origin,
        tissue=1,
        obstacles={2: "ventricles"},
        target=3,
        entry=(-33.0, -2.0),
        heading=0.0,
        name="anatomical",
    )
    result = plan_under_uncertainty(
        scene, PipelineSettings(n_candidates=3, time_budget_s=5.0, seed=0, mc_runs=50, validate_top=1)
    )
    assert result.best is not None and result.best.validation is not None
    assert result.best.validation.n_runs == 50


# --- meshes ------------------------------------------------------------------------------------------

NX, NY, H = 25, 20, 2.0  # a 50 x 40 mm grid of squares, each two triangles


def _grid_mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nodes (n, 2), counter-clockwise triangles (m, 3) and their tags: 2 in the vessel rectangle
    [10, 16] x [14, 26], 3 in the tumour [34, 40] x [16, 24], 1 elsewhere."""
    x, y = np.meshgrid(np.arange(NX + 1) * H, np.arange(NY + 1) * H, indexing="ij")
    nodes = np.c_[x.ravel(), y.ravel()]
    triangles, tags = [], []
    for i in range(NX):
        for j in range(NY):
            a, b, c, d = (
                i * (NY + 1) + j,
                (i + 1) * (NY + 1) + j,
                (i + 1) * (NY + 1) + j + 1,
                i * (NY + 1) + j + 1,
            )
            cx, cy = (i + 0.5) * H, (j + 0.5) * H
            tag = 2 if 10 < cx < 16 and 14 < cy < 26 else 3 if 34 < cx < 40 and 16 < cy < 24 else 1
            triangles += [[a, b, c], [a, c, d]]
            tags += [tag, tag]
    return nodes, np.array(triangles), np.array(tags)


def _mixed(triangles: np.ndarray) -> np.ndarray:
    """Every third triangle listed backwards (clockwise), the others as they are."""
    out = triangles.copy()
    out[::3] = triangles[::3, ::-1]
    return out


def _grid_scene() -> Scene:
    return Scene.builtin("small").with_changes(
        tissue={"polygon": [[0, 0], [50, 0], [50, 40], [0, 40]], "fixed_edges": [1]}
    )


def test_mixed_orientation_gives_the_counter_clockwise_solution() -> None:
    """Reoriented triangles are the same elements with their vertices in another cyclic order, so the
    solution differs only by the order of floating-point sums (rtol 1e-10 is a thousand times that)."""
    nodes, triangles, _ = _grid_mesh()
    mixed = _mixed(triangles)
    oriented, flipped = orient_triangles(nodes, mixed)
    assert flipped == len(triangles[::3])
    forces = np.zeros_like(nodes)
    forces[np.argmin(np.hypot(*(nodes - [20, 20]).T))] = [0.01, 0.005]
    fixed = np.flatnonzero(nodes[:, 0] == 50)
    reference = solve_static(nodes, triangles, 0.04, 0.45, fixed, forces)
    assert np.allclose(
        solve_static(nodes, oriented, 0.04, 0.45, fixed, forces), reference, rtol=1e-10, atol=1e-14
    )
    scene = _grid_scene()
    with pytest.warns(UserWarning, match=f"reoriented {flipped} clockwise triangles"):
        sim_mixed = Simulator(scene, mesh=(nodes, mixed))
    sim = Simulator(scene, mesh=(nodes, triangles))
    assert np.allclose(
        sim_mixed.static_displacements(forces), sim.static_displacements(forces), rtol=1e-10, atol=1e-14
    )
    assert np.abs(sim.static_displacements(forces)).max() > 0.01  # a solution, not zeros


def test_degenerate_triangles_are_still_refused() -> None:
    nodes, triangles, _ = _grid_mesh()
    nodes = np.vstack([nodes, [[1.0, 0.0]]])  # on the edge from node 0 to its neighbour along x
    triangles = np.vstack([triangles, [[0, len(nodes) - 1, NY + 1]]])
    with pytest.raises(ValueError, match="degenerate"):
        Simulator(_grid_scene(), mesh=(nodes, triangles))


def _write_gmsh(path: Path, *, z: float = 0.0, extra_node: bool = True) -> int:
    """The grid mesh, mixed orientation, 3-D points, tags as gmsh physical groups, and a node of no
    triangle; returns how many triangles are clockwise."""
    nodes, triangles, tags = _grid_mesh()
    points = np.c_[nodes, np.full(len(nodes), z)]
    if extra_node:
        points = np.vstack([[[99.0, 99.0, z]], points])
        triangles = triangles + 1
    lines = np.array([[1, 2], [2, 3]]) if extra_node else np.array([[0, 1], [1, 2]])
    mesh = meshio.Mesh(
        points,
        [("line", lines), ("triangle", _mixed(triangles))],
        cell_data={"gmsh:physical": [np.array([9, 9]), tags], "gmsh:geometrical": [np.array([1, 1]), tags]},
        field_data={
            "tissue": np.array([1, 2]),
            "vessel": np.array([2, 2]),
            "tumour": np.array([3, 2]),
            "wall": np.array([9, 1]),
        },
    )
    mesh.write(path, file_format="gmsh22", binary=False)
    return len(triangles[::3])


def test_a_gmsh_file_loads_with_its_groups(tmp_path) -> None:
    path = tmp_path / "slab.msh"
    flipped = _write_gmsh(path)
    with pytest.warns(UserWarning, match=f"reoriented {flipped} clockwise triangles of 1000"):
        mesh = read_mesh(path, obstacles=["vessel"], target="tumour")
    nodes, triangles, _ = _grid_mesh()
    assert mesh.unused_nodes == 1 and mesh.reoriented == flipped
    assert np.array_equal(mesh.nodes, nodes)
    assert (mesh.triangles.min(), mesh.triangles.max()) == (0, len(nodes) - 1)
    assert [o.name for o in mesh.obstacles] == ["vessel"]
    vessel = mesh.obstacles[0].polygon
    assert geo.signed_area(vessel) == pytest.approx(6 * 12)
    assert np.allclose([vessel.min(axis=0), vessel.max(axis=0)], [[10, 14], [16, 26]])
    assert geo.signed_area(mesh.target.polygon) == pytest.approx(6 * 8)
    assert geo.signed_area(mesh.boundary) == pytest.approx(50 * 40)
    # A scene on it, through TOML with the mesh beside it, simulates on the file's mesh.
    scene = Scene.from_mesh(mesh, entry=(0.0, 20.0), heading=0.0)
    copy = scene.to_toml(tmp_path / "slab.toml")
    assert 'mesh = "slab.msh"' in copy.read_text()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = Simulator(Scene.from_toml(copy))
        direct = Simulator(scene, mesh=str(path))
    assert len(sim.nodes) == len(nodes) and np.array_equal(sim.triangles, direct.triangles)
    assert np.allclose(sim.nodes[sim.fixed_nodes][:, 0], 50.0)


def _reorientation_warnings(caught: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in caught if "clockwise triangles" in str(w.message)]


def test_a_mesh_files_reorientation_is_reported_once(tmp_path) -> None:
    """Reading a mesh file, making a scene on it and simulators of that scene (which read its
    ``tissue.mesh`` again) report the reoriented triangles once, even with every warning shown; the
    file rewritten is reported again."""
    path = tmp_path / "slab.msh"
    flipped = _write_gmsh(path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mesh = read_mesh(path, obstacles=["vessel"], target="tumour")
        scene = Scene.from_mesh(mesh, entry=(0.0, 20.0), heading=0.0)
        Simulator(scene)
        Simulator(scene, rigid=True)
        Simulator(Scene.from_toml(scene.to_toml(tmp_path / "slab.toml")))
    assert _reorientation_warnings(caught) == [
        f"mesh: reoriented {flipped} clockwise triangles of 1000 in slab.msh"
    ]
    path.unlink()
    _write_gmsh(path, extra_node=False)  # another file under the same name
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        Simulator(scene)
    assert len(_reorientation_warnings(caught)) == 1


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("z", "mesh: points must lie in the plane z = 0"),
        ("lines only", "mesh: slab.msh has no triangles"),
        ("quads", "mesh: slab.msh has quad cells"),
        ("no group", "obstacles: no 2-D physical group 'nerve'"),
        ("a 1-D group", "target: no 2-D physical group 'wall'"),
        ("no tags", "mesh: slab.msh has no cell tags"),
    ],
)
def test_bad_meshes_are_value_errors_naming_the_field(kind, message, tmp_path) -> None:
    path = tmp_path / "slab.msh"
    groups: dict = {}
    if kind == "z":
        _write_gmsh(path, z=0.5)
    elif kind == "lines only":
        meshio.Mesh(np.zeros((3, 3)), [("line", np.array([[0, 1], [1, 2]]))]).write(
            path, file_format="gmsh22", binary=False
        )
    elif kind == "quads":
        meshio.Mesh(
            np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]]), [("quad", np.array([[0, 1, 2, 3]]))]
        ).write(path, file_format="gmsh22", binary=False)
    elif kind == "no tags":
        path = tmp_path / "slab.vtu"
        nodes, triangles, _ = _grid_mesh()
        meshio.Mesh(np.c_[nodes, np.zeros(len(nodes))], [("triangle", triangles)]).write(path)
        message = "mesh: slab.vtu has no cell tags"
        groups = {"obstacles": ["vessel"]}
    else:
        _write_gmsh(path)
        groups = {"obstacles": ["nerve"]} if kind == "no group" else {"target": "wall"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError) as err:
            read_mesh(path, **groups)
    assert str(err.value).startswith(message), str(err.value)


# --- the command line -------------------------------------------------------------------------------------


def _labels_file(tmp_path: Path) -> Path:
    path = tmp_path / "labels.npy"
    np.save(path, _synthetic_labels())
    return path


def _from_labels_args(source: Path, out: Path, *extra: str) -> list[str]:
    spacing = ["--spacing", "0.5,0.4", "--origin", "10,-5"] if source.suffix == ".npy" else []
    return [
        "scene",
        "from-labels",
        str(source),
        *spacing,
        "--tissue",
        "1",
        "--obstacle",
        "2=vessel",
        "--obstacle",
        "3=bone",
        "--target",
        "4",
        "--entry",
        "9.7,17",
        "--heading",
        "0",
        "--tolerance",
        "0.2",
        "-o",
        str(out),
        *extra,
    ]


def test_from_labels_writes_the_scene_and_its_figure(tmp_path, capsys) -> None:
    out = tmp_path / "out" / "knee.toml"
    out.parent.mkdir()
    assert main(_from_labels_args(_labels_file(tmp_path), out)) == 0
    printed = capsys.readouterr().out
    assert "3 obstacles (hole-1, vessel, bone)" in printed and f"figure: {out.with_suffix('.png')}" in printed
    scene = Scene.from_toml(out)
    assert scene.name == "knee" and len(scene.obstacles) == 3
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    # What the image does not give is said, in the output and at the head of the file.
    assert "tissue and needle properties are the default scene's (Young's modulus 0.04 MPa" in printed
    assert out.read_text().startswith("# Outlines, entry and heading from the label image; the tissue's")


def test_from_labels_heading_is_radians_or_explicitly_degrees(tmp_path, capsys) -> None:
    source = _labels_file(tmp_path)
    args = _from_labels_args(source, tmp_path / "s.toml")
    at = args.index("--heading")
    assert main(args[:at] + ["--heading-deg", "0"] + args[at + 2 :]) == 0
    assert "heading 0 rad (0 deg)" in capsys.readouterr().out
    assert main(args[:at] + ["--heading", "90"] + args[at + 2 :]) == 2
    err = capsys.readouterr().err
    assert (
        "--heading: must be within [-π, π], headings are in radians (got 90; if 90 is degrees, that is 1.5708 rad)"
        in err
    )


def test_from_labels_figure_of_a_nifti_names_its_scanner_axes(tmp_path, capsys, monkeypatch) -> None:
    """An axial slice's figure labels its axes R and A (mm), the RAS+ axes its scene coordinates are,
    not the tissue frame; a .npy image, without orientation, keeps x and y."""
    from needle_py.output import plots

    labels: list[tuple[str, str]] = []
    real = plots._save

    def keep(fig, path):
        labels.append((fig.axes[0].get_xlabel(), fig.axes[0].get_ylabel()))
        return real(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    path = tmp_path / "labels.nii.gz"
    nib.save(nib.Nifti1Image(_volume(), AFFINE), path)
    nifti = ["scene", "from-labels", str(path), "--slice", "k:3", "--tissue", "1", "--obstacle", "2=vessel"]
    assert (
        main([*nifti, "--target", "3", "--entry=-20.2,0", "--heading", "0", "-o", str(tmp_path / "s.toml")])
        == 0
    )
    assert main(_from_labels_args(_labels_file(tmp_path), tmp_path / "n.toml")) == 0
    (rx, ay), (x, y) = labels
    assert rx.startswith("R (mm") and ay.startswith("A (mm") and "tissue frame" not in rx + ay
    assert x.startswith("x (mm") and y.startswith("y (mm")


def test_from_labels_on_a_nifti_in_a_fresh_process(tmp_path) -> None:
    """The installed command on a NIfTI slice, outside the source tree."""
    path = tmp_path / "labels.nii.gz"
    nib.save(nib.Nifti1Image(_volume(), AFFINE), path)
    here = str(Path(needle_py.__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}
    args = [
        "scene",
        "from-labels",
        str(path),
        "--slice",
        "k:3",
        "--tissue",
        "1",
        "--obstacle",
        "2=vessel",
        "--target",
        "3",
        "--entry=-20.2,0",
        "--heading",
        "0",
        "-o",
        str(tmp_path / "s.toml"),
    ]
    done = subprocess.run(
        [sys.executable, "-m", "needle_py.apps.cli", *args],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert Scene.from_toml(tmp_path / "s.toml").obstacles[0].name == "vessel"


@pytest.mark.parametrize(
    ("change", "option"),
    [
        (("--tissue", "7"), "--tissue: label 7 is not in the image"),
        (("--target", "9"), "--target: label 9 is not in the image"),
        (("--obstacle", "8=nerve"), "--obstacle[8]: label 8 is not in the image"),
        (("--entry", "30,17"), "--entry: (30, 17) is"),
        (("--entry", "30"), "--entry: expected X,Y"),
        (("--slice", "k:99"), "--slice: index 99 out of range"),
        (("--tissue", "5"), "--tissue: label 5 has no region"),
        (("file", "labels.png"), "FILE: expected a .nii, .nii.gz or .npy"),
        (("file", "missing.npy"), "FILE: not found"),
    ],
)
def test_from_labels_bad_input_exits_2_naming_the_field_and_writes_nothing(
    change, option, tmp_path, capsys
) -> None:
    source = _labels_file(tmp_path)
    if change[0] == "--slice":
        source = tmp_path / "labels.nii"
        nib.save(nib.Nifti1Image(_volume(), AFFINE), source)
        args = [
            "scene",
            "from-labels",
            str(source),
            "--slice",
            change[1],
            "--tissue",
            "1",
            "--target",
            "3",
            "--entry=-20,0",
            "--heading",
            "0",
            "-o",
            str(tmp_path / "s.toml"),
        ]
    elif change[0] == "file":
        (tmp_path / "labels.png").write_bytes(b"")
        args = _from_labels_args(tmp_path / change[1], tmp_path / "s.toml")
    else:
        labels = _synthetic_labels()
        labels[5, 5] = 5  # label 5: one pixel
        np.save(source, labels)
        args = _from_labels_args(source, tmp_path / "s.toml")
        if change[0] == "--obstacle":
            args[args.index("2=vessel")] = change[1]
        else:
            args[args.index(change[0]) + 1] = change[1]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"needle-plan: error: {option}"), err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_scene_file_naming_a_missing_mesh_is_refused(tmp_path) -> None:
    path = (
        Scene.builtin("small")
        .with_changes(tissue={"mesh": str(tmp_path / "slab.msh")})
        .to_toml(tmp_path / "s.toml")
    )
    with pytest.raises(ValueError, match=r"s.toml: tissue.mesh: no such file: .*slab.msh"):
        Scene.from_toml(path)


# --- outlines the core meshes ---------------------------------------------------------------------------


def _staircase_with_a_notch() -> np.ndarray:
    """A side of slope 1/2 (a staircase, simplified to straight edges) with a notch: two edges of the
    tissue outline on one slanted line, apart. At 0.7 mm pixels the core's exact segment test read
    them as meeting ("tissue.polygon: is self-intersecting") from rounding noise."""
    i, j = np.indices((16, 16))
    lab = np.where(j * 2 <= i + 8, 1, 0)
    lab[:, :2] = 1
    rows = lab[7:9, :]
    lab[7:9, :] = np.where(rows & (np.arange(16)[None, :] * 2 > 12), 0, rows)
    lab[2:4, 2:4] = 2
    return lab


def test_a_label_scene_with_collinear_outline_edges_simulates() -> None:
    scene = Scene.from_labels(
        _staircase_with_a_notch(), 0.7, tissue=1, target=2, entry=(0.0, 1.4), heading=0.0
    )
    sim = Simulator(scene)  # refused by the core before outlines were put on an exact grid
    assert len(sim.nodes) > 0


def test_the_validator_refuses_what_the_core_refuses(monkeypatch) -> None:
    """The same outline off the exact grid: the scene's check and the core's name the same two edges."""
    from needle_py import _core
    from needle_py.tissue import anatomy

    with monkeypatch.context() as m:  # traced as before: off the grid, checked without the core's rule
        m.setattr(anatomy, "_quantum", lambda *args: 0.0)
        m.setattr(geo, "_core_false_meets", lambda *args: (np.zeros(0, np.int64),) * 2)
        polygon = anatomy.outlines_from_labels(_staircase_with_a_notch(), 0.7, tissue=1, target=2).tissue
    with pytest.raises(ValueError, match=r"is self-intersecting \(edges (\d+) and (\d+) meet\)") as core:
        _core.mesh_polygon(np.ascontiguousarray(polygon), 100.0)
    pair = geo.self_intersection(polygon)
    assert pair is not None and f"edges {pair[0]} and {pair[1]} meet" in str(core.value)
    with pytest.raises(ValueError, match=r"^tissue.polygon: self-intersecting"):
        Scene.default().replace_tissue(polygon=polygon, fixed_edges=[0])
