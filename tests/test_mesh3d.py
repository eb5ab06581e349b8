"""Tetrahedral meshes of the 3-D tissue (`needle_py.tissue.mesh3d`): the structured box, the union of grid
cubes (conforming, positively oriented, exact volume and surface), label volumes on different grids
(synthetic NIfTI files written here), the crop to a region of interest, tetra files through meshio and
the closed surfaces of masks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needle_py import _core
from needle_py.tissue.mesh3d import (
    LabelVolume,
    box_mesh,
    cubes_to_tetrahedra,
    label_volume,
    load_mask,
    mask_surface,
    mesh_from_masks,
    read_tetra_mesh,
)


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    p = nodes[tets]
    return np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) / 6


def face_counts(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct triangular faces (f, 3) and how many tetrahedra have each."""
    faces = np.sort(np.vstack([tets[:, f] for f in ([0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3])]), axis=1)
    return np.unique(faces, axis=0, return_counts=True)


def triangle_areas(nodes: np.ndarray, tris: np.ndarray) -> np.ndarray:
    p = nodes[tris]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def test_box_mesh_is_conforming_positive_and_fills_the_box() -> None:
    m = box_mesh([-1.0, 0.0, 2.0], [9.0, 8.0, 8.0], 2.0)
    assert (m.n_tetrahedra, m.n_nodes, m.n_dofs) == (6 * 5 * 4 * 3, 6 * 5 * 4, 3 * 120)
    vol = signed_volumes(m.nodes, m.tetrahedra)
    assert np.all(vol > 0)
    assert math.isclose(vol.sum(), 10 * 8 * 6, rel_tol=1e-13)
    faces, counts = face_counts(m.tetrahedra)
    assert set(counts) <= {1, 2}
    boundary = faces[counts == 1]
    on_side = np.isclose(m.nodes[boundary], [-1, 0, 2]) | np.isclose(m.nodes[boundary], [9, 8, 8])
    assert np.all(np.any(np.all(on_side, axis=1), axis=1)), "every boundary face lies on a side of the box"
    assert math.isclose(triangle_areas(m.nodes, boundary).sum(), 2 * (80 + 60 + 48), rel_tol=1e-13)
    assert "360 tetrahedra" in m.summary()


def test_a_box_not_a_multiple_of_the_element_size_is_divided_evenly() -> None:
    m = box_mesh([0, 0, 0], [5.0, 3.0, 1.0], 2.0)
    assert m.n_tetrahedra == 6 * 3 * 2 * 1
    assert math.isclose(signed_volumes(m.nodes, m.tetrahedra).sum(), 15.0, rel_tol=1e-13)


def test_any_set_of_cubes_gives_a_conforming_mesh_of_its_volume_and_surface() -> None:
    """Random cubes of an anisotropic grid: volume = cubes x cell volume; faces shared by at most two
    tetrahedra; the faces of one tetrahedron only make up the voxels' exposed cube faces (counted here)."""
    rng = np.random.default_rng(0)
    occupied = rng.random((5, 4, 6)) < 0.45
    spacing = np.array([1.0, 1.5, 0.5])
    nodes, tets, cube = cubes_to_tetrahedra(occupied, [2.0, -1.0, 0.0], spacing)
    vol = signed_volumes(nodes, tets)
    assert np.all(vol > 0)
    assert math.isclose(vol.sum(), occupied.sum() * spacing.prod(), rel_tol=1e-13)
    assert len(tets) == 6 * occupied.sum() and np.all(np.bincount(cube) == 6)
    faces, counts = face_counts(tets)
    assert set(counts) <= {1, 2}
    padded = np.pad(occupied, 1)
    exposed = 0.0
    for axis in range(3):
        changes = np.abs(np.diff(padded.astype(int), axis=axis)).sum()
        exposed += changes * np.prod(np.delete(spacing, axis))
    assert math.isclose(triangle_areas(nodes, faces[counts == 1]).sum(), exposed, rel_tol=1e-12)


