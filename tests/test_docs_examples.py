"""Every ```python block of README.md and docs/*.md runs as written (issue 26: examples that cannot
rot). The blocks of one file run in order in one namespace (a later block may use an earlier one's
names, as a reader would), in a fresh working directory. None is skipped: a call too long for the
tests is shown at a size that runs, with the measured size's figures in the text beside it."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib
import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```python[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)


def python_blocks(path: Path) -> list[tuple[int, str]]:
    """(line, code) of each ```python block of ``path``."""
    text = path.read_text()
    return [(text.count("\n", 0, m.start()) + 1, m.group(1)) for m in FENCE.finditer(text)]


def test_the_documented_examples_are_found() -> None:
    counts = {p.name: len(python_blocks(p)) for p in FILES}
    assert counts["README.md"] >= 1
    assert sum(counts.values()) >= 10, counts


@pytest.mark.parametrize("path", [p for p in FILES if python_blocks(p)], ids=lambda p: p.name)
def test_python_blocks_run(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": f"docs_{path.stem}"}
    for line, code in python_blocks(path):
        try:
            exec(compile(code, f"{path.relative_to(ROOT)}:{line}", "exec"), namespace)
        except Exception as error:  # name the block, then let pytest show the traceback
            raise AssertionError(f"{path.relative_to(ROOT)}, the python block at line {line}") from error
