"""Scene format, validation and the geometry of the shipped scenes."""

from __future__ import annotations

import copy
import itertools
import json
import math
import re
from importlib import resources

import numpy as np
import pytest
from matplotlib.path import Path as MplPath

from needle_py._util import geometry as geo
from needle_py.tissue.scene import MAX_MESH_NODES, Obstacle, Scene, Target, Uncertainty


@pytest.fixture(scope="module")
def default() -> Scene:
    return Scene.default()


def default_dict() -> dict:
    return copy.deepcopy(Scene.default().to_dict())


# --- the default scene --------------------------------------------------------------------------------


def test_default_scene_is_as_documented(default: Scene) -> None:
    t, n, u = default.tissue, default.needle, default.uncertainty
    assert default.name == "default"
    np.testing.assert_array_equal(t.polygon, [[0, 0], [100, 0], [100, 80], [0, 80]])
    assert t.polygon.dtype == np.float64 and not t.polygon.flags.writeable
    assert t.fixed_edges == (1,)  # vertex 1 -> 2: x = 100
    np.testing.assert_array_equal(t.polygon[[1, 2], 0], [100, 100])
    assert (t.youngs_modulus, t.poisson_ratio, t.element_size) == (0.04, 0.45, 2.0)
    assert 1_500 <= t.estimated_node_count <= 5_000
    np.testing.assert_array_equal(n.entry, [0, 40])
    assert n.heading == 0.0
    assert n.max_curvature == pytest.approx(1 / 60, rel=1e-15)
    assert (n.insertion_min, n.insertion_max) == (1.0, 3.0)
    assert (n.friction, n.cutting_force, n.kernel_radius) == (0.002, 0.05, 2.0)
    assert 2 <= len(default.obstacles) <= 3
    assert [o.name for o in default.obstacles] == ["vessel", "gland", "bone"]
    assert default.target.is_disc and default.target.radius == 2.0
    assert 65 <= default.target.center[0] <= 75 and 40 <= default.target.center[1] <= 50
    assert u == Uncertainty()
    assert u.initial_heading == pytest.approx(math.radians(1))
    assert (u.log_sigma_youngs_modulus, u.log_sigma_friction, u.log_sigma_cutting_force) == (0.2, 0.25, 0.25)
    assert (u.sigma_poisson_ratio, u.sigma_insertion, u.sigma_curvature) == (0.0, 0.05, 0.002)
    assert (u.imaging_noise, u.initial_position) == (0.5, 0.3)


def test_default_obstacles_leave_wide_gaps(default: Scene) -> None:
    polys = [o.polygon for o in default.obstacles]
    for a, b in itertools.combinations(polys, 2):
        gap = min(geo.distance_to_boundary(a, b).min(), geo.distance_to_boundary(b, a).min())
        assert gap >= 4.0


def test_fingerprint_is_stable_and_tracks_content(default: Scene) -> None:
    fp = default.fingerprint()
    assert re.fullmatch(r"[0-9a-f]{64}", fp)
    assert Scene.default().fingerprint() == fp
    assert Scene.from_dict(default.to_dict()).fingerprint() == fp
    assert default.with_changes(name="renamed").fingerprint() == fp  # the name is not content
    assert default.replace_tissue(youngs_modulus=0.02).fingerprint() != fp
    assert default.replace_uncertainty(imaging_noise=0.6).fingerprint() != fp
    assert default.with_changes(obstacles=default.obstacles[:2]).fingerprint() != fp


def test_to_dict_round_trips(default: Scene) -> None:
    d = default.to_dict()
    json.dumps(d, allow_nan=False)  # plain data only
    again = Scene.from_dict(d)
    assert again == default and hash(again) == hash(default)
    assert again.to_dict() == d
    polygon_target = default.with_changes(target={"polygon": [[68, 43], [72, 43], [72, 47], [68, 47]]})
    assert polygon_target.target.center is None and polygon_target.target.radius is None
    assert Scene.from_dict(polygon_target.to_dict()) == polygon_target


