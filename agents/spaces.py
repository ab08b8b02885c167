"""Turn the protocol's Space maps (PROTOCOL.md section 3) into gymnasium spaces."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces


def to_gym_space(space: dict[str, Any]) -> spaces.Space:
    """
    Convert a protocol Space map into the equivalent gymnasium space.

    :param space: a Space map as found in a ``create`` reply, e.g.
        ``{"type": "box", "shape": [11], "dtype": "<f4", "low": Array, "high": Array}``
        (the Arrays already decoded to numpy) or ``{"type": "discrete", "n": 4, "start": 0}``.
    :return: a ``gymnasium.spaces.Box`` or ``gymnasium.spaces.Discrete``.
    :raises ValueError: when the map is not a Space this client knows.
    """
    kind = space.get("type")
    if kind == "box":
        dtype = np.dtype(space["dtype"]).newbyteorder("=")  # native order: what torch and SB3 expect
        shape = tuple(int(n) for n in space["shape"])
        low = np.asarray(space["low"], dtype=dtype).reshape(shape)
        high = np.asarray(space["high"], dtype=dtype).reshape(shape)
        return spaces.Box(low=low, high=high, shape=shape, dtype=dtype)
    if kind == "discrete":
        return spaces.Discrete(int(space["n"]), start=int(space.get("start", 0)))
    raise ValueError(f"unsupported space type {kind!r}: this trainer knows 'box' and 'discrete'")
