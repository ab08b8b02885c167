"""Observation presets: what the robot is told after each reset and step.

Each preset has a ``space(settings)`` (the Space map sent in ``create``'s reply) and a
``build(world, index)`` that returns the observations of environments ``index`` of a
:class:`~covrl.sim_server.world.CoverageWorld` as one array ``(len(index), *shape)``. Every preset is
map-less: it uses only what the robot has sensed and where it has been. The layouts themselves
are the shared rules of :mod:`covrl.rules.observation`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from covrl.protocol.spaces import box
from covrl.rules.observation import PAPER_SIZE, egocentric_observation, egocentric_size, paper_observation


def _unit_box(size: int) -> dict:
    """``Box(0, 1, (size,), float32)`` as a Space map."""
    return box(np.zeros(size, np.float32), np.ones(size, np.float32))


class PaperObservation:
    """The paper's state (eq. 14), scaled to [0, 1] (:mod:`covrl.rules.observation`).

    Observation space: ``Box(0, 1, (11,), float32)``.

    ``settings`` is anything with ``width`` and ``height`` (a
    :class:`~covrl.sim_server.settings.WorldSettings`), ``world`` anything with the
    :class:`~covrl.sim_server.world.CoverageWorld` attributes ``settings``, ``position``, ``sensors``
    and ``covered``.
    """

    name = "paper"

    def space(self, settings: Any) -> dict:
        """``Box(0, 1, (11,), float32)``."""
        return _unit_box(PAPER_SIZE)

    def build(self, world: Any, index: np.ndarray) -> np.ndarray:
        """Observations of environments ``index``, shape ``(len(index), 11)``."""
        settings = world.settings
        return paper_observation(
            world.position[index], world.sensors[index], world.covered[index], settings.width, settings.height
        )


class EgocentricObservation:
    """A robot-centred window over the robot's own memory of the grid (:mod:`covrl.rules.observation`).

    Observation space: ``Box(0, 1, (3 * (2*height - 1) * (2*width - 1),), float32)``. The robot
    is always at the window's centre, so the policy learns moves relative to what it sees around it.

    ``world`` is anything with the attributes ``position``, ``covered_grid`` and ``seen_obstacles``
    of a :class:`~covrl.sim_server.world.CoverageWorld`.
    """

    name = "egocentric"

    def space(self, settings: Any) -> dict:
        """``Box(0, 1, (3 * (2h-1) * (2w-1),), float32)``."""
        return _unit_box(egocentric_size(settings.width, settings.height))

    def build(self, world: Any, index: np.ndarray) -> np.ndarray:
        """Observations of environments ``index``, flattened planes ``(len(index), 3*rows*cols)``."""
        return egocentric_observation(world.position, world.covered_grid, world.seen_obstacles, index)


OBSERVATIONS = {preset.name: preset for preset in (PaperObservation(), EgocentricObservation())}
