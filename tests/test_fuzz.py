"""Property-based fuzzing across the Rust boundary (issue 16), with hypothesis.

Every surface a user reaches: the FEM functions (``solve_static``, ``mesh_polygon``), every
``Simulator`` method (and the compiled core's ``linearize`` and ``monte_carlo``) with random,
NaN, wrongly shaped and wrongly typed arrays, mutated TOML scenes, the generic estimator,
encoded states with flipped bits, and (issue 32) a System's Outcome fields of every type, Systems
with one malformed member, the sealed pickles of Plan, Scene and ManipulationState and the pickles
of every public value corrupted, small random label images, NIfTI files with hostile header
fields, flipped bits or truncation, and corrupt mesh files. The property is the promise of the
"Reliability" section of docs/verification.md: every outcome is a result whose numbers are finite
(arrays, numbers and the public attributes of result objects, the core's pyclasses included), or
a ValueError whose message starts with a field of that surface, or a RuntimeError (numerical
failure); never another exception, never a Rust panic (``pyo3_runtime.PanicException`` derives
from BaseException, so it is caught and failed on here).

Runs are reproducible and bounded: ``derandomize=True`` (the examples are a fixed function of the
test), no example database, a fixed number of examples per test (:data:`EXAMPLES`), and each test
fails if fewer than :data:`MIN_REAL` of its examples reached the surface (an example that returns
early tests nothing). The cases per surface are printed at the end (``pytest -s``).
"""

from __future__ import annotations

import functools
import math
import pickle
import pkgutil
import tomllib
from collections import Counter
from typing import Any

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

import needle_py  # noqa: E402
from mc_cases import estimate_from_arrays  # noqa: E402
from needle_py import Scene, Simulator, _core  # noqa: E402
from needle_py.contract import REQUIRED_ATTRIBUTES  # noqa: E402
from needle_py.planning.planner import Plan  # noqa: E402
from needle_py.tissue.fem import mesh_polygon, solve_static  # noqa: E402

# Overflow warnings are what hostile input gives numpy; the outcome is what is checked.
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

#: Cases run per surface in this session (printed at the end of the module, ``pytest -s``).
CASES: Counter[str] = Counter()
#: Real cases (a call of the surface under test) per fuzz test, counted by :func:`outcome` and
#: :func:`count` under the running test's key.
TESTED: Counter[str] = Counter()
#: Examples per test; each test checks that at least :data:`MIN_REAL` of them reached the surface.
EXAMPLES = {
    "fem": 500,
    "mesh": 300,
    "sim": 500,
    "sim_core": 150,
    "scene": 400,
    "estimator": 400,
    "state": 400,
    "outcome": 200,
    "sealed": 150,
    "labels": 60,
    "system": 120,
    "nifti": 80,
    "mesh_file": 90,
    "pickles": 150,
}
MIN_REAL = 0.8
_running: list[str] = []


def fuzz(key: str) -> Any:
    """The test under hypothesis with ``EXAMPLES[key]`` derandomised examples, failing if fewer
    than ``MIN_REAL`` of them made a real call (an example that returns early tests nothing)."""
    examples = EXAMPLES[key]

    def wrap(test: Any) -> Any:
        run = settings(
            max_examples=examples,
            derandomize=True,
            database=None,
            deadline=None,
            print_blob=False,
            suppress_health_check=list(HealthCheck),
        )(test)

        @functools.wraps(run)
        def counted(*args: Any, **kwargs: Any) -> None:
            before = TESTED[key]
            _running.append(key)
            try:
                run(*args, **kwargs)
            finally:
                _running.pop()
            real = TESTED[key] - before
            assert real >= MIN_REAL * examples, f"{key}: only {real} of {examples} examples were real cases"

        return counted

    return wrap


@pytest.fixture(scope="module", autouse=True)
def _print_counts() -> Any:
    yield
    print("\nfuzzed cases per surface:", dict(sorted(CASES.items())), "total", sum(CASES.values()))


def count(surface: str) -> None:
    CASES[surface] += 1
    if _running:
        TESTED[_running[-1]] += 1


def names_field(message: str, fields: tuple[str, ...], prefix: str = "") -> bool:
    """Whether ``message`` starts with one of ``fields`` as its leading name (``tissue.poisson_ratio:
    ...``, ``obstacles[1].polygon: ...``, ``/path/v.nii: ...``), after an optional ``prefix`` (a
    file name) and ": "."""
    if prefix and message.startswith(prefix + ": "):
        message = message[len(prefix) + 2 :]
    return any(
        message.startswith(f) and message[len(f) : len(f) + 1] in (".", "[", ":", "(", " ") for f in fields
    )


#: The fields each surface's ValueErrors may name.
FEM_FIELDS = (
    "nodes",
    "triangles",
    "mesh",
    "youngs_modulus",
    "poisson_ratio",
    "fixed_nodes",
    "nodal_forces",
    "fixed_values",
    "tetrahedra",
)
SIMULATOR_FIELDS = ("state", "u", "s", "controls", "forces", "x", "sensor", "points")
SCENE_FIELDS = (
    "name",
    "kind",
    "needle",
    "tissue",
    "obstacles",
    "target",
    "uncertainty",
    "s",
    "malformed TOML",
)
#: The compiled core reading a scene dict names the mesh's fixed nodes by its own name (a Rust
#: message: the Scene path names tissue.fixed_edges before it gets there).
CORE_SCENE_FIELDS = (*SCENE_FIELDS, "fixed_nodes")
ESTIMATOR_FIELDS = ("F", "G", "Q", "R0", "constraints", "n_x", "method", "boole", "target")
LABEL_FIELDS = ("labels", "spacing", "tissue", "obstacles", "target")


def outcome(surface: str, call: Any, fields: tuple[str, ...], prefix: str = "") -> Any:
    """Run ``call()``: its result, checked finite; None for a RuntimeError or for a ValueError
    whose message names one of ``fields`` (:func:`names_field`); anything else fails."""
    count(surface)
    try:
        result = call()
    except ValueError as err:
        assert names_field(str(err), fields, prefix), (
            f"{surface}: a ValueError naming no field of {fields}: {err}"
        )
        return None
    except RuntimeError as err:
        assert str(err), "an error without a message"
        return None
    except BaseException as err:  # noqa: BLE001 - a panic is a BaseException
        if isinstance(err, KeyboardInterrupt):
            raise
        pytest.fail(f"{surface}: {type(err).__module__}.{type(err).__name__}: {err}")
    assert_finite(surface, result)
    return result


