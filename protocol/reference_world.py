"""A small reference model of the coverage world of PROTOCOL.md section 7.

The conformance suite (:mod:`covrl.protocol.conformance`) uses it to predict, from a Scenario and a
sequence of actions, what any simulator must answer with the ``paper`` observation and reward:
positions, coverage, collisions, rewards, episode ends. It is written from the spec alone and
is deliberately plain Python (no physics), so that it is easy to check against the text.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# Actions (section 7): 0 east (x+1), 1 west (x-1), 2 north (y+1), 3 south (y-1), as (dx, dy).
MOVES: tuple[tuple[int, int], ...] = ((1, 0), (-1, 0), (0, 1), (0, -1))
# The 8 rays, 45 degrees apart, counter-clockwise from east: E, NE, N, NW, W, SW, S, SE.
RAYS: tuple[tuple[int, int], ...] = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))
# Length of the ``paper`` observation.
PAPER_OBS_SIZE = 11


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class Scenario:
    """A grid layout (the Scenario map of PROTOCOL.md section 3).

    :param width: grid width in cells
    :param height: grid height in cells
    :param start: the robot's start cell ``(x, y)``
    :param obstacles: the obstacle cells
    """

    width: int
    height: int
    start: tuple[int, int]
    obstacles: frozenset[tuple[int, int]]

    @classmethod
    def from_map(cls, value: Any) -> Scenario:
        """Parse and validate a decoded Scenario map.

        :param value: ``{"width", "height", "start": [x, y], "obstacles": [[x, y], ...]}``
        :return: the scenario
        :raises ValueError: saying what is malformed (outside the grid, repeated obstacle,
            start on an obstacle, wrong types)
        """
        if not isinstance(value, dict):
            raise ValueError(f"a Scenario must be a map, got {type(value).__name__}")
        width, height = value.get("width"), value.get("height")
        if not (_is_int(width) and _is_int(height) and width >= 1 and height >= 1):
            raise ValueError(f"Scenario width/height must be positive ints, got {width!r}x{height!r}")

        def cell(item: Any, what: str) -> tuple[int, int]:
            if not (isinstance(item, (list, tuple)) and len(item) == 2 and all(_is_int(v) for v in item)):
                raise ValueError(f"Scenario {what} must be [x, y] ints, got {item!r}")
            if not (0 <= item[0] < width and 0 <= item[1] < height):
                raise ValueError(f"Scenario {what} {list(item)} lies outside the {width}x{height} grid")
            return int(item[0]), int(item[1])

        start = cell(value.get("start"), "start")
        items = value.get("obstacles")
        if not isinstance(items, list):
            raise ValueError(f"Scenario obstacles must be a list, got {type(items).__name__}")
        obstacles = [cell(item, "obstacle") for item in items]
        if len(set(obstacles)) != len(obstacles):
            raise ValueError("Scenario repeats an obstacle")
        if start in obstacles:
            raise ValueError(f"Scenario start {list(start)} is on an obstacle")
        return cls(width, height, start, frozenset(obstacles))

    def to_map(self) -> dict[str, Any]:
        """The Scenario map of this layout (obstacles sorted).

        :return: ``{"width", "height", "start", "obstacles"}``
        """
        return {
            "width": self.width,
            "height": self.height,
            "start": list(self.start),
            "obstacles": [list(c) for c in sorted(self.obstacles)],
        }

    def inside(self, x: int, y: int) -> bool:
        """Whether ``(x, y)`` lies on the grid."""
        return 0 <= x < self.width and 0 <= y < self.height

    def free(self, x: int, y: int) -> bool:
        """Whether ``(x, y)`` lies on the grid and holds no obstacle."""
        return self.inside(x, y) and (x, y) not in self.obstacles


def window(x: int, y: int) -> list[tuple[int, int]]:
    """The 3x3 window of cells centred on ``(x, y)`` (cells may lie off the grid)."""
    return [(x + dx, y + dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


def coverable_cells(scenario: Scenario) -> set[tuple[int, int]]:
    """Free cells whose 3x3 window holds a cell reachable from the start with the 4 moves.

    :param scenario: the layout
    :return: the coverable cells
    """
    reachable = {scenario.start}
    frontier = [scenario.start]
    while frontier:
        x, y = frontier.pop()
        for dx, dy in MOVES:
            nxt = (x + dx, y + dy)
            if scenario.free(*nxt) and nxt not in reachable:
                reachable.add(nxt)
                frontier.append(nxt)
    return {c for r in reachable for c in window(*r) if scenario.free(*c)}


@dataclass
class StepOutcome:
    """What one step of one environment must produce.

    :param reward: the ``paper`` reward
    :param terminated: collision or completed coverage
    :param truncated: ``max_steps`` reached without terminating
    :param collided: the move hit an obstacle
    :param success: the coverage is complete
    """

    reward: float
    terminated: bool
    truncated: bool
    collided: bool
    success: bool


class ReferenceEnv:
    """One environment following section 7, with the ``paper`` observation and reward.

    :param scenario: the episode's layout
    :param max_steps: the episode cap (truncation)
    :param initial_coverage: ``"start"`` or ``"window"``
    """

    def __init__(self, scenario: Scenario, max_steps: int, initial_coverage: str = "start") -> None:
        self.scenario = scenario
        self.max_steps = max_steps
        self.position = scenario.start
        self.coverable = len(coverable_cells(scenario))
        first = [scenario.start] if initial_coverage == "start" else window(*scenario.start)
        self.covered = {c for c in first if scenario.free(*c)}
        self.collided = False
        self.length = 0
        self.episode_return = 0.0

    def step(self, action: int) -> StepOutcome:
        """Apply one action (0 east, 1 west, 2 north, 3 south).

        :param action: the action
        :return: the outcome of the step
        """
        dx, dy = MOVES[action]
        target = (self.position[0] + dx, self.position[1] + dy)
        self.collided = target in self.scenario.obstacles
        if self.scenario.free(*target):
            self.position = target
        before = len(self.covered)
        if not self.collided:
            self.covered.update(c for c in window(*self.position) if self.scenario.free(*c))
        success = not self.collided and len(self.covered) == self.coverable
        reward = (-0.1 + 0.1 * (len(self.covered) - before) + (-10.0 if self.collided else 0.01)
                  + (10.0 if success else 0.0))
        self.length += 1
        self.episode_return += reward
        terminated = self.collided or success
        truncated = not terminated and self.length >= self.max_steps
        return StepOutcome(reward, terminated, truncated, self.collided, success)

    def action_mask(self) -> np.ndarray:
        """The ``action_mask`` of the current state: move ``a`` is false when its ray sees an obstacle.

        :return: bool array of shape ``(4,)`` in action order (east, west, north, south)
        """
        x, y = self.position
        return np.array([(x + dx, y + dy) not in self.scenario.obstacles for dx, dy in MOVES], dtype=bool)

    def observation(self) -> np.ndarray:
        """The ``paper`` observation of the current state.

        :return: float32 array ``[x/(w-1), y/(h-1), z_E .. z_SE, covered/(w*h)]``
        """
        s, (x, y) = self.scenario, self.position
        rays = [1.0 if (x + dx, y + dy) in s.obstacles else 0.0 for dx, dy in RAYS]
        return np.array([x / (s.width - 1), y / (s.height - 1), *rays, len(self.covered) / (s.width * s.height)],
                        dtype=np.float32)
