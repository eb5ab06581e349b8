"""The one progress bar of the package: tqdm on stderr when enabled and stderr is a terminal, nothing
otherwise (a bar's carriage returns would fill a captured log)."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")


def _drawn(enabled: bool) -> bool:
    isatty = getattr(sys.stderr, "isatty", None)
    return enabled and callable(isatty) and bool(isatty())


def progress_bar(total: int, desc: str, unit: str, enabled: bool) -> Any:
    """A bar with ``update(n)`` and ``close()`` (a context manager too); disabled, or with stderr not a
    terminal, it draws nothing."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not _drawn(enabled))


def progress_iter(items: Iterable[T], desc: str, unit: str, enabled: bool) -> Iterator[T]:
    """``items`` with a bar that advances once per item."""
    from tqdm import tqdm

    return iter(tqdm(items, desc=desc, unit=unit, disable=not _drawn(enabled)))