def test_from_toml_names_file_and_stem(tmp_path) -> None:
    text = (resources.files("needle_py.tissue") / "scenes" / "default.toml").read_text()
    unnamed = tmp_path / "copy.toml"
    unnamed.write_text(text.replace('name = "default"', ""))
    assert Scene.from_toml(unnamed).name == "copy"
    assert Scene.from_toml(unnamed).fingerprint() == Scene.default().fingerprint()
    bad = tmp_path / "bad.toml"
    bad.write_text("[tissue\n")
    with pytest.raises(ValueError, match=r"bad\.toml: malformed TOML"):
        Scene.from_toml(bad)
    invalid = tmp_path / "invalid.toml"
    invalid.write_text(text.replace("poisson_ratio = 0.45", "poisson_ratio = 0.5"))
    with pytest.raises(
        ValueError, match=r"invalid\.toml: tissue\.poisson_ratio: must be < 0\.5 \(got 0\.5\)"
    ):
        Scene.from_toml(invalid)
    with pytest.raises(FileNotFoundError):
        Scene.from_toml(tmp_path / "missing.toml")


def test_changes_are_validated(default: Scene) -> None:
    assert default.replace_tissue(youngs_modulus=0.02).tissue.youngs_modulus == 0.02
    assert default.replace_needle(max_curvature=0.02).needle.max_curvature == 0.02
    with pytest.raises(ValueError, match=r"tissue\.poisson_ratio: must be < 0\.5"):
        default.replace_tissue(poisson_ratio=0.5)
    with pytest.raises(ValueError, match=r"tissue\.bogus: unknown key"):
        default.replace_tissue(bogus=1)
    with pytest.raises(ValueError, match=r"target: overlaps obstacles\[0\]"):
        default.with_changes(target={"center": [44.0, 41.8]})
    clash = Obstacle("clash", default.obstacles[0].polygon + 1.0)
    with pytest.raises(ValueError, match=r"obstacles\[3\]\.polygon: overlaps or touches obstacles\[0\]"):
        default.with_changes(obstacles=(*default.obstacles, clash))


def test_target_contains_and_centroid() -> None:
    disc = Target(center=[1.0, 2.0], radius=1.0)
    np.testing.assert_array_equal(disc.contains([[1, 2], [2, 2], [2.1, 2]]), [True, True, False])
    assert disc.contains([1.5, 2.5]).shape == ()
    np.testing.assert_array_equal(disc.centroid, [1, 2])
    square = Target(polygon=[[0, 0], [2, 0], [2, 2], [0, 2]])
    np.testing.assert_allclose(square.centroid, [1, 1])
    np.testing.assert_array_equal(square.contains([[1, 1], [3, 1]]), [True, False])


# --- rejected scenes: one case per rule, each naming the field by its TOML path ------------------------

BOWTIE = [[20.0, 10.0], [30.0, 20.0], [30.0, 10.0], [20.0, 20.0]]


def _set(path: str, value):
    """Mutator setting the dotted TOML path `path` (e.g. "obstacles.1.polygon") to `value`."""

    def mutate(d: dict) -> None:
        *parents, last = path.split(".")
        for p in parents:
            d = d[int(p)] if p.isdigit() else d[p]
        d[int(last) if last.isdigit() else last] = value

    return mutate


def _delete(path: str):
    def mutate(d: dict) -> None:
        *parents, last = path.split(".")
        for p in parents:
            d = d[int(p)] if p.isdigit() else d[p]
        del d[last]

    return mutate


def _add_obstacle(polygon, name="extra"):
    return lambda d: d["obstacles"].append({"name": name, "polygon": polygon})


def _l_shaped_tissue(d: dict) -> None:
    # The notch x < 60, y > 60 is outside; every vertex of the triangle is inside, one edge crosses it.
    d["tissue"]["polygon"] = [[0, 0], [100, 0], [100, 80], [60, 80], [60, 60], [0, 60]]
    d["obstacles"] = [{"name": "a", "polygon": [[58, 50], [65, 70], [50, 58]]}]


def _vertex_out(d: dict) -> None:
    d["obstacles"][0]["polygon"][0] = [150.0, 43.7]


def _repeat_vertex(d: dict) -> None:
    poly = d["obstacles"][1]["polygon"]
    poly.insert(3, list(poly[3]))


def _close_polygon(d: dict) -> None:
    poly = d["tissue"]["polygon"]
    poly.append(list(poly[0]))


