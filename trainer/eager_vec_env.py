"""A RemoteVecEnv that sends its step requests in ``step_async`` and only waits in ``step_wait``.

SB3's ``VecEnv`` splits a step into ``step_async(actions)`` and ``step_wait()``;
:class:`~covrl.trainer.vec_env.RemoteVecEnv` sends its requests in ``step_wait``, so a caller cannot
work while the simulator steps. :class:`EagerRemoteVecEnv` sends them as soon as the actions
are known (:meth:`covrl.protocol.client.RemoteSession.step_send`, one per session) and reads the
replies in ``step_wait``, in the calling thread: no thread hand-over, no extra wake-up. The
reply processing is RemoteVecEnv's own. :class:`~covrl.trainer.grouped_vec_env.GroupedVecEnv` steps
such groups without threads (see :func:`sends_on_step_async`).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvObs, VecEnvWrapper

from covrl.protocol.client import PendingReply, RemoteSession
from covrl.trainer.vec_env import RemoteVecEnv


def sends_on_step_async(env: VecEnv) -> bool:
    """Whether ``env`` (through its wrappers) sends its step requests in ``step_async``."""
    while isinstance(env, VecEnvWrapper):
        env = env.venv
    return bool(getattr(env, "sends_on_step_async", False))


class EagerRemoteVecEnv(RemoteVecEnv):
    """
    :class:`~covrl.trainer.vec_env.RemoteVecEnv` (same parameters) whose ``step_async`` sends the
    step requests; ``step_wait`` waits for the replies. Needs sessions of a
    :class:`~covrl.protocol.client.SimClient` (``step_send``).

    :raises TypeError: when a session cannot send a step without waiting (an in-process one).
    """

    sends_on_step_async = True
    _sent: list[PendingReply] | None = None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not all(hasattr(session, "step_send") for session in self.sessions):
            self.close()
            raise TypeError("EagerRemoteVecEnv needs the sessions of a SimClient; use RemoteVecEnv for in-process ones")

    def step_async(self, actions: np.ndarray) -> None:
        """Send one step request per session with ``actions`` (one per environment) and return."""
        self._drop_sent()
        super().step_async(actions)
        assert self._actions is not None
        self._sent = [
            session.step_send(self._actions[offset : offset + session.num_envs])
            for offset, session in zip(self.offsets, self.sessions)
        ]

    def reset(self) -> VecEnvObs:
        """Reset every environment (a step sent and never waited for is read and dropped first)."""
        self._drop_sent()
        return super().reset()

    def _map(self, request: Callable[[RemoteSession, Any], dict], args: list[Any]) -> list[dict]:
        """In ``step_wait``: the replies of the requests ``step_async`` sent; else RemoteVecEnv's."""
        if self._sent is not None:
            sent, self._sent = self._sent, None
            return [pending.result() for pending in sent]
        return super()._map(request, args)

    def _drop_sent(self) -> None:
        sent, self._sent = self._sent, None
        for pending in sent or []:
            pending.result()
