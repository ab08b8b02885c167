"""The robot's own map, built only from where it has been and what its rays read.

No prior map: the robot knows the grid size (a task parameter), its position (``info``) and
its eight ray readings (the ``paper`` observation). Each ray reports whether the neighbouring
cell holds an obstacle, so every cell of the 3x3 window around a visited cell is known, and the
robot can always tell which of its moves are safe.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from covrl.rules.bitgrid import BitGrid
from covrl.rules.rays import RAY_DIRECTIONS


class RobotMap:
    """Free cells, obstacles and covered cells as the robot knows them (bit masks of a :class:`BitGrid`).

    The robot reckons coverage with the world's rule: at the start only its start cell is
    covered (``initial_coverage="window"``: the start's 3x3 window), and after every step that
    did not collide its cell and the eight around it are.

    :param grid: the grid geometry.
    :param start: the start cell ``(x, y)``.
    :param rays: the eight ray readings at the start (E, NE, N, NW, W, SW, S, SE; 1 = obstacle).
    :param initial_coverage: ``"start"`` (the paper) or ``"window"``, as in the session settings.
    """

    def __init__(
        self, grid: BitGrid, start: Sequence[int], rays: Sequence[float], initial_coverage: str = "start"
    ) -> None:
        self.grid = grid
        self.obstacles = 0
        self.free = 0
        self.position = grid.cell(int(start[0]), int(start[1]))
        self._sense(rays)
        if initial_coverage == "window":
            self.covered = grid.window[self.position] & ~self.obstacles
        else:
            self.covered = 1 << self.position

    @classmethod
    def from_memory(cls, grid: BitGrid, position: Sequence[int], covered: np.ndarray, obstacles: np.ndarray) -> "RobotMap":
        """The map of a robot at ``position`` that remembers ``covered`` cells and seen ``obstacles``.

        This is all an ``egocentric`` observation holds (see
        :func:`covrl.rules.observation.egocentric_memory`); the planners need nothing more, since
        they treat every cell not known to hold an obstacle as free.

        :param grid: the grid geometry.
        :param position: the robot's cell ``(x, y)``.
        :param covered: boolean grid ``(height, width)``, indexed ``[y, x]``.
        :param obstacles: boolean grid ``(height, width)``, indexed ``[y, x]``.
        """
        return cls.from_masks(grid, grid.cell(int(position[0]), int(position[1])), grid.mask_of(covered), grid.mask_of(obstacles))

    @classmethod
    def from_masks(cls, grid: BitGrid, position: int, covered: int, obstacles: int) -> "RobotMap":
        """:meth:`from_memory` with the robot's cell as a bit index and the cell sets as bit masks of ``grid``."""
        robot = cls.__new__(cls)
        robot.grid = grid
        robot.position = position
        robot.covered = covered
        robot.obstacles = obstacles
        robot.free = covered | 1 << position
        return robot

    def moved(self, position: Sequence[int], rays: Sequence[float]) -> None:
        """Record a step that did not collide: the robot is now at ``position`` and read ``rays``.

        :param position: the robot's cell ``(x, y)`` after the step (unchanged after a move off the grid).
        :param rays: the eight ray readings there.
        """
        self.position = self.grid.cell(int(position[0]), int(position[1]))
        self._sense(rays)
        self.covered |= self.grid.window[self.position] & ~self.obstacles

    def _sense(self, rays: Sequence[float]) -> None:
        grid = self.grid
        x, y = grid.xy(self.position)
        self.free |= 1 << self.position
        for reading, (dx, dy) in zip(rays, RAY_DIRECTIONS):
            nx, ny = x + dx, y + dy
            if 0 <= nx < grid.width and 0 <= ny < grid.height:  # rays read 0 past the edge: no cell there
                bit = 1 << grid.cell(nx, ny)
                if reading >= 0.5:
                    self.obstacles |= bit
                else:
                    self.free |= bit

    @property
    def passable(self) -> int:
        """Cells not known to hold an obstacle (unknown cells are assumed free when planning)."""
        return self.grid.full & ~self.obstacles

    @property
    def uncovered(self) -> int:
        """Cells that may still need covering: not covered and not known obstacles."""
        return self.grid.full & ~self.covered & ~self.obstacles

    def safe_moves(self) -> list[int]:
        """Actions that cannot collide: moves onto a known free cell, and moves off the grid (which stay put)."""
        neighbours = self.grid.neighbour[self.position]
        return [a for a, cell in enumerate(neighbours) if cell is None or not (self.obstacles >> cell) & 1]

