"""Output files written whole or not at all: write to a temporary name beside the target, then
rename."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

#: Characters of the target's stem (and suffix) kept in the temporary name.
_TEMP_STEM = 64


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it onto ``path``, else delete it."""
    path = Path(path)
    # The temporary name is longer than the target's: cut it so that a target name near the file
    # system's limit (255 bytes) still gets a temporary name.
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.stem[:_TEMP_STEM]}.", suffix=path.suffix[:_TEMP_STEM], dir=path.parent
    )
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a finished file gets the usual permissions
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
