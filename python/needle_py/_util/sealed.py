"""Pickles with integrity: an object pickled as its payload's bytes and their digest, checked before
the payload is unpickled, so that a flipped bit or an edited number is a ValueError on load, never
a silently different object (as the needle state's codec does for its own bytes)."""

from __future__ import annotations

import hashlib
import pickle
from typing import Any


def _digest(data: bytes) -> str:
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def sealed(payload: Any) -> tuple[bytes, str]:
    """(bytes, digest) of ``payload``: the arguments a ``__reduce__`` hands to its restorer."""
    data = pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL)
    return data, _digest(data)


def unsealed(what: str, data: Any, digest: Any) -> Any:
    """The payload of :func:`sealed`, or ValueError naming ``what`` if the bytes do not match."""
    if not isinstance(data, bytes) or not isinstance(digest, str) or _digest(data) != digest:
        raise ValueError(f"{what}: the pickle is corrupted or was edited (its checksum does not match)")
    return pickle.loads(data)
