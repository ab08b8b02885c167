"""What a check reports and how it fails: :class:`CheckResult`, :func:`expect` and the shape checks.

A check is a function that returns a sentence saying what it verified, raises
:class:`CheckFailed` (through :func:`expect` and the helpers below) when the simulator breaks
the protocol, or :class:`CheckSkipped` when it does not apply. The helpers here only look at
decoded values; they never talk to a simulator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from covrl.protocol.reference_world import Scenario


@dataclass
class CheckResult:
    """The outcome of one conformance check.

    :param name: the check's name, e.g. ``"error_unknown_op"``
    :param passed: True when the check passed (or was skipped)
    :param reason: what was verified, or what went wrong
    :param skipped: True when the check did not apply (capability not listed, ...)
    """

    name: str
    passed: bool
    reason: str
    skipped: bool = False

    @property
    def status(self) -> str:
        """``"PASS"``, ``"FAIL"`` or ``"SKIP"``."""
        if self.skipped:
            return "SKIP"
        return "PASS" if self.passed else "FAIL"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict ``{"name", "status", "passed", "skipped", "reason"}``."""
        return {"name": self.name, "status": self.status, "passed": self.passed,
                "skipped": self.skipped, "reason": self.reason}


class CheckFailed(Exception):
    """Raised inside a check when the simulator does something the protocol forbids."""


class CheckSkipped(Exception):
    """Raised inside a check when it does not apply to this simulator."""


def expect(condition: Any, reason: str) -> None:
    """Fail the current check with ``reason`` unless ``condition`` holds.

    :param condition: what must be true
    :param reason: the failure message
    :raises CheckFailed: when ``condition`` is false
    """
    if not condition:
        raise CheckFailed(reason)


def field(mapping: Any, key: str, what: str) -> Any:
    """Return ``mapping[key]``, failing the check when ``mapping`` is not a map or lacks ``key``.

    :param mapping: a decoded map
    :param key: the field name
    :param what: the map's name for the message, e.g. ``"step reply"``
    :return: the value
    :raises CheckFailed: when the field is missing
    """
    expect(isinstance(mapping, dict), f"{what} is not a map (got {type(mapping).__name__})")
    expect(key in mapping, f"{what} has no {key!r} field (fields: {sorted(mapping)})")
    return mapping[key]


def expect_array(value: Any, what: str, shape: Sequence[int], dtype: str) -> np.ndarray:
    """Check that ``value`` is an Array of the given shape and dtype.

    :param value: the decoded value
    :param what: its name for the message, e.g. ``"step reply reward"``
    :param shape: the expected shape
    :param dtype: the expected NumPy type string, e.g. ``"<f4"``
    :return: the array
    :raises CheckFailed: when it is not an Array, or the shape or dtype differ
    """
    expect(isinstance(value, np.ndarray), f"{what} is not an Array (got {type(value).__name__})")
    expect(value.dtype.str == dtype, f"{what} has dtype {value.dtype.str}, expected {dtype}")
    expect(list(value.shape) == list(shape), f"{what} has shape {list(value.shape)}, expected {list(shape)}")
    return value


def check_space(space: Any, what: str) -> dict[str, Any]:
    """Check that ``space`` is a well-formed Space map (section 3).

    :param space: the decoded Space
    :param what: its name for the message
    :return: the space
    :raises CheckFailed: naming the first problem
    """
    kind = field(space, "type", what)
    if kind == "discrete":
        n = field(space, "n", what)
        expect(type(n) is int and n >= 1, f"{what} n must be an int >= 1, got {n!r}")
        expect(space.get("start", 0) == 0 and type(space.get("start", 0)) is int,
               f"{what} start must be 0, got {space.get('start')!r}")
        return space
    expect(kind == "box", f"{what} type must be 'box' or 'discrete', got {kind!r}")
    shape, dtype = field(space, "shape", what), field(space, "dtype", what)
    expect(isinstance(shape, list) and all(type(d) is int and d >= 0 for d in shape),
           f"{what} shape must be a list of non-negative ints, got {shape!r}")
    expect(isinstance(dtype, str), f"{what} dtype must be a str, got {dtype!r}")
    low = expect_array(field(space, "low", what), f"{what} low", shape, dtype)
    high = expect_array(field(space, "high", what), f"{what} high", shape, dtype)
    expect(not np.any(low > high), f"{what} has low > high somewhere")
    return space


def expect_in_space(value: Any, space: dict[str, Any], k: int, what: str) -> np.ndarray:
    """Check that ``value`` is a batch of ``k`` elements of ``space`` (shape ``(k, *shape)``).

    :param value: the decoded batch
    :param space: a Space map checked by :func:`check_space`
    :param k: the batch size
    :param what: its name for the message
    :return: the batch
    :raises CheckFailed: on a wrong shape or dtype, or a value outside the space
    """
    if space["type"] == "discrete":
        expect(isinstance(value, np.ndarray) and value.dtype.kind in "iu" and list(value.shape) == [k],
               f"{what} must be an integer Array of shape [{k}]")
        expect(np.all((value >= 0) & (value < space["n"])), f"{what} has values outside Discrete({space['n']})")
        return value
    array = expect_array(value, what, [k, *space["shape"]], space["dtype"])
    if array.dtype.kind == "f":
        expect(np.all(np.isfinite(array)), f"{what} holds non-finite values")
    outside = ~((array >= space["low"]) & (array <= space["high"]))
    if np.any(outside):
        where = np.argwhere(outside)[0].tolist()
        raise CheckFailed(f"{what} has values outside the space, e.g. {array[tuple(where)]} at {where}")
    return array


def check_scenario(value: Any, width: int, height: int, what: str) -> Scenario:
    """Check a Scenario map against the session's grid.

    :param value: the decoded Scenario
    :param width: the session's grid width
    :param height: the session's grid height
    :param what: its name for the message
    :return: the parsed scenario
    :raises CheckFailed: when it is malformed or of another size
    """
    try:
        scenario = Scenario.from_map(value)
    except ValueError as exc:
        raise CheckFailed(f"{what}: {exc}") from None
    expect((scenario.width, scenario.height) == (width, height),
           f"{what} is {scenario.width}x{scenario.height}, the session grid is {width}x{height}")
    return scenario
