"""The simulator server as a black box: a real ``python -m covrl.sim_server serve`` over loopback Zenoh.

Every error code a client can provoke, the server still serving after each, session ownership,
freeing the sessions of a client that went away, the step stream, and clean shutdown on signals.
"""

from __future__ import annotations

import re
import secrets
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator

import numpy as np
import pytest

from conftest import REPO_ROOT, RawClient, SimProcess, free_port, wait_for_simulator
from covrl.protocol.codec import decode
from covrl.protocol.keys import stream_all, stream_key
from covrl.protocol.version import PROTOCOL_VERSION

POLL_TIMEOUT = 20.0  # seconds to wait for something asynchronous (liveliness, matching)


@pytest.fixture
def client(sim_server: tuple[str, str]) -> Iterator[RawClient]:
    """A client that declared its token and completed hello with the default simulator."""
    endpoint, sim_id = sim_server
    with RawClient(endpoint, sim_id) as raw_client:
        yield raw_client


def assert_serving(client: RawClient) -> None:
    """The simulator still answers a status request."""
    reply = client.request("status", {})
    assert reply.ok, reply.value
    assert reply.value["simulator"]["id"] == client.sim_id


def assert_error(reply: Any, code: str, *words: str) -> None:
    """``reply`` is an err reply with ``code`` whose message is a string containing ``words``."""
    assert not reply.ok, f"expected {code}, got an ok reply {reply.value!r:.200}"
    assert set(reply.value) >= {"code", "message"}
    assert reply.value["code"] == code, reply.value
    assert isinstance(reply.value["message"], str) and reply.value["message"]
    for word in words:
        assert word in reply.value["message"], reply.value["message"]


def poll(condition: Callable[[], bool], what: str, timeout: float = POLL_TIMEOUT) -> None:
    """Wait until ``condition()`` holds; fail naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def session_request(client: RawClient, session: str, **fields: Any) -> dict[str, Any]:
    return {"client": client.client_id, "session": session, **fields}


def actions(*values: int) -> np.ndarray:
    return np.array(values, dtype=np.int64)


def sessions_of(client: RawClient, owner: str) -> list[dict[str, Any]]:
    """The status entries of the sessions ``owner`` holds on the client's simulator."""
    status = client.request("status", {}).value
    return [entry for entry in status["sessions"] if entry["client"] == owner]


# ---------------------------------------------------------------------- happy path


def test_ready_line_names_the_id_and_endpoint(start_sim_server: Callable[..., SimProcess]):
    sim = start_sim_server()
    assert sim.stdout_lines[0] == f"covrl-sim {sim.sim_id} ready on {sim.endpoint}"


def test_hello_create_reset_step_close_round_trip(client: RawClient):
    hello = client.request("hello", {"protocol": PROTOCOL_VERSION, "client": client.client_id, "capabilities": ["stream"]})
    assert hello.ok
    assert hello.value["protocol"] == PROTOCOL_VERSION
    assert hello.value["simulator"]["id"] == client.sim_id
    assert "paper" in hello.value["presets"]["observation"]
    assert hello.value["limits"]["max_sessions"] == 64

    created = client.create(num_envs=3, obstacles=4, seed=7)
    assert created["num_envs"] == 3 and len(created["session"]) == 32
    assert created["settings"]["obstacles"] == 4 and created["settings"]["max_steps"] == 500
    session = created["session"]

    reset = client.request("reset", session_request(client, session, seed=None, index=None))
    assert reset.ok, reset.value
    assert reset.value["obs"].shape == (3, 11)
    assert reset.value["index"].tolist() == [0, 1, 2]

    step = client.request("step", session_request(client, session, actions=actions(0, 1, 2)))
    assert step.ok, step.value
    assert step.value["reward"].shape == (3,) and step.value["reward"].dtype == np.float32

    (entry,) = sessions_of(client, client.client_id)
    assert entry["session"] == session[:8] and entry["steps"] == 3 and entry["num_envs"] == 3

    closed = client.request("close", session_request(client, session))
    assert closed.ok and closed.value == {"closed": session}
    assert sessions_of(client, client.client_id) == []


