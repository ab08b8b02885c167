#!/usr/bin/env python3
"""A complete covrl simulator in one file, written from ``protocol/PROTOCOL.md`` alone.

It imports nothing from the covrl project: only Zenoh, msgpack, NumPy and the standard
library. It exists to show that the protocol page is enough to build a simulator that
covrl's trainers can use, and it passes ``covrl conformance``. Read it top to bottom:

1. wire format: MessagePack payloads and the Array map (PROTOCOL.md sections 1, 3 and 5)
2. the coverage world: layouts, sensing, coverage, the ``paper`` observation and reward (section 7)
3. sessions: settings, ``reset`` and ``step`` with autoreset (sections 4.2 to 4.4)
4. the server: the Zenoh queryable, liveliness tokens, the operations (sections 2, 4 and 8)

The rules are plain Python on a grid (no physics engine). The optional stream of section 6
and the ``action_mask`` infos are left out, so those capabilities are not announced.

Run it, then check it::

    python examples/minimal_sim/minimal_sim.py --listen tcp/127.0.0.1:7448
    covrl conformance --connect tcp/127.0.0.1:7448
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import secrets
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import msgpack
import numpy as np
import zenoh

PROTOCOL_VERSION = "1.3.0"
SIMULATOR_NAME = "minimal_sim"
SIMULATOR_VERSION = "1.3.0"
# The optional features of section 4.1 this simulator implements.
CAPABILITIES = ["autoreset", "scenarios", "seeding"]
OBSERVATION_PRESETS = ["paper"]
REWARD_PRESETS = ["paper"]

# Actions of section 7: 0 east, 1 west, 2 north, 3 south, as (dx, dy).
MOVES = [(1, 0), (-1, 0), (0, 1), (0, -1)]
# The 8 rays, counter-clockwise from east: E, NE, N, NW, W, SW, S, SE.
RAYS = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)]

ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
MAX_NESTING = 32  # section 1: a payload nested deeper is bad_request
CLOSED_MEMORY_SECONDS = 3600.0  # section 4.5: remember closed session ids for an hour
LOAD_WINDOW_SECONDS = 10.0  # status reports steps_per_second over this window


def is_int(value: Any) -> bool:
    """Whether ``value`` is a MessagePack integer (Python's bool is an int: exclude it)."""
    return isinstance(value, int) and not isinstance(value, bool)


# ---------------------------------------------------------------------------------------------
# 1. Wire format
# ---------------------------------------------------------------------------------------------


class ProtocolError(Exception):
    """A request that fails: becomes the Error map ``{"code", "message"}`` of section 5.

    :param code: one of the error codes of PROTOCOL.md section 5
    :param message: what went wrong and what to do, for people
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


# The Array dtypes of section 3 (NumPy type strings with explicit byte order).
ARRAY_DTYPES = {"|b1", "|u1", "|i1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f4", "<f8"}
ARRAY_KEYS = {"dtype", "shape", "data"}


def array_to_wire(array: np.ndarray) -> dict:
    """Encode a NumPy array as the Array map ``{"dtype", "shape", "data"}`` of section 3."""
    array = np.ascontiguousarray(array)
    if array.dtype.byteorder == ">":  # the wire is little-endian
        array = array.astype(array.dtype.newbyteorder("<"))
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def array_from_wire(value: dict) -> np.ndarray:
    """Decode an Array map, rejecting a bad dtype, shape or data length with ``bad_request``."""
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype not in ARRAY_DTYPES:
        raise ProtocolError("bad_request", f"Array dtype {dtype!r} is not one of {sorted(ARRAY_DTYPES)}")
    if not isinstance(shape, list) or not all(is_int(n) and n >= 0 for n in shape):
        raise ProtocolError("bad_request", f"Array shape must be a list of ints >= 0, got {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError("bad_request", "Array data must be MessagePack bin")
    expected = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if len(data) != expected:
        raise ProtocolError(
            "bad_request", f"Array data is {len(data)} bytes, shape {shape} of {dtype} needs {expected}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def from_wire(value: Any) -> Any:
    """Turn every Array map inside a decoded MessagePack value into a NumPy array."""
    if isinstance(value, dict):
        if set(value) == ARRAY_KEYS:
            return array_from_wire(value)
        return {key: from_wire(item) for key, item in value.items()}
    if isinstance(value, list):
        return [from_wire(item) for item in value]
    return value


def to_wire(value: Any) -> Any:
    """Turn every NumPy array or scalar inside a reply into MessagePack-ready values."""
    if isinstance(value, np.ndarray):
        return array_to_wire(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {key: to_wire(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_wire(item) for item in value]
    return value


def encode(value: Any) -> bytes:
    """Encode a reply as one MessagePack value (``bin`` for bytes, ``str`` for text)."""
    return msgpack.packb(to_wire(value), use_bin_type=True)


def decode_request(payload: bytes, max_request_bytes: int) -> dict:
    """Decode a request payload: ``too_large``, then ``bad_request`` unless it is a map."""
    if len(payload) > max_request_bytes:
        raise ProtocolError(
            "too_large", f"request is {len(payload)} bytes, this simulator accepts at most {max_request_bytes}"
        )
    try:
        request = msgpack.unpackb(payload, raw=False)
    except Exception as exc:  # msgpack raises several exception types on bad input
        raise ProtocolError(
            "bad_request", f"payload is not one MessagePack value ({type(exc).__name__}); send a map"
        ) from None
    if not isinstance(request, dict):
        raise ProtocolError("bad_request", f"request must be a MessagePack map, got {type(request).__name__}")
    check_nesting(request)
    return from_wire(request)


def check_nesting(request: dict) -> None:
    """Section 1: refuse a payload nested more than 32 levels deep with ``bad_request``.

    The request map is level 1, each map or array inside another adds one, an Array map counts
    as one level. The walk keeps its own stack: a deep payload must not exhaust Python's.
    """
    pending = [(request, 1)]
    while pending:
        value, depth = pending.pop()
        if depth > MAX_NESTING:
            raise ProtocolError("bad_request", f"request is nested more than {MAX_NESTING} levels deep; send a flatter one")
        if isinstance(value, dict) and set(value) != ARRAY_KEYS:
            children = value.values()
        elif isinstance(value, list):
            children = value
        else:
            continue
        pending.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))


def require(request: dict, key: str, kind: type | tuple[type, ...]) -> Any:
    """Return ``request[key]``, raising ``bad_request`` when it is missing or of the wrong type."""
    if key not in request:
        raise ProtocolError("bad_request", f"request is missing the field {key!r}")
    value = request[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ProtocolError("bad_request", f"field {key!r} has the wrong type {type(value).__name__}")
    return value


def require_id(request: dict, key: str) -> str:
    """Return the id in ``request[key]``; ids are 1 to 64 characters of ``[A-Za-z0-9_.-]``."""
    value = require(request, key, str)
    if not ID_PATTERN.match(value):
        raise ProtocolError("bad_request", f"{key} {value!r} is not an id (1 to 64 of [A-Za-z0-9_.-])")
    return value


# ---------------------------------------------------------------------------------------------
# 2. The coverage world (section 7)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Layout:
    """One grid layout: the Scenario map of section 3 as a Python object."""

    width: int
    height: int
    start: tuple[int, int]
    obstacles: frozenset[tuple[int, int]]

    def to_scenario(self) -> dict:
        """The Scenario map ``{"width", "height", "start", "obstacles"}`` (obstacles sorted)."""
        return {
            "width": self.width,
            "height": self.height,
            "start": list(self.start),
            "obstacles": [list(cell) for cell in sorted(self.obstacles)],
        }

    def inside(self, x: int, y: int) -> bool:
        """Whether cell ``(x, y)`` lies on the grid."""
        return 0 <= x < self.width and 0 <= y < self.height

    def free(self, x: int, y: int) -> bool:
        """Whether cell ``(x, y)`` lies on the grid and holds no obstacle."""
        return self.inside(x, y) and (x, y) not in self.obstacles


def window(x: int, y: int) -> list[tuple[int, int]]:
    """The 3x3 window of cells centred on ``(x, y)`` (some may lie off the grid)."""
    return [(x + dx, y + dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


def coverable_cells(layout: Layout) -> set[tuple[int, int]]:
    """Free cells whose 3x3 window holds a cell reachable from the start with the 4 moves."""
    reachable = {layout.start}
    frontier = [layout.start]
    while frontier:  # flood fill through free cells
        x, y = frontier.pop()
        for dx, dy in MOVES:
            cell = (x + dx, y + dy)
            if layout.free(*cell) and cell not in reachable:
                reachable.add(cell)
                frontier.append(cell)
    return {cell for r in reachable for cell in window(*r) if layout.free(*cell)}


def random_layout(
    rng: np.random.Generator, width: int, height: int, obstacles: int, completable: bool
) -> Layout:
    """Draw a layout with the paper's rule: a uniform start, then obstacles one by one.

    Obstacles are drawn uniformly among the free cells other than the start, never repeating.
    A layout whose start has no free 4-neighbour is redrawn, and with ``completable`` one
    where some free cell is not coverable.
    """
    for _ in range(100_000):
        start_index = int(rng.integers(width * height))
        start = (start_index % width, start_index // width)
        candidates = [(x, y) for y in range(height) for x in range(width) if (x, y) != start]
        picks = rng.choice(len(candidates), size=obstacles, replace=False)
        layout = Layout(width, height, start, frozenset(candidates[int(i)] for i in picks))
        if not any(layout.free(start[0] + dx, start[1] + dy) for dx, dy in MOVES):
            continue
        if completable and len(coverable_cells(layout)) != width * height - obstacles:
            continue
        return layout
    raise ProtocolError(
        "internal", f"no acceptable {width}x{height} layout with {obstacles} obstacles; use fewer obstacles"
    )


def parse_scenario(scenario: Any, width: int, height: int) -> Layout:
    """Check a Scenario map against the session's grid; raise ``invalid_settings`` if malformed."""

    def cell(value: Any, what: str) -> tuple[int, int]:
        ok = isinstance(value, list) and len(value) == 2 and all(is_int(v) for v in value)
        if not ok or not (0 <= value[0] < width and 0 <= value[1] < height):
            raise ProtocolError(
                "invalid_settings", f"scenario {what} {value!r} is not a cell [x, y] of the {width}x{height} grid"
            )
        return (value[0], value[1])

    if not isinstance(scenario, dict):
        raise ProtocolError("invalid_settings", "a scenario must be a map {width, height, start, obstacles}")
    if scenario.get("width") != width or scenario.get("height") != height:
        raise ProtocolError(
            "invalid_settings",
            f"a scenario is {scenario.get('width')}x{scenario.get('height')}, the session grid is "
            f"{width}x{height}; give all scenarios one size and width/height that size (or leave them out)",
        )
    start = cell(scenario.get("start"), "start")
    if not isinstance(scenario.get("obstacles"), list):
        raise ProtocolError("invalid_settings", "scenario obstacles must be a list of [x, y] cells")
    obstacles = [cell(value, "obstacle") for value in scenario["obstacles"]]
    if len(set(obstacles)) != len(obstacles):
        raise ProtocolError("invalid_settings", "a scenario repeats an obstacle cell")
    if start in obstacles:
        raise ProtocolError("invalid_settings", f"scenario start {list(start)} is on an obstacle")
    return Layout(width, height, start, frozenset(obstacles))


class Environment:
    """One coverage environment: a robot on a grid, the ``paper`` observation and reward."""

    def __init__(self, max_steps: int, initial_coverage: str) -> None:
        self.max_steps = max_steps
        self.initial_coverage = initial_coverage
        self.layout: Layout | None = None  # None until the first reset
        self.ended = False

    def reset(self, layout: Layout) -> None:
        """Start an episode: the robot at the start, only the start (or its window) covered."""
        self.layout = layout
        self.position = layout.start
        self.coverable = len(coverable_cells(layout))
        self.covered: set[tuple[int, int]] = set()
        self.cover([layout.start] if self.initial_coverage == "start" else window(*layout.start))
        self.collided = False
        self.length = 0
        self.episode_return = 0.0
        self.ended = False

    def cover(self, cells: list[tuple[int, int]]) -> None:
        """Mark the free cells among ``cells`` covered (obstacle cells never count)."""
        self.covered.update(cell for cell in cells if self.layout.free(*cell))

    def step(self, action: int) -> tuple[float, bool, bool]:
        """Move once; return ``(reward, terminated, truncated)``."""
        layout = self.layout
        dx, dy = MOVES[action]
        target = (self.position[0] + dx, self.position[1] + dy)
        self.collided = target in layout.obstacles
        if layout.free(*target):
            self.position = target  # off the grid or into an obstacle: the robot stays
        before = len(self.covered)
        if not self.collided:
            self.cover(window(*self.position))
        success = not self.collided and len(self.covered) == self.coverable
        # The paper reward (eqs. 22-25).
        reward = -0.1 + 0.1 * (len(self.covered) - before)
        reward += -10.0 if self.collided else 0.01
        reward += 10.0 if success else 0.0
        self.length += 1
        self.episode_return += reward
        terminated = self.collided or success
        truncated = not terminated and self.length >= self.max_steps
        self.ended = terminated or truncated
        return reward, terminated, truncated

    @property
    def success(self) -> bool:
        """Whether every coverable cell is covered without a collision."""
        return not self.collided and len(self.covered) == self.coverable

    def observation(self) -> np.ndarray:
        """The ``paper`` observation: scaled position, the 8 ray readings, the covered fraction."""
        layout, (x, y) = self.layout, self.position
        rays = [1.0 if (x + dx, y + dy) in layout.obstacles else 0.0 for dx, dy in RAYS]
        covered = len(self.covered) / (layout.width * layout.height)
        return np.array([x / (layout.width - 1), y / (layout.height - 1), *rays, covered], dtype=np.float32)


OBSERVATION_SPACE = {
    "type": "box",
    "shape": [11],
    "dtype": "<f4",
    "low": np.zeros(11, dtype=np.float32),
    "high": np.ones(11, dtype=np.float32),
}
ACTION_SPACE = {"type": "discrete", "n": 4, "start": 0}


# ---------------------------------------------------------------------------------------------
# 3. Settings and sessions (sections 4.2 to 4.5)
# ---------------------------------------------------------------------------------------------

DEFAULT_SETTINGS = {
    "width": 9,
    "height": 9,
    "obstacles": 0,
    "scenarios": None,
    "num_envs": 1,
    "seed": None,
    "max_steps": 500,
    "observation": "paper",
    "reward": "paper",
    "autoreset": True,
    "completable": False,
    "initial_coverage": "start",
}


def validate_settings(given: dict, max_envs: int) -> dict:
    """Fill in the defaults and check every setting; raise ``invalid_settings`` when one is wrong."""
    settings = dict(DEFAULT_SETTINGS)
    settings.update({key: value for key, value in given.items() if key in DEFAULT_SETTINGS})
    scenarios = settings["scenarios"]
    if isinstance(scenarios, list) and scenarios and isinstance(scenarios[0], dict):
        # Like covrl's simulator: without width/height, the grid is the scenarios' size.
        for key in ("width", "height"):
            if key not in given:
                settings[key] = scenarios[0].get(key)

    def integer(key: str, low: int, high: int, value: Any = None) -> None:
        value = settings[key] if value is None else value
        if not is_int(value) or not low <= value <= high:
            raise ProtocolError("invalid_settings", f"{key} must be an integer in {low}..{high}, got {value!r}")

    def choice(key: str, options: list[str]) -> None:
        if not isinstance(settings[key], str) or settings[key] not in options:
            raise ProtocolError("invalid_settings", f"{key} must be one of {options}, got {settings[key]!r}")

    integer("width", 2, 64)
    integer("height", 2, 64)
    most = settings["width"] * settings["height"] - 2
    if isinstance(settings["obstacles"], list):  # [low, high]: each layout draws its count (1.1)
        if len(settings["obstacles"]) != 2:
            raise ProtocolError("invalid_settings", f"obstacles must be an integer or [low, high], got {settings['obstacles']!r}")
        low, high = settings["obstacles"]
        integer("obstacles low", 0, most, low)
        integer("obstacles high", low if is_int(low) else 0, most, high)
    else:
        integer("obstacles", 0, most)
    integer("num_envs", 1, max_envs)
    integer("max_steps", 1, 2**31 - 1)
    if settings["seed"] is not None:
        integer("seed", 0, 2**63 - 1)
    for key in ("autoreset", "completable"):
        if not isinstance(settings[key], bool):
            raise ProtocolError("invalid_settings", f"{key} must be true or false, got {settings[key]!r}")
    choice("observation", OBSERVATION_PRESETS)
    choice("reward", REWARD_PRESETS)
    choice("initial_coverage", ["start", "window"])
    if settings["scenarios"] is not None:
        if not isinstance(settings["scenarios"], list) or not settings["scenarios"]:
            raise ProtocolError("invalid_settings", "scenarios must be null or a non-empty list of Scenarios")
        for scenario in settings["scenarios"]:
            parse_scenario(scenario, settings["width"], settings["height"])
    return settings


def check_actions(actions: np.ndarray | list, num_envs: int) -> list[int]:
    """Section 4.4: one integer in 0..3 per environment, as an Array or a flat list.

    The count is checked first (``wrong_action_count``: an Array of another shape, a list of
    lists, or too few or many), then the values (``invalid_action``: anything but an integer in
    0..3, so 1.7, 2.0 and true too).
    """
    if isinstance(actions, np.ndarray):
        if actions.ndim != 1 or len(actions) != num_envs:
            raise ProtocolError(
                "wrong_action_count", f"got actions of shape {list(actions.shape)}, send one per environment ({num_envs})"
            )
        if actions.dtype.kind not in "iu":
            raise ProtocolError("invalid_action", f"actions must be integers, got dtype {actions.dtype.str}")
        values = actions.tolist()
    else:
        if actions and all(isinstance(a, list) for a in actions):
            raise ProtocolError("wrong_action_count", f"actions must be flat, one per environment ({num_envs}); got a list of lists")
        if len(actions) != num_envs:
            raise ProtocolError("wrong_action_count", f"got {len(actions)} actions, send one per environment ({num_envs})")
        values = actions
    bad = [a for a in values if not is_int(a) or not 0 <= a < len(MOVES)]
    if bad:
        raise ProtocolError("invalid_action", f"actions must be integers in 0..3 (Discrete(4)), got {bad[:4]!r:.80}")
    return values


class Session:
    """``num_envs`` environments stepped together, owned by one client."""

    def __init__(self, session_id: str, client: str, settings: dict) -> None:
        self.id = session_id
        self.client = client
        self.settings = settings
        self.num_envs = settings["num_envs"]
        self.envs = [Environment(settings["max_steps"], settings["initial_coverage"])
                     for _ in range(self.num_envs)]
        self.rng = np.random.default_rng(settings["seed"])  # seed None: fresh entropy
        self.scenarios = None
        if settings["scenarios"] is not None:
            self.scenarios = [parse_scenario(s, settings["width"], settings["height"])
                              for s in settings["scenarios"]]
        self.restart_scenarios()
        self.steps = 0  # environment steps, for status
        self.created = time.time()

    def restart_scenarios(self) -> None:
        """Deal the scenario list from the start again: env i takes scenario i at its next reset."""
        self.first_deal = set(range(self.num_envs))  # environments still to take scenario i
        self.next_scenario = self.num_envs  # the later resets take the next ones, wrapping around

    def new_layout(self, i: int) -> Layout:
        """The layout for the next episode of environment ``i`` (section 7)."""
        if self.scenarios is None:
            s = self.settings
            count = s["obstacles"]
            if isinstance(count, list):  # [low, high]: uniformly in low..high
                count = int(self.rng.integers(count[0], count[1] + 1))
            return random_layout(self.rng, s["width"], s["height"], count, s["completable"])
        if i in self.first_deal:  # the first reset of environment i takes scenario i
            self.first_deal.discard(i)
            return self.scenarios[i % len(self.scenarios)]
        layout = self.scenarios[self.next_scenario % len(self.scenarios)]
        self.next_scenario += 1
        return layout

    def reset(self, seed: int | None, index: list[int] | None) -> dict:
        """Reset the environments of ``index`` (all when None); the reply of section 4.3."""
        if seed is not None:  # same seed, same layouts: random ones and the scenario order
            self.rng = np.random.default_rng(seed)
            self.restart_scenarios()
        indices = list(range(self.num_envs)) if index is None else index
        for i in indices:
            self.envs[i].reset(self.new_layout(i))
        envs = [self.envs[i] for i in indices]
        info = self.state_info(envs)
        info["coverable"] = np.array([env.coverable for env in envs], dtype="<i4")
        info["scenario"] = [env.layout.to_scenario() for env in envs]
        return {"obs": self.observations(envs), "info": info, "index": np.array(indices, dtype="<i4")}

    def step(self, actions: np.ndarray | list) -> dict:
        """Step every environment once; the reply of section 4.4. A rejected step changes nothing.

        The checks run in the order of section 4.4: the count, the values, then the episodes.
        """
        actions = check_actions(actions, self.num_envs)
        if any(env.layout is None for env in self.envs):
            raise ProtocolError("needs_reset", "this session was never reset: send reset before step")
        ended = [i for i, env in enumerate(self.envs) if env.ended]
        if ended:  # only possible with autoreset false
            raise ProtocolError("needs_reset", f"environments {ended} ended: reset index={ended} first")

        results = [env.step(a) for env, a in zip(self.envs, actions)]
        self.steps += self.num_envs
        reply = {
            "obs": self.observations(self.envs),
            "reward": np.array([reward for reward, _, _ in results], dtype="<f4"),
            "terminated": np.array([terminated for _, terminated, _ in results], dtype="|b1"),
            "truncated": np.array([truncated for _, _, truncated in results], dtype="|b1"),
            "info": self.state_info(self.envs),
            "final": None,
            "reset": None,
        }
        ended = [i for i, env in enumerate(self.envs) if env.ended]
        if not ended:
            return reply

        # The summary of the episodes that ended, taken before any autoreset.
        envs = [self.envs[i] for i in ended]
        final_info = self.state_info(envs)
        final_info["coverable"] = np.array([env.coverable for env in envs], dtype="<i4")
        final_info["success"] = np.array([env.success for env in envs], dtype="|b1")
        final_info["length"] = np.array([env.length for env in envs], dtype="<i4")
        final_info["return"] = np.array([env.episode_return for env in envs], dtype="<f4")
        reply["final"] = {"index": np.array(ended, dtype="<i4"), "obs": reply["obs"][ended], "info": final_info}

        if self.settings["autoreset"]:  # obs[i] and info[i] become the next episode's first state
            reset = self.reset(None, ended)
            reply["obs"][ended] = reset["obs"]
            for key in ("position", "covered", "collided"):
                reply["info"][key][ended] = reset["info"][key]
            reply["reset"] = {"index": reset["index"], "scenario": reset["info"]["scenario"]}
        return reply

    @staticmethod
    def observations(envs: list[Environment]) -> np.ndarray:
        """Stack the observations of ``envs`` into an array of shape ``(k, 11)``."""
        return np.array([env.observation() for env in envs], dtype="<f4").reshape(len(envs), 11)

    @staticmethod
    def state_info(envs: list[Environment]) -> dict:
        """The ``position``, ``covered`` and ``collided`` info arrays of ``envs``."""
        return {
            "position": np.array([env.position for env in envs], dtype="<i4").reshape(len(envs), 2),
            "covered": np.array([len(env.covered) for env in envs], dtype="<i4"),
            "collided": np.array([env.collided for env in envs], dtype="|b1"),
        }


# ---------------------------------------------------------------------------------------------
# 4. The server (sections 2, 4, 5 and 8)
# ---------------------------------------------------------------------------------------------


class MinimalSimulator:
    """Answers the operations of section 4 on ``covrl/sim/{sim}/rpc/*``.

    :param zsession: an open Zenoh session
    :param sim_id: this simulator's id
    :param max_sessions: sessions held at once before ``limit_reached``
    :param max_envs: environments per session at most
    :param max_request_bytes: longest request payload before ``too_large``
    """

    def __init__(
        self,
        zsession: zenoh.Session,
        sim_id: str,
        max_sessions: int = 64,
        max_envs: int = 1024,
        max_request_bytes: int = 4 * 1024 * 1024,
    ) -> None:
        self.sim_id = sim_id
        self.limits = {
            "max_request_bytes": max_request_bytes,
            "max_sessions": max_sessions,
            "max_envs_per_session": max_envs,
        }
        self.lock = threading.Lock()  # Zenoh calls back from its own threads: one request at a time
        self.sessions: dict[str, Session] = {}
        self.closed: dict[str, str] = {}  # closed session id -> its client
        self.closed_at: dict[str, float] = {}  # closed session id -> when it was closed
        self.greeted: set[str] = set()  # clients that completed hello
        self.recent_steps: collections.deque[tuple[float, int]] = collections.deque()
        self.operations: dict[str, Callable[[dict], dict]] = {
            "hello": self.hello,
            "create": self.create,
            "reset": self.reset,
            "step": self.step,
            "close": self.close,
            "status": self.status,
        }
        # Serve first, then announce: the liveliness token tells clients we are here.
        liveliness = zsession.liveliness()
        self.queryable = zsession.declare_queryable(f"covrl/sim/{sim_id}/rpc/*", self.on_query)
        self.client_watch = liveliness.declare_subscriber("covrl/alive/client/*", self.on_client_token)
        self.token = liveliness.declare_token(f"covrl/alive/sim/{sim_id}")

    # -- plumbing --------------------------------------------------------------------------

    def on_query(self, query: zenoh.Query) -> None:
        """Answer one query with exactly one ok or err reply, whatever it carries."""
        try:
            op = str(query.key_expr).rsplit("/", 1)[-1]
            payload = query.payload.to_bytes() if query.payload is not None else b""
            with self.lock:
                reply = self.dispatch(op, payload)
            query.reply(query.key_expr, encode(reply))
        except ProtocolError as error:
            query.reply_err(encode({"code": error.code, "message": error.message}))
        except Exception as exc:  # a bug here must not stop the simulator
            query.reply_err(encode({"code": "internal", "message": f"{type(exc).__name__}: {exc}"}))

    def dispatch(self, op: str, payload: bytes) -> dict:
        """Find operation ``op``, decode the request and run it."""
        if op not in self.operations:
            raise ProtocolError("unknown_op", f"no operation {op!r}; the operations are {sorted(self.operations)}")
        return self.operations[op](decode_request(payload, self.limits["max_request_bytes"]))

    def on_client_token(self, sample: zenoh.Sample) -> None:
        """A client's liveliness token disappeared: close all of its sessions (section 8)."""
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        client = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            self.greeted.discard(client)
            for session_id in [sid for sid, s in self.sessions.items() if s.client == client]:
                self.forget(session_id)

    def forget(self, session_id: str) -> None:
        """Drop a session and remember its id as closed (for an hour)."""
        now = time.time()
        self.closed[session_id] = self.sessions.pop(session_id).client
        self.closed_at[session_id] = now
        for old in [sid for sid, t in self.closed_at.items() if now - t > CLOSED_MEMORY_SECONDS]:
            del self.closed[old], self.closed_at[old]

    def session_of(self, request: dict) -> Session:
        """The session the request names, if it exists and belongs to the requesting client."""
        client = require_id(request, "client")
        session_id = require(request, "session", str)
        if self.closed.get(session_id) == client:  # another client learns nothing: unknown_session
            raise ProtocolError("closed_session", f"session {session_id[:8]}... was closed; create a new one")
        session = self.sessions.get(session_id)
        if session is None or session.client != client:
            raise ProtocolError(
                "unknown_session", f"no session {session_id[:8]}... for client {client!r}; create one first"
            )
        return session

    # -- operations --------------------------------------------------------------------------

    def describe(self) -> dict:
        """The ``simulator`` map of ``hello`` and ``status``."""
        return {"id": self.sim_id, "name": SIMULATOR_NAME, "version": SIMULATOR_VERSION}

    def hello(self, request: dict) -> dict:
        """Section 4.1: check the MAJOR version and remember the client."""
        version = require(request, "protocol", str)
        client = require_id(request, "client")
        if not re.match(r"^\d+\.\d+\.\d+$", version):
            raise ProtocolError("bad_request", f"protocol must be MAJOR.MINOR.PATCH, got {version!r}")
        if version.split(".")[0] != PROTOCOL_VERSION.split(".")[0]:
            raise ProtocolError(
                "version_mismatch",
                f"client speaks protocol {version}, simulator speaks {PROTOCOL_VERSION}; "
                "use a client and a simulator of the same MAJOR version",
            )
        self.greeted.add(client)
        return {
            "protocol": PROTOCOL_VERSION,
            "simulator": self.describe(),
            "capabilities": CAPABILITIES,
            "limits": self.limits,
            "presets": {"observation": OBSERVATION_PRESETS, "reward": REWARD_PRESETS},
        }

    def create(self, request: dict) -> dict:
        """Section 4.2: open a session bound to the client."""
        client = require_id(request, "client")
        if client not in self.greeted:
            raise ProtocolError("no_handshake", f"client {client!r} has not sent hello; send hello before create")
        given = request.get("settings")  # left out or null: the defaults
        if given is not None and not isinstance(given, dict):
            raise ProtocolError("bad_request", f"field 'settings' must be a map, got {type(given).__name__}")
        settings = validate_settings(given or {}, self.limits["max_envs_per_session"])
        if len(self.sessions) >= self.limits["max_sessions"]:
            raise ProtocolError(
                "limit_reached", f"this simulator holds {len(self.sessions)} sessions already; close one first"
            )
        session = Session(secrets.token_hex(16), client, settings)  # 128 random bits
        self.sessions[session.id] = session
        return {
            "session": session.id,
            "num_envs": session.num_envs,
            "observation_space": OBSERVATION_SPACE,
            "action_space": ACTION_SPACE,
            "settings": settings,
        }

    def reset(self, request: dict) -> dict:
        """Section 4.3: reset some or all environments, optionally re-seeding."""
        session = self.session_of(request)
        seed = request.get("seed")
        if seed is not None and not (is_int(seed) and 0 <= seed < 2**63):
            raise ProtocolError("bad_request", f"seed must be null or an integer in 0..2**63-1, got {seed!r}")
        index = request.get("index")
        if isinstance(index, np.ndarray) and index.dtype.kind in "iu" and index.ndim == 1:
            index = index.tolist()  # an integer Array is as good as a list
        if index is not None:
            if not isinstance(index, list) or not all(is_int(i) for i in index):
                raise ProtocolError("bad_request", "index must be null or a list of environment numbers")
            if any(not 0 <= i < session.num_envs for i in index) or len(set(index)) != len(index):
                raise ProtocolError(
                    "bad_request", f"index must list distinct environments of 0..{session.num_envs - 1}"
                )
        return session.reset(seed, index)

    def step(self, request: dict) -> dict:
        """Section 4.4: step every environment of the session once."""
        session = self.session_of(request)
        reply = session.step(require(request, "actions", (np.ndarray, list)))
        now = time.time()
        self.recent_steps.append((now, session.num_envs))
        while now - self.recent_steps[0][0] > LOAD_WINDOW_SECONDS:
            self.recent_steps.popleft()
        return reply

    def close(self, request: dict) -> dict:
        """Section 4.5: close a session; later requests naming it get ``closed_session``."""
        session = self.session_of(request)
        self.forget(session.id)
        return {"closed": session.id}

    def status(self, request: dict) -> dict:
        """Section 4.6: what this simulator holds; session ids shortened to 8 characters."""
        now = time.time()
        recent = sum(n for t, n in self.recent_steps if now - t <= LOAD_WINDOW_SECONDS)
        sessions = list(self.sessions.values())
        return {
            "simulator": self.describe(),
            "protocol": PROTOCOL_VERSION,
            "sessions": [
                {"session": s.id[:8], "client": s.client, "num_envs": s.num_envs, "steps": s.steps,
                 "created": s.created}
                for s in sessions
            ],
            "load": {
                "sessions": len(sessions),
                "envs": sum(s.num_envs for s in sessions),
                "steps_per_second": recent / LOAD_WINDOW_SECONDS,
            },
        }


def zenoh_config(listen: list[str], connect: list[str]) -> zenoh.Config:
    """A peer-mode Zenoh configuration; with explicit endpoints, multicast scouting is off."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(connect))
    if listen or connect:
        config.insert_json5("scouting/multicast/enabled", "false")
    return config


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, serve until SIGINT or SIGTERM, and return the exit code."""
    parser = argparse.ArgumentParser(description="A minimal covrl simulator written from PROTOCOL.md alone.")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, a router or a peer (repeatable)")
    parser.add_argument("--id", default=f"sim-{secrets.token_hex(4)}",
                        help="simulator id (default: sim- and 8 random hex digits)")
    parser.add_argument("--max-sessions", type=int, default=64)
    parser.add_argument("--max-envs", type=int, default=1024)
    parser.add_argument("--max-request-bytes", type=int, default=4 * 1024 * 1024)
    args = parser.parse_args(argv)
    if not ID_PATTERN.match(args.id):
        parser.error(f"--id {args.id!r} must be 1 to 64 characters of [A-Za-z0-9_.-]")

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    zsession = zenoh.open(zenoh_config(args.listen, args.connect))
    MinimalSimulator(zsession, args.id, args.max_sessions, args.max_envs, args.max_request_bytes)
    # The ready line of covrl's own simulator: the listen endpoints, else the connect ones.
    if args.listen:
        where = ", ".join(args.listen)
    elif args.connect:
        where = "connect " + ", ".join(args.connect)
    else:
        where = "zenoh defaults (multicast scouting)"
    print(f"covrl-sim {args.id} ready on {where}", flush=True)
    while not stop.wait(0.5):
        pass
    zsession.close()  # undeclares the liveliness token: clients see the simulator leave
    return 0


if __name__ == "__main__":
    sys.exit(main())