def assert_finite(surface: str, value: Any, depth: int = 0) -> int:
    """Every float reachable in ``value`` finite: arrays, numbers, lists and tuples, dicts, and the
    public data attributes of other objects (dataclasses, the core's pyclasses such as
    ``Linearization`` and ``MonteCarloRuns``), three levels deep. Returns how many arrays and
    floats it checked."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "fc":
            assert np.isfinite(value).all(), f"{surface}: non-finite result"
        return 1
    if isinstance(value, (float, np.floating)):
        assert math.isfinite(value), f"{surface}: non-finite result {value}"
        return 1
    if value is None or isinstance(value, (bool, int, str, bytes, np.integer, np.bool_)) or depth > 3:
        return 0
    if isinstance(value, (list, tuple)):
        return sum(assert_finite(surface, v, depth + 1) for v in value)
    if isinstance(value, dict):
        return sum(assert_finite(surface, v, depth + 1) for v in value.values())
    checked = 0
    for name in dir(value):
        if name.startswith("_"):
            continue
        try:
            attr = getattr(value, name)
        except Exception:  # noqa: BLE001 - a property that needs arguments or state
            continue
        if not callable(attr):
            checked += assert_finite(f"{surface}.{name}", attr, depth + 1)
    return checked


# -- building blocks -------------------------------------------------------------------------

EXTREME = st.sampled_from(
    [
        0.0,
        -0.0,
        1e-324,
        5e-324,
        1e-300,
        1e-269,
        1e-30,
        1e-12,
        1e-3,
        0.5,
        1.0,
        2.0,
        10.0,
        1e6,
        1e12,
        1e150,
        1e300,
        1.7e308,
        -1.0,
        -1e300,
        math.nan,
        math.inf,
        -math.inf,
    ]
)
NUMBER = st.one_of(
    EXTREME,
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(-200, 200),
    st.integers(-5, 5),
)
DTYPES = st.sampled_from(
    [np.float64, np.float32, np.int64, np.int32, np.uint8, np.bool_, np.complex128, object, "U3"]
)


def arrays(shape: Any, elements: Any = None) -> Any:
    """Arrays of the given shape (or of a random one), mostly float64, sometimes another dtype."""
    floats = hnp.arrays(np.float64, shape, elements=elements if elements is not None else NUMBER)
    other = st.builds(
        lambda a, dt: _cast(a, dt), hnp.arrays(np.float64, shape, elements=st.floats(-50, 50)), DTYPES
    )
    return st.one_of(floats, floats, floats, other)


def _cast(a: np.ndarray, dtype: Any) -> Any:
    try:
        return a.astype(dtype)
    except (TypeError, ValueError):
        return a


def shapes(ndim_max: int = 3, side_max: int = 6) -> Any:
    return hnp.array_shapes(min_dims=0, max_dims=ndim_max, min_side=0, max_side=side_max)


def junk() -> Any:
    """A value of the wrong kind altogether."""
    return st.one_of(
        st.none(),
        st.text(max_size=4),
        st.booleans(),
        st.just([[1, 2], [3]]),
        st.just({"a": 1}),
        st.builds(object),
    )


# -- FEM -------------------------------------------------------------------------------------

SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


@st.composite
def fem_inputs(draw: Any) -> dict[str, Any]:
    if draw(st.booleans()):  # a valid-ish small mesh, perturbed
        nodes = SQUARE * draw(st.sampled_from([1.0, 1e-200, 1e200, 1e-6, 1e6])) + draw(st.floats(-10, 10))
        tris = np.array([[0, 1, 2], [0, 2, 3]])
        n = 4
        if draw(st.booleans()):
            tris = draw(
                st.one_of(
                    hnp.arrays(
                        np.int64, st.tuples(st.integers(0, 5), st.just(3)), elements=st.integers(-2, 5)
                    ),
                    st.just(np.array([[0, 1, 2], [0, 2, 3], [1, 2, 0]])),
                )
            )
    else:
        n = draw(st.integers(0, 6))
        nodes = draw(arrays(st.tuples(st.just(n), st.sampled_from([2, 2, 3]))))
        tris = draw(
            st.one_of(
                hnp.arrays(
                    np.int64,
                    st.tuples(st.integers(0, 4), st.sampled_from([3, 3, 2])),
                    elements=st.integers(-1, 7),
                ),
                arrays(shapes(2, 4)),
                junk(),
            )
        )
    forces = draw(st.one_of(arrays(st.just((n, 2))), arrays(shapes(2, 5)), junk()))
    fixed = draw(st.one_of(st.lists(st.integers(-2, 7), max_size=4), arrays(shapes(1, 3)), junk()))
    values = draw(st.one_of(st.none(), arrays(st.just((n, 2)))))
    return {
        "nodes": nodes,
        "triangles": tris,
        "youngs_modulus": draw(st.one_of(NUMBER, junk())),
        "poisson_ratio": draw(st.one_of(st.floats(-1.2, 0.7), NUMBER, junk())),
        "fixed_nodes": fixed,
        "nodal_forces": forces,
        "fixed_values": values,
    }


@fuzz("fem")
@given(fem_inputs())
def test_solve_static_outcomes(args: dict[str, Any]) -> None:
    outcome("solve_static", lambda: solve_static(**args), FEM_FIELDS)


@st.composite
def polygons(draw: Any) -> Any:
    kind = draw(st.integers(0, 3))
    if kind == 0:  # random small polygons, often self-intersecting
        return draw(
            arrays(st.tuples(st.integers(0, 7), st.just(2)), elements=st.one_of(st.floats(-20, 20), EXTREME))
        )
    if kind == 1:  # a valid rectangle with one coordinate replaced
        poly = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0]])
        poly[draw(st.integers(0, 3)), draw(st.integers(0, 1))] = draw(NUMBER)
        return poly
    if kind == 2:  # a scaled regular polygon
        k = draw(st.integers(3, 9))
        a = 2 * np.pi * np.arange(k) / k
        return draw(st.sampled_from([1e-8, 1e-3, 1.0, 50.0, 1e4, 1e7])) * np.c_[np.cos(a), np.sin(a)]
    return draw(st.one_of(arrays(shapes(3, 4)), junk()))


@fuzz("mesh")
@given(polygons(), st.one_of(st.sampled_from([1e-9, 1e-3, 0.05, 0.5, 1.0, 3.0, 1e3, 1e300]), NUMBER, junk()))
def test_mesh_polygon_outcomes(polygon: Any, h: Any) -> None:
    result = outcome("mesh_polygon", lambda: mesh_polygon(polygon, h), ("polygon", "element_size"))
    if result is not None:
        nodes, tris = result
        assert len(nodes) <= _core.MAX_NODES and len(tris) <= _core.MAX_TRIANGLES
        assert tris.min() >= 0 and tris.max() < len(nodes)


# -- the simulator ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small() -> tuple[Simulator, list[Any], Plan]:
    sim = Simulator(Scene.builtin("small"))
    plan = Plan.from_controls(sim, np.array([[2.0, 0.0], [2.0, 0.5], [2.0, -0.5], [2.0, 0.0]]))
    return sim, plan.states, plan


METHODS = [
    "step",
    "rollout",
    "static_displacements",
    "expand",
    "with_reduced",
    "reduced",
    "observe",
    "deformed_nodes",
    "world_points",
    "needle_world_length",
    "target_displacement",
    "parameters",
]


@st.composite
def parameters(draw: Any, sim: Simulator) -> Any:
    kind = draw(st.integers(0, 4))
    if kind == 0:
        return None
    if kind == 1:
        names = list(sim.parameter_names)
        return {draw(st.sampled_from([*names, "bogus"])): draw(st.one_of(NUMBER, junk()))}
    if kind == 2:
        s = sim.nominal_parameters.copy()
        s[draw(st.integers(0, 5))] = draw(NUMBER)
        return s
    return draw(st.one_of(arrays(shapes(2, 7)), junk()))


@fuzz("sim")
@given(st.data())
def test_every_simulator_method(small: Any, data: Any) -> None:
    sim, states, _ = small
    method = data.draw(st.sampled_from(METHODS))
    state = data.draw(st.one_of(st.sampled_from(states), st.sampled_from(states), junk()))
    n = len(sim.nodes)
    arg = {
        "step": lambda: data.draw(
            st.one_of(
                arrays(st.just((2,)), st.one_of(st.floats(-5, 5), NUMBER)), arrays(shapes(2, 3)), junk()
            )
        ),
        "rollout": lambda: data.draw(
            st.one_of(
                arrays(st.tuples(st.integers(0, 4), st.just(2)), st.floats(-3, 5)),
                arrays(shapes(3, 4)),
                junk(),
            )
        ),
        "static_displacements": lambda: data.draw(
            st.one_of(st.just(np.full((n, 2), data.draw(NUMBER))), arrays(shapes(2, 4)), junk())
        ),
        "expand": lambda: data.draw(
            st.one_of(
                arrays(st.tuples(st.integers(0, 5), st.just(2)), st.floats(-3, 5)),
                arrays(shapes(2, 3)),
                junk(),
            )
        ),
        "with_reduced": lambda: data.draw(
            st.one_of(
                arrays(st.just((4,)), st.one_of(st.floats(-100, 200), NUMBER)), arrays(shapes(2, 5)), junk()
            )
        ),
        "observe": lambda: data.draw(st.sampled_from(["tissue", "world", "bogus", None, 3])),
        "world_points": lambda: data.draw(
            st.one_of(arrays(st.tuples(st.integers(0, 4), st.just(2))), arrays(shapes(3, 3)), junk())
        ),
    }.get(method)
    s = (
        data.draw(parameters(sim))
        if method in ("step", "rollout", "static_displacements", "expand")
        else None
    )
    fn = getattr(sim, method)
    if method == "parameters":
        call = lambda: fn(data.draw(parameters(sim)))  # noqa: E731
    elif arg is None:
        call = lambda: fn(state)  # noqa: E731
    elif method in ("step", "rollout", "expand", "static_displacements"):
        a = arg()
        call = (lambda: fn(a, s)) if method == "static_displacements" else (lambda: fn(state, a, s))  # noqa: E731
    else:
        a = arg()
        call = lambda: fn(state, a)  # noqa: E731
    result = outcome(f"Simulator.{method}", call, SIMULATOR_FIELDS)
    for y in result if isinstance(result, list) else [result]:
        if isinstance(y, _core.State):  # a returned state reads back finite
            assert_finite(f"Simulator.{method}", [y.tip_pose, y.displacements, y.inserted_length])


@fuzz("sim_core")
@given(st.data())
def test_core_linearize_and_monte_carlo(small: Any, data: Any) -> None:
    """The compiled core directly (no Python checks in front): linearize and monte_carlo with
    random controls, gains of random size and scale (finite gains of 1e300 overflow the filter)."""
    sim, states, plan = small
    core = sim._core
    T = plan.n_stages
    if data.draw(st.booleans()):
        controls = plan.controls + data.draw(hnp.arrays(np.float64, (T, 2), elements=st.floats(-1, 1)))
        sts = data.draw(st.sampled_from([states, states[:-1], states[::-1], []]))
        outcome(
            "core.linearize",
            lambda: core.linearize(
                sts, np.ascontiguousarray(controls), data.draw(st.sampled_from(["tissue", "world", "x"]))
            ),
            ("plan", "states", "controls", "sensor", "linearize"),
        )
        return
    n = data.draw(st.sampled_from([4, 4, 4, 3, 5]))
    sensor = data.draw(st.sampled_from(["tissue", "world"]))
    p = data.draw(st.sampled_from([2 if sensor == "tissue" else 4, 1]))
    scale = data.draw(st.sampled_from([0.0, 1e-3, 1.0, 1e3, 1e300]))
    Tg = data.draw(st.sampled_from([T, T, T - 1]))

    def gain(*shape: int) -> np.ndarray:
        return scale * data.draw(hnp.arrays(np.float64, shape, elements=st.floats(-1, 1)))

    x_nom = np.ascontiguousarray(plan.reduced)
    z_nom = np.array([sim.observe(y, sensor) for y in states])
    if data.draw(st.booleans()):
        z_nom[data.draw(st.integers(0, T)), 0] = data.draw(NUMBER)
    outcome(
        "core.monte_carlo",
        lambda: core.monte_carlo(
            states[0],
            x_nom,
            z_nom,
            np.ascontiguousarray(plan.controls),
            gain(Tg, 2, n),
            gain(Tg, n, p),
            gain(Tg, n, n),
            gain(Tg, n, 2),
            gain(Tg + 1, p, n),
            mode=data.draw(st.sampled_from(["persistent", "per_stage"])),
            sensor=sensor,
            seed=data.draw(st.integers(0, 2**64 - 1)),
            first_run=data.draw(st.integers(0, 2**40)),
            n_runs=data.draw(st.integers(0, 4)),
            keep_trajectories=data.draw(st.integers(0, 3)),
        ),
        ("controller", "monte_carlo", "x_nominal", "z_nominal", "controls", "state", "seed", "n_runs"),
    )


# -- scenes ----------------------------------------------------------------------------------

DEFAULT = Scene.default().to_dict()


def _leaves(d: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(d, dict):
        return [leaf for k, v in d.items() for leaf in _leaves(v, (*path, k))]
    if isinstance(d, list) and d and isinstance(d[0], dict):
        return [leaf for i, v in enumerate(d) for leaf in _leaves(v, (*path, i))]
    return [path]


LEAVES = _leaves(DEFAULT)


def _set(d: Any, path: tuple, value: Any) -> None:
    for k in path[:-1]:
        d = d[k]
    if value is _DELETE:
        if isinstance(d, dict):
            d.pop(path[-1], None)
    else:
        d[path[-1]] = value


_DELETE = object()


@st.composite
def mutated_scenes(draw: Any) -> dict[str, Any]:
    d = pickle.loads(pickle.dumps(DEFAULT))
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(LEAVES))
        value = draw(
            st.one_of(
                NUMBER,
                junk(),
                st.just(_DELETE),
                st.lists(NUMBER, max_size=3),
                st.lists(st.lists(st.floats(-150, 150), min_size=2, max_size=3), max_size=6),
                st.lists(st.integers(-3, 8), max_size=4),
                st.just([[0, 0], [100, 80], [100, 0], [0, 80]]),
                st.just([[0, 0], [100, 1e-269], [100, 80], [0, 80]]),
            )
        )
        _set(d, path, value)
    return d


def _toml(value: Any) -> str:
    if isinstance(value, dict):
        raise TypeError
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return (
            "nan"
            if value != value
            else ("inf" if value == math.inf else "-inf" if value == -math.inf else repr(value))
        )
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if value is None:
        raise TypeError
    return repr(str(value))


def to_toml(d: dict[str, Any]) -> str:
    """A small TOML writer for scene dicts (tables and arrays of tables); None is left out."""
    top, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            body = [
                f"{kk} = {_toml(vv)}" for kk, vv in v.items() if vv is not None and not isinstance(vv, dict)
            ]
            tables.append(f"[{k}]\n" + "\n".join(body))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for x in v:
                tables.append(
                    f"[[{k}]]\n" + "\n".join(f"{kk} = {_toml(vv)}" for kk, vv in x.items() if vv is not None)
                )
        elif v is not None:
            try:
                top.append(f"{k} = {_toml(v)}")
            except TypeError:
                pass
    return "\n".join(top) + "\n\n" + "\n\n".join(tables) + "\n"


@fuzz("scene")
@given(mutated_scenes(), st.booleans())
def test_mutated_scenes(tmp_path_factory: Any, d: dict[str, Any], via_toml: bool) -> None:
    if via_toml:
        try:
            text = to_toml(d)
            tomllib.loads(text)
        except (TypeError, tomllib.TOMLDecodeError):
            via_toml = False  # not expressible in TOML (None, objects): through from_dict instead
    if via_toml:
        path = tmp_path_factory.mktemp("scene", numbered=True) / "scene.toml"
        path.write_text(text, encoding="utf-8")
        scene = outcome("Scene.from_toml", lambda: Scene.from_toml(path), SCENE_FIELDS, prefix=str(path))
    else:
        scene = outcome("Scene.from_dict", lambda: Scene.from_dict(d), SCENE_FIELDS)
    if scene is not None and scene.tissue.estimated_node_count <= 8_000:
        sim = outcome("Simulator(scene)", lambda: Simulator(scene), SCENE_FIELDS)
        if sim is not None:
            outcome(
                "Simulator(scene).rollout",
                lambda: sim.rollout(sim.initial_state(), [[2.0, 0.0]] * 3),
                SIMULATOR_FIELDS,
            )
    # The compiled core reads the dict itself (no Scene validation in front of it).
    outcome(
        "core.Simulator(dict)", lambda: _core.Simulator(d) if _small_enough(d) else None, CORE_SCENE_FIELDS
    )


def _small_enough(d: dict[str, Any]) -> bool:
    """The core guards the mesh size itself; skip only what would be slow but legal (< 200k nodes)."""
    try:
        h = float(d["tissue"]["element_size"])
        poly = np.asarray(d["tissue"]["polygon"], dtype=float)
        area = (
            abs(float(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])))
            / 2
        )
        return not (1.9 * area / h**2 > 8_000)
    except Exception:  # noqa: BLE001 - malformed: let the core say so
        return True


# -- the generic estimator -------------------------------------------------------------------


@st.composite
def closed_loops(draw: Any) -> dict[str, Any]:
    """A valid closed loop of random size and scale (finite scales up to 1e308, which overflow the
    propagated covariance), then, in 40% of cases, one argument replaced by a bad one."""
    T = draw(st.integers(1, 4))
    N = draw(st.sampled_from([2, 4]))
    n_x, q = N // 2, draw(st.integers(1, 3))
    elem = st.floats(-2, 2)
    F = draw(
        st.one_of(
            st.integers(0, 308).map(lambda k: np.tile(np.eye(N) * 10.0**k, (T, 1, 1))),
            st.builds(
                lambda a, k: a * 10.0**k,
                hnp.arrays(np.float64, (T, N, N), elements=elem),
                st.integers(-300, 300),
            ),
        )
    )
    G = draw(hnp.arrays(np.float64, (T, N, q), elements=elem)) * draw(
        st.sampled_from([0.0, 1.0, 1e-150, 1e150])
    )
    Q = np.eye(q) * draw(st.sampled_from([0.0, 1e-6, 1.0, 1e300]))
    R0 = np.eye(N) * draw(st.sampled_from([0.0, 1e-6, 1.0, 1e300]))
    k = draw(st.integers(0, 3))
    a = draw(
        hnp.arrays(
            np.float64, (k, n_x), elements=st.one_of(st.floats(-3, 3), st.sampled_from([1e-300, 1e300]))
        )
    )
    b = draw(
        hnp.arrays(np.float64, (k,), elements=st.one_of(st.floats(-3, 3), st.sampled_from([-1e300, 1e300])))
    )
    constraints: Any = draw(st.sampled_from(["list", "callable", "none"]))
    constraints = {"list": [(a, b)] * (T + 1), "callable": lambda t, m, c: (a, b), "none": [None] * (T + 1)}[
        constraints
    ]
    args = {
        "F": F,
        "G": G,
        "Q": Q,
        "R0": R0,
        "constraints": constraints,
        "n_x": n_x,
        "method": draw(st.sampled_from(["truncated", "boole", "lqgmp"])),
        "boole": draw(st.booleans()),
        "target": draw(st.sampled_from([None, lambda m, c: 0.5])),
    }
    if draw(st.integers(0, 9)) < 4:
        name = draw(st.sampled_from(sorted(args)))
        args[name] = draw(
            st.one_of(
                arrays(shapes(3, 4)),
                junk(),
                st.just(lambda *x: math.nan),
                st.just("bogus"),
                st.just([(a, b)] * T),
            )
        )
    return args


@fuzz("estimator")
@given(closed_loops())
def test_generic_estimator(args: dict[str, Any]) -> None:
    result = outcome("success_probability_linear", lambda: estimate_from_arrays(**args), ESTIMATOR_FIELDS)
    if result is not None:
        assert 0.0 <= result.probability <= 1.0
        assert_finite(
            "success_probability_linear",
            [result.stage_factors, result.conditional_means, result.conditional_covs, result.target_factor],
        )


# -- encoded states --------------------------------------------------------------------------


@fuzz("state")
@given(st.data())
def test_encoded_states_with_flipped_bits(small: Any, data: Any) -> None:
    sim, states, _ = small
    y = data.draw(st.sampled_from(states))
    _, (payload,) = y.__reduce__()
    corrupt = bytearray(payload)
    kind = data.draw(st.integers(0, 3))
    if kind <= 1:  # 1-3 flipped bits
        for bit in data.draw(
            st.lists(st.integers(0, 8 * len(payload) - 1), min_size=1, max_size=3, unique=True)
        ):
            corrupt[bit // 8] ^= 1 << (bit % 8)
    elif kind == 2:  # truncated or extended
        corrupt = corrupt[: data.draw(st.integers(0, len(payload) - 1))] + data.draw(st.binary(max_size=16))
    else:  # random bytes
        corrupt = bytearray(data.draw(st.binary(max_size=256)))
    if bytes(corrupt) == payload:
        return
    count("State bit flips")
    try:
        bad = _core.State._from_bytes(bytes(corrupt))
    except ValueError:
        pass
    except BaseException as err:  # noqa: BLE001
        pytest.fail(f"decoding a corrupt state: {type(err).__name__}: {err}")
    else:
        pytest.fail(f"a corrupt state decoded (stage {bad.stage})")


# -- issue 32: malformed Outcomes, sealed pickles, label images ----------------------------------

OUTCOME_FIELD = st.one_of(
    st.booleans(),
    st.sampled_from([np.bool_(True), np.bool_(False), np.int64(-1), np.int64(3)]),
    st.integers(-3, 5),
    NUMBER,
    junk(),
)


@fuzz("outcome")
@given(st.tuples(OUTCOME_FIELD, OUTCOME_FIELD, OUTCOME_FIELD, OUTCOME_FIELD))
def test_malformed_outcomes_are_refused_or_read_as_bools(fields: tuple[Any, ...]) -> None:
    """Whatever a system's outcome holds, ``checked_outcome`` gives bools and an int >= -1, or a
    ValueError; a value that is not a bool is never read by its truth."""
    from needle_py.contract import Outcome, checked_outcome

    class One:
        def outcome(self, y: Any) -> Any:
            return Outcome(*fields)

    o = outcome("Outcome fields", lambda: checked_outcome(One(), None), ("system",))
    if o is not None:
        assert all(type(v) is bool for v in (o.collided, o.exited, o.reached))
        assert type(o.obstacle) is int and o.obstacle >= -1
        assert all(isinstance(v, (bool, np.bool_)) for v in fields[:3])


@fuzz("sealed")
@given(st.data())
def test_sealed_pickles_with_flipped_bits_are_refused(small: Any, data: Any) -> None:
    """A Plan's, a Scene's and a ManipulationState's pickle with 1-3 flipped bits, truncated or
    extended, in the sealed payload: a ValueError on load, never a different object."""
    from needle_py.systems.manipulation import ManipulationState

    sim, states, _ = small
    kind = data.draw(st.sampled_from(["plan", "state", "scene"]))
    if kind == "plan":
        obj: Any = Plan.from_controls(sim, [[1.5, 0.2]] * 2)
    elif kind == "state":
        obj = ManipulationState(np.linspace(0, 1, 6), np.zeros(2), np.ones(2), np.ones((1, 2)), np.ones(2), 2)
    else:
        obj = sim.scene
    restore, (payload, check) = obj.__reduce__()
    if kind == "scene":  # the payload is the scene's data: change one number in it
        payload = pickle.loads(pickle.dumps(payload))
        payload["needle"]["friction"] = data.draw(NUMBER)
        if payload["needle"]["friction"] == obj.needle.friction:
            return
        corrupt: Any = payload
    else:
        corrupt = bytearray(payload)
        if data.draw(st.booleans()):
            for bit in data.draw(
                st.lists(st.integers(0, 8 * len(payload) - 1), min_size=1, max_size=3, unique=True)
            ):
                corrupt[bit // 8] ^= 1 << (bit % 8)
        else:
            corrupt = corrupt[: data.draw(st.integers(0, len(payload) - 1))] + data.draw(
                st.binary(max_size=8)
            )
        corrupt = bytes(corrupt)
        if corrupt == payload:
            return
    count("sealed pickles")
    try:
        restore(corrupt, check)
    except ValueError:
        pass
    except BaseException as err:  # noqa: BLE001
        pytest.fail(f"a corrupt {kind} pickle: {type(err).__name__}: {err}")
    else:
        pytest.fail(f"a corrupt {kind} pickle loaded")


@fuzz("labels")
@given(
    hnp.arrays(
        st.sampled_from([np.int16, np.uint8, np.int64, np.uint64, np.float64]),
        st.tuples(st.integers(0, 14), st.integers(0, 14)),
        elements=st.integers(0, 4),
    ),
    st.one_of(st.floats(0.1, 3.0), NUMBER),
)
def test_label_images(labels: Any, spacing: Any) -> None:
    """Small random label images (tissue 1, obstacle 2, target 3) and spacings: outlines or a ValueError."""
    pytest.importorskip("skimage")
    import warnings

    from needle_py.tissue.anatomy import outlines_from_labels

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        outcome(
            "label images",
            lambda: outlines_from_labels(labels, spacing, tissue=1, obstacles={2: "o"}, target=3),
            LABEL_FIELDS,
        )


# -- issue 32, round two: malformed Systems, NIfTI headers, mesh files, pickles of public objects


def _bad(shape: tuple[int, ...]) -> Any:
    """A value for an array member of ``shape``: NaN-filled, of another shape or dtype, or junk."""
    return st.one_of(
        st.just(np.full(shape, np.nan)),
        arrays(st.just(shape)),
        arrays(shapes(2, 4)),
        junk(),
        st.just(-np.ones(shape)),
    )


def _malformed(robot: Any, name: str, data: Any) -> None:
    """Replace member ``name`` of ``robot`` by a malformed one drawn from ``data``."""
    from dataclasses import replace

    from needle_py.contract import FiniteDifferenceSteps, Noise, Outcome

    draw = data.draw
    names = st.sampled_from(
        [("x",), ("x", "y", "z"), "xy", (), (1, 2), None, ["x", "y"], ("position", "ghost")]
    )
    if name in ("state_names", "control_names", "sensors"):
        setattr(robot, name, draw(names))
    elif name == "parameter_model":
        pm = robot.parameter_model
        field = draw(
            st.sampled_from(
                ["nominal", "log", "n_persistent", "cov_persistent", "cov_actuation", "fd_steps", "bounds"]
            )
        )
        shape = np.shape(getattr(pm, field)) if field != "bounds" else (3, 2)
        value = draw(st.one_of(_bad(shape), st.integers(-2, 5), st.just(np.array([[1.0, 0.5], [0.4, 1.0]]))))
        robot.parameter_model = replace(pm, **{field: value})
    elif name == "noise":
        n = robot.noise
        robot.noise = draw(
            st.one_of(
                _bad((2, 2)).map(lambda P0: Noise(P0, n.imaging)),
                _bad((2, 2)).map(lambda N: Noise(n.P0, {"position": N})),
                st.just(Noise(n.P0, {})),
                junk(),
            )
        )
    elif name == "fd_steps":
        robot.fd_steps = draw(
            st.one_of(
                _bad((2,)).map(lambda x: FiniteDifferenceSteps(x, robot.fd_steps.u)),
                _bad((2,)).map(lambda u: FiniteDifferenceSteps(robot.fd_steps.x, u)),
                junk(),
            )
        )
    elif name in ("reduced", "observe"):
        value = draw(_bad((2,)))
        setattr(robot, name, lambda *args: value)
    elif name == "control_bounds":
        value = draw(st.one_of(st.tuples(_bad((2,)), _bad((2,))), st.just((np.ones(2), -np.ones(2))), junk()))
        robot.control_bounds = lambda: value
    elif name == "tracking_cost":
        value = draw(st.one_of(st.tuples(_bad((2, 2)), _bad((2, 2))), junk()))
        robot.tracking_cost = lambda: value
    elif name == "outcome":
        fields = draw(st.tuples(OUTCOME_FIELD, OUTCOME_FIELD, OUTCOME_FIELD, OUTCOME_FIELD))
        robot.outcome = lambda y: Outcome(*fields)
    elif name == "with_reduced":
        robot.with_reduced = lambda y, x: y  # ignores x
    elif name == "step":
        kind = draw(st.sampled_from(["noise", "nan", "ignores u"]))
        step, rng = type(robot).step, np.random.default_rng(0)
        from system_cases import RobotState

        robot.step = {
            "noise": lambda y, u, s: step(robot, y, np.asarray(u) + 1e-3 * rng.standard_normal(2), s),
            "nan": lambda y, u, s: RobotState((math.nan, 0.0)),
            "ignores u": lambda y, u, s: y,
        }[kind]
    else:  # a required method missing
        setattr(robot, name, None)


SYSTEM_MEMBERS = [
    *REQUIRED_ATTRIBUTES,
    "reduced",
    "observe",
    "control_bounds",
    "tracking_cost",
    "outcome",
    "with_reduced",
    "step",
    "propose",
    "goal_mass",
]


@fuzz("system")
@given(st.sampled_from(SYSTEM_MEMBERS), st.data())
def test_systems_with_a_malformed_member(name: str, data: Any) -> None:
    """A point robot with one member malformed: check_system refuses it naming ``system.<member>``,
    or, where the malformation is harmless, the open-loop Monte Carlo and the linearisation run and
    return finite numbers."""
    from needle_py.contract import check_system
    from needle_py.estimation.linearization import linearize
    from needle_py.validation.montecarlo import monte_carlo
    from system_cases import STRAIGHT, PointRobot

    robot = PointRobot()
    _malformed(robot, name, data)
    if outcome(f"check_system({name})", lambda: check_system(robot) or True, ("system",)):
        plan = outcome(
            f"Plan of a system ({name})", lambda: Plan.from_controls(robot, STRAIGHT[:6]), ("system",)
        )
        if plan is not None:
            outcome(f"linearize({name})", lambda: linearize(robot, plan, "position"), ("system", "sensor"))
            mc = outcome(
                f"monte_carlo({name})",
                lambda: monte_carlo(robot, plan, None, 4, seed=0, loop="open"),
                ("system",),
            )
            if mc is not None:
                assert 0 <= mc.success_rate <= 1 and mc.n_runs == 4


nib = pytest.importorskip("nibabel")


def _nifti_bytes(gz: bool) -> bytes:
    data = np.ones((6, 5, 3), dtype=np.int16)
    data[2:4, 1:3, :] = 3
    img = nib.Nifti1Image(data, np.diag([0.8, 0.8, 2.0, 1.0]))
    raw = img.to_bytes()
    return raw


NIFTI_FIELDS = [
    "dim",
    "pixdim",
    "datatype",
    "bitpix",
    "vox_offset",
    "sform_code",
    "qform_code",
    "srow_x",
    "scl_slope",
    "quatern_b",
    "magic",
    "sizeof_hdr",
]


@fuzz("nifti")
@given(st.data())
def test_corrupt_nifti_headers_and_files(tmp_path_factory: Any, data: Any) -> None:
    """A small NIfTI label volume, header fields set to hostile values (dims, pixdim, datatype,
    affine rows, offsets), bits flipped or the file truncated, as .nii or .nii.gz: a slice with
    finite spacing and origin, or a ValueError naming the file or the slice."""
    import gzip

    from needle_py.tissue.anatomy import load_label_slice

    raw = bytearray(_nifti_bytes(False))
    kind = data.draw(st.integers(0, 3))
    if kind == 0:
        header = np.frombuffer(bytes(raw[:348]), dtype=nib.nifti1.header_dtype).copy()
        field = data.draw(st.sampled_from(NIFTI_FIELDS))
        current = header[field][0]
        if np.ndim(current):
            k = data.draw(st.integers(0, np.size(current) - 1))
            value = data.draw(
                st.one_of(st.integers(-3, 9), st.sampled_from([2**15 - 1, -(2**15), 4000]), NUMBER)
            )
            try:
                header[field][0].flat[k] = value
            except (OverflowError, ValueError):
                header[field][0].flat[k] = 0
        elif header[field].dtype.kind == "S":
            header[field][0] = data.draw(st.binary(max_size=4))
        else:
            value = data.draw(st.one_of(st.integers(-3, 2**15), NUMBER))
            try:
                header[field] = value
            except (OverflowError, ValueError):
                header[field] = -1
        raw[:348] = header.tobytes()
    elif kind == 1:
        for bit in data.draw(st.lists(st.integers(0, 8 * 352 - 1), min_size=1, max_size=3)):
            raw[bit // 8] ^= 1 << (bit % 8)
    elif kind == 2:
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        at = data.draw(st.integers(352, len(raw) - 1))
        raw[at] = data.draw(st.integers(0, 255))
    gz = data.draw(st.booleans())
    path = tmp_path_factory.mktemp("nii", numbered=True) / ("v.nii.gz" if gz else "v.nii")
    path.write_bytes(gzip.compress(bytes(raw)) if gz else bytes(raw))
    axis, index = data.draw(st.integers(0, 2)), data.draw(st.integers(0, 3))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = outcome("NIfTI", lambda: load_label_slice(path, axis, index), (str(path), "slice", "labels"))
    if got is not None:
        assert np.all(got.spacing > 0) and got.labels.dtype.kind in "iu"


meshio = pytest.importorskip("meshio")

#: Small valid meshes in each format meshio writes, as bytes (written once).
_MESH_FILES: dict[str, bytes] = {}


def _mesh_file(fmt: str, tmp: Any) -> bytes:
    if fmt not in _MESH_FILES:
        n = 3
        x, y = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0), indexing="ij")
        points = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
        tris = [
            t
            for i in range(n)
            for j in range(n)
            for t in (
                [i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1],
                [i * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1],
            )
        ]
        suffix, options = MESH_FORMATS[fmt]
        path = tmp / f"base{suffix}"
        meshio.Mesh(points, [("triangle", np.array(tris))]).write(path, **options)
        _MESH_FILES[fmt] = path.read_bytes()
    return _MESH_FILES[fmt]


MESH_FORMATS = {
    "gmsh22": (".msh", {"file_format": "gmsh22", "binary": False}),
    "gmsh22-binary": (".msh", {"file_format": "gmsh22", "binary": True}),
    "gmsh41": (".msh", {"file_format": "gmsh", "binary": False}),
    "vtu": (".vtu", {}),
    "vtk": (".vtk", {"binary": False}),
    "vtk-binary": (".vtk", {"binary": True}),
}


@fuzz("mesh_file")
@given(st.sampled_from(sorted(MESH_FORMATS)), st.data())
def test_corrupt_mesh_files(tmp_path_factory: Any, fmt: str, data: Any) -> None:
    """A small triangle mesh in each format, truncated, with bits flipped, replaced by garbage, with
    cells of another type or NaN coordinates: a TissueMesh of finite nodes and valid triangles, or a
    ValueError naming the mesh."""
    from needle_py.tissue.anatomy import read_mesh

    tmp = tmp_path_factory.mktemp("mesh", numbered=True)
    suffix, options = MESH_FORMATS[fmt]
    kind = data.draw(st.integers(0, 4))
    path = tmp / f"m{suffix}"
    if kind == 3:  # another cell type, or NaN / huge / off-plane coordinates
        points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
        cells = data.draw(
            st.sampled_from(
                [
                    [("quad", np.array([[0, 1, 2, 3]]))],
                    [("tetra", np.array([[0, 1, 2, 3]]))],
                    [("line", np.array([[0, 1], [1, 2]]))],
                    [("triangle", np.array([[0, 1, 2], [0, 2, 3]]))],
                    [("triangle", np.array([[0, 1, 2], [0, 2, 3]])), ("quad", np.array([[0, 1, 2, 3]]))],
                ]
            )
        )
        points[data.draw(st.integers(0, 3)), data.draw(st.integers(0, 2))] = data.draw(NUMBER)
        try:
            meshio.Mesh(points, cells).write(path, **options)
        except Exception:  # noqa: BLE001 - a mesh meshio itself will not write
            path.write_bytes(b"")
    else:
        raw = bytearray(_mesh_file(fmt, tmp))
        if kind == 0:
            raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
        elif kind == 1:
            for bit in data.draw(st.lists(st.integers(0, 8 * len(raw) - 1), min_size=1, max_size=4)):
                raw[bit // 8] ^= 1 << (bit % 8)
        elif kind == 2:
            raw = bytearray(data.draw(st.binary(max_size=300)))
        path.write_bytes(bytes(raw))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mesh = outcome(f"mesh file ({fmt})", lambda: read_mesh(path), ("mesh", "obstacles", "target"))
    if mesh is not None:
        assert mesh.triangles.min() >= 0 and mesh.triangles.max() < len(mesh.nodes)


@pytest.fixture(scope="module")
def public_objects(small: Any) -> dict[type, Any]:
    """An instance of every public class of needle_py and its stages, found in the results of one
    small pipeline run, or built from defaults."""
    from needle_py import PipelineSettings, plan_under_uncertainty

    sim, _, plan = small
    result = plan_under_uncertainty(
        sim.scene, PipelineSettings(n_candidates=1, seed=0, mc_runs=4, validate_top=1, time_budget_s=20)
    )
    found: dict[type, Any] = {}

    def walk(value: Any, depth: int) -> None:
        if depth > 8 or value is None or isinstance(value, (str, bytes, int, float, np.ndarray)):
            return
        if type(value).__module__.startswith("needle_py") and type(value) not in found:
            found[type(value)] = value
        items = (
            value
            if isinstance(value, (list, tuple))
            else value.values()
            if isinstance(value, dict)
            else vars(value).values()
            if hasattr(value, "__dict__")
            else ()
        )
        for v in list(items)[:8] if isinstance(value, (list, tuple)) else items:
            walk(v, depth + 1)

    from needle_py.contract import Outcome, default_draw_run
    from needle_py.estimation.linearization import linearize
    from needle_py.estimation.probability import LinearGaussianLoop
    from needle_py.systems.manipulation import ManipulationState
    from needle_py.tissue.anatomy import outlines_from_labels
    from system_cases import PointRobot

    robot = PointRobot()
    labels = np.ones((12, 12), dtype=np.int16)
    labels[4:7, 4:7] = 3
    walk(result, 0)
    walk([sim.scene, plan, plan.states[0], linearize(sim, plan, "tissue"), Outcome(False, False, True)], 0)
    walk(
        [
            robot.parameter_model,
            robot.noise,
            robot.fd_steps,
            default_draw_run(robot, 0, 0, 3, "persistent", "position"),
        ],
        0,
    )
    walk([outlines_from_labels(labels, 1.0, tissue=1, target=3)], 0)
    from needle_py.tissue import Scene3, Simulator3

    scene3 = Scene3.builtin("block3d")
    sim3 = Simulator3(scene3, rigid=True)
    from needle_py.planning import Plan3

    walk([scene3, sim3.rollout(sim3.initial_state(), [[4.0, 0.2, 0.3]] * 2)[-1]], 0)
    walk([Plan3.from_controls(sim3, [[4.0, 0.2, 0.3]] * 2)], 0)
    walk(
        [
            LinearGaussianLoop(
                np.tile(np.eye(2), (2, 1, 1)), np.zeros((2, 2, 1)), np.eye(1), np.eye(2), None, 1
            )
        ],
        0,
    )
    walk(
        [ManipulationState(np.linspace(0, 1, 6), np.zeros(2), np.ones(2), np.ones((1, 2)), np.ones(2), 2)], 0
    )
    for cls in PUBLIC_CLASSES:
        if cls not in found:
            try:
                found[cls] = cls()
            except Exception:  # noqa: BLE001 - needs arguments
                pass
    return found


def _public_classes() -> list[type]:
    import importlib
    import inspect

    classes: list[type] = []
    for name in ["needle_py", "needle_py.contract", *(f"needle_py.{s}" for s in STAGES)]:
        module = importlib.import_module(name)
        for attr in getattr(module, "__all__", [n for n in dir(module) if not n.startswith("_")]):
            obj = getattr(module, attr)
            where = getattr(obj, "__module__", "") or ""
            public = where.startswith("needle_py") and not where.startswith("needle_py._util")
            if inspect.isclass(obj) and public and obj not in classes:
                classes.append(obj)
    return classes


#: The stage subpackages, as the package has them.
STAGES = [m.name for m in pkgutil.iter_modules(needle_py.__path__) if m.ispkg and not m.name.startswith("_")]
PUBLIC_CLASSES = _public_classes()
#: Public classes whose instances are not values to pickle: protocols, exceptions, objects that
#: hold a simulator or a solver (they pickle as what rebuilds them, tested where they are).
NOT_VALUES = {
    "System",
    "ConvergenceError",
    "Simulator",
    "Simulator3",
    "ManipulationSimulator",
    "NeedleSystem",
    "NeedleSystem3",
    "NeedleConstraints3",
    "RrtPlanner",
    "RrtPlanner3",
    "NeedleConstraints",
    "QuadraticCost",
    "Outline",
    "MonteCarloRequest",
}


#: Public values the small run does not make (refinement, certification, 3-D meshes, the
#: estimator's intermediate records, files): sealed by the same base class as those fuzzed here,
#: not built by this test yet.
NOT_BUILT = {
    "PlannerSettings",
    "ControlRanges",
    "StepProblem",
    "RefinementResult",
    "LabelSlice",
    "LabelVolume",
    "Surface",
    "TetraMesh",
    "TissueMesh",
    "APriori",
    "ClosedLoop",
    "Covariances",
    "KalmanGains",
    "LqrGains",
    "StageHalfPlanes",
    "UncertainLinearization",
    "WorldObservation",
    "CertificationResult",
    "DesignPoint",
    "LinearClosedLoop",
    "MixtureProposal",
    "ChanceConstraints",
    "Ball",
    "DiscTarget",
    "PolygonTarget",
    "RefinementIteration",
    "StepProgramme",
    "StepSolution",
    "TrustRegion",
}


def _same(a: Any, b: Any) -> bool:
    """Equal values: the same type and, recursively, equal attributes (arrays to the bit)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return (
            a.shape == b.shape
            and a.dtype == b.dtype
            and bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
        )
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if "__reduce__" in type(a).__dict__:  # what it pickles as (a Simulator: its scene, not its caches)
        return _same(a.__reduce__()[1], b.__reduce__()[1])
    if hasattr(a, "__dict__") and not callable(a):
        return _same(vars(a), vars(b))
    return bool(a == b)