def test_reset_of_some_environments_and_list_actions(client: RawClient):
    session = client.create(num_envs=4)["session"]
    reset = client.request("reset", session_request(client, session, seed=3, index=[2, 0]))
    assert reset.ok and reset.value["index"].tolist() == [2, 0]
    assert reset.value["obs"].shape == (2, 11)
    reset = client.request("reset", session_request(client, session, seed=None, index=None))
    # Actions as a plain list of ints are accepted too.
    assert client.request("step", session_request(client, session, actions=[0, 0, 0, 0])).ok


def test_unknown_request_keys_are_ignored(client: RawClient):
    created = client.request("create", {"client": client.client_id, "settings": {"future_setting": 1}, "extra": True})
    assert created.ok, created.value


# ---------------------------------------------------------------------- every error code


def test_unknown_op(client: RawClient):
    assert_error(client.request("teleport", {}), "unknown_op", "teleport")
    assert_serving(client)


def test_payload_that_is_not_msgpack(client: RawClient):
    assert_error(client.request("status", b"\xc1\xc1\xc1", raw=True), "bad_request")
    assert_error(client.request("status", b"", raw=True), "bad_request")
    assert_serving(client)


def test_payload_that_is_not_a_map(client: RawClient):
    assert_error(client.request("create", [1, 2, 3]), "bad_request", "map")
    assert_error(client.request("step", 42), "bad_request", "map")
    assert_serving(client)


def test_malformed_array(client: RawClient):
    session = client.create()["session"]
    client.request("reset", session_request(client, session))
    bad_array = {"dtype": "<i8", "shape": [1], "data": b"\x00" * 3}
    assert_error(client.request("step", session_request(client, session, actions=bad_array)), "bad_request", "bytes")
    assert_serving(client)


@pytest.mark.parametrize(
    "op, request_fields, field",
    [
        ("hello", {"protocol": 1, "client": "c"}, "protocol"),
        ("hello", {"protocol": PROTOCOL_VERSION}, "client"),
        ("hello", {"protocol": PROTOCOL_VERSION, "client": "bad id/with slash"}, "client"),
        ("hello", {"protocol": PROTOCOL_VERSION, "client": "c", "capabilities": "stream"}, "capabilities"),
        ("create", {"client": 5}, "client"),
        ("create", {"settings": {}}, "client"),
        ("step", {"client": "c"}, "session"),
        ("reset", {"client": "c", "session": b"bytes"}, "session"),
        ("close", {"client": "c", "session": None}, "session"),
    ],
)
def test_field_of_the_wrong_type_is_named(client: RawClient, op: str, request_fields: dict, field: str):
    assert_error(client.request(op, request_fields), "bad_request", field)
    assert_serving(client)


def test_create_settings_that_are_not_a_map(client: RawClient):
    assert_error(client.request("create", {"client": client.client_id, "settings": [1]}), "bad_request", "settings")
    assert_serving(client)


def test_reset_fields_of_the_wrong_type(client: RawClient):
    session = client.create(num_envs=2)["session"]
    assert_error(client.request("reset", session_request(client, session, seed="7")), "bad_request", "seed")
    assert_error(client.request("reset", session_request(client, session, seed=-1)), "bad_request", "seed")
    assert_error(client.request("reset", session_request(client, session, index=3)), "bad_request", "index")
    assert_error(client.request("reset", session_request(client, session, index=[5])), "bad_request")
    assert_error(client.request("step", session_request(client, session, actions="east")), "bad_request", "actions")
    assert_serving(client)


