"""A session on a :class:`~sim_server.world.CoverageWorld` in this process, with no transport.

It answers ``reset`` and ``step`` with the very maps the simulator would send (the world builds
them), so the evaluation loop runs unchanged on it. Use it for fast bulk checks; an evaluation
that is reported should go through a simulator process like everything else.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from sim_server.settings import WorldSettings
from sim_server.world import CoverageWorld


class InProcessSession:
    """A :class:`~evaluation.runner.SessionLike` backed by an in-process :class:`CoverageWorld`.

    :param settings: ``create`` settings (PROTOCOL.md 4.2).
    :raises protocol.errors.ProtocolError: code ``invalid_settings`` for bad settings.
    """

    def __init__(self, **settings: Any) -> None:
        world_settings = WorldSettings.from_dict(settings)
        self.world = CoverageWorld(world_settings)
        self.num_envs = self.world.num_envs
        self.settings = world_settings.to_dict()
        self.observation_space = self.world.observation_space
        self.action_space = self.world.action_space

    def reset(self, seed: int | None = None, index: Sequence[int] | None = None) -> dict:
        """The ``reset`` reply of PROTOCOL.md 4.3."""
        return self.world.reset(seed=seed, index=None if index is None else list(index))

    def step(self, actions: np.ndarray) -> dict:
        """The ``step`` reply of PROTOCOL.md 4.4."""
        return self.world.step(np.asarray(actions))

    def close(self) -> None:
        """Nothing to release."""
