"""A 3-D insertion as files ParaView and 3D Slicer open (model §14): per stage, the deformed tetrahedral
mesh with its displacement, the needle's world polyline and the obstacles' and target's surfaces where
the tissue has carried them, and a ParaView collection (``.pvd``) that plays them as a time series.

Every file is written whole or not at all, and the collection last: a series cut short has no ``.pvd``.

Plans leave as a VTK file of their tip paths (:func:`write_plans_vtk`), a chosen plan with its uncertainty
tube (:func:`write_tube_vtk`), and as 3D Slicer markups curves
(:func:`write_markups_curve`, ``.mrk.json`` in RAS millimetres), which Slicer shows over the images
the scene was made from.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from needle_py._util.arrays import float_array
from needle_py._util.extras import require
from needle_py._util.files import atomic_path, write_text

#: The markups file schema the curves follow (3D Slicer's).
MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/"
    "markups-schema-v1.0.3.json#"
)


def _write(
    meshio: Any, path: Path, points: np.ndarray, cells: list[tuple[str, np.ndarray]], **data: Any
) -> None:
    with atomic_path(path) as tmp:
        meshio.write(tmp, meshio.Mesh(points, cells, point_data=data or None), file_format="vtu")


def write_vtk_series(sim: Any, states: Sequence[Any], directory: str | Path, stem: str = "insertion") -> Path:
    """Write ``states`` (a rollout of the 3-D simulator ``sim``) into ``directory``; return the ``.pvd``.

    Per stage ``k``: ``{stem}_tissue_{k:04d}.vtu`` (the mesh at φ = X + U with point data
    ``displacement`` and ``displacement_magnitude``, mm), ``{stem}_needle_{k:04d}.vtu`` (the shaft
    φ(P_0) … φ(P_k) as line cells) and ``{stem}_surfaces_{k:04d}.vtu`` (obstacles and target moved by
    U, with a ``surface`` index per vertex: 0, 1, … for the obstacles, the last for the target).
    """
    meshio = require("meshio", "anatomy", "Writing VTK files")
    if not states:
        raise ValueError("states: expected at least one state")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    nodes = np.asarray(sim.nodes, float)
    tets = np.asarray(sim.tetrahedra, np.int64)
    surfaces = sim.surfaces()
    entries = []
    for k, y in enumerate(states):
        u = np.asarray(y.displacements, float)
        _write(
            meshio,
            out / f"{stem}_tissue_{k:04d}.vtu",
            nodes + u,
            [("tetra", tets)],
            displacement=u,
            displacement_magnitude=np.linalg.norm(u, axis=1),
        )
        shaft = np.asarray(y.shaft_world(), float)
        lines = (
            np.column_stack([np.arange(len(shaft) - 1), np.arange(1, len(shaft))]) if len(shaft) > 1 else None
        )
        _write(
            meshio,
            out / f"{stem}_needle_{k:04d}.vtu",
            shaft,
            [("line", lines)] if lines is not None else [("vertex", np.zeros((1, 1), np.int64))],
        )
        if surfaces:
            points, triangles, index, offset = [], [], [], 0
            for i, (v, t) in enumerate(surfaces):
                points.append(sim.world_points(y, v))
                triangles.append(np.asarray(t, np.int64) + offset)
                index.append(np.full(len(v), i, np.int64))
                offset += len(v)
            _write(
                meshio,
                out / f"{stem}_surfaces_{k:04d}.vtu",
                np.concatenate(points),
                [("triangle", np.concatenate(triangles))],
                surface=np.concatenate(index),
            )
        parts = ["tissue", "needle"] + (["surfaces"] if surfaces else [])
        entries += [
            f'    <DataSet timestep="{k}" part="{p}" file="{stem}_{name}_{k:04d}.vtu"/>'
            for p, name in enumerate(parts)
        ]
    pvd = out / f"{stem}.pvd"
    write_text(
        pvd,
        '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n  <Collection>\n'
        + "\n".join(entries)
        + "\n  </Collection>\n</VTKFile>\n",
    )
    return pvd


def write_markups_curve(path: str | Path, points: Any, name: str = "plan") -> Path:
    """A 3D Slicer markups curve (``.mrk.json``) through ``points`` (k, 3), RAS mm, named ``name``;
    written whole or not at all."""
    path = Path(path)
    if not path.name.endswith(".mrk.json"):
        raise ValueError(f"path: markups files end in .mrk.json, got {path.name}")
    p = float_array("points", points, (None, 3))
    if len(p) < 2:
        raise ValueError(f"points: a curve needs at least 2 points, got {len(p)}")
    markup = {
        "type": "Curve",
        "name": str(name),
        "coordinateSystem": "RAS",
        "coordinateUnits": "mm",
        "controlPoints": [
            {
                "id": str(i + 1),
                "label": f"{name}-{i + 1}",
                "position": q.tolist(),
                "positionStatus": "defined",
            }
            for i, q in enumerate(p)
        ],
    }
    write_text(path, json.dumps({"@schema": MARKUPS_SCHEMA, "markups": [markup]}, indent=2) + "\n")
    return path


def write_plans_vtk(path: str | Path, paths: Sequence[Any]) -> Path:
    """The tip paths of plans (each (T+1, 3), mm) as one ``.vtu`` of line cells with a ``plan`` index
    per point; written whole or not at all."""
    meshio = require("meshio", "anatomy", "Writing VTK files")
    path = Path(path)
    if path.suffix != ".vtu":
        raise ValueError(f"path: expected a .vtu file, got {path.name}")
    if not paths:
        raise ValueError("paths: expected at least one plan")
    points, lines, index, offset = [], [], [], 0
    for i, q in enumerate(paths):
        q = float_array(f"paths[{i}]", q, (None, 3))
        points.append(q)
        lines.append(np.column_stack([np.arange(len(q) - 1), np.arange(1, len(q))]) + offset)
        index.append(np.full(len(q), i, np.int64))
        offset += len(q)
    _write(
        meshio, path, np.concatenate(points), [("line", np.concatenate(lines))], plan=np.concatenate(index)
    )
    return path


def tube_rings(path: Any, covs: Any, k_sigma: float = 2.0, n_ring: int = 24) -> np.ndarray:
    """The rings of a plan's uncertainty tube, (T+1, n_ring, 3) mm: at stage t, the ``k_sigma`` ellipse
    of the tip deviation's marginal in the plane normal to the path at ``path[t]``.

    With N_t (3, 2) an orthonormal basis of that plane (the tangent by central differences) and
    C_t = N_tᵀ Σ_t N_t = V diag(λ) Vᵀ, the ring is P_t + k N_t V diag(√λ) (cos θ, sin θ) at n_ring angles
    θ: its support in each direction v of the plane is k √(vᵀ Σ_t v), the k-sigma bound of the deviation
    across the path. A zero covariance gives a ring of one point.

    Parameters
    ----------
    path : (T+1, 3)
        Nominal tip path, mm.
    covs : (T+1, 3, 3)
        Covariance of the tip deviation at each stage (``apriori().cov[:, :3, :3]``), mm².
    """
    p = float_array("path", path, (None, 3))
    n = len(p)
    sigma = float_array("covs", covs, (n, 3, 3))
    if not (math.isfinite(k_sigma) and k_sigma > 0):
        raise ValueError(f"k_sigma: must be > 0, got {k_sigma!r}")
    if n_ring < 3:
        raise ValueError(f"n_ring: must be >= 3, got {n_ring!r}")
    tangent = np.gradient(p, axis=0) if n > 1 else np.array([[1.0, 0.0, 0.0]])
    norm = np.linalg.norm(tangent, axis=1)
    tangent = np.where(norm[:, None] > 0, tangent / np.where(norm > 0, norm, 1.0)[:, None], [1.0, 0.0, 0.0])
    # A first normal: the tangent crossed with the axis it is least along; the second completes the frame.
    axis = np.eye(3)[np.argmin(np.abs(tangent), axis=1)]
    n1 = np.cross(tangent, axis)
    n1 /= np.linalg.norm(n1, axis=1)[:, None]
    basis = np.stack([n1, np.cross(tangent, n1)], axis=2)  # (T+1, 3, 2)
    marginal = np.einsum("tia,tij,tjb->tab", basis, 0.5 * (sigma + np.swapaxes(sigma, 1, 2)), basis)
    values, vectors = np.linalg.eigh(marginal)
    scale = vectors * np.sqrt(np.clip(values, 0.0, None))[:, None, :]  # V diag(√λ)
    theta = 2 * np.pi * np.arange(n_ring) / n_ring
    circle = np.stack([np.cos(theta), np.sin(theta)])  # (2, n_ring)
    return p[:, None, :] + k_sigma * np.einsum("tia,tab,bk->tki", basis, scale, circle)


def write_tube_vtk(path: str | Path, centre: Any, covs: Any, k_sigma: float = 2.0, n_ring: int = 24) -> Path:
    """The nominal tip path and its uncertainty tube (:func:`tube_rings`) as one ``.vtu``: the path's
    T+1 points first (line cells), then the rings' (T+1)·n_ring points, consecutive rings joined by quad
    cells; point data ``stage`` and ``part`` (0 the path, 1 the tube). Written whole or not at all."""
    meshio = require("meshio", "anatomy", "Writing VTK files")
    path = Path(path)
    if path.suffix != ".vtu":
        raise ValueError(f"path: expected a .vtu file, got {path.name}")
    rings = tube_rings(centre, covs, k_sigma, n_ring)
    n = len(rings)
    if n < 2:
        raise ValueError(f"centre: a tube needs at least 2 points, got {n}")
    line = np.column_stack([np.arange(n - 1), np.arange(1, n)])
    at = n + np.arange(n * n_ring).reshape(n, n_ring)  # the index of ring t's point k
    nxt = np.roll(at, -1, axis=1)
    quads = np.stack([at[:-1], nxt[:-1], nxt[1:], at[1:]], axis=2).reshape(-1, 4)
    _write(
        meshio,
        path,
        np.concatenate([np.asarray(centre, float), rings.reshape(-1, 3)]),
        [("line", line), ("quad", quads)],
        stage=np.concatenate([np.arange(n), np.repeat(np.arange(n), n_ring)]),
        part=np.concatenate([np.zeros(n, np.int64), np.ones(n * n_ring, np.int64)]),
    )
    return path