def test_box_mesh_beyond_the_node_limit_is_refused_before_it_is_built() -> None:
    with pytest.raises(ValueError, match="element_size: too small"):
        box_mesh([0, 0, 0], [100, 100, 100], 0.1)
    # 61^3 = 226,981 nodes: refused from the exact count, just beyond the core's limit.
    assert 61**3 > _core.MAX_NODES
    with pytest.raises(ValueError, match="226,981 nodes"):
        box_mesh([0, 0, 0], [60, 60, 60], 1.0)
    with pytest.raises(ValueError, match="hi"):
        box_mesh([0, 0, 0], [1, 0, 1], 0.5)
    with pytest.raises(ValueError, match="element_size"):
        box_mesh([0, 0, 0], [1, 1, 1], 0.0)


# --- label volumes ------------------------------------------------------------------------------------

TISSUE_CENTRE = np.array([10.0, -20.0, 30.0])
TISSUE_RADII = np.array([20.0, 15.0, 12.0])
VESSEL_CENTRE = TISSUE_CENTRE + [5.0, 0.0, 0.0]
VESSEL_RADIUS = 5.0


def ellipsoid_volume(affine: np.ndarray, shape, centre, radii) -> np.ndarray:
    """A mask (shape) of the ellipsoid in RAS mm, sampled at the voxel centres of ``affine``."""
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    ras = ijk @ affine[:3, :3].T + affine[:3, 3]
    inside = (((ras - centre) / radii) ** 2).sum(axis=1) <= 1.0
    return inside.reshape(shape).astype(np.int16)


@pytest.fixture(scope="module")
def masks(tmp_path_factory):
    """Two NIfTI masks on different grids: the tissue on an LPS-flipped 0.8 x 0.8 x 1.5 mm grid, a
    spherical vessel on a RAS 0.5 mm grid with another origin (as Med-RAD's masks are)."""
    nib = pytest.importorskip("nibabel")
    folder = tmp_path_factory.mktemp("masks")
    tissue_affine = np.diag([-0.8, -0.8, 1.5, 1.0])
    tissue_affine[:3, 3] = [40.0, 5.0, 10.0]
    tissue = ellipsoid_volume(tissue_affine, (80, 60, 30), TISSUE_CENTRE, TISSUE_RADII)
    vessel_affine = np.diag([0.5, 0.5, 0.5, 1.0])
    vessel_affine[:3, 3] = VESSEL_CENTRE - 7.0
    vessel = ellipsoid_volume(vessel_affine, (28, 28, 28), VESSEL_CENTRE, VESSEL_RADIUS)
    paths = []
    for name, data, affine in (("tissue", tissue, tissue_affine), ("vessel", vessel, vessel_affine)):
        path = folder / f"{name}.nii.gz"
        nib.save(nib.Nifti1Image(data, affine), str(path))
        paths.append(path)
    return paths


def test_mesh_from_masks_resamples_every_mask_through_its_affine(masks) -> None:
    tissue, vessel = (load_mask(p) for p in masks)
    assert tissue.mask.shape != vessel.mask.shape
    h = 2.0
    m = mesh_from_masks(tissue, h, regions=[vessel])
    vol = signed_volumes(m.nodes, m.tetrahedra)
    assert np.all(vol > 0)
    exact = 4 / 3 * math.pi * TISSUE_RADII.prod()
    assert abs(vol.sum() - exact) < 0.08 * exact, (vol.sum(), exact)
    centroids = m.nodes[m.tetrahedra].mean(axis=1)
    r = np.sqrt((((centroids - TISSUE_CENTRE) / TISSUE_RADII) ** 2).sum(axis=1))
    assert r.max() < 1 + 2 * h / TISSUE_RADII.min()
    in_vessel = m.labels == m.groups["vessel"]
    assert in_vessel.sum() > 0 and m.groups == {"tissue": 0, "vessel": 1}
    d = np.linalg.norm(centroids - VESSEL_CENTRE, axis=1)
    assert d[in_vessel].max() < VESSEL_RADIUS + h
    assert d[~in_vessel].min() > VESSEL_RADIUS - 2 * h
    assert abs(vol[in_vessel].sum() - 4 / 3 * math.pi * VESSEL_RADIUS**3) < 0.35 * 4 / 3 * math.pi * 125
    faces, counts = face_counts(m.tetrahedra)
    assert set(counts) <= {1, 2}


