"""The package's imports run one way, in the pipeline order. Each stage is a subpackage; a module may
import only from stages before its own (:data:`LAYERS`) and, inside its stage, only from modules before
it (:data:`MODULES`), so there is no cycle either. Read from the source with ``ast``, lazy and
type-checking imports included. The top-level ``needle_py/__init__`` sits above everything: it
re-exports the workflow."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import needle_py

PACKAGE = Path(needle_py.__file__).parent

#: The stages, earliest first: ``_util`` knows nothing of the pipeline; ``contract`` is the System
#: contract every later stage speaks; ``apps`` (experiments, CLI) sits on top.
LAYERS = [
    "_core",
    "_util",
    "contract",
    "tissue",
    "planning",
    "estimation",
    "systems",
    "validation",
    "certification",
    "refinement",
    "pipeline",
    "output",
    "apps",
    "__main__",
]

#: Inside a stage, its modules earliest first (``__init__`` re-exports and may import them all).
MODULES = {
    "_util": [
        "arrays",
        "extras",
        "files",
        "sealed",
        "toml",
        "geometry",
        "choices",
        "progress",
        "parallel",
        "cluster",
        "startup",
        "provenance",
    ],
    "tissue": ["anatomy", "mesh3d", "scene", "scene3", "fem", "simulator"],
    "planning": ["planner", "planner3"],
    "estimation": [
        "linearization",
        "lqg",
        "lqgmp",
        "controller",
        "probability",
        "constraints",
        "constraints3",
    ],
    "systems": ["manipulation", "needle", "needle3"],
    "validation": ["montecarlo"],
    "certification": ["linear", "certify"],
    "refinement": ["sequential_convex", "sequential_convex3"],
    "pipeline": ["results", "settings", "workflow"],
    "output": ["plots", "vtk", "report"],
    "apps": ["medrad", "experiments", "cli"],
}


def _dotted(path: Path) -> str:
    """``tissue.scene`` for ``needle_py/tissue/scene.py``; ``tissue`` for its ``__init__``."""
    parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str, module: str, is_package: bool = False) -> set[str]:
    """The package modules (dotted, below ``needle_py``) that ``module``'s source imports, however
    written: ``from . import x``, ``from ..tissue.scene import y``, ``import needle_py.x.y``, at any
    depth (inside functions and ``if TYPE_CHECKING:`` too). A name imported from a package that is
    itself a module of it (``from .._util import geometry``) counts as that module."""
    here = module.split(".") if is_package else module.split(".")[:-1]
    found: set[str] = set()

    def add(base: list[str], names: list[str]) -> None:
        dotted = ".".join(base)
        for name in names:
            candidate = ".".join([*base, name])
            found.add(candidate if _is_module(candidate) else dotted)

    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)] if node.level > 1 else list(here)
                if node.level - 1 > len(here):
                    raise AssertionError(f"{module}: import beyond the package")
                base = base + (node.module.split(".") if node.module else [])
            elif node.module and (node.module == "needle_py" or node.module.startswith("needle_py.")):
                base = node.module.split(".")[1:]
            else:
                continue
            add(base, [a.name for a in node.names])
        elif isinstance(node, ast.Import):
            found.update(
                ".".join(a.name.split(".")[1:]) for a in node.names if a.name.startswith("needle_py.")
            )
    found.discard("")
    return found


def _is_module(dotted: str) -> bool:
    path = PACKAGE.joinpath(*dotted.split("."))
    return (
        path.with_suffix(".py").is_file()
        or path.with_suffix(".pyi").is_file()
        or (path / "__init__.py").is_file()
    )


def _rank(dotted: str) -> tuple[int, int]:
    parts = dotted.split(".")
    layer = LAYERS.index(parts[0])
    inner = MODULES.get(parts[0], [])
    return layer, (inner.index(parts[1]) if len(parts) > 1 and parts[1] in inner else -1)


SOURCES = sorted(p for p in PACKAGE.rglob("*.py") if p != PACKAGE / "__init__.py")


def test_every_module_is_placed_in_a_stage() -> None:
    for path in SOURCES:
        parts = _dotted(path).split(".")
        assert parts[0] in LAYERS, f"{path}: its stage {parts[0]!r} is not in LAYERS"
        if len(parts) > 1 and parts[0] != "__main__":
            assert parts[1] in MODULES[parts[0]], f"{path}: not placed in MODULES[{parts[0]!r}]"
    placed = {f"{stage}.{m}" for stage, mods in MODULES.items() for m in mods}
    existing = {_dotted(p) for p in SOURCES}
    assert placed <= existing, f"MODULES names modules that do not exist: {sorted(placed - existing)}"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: _dotted(p) or "needle_py")
def test_a_module_imports_only_earlier_stages(path: Path) -> None:
    module = _dotted(path)
    is_package = path.name == "__init__.py"
    me = _rank(module)
    imported = imports_of(path.read_text(encoding="utf-8"), module, is_package)
    if is_package:  # a stage's __init__ re-exports its own modules
        later = {m for m in imported if _rank(m)[0] >= me[0] and not m.startswith(module + ".")}
    else:
        later = {m for m in imported if _rank(m) >= me}
    assert not later, f"{module} imports {sorted(later)}, which come at or after it in the pipeline"


def test_a_stage_lists_its_public_names_once() -> None:
    """A stage's public names are its ``__init__``'s ``__all__`` (what the API reference reads); a
    module inside a stage does not list them again, so that the two lists cannot drift apart."""
    copies = []
    for path in SOURCES:
        if path.name == "__init__.py" or path.parent == PACKAGE:
            continue  # a stage's own list, or a stage that is one module
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            targets = node.targets if isinstance(node, ast.Assign) else []
            if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
                copies.append(_dotted(path))
    assert not copies, f"modules listing __all__ beside their stage's: {copies}"


def test_only_the_simulator_facade_reaches_into_its_core() -> None:
    """``x._core`` (the compiled simulator behind a :class:`~needle_py.tissue.simulator.Simulator`) is
    read in ``tissue/simulator.py`` alone; every other module calls the facade's methods, which check
    their arguments. (The module ``needle_py._core`` itself, imported by name, is not this.)"""
    offenders = []
    for path in SOURCES:
        if _dotted(path) == "tissue.simulator":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            module_itself = isinstance(node, ast.Attribute) and ast.unparse(node.value) == "needle_py"
            if isinstance(node, ast.Attribute) and node.attr == "_core" and not module_itself:
                offenders.append(f"{_dotted(path)}:{node.lineno}")
    assert not offenders, f"reach into a simulator's _core: {offenders}"


def test_the_check_sees_backward_imports() -> None:
    """The reader is not blind: lazy, relative, absolute and type-checking imports are all seen."""
    source = (
        "from __future__ import annotations\nfrom typing import TYPE_CHECKING\nimport needle_py.apps.cli\n"
        "if TYPE_CHECKING:\n    from ..output.report import x\n"
        "def f():\n    from ..apps import experiments\n    from needle_py.pipeline.workflow import g\n"
        "    from . import lqg\n    from .._util import geometry as geo\n"
    )
    assert imports_of(source, "estimation.constraints") == {
        "apps.cli",
        "output.report",
        "apps.experiments",
        "pipeline.workflow",
        "estimation.lqg",
        "_util.geometry",
    }
    assert _rank("output.report") > _rank("estimation.constraints") > _rank("estimation.lqg")


def _stub_names() -> tuple[set[str], dict[str, set[str]]]:
    tree = ast.parse((PACKAGE / "_core.pyi").read_text(encoding="utf-8"))
    top: set[str] = set()
    classes: dict[str, set[str]] = {}
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            classes[node.name] = {
                n.name for n in node.body if isinstance(n, ast.FunctionDef) and not n.name.startswith("__")
            }
        elif isinstance(node, ast.FunctionDef):
            top.add(node.name)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            top.add(node.target.id)
    return top, classes


def test_the_core_stub_matches_the_compiled_module() -> None:
    from needle_py import _core

    top, classes = _stub_names()
    runtime = {n for n in dir(_core) if not n.startswith("_")}
    assert runtime == top | set(classes)
    for name, members in classes.items():
        have = {n for n in dir(getattr(_core, name)) if not n.startswith("__")}
        assert have == members, (
            f"{name}: stub lacks {sorted(have - members)}, has extra {sorted(members - have)}"
        )


def test_the_core_and_the_package_name_the_sensors_alike() -> None:
    from needle_py import _core
    from needle_py._util.choices import SENSORS

    assert tuple(_core.SENSORS) == SENSORS


def test_uncertainty_names_are_the_scenes() -> None:
    import dataclasses

    from needle_py import _core
    from needle_py.tissue.scene import Uncertainty

    assert [f.name for f in dataclasses.fields(Uncertainty)] == list(_core.UNCERTAINTY_NAMES)
