"""Observation presets: what the robot is told after each reset and step.

Each preset has a ``space(settings)`` (the Space map sent in ``create``'s reply) and a
``build(world, index)`` that returns the observations of environments ``index`` of a
:class:`~sim_server.world.CoverageWorld` as one array ``(len(index), *shape)``. Every preset is
map-less: it uses only what the robot has sensed and where it has been.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from protocol.spaces import box

if TYPE_CHECKING:
    from sim_server.settings import WorldSettings
    from sim_server.world import CoverageWorld


class PaperObservation:
    """The paper's state (eq. 14), scaled to [0, 1].

    Observation space: ``Box(0, 1, (11,), float32)``:
    ``[x / (width - 1), y / (height - 1), z_E, z_NE, z_N, z_NW, z_W, z_SW, z_S, z_SE,
    covered / (width * height)]`` where ``z`` are the eight ray readings (1 = obstacle) and
    ``covered`` counts covered free cells.
    """

    name = "paper"

    def space(self, settings: "WorldSettings") -> dict:
        """``Box(0, 1, (11,), float32)``."""
        return box(np.zeros(11, np.float32), np.ones(11, np.float32))

    def build(self, world: "CoverageWorld", index: np.ndarray) -> np.ndarray:
        """Observations of environments ``index``, shape ``(len(index), 11)``."""
        settings = world.settings
        obs = np.empty((len(index), 11), dtype=np.float32)
        obs[:, 0] = world.position[index, 0] / (settings.width - 1)
        obs[:, 1] = world.position[index, 1] / (settings.height - 1)
        obs[:, 2:10] = world.sensors[index]
        obs[:, 10] = world.covered[index] / (settings.width * settings.height)
        return obs


class EgocentricObservation:
    """A robot-centred window over the robot's own memory of the grid.

    Observation space: ``Box(0, 1, (3 * (2*height - 1) * (2*width - 1),), float32)``: three
    planes of a window centred on the robot, large enough to hold the whole grid from any cell,
    flattened channel-first: (0) covered free cells, (1) obstacles the rays have seen,
    (2) cells outside the grid. The robot is always at the window's centre, so the policy
    learns moves relative to what it sees around it.
    """

    name = "egocentric"

    @staticmethod
    def _window(settings: "WorldSettings") -> tuple[int, int]:
        return 2 * settings.height - 1, 2 * settings.width - 1

    def space(self, settings: "WorldSettings") -> dict:
        """``Box(0, 1, (3 * (2h-1) * (2w-1),), float32)``."""
        rows, cols = self._window(settings)
        size = 3 * rows * cols
        return box(np.zeros(size, np.float32), np.ones(size, np.float32))

    def build(self, world: "CoverageWorld", index: np.ndarray) -> np.ndarray:
        """Observations of environments ``index``, flattened planes ``(len(index), 3*rows*cols)``."""
        settings = world.settings
        height, width = settings.height, settings.width
        rows, cols = self._window(settings)
        gy = world.position[index, 1, None] + np.arange(-(height - 1), height)[None, :]  # (k, rows)
        gx = world.position[index, 0, None] + np.arange(-(width - 1), width)[None, :]  # (k, cols)
        inside = ((gy >= 0) & (gy < height))[:, :, None] & ((gx >= 0) & (gx < width))[:, None, :]
        env = np.asarray(index)[:, None, None]
        cy = np.clip(gy, 0, height - 1)[:, :, None]
        cx = np.clip(gx, 0, width - 1)[:, None, :]
        planes = np.empty((len(index), 3, rows, cols), dtype=np.float32)
        planes[:, 0] = world.covered_grid[env, cy, cx] & inside
        planes[:, 1] = world.seen_obstacles[env, cy, cx] & inside
        planes[:, 2] = ~inside
        return planes.reshape(len(index), -1)


def egocentric_memory(obs: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read the robot's memory back out of ``egocentric`` observations (the inverse of its ``build``).

    :param obs: observations ``(k, 3 * (2*height - 1) * (2*width - 1))`` (or one, unbatched).
    :param width: grid width in cells.
    :param height: grid height in cells.
    :return: ``(position, covered, obstacles)``: the robot's cells ``(k, 2)`` as ``(x, y)``, and
        its covered cells and seen obstacles as boolean grids ``(k, height, width)`` indexed ``[y, x]``.
    :raises ValueError: when ``obs`` does not have the size of that grid's window.
    """
    rows, cols = 2 * height - 1, 2 * width - 1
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


OBSERVATIONS = {preset.name: preset for preset in (PaperObservation(), EgocentricObservation())}