def test_region_of_interest_crops_the_mesh_and_an_empty_one_is_refused(masks) -> None:
    tissue = load_mask(masks[0])
    lo, hi = TISSUE_CENTRE - [5, 6, 7], TISSUE_CENTRE + [8, 6, 4]
    m = mesh_from_masks(tissue, 1.5, region_of_interest=(lo, hi))
    assert np.all(m.nodes >= lo - 1e-9) and np.all(m.nodes <= hi + 1.5)
    assert m.n_tetrahedra > 0
    with pytest.raises(ValueError, match="region_of_interest"):
        mesh_from_masks(tissue, 1.5, region_of_interest=(TISSUE_CENTRE + 100, TISSUE_CENTRE + 110))


def _on_mesh(m, p: np.ndarray) -> bool:
    """Whether point p (3,) lies in a tetrahedron of m (barycentric coordinates all >= 0)."""
    a = m.nodes[m.tetrahedra]
    T = np.stack([a[:, 1] - a[:, 0], a[:, 2] - a[:, 0], a[:, 3] - a[:, 0]], axis=-1)
    lam = np.linalg.solve(T, (p - a[:, 0])[..., None])[..., 0]
    return bool(np.any((lam >= -1e-12).all(axis=1) & (lam.sum(axis=1) <= 1 + 1e-12)))


def test_mesh_from_masks_meshes_the_cube_of_an_included_point() -> None:
    """A point of the mask whose cube's centre lies outside it (an entry on the organ's surface, as a
    Med-RAD liver start's was) is on the mesh once included; a point outside the mask is not."""
    ball = np.linalg.norm(np.indices((40, 40, 40)).T + 0.5 - 20.0, axis=-1).T <= 15.0
    tissue = LabelVolume(ball, np.eye(4), "ball")
    plain = mesh_from_masks(tissue, 4.0)
    voxels = np.argwhere(ball).astype(float)
    off = [
        p for p in voxels[np.argsort(-np.linalg.norm(voxels - 19.5, axis=1))][:200] if not _on_mesh(plain, p)
    ]
    assert off, "some voxel of the mask's surface is off the plain mesh"
    point = off[0]
    outside = np.array([0.0, 0.0, 0.0])
    assert tissue.contains(point[None])[0] and not tissue.contains(outside[None])[0]
    included = mesh_from_masks(tissue, 4.0, include=np.vstack([point, outside]))
    assert _on_mesh(included, point) and not _on_mesh(included, outside)
    assert len(included.tetrahedra) == len(plain.tetrahedra) + 6  # one cube more


def test_mesh_from_masks_solves_held_on_one_side() -> None:
    """A synthetic slab mask meshed and solved: the mesh is usable as it comes (no reoriented or flat
    tetrahedra, one body)."""
    affine = np.diag([1.0, 1.0, 1.0, 1.0])
    data = np.zeros((12, 8, 6), np.int16)
    data[1:11, 1:7, 1:5] = 1
    m = mesh_from_masks(label_volume(data, affine, "slab"), 2.0)
    fixed = np.flatnonzero(m.nodes[:, 0] < m.nodes[:, 0].min() + 1e-9)
    forces = np.zeros_like(m.nodes)
    forces[np.argmax(m.nodes[:, 0]), 2] = 0.01
    from needle_py.tissue.fem import solve_static

    u = solve_static(m.nodes, m.tetrahedra, 1.0, 0.45, fixed, forces)
    assert u[np.argmax(m.nodes[:, 0]), 2] > 0


