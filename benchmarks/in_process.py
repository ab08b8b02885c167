"""The simulator without transport, behind the client interface that RemoteVecEnv uses.

:class:`~trainer.vec_env.RemoteVecEnv` opens its sessions with ``client.create(**settings)``
and then only calls ``reset``, ``step``, ``close``, ``num_envs`` and the two spaces of each
session. :class:`~sim_server.world.CoverageWorld` already answers ``reset`` and ``step`` with
exactly the maps a :class:`~protocol.client.RemoteSession` returns, so this adapter only adds
``create`` and ``close``. The in-process baseline of the benchmarks is then the *same* VecEnv
class over the same simulator code, minus Zenoh and the codec.
"""

from __future__ import annotations

from typing import Any

from sim_server.settings import WorldSettings
from sim_server.world import CoverageWorld


class InProcessSession(CoverageWorld):
    """A :class:`CoverageWorld` with the ``close`` of a remote session (nothing to free)."""

    def close(self) -> None:
        """Nothing to release: the world lives in this process."""


class InProcessClient:
    """Stands in for :class:`~protocol.client.SimClient`: ``create`` builds a local world.

    Usage::

        env = RemoteVecEnv(16, client=InProcessClient(), obstacles=5, seed=0)
    """

    def create(self, **settings: Any) -> InProcessSession:
        """Validate ``settings`` (PROTOCOL.md 4.2) and build the world of a new session.

        :raises ProtocolError: ``invalid_settings``, as the simulator would answer
        """
        return InProcessSession(WorldSettings.from_dict(settings))

    def close(self) -> None:
        """Nothing to release."""
