"""Layouts of the coverage world: scenarios, the paper's random generator, coverability, files.

A layout (a :class:`Scenario`) is a grid size, a start cell and a set of obstacle cells, in the
coordinates of :mod:`covrl.rules.grid`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from covrl.rules.bitgrid import BitGrid, bit_grid
from covrl.rules.files import read_json_lines, write_atomic
from covrl.rules.grid import MAX_SIZE, MIN_SIZE, MOVES


@dataclass(frozen=True)
class Scenario:
    """One layout: grid size, start cell and obstacle cells.

    :param width: cells along x.
    :param height: cells along y.
    :param start: the robot's start cell ``(x, y)``.
    :param obstacles: obstacle cells ``(x, y)``, no repeats, never the start.
    """

    width: int
    height: int
    start: tuple[int, int]
    obstacles: tuple[tuple[int, int], ...]

    @classmethod
    def from_dict(cls, data: object) -> "Scenario":
        """Build a scenario from its JSON form, checking every rule.

        :param data: ``{"width": int, "height": int, "start": [x, y], "obstacles": [[x, y], ...]}``.
        :raises ValueError: naming what is wrong with the scenario.
        """
        if not isinstance(data, dict):
            raise ValueError(f"a scenario must be a map, got {type(data).__name__}")
        missing = [key for key in ("width", "height", "start") if key not in data]
        if missing:
            raise ValueError(f"scenario is missing {', '.join(missing)}")
        width, height = data["width"], data["height"]
        for name, value in (("width", width), ("height", height)):
            if not _is_int(value) or not MIN_SIZE <= value <= MAX_SIZE:
                raise ValueError(f"scenario {name} must be an integer in {MIN_SIZE}..{MAX_SIZE}, got {value!r}")
        start = _cell(data["start"], width, height, "start")
        cells = data.get("obstacles")
        if cells is None:
            cells = []
        if not isinstance(cells, (list, tuple)):
            raise ValueError(f"scenario obstacles must be a list of [x, y] cells, got {type(cells).__name__}")
        obstacles = tuple(_cell(c, width, height, "obstacle") for c in cells)
        if len(set(obstacles)) != len(obstacles):
            raise ValueError("scenario repeats an obstacle cell")
        if start in obstacles:
            raise ValueError(f"scenario start {list(start)} is an obstacle cell")
        return cls(int(width), int(height), start, obstacles)

    def to_dict(self) -> dict:
        """The JSON form of the scenario (plain lists and ints)."""
        return {
            "width": self.width,
            "height": self.height,
            "start": [self.start[0], self.start[1]],
            "obstacles": [[x, y] for x, y in self.obstacles],
        }

    def obstacle_grid(self) -> np.ndarray:
        """Boolean grid of shape ``(height, width)``, True on obstacle cells, indexed ``[y, x]``."""
        grid = np.zeros((self.height, self.width), dtype=bool)
        for x, y in self.obstacles:
            grid[y, x] = True
        return grid


def _is_int(value: object) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _cell(value: object, width: int, height: int, what: str) -> tuple[int, int]:
    if not isinstance(value, (list, tuple)) or len(value) != 2 or not all(_is_int(v) for v in value):
        raise ValueError(f"scenario {what} must be [x, y] with integers, got {value!r}")
    x, y = int(value[0]), int(value[1])
    if not (0 <= x < width and 0 <= y < height):
        raise ValueError(f"scenario {what} {[x, y]} lies outside the {width}x{height} grid")
    return x, y


def reachable_mask(obstacles: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Cells the robot can reach from ``start`` through free cells with the four moves.

    :param obstacles: boolean grid ``[y, x]``, True on obstacles.
    :param start: start cell ``(x, y)``.
    :return: boolean grid of the same shape.
    """
    grid = bit_grid(obstacles.shape[1], obstacles.shape[0])
    return grid.grid_of(_reachable(grid, grid.mask_of(~obstacles), start))


def coverable_mask(obstacles: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    """Free cells whose 3x3 window holds a cell reachable from ``start``.

    These are the cells that sensing can ever cover; success means covering all of them.
    """
    grid = bit_grid(obstacles.shape[1], obstacles.shape[0])
    free = grid.mask_of(~obstacles)
    return grid.grid_of(grid.dilate8(_reachable(grid, free, start)) & free)


def _reachable(grid: BitGrid, free: int, start: tuple[int, int]) -> int:
    """:func:`reachable_mask` as a bit mask of the ``free`` cells' mask: the start grown one move at
    a time over free cells (a breadth-first search whose every round is a few integer operations)."""
    reached = 1 << grid.cell(*start)
    while True:
        grown = (grid.dilate4(reached) & free) | reached
        if grown == reached:
            return reached
        reached = grown


def is_completable(obstacles: np.ndarray, start: tuple[int, int]) -> bool:
    """True when every free cell of the layout is coverable from ``start``."""
    return bool(np.array_equal(coverable_mask(obstacles, start), ~obstacles))


def has_free_neighbour(obstacles: np.ndarray, start: tuple[int, int]) -> bool:
    """True when ``start`` has at least one free 4-neighbour inside the grid (a valid start)."""
    height, width = obstacles.shape
    x, y = start
    return any(
        0 <= x + dx < width and 0 <= y + dy < height and not obstacles[y + dy, x + dx] for dx, dy in MOVES
    )


def random_layout(
    rng: np.random.Generator,
    width: int = 9,
    height: int = 9,
    obstacles: int = 0,
    completable: bool = False,
    max_tries: int = 100_000,
) -> Scenario:
    """Draw a layout with the paper's rule.

    The start cell is drawn uniformly, then ``obstacles`` cells uniformly among the others
    without repeats (the same law as drawing one by one and redrawing repeats). A layout whose
    start has no free neighbour is redrawn, and so, with ``completable``, is one where some free
    cell can never be covered.

    :param rng: the random generator (the only source of randomness).
    :param completable: redraw until every free cell is coverable.
    :raises ValueError: when no valid layout was found in ``max_tries`` draws.
    """
    cells = width * height
    if not 0 <= obstacles <= cells - 2:
        raise ValueError(f"obstacles must be in 0..{cells - 2} for a {width}x{height} grid, got {obstacles}")
    for _ in range(max_tries):
        start_index = int(rng.integers(cells))
        others = rng.choice(cells - 1, size=obstacles, replace=False)
        others = others + (others >= start_index)  # skip the start cell
        grid = np.zeros(cells, dtype=bool)
        grid[others] = True
        grid = grid.reshape(height, width)
        start = (start_index % width, start_index // width)
        if not has_free_neighbour(grid, start):
            continue
        if completable and not is_completable(grid, start):
            continue
        ys, xs = np.nonzero(grid)
        return Scenario(width, height, start, tuple((int(x), int(y)) for x, y in zip(xs, ys)))
    raise ValueError(
        f"no valid {width}x{height} layout with {obstacles} obstacles in {max_tries} draws; use fewer obstacles"
    )


def read_scenarios(path: str | os.PathLike) -> list[Scenario]:
    """Read a JSON Lines scenario file (one scenario map per line; blank lines are skipped).

    :raises ValueError: naming the file and line of the first bad scenario.
    """
    scenarios = read_json_lines(path, Scenario.from_dict)
    if not scenarios:
        raise ValueError(f"{path} holds no scenario")
    return scenarios


def write_scenarios(path: str | os.PathLike, scenarios: Iterable[Scenario]) -> None:
    """Write scenarios as JSON Lines, atomically (a temporary file renamed over ``path``)."""
    write_atomic(path, "".join(json.dumps(s.to_dict(), separators=(", ", ": ")) + "\n" for s in scenarios))
