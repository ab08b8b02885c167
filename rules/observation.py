"""The layouts of the observations: the paper's state and the robot-centred ``egocentric`` window.

- ``paper`` (the paper's eq. 14, scaled to [0, 1]), 11 values:
  ``[x / (width - 1), y / (height - 1), z_E, z_NE, z_N, z_NW, z_W, z_SW, z_S, z_SE,
  covered / (width * height)]`` where ``z`` are the eight ray readings (1 = obstacle) and
  ``covered`` counts covered free cells.
- ``egocentric``: three planes of a window centred on the robot, large enough to hold the whole
  grid from any cell (``2*height - 1`` rows, ``2*width - 1`` columns), flattened channel-first:
  (0) covered free cells, (1) obstacles the rays have seen, (2) cells outside the grid.

The simulator builds them from its world, an agent from its robot's memory; both call the
functions here, so the two agree by construction.
"""

from __future__ import annotations

import numpy as np

#: Length of the ``paper`` observation, and where its parts are.
PAPER_SIZE = 11
PAPER_POSITION = slice(0, 2)
PAPER_RAYS = slice(2, 10)
PAPER_COVERED = 10


def paper_observation(position: np.ndarray, rays: np.ndarray, covered: np.ndarray, width: int, height: int) -> np.ndarray:
    """The ``paper`` observations of ``k`` robots.

    :param position: cells ``(k, 2)`` as ``(x, y)``.
    :param rays: the eight ray readings ``(k, 8)``.
    :param covered: covered free cells ``(k,)``.
    :return: float32 ``(k, 11)``.
    """
    obs = np.empty((len(position), PAPER_SIZE), dtype=np.float32)
    obs[:, 0] = position[:, 0] / (width - 1)
    obs[:, 1] = position[:, 1] / (height - 1)
    obs[:, PAPER_RAYS] = rays
    obs[:, PAPER_COVERED] = covered / (width * height)
    return obs


def read_paper(
    obs: np.ndarray, width: int, height: int, count: int | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read cells, rays and covered counts back out of ``paper`` observations (the inverse of :func:`paper_observation`).

    :param obs: observations ``(k, 11)``.
    :param count: the number ``k`` of observations expected (None: any).
    :return: cells ``(k, 2)`` int32 as ``(x, y)``, ray readings ``(k, 8)`` int8, covered counts ``(k,)`` int64.
    :raises ValueError: when ``obs`` is not ``(count, 11)`` or puts a robot off the grid.
    """
    obs = np.asarray(obs)
    if obs.ndim != 2 or obs.shape[1] != PAPER_SIZE or (count is not None and len(obs) != count):
        expected = "" if count is None else f"{count} "
        raise ValueError(
            f"expected {expected}paper observations of {PAPER_SIZE} values (x, y, 8 rays, covered), got shape {obs.shape}"
        )
    position = np.rint(obs[:, PAPER_POSITION] * (width - 1, height - 1)).astype(np.int32)
    if (position < 0).any() or (position[:, 0] >= width).any() or (position[:, 1] >= height).any():
        raise ValueError(f"a paper observation puts the robot off the {width}x{height} grid: {obs[:, :2].tolist()}")
    rays = (obs[:, PAPER_RAYS] >= 0.5).astype(np.int8)
    covered = np.rint(obs[:, PAPER_COVERED] * (width * height)).astype(np.int64)
    return position, rays, covered


def egocentric_window(width: int, height: int) -> tuple[int, int]:
    """Rows and columns of the ``egocentric`` window of a ``width`` x ``height`` grid."""
    return 2 * height - 1, 2 * width - 1


def egocentric_size(width: int, height: int) -> int:
    """Length of the ``egocentric`` observation of a ``width`` x ``height`` grid: ``3 * (2h-1) * (2w-1)``."""
    rows, cols = egocentric_window(width, height)
    return 3 * rows * cols


def egocentric_observation(
    position: np.ndarray, covered_grid: np.ndarray, seen_obstacles: np.ndarray, index: np.ndarray
) -> np.ndarray:
    """The ``egocentric`` observations of robots ``index``.

    :param position: every robot's cell ``(n, 2)`` as ``(x, y)``.
    :param covered_grid: every robot's covered cells, bool ``(n, height, width)`` indexed ``[env, y, x]``.
    :param seen_obstacles: every robot's obstacles seen by its rays, same shape.
    :param index: the robots to observe (at least one).
    :return: float32 ``(len(index), 3 * rows * cols)``, the planes flattened channel-first.
    """
    height, width = covered_grid.shape[1:]
    rows, cols = egocentric_window(width, height)
    gy = position[index, 1, None] + np.arange(-(height - 1), height)[None, :]  # (k, rows)
    gx = position[index, 0, None] + np.arange(-(width - 1), width)[None, :]  # (k, cols)
    inside = ((gy >= 0) & (gy < height))[:, :, None] & ((gx >= 0) & (gx < width))[:, None, :]
    env = np.asarray(index)[:, None, None]
    cy = np.clip(gy, 0, height - 1)[:, :, None]
    cx = np.clip(gx, 0, width - 1)[:, None, :]
    planes = np.empty((len(index), 3, rows, cols), dtype=np.float32)
    planes[:, 0] = covered_grid[env, cy, cx] & inside
    planes[:, 1] = seen_obstacles[env, cy, cx] & inside
    planes[:, 2] = ~inside
    return planes.reshape(len(index), -1)


def egocentric_memory(obs: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read the robot's memory back out of ``egocentric`` observations (the inverse of :func:`egocentric_observation`).

    :param obs: observations ``(k, 3 * (2*height - 1) * (2*width - 1))`` (or one, unbatched).
    :param width: grid width in cells.
    :param height: grid height in cells.
    :return: ``(position, covered, obstacles)``: the robot's cells ``(k, 2)`` as ``(x, y)``, and
        its covered cells and seen obstacles as boolean grids ``(k, height, width)`` indexed ``[y, x]``.
    :raises ValueError: when ``obs`` does not have the size of that grid's window.
    """
    rows, cols = egocentric_window(width, height)
    obs = np.asarray(obs)
    batch = obs.reshape(-1, obs.shape[-1]) if obs.ndim else obs.reshape(1, -1)
    if batch.shape[-1] != 3 * rows * cols:
        raise ValueError(
            f"an egocentric observation of a {width}x{height} grid has {3 * rows * cols} values, got {batch.shape[-1]}"
        )
    planes = batch.reshape(-1, 3, rows, cols) >= 0.5
    # The window's centre is the robot; the first row (column) inside the grid is y = 0 (x = 0).
    first_row = np.argmax(~planes[:, 2].all(axis=2), axis=1)
    first_col = np.argmax(~planes[:, 2].all(axis=1), axis=1)
    position = np.stack([width - 1 - first_col, height - 1 - first_row], axis=1)
    ys = first_row[:, None] + np.arange(height)[None, :]
    xs = first_col[:, None] + np.arange(width)[None, :]
    env = np.arange(len(planes))[:, None, None]
    covered = planes[env, 0, ys[:, :, None], xs[:, None, :]]
    obstacles = planes[env, 1, ys[:, :, None], xs[:, None, :]]
    return position, covered, obstacles
