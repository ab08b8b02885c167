"""The simulator server: answers the protocol's requests over Zenoh (PROTOCOL.md sections 2-8).

One queryable on ``covrl/sim/{sim}/rpc/*`` serves every operation; the last chunk of the key
names it (``hello``, ``create``, ``reset``, ``step``, ``close``, ``status``). Every query gets
exactly one reply: the encoded result, or an err reply ``{"code", "message"}``. A request can
never stop the server: unexpected exceptions become ``internal`` errors (logged with their
traceback).

Besides the queryable the server declares its liveliness token ``covrl/alive/sim/{sim}``
(discovery), watches the client tokens ``covrl/alive/client/*`` (a client must hold one to
create a session, and the sessions of a client whose token disappears are closed), and declares
one stream publisher per session, on the session's own random stream id (never the session id),
that publishes a Frame after each step and reset, but only while a subscriber matches.

Sharing: every session is checked against the simulator's budgets at ``create``
(:mod:`covrl.sim_server.budget`: work per request, memory of all sessions, sessions per client).
Light requests are answered at once on Zenoh's threads; ``create`` and the requests of heavy
sessions are served one at a time, clients in turn (:mod:`covrl.sim_server.scheduler`), so no
request holds up the light requests of others.

Zenoh runs callbacks on its own threads, possibly several at once: the session table has its
own lock and each session a lock that serialises its ``step``, ``reset`` and ``close``.
"""

from __future__ import annotations

import importlib.metadata
import logging
import secrets
import threading
from typing import Any, Callable

import numpy as np
import zenoh

from covrl.protocol.codec import decode_map, encode
from covrl.protocol.errors import ProtocolError
from covrl.protocol.keys import (
    CLIENT_TOKEN_ALL,
    client_id_from_token,
    client_token,
    op_from_rpc_key,
    rpc_queryable,
    sim_token,
    stream_key,
    validate_id,
)
from covrl.protocol.version import CAPABILITIES, PROTOCOL_VERSION, check_compatible
from covrl.sim_server.budget import DEFAULT_MAX_MEMORY_BYTES, DEFAULT_MAX_REQUEST_WORK, Budget
from covrl.rules.reward import REWARDS
from covrl.sim_server.observations import OBSERVATIONS
from covrl.sim_server.scheduler import FairScheduler, Task
from covrl.sim_server.session import DEFAULT_MAX_SESSIONS_PER_CLIENT, Session, SessionTable
from covrl.sim_server.settings import MAX_SEED

logger = logging.getLogger("covrl.sim")

SIMULATOR_NAME = "covrl-sim"
DEFAULT_MAX_SESSIONS = 64
DEFAULT_MAX_ENVS = 1024
DEFAULT_MAX_REQUEST_BYTES = 4 * 1024 * 1024
# How long a create waits for the client's liveliness token to arrive (it may trail the request).
TOKEN_GRACE_SECONDS = 0.25


def _package_version() -> str:
    """The installed covrl version, or ``"unknown"`` when running from a plain checkout."""
    try:
        return importlib.metadata.version("covrl")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


class SessionStream:
    """A session's step stream: a Zenoh publisher that only publishes while someone listens.

    Whether a subscriber matches is read from the publisher's matching status before each
    frame is built (well under a microsecond), so a step nobody watches costs nothing more
    (PROTOCOL.md section 6). Polling it needs no matching-listener thread per session.

    The stream has its own random id, independent of the session id: anyone may subscribe to
    ``covrl/sim/{sim}/stream/*`` and learn stream ids, which grant nothing but the frames. The
    session id (the secret that grants control of the session) is never published.

    :param zsession: the server's Zenoh session
    :param sim_id: the simulator id
    :ivar stream_id: the stream id (16 hex characters), sent in the ``create`` reply and in every frame
    """

    def __init__(self, zsession: zenoh.Session, sim_id: str) -> None:
        self.stream_id = secrets.token_hex(8)
        self.seq = 0
        self._publisher = zsession.declare_publisher(stream_key(sim_id, self.stream_id))

    @property
    def active(self) -> bool:
        """Whether a subscriber currently matches the stream key."""
        return self._publisher.matching_status.matching

    def publish(self, frame: dict[str, Any]) -> None:
        """Publish one Frame, adding ``stream`` and ``seq`` (call with the session lock held).

        :param frame: the frame from :meth:`CoverageWorld.frame`
        """
        frame["stream"] = self.stream_id
        frame["seq"] = self.seq
        self.seq += 1
        self._publisher.put(encode(frame))

    def close(self) -> None:
        """Undeclare the publisher."""
        try:
            self._publisher.undeclare()
        except Exception:  # the Zenoh session may already be closed
            logger.debug("undeclaring a stream publisher failed", exc_info=True)


