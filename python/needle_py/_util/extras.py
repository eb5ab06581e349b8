"""Optional dependencies: imported on first use, with one install hint when missing."""

from __future__ import annotations

import importlib
from typing import Any

#: The package's extras and the distributions each brings (pyproject.toml's optional dependencies).
EXTRAS = {
    "anatomy": "meshio nibabel scikit-image",
    "manipulation": "scikit-fem",
    "distributed": "dask[distributed]",
}


def require(module: str, extra: str, purpose: str) -> Any:
    """Import ``module`` (of the optional dependency group ``extra``), or raise an ImportError that
    says what needs it and how to install it: the distributions by name, or the extra from a clone
    (the package is installed from its repository, so ``pip install needle_py[extra]`` is not the
    command)."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(
            f"{purpose} needs {module}: pip install {EXTRAS[extra]}"
            f' (or, in a clone of needle_py, pip install ".[{extra}]")'
        ) from None
