"""Shared fixtures: real simulator processes and raw Zenoh clients on loopback.

Everything here talks over real Zenoh (no transport mocks). Each simulator process listens on
its own free loopback port with multicast scouting disabled, so tests never see each other.

Fixtures
    ``start_sim_server``  factory: ``start_sim_server(*extra_args, sim_id=None)`` starts
                          ``python -m covrl.sim_server serve --listen tcp/127.0.0.1:<free port> --id <id>``
                          and returns a :class:`SimProcess` once its ready line is printed;
                          at teardown every process still running gets SIGTERM and must exit 0.
    ``sim_server``        one default simulator: yields ``(endpoint, sim_id)``.
    ``zenoh_session``     factory: ``zenoh_session(endpoint)`` opens a peer Zenoh session
                          connected to ``endpoint`` (closed at teardown).

Helpers (import them with ``from conftest import ...``)
    :func:`free_port`, :func:`unique_id`, :func:`wait_for_simulator`, :func:`rpc`,
    :class:`RawClient` (a minimal protocol client built from raw Zenoh + ``protocol.codec``),
    :func:`covrl_in_process` (a ``covrl`` command run by this interpreter, for refusals).

Hooks
    ``SB3_LOGDIR`` points at one temporary folder for the whole run, removed at its end (SB3's
    ``learn`` without a logger of its own makes a log folder there).
"""

from __future__ import annotations

import contextlib
import faulthandler
import os
import queue
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest
import zenoh

from covrl.protocol.codec import decode, encode
from covrl.protocol.keys import client_token, rpc_key, sim_token
from covrl.protocol.transport import open_zenoh
from covrl.protocol.version import PROTOCOL_VERSION

REPO_ROOT = Path(__file__).resolve().parent.parent
READY_TIMEOUT = 30.0  # seconds a simulator may take to print its ready line
EXIT_TIMEOUT = 15.0  # seconds a simulator may take to exit after SIGTERM
REQUEST_TIMEOUT = 10.0


def pytest_configure(config: pytest.Config) -> None:
    """Point SB3's default log folder (made by every ``learn`` without a logger) into one folder we remove."""
    config._sb3_logdir = tempfile.TemporaryDirectory(prefix="covrl-tests-sb3-")
    os.environ["SB3_LOGDIR"] = config._sb3_logdir.name


def pytest_unconfigure(config: pytest.Config) -> None:
    """Remove the folder of :func:`pytest_configure`."""
    logdir = getattr(config, "_sb3_logdir", None)
    if logdir is not None:
        logdir.cleanup()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def dead_endpoint() -> Iterator[str]:
    """A loopback TCP endpoint nothing listens on, its port held bound until the block ends.

    Unlike :func:`free_port`'s, no other test's process can take the port meanwhile (one once did,
    and a trainer meant to find nothing there rightly connected to its simulator).
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as held:
        held.bind(("127.0.0.1", 0))  # bound, never listening: connections are refused
        yield f"tcp/127.0.0.1:{held.getsockname()[1]}"


def unique_id(prefix: str = "test") -> str:
    """A simulator or client id unlikely to collide with any other test's: ``<prefix>-<8 hex>``."""
    return f"{prefix}-{secrets.token_hex(4)}"


