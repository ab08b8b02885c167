"""The conformance suite against both simulators, and against servers that break the protocol.

- covrl's simulator (``python -m covrl.sim_server serve``) and the independent example simulator
  (``examples/minimal_sim/minimal_sim.py``) must pass every check;
- ``covrl conformance`` as a command exits 0 and prints the checks;
- a deliberately broken queryable, and the example simulator with its seeding broken, make the
  suite fail and name the failing checks (so a passing run means something);
- a simulator whose paper observation has another shape fails with messages, never a crash, and
  any exception inside a check becomes a FAIL of that check alone;
- a simulator that announces protocol 1.2 still works with this (1.3) client and suite.
"""

from __future__ import annotations

import importlib.util
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
from contextlib import contextmanager
from typing import Any, Callable, Iterator

import numpy as np
import pytest
import zenoh

from conftest import REPO_ROOT, free_port, unique_id
from covrl.protocol.codec import encode
from covrl.protocol.client import SimClient
from covrl.protocol.conformance import CheckFailed, CheckResult, ConformanceSuite, all_passed, format_results, run_conformance
from covrl.protocol.conformance.discovery import check_discovery
from covrl.protocol.keys import rpc_queryable, sim_token
from covrl.protocol.transport import open_zenoh
from covrl.protocol.version import PROTOCOL_VERSION

MINIMAL_SIM = REPO_ROOT / "examples" / "minimal_sim" / "minimal_sim.py"
READY_TIMEOUT = 30.0
EXIT_TIMEOUT = 15.0


def failures(results: list[CheckResult]) -> str:
    """The failed checks, one per line, for assertion messages."""
    return "\n".join(f"{r.name}: {r.reason}" for r in results if not r.passed)