REJECTED = {
    # tissue material and mesh
    "nu = 0.5": (_set("tissue.poisson_ratio", 0.5), r"tissue\.poisson_ratio: must be < 0\.5 \(got 0\.5\)"),
    "nu > 0.5": (_set("tissue.poisson_ratio", 0.7), r"tissue\.poisson_ratio: must be < 0\.5"),
    "nu = -1": (_set("tissue.poisson_ratio", -1.0), r"tissue\.poisson_ratio: must be > -1"),
    "E = 0": (_set("tissue.youngs_modulus", 0.0), r"tissue\.youngs_modulus: must be > 0"),
    "E < 0": (_set("tissue.youngs_modulus", -0.04), r"tissue\.youngs_modulus: must be > 0"),
    "E nan": (_set("tissue.youngs_modulus", float("nan")), r"tissue\.youngs_modulus: must be finite"),
    "E string": (_set("tissue.youngs_modulus", "0.04"), r"tissue\.youngs_modulus: must be a number"),
    "h = 0": (_set("tissue.element_size", 0.0), r"tissue\.element_size: must be > 0"),
    "h < 0": (_set("tissue.element_size", -2.0), r"tissue\.element_size: must be > 0"),
    "h huge": (_set("tissue.element_size", 70.0), r"tissue\.element_size: must be <= half"),
    "h tiny": (_set("tissue.element_size", 0.1), r"tissue\.element_size: too small"),
    "h bool": (_set("tissue.element_size", True), r"tissue\.element_size: must be a number"),
    "fixed empty": (_set("tissue.fixed_edges", []), r"tissue\.fixed_edges: must not be empty"),
    "fixed range": (_set("tissue.fixed_edges", [4]), r"tissue\.fixed_edges: edge 4 out of range"),
    "fixed negative": (_set("tissue.fixed_edges", [-1]), r"tissue\.fixed_edges: edge -1 out of range"),
    "fixed twice": (_set("tissue.fixed_edges", [1, 1]), r"tissue\.fixed_edges: edge 1 listed twice"),
    "fixed float": (_set("tissue.fixed_edges", [1.0]), r"tissue\.fixed_edges: .*integers"),
    "fixed scalar": (_set("tissue.fixed_edges", 1), r"tissue\.fixed_edges: must be a list"),
    # polygons
    "2 vertices": (_set("tissue.polygon", [[0, 0], [100, 0]]), r"tissue\.polygon: must have at least 3"),
    "3-d vertices": (
        _set("obstacles.0.polygon", [[40, 40, 0], [45, 40, 0], [45, 45, 0]]),
        r"obstacles\[0\]\.polygon: must be a list of \[x, y\] vertices",
    ),
    "ragged": (_set("obstacles.0.polygon", [[40, 40], [45], [45, 45]]), r"obstacles\[0\]\.polygon: must be"),
    "flat list": (_set("tissue.polygon", [0, 0, 100, 0, 100, 80]), r"tissue\.polygon: must be a list of"),
    "vertex nan": (
        _set("tissue.polygon", [[0, 0], [100, float("nan")], [100, 80], [0, 80]]),
        r"tissue\.polygon\[1\]\[1\]: must be finite \(got nan\)",
    ),
    "vertex inf": (
        _set("obstacles.2.polygon", [[50, 50], [60, 50], [60, float("inf")]]),
        r"obstacles\[2\]\.polygon\[2\]\[1\]: must be finite \(got inf\)",
    ),
    "vertex string": (
        _set("obstacles.1.polygon", [[50, 20], ["60", 20], [60, 25]]),
        r"obstacles\[1\]\.polygon\[1\]\[0\]: must be a number",
    ),
    "closing vertex": (_close_polygon, r"tissue\.polygon: last vertex repeats the first"),
    "repeated vertex": (_repeat_vertex, r"obstacles\[1\]\.polygon: vertices 3 and 4 coincide"),
    "zero area": (
        _set("obstacles.2.polygon", [[50, 50], [60, 50], [70, 50]]),
        r"obstacles\[2\]\.polygon: zero area",
    ),
    "bow tie": (_set("obstacles.1.polygon", BOWTIE), r"obstacles\[1\]\.polygon: self-intersecting"),
    "folds back": (
        _set("obstacles.1.polygon", [[20, 10], [30, 10], [25, 10], [25, 20]]),
        r"obstacles\[1\]\.polygon: self-intersecting",
    ),
    "tissue bow tie": (
        _set("tissue.polygon", [[0, 0], [100, 80], [100, 0], [0, 80]]),
        r"tissue\.polygon: self-intersecting",
    ),
    # obstacles in the tissue and among themselves
    "obstacle vertex out": (
        _vertex_out,
        r"obstacles\[0\]\.polygon: not strictly inside the tissue \(vertex 0",
    ),
    "obstacle on boundary": (
        _add_obstacle([[90, 10], [100, 10], [95, 15]]),
        r"obstacles\[3\]\.polygon: not strictly inside the tissue",
    ),
    "obstacle edge out": (
        _l_shaped_tissue,
        r"obstacles\[0\]\.polygon: not strictly inside the tissue \(edge 1",
    ),
    "obstacle over entry": (
        _add_obstacle([[-1, 38], [3, 38], [3, 42], [-1, 42]]),
        r"obstacles\[3\]\.polygon: not strictly inside the tissue",
    ),
    "obstacles cross": (
        _add_obstacle([[40, 30], [48, 30], [48, 50], [40, 50]]),
        r"obstacles\[3\]\.polygon: overlaps or touches obstacles\[0\] \('vessel'\)",
    ),
    "obstacle inside obstacle": (
        _add_obstacle([[54, 22], [58, 22], [56, 26]]),
        r"obstacles\[3\]\.polygon: overlaps or touches obstacles\[1\] \('gland'\)",
    ),
    "obstacle names": (_set("obstacles.2.name", "vessel"), r"obstacles\[2\]\.name: 'vessel' already names"),
    "obstacle name type": (_set("obstacles.2.name", 7), r"obstacles\[2\]\.name: must be a non-empty string"),
    # target
    "target in obstacle": (
        _set("target.center", [44.0, 41.8]),
        r"target: overlaps obstacles\[0\] \('vessel'\)",
    ),
    "target disc touches obstacle": (
        lambda d: d.update(target={"center": [44.0, 47.0], "radius": 4.0}),
        r"target: overlaps obstacles\[0\]",
    ),
    "target outside": (_set("target.center", [150.0, 45.0]), r"target\.center: outside the tissue"),
    "target at boundary": (
        _set("target.center", [99.0, 45.0]),
        r"target\.radius: the disc reaches the tissue",
    ),
    "target radius 0": (_set("target.radius", 0.0), r"target\.radius: must be > 0"),
    "target no radius": (_delete("target.radius"), r"target\.radius: missing"),
    "target disc and polygon": (
        _set("target.polygon", [[64, 40], [68, 40], [66, 43]]),
        r"target: give either center and radius",
    ),
    "target polygon out": (
        lambda d: d.update(target={"polygon": [[90, 43], [110, 43], [100, 47]]}),
        r"target\.polygon: not strictly inside the tissue",
    ),
    "target polygon on obstacle": (
        lambda d: d.update(target={"polygon": [[40, 38], [48, 38], [44, 46]]}),
        r"target: overlaps obstacles\[0\]",
    ),
    # needle
    "entry inside": (_set("needle.entry", [5.0, 40.0]), r"needle\.entry: must lie on the tissue boundary"),
    "entry outside": (_set("needle.entry", [-1.0, 40.0]), r"needle\.entry: must lie on the tissue boundary"),
    "entry shape": (_set("needle.entry", [0.0, 40.0, 0.0]), r"needle\.entry: must be a point"),
    "entry string": (_set("needle.entry", "left"), r"needle\.entry: must be a number"),
    "heading out": (_set("needle.heading", math.pi), r"needle\.heading: points out of the tissue"),
    "heading along boundary": (
        _set("needle.heading", math.pi / 2),
        r"needle\.heading: points out of the tissue",
    ),
    "heading inf": (_set("needle.heading", float("inf")), r"needle\.heading: must be finite"),
    "heading bool": (_set("needle.heading", False), r"needle\.heading: must be a number"),
    "delta order": (
        _set("needle.insertion_min", 4.0),
        r"needle\.insertion_min: must be <= needle\.insertion_max",
    ),
    "delta min 0": (_set("needle.insertion_min", 0.0), r"needle\.insertion_min: must be > 0"),
    "kappa 0": (_set("needle.max_curvature", 0.0), r"needle\.max_curvature: must be > 0"),
    "friction < 0": (_set("needle.friction", -0.001), r"needle\.friction: must be >= 0"),
    "cutting nan": (_set("needle.cutting_force", float("nan")), r"needle\.cutting_force: must be finite"),
    "kernel 0": (_set("needle.kernel_radius", 0.0), r"needle\.kernel_radius: must be > 0"),
    # uncertainty
    "sigma < 0": (_set("uncertainty.imaging_noise", -0.5), r"uncertainty\.imaging_noise: must be >= 0"),
    "sigma inf": (
        _set("uncertainty.sigma_curvature", float("inf")),
        r"uncertainty\.sigma_curvature: must be finite",
    ),
    "sigma string": (
        _set("uncertainty.sigma_insertion", "5%"),
        r"uncertainty\.sigma_insertion: must be a number",
    ),
    # structure
    "unknown tissue key": (_set("tissue.bogus", 1), r"tissue\.bogus: unknown key"),
    "unknown top key": (_set("bogus", 1), r"^bogus: unknown key"),
    "unknown obstacle key": (_set("obstacles.0.colour", "red"), r"obstacles\[0\]\.colour: unknown key"),
    "unknown target key": (_set("target.bogus", 1), r"target\.bogus: unknown key"),
    "unknown needle key": (_set("needle.bogus", 1), r"needle\.bogus: unknown key"),
    "unknown uncertainty key": (_set("uncertainty.sigma_E", 0.2), r"uncertainty\.sigma_E: unknown key"),
    "missing needle key": (_delete("needle.entry"), r"needle\.entry: missing"),
    "missing obstacle polygon": (_delete("obstacles.0.polygon"), r"obstacles\[0\]\.polygon: missing"),
    "missing section": (_delete("tissue"), r"^tissue: missing"),
    "section not table": (_set("tissue", 3), r"^tissue: must be a table"),
    "obstacles not array": (_set("obstacles", {"name": "x"}), r"^obstacles: must be an array of tables"),
    "name type": (_set("name", 3), r"^name: must be a non-empty string"),
}


