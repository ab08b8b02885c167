"""Steps answered before the simulator replies: the client side of ``lookahead`` (PROTOCOL.md 4.7).

A session created with the ``lookahead`` setting sends, with every ``reset`` and ``step`` reply,
what the next step would give each environment for each of the four actions. A
:class:`LookaheadSession` answers a step from those entries at once and sends the step request
without waiting for its reply; the reply (the same step, and the lookahead of the step after)
is read at the next call. The simulator computes while the caller runs its policy, so a
one-environment loop no longer waits a round trip per step.

A step whose chosen entries end an episode (a collision, a completed coverage, the step cap) is
sent and waited for as usual: its reply carries the reset that only the simulator can draw.
So is a step whose actions are not a clean integer vector, so that the simulator names the
problem (``invalid_action``, ``wrong_action_count``).

An error of a step sent ahead (the simulator lost, a timeout) is raised by the next
:meth:`~LookaheadSession.step`, :meth:`~LookaheadSession.reset` or
:meth:`~LookaheadSession.close`: one step later than without lookahead.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from covrl.protocol.client import PendingReply, RemoteSession

# The fields of a step reply that a lookahead predicts, besides its info map (PROTOCOL.md 4.7).
PREDICTED_FIELDS = ("obs", "reward", "terminated", "truncated")


class LookaheadSession:
    """A :class:`~covrl.protocol.client.RemoteSession` created with ``lookahead=True``, whose
    steps that end no episode are answered from the previous reply's lookahead.

    It has the session's ``num_envs``, ``observation_space``, ``action_space``, ``settings``,
    ``id`` and ``stream``, and its ``reset``, ``step`` and ``close``, with the same replies: a
    step answered ahead returns the very ``obs``, ``reward``, ``terminated``, ``truncated`` and
    ``info`` arrays that the simulator's reply holds (``final`` and ``reset`` null).

    :param session: a session whose settings have ``lookahead`` true
    :raises ValueError: when the session was created without ``lookahead``
    """

    def __init__(self, session: RemoteSession) -> None:
        if not session.settings.get("lookahead"):
            raise ValueError(
                "the session was created without the lookahead setting (or its simulator ignored it: "
                "check that it lists the 'lookahead' capability); create it with lookahead=True"
            )
        self.session = session
        self.num_envs = session.num_envs
        self.observation_space = session.observation_space
        self.action_space = session.action_space
        self.settings = session.settings
        self.id, self.stream = session.id, session.stream
        self._lookahead: dict[str, Any] | None = None
        self._pending: PendingReply | None = None
        self._envs = np.arange(self.num_envs)
        self._n_actions = int(session.action_space["n"])
        self.answered_ahead = 0  # steps answered from a lookahead
        self.waited = 0  # steps sent and waited for

    def reset(self, seed: int | None = None, index: Sequence[int] | None = None) -> dict:
        """Reset environments (PROTOCOL.md 4.3), after the reply of a step sent ahead."""
        self._catch_up()
        reply = self.session.reset(seed=seed, index=index)
        self._lookahead = reply.get("lookahead")
        return reply

    def step(self, actions: np.ndarray) -> dict:
        """Step every environment once (PROTOCOL.md 4.4): from the lookahead when no chosen
        entry ends an episode (the request then goes out without waiting), else through the simulator.

        :param actions: one integer action per environment, shape ``(num_envs,)``
        :return: the step reply
        :raises ProtocolError: as :meth:`RemoteSession.step`, and for a step sent ahead before
        """
        self._catch_up()
        actions = np.asarray(actions)
        ahead = self._lookahead
        self._lookahead = None
        if ahead is None or not self._clean(actions) or self._ends_episode(ahead, actions):
            self.waited += 1
            reply = self.session.step(actions)
            self._lookahead = reply.get("lookahead")
            return reply
        self.answered_ahead += 1
        self._pending = self.session.step_send(actions)
        chosen = (actions, self._envs)
        reply: dict[str, Any] = {key: ahead[key][chosen] for key in PREDICTED_FIELDS}
        reply["info"] = {key: value[chosen] for key, value in ahead["info"].items()}
        reply["final"] = reply["reset"] = None
        return reply

    def close(self) -> None:
        """Read the reply of a step sent ahead, then close the session. Safe to call more than once."""
        try:
            self._catch_up()
        finally:
            self.session.close()

    def _catch_up(self) -> None:
        """Wait for the reply of the step sent ahead (if any) and keep its lookahead."""
        if self._pending is None:
            return
        pending, self._pending = self._pending, None
        self._lookahead = pending.result().get("lookahead")

    def _clean(self, actions: np.ndarray) -> bool:
        """Integer actions, one per environment, in the action space: those a lookahead can answer."""
        return (
            actions.shape == (self.num_envs,)
            and actions.dtype.kind in "iu"
            and bool(((actions >= 0) & (actions < self._n_actions)).all())
        )

    def _ends_episode(self, ahead: dict[str, Any], actions: np.ndarray) -> bool:
        chosen = (actions, self._envs)
        return bool((ahead["terminated"][chosen] | ahead["truncated"][chosen]).any())

    def __enter__(self) -> LookaheadSession:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LookaheadSession({self.session!r}, answered_ahead={self.answered_ahead}, waited={self.waited})"


def offers_lookahead(client: Any) -> bool:
    """Whether ``client``'s simulator lists the ``lookahead`` capability in its ``hello`` (PROTOCOL.md 4.7)."""
    return "lookahead" in ((getattr(client, "hello", None) or {}).get("capabilities") or [])


def create_lookahead_session(client: Any, **settings: Any) -> LookaheadSession:
    """Open a session with the ``lookahead`` setting on ``client``'s simulator.

    :param client: an open :class:`~covrl.protocol.client.SimClient`
    :param settings: ``create`` settings (PROTOCOL.md 4.2), ``lookahead`` and ``autoreset`` left out
    :raises ValueError: when the simulator does not list the ``lookahead`` capability (a simulator
        older than protocol 1.4, another implementation, or one in this process)
    """
    if not offers_lookahead(client):
        sim = getattr(client, "sim_id", None) or type(client).__name__
        raise ValueError(
            f"simulator {sim} does not list the 'lookahead' capability (PROTOCOL.md 4.7, protocol 1.4): "
            "step without lookahead, or use a covrl simulator of version 1.4 or later"
        )
    return LookaheadSession(client.create(**settings, autoreset=True, lookahead=True))