def run_command(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """Run ``python -m covrl <args>`` from the repository root and capture its output."""
    return subprocess.run([sys.executable, "-m", "covrl", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture
def start_minimal_sim() -> Iterator[Callable[..., tuple[str, str]]]:
    """Factory: ``start_minimal_sim(*extra_args)`` starts the example simulator as a subprocess on a
    free loopback port and returns ``(endpoint, sim_id)`` once it printed its ready line.

    At teardown each one gets SIGTERM and must exit 0.
    """
    started: list[tuple[subprocess.Popen, list[str]]] = []

    def start(*extra_args: str) -> tuple[str, str]:
        endpoint, sim_id = f"tcp/127.0.0.1:{free_port()}", unique_id("minimal")
        command = [sys.executable, str(MINIMAL_SIM), "--listen", endpoint, "--id", sim_id, *extra_args]
        process = subprocess.Popen(command, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                   text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        output: list[str] = []
        started.append((process, output))
        lines: queue.Queue[str | None] = queue.Queue()

        def drain() -> None:
            for line in process.stdout:
                output.append(line)
                lines.put(line.rstrip("\n"))
            lines.put(None)

        threading.Thread(target=drain, daemon=True).start()
        while True:
            line = lines.get(timeout=READY_TIMEOUT)
            assert line is not None, f"minimal_sim exited before its ready line:\n{''.join(output)}"
            if line == f"covrl-sim {sim_id} ready on {endpoint}":
                return endpoint, sim_id

    yield start
    bad = []
    for process, output in started:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
        code = process.wait(timeout=EXIT_TIMEOUT)
        if code != 0:
            bad.append(f"minimal_sim exited with {code} after SIGTERM:\n{''.join(output)}")
    assert not bad, "\n".join(bad)


@pytest.fixture
def minimal_sim(start_minimal_sim: Callable[..., tuple[str, str]]) -> tuple[str, str]:
    """The example simulator with default options: ``(endpoint, sim_id)``."""
    return start_minimal_sim()


def test_covrl_simulator_passes_every_check(sim_server: tuple[str, str]) -> None:
    endpoint, sim_id = sim_server
    results = run_conformance(endpoint, sim_id=sim_id)
    assert all_passed(results), failures(results)
    names = {r.name for r in results if not r.skipped}
    assert {"world_rules", "autoreset", "seeding", "scenarios", "stream", "lookahead", "error_too_large"} <= names


def test_minimal_sim_passes_every_check(minimal_sim: tuple[str, str]) -> None:
    endpoint, sim_id = minimal_sim
    results = run_conformance(endpoint, sim_id=sim_id)
    assert all_passed(results), failures(results)
    skipped = {r.name for r in results if r.skipped}
    # stream, lookahead: capabilities not listed; limit_reached: 64 sessions are too many to fill.
    assert skipped == {"stream", "lookahead", "lookahead_needs_autoreset", "error_limit_reached"}, f"unexpected skips: {skipped}"


@pytest.mark.parametrize("simulator", ["covrl", "minimal"])
def test_limit_reached_with_a_low_session_limit(
    simulator: str, start_sim_server: Callable[..., Any], start_minimal_sim: Callable[..., tuple[str, str]]
) -> None:
    if simulator == "covrl":
        sim = start_sim_server("--max-sessions", "6")
        endpoint, sim_id = sim.endpoint, sim.sim_id
    else:
        endpoint, sim_id = start_minimal_sim("--max-sessions", "6")
    results = run_conformance(endpoint, sim_id=sim_id)
    assert all_passed(results), failures(results)
    limit = next(r for r in results if r.name == "error_limit_reached")
    assert not limit.skipped and "max_sessions 6" in limit.reason


def test_suite_accepts_an_open_zenoh_session(minimal_sim: tuple[str, str]) -> None:
    endpoint, sim_id = minimal_sim
    zsession = open_zenoh(connect=[endpoint])
    try:
        results = run_conformance(zsession, sim_id=sim_id)  # discovers, checks, leaves the session open
        assert not zsession.is_closed()
    finally:
        zsession.close()
    assert all_passed(results), failures(results)


def test_conformance_command_exits_0_and_lists_the_checks(minimal_sim: tuple[str, str]) -> None:
    endpoint, sim_id = minimal_sim
    done = run_command("conformance", "--connect", endpoint, "--sim", sim_id)
    assert done.returncode == 0, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith(f"PASS discovery: token covrl/alive/sim/{sim_id} present")
    assert any(line.startswith("PASS error_invalid_action: ") for line in lines)
    assert any(line.startswith("SKIP stream: ") for line in lines)
    assert not any(line.startswith("FAIL") for line in lines)
    assert re.fullmatch(r"\d+ passed, 0 failed, 4 skipped", lines[-1]), lines[-1]


def test_conformance_command_reports_a_missing_simulator(minimal_sim: tuple[str, str]) -> None:
    endpoint, _ = minimal_sim
    done = run_command("conformance", "--connect", endpoint, "--sim", "nobody-here", "--timeout", "1", "--json")
    assert done.returncode == 1, done.stdout + done.stderr
    results = {r["name"]: r for r in json.loads(done.stdout)}
    assert results["discovery"]["status"] == "FAIL"
    assert "covrl/alive/sim/nobody-here" in results["discovery"]["reason"]
    assert results["hello"]["status"] == "FAIL"


def test_conformance_command_rejects_a_malformed_endpoint() -> None:
    done = run_command("conformance", "--connect", "tcp/127.0.0.1", "--timeout", "1")
    assert done.returncode == 2
    assert "tcp/127.0.0.1" in done.stderr


# ---------------------------------------------------------------------------------------------
# Servers that break the protocol
# ---------------------------------------------------------------------------------------------


class BrokenSimulator:
    """A tiny simulator that gets the protocol wrong on purpose.

    ``hello`` answers well (so the suite runs every check), but accepts any version; ``step``
    is never answered; every other operation, known or not, answers an empty ok map.
    """

    def __init__(self, zsession: zenoh.Session, sim_id: str) -> None:
        self.sim_id = sim_id
        self.queryable = zsession.declare_queryable(rpc_queryable(sim_id), self.on_query)
        self.token = zsession.liveliness().declare_token(sim_token(sim_id))

    def on_query(self, query: zenoh.Query) -> None:
        """Answer (or not) one query, wrongly."""
        op = str(query.key_expr).rsplit("/", 1)[-1]
        if op == "step":
            return  # dropping the query: the client sees no reply
        reply: dict[str, Any] = {}
        if op == "hello":
            reply = {
                "protocol": PROTOCOL_VERSION,
                "simulator": {"id": self.sim_id, "name": "broken", "version": "0"},
                "capabilities": ["autoreset"],
                "limits": {"max_request_bytes": 1 << 20, "max_sessions": 4, "max_envs_per_session": 8},
                "presets": {"observation": ["paper"], "reward": ["paper"]},
            }
        query.reply(query.key_expr, encode(reply))


def test_suite_fails_against_a_broken_server() -> None:
    endpoint, sim_id = f"tcp/127.0.0.1:{free_port()}", unique_id("broken")
    server_session = open_zenoh(listen=[endpoint])
    try:
        BrokenSimulator(server_session, sim_id)
        results = run_conformance(endpoint, sim_id=sim_id, timeout=1.0)
    finally:
        server_session.close()
    by_name = {r.name: r for r in results}
    assert not all_passed(results)
    assert by_name["discovery"].passed and by_name["hello"].passed
    assert not by_name["version_mismatch"].passed
    assert "expected error version_mismatch" in by_name["version_mismatch"].reason
    assert not by_name["error_unknown_op"].passed
    assert not by_name["create"].passed and "'session'" in by_name["create"].reason
    assert not by_name["error_bad_request_msgpack"].passed
    assert by_name["alive_after_errors"].passed  # it does answer hello
    text = format_results(results)
    assert "FAIL version_mismatch: " in text and " failed, " in text


def test_suite_reports_a_silent_operation() -> None:
    endpoint, sim_id = f"tcp/127.0.0.1:{free_port()}", unique_id("broken")
    server_session = open_zenoh(listen=[endpoint])
    try:
        BrokenSimulator(server_session, sim_id)
        zsession = open_zenoh(connect=[endpoint])
        try:
            suite = ConformanceSuite(zsession, sim_id, timeout=0.5)
            check_discovery(suite)  # waits until the broken simulator is visible
            assert suite.rpc.call("hello", {}).ok
            with pytest.raises(CheckFailed, match="no reply to 'step' within 0.5 s"):
                suite.rpc.call("step", {"client": "x"})
        finally:
            zsession.close()
    finally:
        server_session.close()


def load_minimal_sim_module() -> Any:
    """Import ``examples/minimal_sim/minimal_sim.py`` as a module (it is a script, not a package)."""
    spec = importlib.util.spec_from_file_location("minimal_sim_under_test", MINIMAL_SIM)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while it executes
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules[spec.name]
    return module


@contextmanager
def serve_minimal_variant(**replaced: Any) -> Iterator[tuple[str, str]]:
    """Serve the example simulator in this process with some of its module attributes replaced
    (looked up at call time, e.g. ``Session``); yield ``(endpoint, sim_id)``.

    A replacement that is a function (not a class) is called with the loaded module and its
    result used, so that it can build on the module's own classes.
    """
    minimal = load_minimal_sim_module()
    replaced = {name: (value(minimal) if callable(value) and not isinstance(value, type) else value)
                for name, value in replaced.items()}
    endpoint, sim_id = f"tcp/127.0.0.1:{free_port()}", unique_id("variant")
    server_session = zenoh.open(minimal.zenoh_config([endpoint], []))
    for name, value in replaced.items():
        setattr(minimal, name, value)
    try:
        minimal.MinimalSimulator(server_session, sim_id)
        yield endpoint, sim_id
    finally:
        server_session.close()


def test_suite_names_exactly_the_broken_rule() -> None:
    """The example simulator with seeding broken (reset seeds ignored, fresh entropy each session)
    fails the seeding checks and nothing else."""

    def unseeded_session(minimal: Any) -> type:
        class UnseededSession(minimal.Session):
            def __init__(self, *args: Any, **kwargs: Any) -> None:
                super().__init__(*args, **kwargs)
                self.rng = minimal.np.random.default_rng()  # ignores the seed setting

            def reset(self, seed: int | None, index: list[int] | None) -> dict:
                return super().reset(None, index)  # ignores reset seeds

        return UnseededSession

    with serve_minimal_variant(Session=unseeded_session) as (endpoint, sim_id):
        results = run_conformance(endpoint, sim_id=sim_id)
    failed = {r.name for r in results if not r.passed}
    assert failed == {"seeding", "rejected_step_changes_nothing"}, format_results(results)
    reason = next(r.reason for r in results if r.name == "seeding")
    assert "same seed 12345" in reason


def test_a_wider_paper_observation_fails_with_messages_not_a_crash() -> None:
    """The example simulator declaring (and sending) a paper observation of shape (12,): the suite
    runs to the end, and every check comparing observations fails naming the shapes."""

    def wide_session(minimal: Any) -> type:
        narrow = minimal.Session.observations  # taken before the module's Session is replaced

        class WideSession(minimal.Session):
            @staticmethod
            def observations(envs: list) -> np.ndarray:
                base = narrow(envs)
                return np.concatenate([base, np.zeros((len(envs), 1), np.float32)], axis=1)

        return WideSession

    def wide_space(minimal: Any) -> dict:
        return {**minimal.OBSERVATION_SPACE, "shape": [12], "low": np.zeros(12, np.float32), "high": np.ones(12, np.float32)}

    with serve_minimal_variant(Session=wide_session, OBSERVATION_SPACE=wide_space) as (endpoint, sim_id):
        results = run_conformance(endpoint, sim_id=sim_id)
    by_name = {r.name: r for r in results}
    failed = {r.name for r in results if not r.passed}
    assert {"create", "reset", "world_rules", "autoreset", "scenarios"} <= failed, format_results(results)
    assert "got box [12] <f4" in by_name["create"].reason
    for name in ("reset", "world_rules", "autoreset", "scenarios"):
        assert "shape [12], section 7 gives [11]" in by_name[name].reason, by_name[name].reason
    assert not any("unexpected" in r.reason for r in results), format_results(results)
    assert by_name["alive_after_errors"].passed  # the checks after the failures still ran
    assert "FAIL world_rules: " in format_results(results)


def test_an_exception_inside_a_check_fails_that_check_alone() -> None:
    """Whatever a check raises becomes its FAIL line with the exception and where it happened."""
    suite = ConformanceSuite(zsession=None, sim_id="nobody")  # run_one needs no network here
    suite.hello = {"capabilities": []}

    def broken() -> str:
        return str(np.zeros(11) + np.zeros(12))  # "operands could not be broadcast"

    result = suite.run_one("broken", broken)
    assert result.status == "FAIL"
    assert result.reason.startswith("unexpected ValueError while checking (test_conformance.py:")
    assert "could not be broadcast" in result.reason
    assert suite.run_one("fine", lambda: "still runs").status == "PASS"


def test_a_1_2_simulator_works_with_this_client_and_suite() -> None:
    """Wire compatibility (PROTOCOL.md section 9): the example simulator announcing protocol
    1.2.0 completes this client's handshake, trains-style steps, and passes the suite."""
    assert PROTOCOL_VERSION == "1.4.0"
    with serve_minimal_variant(PROTOCOL_VERSION="1.2.0") as (endpoint, sim_id):
        with SimClient(endpoint, sim_id=sim_id) as client:
            assert client.hello["protocol"] == "1.2.0"
            session = client.create(num_envs=2, seed=0)
            assert session.reset()["obs"].shape == (2, 11)
            assert session.step(np.zeros(2, dtype=np.int64))["reward"].shape == (2,)
        results = run_conformance(endpoint, sim_id=sim_id)
    assert all_passed(results), failures(results)
    assert "speaks 1.2.0" in next(r.reason for r in results if r.name == "hello")


def test_suite_fails_a_simulator_whose_frames_carry_the_session_id() -> None:
    """covrl's simulator with its frames also carrying ``session`` (the full session id, as in
    protocol 1.1) fails the stream check and nothing else."""
    from covrl.sim_server.server import SimServer

    class LeakyServer(SimServer):
        def _create(self, request: dict[str, Any]) -> dict[str, Any]:
            reply = super()._create(request)
            session = self.sessions.get(request["client"], reply["session"])
            publish = session.stream.publish
            session.stream.publish = lambda frame: publish({**frame, "session": session.id})
            return reply

    endpoint, sim_id = f"tcp/127.0.0.1:{free_port()}", unique_id("leaky")
    server_session = open_zenoh(listen=[endpoint])
    server = LeakyServer(server_session, sim_id)
    try:
        server.start()
        results = run_conformance(endpoint, sim_id=sim_id)
    finally:
        server.close()
        server_session.close()
    failed = {r.name for r in results if not r.passed}
    assert failed == {"stream"}, format_results(results)
    assert "session id" in next(r.reason for r in results if r.name == "stream")
