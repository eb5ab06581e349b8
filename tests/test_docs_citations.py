"""Every section reference in the repository points to a section that exists: a citation "model §N"
(section N of docs/model.md, as docs/index.md says) names an anchor ``(sec-N)=`` of that page, and
nothing cites the specification outside the repository."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "docs" / "model.md"
SUFFIXES = {".py", ".pyi", ".rs", ".md", ".toml", ".cff", ".txt", ".rst", ".sh", ""}
SKIP_DIRS = {".git", ".venv", "target", "_build", "auto_examples", "api", "__pycache__", "out"}
# "model §4", "model §4 step 2", "model §5–§8", "model §§5-8", "model §4, §11"
# The specification outside the repository, by its folder or its name (spelled so that this file does
# not match a grep for it).
OUTSIDE = re.compile(r"shared/" + "DESIGN|\\b" + "DESIGN\\b")
CITATION = re.compile(r"model\s+§+\s?(\d+(?:\s?(?:[–-]|,| and | or )\s?§?\d+)*)")


def repository_files() -> list[Path]:
    files = []
    for path in ROOT.rglob("*"):
        if any(part in SKIP_DIRS for part in path.relative_to(ROOT).parts) or not path.is_file():
            continue
        if path.suffix in SUFFIXES and path.stat().st_size < 2_000_000:
            files.append(path)
    return files


def sections() -> set[int]:
    return {int(n) for n in re.findall(r"^\(sec-(\d+)\)=\s*$", MODEL.read_text(), re.M)}


def citations() -> list[tuple[str, int, int]]:
    """(file, line, section) of every "model §N" citation."""
    found = []
    for path in repository_files():
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        for m in CITATION.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            for n in re.findall(r"\d+", m.group(1)):
                found.append((str(path.relative_to(ROOT)), line, int(n)))
    return found


def test_the_model_has_its_fifteen_sections_with_their_headings() -> None:
    text = MODEL.read_text()
    assert sections() == set(range(1, 16))
    for n in range(1, 16):
        assert re.search(rf"^\(sec-{n}\)=\n## {n}\. \S", text, re.M), (
            f"section {n}: anchor without its heading"
        )


def test_every_model_citation_names_an_existing_section() -> None:
    cited = citations()
    assert len(cited) > 100, "the code, tests and docs cite the model throughout"
    missing = [c for c in cited if c[2] not in sections()]
    assert not missing, f"citations of sections docs/model.md does not have: {missing[:20]}"


def test_nothing_cites_the_specification_outside_the_repository() -> None:
    offending = []
    for path in repository_files():
        if path == Path(__file__).resolve():
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if re.search(OUTSIDE, line):
                offending.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert not offending, "\n".join(offending[:30])