class SimProcess:
    """A ``python -m covrl.sim_server serve`` subprocess listening on a loopback port.

    stdout is drained by a thread (lines are kept in :attr:`stdout_lines`); stderr (the log)
    goes to a temporary file readable with :meth:`log`.

    :param extra_args: more ``serve`` arguments, e.g. ``["--max-sessions", "1"]``
    :param sim_id: the simulator id (default: a unique one)
    :param endpoint: where to listen (default: a free loopback port), e.g. a killed simulator's
    """

    def __init__(self, extra_args: tuple[str, ...] = (), sim_id: str | None = None, endpoint: str | None = None) -> None:
        self.sim_id = sim_id or unique_id("sim")
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        self.stdout_lines: list[str] = []
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._stderr = tempfile.TemporaryFile(mode="w+", encoding="utf-8")
        command = [
            sys.executable, "-m", "covrl.sim_server", "serve",
            "--listen", self.endpoint, "--id", self.sim_id, *extra_args,
        ]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.process = subprocess.Popen(
            command, cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=self._stderr, text=True
        )
        threading.Thread(target=self._drain_stdout, daemon=True).start()

    def _drain_stdout(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.stdout_lines.append(line.rstrip("\n"))
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def wait_ready(self, timeout: float = READY_TIMEOUT) -> str:
        """Wait for the ready line ``covrl-sim <id> ready on <endpoints>`` and return it.

        :raises AssertionError: when the process exits or prints something else first, or on timeout
        """
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            try:
                line = self._lines.get(timeout=max(remaining, 0.01))
            except queue.Empty:
                raise AssertionError(f"simulator {self.sim_id} printed no ready line in {timeout}s; log:\n{self.log()}") from None
            if line is None:
                self.process.wait(timeout=EXIT_TIMEOUT)
                raise AssertionError(
                    f"simulator {self.sim_id} exited with {self.process.returncode} before its ready line; log:\n{self.log()}"
                )
            if line.startswith(f"covrl-sim {self.sim_id} ready on "):
                return line

    def log(self) -> str:
        """Everything the process wrote to stderr so far."""
        self._stderr.flush()
        self._stderr.seek(0)
        return self._stderr.read()

    def signal(self, signum: int = signal.SIGTERM) -> int:
        """Send ``signum`` and wait for the process to exit; return its exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signum)
        try:
            return self.process.wait(timeout=EXIT_TIMEOUT)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            raise AssertionError(f"simulator {self.sim_id} did not exit {EXIT_TIMEOUT}s after {signal.Signals(signum).name}") from None

    def stop(self) -> int:
        """SIGTERM the process (if it is still running) and return its exit code."""
        return self.signal(signal.SIGTERM)


@pytest.fixture
def start_sim_server() -> Iterator[Callable[..., SimProcess]]:
    """Factory fixture: ``start_sim_server(*extra_args, sim_id=None, endpoint=None)`` -> a ready :class:`SimProcess`.

    At teardown each process still running is stopped with SIGTERM and must exit with code 0.
    """
    started: list[SimProcess] = []

    def start(*extra_args: str, sim_id: str | None = None, endpoint: str | None = None) -> SimProcess:
        sim = SimProcess(tuple(extra_args), sim_id=sim_id, endpoint=endpoint)
        started.append(sim)
        sim.wait_ready()
        return sim

    yield start
    failures = []
    for sim in started:
        already_exited = sim.process.poll() is not None
        code = sim.stop()
        if not already_exited and code != 0:
            failures.append(f"simulator {sim.sim_id} exited with {code} after SIGTERM; log:\n{sim.log()}")
    assert not failures, "\n".join(failures)


@pytest.fixture
def sim_server(start_sim_server: Callable[..., SimProcess]) -> tuple[str, str]:
    """A running default simulator: ``(endpoint, sim_id)``; it must exit cleanly at teardown."""
    sim = start_sim_server()
    return sim.endpoint, sim.sim_id


@pytest.fixture
def zenoh_session() -> Iterator[Callable[[str], zenoh.Session]]:
    """Factory fixture: ``zenoh_session(endpoint)`` -> a peer Zenoh session connected to it."""
    opened: list[zenoh.Session] = []

    def open_one(endpoint: str) -> zenoh.Session:
        zsession = open_zenoh(connect=[endpoint])
        opened.append(zsession)
        return zsession

    yield open_one
    for zsession in opened:
        if not zsession.is_closed():
            zsession.close()


def wait_for_simulator(zsession: zenoh.Session, sim_id: str, timeout: float = READY_TIMEOUT) -> None:
    """Block until ``sim_id``'s liveliness token is visible from ``zsession``.

    The simulator declares its queryable before its token, so requests can be sent right after.

    :raises AssertionError: when the token is not seen within ``timeout`` seconds
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(reply.ok is not None for reply in zsession.liveliness().get(sim_token(sim_id), timeout=1.0)):
            return
        time.sleep(0.05)
    raise AssertionError(f"simulator {sim_id} not seen on liveliness within {timeout}s")


@dataclass
class RpcReply:
    """One decoded reply: ``ok`` True for an ok reply (``value`` the result), False for an err
    reply (``value`` the Error map)."""

    ok: bool
    value: Any

    @property
    def code(self) -> str | None:
        """The error code of an err reply (None for an ok reply)."""
        return None if self.ok else self.value.get("code")


def rpc(
    zsession: zenoh.Session,
    sim_id: str,
    op: str,
    payload: Any,
    *,
    raw: bool = False,
    timeout: float = REQUEST_TIMEOUT,
) -> RpcReply:
    """Send one request and return its only reply.

    :param payload: the request (encoded with ``protocol.codec``), or bytes sent as-is with ``raw``
    :raises AssertionError: when there is not exactly one reply
    """
    data = payload if raw else encode(payload)
    replies = list(zsession.get(rpc_key(sim_id, op), payload=data, timeout=timeout))
    assert len(replies) == 1, f"{op}: expected exactly one reply, got {len(replies)}"
    reply = replies[0]
    if reply.ok is not None:
        return RpcReply(True, decode(reply.ok.payload.to_bytes()))
    return RpcReply(False, decode(reply.err.payload.to_bytes()))


class RawClient:
    """A minimal protocol client over its own Zenoh session: token, hello, then raw requests.

    For black-box tests of a simulator; the real client is ``protocol.client.SimClient``.

    :param endpoint: the simulator's (or a router's) endpoint
    :param sim_id: the simulator to talk to
    :param client_id: this client's id (default: a unique one)
    :param token: declare the client's liveliness token (as a real client must)
    :param hello: send ``hello`` right away
    """

    def __init__(
        self, endpoint: str, sim_id: str, client_id: str | None = None, *, token: bool = True, hello: bool = True
    ) -> None:
        self.sim_id = sim_id
        self.client_id = client_id or unique_id("client")
        self.zsession = open_zenoh(connect=[endpoint])
        self.token = self.zsession.liveliness().declare_token(client_token(self.client_id)) if token else None
        wait_for_simulator(self.zsession, sim_id)
        if hello:
            reply = self.request("hello", {"protocol": PROTOCOL_VERSION, "client": self.client_id, "capabilities": []})
            assert reply.ok, reply.value

    def request(self, op: str, payload: Any, *, raw: bool = False) -> RpcReply:
        """Send one request (see :func:`rpc`)."""
        return rpc(self.zsession, self.sim_id, op, payload, raw=raw)

    def create(self, **settings: Any) -> dict[str, Any]:
        """Create a session (asserting success) and return the create reply."""
        reply = self.request("create", {"client": self.client_id, "settings": settings})
        assert reply.ok, reply.value
        return reply.value

    def close(self) -> None:
        """Close the Zenoh session (the client's token disappears with it)."""
        if not self.zsession.is_closed():
            self.zsession.close()

    def __enter__(self) -> RawClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def covrl_in_process(capfd: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """Run ``covrl ARGS`` in this interpreter and return ``(exit code, stdout, stderr)``.

    For commands that are refused before they start anything: it saves the 3 s or so of a new
    interpreter loading torch. ``capfd`` (not ``capsys``: a command may register faulthandler on
    stderr's file descriptor) captures the output. The signal handlers a command installs
    (SIGTERM, SIGUSR1) are put back afterwards.
    """
    from covrl.cli import main

    sigterm = signal.getsignal(signal.SIGTERM)
    capfd.readouterr()  # only this command's output
    try:
        code = main(list(args))
    except SystemExit as exc:  # argparse's refusals
        code = exc.code if isinstance(exc.code, int) else 2
    finally:
        signal.signal(signal.SIGTERM, sigterm)
        faulthandler.unregister(signal.SIGUSR1)
    out = capfd.readouterr()
    return code, out.out, out.err