@pytest.mark.parametrize("case", REJECTED)
def test_invalid_scene_is_rejected_naming_the_field(case: str) -> None:
    mutate, message = REJECTED[case]
    d = default_dict()
    mutate(d)
    with pytest.raises(ValueError, match=message):
        Scene.from_dict(d)


def test_node_limit_matches_estimate() -> None:
    d = default_dict()
    # About 1.9 A / h^2 nodes (the mesher's density; tests/test_simulator.py checks it against the
    # real mesh): solve for the h at the limit.
    h_limit = math.sqrt(1.9 * 8000 / MAX_MESH_NODES)
    d["tissue"]["element_size"] = h_limit * 1.01
    assert Scene.from_dict(d).tissue.estimated_node_count <= MAX_MESH_NODES
    d["tissue"]["element_size"] = h_limit * 0.99
    with pytest.raises(ValueError, match=r"tissue\.element_size: too small"):
        Scene.from_dict(d)


def test_either_orientation_is_accepted() -> None:
    d = default_dict()
    d["tissue"]["polygon"] = d["tissue"]["polygon"][::-1]  # clockwise: edge 2 is now x = 100
    d["tissue"]["fixed_edges"] = [2]
    d["obstacles"][0]["polygon"] = d["obstacles"][0]["polygon"][::-1]
    scene = Scene.from_dict(d)
    assert geo.signed_area(scene.tissue.polygon) < 0


