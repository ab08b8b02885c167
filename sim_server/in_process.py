"""The simulator in this process, behind the same interface as a remote one.

:class:`InProcessSession` answers ``reset`` and ``step`` with the very maps a simulator process
sends (the :class:`~covrl.sim_server.world.CoverageWorld` builds them), and :class:`InProcessClient`
opens such sessions with ``create(**settings)`` like :class:`covrl.protocol.client.SimClient`. So the
trainer's :class:`~covrl.trainer.vec_env.RemoteVecEnv` and the evaluation loop run unchanged on them,
minus Zenoh and the codec: the in-process baseline of the benchmarks, and fast bulk checks in
tests. Results that are reported go through a simulator process like everything else.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from covrl.sim_server.settings import WorldSettings
from covrl.sim_server.world import CoverageWorld


class InProcessSession:
    """A session on a :class:`CoverageWorld` in this process (the interface of a ``RemoteSession``).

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
        """Nothing to release: the world lives in this process."""


class InProcessClient:
    """Stands in for :class:`covrl.protocol.client.SimClient`: ``create`` builds a local world.

    Usage::

        env = RemoteVecEnv(16, client=InProcessClient(), obstacles=5, seed=0)
    """

    def create(self, **settings: Any) -> InProcessSession:
        """Open a session on a new in-process world (``settings`` as PROTOCOL.md 4.2)."""
        return InProcessSession(**settings)

    def close(self) -> None:
        """Nothing to release."""
