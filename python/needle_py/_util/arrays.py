"""Input checks shared by the modules: arrays of the right shape and dtype, or a ValueError naming
the field."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray


def float_array(name: str, value: Any, shape: tuple[int | None, ...]) -> NDArray[np.float64]:
    """``value`` as a C-contiguous float64 array of ``shape`` (None = any length), finite.

    Raises ValueError naming ``name`` for a wrong shape, a non-numeric dtype or NaN/inf.
    """
    try:
        arr = np.asarray(value)
    except Exception as err:  # ragged lists and the like
        raise ValueError(f"{name}: not an array ({err})") from None
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise ValueError(f"{name}: expected real numbers, got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        want = "(" + ", ".join("n" if w is None else str(w) for w in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinity")
    return arr


def index_array(name: str, value: Any, shape: tuple[int | None, ...]) -> NDArray[np.int64]:
    """``value`` as a C-contiguous int64 array of ``shape``; float dtypes are rejected (an empty
    list, which numpy makes float, is taken as no indices)."""
    try:
        arr = np.asarray(value)
    except Exception as err:
        raise ValueError(f"{name}: not an array ({err})") from None
    if arr.size == 0 and arr.dtype == np.float64:
        arr = arr.astype(np.int64)
    if not np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_:
        raise ValueError(f"{name}: expected integer indices, got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        want = "(" + ", ".join("n" if w is None else str(w) for w in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.int64)


def real_number(name: str, value: Any) -> float:
    """``value`` as a finite float; bools, strings and None are rejected naming ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    if not np.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


def integer(name: str, value: Any, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an int within [``minimum``, ``maximum``] (either bound optional).

    Python and numpy integers are accepted; bools, floats (even 2.0, and NaN), strings and None are
    rejected. Raises ValueError naming ``name``: "``name``: must be an integer >= 1, got 0".
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: must be an integer{_bounds(minimum, maximum)}, got {value!r}")
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        raise ValueError(f"{name}: must be an integer{_bounds(minimum, maximum)}, got {value!r}")
    return int(value)


#: Largest seed: seeds key the core's u64 random streams.
MAX_SEED = 2**64 - 1


def seed_of(value: Any, name: str = "seed") -> int:
    """``value`` as a seed, an integer in [0, :data:`MAX_SEED`] (a float like 1.5 is refused, not
    truncated); ValueError naming ``name`` otherwise."""
    return integer(name, value, minimum=0, maximum=MAX_SEED)


def _bounds(minimum: int | None, maximum: int | None) -> str:
    if minimum is not None and maximum is not None:
        return f" in [{minimum}, {maximum}]"
    if minimum is not None:
        return f" >= {minimum}"
    return "" if maximum is None else f" <= {maximum}"
