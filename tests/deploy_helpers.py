"""Helpers of the deployment, security and fault tests: ``covrl`` commands as real processes.

``tests/conftest.py`` starts plain simulators (``covrl sim serve --listen tcp/...``); the
deployment tests also need routers, simulators that only connect (to a router, with a Zenoh
configuration file), trainers, and TLS material. Everything runs on loopback.

Fixtures (import them into a test module to use them)
    ``covrl_process``  factory: ``covrl_process(*args, ready=PREFIX, env=None, cwd=None)`` starts
                       ``python -m covrl ARGS`` and returns a :class:`CovrlProcess` once a stdout
                       line starts with ``ready`` (no waiting when ``ready`` is None). At teardown
                       every process still running is stopped (SIGTERM, then SIGKILL).
    ``module_processes``  the same, shared by the tests of a module.
    ``tls_material``   a directory with a CA, a router certificate for ``localhost`` and
                       ``127.0.0.1`` (made by ``deploy/zenoh/make-certs.sh``) and a users file.

Helpers
    :func:`start_router`, :func:`start_sim`, :func:`zenoh_config_file` (copy a shipped
    ``deploy/zenoh`` configuration with overrides), :func:`wait_until`, :func:`covrl_command`.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest
import zenoh

from conftest import free_port

REPO_ROOT = Path(__file__).resolve().parent.parent
DEPLOY_ZENOH = REPO_ROOT / "deploy" / "zenoh"
READY_TIMEOUT = 30.0  # seconds a process may take to print its ready line
EXIT_TIMEOUT = 15.0  # seconds a process may take to exit after SIGTERM

# Users of the test dictionary file (``user:password``) and their passwords.
TEST_USERS = {"sim": "sim-test-password", "trainer": "trainer-test-password"}


def covrl_command(*args: str) -> list[str]:
    """The argv that runs ``covrl ARGS`` with this interpreter (no reliance on PATH)."""
    return [sys.executable, "-m", "covrl", *args]


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """Environment of a child process: ours, unbuffered, this interpreter's bin first on PATH."""
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PATH": bin_dir + os.pathsep + os.environ.get("PATH", "")}
    env.update(extra or {})
    return env


