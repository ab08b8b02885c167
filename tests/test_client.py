"""protocol.client.SimClient against a real ``python -m covrl.sim_server serve`` over loopback Zenoh.

Discovery, handshake, create/reset/step/close through RemoteSession, error mapping, the
unreachable error, and lost detection when the simulator process dies.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from typing import Callable

import numpy as np
import pytest

from conftest import REPO_ROOT, SimProcess, free_port, unique_id
from covrl.protocol.client import RemoteSession, SimClient, discover_simulators
from covrl.protocol.errors import ProtocolError, RequestTimeout, SimulatorLost, SimulatorUnreachable
from covrl.protocol.suspension import TICK_SECONDS, SuspensionWatch
from covrl.protocol.transport import open_zenoh
from covrl.protocol.version import PROTOCOL_VERSION

POLL_TIMEOUT = 20.0  # seconds to wait for something asynchronous (liveliness)


def wait_until(condition: Callable[[], bool], what: str, timeout: float = POLL_TIMEOUT) -> None:
    """Wait until ``condition()`` holds; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def sim(start_sim_server: Callable[..., SimProcess]) -> SimProcess:
    """One running simulator (stopped with SIGTERM at teardown)."""
    return start_sim_server()


@pytest.fixture
def client(sim: SimProcess) -> SimClient:
    """A SimClient connected to ``sim``."""
    with SimClient(sim.endpoint, sim_id=sim.sim_id, discover_timeout=POLL_TIMEOUT) as sim_client:
        yield sim_client


def test_hello(client: SimClient, sim: SimProcess):
    assert client.sim_id == sim.sim_id
    assert client.hello["protocol"] == PROTOCOL_VERSION
    assert client.hello["simulator"]["id"] == sim.sim_id
    assert {"autoreset", "seeding"} <= set(client.hello["capabilities"])
    assert "paper" in client.hello["presets"]["observation"]
    assert client.client_id.startswith("client-")
    assert not client.lost


def test_discovers_the_simulator_without_an_id(sim: SimProcess):
    with SimClient(sim.endpoint, discover_timeout=POLL_TIMEOUT, client_id=unique_id("client")) as client:
        assert client.sim_id == sim.sim_id
        assert client.client_id.startswith("client-")


def test_discover_simulators(sim: SimProcess):
    zsession = open_zenoh(connect=[sim.endpoint])
    try:
        wait_until(lambda: sim.sim_id in discover_simulators(zsession), f"{sim.sim_id} in discovery")
        assert discover_simulators(zsession) == [sim.sim_id]
    finally:
        zsession.close()


def test_create_reset_step_close(client: SimClient):
    session = client.create(num_envs=3, width=7, height=5, obstacles=2, seed=3)
    assert isinstance(session, RemoteSession)
    assert session.num_envs == 3
    assert session.settings["width"] == 7 and session.settings["height"] == 5
    assert session.settings["max_steps"] == 500  # a default filled in
    assert session.action_space == {"type": "discrete", "n": 4, "start": 0}
    assert session.observation_space["type"] == "box"
    obs_shape = tuple(session.observation_space["shape"])

    with pytest.raises(ProtocolError) as info:
        session.step(np.zeros(3, dtype=np.int64))
    assert info.value.code == "needs_reset"

    first = session.reset(seed=0)
    assert first["obs"].shape == (3, *obs_shape)
    np.testing.assert_array_equal(first["index"], [0, 1, 2])
    assert first["info"]["position"].shape == (3, 2)
    assert len(first["info"]["scenario"]) == 3
    assert first["info"]["scenario"][0]["width"] == 7

    partial = session.reset(index=[2, 0])
    np.testing.assert_array_equal(partial["index"], [2, 0])
    assert partial["obs"].shape == (2, *obs_shape)

    for actions in (np.array([0, 1, 2], dtype=np.int64), np.array([3, 3, 3], dtype=np.int8), [2, 2, 2]):
        out = session.step(actions)
        assert out["obs"].shape == (3, *obs_shape)
        assert out["reward"].shape == (3,) and out["reward"].dtype == np.float32
        assert out["terminated"].dtype == np.bool_ and out["truncated"].dtype == np.bool_
        assert out["info"]["covered"].shape == (3,)

    with pytest.raises(ProtocolError) as info:
        session.step(np.zeros(2, dtype=np.int64))
    assert info.value.code == "wrong_action_count"
    with pytest.raises(ProtocolError) as info:
        session.step(np.array([0, 9, 0]))
    assert info.value.code == "invalid_action"

    session.close()
    session.close()  # idempotent
    with pytest.raises(ProtocolError) as info:
        client.request("step", {"client": client.client_id, "session": session.id,
                                "actions": np.zeros(3, dtype=np.int64)})
    assert info.value.code == "closed_session"


def test_same_seed_same_results(client: SimClient):
    runs = []
    for _ in range(2):
        session = client.create(num_envs=2, obstacles=4, seed=11)
        first = session.reset(seed=5)
        rewards = [session.step(np.array([0, 2]))["reward"].copy() for _ in range(5)]
        runs.append((first["info"]["scenario"], first["obs"].copy(), np.stack(rewards)))
        session.close()
    assert runs[0][0] == runs[1][0]
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    np.testing.assert_array_equal(runs[0][2], runs[1][2])