def test_too_large(start_sim_server: Callable[..., SimProcess]):
    sim = start_sim_server("--max-request-bytes", "2048")
    with RawClient(sim.endpoint, sim.sim_id) as client:
        big = {"client": client.client_id, "settings": {}, "padding": b"x" * 4096}
        assert_error(client.request("create", big), "too_large", "2048")
        # Not even decoded: bytes that are not MessagePack are refused for their size first.
        assert_error(client.request("status", b"\xc1" * 4096, raw=True), "too_large")
        just_fits = {"client": client.client_id, "settings": {}, "padding": b"x" * 1024}
        assert client.request("create", just_fits).ok
        assert_serving(client)


def test_version_mismatch_names_both_versions(client: RawClient):
    reply = client.request("hello", {"protocol": "2.0.0", "client": client.client_id, "capabilities": []})
    assert_error(reply, "version_mismatch", "2.0.0", PROTOCOL_VERSION)
    # A MINOR/PATCH difference is accepted.
    assert client.request("hello", {"protocol": "1.7.3", "client": client.client_id, "capabilities": []}).ok
    assert_serving(client)


def test_create_without_hello_is_no_handshake(sim_server: tuple[str, str]):
    endpoint, sim_id = sim_server
    with RawClient(endpoint, sim_id, hello=False) as client:
        reply = client.request("create", {"client": client.client_id, "settings": {}})
        assert_error(reply, "no_handshake", "hello")
        # A failed hello (version mismatch) is not a handshake either.
        client.request("hello", {"protocol": "0.9.0", "client": client.client_id})
        assert_error(client.request("create", {"client": client.client_id, "settings": {}}), "no_handshake")
        assert_serving(client)


@pytest.mark.parametrize(
    "settings, word",
    [
        ({"width": 100}, "width"),
        ({"obstacles": 80}, "obstacles"),
        ({"num_envs": 0}, "num_envs"),
        ({"num_envs": 2000}, "num_envs"),
        ({"observation": "telepathy"}, "telepathy"),
        ({"reward": "cake"}, "cake"),
        ({"scenarios": [{"width": 5, "height": 5, "start": [9, 9], "obstacles": []}]}, "scenarios"),
    ],
)
def test_invalid_settings(client: RawClient, settings: dict, word: str):
    assert_error(client.request("create", {"client": client.client_id, "settings": settings}), "invalid_settings", word)
    assert_serving(client)


def test_limit_reached(start_sim_server: Callable[..., SimProcess]):
    sim = start_sim_server("--max-sessions", "1")
    with RawClient(sim.endpoint, sim.sim_id) as client:
        first = client.create()["session"]
        assert_error(client.request("create", {"client": client.client_id, "settings": {}}), "limit_reached", "1")
        assert client.request("close", session_request(client, first)).ok
        client.create()  # the slot is free again
        assert_serving(client)


def test_unknown_session(client: RawClient):
    made_up = secrets.token_hex(16)
    assert_error(client.request("step", session_request(client, made_up, actions=actions(0))), "unknown_session")
    assert_error(client.request("reset", session_request(client, made_up)), "unknown_session")
    assert_error(client.request("close", session_request(client, made_up)), "unknown_session")
    assert_serving(client)


def test_another_clients_session_is_unknown(client: RawClient, sim_server: tuple[str, str]):
    endpoint, sim_id = sim_server
    with RawClient(endpoint, sim_id) as intruder:
        session = client.create()["session"]
        for op, fields in (("reset", {}), ("step", {"actions": actions(0)}), ("close", {})):
            assert_error(intruder.request(op, session_request(intruder, session, **fields)), "unknown_session")
        # Even once closed, the intruder learns nothing more.
        assert client.request("close", session_request(client, session)).ok
        assert_error(intruder.request("reset", session_request(intruder, session)), "unknown_session")
        assert_serving(intruder)


def test_closed_session(client: RawClient):
    session = client.create()["session"]
    assert client.request("close", session_request(client, session)).ok
    for op, fields in (("reset", {}), ("step", {"actions": actions(0)}), ("close", {})):
        assert_error(client.request(op, session_request(client, session, **fields)), "closed_session", "create")
    assert_serving(client)


