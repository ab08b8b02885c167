"""Sessions of a simulator and the table that holds them (PROTOCOL.md sections 4.2-4.6).

A :class:`Session` is one client's :class:`~covrl.sim_server.world.CoverageWorld` plus its
bookkeeping (owner, counters, the lock that serialises its ``step`` and ``reset``).
The :class:`SessionTable` creates, finds and closes sessions under one lock, enforces the
simulator's limits (sessions in all and per client, the work and memory budgets of
:mod:`covrl.sim_server.budget`), and remembers closed ids so that late requests get ``closed_session``.
This module knows nothing about Zenoh: the server attaches a stream publisher to each session.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

from covrl.protocol.errors import ProtocolError
from covrl.sim_server.budget import Budget, SessionCost, estimate
from covrl.sim_server.settings import WorldSettings
from covrl.sim_server.world import CoverageWorld

# How long closed session ids are remembered (PROTOCOL.md 4.5: "at least an hour").
CLOSED_MEMORY_SECONDS = 3600.0

# Window of the steps-per-second figure reported by ``status``.
RATE_WINDOW_SECONDS = 10.0

DEFAULT_MAX_SESSIONS_PER_CLIENT = 16


@dataclass(eq=False)
class Session:
    """One open session: a world owned by one client.

    :param id: the session id (32 hex characters, 128 random bits)
    :param client: the id of the client that created the session; only it may use the session
    :param world: the session's environments
    :param settings: the settings in force (validated)
    :param cost: what the session was estimated to cost (its memory is reserved in the budget)
    :param created: creation time (unix seconds)
    """

    id: str
    client: str
    world: CoverageWorld
    settings: WorldSettings
    cost: SessionCost
    created: float = field(default_factory=time.time)
    # Environment steps taken (num_envs per step request).
    steps: int = 0
    # Serialises step/reset/close of this session (Zenoh callbacks may run on several threads).
    lock: threading.Lock = field(default_factory=threading.Lock)
    closed: bool = False
    # The server's stream publisher for this session (anything with ``publish`` and ``close``).
    stream: Any = None

    @property
    def num_envs(self) -> int:
        """Number of environments in the session."""
        return self.world.num_envs

    def summary(self) -> dict[str, Any]:
        """The session's entry in a ``status`` reply; the id is shortened to 8 characters.

        :return: ``{"session", "client", "num_envs", "steps", "created"}``
        """
        return {
            "session": self.id[:8],
            "client": self.client,
            "num_envs": self.num_envs,
            "steps": self.steps,
            "created": self.created,
        }


class RateMeter:
    """Counts events over a sliding time window to report a rate (events per second).

    :param window: the window length in seconds
    :param clock: the time source (monotonic seconds)
    """

    def __init__(self, window: float = RATE_WINDOW_SECONDS, clock: Callable[[], float] = time.monotonic) -> None:
        self.window = window
        self.clock = clock
        self._events: deque[tuple[float, int]] = deque()
        self._lock = threading.Lock()

    def add(self, count: int) -> None:
        """Record ``count`` events happening now."""
        with self._lock:
            self._events.append((self.clock(), count))
            self._forget_old()

    def rate(self) -> float:
        """Events per second over the last ``window`` seconds."""
        with self._lock:
            self._forget_old()
            return sum(count for _, count in self._events) / self.window

    def _forget_old(self) -> None:
        horizon = self.clock() - self.window
        while self._events and self._events[0][0] < horizon:
            self._events.popleft()


class SessionTable:
    """All open sessions of a simulator, with its limits.

    Every method is thread-safe. Building a world happens outside the table lock (it can take
    a while for many environments), with a reserved slot (and reserved memory) so that the
    limits still hold.

    :param max_sessions: the most sessions open at once (``limit_reached`` beyond)
    :param max_envs: the most environments in one session (``invalid_settings`` beyond)
    :param max_sessions_per_client: the most sessions one client may hold (``limit_reached`` beyond)
    :param budget: the work and memory budgets (default: :class:`~covrl.sim_server.budget.Budget`'s)
    """

    def __init__(self, max_sessions: int = 64, max_envs: int = 1024,
                 max_sessions_per_client: int = DEFAULT_MAX_SESSIONS_PER_CLIENT,
                 budget: Budget | None = None) -> None:
        self.max_sessions = max_sessions
        self.max_envs = max_envs
        self.max_sessions_per_client = max_sessions_per_client
        self.budget = budget if budget is not None else Budget()
        self.rate = RateMeter()
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}
        self._reserved = 0
        self._reserved_by: dict[str, int] = {}  # client -> sessions being built
        # Closed session id -> (owner client, unix time it was closed).
        self._closed: dict[str, tuple[str, float]] = {}

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)

    def create(self, client: str, settings: Any) -> Session:
        """Validate ``settings`` and open a session owned by ``client``.

        :param client: the creating client's id
        :param settings: the Settings map of the ``create`` request
        :return: the new session (not reset yet)
        :raises ProtocolError: ``invalid_settings`` for bad settings (including more than
            ``max_envs`` environments, or a reset above the work budget), ``limit_reached`` when
            ``max_sessions`` sessions are open, the client holds ``max_sessions_per_client``, or
            the memory budget cannot hold the session
        """
        world_settings = WorldSettings.from_dict(settings, max_envs=self.max_envs)
        cost = estimate(world_settings)
        self.budget.check_work(cost)
        with self._lock:
            if len(self._sessions) + self._reserved >= self.max_sessions:
                raise ProtocolError(
                    "limit_reached",
                    f"this simulator already holds its maximum of {self.max_sessions} sessions; "
                    "close unused sessions, use another simulator, or start this one with a "
                    "larger --max-sessions",
                )
            held = sum(1 for s in self._sessions.values() if s.client == client) + self._reserved_by.get(client, 0)
            if held >= self.max_sessions_per_client:
                raise ProtocolError(
                    "limit_reached",
                    f"client {client!r} already holds its maximum of {self.max_sessions_per_client} sessions "
                    "on this simulator (limits.max_sessions_per_client, --max-sessions-per-client); "
                    "close some of them first",
                )
            self.budget.reserve(cost)
            self._reserved += 1
            self._reserved_by[client] = self._reserved_by.get(client, 0) + 1
        session = None
        try:
            world = CoverageWorld(world_settings)
            session = Session(id=secrets.token_hex(16), client=client, world=world, settings=world_settings, cost=cost)
        finally:
            with self._lock:
                self._reserved -= 1
                self._reserved_by[client] -= 1
                if not self._reserved_by[client]:
                    del self._reserved_by[client]
                if session is None:
                    self.budget.release(cost)
                else:
                    self._sessions[session.id] = session
        return session

    def find(self, client: str, session_id: str) -> Session | None:
        """The open session ``session_id`` of ``client``, or None (no error)."""
        with self._lock:
            session = self._sessions.get(session_id)
        return session if session is not None and session.client == client else None

    def get(self, client: str, session_id: str) -> Session:
        """Find the open session ``session_id`` of ``client``.

        :raises ProtocolError: ``closed_session`` when the client closed it (or it was freed),
            ``unknown_session`` when there is no such session for this client
        """
        with self._lock:
            session = self._sessions.get(session_id)
            if session is not None and session.client == client:
                return session
            closed = self._closed.get(session_id)
        if closed is not None and closed[0] == client:
            raise ProtocolError(
                "closed_session",
                f"session {session_id[:8]}... was closed; create a new session",
            )
        raise ProtocolError(
            "unknown_session",
            f"no session {session_id[:8]}... for client {client!r} on this simulator; use the id "
            "that create returned to this client (sessions belong to the client that created them)",
        )

    def close(self, client: str, session_id: str) -> Session:
        """Close the session ``session_id`` of ``client`` and remember its id as closed.

        :return: the closed session (its ``closed`` flag set and its stream closed)
        :raises ProtocolError: as :meth:`get`
        """
        session = self.get(client, session_id)
        with self._lock:
            closed_meanwhile = self._sessions.pop(session_id, None) is None
            if not closed_meanwhile:
                self._remember_closed(session)
        if closed_meanwhile:  # another request closed it between get and pop
            raise ProtocolError("closed_session", f"session {session_id[:8]}... was closed; create a new session")
        _finish(session)
        return session

    def close_client(self, client: str) -> list[Session]:
        """Close every session of ``client`` (its liveliness token disappeared).

        :return: the sessions closed
        """
        with self._lock:
            mine = [s for s in self._sessions.values() if s.client == client]
            for session in mine:
                del self._sessions[session.id]
                self._remember_closed(session)
        for session in mine:
            _finish(session)
        return mine

    def close_all(self) -> list[Session]:
        """Close every session (simulator shutdown).

        :return: the sessions closed
        """
        with self._lock:
            sessions = list(self._sessions.values())
            self._sessions.clear()
            for session in sessions:
                self._remember_closed(session)
        for session in sessions:
            _finish(session)
        return sessions

    def record_steps(self, session: Session) -> None:
        """Count one step request of ``session`` (``num_envs`` environment steps)."""
        session.steps += session.num_envs
        self.rate.add(session.num_envs)

    def status(self) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        """The ``sessions`` list and ``load`` map of a ``status`` reply.

        :return: ``(sessions, load)``
        """
        with self._lock:
            sessions = list(self._sessions.values())
        summaries = [s.summary() for s in sessions]
        with self._lock:
            reserved = self.budget.reserved_bytes
        load = {
            "sessions": len(sessions),
            "envs": sum(s.num_envs for s in sessions),
            "steps_per_second": self.rate.rate(),
            "memory_mb": round(reserved / (1024 * 1024), 1),
        }
        return summaries, load

    def _remember_closed(self, session: Session) -> None:
        # Called with the table lock held, the session just removed from the table: its memory
        # goes back to the budget. Ids are stored in closing order: forget from the front.
        self.budget.release(session.cost)
        now = time.time()
        self._closed[session.id] = (session.client, now)
        while now - next(iter(self._closed.values()))[1] > CLOSED_MEMORY_SECONDS:
            del self._closed[next(iter(self._closed))]


def _finish(session: Session) -> None:
    """Mark a session removed from the table as closed and close its stream.

    Waits for a step or reset in progress to finish first (the session lock).
    """
    with session.lock:
        session.closed = True
        stream, session.stream = session.stream, None
    if stream is not None:
        stream.close()
