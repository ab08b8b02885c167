"""Client side of the protocol: find a simulator, handshake, open sessions, reset and step.

Usage::

    from covrl.protocol.client import SimClient

    with SimClient("tcp/127.0.0.1:7447") as client:
        session = client.create(num_envs=8, width=9, height=9, obstacles=5, seed=0)
        first = session.reset(seed=0)
        out = session.step(np.zeros(session.num_envs, dtype=np.int64))
        session.close()

Every request is one Zenoh query on ``covrl/sim/{sim}/rpc/{op}``; the first reply is the
answer (PROTOCOL.md sections 1 and 4). The client watches the simulator's liveliness token and,
once it disappears, every request raises :class:`~covrl.protocol.errors.SimulatorLost`.

Replies are authenticated by their sender: Zenoh tells which Zenoh session replied (the reply's
replier id). ``hello`` is sent to every queryable on the key and waits for all of them: if two
Zenoh sessions answer as the simulator (an impostor, or two simulators with one id) the client
refuses both. Otherwise it pins the one that answered and, from then on, takes replies only
from it: a forged reply from anyone else is dropped (and counted in ``refused_replies``).
Queries go to every matching queryable, so a rogue one declared "complete" cannot capture them.
What this does not stop, without Zenoh access control, is a rogue queryable *reading* the
requests (session ids included): docs/deployment.md section 8 says what each set-up protects.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from covrl.protocol import keys, suspension
from covrl.protocol.codec import decode, decode_map, encode
from covrl.protocol.errors import ProtocolError, RequestTimeout, SimulatorLost, SimulatorUnreachable
from covrl.protocol.spaces import validate_space
from covrl.protocol.transport import check_not_forked, open_zenoh
from covrl.protocol.version import CAPABILITIES, PROTOCOL_VERSION, check_compatible

logger = logging.getLogger("covrl.client")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# ``create`` may draw many layouts, so it gets a longer timeout (PROTOCOL.md section 8).
CREATE_TIMEOUT = 10.0
# After a query ends with no reply at all, how long to wait for the liveliness DELETE that
# tells a dead simulator from a silent one (the DELETE trails a crash by a few milliseconds).
_LOST_GRACE = 0.5
# A suspension of this process that ended up to this long before the simulator's token
# disappeared explains the loss (Zenoh notices expired links within about a second of resuming).
_SUSPENSION_WINDOW = 5.0
# How often :func:`discover_simulators` asks again after an empty answer, in seconds.
_REDISCOVER_PAUSE = 0.05


def discover_simulators(zsession: zenoh.Session, timeout: float = 1.0) -> list[str]:
    """List the ids of the simulators alive, by a liveliness query on ``covrl/alive/sim/*``.

    An empty answer is asked again (every ``_REDISCOVER_PAUSE`` seconds) until ``timeout``:
    through a router, a liveliness query sent just after the session used a simulator was seen
    to come back empty for a few tens of milliseconds (Zenoh 1.10). So an empty list costs the
    whole ``timeout``; a non-empty one comes with the first answer that has it.

    :param zsession: an open Zenoh session (see :func:`covrl.protocol.transport.open_zenoh`)
    :param timeout: how long to wait for the answers, in seconds
    :return: the simulator ids, sorted, without duplicates
    """
    deadline = time.monotonic() + timeout
    while True:
        found = _simulator_tokens(zsession, max(deadline - time.monotonic(), 0.0))
        if found or time.monotonic() + _REDISCOVER_PAUSE >= deadline:
            return sorted(found)
        time.sleep(_REDISCOVER_PAUSE)


def _simulator_tokens(zsession: zenoh.Session, timeout: float) -> set[str]:
    """The simulator ids in one liveliness query's replies."""
    found: set[str] = set()
    for reply in zsession.liveliness().get(keys.SIM_TOKEN_ALL, timeout=timeout):
        sample = reply.ok
        if sample is None:
            continue
        try:
            found.add(keys.sim_id_from_token(sample.key_expr))
        except ValueError:
            continue  # a token under covrl/alive/sim/ that is not a valid id: not ours
    return found


def _serve_command(endpoints: list[str]) -> str:
    """The command that starts a simulator the client would reach."""
    listen = next((e for e in endpoints if e.startswith("tcp/")), DEFAULT_ENDPOINT)
    return f"covrl sim serve --listen {listen}"


class SimClient:
    """A connection to one simulator.

    Opens Zenoh, declares the client's liveliness token, waits for the simulator's token,
    sends ``hello`` and keeps watching the simulator: when its token disappears the client is
    *lost* and every later request raises :class:`SimulatorLost`.

    :param connect: endpoint(s) to connect to; ``None`` relies on Zenoh scouting (LAN multicast
        or the configuration file)
    :param sim_id: the simulator to use; ``None`` takes the first simulator seen
    :param zenoh_config: a Zenoh JSON5 configuration file; ``connect`` is added on top
    :param timeout: query timeout in seconds (``create`` uses at least ``CREATE_TIMEOUT``)
    :param discover_timeout: how long to wait for the simulator to appear, in seconds
    :param client_id: this client's id; default ``"client-"`` + 16 random hex characters
    :param spin: seconds to poll for a reply before blocking on it (default 0: block at once).
        Polling saves the wake-up of a blocked thread when the reply comes quickly and a core
        is free; on a busy machine it takes CPU from the simulator. It holds the GIL between
        polls, so leave it at 0 for clients used from several threads
    :raises SimulatorUnreachable: when no (matching) simulator answers in ``discover_timeout``
    :raises ProtocolError: code ``version_mismatch`` when the simulator refuses our protocol
    :raises ValueError: on a malformed endpoint or id
    """

    def __init__(
        self,
        connect: str | Sequence[str] | None = DEFAULT_ENDPOINT,
        *,
        sim_id: str | None = None,
        zenoh_config: str | None = None,
        timeout: float = 5.0,
        discover_timeout: float = 5.0,
        client_id: str | None = None,
        spin: float = 0.0,
    ) -> None:
        if not isinstance(spin, (int, float)) or isinstance(spin, bool) or not 0 <= spin < 1:
            raise ValueError(f"spin must be a number of seconds in [0, 1), got {spin!r}")
        self.spin = float(spin)
        self.endpoints: list[str] = [connect] if isinstance(connect, str) else list(connect or [])
        self.zenoh_config = zenoh_config
        self.timeout = float(timeout)
        self.client_id: str = keys.validate_id(
            client_id if client_id is not None else f"client-{secrets.token_hex(8)}", "client id"
        )
        wanted = keys.validate_id(sim_id, "simulator id") if sim_id is not None else None
        self.sim_id: str = ""
        self.hello: dict[str, Any] = {}
        self._closed = False
        self._lost = threading.Event()
        self._seen: list[str] = []  # simulator ids whose token is alive, in order of arrival
        self._seen_changed = threading.Condition()
        self._queriers: dict[str, zenoh.Querier] = {}
        self._queriers_lock = threading.Lock()  # threads stepping several sessions declare one Querier per op
        self._sim_zid: str | None = None  # the Zenoh session that answered hello
        self._lost_at: float | None = None  # monotonic time the simulator's token disappeared
        suspension.watch()  # started now, so that a later suspension is noticed
        self.refused_replies = 0
        self._sessions: dict[str, RemoteSession] = {}
        self._token = self._watcher = None

        self._zenoh = open_zenoh(connect=self.endpoints, config_file=zenoh_config)
        try:
            self._token = self._zenoh.liveliness().declare_token(keys.client_token(self.client_id))
            self._watcher = self._zenoh.liveliness().declare_subscriber(
                keys.SIM_TOKEN_ALL, self._on_sim_token, history=True
            )
            self._wait_for_simulator(wanted, float(discover_timeout))
            self.hello = self._handshake()
        except BaseException:
            self.close()
            raise

    # -- discovery and liveness -------------------------------------------------------------

    def _on_sim_token(self, sample: zenoh.Sample) -> None:
        """Liveliness callback (Zenoh thread): track simulators; detect the loss of ours."""
        try:
            sim = keys.sim_id_from_token(sample.key_expr)
        except ValueError:
            return
        with self._seen_changed:
            if sample.kind == zenoh.SampleKind.PUT:
                if sim not in self._seen:
                    self._seen.append(sim)
            else:
                if sim in self._seen:
                    self._seen.remove(sim)
                if sim == self.sim_id:
                    self._lost_at = time.monotonic()
                    self._lost.set()
            self._seen_changed.notify_all()

    def _wait_for_simulator(self, wanted: str | None, discover_timeout: float) -> str:
        """Block until the wanted simulator's token (or any, if ``wanted`` is None) is seen."""

        def found() -> str | None:
            """The simulator to use, if its token has been seen."""
            if wanted is None:
                return self._seen[0] if self._seen else None
            return wanted if wanted in self._seen else None

        with self._seen_changed:
            sim = self._seen_changed.wait_for(found, timeout=discover_timeout)
            others = list(self._seen)
            if sim is not None:
                self.sim_id = sim  # under the lock: a DELETE from now on marks us lost
                return sim
        where = ", ".join(self.endpoints)
        if self.zenoh_config is not None:
            config = f"the Zenoh config file {self.zenoh_config}"
            where = f"{where} and {config}" if where else f"{config} (its endpoints and scouting; no --connect)"
        elif not where:
            where = "Zenoh scouting (no --connect, no config file)"
        which = f"simulator {wanted!r}" if wanted is not None else "no covrl simulator"
        seen = f" (simulators seen: {', '.join(others)})" if others else ""
        raise SimulatorUnreachable(
            f"{which} {'not ' if wanted is not None else ''}found via {where} within "
            f"{discover_timeout:g} s{seen}. Is a simulator running there? "
            f"start one with: {_serve_command(self.endpoints)}"
        )

    def _handshake(self) -> dict[str, Any]:
        """Send ``hello`` and check the simulator's protocol version."""
        request = {
            "protocol": PROTOCOL_VERSION,
            "client": self.client_id,
            "capabilities": list(CAPABILITIES),
        }
        replies = self._send("hello", encode(request), None)
        answers = []
        while (answer := _next_reply(replies)) is not None:  # every replier, until the query ends
            answers.append(answer)
        ok_by_replier: dict[str | None, zenoh.Reply] = {}
        for answer in answers:
            if answer.ok is not None:
                ok_by_replier.setdefault(_replier(answer), answer)
        if len(ok_by_replier) > 1:
            raise SimulatorUnreachable(
                f"{len(ok_by_replier)} Zenoh sessions answered hello as simulator {self.sim_id!r} "
                f"(Zenoh ids {', '.join(sorted(str(z) for z in ok_by_replier))}): an impostor, or two "
                "simulators started with the same id. Refusing to use either: give each simulator its "
                "own --id, and use Zenoh access control so that only simulators may declare queryables "
                "(docs/deployment.md, TLS and authentication)"
            )
        if ok_by_replier:
            (self._sim_zid, chosen), = ok_by_replier.items()
        else:
            chosen = answers[0] if answers else None
        try:
            reply = self._interpret("hello", chosen, None)
        except RequestTimeout as exc:
            raise SimulatorUnreachable(
                f"simulator {self.sim_id!r} is announced but did not answer hello: {exc.message}"
            ) from None
        check_compatible(PROTOCOL_VERSION, reply.get("protocol", ""))
        return reply

    @property
    def lost(self) -> bool:
        """Whether the simulator's liveliness token has disappeared."""
        return self._lost.is_set()

    def _lost_error(self) -> SimulatorLost:
        """The error of a lost simulator; it says so when this process had been suspended instead."""
        since_loss = time.monotonic() - self._lost_at if self._lost_at is not None else 0.0
        suspended = suspension.watch().suspended_within(since_loss + _SUSPENSION_WINDOW)
        if suspended is not None:
            return SimulatorLost(
                f"lost simulator {self.sim_id!r}, most likely because this process did not run for "
                f"{suspended:.0f} s (stopped with SIGSTOP or Ctrl-Z, paused in a debugger, or starved), "
                "longer than Zenoh's lease: its links expired and the simulator freed this client's "
                "sessions. The simulator itself may well be running: open a new SimClient"
            )
        return SimulatorLost(
            f"simulator {self.sim_id!r} is gone: its liveliness token {keys.sim_token(self.sim_id)} "
            "disappeared (it stopped, crashed, or the network to it failed) and its sessions are "
            f"lost. Start it again ({_serve_command(self.endpoints)}) and open a new SimClient"
        )

    # -- requests ---------------------------------------------------------------------------

    def _querier(self, op: str) -> zenoh.Querier:
        """The Querier of ``op`` with the default timeout, declared once (the key is reused).

        Declared under a lock: two threads declaring it at once each got one, and the Querier
        that was not kept was dropped, which ended its query with no reply ("sent no reply").
        """
        querier = self._queriers.get(op)
        if querier is not None:
            return querier
        with self._queriers_lock:
            querier = self._queriers.get(op)
            if querier is not None:
                return querier
            querier = self._zenoh.declare_querier(
                keys.rpc_key(self.sim_id, op),
                timeout=self.timeout,
                # Deliver the (single) reply at once instead of at the end of the query.
                consolidation=zenoh.ConsolidationMode.NONE,
                # Every matching queryable, not just a "complete" one that may be a rogue's.
                target=zenoh.QueryTarget.ALL,
            )
            self._queriers[op] = querier
            return querier

    def request(self, op: str, payload: dict[str, Any], timeout: float | None = None) -> dict:
        """Send one raw request and return the decoded reply map.

        The payload is sent as is (add ``"client"`` yourself where the operation needs it).

        :param op: operation name (``"hello"``, ``"create"``, ``"reset"``, ``"step"``, ...)
        :param payload: the request map; NumPy arrays are encoded as Arrays
        :param timeout: seconds to wait for the reply; default: the client's ``timeout``
        :return: the reply map (Arrays decoded to read-only NumPy arrays)
        :raises ProtocolError: with the simulator's ``code`` and ``message`` on an err reply
        :raises SimulatorLost: when the simulator's token is gone (before or during the request)
        :raises RequestTimeout: when no reply arrives in time
        :raises ForkedProcessError: in a process forked from the one that opened this client
            (Zenoh would hang there): use the ``spawn`` start method
        """
        return self.send_request(op, payload, timeout).result()

    def send_request(self, op: str, payload: dict[str, Any], timeout: float | None = None) -> PendingReply:
        """Send one raw request and return at once; :meth:`PendingReply.result` waits for the reply.

        The same request as :meth:`request` (which is ``send_request(...).result()``), for callers
        that work while the simulator answers (the overlapped rollouts of ``trainer.overlap``).

        :raises SimulatorLost: when the simulator's token is already gone
        :raises ForkedProcessError: in a process forked after this client was opened
        """
        check_not_forked()
        if self._lost.is_set():
            raise self._lost_error()
        if self._closed:
            raise ProtocolError("bad_request", "this SimClient is closed; open a new one")
        return PendingReply(self, op, self._send(op, encode(payload), timeout), timeout)

    def _send(self, op: str, data: bytes, timeout: float | None) -> Any:
        """Send the query of ``op``; return Zenoh's handler of its replies."""
        if timeout is None:
            return self._querier(op).get(payload=data)
        return self._zenoh.get(
            keys.rpc_key(self.sim_id, op),
            payload=data,
            timeout=timeout,
            consolidation=zenoh.ConsolidationMode.NONE,
            target=zenoh.QueryTarget.ALL,
        )

    def _from_simulator(self, reply: zenoh.Reply, op: str) -> bool:
        """Whether ``reply`` comes from the simulator that answered hello (else it is dropped).

        Err replies that carry no replier id are kept (Zenoh's own); a timeout that Zenoh
        attributes to another session is dropped too, and the request then ends as "no reply"
        (a :class:`RequestTimeout` all the same).
        """
        replier = _replier(reply)
        if self._sim_zid is None or replier == self._sim_zid or (replier is None and reply.ok is None):
            return True
        self.refused_replies += 1
        logger.warning(
            "dropped a reply to %r from Zenoh session %s, not simulator %r (Zenoh session %s): a forged reply",
            op, replier, self.sim_id, self._sim_zid,
        )
        return False

    def _interpret(self, op: str, reply: zenoh.Reply | None, timeout: float | None) -> dict:
        """The decoded reply map of ``reply`` (None: the query ended without one), or the error."""
        if reply is not None:
            sample = reply.ok
            if sample is not None:
                return decode_map(sample.payload.to_bytes(), f"{op} reply")
            raw = reply.err.payload.to_bytes()
            try:
                error = decode(raw)
            except ProtocolError:
                error = None  # not MessagePack: an error raised by Zenoh itself ("Timeout")
            if isinstance(error, dict):
                raise ProtocolError.from_dict(error)
            if self._lost.is_set():
                raise self._lost_error()
            waited = self.timeout if timeout is None else timeout
            raise RequestTimeout(
                f"simulator {self.sim_id!r} did not answer {op!r} within {waited:g} s "
                f"(Zenoh: {raw[:80].decode('utf-8', 'replace')}); it may be overloaded or "
                "stuck: check its log, or raise the client's timeout"
            )
        # No reply at all: the simulator died (its token DELETE is a few ms behind) or did
        # not serve the query.
        if self._lost.wait(_LOST_GRACE):
            raise self._lost_error()
        raise RequestTimeout(
            f"simulator {self.sim_id!r} sent no reply to {op!r}: no queryable answered on "
            f"{keys.rpc_key(self.sim_id, op)}. It may be shutting down; check that it is running"
        )

    # -- operations -------------------------------------------------------------------------

    def create(self, **settings: Any) -> RemoteSession:
        """Open a session on the simulator (PROTOCOL.md section 4.2).

        :param settings: any of the Settings keys (``width``, ``height``, ``obstacles``,
            ``scenarios``, ``num_envs``, ``seed``, ``max_steps``, ``observation``, ``reward``,
            ``autoreset``, ``completable``, ``initial_coverage``); omitted keys take defaults
        :return: the new session (reset it before stepping)
        :raises ProtocolError: e.g. ``invalid_settings`` or ``limit_reached``
        """
        reply = self.request(
            "create",
            {"client": self.client_id, "settings": settings},
            timeout=max(self.timeout, CREATE_TIMEOUT),
        )
        session = RemoteSession(self, reply)
        self._sessions[session.id] = session
        return session

    def status(self) -> dict[str, Any]:
        """Ask the simulator for its status (PROTOCOL.md section 4.6).

        :return: the status reply (simulator, protocol, sessions, load)
        """
        return self.request("status", {})

    def close(self) -> None:
        """Close the open sessions (best effort), withdraw the client token, close Zenoh.

        Never raises: what fails is logged (the simulator frees our sessions anyway once our
        token disappears). Zenoh's own close can time out (after about 10 s, with a simulator
        that is frozen, or a link that is reconnecting). Safe to call more than once.
        """
        if self._closed:
            return
        if not self._lost.is_set() and self.hello:
            for session in list(self._sessions.values()):
                try:
                    session.close()
                except Exception as exc:  # timeouts, a lost simulator, Zenoh errors
                    logger.info(
                        "closing session %s... on %s failed (%s); the simulator frees it when our token disappears",
                        session.id[:8], self.sim_id, exc,
                    )
        self._closed = True
        for entity in (*self._queriers.values(), self._watcher, self._token):
            if entity is not None:
                try:
                    entity.undeclare()
                except Exception:
                    logger.debug("undeclaring %r failed", entity, exc_info=True)
        self._queriers.clear()
        try:
            self._zenoh.close()
        except Exception as exc:  # e.g. zenoh.ZError "close operation timed out"
            logger.warning("closing the Zenoh session of client %s failed: %s (ignored)", self.client_id, exc)

    def __enter__(self) -> SimClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "lost" if self.lost else ("closed" if self._closed else "open")
        return f"SimClient(sim_id={self.sim_id!r}, client_id={self.client_id!r}, {state})"


def _next_reply(replies: Any, spin: float = 0.0) -> zenoh.Reply | None:
    """The next reply of a query, or None once the query has ended; polls ``spin`` seconds before blocking."""
    try:
        if spin > 0:
            clock = time.perf_counter
            deadline = clock() + spin
            while clock() < deadline:
                reply = replies.try_recv()
                if reply is not None:
                    return reply
        return replies.recv()
    except zenoh.ZError:
        return None


def _replier(reply: zenoh.Reply) -> str | None:
    """The Zenoh id of the session that sent ``reply`` (None for Zenoh's own replies)."""
    replier = reply.replier_id
    return None if replier is None else str(replier.zid)


class PendingReply:
    """A request sent by :meth:`SimClient.send_request` whose reply has not been read yet.

    :param client: the client that sent it
    :param op: the operation
    :param replies: Zenoh's handler of the query's replies
    :param timeout: the request's timeout (None: the client's)
    """

    def __init__(self, client: SimClient, op: str, replies: Any, timeout: float | None) -> None:
        self.client, self.op, self._replies, self._timeout = client, op, replies, timeout

    def result(self) -> dict:
        """Wait for the reply and return its decoded map (errors as :meth:`SimClient.request` raises them)."""
        client = self.client
        while (reply := _next_reply(self._replies, client.spin)) is not None and not client._from_simulator(reply, self.op):
            pass
        return client._interpret(self.op, reply, self._timeout)


class RemoteSession:
    """A session opened on a simulator by :meth:`SimClient.create`.

    :param client: the client that created it
    :param reply: the ``create`` reply
    :ivar id: the session id (a secret: it grants access to the session)
    :ivar stream: the session's stream id (protocol 1.2): ``covrl watch --stream`` shows its frames;
        not a secret, it grants nothing else. None when the simulator sent none (no stream, or older)
    :ivar num_envs: number of environments stepped together
    :ivar observation_space: the observation Space map (see :mod:`covrl.protocol.spaces`)
    :ivar action_space: the action Space map
    :ivar settings: the settings in force, defaults filled in
    """

    def __init__(self, client: SimClient, reply: dict[str, Any]) -> None:
        try:
            self.id: str = keys.validate_id(reply["session"], "session id")
            stream = reply.get("stream")
            self.stream: str | None = None if stream is None else keys.validate_id(stream, "stream id")
            self.num_envs: int = int(reply["num_envs"])
            self.observation_space: dict[str, Any] = validate_space(reply["observation_space"])
            self.action_space: dict[str, Any] = validate_space(reply["action_space"])
            self.settings: dict[str, Any] = reply["settings"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(
                "bad_request", f"the simulator sent a malformed create reply ({exc!r})"
            ) from None
        self.client = client
        self.closed = False
        # Step requests differ only in their actions: build the map once and reuse it.
        self._step_request: dict[str, Any] = {
            "client": client.client_id,
            "session": self.id,
            "actions": None,
        }

    def reset(self, seed: int | None = None, index: Sequence[int] | None = None) -> dict:
        """Reset environments (PROTOCOL.md section 4.3).

        :param seed: re-seeds the session's layout generator first (``None``: keep it)
        :param index: environments to reset (``None``: all of them)
        :return: the reset reply: ``obs``, ``info`` and ``index``
        """
        return self.client.request(
            "reset",
            {
                "client": self.client.client_id,
                "session": self.id,
                "seed": None if seed is None else int(seed),
                "index": None if index is None else [int(i) for i in index],
            },
        )

    def step(self, actions: np.ndarray) -> dict:
        """Step every environment once (PROTOCOL.md section 4.4).

        :param actions: one integer action per environment, shape ``(num_envs,)``
        :return: the step reply: ``obs``, ``reward``, ``terminated``, ``truncated``, ``info``,
            ``final``, ``reset``
        :raises ProtocolError: ``wrong_action_count``, ``invalid_action``, ``needs_reset``, ...
        """
        return self.step_send(actions).result()

    def step_send(self, actions: np.ndarray) -> PendingReply:
        """Send a step request and return at once; its ``result()`` is :meth:`step`'s reply.

        :param actions: one integer action per environment, shape ``(num_envs,)``
        """
        request = self._step_request
        request["actions"] = actions if isinstance(actions, np.ndarray) else np.asarray(actions)
        return self.client.send_request("step", request)

    def close(self) -> None:
        """Close the session on the simulator. Safe to call more than once."""
        if self.closed:
            return
        self.closed = True
        self.client._sessions.pop(self.id, None)
        self.client.request("close", {"client": self.client.client_id, "session": self.id})

    def __enter__(self) -> RemoteSession:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"RemoteSession(id={self.id[:8]!r}..., num_envs={self.num_envs}, "
            f"sim_id={self.client.sim_id!r})"
        )