# --- geometry predicates against independent references -----------------------------------------------


def test_points_in_polygon_agree_with_matplotlib(default: Scene) -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform([30, 10], [75, 70], size=(5000, 2))
    for obstacle in default.obstacles:
        expected = MplPath(obstacle.polygon).contains_points(points)
        np.testing.assert_array_equal(geo.points_in_polygon(points, obstacle.polygon), expected)


@pytest.mark.parametrize(
    ("a", "b", "closed", "proper"),
    [
        (((0, 0), (2, 2)), ((0, 2), (2, 0)), True, True),  # cross
        (((0, 0), (2, 0)), ((1, 0), (1, 3)), True, False),  # T: end point on the other segment
        (((0, 0), (2, 0)), ((2, 0), (3, 1)), True, False),  # shared end point
        (((0, 0), (2, 0)), ((1, 0), (3, 0)), True, False),  # collinear overlap
        (((0, 0), (1, 0)), ((2, 0), (3, 0)), False, False),  # collinear apart
        (((0, 0), (2, 0)), ((1, 0.1), (1, 3)), False, False),  # near miss
        (((0, 0), (2, 0)), ((0, 1), (2, 1)), False, False),  # parallel
    ],
)
def test_segments_intersect_cases(a, b, closed, proper) -> None:
    a0, a1 = (np.array([p], float) for p in a)
    b0, b1 = (np.array([p], float) for p in b)
    assert geo.segments_intersect(a0, a1, b0, b1)[0, 0] == closed
    assert geo.segments_intersect(a0, a1, b0, b1, proper=True)[0, 0] == proper
    assert geo.segments_intersect(b0, b1, a0, a1)[0, 0] == closed  # symmetric