def test_error_replies_become_protocol_errors(client: SimClient):
    with pytest.raises(ProtocolError) as info:
        client.request("no_such_op", {"client": client.client_id})
    assert info.value.code == "unknown_op"
    with pytest.raises(ProtocolError) as info:
        client.create(width=1000)
    assert info.value.code == "invalid_settings"
    assert info.value.message
    # The client keeps working after errors.
    assert client.status()["simulator"]["id"] == client.sim_id


def test_status_lists_sessions_with_short_ids(client: SimClient):
    session = client.create(num_envs=2)
    rows = [row for row in client.status()["sessions"] if row["client"] == client.client_id]
    assert [row["session"] for row in rows] == [session.id[:8]]
    assert rows[0]["num_envs"] == 2


def test_close_frees_the_clients_sessions(sim: SimProcess, client: SimClient):
    other = SimClient(sim.endpoint, sim_id=sim.sim_id, discover_timeout=POLL_TIMEOUT)
    other.create(num_envs=1)
    other.create(num_envs=1)
    other_id = other.client_id
    assert sum(row["client"] == other_id for row in client.status()["sessions"]) == 2
    other.close()
    other.close()  # idempotent
    wait_until(lambda: all(row["client"] != other_id for row in client.status()["sessions"]),
               "the closed client's sessions to be freed")
    with pytest.raises(ProtocolError):
        other.status()


def test_unreachable_names_the_endpoint_and_how_to_start_a_simulator():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(SimulatorUnreachable) as info:
        SimClient(endpoint, discover_timeout=1.0)
    assert info.value.code == "unreachable"
    assert endpoint in info.value.message
    assert f"start one with: covrl sim serve --listen {endpoint}" in info.value.message


def test_unreachable_with_a_config_file_names_the_file(tmp_path):
    """No --connect, the endpoints come from a config file: the message names the file."""
    config = tmp_path / "trainer.json5"
    config.write_text(
        '{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:%d"] }, scouting: { multicast: { enabled: false } } }'
        % free_port()
    )
    with pytest.raises(SimulatorUnreachable) as info:
        SimClient(None, sim_id=unique_id("absent"), zenoh_config=str(config), discover_timeout=1.0)
    assert f"the Zenoh config file {config}" in info.value.message
    assert "via Zenoh scouting" not in info.value.message


def test_close_never_raises(sim: SimProcess, caplog: pytest.LogCaptureFixture):
    """A frozen simulator can make Zenoh's own close time out (ZError after about 10 s) and
    closing the sessions fail: close logs that and returns."""
    import zenoh

    class ClosingFails:
        def __init__(self, real: zenoh.Session) -> None:
            self.real = real

        def __getattr__(self, name: str):
            return getattr(self.real, name)

        def close(self) -> None:
            self.real.close()
            raise zenoh.ZError("close operation timed out")

    client = SimClient(sim.endpoint, sim_id=sim.sim_id, discover_timeout=POLL_TIMEOUT)
    session = client.create()

    def failing_close() -> None:
        raise RequestTimeout("simulator did not answer 'close' within 5 s")

    session.close = failing_close
    client._zenoh = ClosingFails(client._zenoh)
    with caplog.at_level("INFO", logger="covrl.client"):
        client.close()
        client.close()  # still safe twice
    assert "close operation timed out" in caplog.text and session.id[:8] in caplog.text
    assert client._zenoh.real.is_closed()


def test_unknown_sim_id_is_unreachable_and_lists_the_ones_seen(sim: SimProcess):
    with pytest.raises(SimulatorUnreachable) as info:
        SimClient(sim.endpoint, sim_id=unique_id("other"), discover_timeout=2.0)
    assert "not found" in info.value.message
    assert sim.sim_id in info.value.message  # shows which simulators are there


def test_malformed_endpoint_is_value_error():
    with pytest.raises(ValueError, match="tcp/127.0.0.1"):
        SimClient("tcp/127.0.0.1", discover_timeout=0.1)


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM])
def test_lost_when_the_simulator_dies(sim: SimProcess, client: SimClient, signum: int):
    session = client.create(num_envs=2)
    session.reset()
    session.step(np.zeros(2, dtype=np.int64))
    sim.process.send_signal(signum)
    sim.process.wait(timeout=POLL_TIMEOUT)
    wait_until(lambda: client.lost, "the client to notice the simulator is gone")
    for request in (lambda: session.step(np.zeros(2, dtype=np.int64)), client.status,
                    lambda: client.create(num_envs=1)):
        with pytest.raises(SimulatorLost) as info:
            request()
        assert info.value.code == "lost"
        assert repr(sim.sim_id) in info.value.message
    client.close()  # does not hang or raise once lost


