"""The package's imports run one way, in the pipeline order (scene → simulator → planning →
linearisation → controller → estimate → Monte Carlo → refinement → results → report → experiments →
CLI). Read from the source with ``ast``, lazy and type-checking imports included: a module may import
only modules before it in :data:`ORDER`, so there is no cycle either."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import needle_py

PACKAGE = Path(needle_py.__file__).parent

#: Every module of the package, earliest first. Private helpers come first; they know nothing of the
#: pipeline.
ORDER = [
    "_core", "_arrays", "_io", "_geometry", "_choices", "_progress", "_parallel", "_cluster", "system",
    "manipulation", "anatomy", "scene", "fem", "simulator", "planning", "linearization",
    "lqg", "lqgmp", "design", "probability", "constraints", "needle_system", "montecarlo", "refinement",
    "results", "pipeline", "plots", "report", "experiments", "cli",
]


def imports_of(source: str) -> set[str]:
    """The package modules a module's source imports (``from . import x``, ``from .x import y``,
    ``import needle_py.x``), wherever the import statement stands."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1 and node.module is None:
                found.update(a.name for a in node.names)
            elif node.level == 1:
                found.add(node.module.split(".")[0])
            elif node.level == 0 and node.module and node.module.startswith("needle_py."):
                found.add(node.module.split(".")[1])
            elif node.level == 0 and node.module == "needle_py":
                found.update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name.split(".")[1] for a in node.names if a.name.startswith("needle_py."))
    return found


def test_every_module_is_placed_in_the_order() -> None:
    modules = {p.stem for p in PACKAGE.glob("*.py")} - {"__init__"}
    assert modules <= set(ORDER), f"modules missing from ORDER: {sorted(modules - set(ORDER))}"


@pytest.mark.parametrize("module", [m for m in ORDER if m != "_core"])
def test_a_module_imports_only_earlier_stages(module: str) -> None:
    source = (PACKAGE / f"{module}.py").read_text(encoding="utf-8")
    later = {m for m in imports_of(source) if m in ORDER and ORDER.index(m) >= ORDER.index(module)}
    assert not later, f"{module} imports {sorted(later)}, which come at or after it in the pipeline"


def test_the_check_sees_backward_imports() -> None:
    """The reader is not blind: lazy, relative, absolute and type-checking imports are all seen."""
    source = (
        "from __future__ import annotations\nfrom typing import TYPE_CHECKING\nimport needle_py.cli\n"
        "if TYPE_CHECKING:\n    from .report import x\n"
        "def f():\n    from . import experiments\n    from needle_py.pipeline import g\n"
    )
    assert imports_of(source) == {"cli", "report", "experiments", "pipeline"}


def _stub_names() -> tuple[set[str], dict[str, set[str]]]:
    tree = ast.parse((PACKAGE / "_core.pyi").read_text(encoding="utf-8"))
    top: set[str] = set()
    classes: dict[str, set[str]] = {}
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            classes[node.name] = {n.name for n in node.body if isinstance(n, ast.FunctionDef) and not n.name.startswith("__")}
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
        assert have == members, f"{name}: stub lacks {sorted(have - members)}, has extra {sorted(members - have)}"


def test_the_core_and_the_package_name_the_sensors_alike() -> None:
    from needle_py import _core
    from needle_py._choices import SENSORS

    assert tuple(_core.SENSORS) == SENSORS


def test_uncertainty_names_are_the_scenes() -> None:
    import dataclasses

    from needle_py import _core
    from needle_py.scene import Uncertainty

    assert [f.name for f in dataclasses.fields(Uncertainty)] == list(_core.UNCERTAINTY_NAMES)
