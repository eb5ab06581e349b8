"""Every ```python block of README.md and docs/*.md runs as written (issue 26: examples that cannot
rot). The blocks of one file run in order in one namespace (a later block may use an earlier one's
names, as a reader would), in a fresh working directory. A block preceded by an HTML comment
``<!-- no-run: reason -->`` is skipped; those are few, and each says why."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib
import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```python[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)
NO_RUN = re.compile(r"<!--\s*no-run:\s*(\S.*?)\s*-->\s*$")
MAX_NO_RUN = 3


def python_blocks(path: Path) -> list[tuple[int, str, str | None]]:
    """(line, code, no-run reason or None) of each ```python block of ``path``."""
    text = path.read_text()
    blocks = []
    for m in FENCE.finditer(text):
        before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1]
        reason = NO_RUN.search(before)
        blocks.append((text.count("\n", 0, m.start()) + 1, m.group(1), reason.group(1) if reason else None))
    return blocks


def test_the_documented_examples_are_found() -> None:
    counts = {p.name: len(python_blocks(p)) for p in FILES}
    assert counts["README.md"] >= 1
    assert sum(counts.values()) >= 10, counts
    skipped = [(p.name, line, why) for p in FILES for line, _, why in python_blocks(p) if why is not None]
    assert len(skipped) <= MAX_NO_RUN, f"too many <!-- no-run --> blocks: {skipped}"


@pytest.mark.parametrize("path", [p for p in FILES if python_blocks(p)], ids=lambda p: p.name)
def test_python_blocks_run(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": f"docs_{path.stem}"}
    for line, code, reason in python_blocks(path):
        if reason is not None:
            continue
        try:
            exec(compile(code, f"{path.relative_to(ROOT)}:{line}", "exec"), namespace)
        except Exception as error:  # name the block, then let pytest show the traceback
            raise AssertionError(f"{path.relative_to(ROOT)}, the python block at line {line}") from error
