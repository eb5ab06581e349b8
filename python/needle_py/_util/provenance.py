"""Where a result came from: the package version, the git commit of a source checkout and the
command line, recorded in ``result.json`` and ``report.md``."""

from __future__ import annotations

import platform
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: The package version (``needle_py.__version__``; pyproject.toml's ``version`` says the same).
VERSION = "0.2.0"

#: The checkout's root when the package is imported from its source tree (``python/needle_py``).
_ROOT = Path(__file__).resolve().parents[3]

_SHA = re.compile(r"[0-9a-f]{40}")


def _git_dir(root: Path) -> Path | None:
    """The git directory of ``root``: ``.git`` itself, or the one a worktree's ``.git`` file names."""
    dot_git = root / ".git"
    if dot_git.is_dir():
        return dot_git
    if dot_git.is_file():
        text = dot_git.read_text(encoding="utf-8").strip()
        if text.startswith("gitdir:"):
            return (root / text[len("gitdir:") :].strip()).resolve()
    return None


def git_commit(root: Path = _ROOT) -> str | None:
    """The commit checked out at ``root`` (40 hex digits), read from the git files, without running
    git; None when the package is not in a git checkout (an installed wheel) or the files are not
    readable. Uncommitted changes are not detected."""
    if not (root / "pyproject.toml").is_file() or not (root / "python" / "needle_py").is_dir():
        return None  # installed: a parent directory's repository is not this package's
    try:
        git = _git_dir(root)
        if git is None:
            return None
        head = (git / "HEAD").read_text(encoding="utf-8").strip()
        if _SHA.fullmatch(head):
            return head  # detached
        if not head.startswith("ref: "):
            return None
        ref = head[len("ref: ") :]
        common = git
        if (git / "commondir").is_file():  # a worktree: branches live in the main repository
            common = (git / (git / "commondir").read_text(encoding="utf-8").strip()).resolve()
        for base in (git, common):
            if (base / ref).is_file():
                sha = (base / ref).read_text(encoding="utf-8").strip()
                return sha if _SHA.fullmatch(sha) else None
        packed = common / "packed-refs"
        if packed.is_file():
            for line in packed.read_text(encoding="utf-8").splitlines():
                sha, _, name = line.partition(" ")
                if name == ref and _SHA.fullmatch(sha):
                    return sha
    except (OSError, UnicodeDecodeError):
        return None
    return None


def provenance(command: Sequence[str] | None = None) -> dict[str, Any]:
    """The record of where a run came from: ``version``, ``commit`` (None outside a git checkout),
    ``python`` and ``command`` (the command line's words, None for a run from Python)."""
    return {
        "version": VERSION,
        "commit": git_commit(),
        "python": platform.python_version(),
        "command": None if command is None else [str(word) for word in command],
    }
