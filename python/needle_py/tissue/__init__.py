"""The tissue and its simulator: a scene, from TOML, label images or meshes, and the finite-element
tissue coupled with the needle that steps it.

>>> from needle_py.tissue import Scene, Simulator
>>> scene = Scene.builtin("small")
>>> sim = Simulator(scene)
>>> y = sim.initial_state()
>>> sim.reduced(y).shape  # (x, y, heading, L) in the tissue frame
(4,)

:class:`Scene` (``scene``) is plain validated data, :class:`Scene3` (``scene3``) its 3-D
counterpart up to the arrays the 3-D simulator takes; :mod:`.anatomy` turns label images and mesh files
into its polygons and meshes; :mod:`.mesh3d` makes the tetrahedral meshes of a 3-D tissue (a box, label
volumes, tetra files) and the closed surfaces of masks; :func:`solve_static` and :func:`mesh_polygon` (``fem``) are the
finite-element solve on its own; :class:`Simulator` (``simulator``) is the Rust needle–tissue step
behind one Python facade, the only module that talks to the compiled core's simulator.
"""

from .anatomy import (
    LabelOutlines,
    LabelSlice,
    Outline,
    TissueMesh,
    load_label_slice,
    outlines_from_labels,
    read_mesh,
)
from .fem import mesh_polygon, solve_static
from .mesh3d import (
    LabelVolume,
    Surface,
    TetraMesh,
    box_mesh,
    load_mask,
    mask_surface,
    mesh_from_masks,
    read_tetra_mesh,
)
from .scene import (
    MAX_MESH_NODES,
    Needle,
    Obstacle,
    Scene,
    Target,
    Tissue,
    Uncertainty,
    builtin_scene_names,
    suite_scene_names,
)
from .scene3 import (
    Needle3,
    Region3,
    Scene3,
    Tissue3,
    builtin_scene3_names,
    load_scene,
    read_medrad_case,
)
from .simulator import (
    DEFAULT_BAND_WIDTH,
    PARAMETER_NAMES,
    SMALL_DISPLACEMENT_LIMIT,
    Simulator,
    Simulator3,
    State,
    State3,
    restored_simulator,
    sphere_surface,
)

__all__ = [
    "DEFAULT_BAND_WIDTH",
    "LabelOutlines",
    "LabelSlice",
    "LabelVolume",
    "MAX_MESH_NODES",
    "Needle",
    "Obstacle",
    "Outline",
    "PARAMETER_NAMES",
    "SMALL_DISPLACEMENT_LIMIT",
    "Needle3",
    "Region3",
    "Scene",
    "Scene3",
    "Tissue3",
    "Simulator",
    "Simulator3",
    "State",
    "State3",
    "Surface",
    "Target",
    "TetraMesh",
    "Tissue",
    "TissueMesh",
    "Uncertainty",
    "box_mesh",
    "builtin_scene3_names",
    "builtin_scene_names",
    "load_label_slice",
    "load_mask",
    "load_scene",
    "mask_surface",
    "mesh_from_masks",
    "mesh_polygon",
    "outlines_from_labels",
    "read_medrad_case",
    "read_mesh",
    "read_tetra_mesh",
    "restored_simulator",
    "sphere_surface",
    "solve_static",
    "suite_scene_names",
]
