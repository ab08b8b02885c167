"""The physical world of one environment, in pymunk.

The robot is a kinematic circle and each obstacle a static circle (a robot-sized cylinder seen
from above), both snapped to cell centres
(cell ``(x, y)`` has its centre at ``(x + 0.5, y + 0.5)``). The robot senses with eight rays
(pymunk segment queries) from its centre, in the directions of :mod:`rules.rays`, each
reaching the centre of the adjacent cell; a move is blocked when the robot's body, swept from
its cell centre to the next one, touches an obstacle (a pymunk segment query with the robot's
radius).
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import pymunk

from rules.rays import RAY_DIRECTIONS

# Obstacles are discs a little smaller than a cell. A disc, unlike a box, meets a diagonal ray
# squarely (a box would be touched exactly at its corner, where a ray query is ill-conditioned),
# and diagonal rays pass 0.71 cells from the orthogonal neighbours' centres, well clear of them.
OBSTACLE_RADIUS = 0.4
ROBOT_RADIUS = 0.3

_ROBOT = 0b01
_OBSTACLE = 0b10
_SEE_OBSTACLES = pymunk.ShapeFilter(mask=_OBSTACLE)


class CellPhysics:
    """One environment's pymunk space: a robot body and obstacle bodies on a grid.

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
        self._obstacles: list[tuple[pymunk.Body, pymunk.Shape]] = []

    @staticmethod
    def centre(x: int, y: int) -> tuple[float, float]:
        """World coordinates of the centre of cell ``(x, y)``."""
        return (x + 0.5, y + 0.5)

    def load(self, obstacles: Iterable[tuple[int, int]], start: tuple[int, int]) -> None:
        """Replace the obstacles with static discs on ``obstacles`` and put the robot on ``start``."""
        for body, shape in self._obstacles:
            self.space.remove(body, shape)
        self._obstacles = []
        for x, y in obstacles:
            body = pymunk.Body(body_type=pymunk.Body.STATIC)
            body.position = self.centre(x, y)
            shape = pymunk.Circle(body, OBSTACLE_RADIUS)
            shape.filter = pymunk.ShapeFilter(categories=_OBSTACLE)
            self.space.add(body, shape)
            self._obstacles.append((body, shape))
        self.place_robot(*start)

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
