"""The physical world of one environment, in pymunk.

The robot is a kinematic circle and each obstacle a static circle (a robot-sized cylinder seen
from above) on the space's static body, both snapped to cell centres
(cell ``(x, y)`` has its centre at ``(x + 0.5, y + 0.5)``). The robot senses with eight rays
(pymunk segment queries) from its centre, in the directions of :mod:`covrl.rules.rays`, each
reaching the centre of the adjacent cell; a move is blocked when the robot's body, swept from
its cell centre to the next one, touches an obstacle (a pymunk segment query with the robot's
radius).

A reset moves the obstacle discs of the previous layout to the new cells (adding any more it
needs) instead of building new ones: building pymunk shapes is most of what a reset of a large
grid costs.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import pymunk

from covrl.rules.rays import RAY_DIRECTIONS

# Obstacles are discs a little smaller than a cell. A disc, unlike a box, meets a diagonal ray
# squarely (a box would be touched exactly at its corner, where a ray query is ill-conditioned),
# and diagonal rays pass 0.71 cells from the orthogonal neighbours' centres, well clear of them.
OBSTACLE_RADIUS = 0.4
ROBOT_RADIUS = 0.3

_ROBOT = 0b01
_OBSTACLE = 0b10
_SEE_OBSTACLES = pymunk.ShapeFilter(mask=_OBSTACLE)
# Where the discs a layout does not need wait: farther off the grid than any ray or move reaches.
_PARKED = (-1000.0, -1000.0)


class CellPhysics:
    """One environment's pymunk space: a robot body and obstacle discs on a grid.

    :param width: cells along x.
    :param height: cells along y.
    """

    def __init__(self, width: int, height: int) -> None:
        self.width = width
        self.height = height
        self.space = pymunk.Space()
        self.robot = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        robot_shape = pymunk.Circle(self.robot, ROBOT_RADIUS)
        robot_shape.filter = pymunk.ShapeFilter(categories=_ROBOT, mask=_OBSTACLE)
        self.space.add(self.robot, robot_shape)
        self._obstacles: list[pymunk.Circle] = []  # discs on the static body, one per obstacle cell

    @staticmethod
    def centre(x: int, y: int) -> tuple[float, float]:
        """World coordinates of the centre of cell ``(x, y)``."""
        return (x + 0.5, y + 0.5)

    def load(self, obstacles: Iterable[tuple[int, int]], start: tuple[int, int]) -> None:
        """Put static discs on ``obstacles`` (and nowhere else on the grid) and the robot on ``start``.

        The discs of earlier layouts are moved, never removed (a pymunk space keeps memory for
        every shape removed from it); those this layout does not need wait far off the grid.
        """
        cells = list(obstacles)
        added = [self._disc(x, y) for x, y in cells[len(self._obstacles) :]]
        if added:
            self.space.add(*added)
            self._obstacles += added
        for shape, (x, y) in zip(self._obstacles, cells):
            shape.unsafe_set_offset(self.centre(x, y))
        for shape in self._obstacles[len(cells) :]:
            shape.unsafe_set_offset(_PARKED)
        self.space.reindex_static()  # the moved discs' bounding boxes
        self.place_robot(*start)

    def _disc(self, x: int, y: int) -> pymunk.Circle:
        shape = pymunk.Circle(self.space.static_body, OBSTACLE_RADIUS, self.centre(x, y))
        shape.filter = pymunk.ShapeFilter(categories=_OBSTACLE)
        return shape

    def place_robot(self, x: int, y: int) -> None:
        """Snap the robot's body to the centre of cell ``(x, y)``."""
        self.robot.position = self.centre(x, y)

    def move_blocked(self, x: int, y: int, dx: int, dy: int) -> bool:
        """True when the robot's body swept from cell ``(x, y)`` towards ``(x+dx, y+dy)`` hits an obstacle."""
        start = self.centre(x, y)
        end = self.centre(x + dx, y + dy)
        return self.space.segment_query_first(start, end, ROBOT_RADIUS, _SEE_OBSTACLES) is not None

    def sense(self) -> np.ndarray:
        """The eight ray readings from the robot's centre: 1 where the ray meets an obstacle.

        A ray ends at the centre of the adjacent cell, so it only sees that cell; past the grid
        edge there is no body and the ray reads 0.
        """
        px, py = self.robot.position
        query = self.space.segment_query_first
        readings = np.zeros(8, dtype=np.int8)
        for k, (dx, dy) in enumerate(RAY_DIRECTIONS):
            if query((px, py), (px + dx, py + dy), 0.0, _SEE_OBSTACLES) is not None:
                readings[k] = 1
        return readings