def test_mask_surface_is_closed_outward_and_in_world_millimetres(masks) -> None:
    """Marching cubes of the vessel (and of the flipped tissue grid): every edge in two faces, positive
    enclosed volume close to the ball's, vertices on the ball to within a voxel."""
    vessel, tissue = load_mask(masks[1]), load_mask(masks[0])
    for volume, centre, radii, voxel in (
        (vessel, VESSEL_CENTRE, np.full(3, VESSEL_RADIUS), 0.5),
        (tissue, TISSUE_CENTRE, TISSUE_RADII, 1.5),
    ):
        s = mask_surface(volume)
        edges = np.sort(np.vstack([s.faces[:, [0, 1]], s.faces[:, [1, 2]], s.faces[:, [2, 0]]]), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert np.all(counts == 2), "closed and manifold"
        exact = 4 / 3 * math.pi * radii.prod()
        assert s.volume() > 0 and abs(s.volume() - exact) < 0.1 * exact
        r = np.sqrt((((s.vertices - centre) / radii) ** 2).sum(axis=1))
        assert np.all(np.abs(r - 1) < 1.5 * voxel / radii.min())


def _edge_counts(faces: np.ndarray) -> np.ndarray:
    edges = np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(edges, axis=0, return_counts=True)[1]


@pytest.mark.parametrize("touch", ["edge", "corner", "random"])
def test_mask_surface_is_manifold_where_voxels_touch_only_diagonally(touch) -> None:
    """Voxels that share only an edge or a corner put marching cubes at level 1/2 exactly on its
    ambiguous saddles, where scikit-image's Lewiner tables returned edges of four faces (9 of 350,000
    on the Med-RAD brain case's vessels; 6 on the first of these random masks): the surface must be
    closed and manifold there too."""
    masks = []
    if touch == "edge":
        m = np.zeros((6, 6, 6), bool)
        m[1:3, 1:3, 1:5] = m[3:5, 3:5, 1:5] = True
        masks.append(m)
    elif touch == "corner":
        m = np.zeros((6, 6, 6), bool)
        m[1:3, 1:3, 1:3] = m[3:5, 3:5, 3:5] = True
        masks.append(m)
    else:
        rng = np.random.default_rng(0)
        masks += [rng.random((5, 5, 5)) < 0.35 for _ in range(20)]
    for m in masks:
        s = mask_surface(LabelVolume(m, np.diag([0.5, 0.5, 0.5, 1.0]), "touching"))
        assert np.all(_edge_counts(s.faces) == 2), "closed and manifold"
        assert s.volume() > 0


# --- files --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".vtu", ".msh"])
def test_tetra_files_are_read_with_their_groups(tmp_path, suffix: str) -> None:
    meshio = pytest.importorskip("meshio")
    box = box_mesh([0, 0, 0], [4, 2, 2], 1.0)
    tets = box.tetrahedra.copy()
    tets[:5, [1, 2]] = tets[:5, [2, 1]]  # five inverted
    labels = np.where(box.nodes[box.tetrahedra].mean(axis=1)[:, 0] < 2, 1, 2).astype(np.int32)
    extra = np.vstack([box.nodes, [[9.0, 9.0, 9.0]]])  # a point of no tetrahedron
    cells = [("tetra", tets)]
    if suffix == ".msh":
        mesh = meshio.Mesh(
            extra,
            cells,
            cell_data={"gmsh:physical": [labels], "gmsh:geometrical": [labels]},
            field_data={"near": np.array([1, 3]), "far": np.array([2, 3])},
        )
        meshio.write(str(tmp_path / f"m{suffix}"), mesh, file_format="gmsh22", binary=False)
    else:
        meshio.write(
            str(tmp_path / f"m{suffix}"), meshio.Mesh(extra, cells, cell_data={"CellEntityIds": [labels]})
        )
    with pytest.warns(UserWarning, match="reoriented 5 inverted tetrahedra"):
        m = read_tetra_mesh(tmp_path / f"m{suffix}")
    assert m.n_nodes == box.n_nodes and m.n_tetrahedra == box.n_tetrahedra
    assert np.all(signed_volumes(m.nodes, m.tetrahedra) > 0)
    np.testing.assert_array_equal(m.labels, labels)
    if suffix == ".msh":
        assert m.groups == {"near": 1, "far": 2}


def test_a_file_without_tetrahedra_is_refused(tmp_path) -> None:
    meshio = pytest.importorskip("meshio")
    path = tmp_path / "tri.vtu"
    meshio.write(str(path), meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))]))
    with pytest.raises(ValueError, match="mesh: tri.vtu has no tetrahedra"):
        read_tetra_mesh(path)


def test_cube_corner_offsets_cover_the_unit_cube_once() -> None:
    """The six tetrahedra of one cube: volume 1/6 each, together the cube, all through its diagonal."""
    nodes, tets, _ = cubes_to_tetrahedra(np.ones((1, 1, 1), bool), [0, 0, 0], [1, 1, 1])
    assert len(nodes) == 8 and np.allclose(signed_volumes(nodes, tets), 1 / 6)
    lo, hi = (int(np.argmin(nodes.sum(1))), int(np.argmax(nodes.sum(1))))
    assert all(lo in t and hi in t for t in tets)
    assert len({tuple(sorted(t)) for t in tets}) == 6
