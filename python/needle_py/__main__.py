"""``python -m needle_py`` is ``needle-plan``."""

from .apps.cli import main

raise SystemExit(main())
