"""The one progress bar of the package: tqdm on stderr when enabled, nothing otherwise."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")


def progress_bar(total: int, desc: str, unit: str, enabled: bool) -> Any:
    """A bar with ``update(n)`` and ``close()`` (a context manager too); disabled, it draws nothing."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled)


def progress_iter(items: Iterable[T], desc: str, unit: str, enabled: bool) -> Iterator[T]:
    """``items`` with a bar that advances once per item."""
    from tqdm import tqdm

    return iter(tqdm(items, desc=desc, unit=unit, disable=not enabled))
