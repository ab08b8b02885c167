"""Space maps (PROTOCOL.md section 3): the observation and action spaces sent by ``create``.

A Space is a plain dict, so it travels through :mod:`covrl.protocol.codec` unchanged:

- ``{"type": "box", "shape": [...], "dtype": "<f4", "low": Array, "high": Array}``
- ``{"type": "discrete", "n": int, "start": 0}``
"""

from __future__ import annotations

from typing import Any

import numpy as np

from covrl.protocol.codec import ALLOWED_DTYPES
from covrl.protocol.errors import ProtocolError


def box(
    low: float | np.ndarray,
    high: float | np.ndarray,
    shape: tuple[int, ...] | None = None,
    dtype: str | np.dtype | type = np.float32,
) -> dict[str, Any]:
    """Build a Box space map.

    :param low: lower bound, a scalar (broadcast to ``shape``) or an array of the space's shape
    :param high: upper bound, same rules as ``low``
    :param shape: the space's shape; default: the shape of ``low`` / ``high``
    :param dtype: element type, one of the protocol's dtypes (default float32)
    :return: the Space map
    :raises ValueError: on inconsistent shapes, a disallowed dtype or ``low > high``
    """
    np_dtype = np.dtype(dtype)
    if np_dtype.byteorder == ">":
        np_dtype = np_dtype.newbyteorder("<")
    if np_dtype.str not in ALLOWED_DTYPES:
        raise ValueError(f"box dtype {np.dtype(dtype)} is not one of {', '.join(ALLOWED_DTYPES)}")
    if shape is None:
        shape = np.broadcast_shapes(np.shape(low), np.shape(high))
    shape = tuple(int(dim) for dim in shape)
    try:
        low_array = np.ascontiguousarray(np.broadcast_to(np.asarray(low, dtype=np_dtype), shape))
        high_array = np.ascontiguousarray(np.broadcast_to(np.asarray(high, dtype=np_dtype), shape))
    except ValueError as exc:
        raise ValueError(f"box bounds do not fit shape {shape}: {exc}") from None
    if np.any(low_array > high_array):
        raise ValueError("box low must be <= high everywhere")
    return {
        "type": "box",
        "shape": list(shape),
        "dtype": np_dtype.str,
        "low": low_array,
        "high": high_array,
    }


def discrete(n: int) -> dict[str, Any]:
    """Build a Discrete space map (values ``0 .. n-1``).

    :param n: number of values, at least 1
    :return: the Space map ``{"type": "discrete", "n": n, "start": 0}``
    :raises ValueError: when ``n`` is not a positive integer
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"discrete n must be a positive integer, got {n!r}")
    return {"type": "discrete", "n": int(n), "start": 0}


def _bad(space: Any, reason: str) -> ProtocolError:
    return ProtocolError("bad_request", f"invalid Space {space!r:.200}: {reason}")


def validate_space(space: Any) -> dict[str, Any]:
    """Check a decoded Space map.

    :param space: the decoded value (arrays already NumPy, as :func:`covrl.protocol.codec.decode` gives)
    :return: ``space`` unchanged
    :raises ProtocolError: code ``bad_request`` describing the first problem found
    """
    if not isinstance(space, dict):
        raise _bad(space, "a Space must be a map")
    kind = space.get("type")
    if kind == "discrete":
        n, start = space.get("n"), space.get("start", 0)
        if type(n) is not int or n < 1:
            raise _bad(space, "discrete n must be an integer >= 1")
        if type(start) is not int or start != 0:
            raise _bad(space, "discrete start must be 0 in protocol 1.0")
        return space
    if kind == "box":
        shape, dtype = space.get("shape"), space.get("dtype")
        if not isinstance(shape, list) or not all(type(d) is int and d >= 0 for d in shape):
            raise _bad(space, "box shape must be a list of non-negative integers")
        if dtype not in ALLOWED_DTYPES:
            raise _bad(space, f"box dtype must be one of {', '.join(ALLOWED_DTYPES)}")
        for bound in ("low", "high"):
            value = space.get(bound)
            if not isinstance(value, np.ndarray):
                raise _bad(space, f"box {bound} must be an Array")
            if list(value.shape) != shape:
                raise _bad(space, f"box {bound} has shape {list(value.shape)}, expected {shape}")
        if np.any(space["low"] > space["high"]):
            raise _bad(space, "box low must be <= high everywhere")
        return space
    raise _bad(space, 'type must be "box" or "discrete"')