def test_needs_reset_before_the_first_reset(client: RawClient):
    session = client.create(num_envs=2)["session"]
    assert_error(client.request("step", session_request(client, session, actions=actions(0, 0))), "needs_reset", "reset")
    assert_serving(client)


def test_wrong_action_count(client: RawClient):
    session = client.create(num_envs=3)["session"]
    client.request("reset", session_request(client, session))
    assert_error(client.request("step", session_request(client, session, actions=actions(0, 1))), "wrong_action_count", "3")
    assert_serving(client)


def test_invalid_action(client: RawClient):
    session = client.create(num_envs=2)["session"]
    client.request("reset", session_request(client, session))
    assert_error(client.request("step", session_request(client, session, actions=actions(0, 4))), "invalid_action", "4")
    assert_error(client.request("step", session_request(client, session, actions=actions(-1, 0))), "invalid_action")
    # A rejected step changed nothing: a valid step still works and counts once.
    assert client.request("step", session_request(client, session, actions=actions(0, 0))).ok
    assert sessions_of(client, client.client_id)[0]["steps"] == 2
    assert_serving(client)


# ---------------------------------------------------------------------- several clients


def test_two_clients_with_sessions_at_once(client: RawClient, sim_server: tuple[str, str]):
    endpoint, sim_id = sim_server
    with RawClient(endpoint, sim_id) as other:
        mine = client.create(num_envs=2, seed=1)["session"]
        theirs = other.create(num_envs=5, seed=1)["session"]
        assert mine != theirs
        for who, session in ((client, mine), (other, theirs)):
            assert who.request("reset", session_request(who, session)).ok
        for _ in range(3):
            assert client.request("step", session_request(client, mine, actions=np.zeros(2, np.int64))).ok
            assert other.request("step", session_request(other, theirs, actions=np.ones(5, np.int64))).ok
        status = client.request("status", {}).value
        assert status["load"]["sessions"] == 2 and status["load"]["envs"] == 7
        by_client = {entry["client"]: entry for entry in status["sessions"]}
        assert by_client[client.client_id]["steps"] == 6 and by_client[other.client_id]["steps"] == 15
        # Status never reveals a usable id.
        assert all(len(entry["session"]) == 8 for entry in status["sessions"])


def test_concurrent_requests_each_get_exactly_one_reply(client: RawClient):
    session = client.create(num_envs=2, obstacles=3, seed=0)["session"]
    assert client.request("reset", session_request(client, session)).ok
    step = session_request(client, session, actions=actions(0, 2))
    with ThreadPoolExecutor(max_workers=8) as pool:
        replies = list(pool.map(lambda _: client.request("step", step), range(40)))
    assert all(reply.ok for reply in replies), [r.value for r in replies if not r.ok][:3]
    assert sessions_of(client, client.client_id)[0]["steps"] == 80

    # Steps racing a close: each gets one reply, ok before the close and closed_session after.
    with ThreadPoolExecutor(max_workers=8) as pool:
        steps = [pool.submit(client.request, "step", step) for _ in range(20)]
        closing = pool.submit(client.request, "close", session_request(client, session))
        codes = {future.result().code for future in steps}
    assert closing.result().ok
    assert codes <= {None, "closed_session"}
    assert_serving(client)


def test_sessions_of_a_client_that_went_away_are_freed(client: RawClient, sim_server: tuple[str, str]):
    endpoint, sim_id = sim_server
    leaver = RawClient(endpoint, sim_id)
    leaver.create(num_envs=2)
    leaver.create(num_envs=1)
    mine = client.create()["session"]
    assert len(sessions_of(client, leaver.client_id)) == 2
    leaver.close()  # its Zenoh session ends: its liveliness token disappears
    poll(lambda: not sessions_of(client, leaver.client_id), "the sessions of the departed client to be freed")
    # Other clients' sessions are untouched.
    assert client.request("reset", session_request(client, mine)).ok


