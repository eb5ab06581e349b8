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


class Sealed:
    """A base for the package's value classes (frozen dataclasses): pickled as their class and
    attributes, sealed, so that a flipped bit in a pickled setting or result is a ValueError on load
    rather than a different number. Restored as pickle restores any object (attributes set, no
    ``__init__``); classes that must be validated again on load (``Plan``, ``Scene``) have their own
    ``__reduce__``."""

    __slots__ = ()

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return restored_value, (type(self).__name__, *sealed((type(self), dict(vars(self)))))


def restored_value(name: Any, data: Any, digest: Any) -> Any:
    """The object a :class:`Sealed` pickled, or ValueError naming its class."""
    cls, state = unsealed(str(name), data, digest)
    if not (isinstance(cls, type) and issubclass(cls, Sealed) and isinstance(state, dict)):
        raise ValueError(f"{name}: the pickle does not hold a needle_py value")
    obj = cls.__new__(cls)
    for key, value in state.items():
        object.__setattr__(obj, key, value)
    return obj
