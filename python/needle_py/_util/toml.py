"""Plain data for scene files: the TOML literals the scenes write and the fingerprint that keys
caches and results (:meth:`needle_py.tissue.scene.Scene.fingerprint`,
:meth:`needle_py.systems.manipulation.ManipulationScene.fingerprint`)."""

from __future__ import annotations

import hashlib
import json
import tomllib
from collections.abc import Mapping
from typing import Any

import numpy as np


def loads(text: str) -> dict[str, Any]:
    """Parse a TOML document; malformed TOML and arrays or tables nested too deeply for the parser
    (it recurses: 50,000 levels of ``[[[...`` exhaust Python's stack) are a ``tomllib.TOMLDecodeError``
    (a ValueError) with a one-line message."""
    try:
        return tomllib.loads(text)
    except RecursionError:
        raise tomllib.TOMLDecodeError("arrays or tables nested too deeply") from None


def plain(value: Any) -> Any:
    """``value`` with arrays and tuples (at any depth) as lists: the TOML- and JSON-shaped form."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (tuple, list)):
        return [plain(v) for v in value]
    return value


def toml_value(value: Any) -> str:
    """A TOML literal of plain data: strings (escaped), bools, ints, finite floats and nested lists."""
    if isinstance(value, str):
        # JSON's escapes are TOML's, except that TOML also wants DEL escaped.
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # the shortest string that reads back as the same float; finite (validated)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {type(value).__name__}")


def fingerprint(data: Mapping[str, Any]) -> str:
    """SHA-256 hex digest of the canonical JSON of ``data`` without its ``name``: data that describe
    the same problem have the same fingerprint whatever they are called."""
    content = {k: v for k, v in data.items() if k != "name"}
    canonical = json.dumps(content, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(canonical.encode()).hexdigest()