def test_a_client_without_token_cannot_create(client: RawClient, sim_server: tuple[str, str]):
    """Its sessions could never be freed (they are freed when the token disappears), so none is opened."""
    endpoint, sim_id = sim_server
    with RawClient(endpoint, sim_id, token=False) as tokenless:
        reply = tokenless.request("create", {"client": tokenless.client_id, "settings": {}})
        assert_error(reply, "no_handshake", "liveliness token", f"covrl/alive/client/{tokenless.client_id}")
        assert not sessions_of(client, tokenless.client_id)
        assert_serving(client)


# ---------------------------------------------------------------------- stream


def test_stream_frames_reach_a_subscriber(client: RawClient, sim_server: tuple[str, str], zenoh_session):
    endpoint, sim_id = sim_server
    created = client.create(num_envs=2, width=6, height=5, seed=3)
    session, stream = created["session"], created["stream"]
    # The stream has its own random id (protocol 1.2): the session id is a secret, never published.
    assert re.fullmatch(r"[0-9a-f]{16}", stream) and stream not in session
    # Steps nobody watches publish nothing: the first frame a subscriber gets later has seq 0.
    assert client.request("reset", session_request(client, session)).ok
    for _ in range(3):
        assert client.request("step", session_request(client, session, actions=actions(0, 1))).ok
    frames: list[dict[str, Any]] = []
    everything: list[dict[str, Any]] = []
    viewer = zenoh_session(endpoint)
    viewer.declare_subscriber(stream_key(sim_id, stream), lambda sample: frames.append(decode(sample.payload.to_bytes())))
    keys: list[str] = []

    def on_any(sample: Any) -> None:
        keys.append(str(sample.key_expr))
        everything.append(decode(sample.payload.to_bytes()))

    viewer.declare_subscriber(stream_all(sim_id), on_any)
    wait_for_simulator(viewer, sim_id)
    assert client.request("reset", session_request(client, session)).ok

    # The server publishes once it sees the subscriber match; keep stepping until frames arrive.
    def stepped_and_received() -> bool:
        assert client.request("step", session_request(client, session, actions=actions(2, 3))).ok
        return len(frames) >= 3

    poll(stepped_and_received, "stream frames")
    seqs = [frame["seq"] for frame in frames]
    assert seqs == list(range(len(seqs)))
    frame = frames[-1]
    assert frame["stream"] == stream and "session" not in frame and frame["kind"] == "step"
    assert frame["index"].tolist() == [0, 1]
    assert frame["position"].shape == (2, 2) and frame["grid"].shape == (2, 5, 6)
    assert frame["obs"].shape == (2, 11) and frame["reward"].dtype == np.float32
    assert set(np.unique(frame["grid"])) <= {0, 1, 2, 3}

    frames.clear()
    assert client.request("reset", session_request(client, session, index=[1])).ok
    poll(lambda: bool(frames), "the reset frame")
    assert frames[0]["kind"] == "reset" and frames[0]["index"].tolist() == [1]
    assert everything, "a subscriber on stream/* sees the session's frames too"
    assert set(keys) == {stream_key(sim_id, stream)}
    assert not any(session in repr(value) for frame in everything for value in frame.values())


# ---------------------------------------------------------------------- shutdown


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_shuts_down_cleanly(start_sim_server: Callable[..., SimProcess], signum: int):
    sim = start_sim_server()
    with RawClient(sim.endpoint, sim.sim_id) as client:
        session = client.create(num_envs=2)["session"]
        assert client.request("reset", session_request(client, session)).ok
        assert sim.signal(signum) == 0
    log = sim.log()
    assert f"session {session[:8]} ended" in log
    assert "stopped" in log
    assert "Traceback" not in log


def test_default_id_is_sim_and_8_hex(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = subprocess.Popen(
        [sys.executable, "-m", "covrl.sim_server", "serve", "--listen", endpoint],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    try:
        line = process.stdout.readline().strip()
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=15) == 0
    assert re.fullmatch(rf"covrl-sim sim-[0-9a-f]{{8}} ready on {re.escape(endpoint)}", line), line