def test_distance_and_centroid_of_a_square() -> None:
    square = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float)
    np.testing.assert_allclose(
        geo.distance_to_boundary(np.array([[1, 2], [6, 7], [2, 2]]), square), [1, math.sqrt(13), 2]
    )
    np.testing.assert_allclose(geo.centroid(square + 1000), [1002, 1002])
    assert geo.signed_area(square) == 16 and geo.signed_area(square[::-1]) == -16


# --- reachability under the rigid kinematic bevel-tip model -------------------------------------------
#
# Plans: stages of 2 mm with curvature c * kappa_max, c in {-1, 0, 1}, switching at most twice, as a brute
# force over the switch stages. The needle is the chain of chords between stage end points, as in the
# simulator (model §4, steps 3-4); both shipped tissues are convex rectangles, so a chord stays inside
# exactly when its end points do.

STAGE = 2.0


def plans(n_stages: int) -> np.ndarray:
    """Curvature commands ``(P, n_stages)`` of every plan with at most two switches."""
    rows = []
    for c0, c1, c2 in itertools.product((-1.0, 0.0, 1.0), repeat=3):
        for s1 in range(n_stages + 1):
            for s2 in range(s1, n_stages + 1):
                rows.append(
                    np.concatenate([np.full(s1, c0), np.full(s2 - s1, c1), np.full(n_stages - s2, c2)])
                )
    return np.unique(np.array(rows), axis=0)


def tip_positions(commands: np.ndarray, entry: np.ndarray, heading: float, kappa_max: float) -> np.ndarray:
    """Stage end points ``(P, T + 1, 2)`` of circular arcs of length STAGE and curvature c kappa_max."""
    n_plans, n_stages = commands.shape
    tips = np.empty((n_plans, n_stages + 1, 2))
    tips[:, 0] = entry
    theta = np.full(n_plans, heading)
    for t in range(n_stages):
        turn = commands[:, t] * kappa_max * STAGE
        # The chord of the arc: length STAGE sin(turn/2) / (turn/2), heading theta + turn/2.
        chord = STAGE * np.sinc(turn / (2 * np.pi))
        mid = theta + turn / 2
        tips[:, t + 1] = tips[:, t] + chord[:, None] * np.stack([np.cos(mid), np.sin(mid)], axis=1)
        theta = theta + turn
    return tips


def first_hit(chain: np.ndarray, obstacles) -> tuple[int, int] | None:
    """(chord index, obstacle index) of the first chord of ``chain (k, 2)`` that touches an obstacle."""
    hits = []
    for j, obstacle in enumerate(obstacles):
        touching = geo.segments_intersect(chain[:-1], chain[1:], *geo.edges(obstacle.polygon)).any(axis=1)
        if touching.any():
            hits.append((int(np.flatnonzero(touching)[0]), j))
    return min(hits) if hits else None


def clearance(chain: np.ndarray, obstacles) -> float:
    """Distance from the chord chain ``(k, 2)``, sampled every 0.1 mm, to the nearest obstacle."""
    s = np.linspace(0, 1, 21)[:, None, None]
    dense = ((1 - s) * chain[:-1] + s * chain[1:]).reshape(-1, 2)
    return min(geo.distance_to_boundary(dense, o.polygon).min() for o in obstacles)