class SimServer:
    """A coverage simulator serving the covrl protocol on a Zenoh session.

    Call :meth:`start` to declare the queryable, the client watcher and the liveliness token,
    and :meth:`close` to undeclare everything (the Zenoh session itself stays open).

    :param zsession: an open Zenoh session
    :param sim_id: this simulator's id (``[A-Za-z0-9_.-]``, 1 to 64 characters)
    :param max_sessions: the most sessions open at once
    :param max_envs: the most environments in one session
    :param max_request_bytes: larger request payloads are refused with ``too_large``
    :param max_sessions_per_client: the most sessions one client may hold
    :param max_request_work: the work budget of one request (:mod:`covrl.sim_server.budget`)
    :param max_memory_bytes: the memory budget of all sessions together, in bytes
    """

    def __init__(
        self,
        zsession: zenoh.Session,
        sim_id: str,
        *,
        max_sessions: int = DEFAULT_MAX_SESSIONS,
        max_envs: int = DEFAULT_MAX_ENVS,
        max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES,
        max_sessions_per_client: int = DEFAULT_MAX_SESSIONS_PER_CLIENT,
        max_request_work: int = DEFAULT_MAX_REQUEST_WORK,
        max_memory_bytes: int = DEFAULT_MAX_MEMORY_BYTES,
    ) -> None:
        self.zsession = zsession
        self.sim_id = validate_id(sim_id, "simulator id")
        self.max_request_bytes = max_request_bytes
        self.sessions = SessionTable(
            max_sessions=max_sessions, max_envs=max_envs, max_sessions_per_client=max_sessions_per_client,
            budget=Budget(max_request_work=max_request_work, max_memory_bytes=max_memory_bytes),
        )
        self.info = {"id": self.sim_id, "name": SIMULATOR_NAME, "version": _package_version()}
        self._handshaken: set[str] = set()
        self._alive: set[str] = set()  # clients whose liveliness token is seen
        self._handshaken_lock = threading.Condition()  # guards both sets; notified on a new token
        self._scheduler: FairScheduler | None = None
        self._entities: list[Any] = []
        self._closed = False
        self._close_lock = threading.Lock()
        self._operations: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
            "hello": self._hello,
            "create": self._create,
            "reset": self._reset,
            "step": self._step,
            "close": self._close,
            "status": self._status,
        }

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Declare the queryable, the client-token watcher, then the liveliness token.

        The token comes last: a client that discovers the simulator can use it at once.
        """
        self._scheduler = FairScheduler()
        self._entities.append(
            self.zsession.liveliness().declare_subscriber(CLIENT_TOKEN_ALL, self._on_client_token, history=True)
        )
        self._entities.append(self.zsession.declare_queryable(rpc_queryable(self.sim_id), self._on_query))
        self._entities.append(self.zsession.liveliness().declare_token(sim_token(self.sim_id)))

    def close(self) -> None:
        """Stop serving: undeclare the token, the watcher and the queryable, close every session.

        Safe to call more than once.
        """
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except Exception:
                logger.debug("undeclaring %r failed", entity, exc_info=True)
        self._entities.clear()
        if self._scheduler is not None:
            self._scheduler.close()
        for session in self.sessions.close_all():
            _log_end(session, "simulator shutting down")

    # ------------------------------------------------------------------ Zenoh callbacks

    def _on_query(self, query: zenoh.Query) -> None:
        """Answer one query with exactly one reply or err reply, whatever happens.

        The request is decoded here; a heavy one is then queued for the scheduler's worker
        (which answers it), a light one answered at once.
        """
        try:
            payload = query.payload
            operation, request = self._decode(op_from_rpc_key(query.key_expr), payload if payload is not None else b"")
            heavy_client = self._heavy_client(operation, request)
            if heavy_client is not None:
                assert self._scheduler is not None, "start() was not called"
                self._scheduler.submit(heavy_client, Task(
                    lambda: self._answer(query, operation, request),
                    lambda exc: self._finish(query, error=exc.to_dict()),
                ))
                return
        except ProtocolError as exc:
            self._finish(query, error=exc.to_dict())
            return
        except Exception as exc:
            logger.exception("internal error answering %s", query.key_expr)
            self._finish(query, error=_internal(exc))
            return
        self._answer(query, operation, request)

    def _answer(self, query: zenoh.Query, operation: Callable[[dict[str, Any]], dict[str, Any]],
                request: dict[str, Any]) -> None:
        """Run ``operation`` on ``request`` and send its reply or error; never raises."""
        try:
            self._finish(query, ok=encode(operation(request)))
        except ProtocolError as exc:
            self._finish(query, error=exc.to_dict())
        except Exception as exc:
            logger.exception("internal error answering %s", query.key_expr)
            self._finish(query, error=_internal(exc))

    def _finish(self, query: zenoh.Query, ok: bytes | None = None, error: dict[str, str] | None = None) -> None:
        """Send the reply (see :meth:`_send`) and end the query; never raises."""
        try:
            self._send(query, ok=ok, error=error)
        finally:
            try:
                query.drop()
            except Exception:
                logger.debug("dropping a query failed", exc_info=True)

    def _heavy_client(self, operation: Callable[[dict[str, Any]], dict[str, Any]], request: dict[str, Any]) -> str | None:
        """The client to queue ``request`` under when it is heavy, None to answer it at once.

        Every ``create`` is heavy (it builds a world); so are the requests on a heavy session.
        """
        if operation == self._create:
            return _client_id(request, "create")
        if operation in (self._reset, self._step, self._close):
            client, session_id = request.get("client"), request.get("session")
            if isinstance(client, str) and isinstance(session_id, str):
                session = self.sessions.find(client, session_id)
                if session is not None and session.cost.heavy:
                    return client
        return None

    def _send(self, query: zenoh.Query, ok: bytes | None = None, error: dict[str, str] | None = None) -> None:
        """Send the ok reply ``ok`` or the err reply ``error``; never raises."""
        try:
            if ok is not None:
                query.reply(query.key_expr, ok)
                return
        except Exception as exc:
            logger.exception("sending the reply to %s failed", query.key_expr)
            error = _internal(exc)
        try:
            query.reply_err(encode(error))
        except Exception:
            logger.exception("sending an err reply to %s failed", query.key_expr)

    def _on_client_token(self, sample: zenoh.Sample) -> None:
        """Track the clients alive; close every session of a client whose token disappeared."""
        try:
            client = client_id_from_token(sample.key_expr)
        except ValueError:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            with self._handshaken_lock:
                self._alive.add(client)
                self._handshaken_lock.notify_all()
            return
        try:
            with self._handshaken_lock:
                self._handshaken.discard(client)
                self._alive.discard(client)
            closed = self.sessions.close_client(client)
            if closed:
                logger.info("client %s is gone: closing its %d session(s)", client, len(closed))
            for session in closed:
                _log_end(session, "client gone")
        except Exception:
            logger.exception("freeing the sessions of client %s failed", client)

    # ------------------------------------------------------------------ dispatch

    def handle(self, op: str, payload: bytes | zenoh.ZBytes) -> dict[str, Any]:
        """Answer one request: check its size, then decode it and run operation ``op``.

        :param op: the operation (last chunk of the query's key expression)
        :param payload: the raw request payload (its size is checked before it is copied)
        :return: the reply map (encoded by the caller)
        :raises ProtocolError: the error to send back
        """
        operation, request = self._decode(op, payload)
        return operation(request)

    def _decode(self, op: str, payload: bytes | zenoh.ZBytes) -> tuple[Callable[[dict[str, Any]], dict[str, Any]], dict[str, Any]]:
        """The operation ``op`` names and the decoded request (its size checked first).

        :raises ProtocolError: ``unknown_op``, ``too_large`` or a decoding error
        """
        operation = self._operations.get(op)
        if operation is None:
            raise ProtocolError(
                "unknown_op",
                f"no operation {op!r}; this simulator answers {', '.join(self._operations)} "
                f"on covrl/sim/{self.sim_id}/rpc/<op>",
            )
        if len(payload) > self.max_request_bytes:
            raise ProtocolError(
                "too_large",
                f"the {op} request is {len(payload)} bytes, this simulator accepts at most "
                f"{self.max_request_bytes} (limits.max_request_bytes); send less per request "
                "or start the simulator with a larger --max-request-bytes",
            )
        data = payload if isinstance(payload, bytes) else payload.to_bytes()
        return operation, decode_map(data, f"{op} request")

    def _hello(self, request: dict[str, Any]) -> dict[str, Any]:
        check_compatible(_field(request, "hello", "protocol", str), PROTOCOL_VERSION)
        client = _client_id(request, "hello")
        capabilities = request.get("capabilities", [])
        if not isinstance(capabilities, list) or not all(isinstance(c, str) for c in capabilities):
            raise ProtocolError("bad_request", "hello field 'capabilities' must be a list of strings")
        with self._handshaken_lock:
            self._handshaken.add(client)
        return {
            "protocol": PROTOCOL_VERSION,
            "simulator": dict(self.info),
            "capabilities": list(CAPABILITIES),
            "limits": {
                "max_request_bytes": self.max_request_bytes,
                "max_sessions": self.sessions.max_sessions,
                "max_envs_per_session": self.sessions.max_envs,
                "max_sessions_per_client": self.sessions.max_sessions_per_client,
                "max_request_work": self.sessions.budget.max_request_work,
                "max_memory_mb": self.sessions.budget.max_memory_bytes // (1024 * 1024),
            },
            "presets": {"observation": list(OBSERVATIONS), "reward": list(REWARDS)},
        }

    def _create(self, request: dict[str, Any]) -> dict[str, Any]:
        client = _client_id(request, "create")
        settings = request.get("settings")
        if settings is None:
            settings = {}
        if not isinstance(settings, dict):
            raise ProtocolError(
                "bad_request", f"create field 'settings' must be a map, got {type(settings).__name__}"
            )
        if not self._is_handshaken(client):
            raise ProtocolError(
                "no_handshake",
                f"client {client!r} has not completed a hello with this simulator; send hello first",
            )
        if not self._wait_alive(client, TOKEN_GRACE_SECONDS):
            raise ProtocolError(
                "no_handshake",
                f"client {client!r} holds no liveliness token {client_token(client)}: declare it before "
                "create (the simulator frees a client's sessions when its token disappears, so it opens "
                "none for a client without one)",
            )
        session = self.sessions.create(client, settings)
        try:
            stream = session.stream = SessionStream(self.zsession, self.sim_id)
        except Exception:
            self.sessions.close(client, session.id)
            raise
        if not self._is_handshaken(client):
            # The client's token disappeared while the world was being built: do not leak it.
            self.sessions.close(client, session.id)
            raise ProtocolError("no_handshake", f"client {client!r} went away during create; send hello again")
        world = session.world
        scenarios = session.settings.scenarios
        layouts = f"obstacles={session.settings.obstacles}" if scenarios is None else f"scenarios={len(scenarios)}"
        logger.info(
            "session %s created: client=%s stream=%s num_envs=%d size=%dx%d %s observation=%s",
            session.id[:8], client, stream.stream_id, session.num_envs, session.settings.width,
            session.settings.height, layouts, session.settings.observation,
        )
        return {
            "session": session.id,
            "stream": stream.stream_id,
            "num_envs": session.num_envs,
            "observation_space": world.observation_space,
            "action_space": world.action_space,
            "settings": session.settings.to_dict(),
        }

    def _reset(self, request: dict[str, Any]) -> dict[str, Any]:
        session = self._session(request, "reset")
        seed = request.get("seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED):
            raise ProtocolError("bad_request", f"reset field 'seed' must be null or an integer in 0..{MAX_SEED}, got {seed!r}")
        index = request.get("index")
        if index is not None and not isinstance(index, (list, np.ndarray)):
            raise ProtocolError(
                "bad_request", f"reset field 'index' must be null or a list of environment numbers, got {type(index).__name__}"
            )
        with session.lock:
            _check_open(session)
            reply = session.world.reset(seed=seed, index=index)
            self._publish(session, "reset", reply["index"])
        return reply

    def _step(self, request: dict[str, Any]) -> dict[str, Any]:
        session = self._session(request, "step")
        if "actions" not in request:
            raise ProtocolError("bad_request", "step request is missing field 'actions' (an integer Array of num_envs actions)")
        actions = request["actions"]
        if not isinstance(actions, (list, np.ndarray)):
            raise ProtocolError(
                "bad_request", f"step field 'actions' must be an integer Array, got {type(actions).__name__}"
            )
        # A list is turned into an array by the world, which refuses a ragged one (invalid_action).
        with session.lock:
            _check_open(session)
            reply = session.world.step(actions)
            self.sessions.record_steps(session)
            self._publish(session, "step", None)
        return reply

    def _close(self, request: dict[str, Any]) -> dict[str, Any]:
        client = _client_id(request, "close")
        session_id = _field(request, "close", "session", str)
        session = self.sessions.close(client, session_id)
        _log_end(session, "closed by its client")
        return {"closed": session.id}

    def _status(self, request: dict[str, Any]) -> dict[str, Any]:
        sessions, load = self.sessions.status()
        return {"simulator": dict(self.info), "protocol": PROTOCOL_VERSION, "sessions": sessions, "load": load}

    # ------------------------------------------------------------------ helpers

    def _is_handshaken(self, client: str) -> bool:
        with self._handshaken_lock:
            return client in self._handshaken

    def _wait_alive(self, client: str, timeout: float) -> bool:
        """Whether ``client``'s liveliness token is seen, waiting up to ``timeout`` seconds for it."""
        with self._handshaken_lock:
            return self._handshaken_lock.wait_for(lambda: client in self._alive, timeout=timeout)

    def _session(self, request: dict[str, Any], op: str) -> Session:
        """The session a reset/step request names, owned by the requesting client."""
        client = _client_id(request, op)
        session_id = _field(request, op, "session", str)
        return self.sessions.get(client, session_id)

    def _publish(self, session: Session, kind: str, index: np.ndarray | None) -> None:
        """Publish a Frame of ``session`` if a subscriber listens; a failure only gets logged."""
        stream = session.stream
        if stream is None or not stream.active:
            return
        try:
            stream.publish(session.world.frame(kind, index))
        except Exception:
            logger.exception("publishing a %s frame of session %s failed", kind, session.id[:8])


def _field(request: dict[str, Any], op: str, name: str, kind: type) -> Any:
    """Return ``request[name]``, raising ``bad_request`` when it is missing or not a ``kind``."""
    if name not in request:
        raise ProtocolError("bad_request", f"{op} request is missing field {name!r} ({kind.__name__})")
    value = request[name]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ProtocolError(
            "bad_request", f"{op} field {name!r} must be a {kind.__name__}, got {type(value).__name__}"
        )
    return value


def _client_id(request: dict[str, Any], op: str) -> str:
    """The request's ``client`` field, checked to be a valid id."""
    client = _field(request, op, "client", str)
    try:
        return validate_id(client, "client id")
    except ValueError as exc:
        raise ProtocolError("bad_request", f"{op} field 'client': {exc}") from None


def _check_open(session: Session) -> None:
    """Raise ``closed_session`` if ``session`` was closed while the request waited for its lock."""
    if session.closed:
        raise ProtocolError("closed_session", f"session {session.id[:8]}... was closed; create a new session")


def _internal(exc: BaseException) -> dict[str, str]:
    """The Error map of an unexpected exception."""
    return {
        "code": "internal",
        "message": f"simulator bug: {type(exc).__name__}: {exc}; the session may be unusable, "
        "the simulator keeps serving (see its log for the traceback)",
    }


def _log_end(session: Session, reason: str) -> None:
    """Log one line for a session that ended."""
    logger.info(
        "session %s ended (%s): client=%s num_envs=%d steps=%d",
        session.id[:8], reason, session.client, session.num_envs, session.steps,
    )
