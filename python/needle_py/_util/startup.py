"""The core, imported first, and the one check of ``RAYON_NUM_THREADS``.

rayon reads the variable when its pool starts, at the core's first parallel call, and ignores a
value it cannot parse; a huge count spawns that many threads inside that call. The core refuses a
count above ``MAX_THREADS`` at import; :func:`check_thread_count` refuses anything else that is not
a count from 0 (rayon's "all cores") to ``MAX_THREADS``, at import and again when a
:class:`~needle_py.tissue.simulator.Simulator` is made (the variable may be set after import, and
the pool starts later). Under the ``needle-plan`` command, whose module is imported before its
``main`` can catch anything, an import-time refusal is the command's one-line error and exit
status 2 rather than a traceback; imported any other way, the ValueError propagates.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

#: The names the command runs under: the console script, and ``python -m needle_py`` (sys.argv[0]
#: is "-m" while runpy imports the package to find its ``__main__``).
COMMAND_NAMES = ("needle-plan", "-m")


def check_thread_count() -> None:
    """ValueError naming ``RAYON_NUM_THREADS`` unless it is unset, empty or an integer in
    [0, ``_core.MAX_THREADS``]."""
    value = os.environ.get("RAYON_NUM_THREADS", "").strip()
    if not value:
        return
    import needle_py._core as _core

    if not (value.isascii() and value.isdigit() and len(value) <= 6 and int(value) <= _core.MAX_THREADS):
        raise ValueError(
            f"RAYON_NUM_THREADS: must be a thread count from 0 (all cores) to {_core.MAX_THREADS}, "
            f"got {value[:40]!r}"
        )


try:
    import needle_py._core  # noqa: F401

    check_thread_count()
except ValueError as err:
    if sys.argv and Path(sys.argv[0]).name in COMMAND_NAMES:
        print(f"needle-plan: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    raise
