"""The robot's eight rays: their directions and the ray that looks along each move.

The robot senses with eight rays from its cell's centre, 45 degrees apart, counter-clockwise
from east; each reaches the centre of the adjacent cell, so it reads 1 exactly when that cell
holds an obstacle (and 0 past the grid edge).
"""

from __future__ import annotations

from covrl.rules.grid import MOVES

#: Ray directions as (dx, dy): E, NE, N, NW, W, SW, S, SE (counter-clockwise from the front, east).
RAY_DIRECTIONS = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))
RAY_NAMES = ("E", "NE", "N", "NW", "W", "SW", "S", "SE")

#: The ray that looks the way each action moves (E, W, N, S): a reading of 1 there blocks the move.
RAY_OF_MOVE = tuple(RAY_DIRECTIONS.index(move) for move in MOVES)