def feasible_paths(scene: Scene, n_stages: int, obstacles=None):
    """Every plan whose tip enters the target before any chord touches an obstacle or leaves the tissue.

    Yields ``(commands, chain)`` with the chain cut at the first stage end point inside the target.
    """
    obstacles = scene.obstacles if obstacles is None else obstacles
    commands = plans(n_stages)
    n = scene.needle
    tips = tip_positions(commands, n.entry, n.heading, n.max_curvature)
    in_target = scene.target.contains(tips)
    inside = geo.points_in_polygon(tips[:, 1:].reshape(-1, 2), scene.tissue.polygon).reshape(len(tips), -1)
    for i in np.flatnonzero(in_target.any(axis=1)):
        reach = int(in_target[i].argmax())
        if inside[i, :reach].all() and first_hit(tips[i, : reach + 1], obstacles) is None:
            yield commands[i, :reach], tips[i, : reach + 1]


def describe(commands: np.ndarray) -> str:
    runs = [f"c={c:+.0f} x{len(list(g))}" for c, g in itertools.groupby(commands)]
    return ", ".join(runs) + f" ({len(commands)} stages of {STAGE:g} mm)"


def test_default_target_needs_a_curved_needle(default: Scene) -> None:
    straight = tip_positions(np.zeros((1, 40)), default.needle.entry, 0.0, default.needle.max_curvature)[0]
    hit = first_hit(straight, default.obstacles)
    assert hit is not None
    chord, j = hit
    assert default.obstacles[j].name == "vessel"
    assert straight[chord + 1, 0] < default.target.center[0] - default.target.radius  # before the target
    x_hit = straight[chord + 1, 0]
    print(f"straight needle hits {default.obstacles[j].name!r} in stage {chord} (x = {x_hit:g} mm)")
    # The straight segment from the entry to the target crosses the vessel too.
    line = np.array([default.needle.entry, default.target.center])
    assert first_hit(line, default.obstacles) == (0, j)


def test_default_target_is_reachable_above_and_below_the_vessel(default: Scene) -> None:
    vessel = next(o for o in default.obstacles if o.name == "vessel")
    vx, vy = geo.centroid(vessel.polygon)
    best: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}
    for commands, chain in feasible_paths(default, n_stages=40):
        side = "above" if np.interp(vx, chain[:, 0], chain[:, 1]) > vy else "below"
        margin = clearance(chain, default.obstacles)
        if side not in best or margin > best[side][0]:
            best[side] = (margin, commands, chain)
    for side, (margin, commands, chain) in sorted(best.items()):
        print(
            f"feasible path {side} the vessel: {describe(commands)}, clearance {margin:.2f} mm, "
            f"tip at ({chain[-1, 0]:.2f}, {chain[-1, 1]:.2f})"
        )
    assert set(best) == {"above", "below"}  # two homotopy classes
    # Corridors of several mm around each, room for the uncertainty added later (the one above the
    # vessel is the narrower: it must turn back down between the vessel and the bone).
    assert best["below"][0] >= 4.0
    assert best["above"][0] >= 2.5


def test_walled_target_is_unreachable() -> None:
    walled = Scene.builtin("walled")
    assert not list(feasible_paths(walled, n_stages=40))
    # Not for want of plans: without the wall the same search reaches the target.
    assert next(feasible_paths(walled, n_stages=40, obstacles=()), None) is not None


def test_a_heading_beyond_pi_is_refused_as_radians_with_the_degrees_reading(tmp_path) -> None:
    with pytest.raises(
        ValueError,
        match=r"^needle.heading: must be within \[-π, π\], headings are in radians \(got 45; if 45 is degrees, that is 0.785398 rad\)$",
    ):
        Scene.default().replace_needle(heading=45)
    text = Scene.default().to_toml(tmp_path / "d.toml").read_text().replace("heading = 0.0", "heading = 90")
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(
        ValueError, match=r"needle.heading: .*radians \(got 90; if 90 is degrees, that is 1.5708 rad\)"
    ):
        Scene.from_toml(tmp_path / "bad.toml")
    assert Scene.default().replace_needle(heading=math.pi / 2 - 0.1).needle.heading == math.pi / 2 - 0.1
    with pytest.raises(ValueError, match=r"radians \(got 1000\)$"):
        Scene.default().replace_needle(heading=1000)