class CovrlProcess:
    """A child process whose stdout lines are collected and whose stderr goes to a file.

    :param argv: the command line
    :param env: the environment (default: :func:`child_env`)
    :param cwd: the working directory (default: the repository root)
    :param name: a short name for messages
    """

    def __init__(self, argv: list[str], env: dict[str, str] | None = None, cwd: str | Path | None = None, name: str = "") -> None:
        self.argv = argv
        self.name = name or " ".join(argv[2:5])
        self.stdout_lines: list[str] = []
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._stderr = tempfile.TemporaryFile(mode="w+", encoding="utf-8", errors="replace")
        self.process = subprocess.Popen(
            argv,
            cwd=cwd or REPO_ROOT,
            env=env or child_env(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            errors="replace",
        )
        threading.Thread(target=self._drain, daemon=True).start()

    @property
    def pid(self) -> int:
        """The process id."""
        return self.process.pid

    def _drain(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            line = line.rstrip("\n")
            self.stdout_lines.append(line)
            self._lines.put(line)
        self._lines.put(None)

    def wait_line(self, prefix: str, timeout: float = READY_TIMEOUT) -> str:
        """Wait for a stdout line starting with ``prefix`` and return it.

        :raises AssertionError: when the process exits first or nothing matches in ``timeout`` s
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                raise AssertionError(f"{self.name}: no line starting with {prefix!r} in {timeout:g} s\n{self.output()}") from None
            if line is None:
                self.process.wait(timeout=EXIT_TIMEOUT)
                raise AssertionError(
                    f"{self.name} exited with {self.process.returncode} before printing {prefix!r}\n{self.output()}"
                )
            if line.startswith(prefix):
                return line

    def log(self) -> str:
        """Everything written to stderr so far."""
        self._stderr.flush()
        self._stderr.seek(0)
        return self._stderr.read()

    def output(self) -> str:
        """stdout and stderr so far, for failure messages."""
        return "--- stdout\n" + "\n".join(self.stdout_lines) + "\n--- stderr\n" + self.log()[-6000:]

    def wait(self, timeout: float) -> int:
        """Wait for the process to exit by itself; return its exit code.

        :raises AssertionError: when it is still running after ``timeout`` seconds
        """
        try:
            return self.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} still running after {timeout:g} s\n{self.output()}") from None

    def send(self, signum: int) -> None:
        """Send ``signum`` if the process is still running."""
        if self.process.poll() is None:
            self.process.send_signal(signum)

    def stop(self, signum: int = signal.SIGTERM) -> int:
        """Send ``signum`` (default SIGTERM), wait; SIGKILL after ``EXIT_TIMEOUT``. Return the exit code."""
        self.send(signum)
        try:
            return self.process.wait(timeout=EXIT_TIMEOUT)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()


class ProcessGroup:
    """Starts ``covrl`` commands and stops every one still running in :meth:`stop_all`."""

    def __init__(self) -> None:
        self.started: list[CovrlProcess] = []

    def start(self, *args: str, ready: str | None, env: dict[str, str] | None = None,
              cwd: str | Path | None = None, timeout: float = READY_TIMEOUT) -> CovrlProcess:
        """Start ``covrl ARGS``; wait for a stdout line starting with ``ready`` unless it is None."""
        process = CovrlProcess(covrl_command(*args), env=env, cwd=cwd, name=f"covrl {' '.join(args[:2])}")
        self.started.append(process)
        if ready is not None:
            process.wait_line(ready, timeout=timeout)
        return process

    def stop_all(self) -> None:
        """SIGTERM (then SIGKILL) every process still running, the last started first."""
        for process in reversed(self.started):
            if process.process.poll() is None:
                process.send(signal.SIGCONT)  # a test may have left it stopped (SIGSTOP)
                process.stop()


@pytest.fixture
def covrl_process() -> Iterator[Callable[..., CovrlProcess]]:
    """Factory fixture: start ``covrl ARGS`` and wait for its ready line; stop them all at teardown."""
    group = ProcessGroup()
    yield group.start
    group.stop_all()


@pytest.fixture(scope="module")
def module_processes() -> Iterator[Callable[..., CovrlProcess]]:
    """Like ``covrl_process``, for processes shared by the tests of one module."""
    group = ProcessGroup()
    yield group.start
    group.stop_all()


def start_router(start: Callable[..., CovrlProcess], config_file: str | Path | None = None,
                 scheme: str = "tcp") -> tuple[CovrlProcess, str]:
    """Start ``covrl router --listen SCHEME/127.0.0.1:<free port> [--zenoh-config FILE]``.

    :param start: ``covrl_process`` or ``module_processes``
    :return: ``(process, endpoint)`` once ``covrl-router ready on`` is printed
    """
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    args = ["router", "--listen", endpoint]
    if config_file is not None:
        args += ["--zenoh-config", str(config_file)]
    return start(*args, ready="covrl-router ready on "), endpoint


def start_sim(start: Callable[..., CovrlProcess], sim_id: str, *args: str) -> CovrlProcess:
    """Start ``covrl sim serve --id SIM_ID ARGS`` and wait for its ready line.

    :param start: ``covrl_process`` or ``module_processes``
    """
    return start("sim", "serve", "--id", sim_id, *args, ready=f"covrl-sim {sim_id} ready on ")


@pytest.fixture(scope="session")
def tls_material(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory with ``certs/`` (from ``deploy/zenoh/make-certs.sh``) and ``users.txt``.

    Skips the tests that need it when the ``openssl`` command is missing.
    """
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is needed to make test certificates (apt-get install openssl)")
    directory = tmp_path_factory.mktemp("tls")
    subprocess.run(
        ["sh", str(DEPLOY_ZENOH / "make-certs.sh"), str(directory / "certs"), "localhost", "127.0.0.1"],
        check=True, capture_output=True, text=True,
    )
    (directory / "users.txt").write_text("".join(f"{user}:{password}\n" for user, password in TEST_USERS.items()))
    return directory


def zenoh_config_file(example: str, out: Path, overrides: dict[str, Any], base: Path | None = None) -> Path:
    """Copy the shipped ``deploy/zenoh/EXAMPLE`` configuration with some keys replaced.

    The shipped file is loaded by Zenoh itself (so a typo in it fails here), each override
    (``"transport/auth/usrpwd/user": "sim"``, ...) is set, and relative file paths are made
    absolute against ``base`` (the shipped files use paths relative to the working directory).

    :param example: a file name in ``deploy/zenoh``, e.g. ``"sim-secure.json5"``
    :param out: where to write the resulting configuration (JSON, which is valid JSON5)
    :param overrides: configuration paths and their new values (JSON-serialisable; None deletes)
    :param base: directory the shipped relative paths (``certs/...``, ``users.txt``) refer to
    :return: ``out``
    """
    config = zenoh.Config.from_file(str(DEPLOY_ZENOH / example))
    if base is not None:
        for key in (
            "transport/link/tls/root_ca_certificate",
            "transport/link/tls/listen_certificate",
            "transport/link/tls/listen_private_key",
            "transport/auth/usrpwd/dictionary_file",
        ):
            value = json.loads(config.get_json(key))
            if isinstance(value, str) and not os.path.isabs(value):
                config.insert_json5(key, json.dumps(str(base / value)))
    for key, value in overrides.items():
        config.insert_json5(key, json.dumps(value))
    out.write_text(str(config))
    return out


def wait_until(condition: Callable[[], Any], what: str, timeout: float = 20.0, interval: float = 0.02) -> Any:
    """Poll ``condition()`` until it returns something true; return it.

    :raises AssertionError: naming ``what`` after ``timeout`` seconds
    """
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(interval)
