"""The core, imported first: it refuses a ``RAYON_NUM_THREADS`` above ``MAX_THREADS`` at import
(a ValueError naming the variable). Under the ``needle-plan`` command, whose module is imported
before its ``main`` can catch anything, that is the command's one-line error and exit status 2
rather than a traceback; imported any other way, the ValueError propagates."""

from __future__ import annotations

import sys
from pathlib import Path

#: The names the command runs under: the console script, and ``python -m needle_py`` (sys.argv[0]
#: is "-m" while runpy imports the package to find its ``__main__``).
COMMAND_NAMES = ("needle-plan", "-m")

try:
    import needle_py._core  # noqa: F401
except ValueError as err:
    if sys.argv and Path(sys.argv[0]).name in COMMAND_NAMES:
        print(f"needle-plan: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    raise
