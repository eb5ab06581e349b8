"""Property-based fuzzing across the Rust boundary (issue 16), with hypothesis.

Every surface a user reaches: the FEM functions (``solve_static``, ``mesh_polygon``), every
``Simulator`` method (and the compiled core's ``linearize`` and ``monte_carlo``) with random,
NaN, wrongly shaped and wrongly typed arrays, mutated TOML scenes, the generic estimator,
encoded states with flipped bits, and (issue 32) a System's Outcome fields of every type, the
sealed pickles of Plan, Scene and ManipulationState corrupted, and small random label images. The property is the promise of the README's "Reliability"
section: every outcome is a result whose numbers are finite, or a ValueError (bad input, naming
it) or a RuntimeError (numerical failure); never another exception, never a Rust panic
(``pyo3_runtime.PanicException`` derives from BaseException, so it is caught and failed on here).

Runs are reproducible and bounded: ``derandomize=True`` (the examples are a fixed function of the
test), no example database, a fixed number of examples per test. The case count per surface is
checked by the last test (>= 2,000 in total) and printed (``pytest -s``).
"""

from __future__ import annotations

import math
import pickle
import tomllib
from collections import Counter
from typing import Any

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from mc_cases import estimate_from_arrays  # noqa: E402
from needle_py import Scene, Simulator, _core  # noqa: E402
from needle_py.planning.planner import Plan  # noqa: E402
from needle_py.tissue.fem import mesh_polygon, solve_static  # noqa: E402

# Overflow warnings are what hostile input gives numpy; the outcome is what is checked.
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

#: Cases run per surface in this session.
CASES: Counter[str] = Counter()
#: Examples per test; the sum over the tests below is the per-run total (>= 2,000).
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
}


def fuzz(examples: int) -> Any:
    return settings(
        max_examples=examples,
        derandomize=True,
        database=None,
        deadline=None,
        print_blob=False,
        suppress_health_check=list(HealthCheck),
    )


def outcome(surface: str, call: Any) -> Any:
    """Run ``call()``: its result, or None for a ValueError/RuntimeError; anything else fails."""
    CASES[surface] += 1
    try:
        result = call()
    except (ValueError, RuntimeError) as err:
        assert str(err), "an error without a message"
        return None
    except BaseException as err:  # noqa: BLE001 - a panic is a BaseException
        if isinstance(err, (KeyboardInterrupt, SystemExit)):
            raise
        pytest.fail(f"{surface}: {type(err).__module__}.{type(err).__name__}: {err}")
    assert_finite(surface, result)
    return result


def assert_finite(surface: str, value: Any) -> None:
    """Every float reachable in ``value`` (arrays, tuples, lists, dataclass-like results) finite."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f":
            assert np.isfinite(value).all(), f"{surface}: non-finite result"
    elif isinstance(value, float):
        assert math.isfinite(value), f"{surface}: non-finite result {value}"
    elif isinstance(value, (list, tuple)):
        for v in value:
            assert_finite(surface, v)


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


@fuzz(EXAMPLES["fem"])
@given(fem_inputs())
def test_solve_static_outcomes(args: dict[str, Any]) -> None:
    outcome("solve_static", lambda: solve_static(**args))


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


@fuzz(EXAMPLES["mesh"])
@given(polygons(), st.one_of(st.sampled_from([1e-9, 1e-3, 0.05, 0.5, 1.0, 3.0, 1e3, 1e300]), NUMBER, junk()))
def test_mesh_polygon_outcomes(polygon: Any, h: Any) -> None:
    result = outcome("mesh_polygon", lambda: mesh_polygon(polygon, h))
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


@fuzz(EXAMPLES["sim"])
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
    result = outcome(f"Simulator.{method}", call)
    for y in result if isinstance(result, list) else [result]:
        if isinstance(y, _core.State):  # a returned state reads back finite
            assert_finite(f"Simulator.{method}", [y.tip_pose, y.displacements, y.inserted_length])


@fuzz(EXAMPLES["sim_core"])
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


@fuzz(EXAMPLES["scene"])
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
        scene = outcome("Scene.from_toml", lambda: Scene.from_toml(path))
    else:
        scene = outcome("Scene.from_dict", lambda: Scene.from_dict(d))
    if scene is not None and scene.tissue.estimated_node_count <= 8_000:
        sim = outcome("Simulator(scene)", lambda: Simulator(scene))
        if sim is not None:
            y = outcome(
                "Simulator(scene).rollout", lambda: sim.rollout(sim.initial_state(), [[2.0, 0.0]] * 3)
            )
            if y is not None:
                assert_finite("rollout", [s.tip_pose for s in y])
    # The compiled core reads the dict itself (no Scene validation in front of it).
    outcome("core.Simulator(dict)", lambda: _core.Simulator(d) if _small_enough(d) else None)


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


@fuzz(EXAMPLES["estimator"])
@given(closed_loops())
def test_generic_estimator(args: dict[str, Any]) -> None:
    result = outcome("success_probability_linear", lambda: estimate_from_arrays(**args))
    if result is not None:
        assert 0.0 <= result.probability <= 1.0
        assert_finite(
            "success_probability_linear",
            [result.stage_factors, result.conditional_means, result.conditional_covs, result.target_factor],
        )


# -- encoded states --------------------------------------------------------------------------


@fuzz(EXAMPLES["state"])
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
    CASES["State bit flips"] += 1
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


@fuzz(EXAMPLES["outcome"])
@given(st.tuples(OUTCOME_FIELD, OUTCOME_FIELD, OUTCOME_FIELD, OUTCOME_FIELD))
def test_malformed_outcomes_are_refused_or_read_as_bools(fields: tuple[Any, ...]) -> None:
    """Whatever a system's outcome holds, ``checked_outcome`` gives bools and an int >= -1, or a
    ValueError; a value that is not a bool is never read by its truth."""
    from needle_py.contract import Outcome, checked_outcome

    class One:
        def outcome(self, y: Any) -> Any:
            return Outcome(*fields)

    o = outcome("Outcome fields", lambda: checked_outcome(One(), None))
    if o is not None:
        assert all(type(v) is bool for v in (o.collided, o.exited, o.reached))
        assert type(o.obstacle) is int and o.obstacle >= -1
        assert all(isinstance(v, (bool, np.bool_)) for v in fields[:3])


@fuzz(EXAMPLES["sealed"])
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
    CASES["sealed pickles"] += 1
    try:
        restore(corrupt, check)
    except ValueError:
        pass
    except BaseException as err:  # noqa: BLE001
        pytest.fail(f"a corrupt {kind} pickle: {type(err).__name__}: {err}")
    else:
        pytest.fail(f"a corrupt {kind} pickle loaded")


@fuzz(EXAMPLES["labels"])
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
            lambda: outlines_from_labels(labels, spacing, tissue=1, obstacles={2: "o"}, target=3).tissue,
        )


def test_zz_case_counts() -> None:
    """>= 2,000 fuzzed cases per run, none failing (the tests above); the counts per surface."""
    print("\nfuzzed cases per surface:", dict(sorted(CASES.items())), "total", sum(CASES.values()))
    if len(CASES) < 5:
        pytest.skip("only part of the fuzz file ran")
    assert sum(CASES.values()) >= 2_000