def test_request_right_after_a_crash_is_lost(sim: SimProcess, client: SimClient):
    """A request racing the liveliness DELETE is still reported as SimulatorLost."""
    session = client.create(num_envs=1)
    session.reset()
    sim.process.kill()
    sim.process.wait(timeout=POLL_TIMEOUT)
    with pytest.raises(SimulatorLost):
        session.step(np.zeros(1, dtype=np.int64))


def test_major_version_mismatch_is_refused(sim: SimProcess, monkeypatch: pytest.MonkeyPatch):
    from covrl.protocol import client as protocol_client

    monkeypatch.setattr(protocol_client, "PROTOCOL_VERSION", "2.0.0")
    with pytest.raises(ProtocolError) as info:
        SimClient(sim.endpoint, sim_id=sim.sim_id, discover_timeout=POLL_TIMEOUT)
    assert info.value.code == "version_mismatch"
    assert "2.0.0" in info.value.message and PROTOCOL_VERSION in info.value.message


def test_timeout_when_the_simulator_does_not_answer(sim: SimProcess):
    with SimClient(sim.endpoint, sim_id=sim.sim_id, timeout=1.0, discover_timeout=POLL_TIMEOUT) as client:
        session = client.create(num_envs=1)
        session.reset()
        sim.process.send_signal(signal.SIGSTOP)  # alive (token kept for now) but frozen
        wait_until(lambda: _stopped(sim.process.pid), "the simulator to be stopped")  # signals are asynchronous
        try:
            with pytest.raises(RequestTimeout) as info:
                session.step(np.zeros(1, dtype=np.int64))
            assert info.value.code == "timeout"
            assert "'step'" in info.value.message and repr(sim.sim_id) in info.value.message
            with pytest.raises(RequestTimeout):
                client.request("status", {}, timeout=0.5)
        finally:
            sim.process.send_signal(signal.SIGCONT)
        # Served again once resumed.
        wait_until(lambda: _answers(client), "the resumed simulator to answer")
        assert not client.lost


def _stopped(pid: int) -> bool:
    """Whether process ``pid`` is stopped (state ``T`` in /proc/<pid>/stat)."""
    with open(f"/proc/{pid}/stat") as handle:
        return handle.read().rsplit(")", 1)[1].split()[0] in ("T", "t")


def _answers(client: SimClient) -> bool:
    """Whether the simulator answers a status request now."""
    try:
        client.status()
        return True
    except RequestTimeout:
        return False


def test_a_suspension_counts_before_the_watch_thread_has_woken_again():
    """After SIGCONT the caller may ask before the watch's own thread has run: the gap still counts."""
    now = [100.0]
    watch = SuspensionWatch(clock=lambda: now[0])
    assert watch.suspended_within(5.0) is None
    now[0] += 4.0  # the process "did not run" for 4 s; the watch thread sleeps its tick (0.25 s real)
    assert watch.suspended_within(5.0) == pytest.approx(4.0 - TICK_SECONDS)


SUSPENDED_CLIENT = """
import sys, time
import numpy as np
from covrl.protocol.client import SimClient
from covrl.protocol.errors import SimulatorLost

client = SimClient(sys.argv[1], sim_id=sys.argv[2], zenoh_config=sys.argv[3])
session = client.create()
session.reset()
print("ready", flush=True)
deadline = time.monotonic() + 60
while not client.lost and time.monotonic() < deadline:
    time.sleep(0.05)
try:
    session.step(np.zeros(1, dtype=np.int64))
except SimulatorLost as exc:
    print("lost:", exc.message, flush=True)
client.close()
"""


def test_a_client_suspended_past_the_lease_says_so_rather_than_blaming_the_simulator(start_sim_server, tmp_path):
    """The issue: a trainer stopped and continued (SIGSTOP/SIGCONT) reported that its simulator stopped.

    Both sides announce a 1 s lease: the simulator then drops the silent client after 1 s, so the
    resumed client finds its link closed. (With the client's default 10 s lease only the client's
    own lease check could notice, and whether it ran before the simulator's queued keep-alives were
    read after SIGCONT was a race: the test failed about 1 run in 3 under load.)
    """
    lease = tmp_path / "lease.json5"
    lease.write_text(json.dumps({"transport": {"link": {"tx": {"lease": 1000}}}}))
    sim = start_sim_server("--zenoh-config", str(lease))
    script = tmp_path / "suspended_client.py"
    script.write_text(SUSPENDED_CLIENT)
    child = subprocess.Popen([sys.executable, str(script), sim.endpoint, sim.sim_id, str(lease)], cwd=REPO_ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env={"PYTHONPATH": str(REPO_ROOT), "PATH": ""})
    try:
        assert child.stdout.readline().strip() == "ready", child.stderr.read()
        child.send_signal(signal.SIGSTOP)
        time.sleep(4.0)  # four times the simulator's lease
        child.send_signal(signal.SIGCONT)
        out, err = child.communicate(timeout=90)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert "lost:" in out, out + err
    assert "did not run for" in out and "SIGSTOP" in out and "may well be running" in out, out
    # The simulator was fine all along.
    with SimClient(sim.endpoint, sim_id=sim.sim_id) as other:
        assert other.status()["simulator"]["id"] == sim.sim_id
