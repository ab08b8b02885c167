"""Start a covrl simulator as a child process on a free loopback port.

``covrl train``, ``covrl eval`` and the benchmarks use this without ``--connect``, so the
simulator and its client stay two processes talking over Zenoh even on one machine: nothing on
the client's side imports the simulator's code.
"""

from __future__ import annotations

import ctypes
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from types import TracebackType
from typing import IO


def _terminate_with_parent() -> None:
    """Run in the child before exec (Linux): deliver SIGTERM to it when the trainer dies, even by SIGKILL.

    Linux sends it when the *thread* that forked the child ends, not the process: children are
    therefore forked by :func:`_spawn` on one thread that lives as long as the process.
    """
    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)


_spawner: ThreadPoolExecutor | None = None
_spawner_lock = threading.Lock()


def _forget_spawner() -> None:
    """In a forked child: the spawning thread did not come along (fork copies only the calling
    thread), so the child makes its own when it first needs one instead of waiting on a ghost."""
    global _spawner, _spawner_lock
    _spawner, _spawner_lock = None, threading.Lock()


os.register_at_fork(after_in_child=_forget_spawner)


def _spawn(*args: object, **kwargs: object) -> subprocess.Popen:
    """``subprocess.Popen(*args, **kwargs)`` run on the process's one spawning thread.

    A simulator started from a short-lived thread (a worker that builds an environment and ends)
    would otherwise get its death signal as soon as that thread ends, and stop under its clients.
    """
    global _spawner
    with _spawner_lock:
        if _spawner is None:
            _spawner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="covrl-local-sim-spawner")
    return _spawner.submit(subprocess.Popen, *args, **kwargs).result()


class SimulatorStartError(RuntimeError):
    """The local simulator process did not print its ready line."""


def free_port(host: str = "127.0.0.1") -> int:
    """
    Ask the OS for a TCP port that is free right now on ``host``.

    :return: the port number (another process may still take it before it is used).
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


class LocalSimulator:
    """
    A ``python -m covrl.sim_server serve`` child process listening on ``tcp/127.0.0.1:<port>``.

    Use it as a context manager::

        with LocalSimulator() as sim:
            env = RemoteCoverageEnv(connect=sim.endpoint, sim_id=sim.sim_id)

    :param sim_id: the simulator id (default ``local-`` + 8 random hex characters).
    :param port: the TCP port to listen on (default: a free one).
    :param ready_timeout: seconds to wait for the ``covrl-sim <id> ready on ...`` line.
    :param extra_args: more ``covrl sim serve`` arguments, e.g. ``["--max-envs", "64"]``.
    """

    def __init__(
        self,
        sim_id: str | None = None,
        port: int | None = None,
        ready_timeout: float = 30.0,
        extra_args: tuple[str, ...] | list[str] = (),
    ) -> None:
        self.sim_id = sim_id or f"local-{secrets.token_hex(4)}"
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.ready_timeout = ready_timeout
        self.command = [
            sys.executable, "-m", "covrl.sim_server", "serve",
            "--listen", self.endpoint, "--id", self.sim_id, *extra_args,
        ]  # fmt: skip
        self.process: subprocess.Popen | None = None
        self._stdout: IO[bytes] | None = None
        self._stderr: IO[bytes] | None = None

    def start(self) -> "LocalSimulator":
        """
        Start the process and wait for its ready line.

        :return: ``self``.
        :raises SimulatorStartError: when the process exits or stays silent for ``ready_timeout``
            seconds; the message carries the end of the server's stderr.
        """
        # Files rather than pipes: nobody has to keep reading them while training runs.
        self._stdout = tempfile.TemporaryFile()
        self._stderr = tempfile.TemporaryFile()
        self.process = _spawn(
            self.command,
            stdin=subprocess.DEVNULL,
            stdout=self._stdout,
            stderr=self._stderr,
            # Its own process group: a terminal's Ctrl-C reaches only the trainer, which saves a
            # checkpoint first and then stops the simulator itself.
            process_group=0,
            preexec_fn=_terminate_with_parent if sys.platform.startswith("linux") else None,
        )
        ready = f"covrl-sim {self.sim_id} ready on".encode()
        deadline = time.monotonic() + self.ready_timeout
        while ready not in self._read(self._stdout):
            if self.process.poll() is not None:
                self._fail(f"the local simulator exited with code {self.process.returncode} before it was ready")
            if time.monotonic() > deadline:
                self._fail(f"the local simulator printed no ready line within {self.ready_timeout:g} s")
            time.sleep(0.05)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the process to shut down (SIGTERM), kill it after ``timeout`` seconds. Safe to call twice."""
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        for handle in (self._stdout, self._stderr):
            if handle is not None:
                handle.close()
        self._stdout = self._stderr = None

    def stderr_text(self, limit: int = 4000) -> str:
        """
        :return: the last ``limit`` bytes the server wrote to stderr, as text.
        """
        if self._stderr is None:
            return ""
        size = os.fstat(self._stderr.fileno()).st_size
        return os.pread(self._stderr.fileno(), limit, max(0, size - limit)).decode(errors="replace")

    def __enter__(self) -> "LocalSimulator":
        return self.start()

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()

    def _fail(self, what: str) -> None:
        stderr = self.stderr_text().strip() or "(nothing on stderr)"
        self.stop()
        raise SimulatorStartError(f"{what}; command: {' '.join(self.command)}; its stderr:\n{stderr}")

    @staticmethod
    def _read(handle: IO[bytes]) -> bytes:
        return os.pread(handle.fileno(), 1 << 16, 0)
