"""The docstring examples run as doctests: every module of the package with a ``>>>`` example (the
stage ``__init__``s show their workflow that way), with the outputs they print compared."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import matplotlib
import pytest

import needle_py


def _modules_with_examples() -> list[str]:
    names = ["needle_py"]
    for info in pkgutil.walk_packages(needle_py.__path__, "needle_py."):
        if info.name.endswith("__main__"):  # importing it runs the CLI
            continue
        names.append(info.name)
    found = []
    for name in names:
        module = importlib.import_module(name)
        tests = doctest.DocTestFinder().find(module, name)
        if any(t.examples for t in tests):
            found.append(name)
    return found


MODULES = _modules_with_examples()


def test_the_stage_workflows_have_examples() -> None:
    for stage in ("needle_py.tissue", "needle_py.planning"):
        assert stage in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name: str, monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    result = doctest.testmod(
        importlib.import_module(name),
        optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
        report=True,
        verbose=False,
    )
    assert result.failed == 0, (
        f"{name}: {result.failed} of {result.attempted} examples failed (printed above)"
    )
