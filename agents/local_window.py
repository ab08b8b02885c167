"""The ``local`` observation: a fixed-size, robot-centred view of the robot's own map, whatever the grid.

The ``egocentric`` observation is a ``(2H-1) x (2W-1)`` window: its size, and so the network that
reads it, is the grid's. The ``local`` observation has the same size on every grid, so one policy
plays 9 x 9, 16 x 16 and 32 x 32 grids alike. It is built from the robot's memory alone (its cell,
the cells it has covered, the obstacles its rays have met; cells it has not sensed count as free,
as the classical planners assume) and has two parts, both centred on the robot's cell:

- a fine ``FINE x FINE`` crop of five planes: covered, seen obstacle, outside the grid, *useful*
  (a passable cell whose 3x3 window still holds an uncovered passable cell: where the nearest
  frontier planner goes), and the distance to the nearest useful cell. The distance is a breadth-
  first search over the WHOLE map before cropping, given relative to the robot's own distance
  (``d(cell) - d(robot)``, clipped to ``-15..15`` and divided by 16), so its values do not grow
  with the grid; cells that cannot be crossed or reached read 1;
- a coarse ``COARSE x COARSE`` crop of ``BLOCK x BLOCK`` blocks (33 x 33 cells around the robot):
  per block the number of uncovered passable cells, of seen obstacles and of cells outside the
  grid, divided by 16 — where work is left further away than the fine crop shows.

Every value is a multiple of :data:`QUANTUM` (1/16) in ``[-1, 1]``, so a batch of observations
can be stored exactly as small integers (``round(obs / QUANTUM)``).

This module needs only NumPy: the memory (:class:`covrl.agents.memory.RobotMemory`) calls it.
"""

from __future__ import annotations

import numpy as np

#: Side of the fine crop, in cells (odd: the robot's cell is its centre).
FINE = 15
#: Side of the coarse crop, in blocks (odd), and the side of a block in cells (odd).
COARSE, BLOCK = 11, 3
#: Planes of the fine and of the coarse crop.
FINE_PLANES = ("covered", "obstacle", "outside", "useful", "distance")
COARSE_PLANES = ("uncovered", "obstacle", "outside")
#: Every observation value is a multiple of this.
QUANTUM = 1.0 / 16
#: Relative distances are clipped to +-this many moves.
DISTANCE_CLIP = 15
#: Values of one observation.
LOCAL_SIZE = len(FINE_PLANES) * FINE * FINE + len(COARSE_PLANES) * COARSE * COARSE

_MARGIN = max(FINE, COARSE * BLOCK) // 2  # cells of padding around the grid: every crop stays inside


def local_window(position: np.ndarray, covered: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """The ``local`` observations of ``k`` robots.

    :param position: ``(k, 2)`` integer cells ``(x, y)``.
    :param covered: ``(k, height, width)`` bool, the covered cells (indexed ``[robot, y, x]``).
    :param obstacles: ``(k, height, width)`` bool, the obstacles the robots have seen.
    :return: ``(k, LOCAL_SIZE)`` float32: the fine planes then the coarse planes, each plane
        row-major over ``y`` then ``x``, the robot at the centre of both crops.
    """
    position = np.asarray(position, dtype=np.int64).reshape(-1, 2)
    covered, obstacles = np.asarray(covered, dtype=bool), np.asarray(obstacles, dtype=bool)
    k = len(position)
    if covered.shape != obstacles.shape or covered.ndim != 3 or covered.shape[0] != k:
        raise ValueError(
            f"expected covered and obstacles grids of shape ({k}, height, width), got {covered.shape} and {obstacles.shape}"
        )
    if not k:
        return np.zeros((0, LOCAL_SIZE), dtype=np.float32)
    passable = ~obstacles
    uncovered = passable & ~covered
    useful = _dilate8(uncovered) & passable
    distance = frontier_distance(useful, passable)
    rows = np.arange(k)
    own = distance[rows, position[:, 1], position[:, 0]]
    relative = np.clip(distance - own[:, None, None], -DISTANCE_CLIP, DISTANCE_CLIP) * QUANTUM
    relative[(distance < 0) | (own < 0)[:, None, None]] = 1.0  # blocked, unreachable, or nothing left to reach
    outside = np.zeros(covered.shape, dtype=bool)
    fine = [covered, obstacles, outside, useful, relative]
    fine_pad = [False, False, True, False, 1.0]  # what the cells beyond the grid read, per plane
    coarse = [uncovered, obstacles, outside]
    crops = [_crop(plane, position, FINE, pad).reshape(k, -1) for plane, pad in zip(fine, fine_pad)]
    side = COARSE * BLOCK
    for plane, pad in zip(coarse, [False, False, True]):
        cells = _crop(plane, position, side, pad).astype(np.float32)
        blocks = cells.reshape(k, COARSE, BLOCK, COARSE, BLOCK).sum(axis=(2, 4)) * QUANTUM
        crops.append(blocks.reshape(k, -1))
    return np.concatenate([crop.astype(np.float32, copy=False) for crop in crops], axis=1)


def frontier_distance(useful: np.ndarray, passable: np.ndarray) -> np.ndarray:
    """Moves from every cell to the nearest ``useful`` one, over ``passable`` cells (4-connected).

    :param useful: ``(k, height, width)`` bool, the targets (distance 0).
    :param passable: ``(k, height, width)`` bool, the cells a path may cross.
    :return: ``(k, height, width)`` int32; -1 where no useful cell can be reached (or the cell is
        not passable).
    """
    distance = np.where(useful & passable, 0, -1).astype(np.int32)
    reached = useful & passable
    front = reached.copy()
    moves = 0
    while front.any():
        moves += 1
        front = _dilate4(front) & passable & ~reached
        distance[front] = moves
        reached |= front
    return distance


def _crop(plane: np.ndarray, position: np.ndarray, side: int, pad: bool | float) -> np.ndarray:
    """``(k, side, side)`` windows of ``plane`` centred on each robot, cells off the grid reading ``pad``."""
    k, height, width = plane.shape
    padded = np.full((k, height + 2 * _MARGIN, width + 2 * _MARGIN), pad, dtype=plane.dtype)
    padded[:, _MARGIN:-_MARGIN, _MARGIN:-_MARGIN] = plane
    offsets = np.arange(side) - side // 2 + _MARGIN
    ys = position[:, 1, None] + offsets  # (k, side)
    xs = position[:, 0, None] + offsets
    return padded[np.arange(k)[:, None, None], ys[:, :, None], xs[:, None, :]]


def _dilate4(cells: np.ndarray) -> np.ndarray:
    """Cells and their 4 neighbours, on ``(k, height, width)`` bool grids."""
    out = cells.copy()
    out[:, 1:, :] |= cells[:, :-1, :]
    out[:, :-1, :] |= cells[:, 1:, :]
    out[:, :, 1:] |= cells[:, :, :-1]
    out[:, :, :-1] |= cells[:, :, 1:]
    return out


def _dilate8(cells: np.ndarray) -> np.ndarray:
    """Cells and their 8 neighbours (3x3 windows), on ``(k, height, width)`` bool grids."""
    rows = cells.copy()
    rows[:, 1:, :] |= cells[:, :-1, :]
    rows[:, :-1, :] |= cells[:, 1:, :]
    out = rows.copy()
    out[:, :, 1:] |= rows[:, :, :-1]
    out[:, :, :-1] |= rows[:, :, 1:]
    return out