@fuzz("pickles")
@given(st.data())
def test_pickles_of_every_public_object(public_objects: dict[type, Any], data: Any) -> None:
    """Every public value's pickle round-trips to an equal object; with bits flipped, bytes
    replaced or truncated anywhere in the stream it loads an equal object, or raises a ValueError
    naming the class, or is refused by pickle itself before any needle_py code runs; never a
    different object."""
    missing = {c.__name__ for c in PUBLIC_CLASSES if c not in public_objects and c.__name__ not in NOT_VALUES}
    assert missing == NOT_BUILT, (
        f"instances to pickle: none of {missing - NOT_BUILT}; now found {NOT_BUILT - missing}"
    )
    classes = [c for c in PUBLIC_CLASSES if c in public_objects and c.__name__ not in NOT_VALUES]
    cls = data.draw(st.sampled_from(classes))
    obj = public_objects[cls]
    raw = pickle.dumps(obj)
    assert _same(pickle.loads(raw), obj), f"{cls.__name__}: the round trip changed it"
    corrupt = bytearray(raw)
    kind = data.draw(st.integers(0, 2))
    if kind == 0:
        for bit in data.draw(st.lists(st.integers(0, 8 * len(raw) - 1), min_size=1, max_size=3)):
            corrupt[bit // 8] ^= 1 << (bit % 8)
    elif kind == 1:
        corrupt[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    else:
        corrupt = corrupt[: data.draw(st.integers(0, len(raw) - 1))]
    count(f"pickle of {cls.__name__}")
    try:
        loaded = pickle.loads(bytes(corrupt))
    except ValueError as err:
        assert str(err), "an error without a message"
    except Exception as err:  # noqa: BLE001 - pickle's own refusal of a stream it cannot parse
        import traceback

        ours = [f.filename for f in traceback.extract_tb(err.__traceback__) if "needle_py" in f.filename]
        assert not ours, f"{cls.__name__}: {type(err).__name__} from {ours[-1]}: {err}"
    else:
        assert _same(loaded, obj), f"a corrupt pickle of {cls.__name__} loaded as a different object"


# -- the checks above can fail: each meets the fault it is there for


def test_assert_finite_reads_the_cores_result_objects(small: Any) -> None:
    """A Linearization and MonteCarloRuns from the core are read attribute by attribute (their
    arrays counted), and a NaN in an object's attribute fails."""
    sim, states, plan = small
    lin = sim._core.linearize(states, np.ascontiguousarray(plan.controls), "tissue")
    arrays_read = assert_finite("linearize", lin)
    assert (
        arrays_read
        >= sum(isinstance(getattr(lin, n), np.ndarray) for n in dir(lin) if not n.startswith("_"))
        >= 3
    )

    class Result:
        A = np.array([1.0, np.nan])

    with pytest.raises(AssertionError, match="non-finite"):
        assert_finite("planted", Result())


def test_outcome_fails_a_value_error_that_names_no_field() -> None:
    def bad() -> None:
        raise ValueError("something went wrong")

    with pytest.raises(AssertionError, match="naming no field"):
        outcome("planted", bad, ("nodes",))
    with pytest.raises(pytest.fail.Exception, match="TypeError"):
        outcome("planted", lambda: None + 1, ("nodes",))


def test_a_fuzz_test_whose_examples_return_early_fails(monkeypatch: Any) -> None:
    monkeypatch.setitem(EXAMPLES, "planted", 10)

    @fuzz("planted")
    @given(st.integers(0, 100))
    def returns_early(k: int) -> None:
        if k % 3 == 0:  # two in three examples return before the surface
            count("planted")

    with pytest.raises(AssertionError, match="planted: only"):
        returns_early()
