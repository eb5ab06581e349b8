"""needle_py: steerable-needle planning through deformable tissue under uncertainty.

The pipeline follows DESIGN.md: scene → simulator → plans → linearisation → LQG → estimate →
selection → Monte-Carlo validation. Submodules are imported lazily so that, e.g., the scene
loader works without touching the compiled core.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "Scene": "needle_py.scene",
    "Simulator": "needle_py.simulator",
    "State": "needle_py.simulator",
    "solve_static": "needle_py.fem",
    "load_label_slice": "needle_py.anatomy",
    "read_mesh": "needle_py.anatomy",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'needle_py' has no attribute {name!r}")
