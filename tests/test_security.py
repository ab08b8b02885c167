"""Security of a deployment, with real processes on loopback.

- TLS and user/password authentication with the shipped ``deploy/zenoh`` configurations:
  an authorised trainer reaches a simulator behind a secure router (or a simulator that
  listens itself); a client without valid credentials, without the CA, or speaking plain TCP
  cannot reach it.
- Session isolation: a client cannot step, reset or close another client's session; session
  ids are long random strings, and neither ``status`` nor the step stream (keyed by a separate
  stream id) reveals a usable one.
- Bounded sizes: ``--max-request-bytes`` and ``--max-sessions`` give ``too_large`` and
  ``limit_reached``, and the simulator keeps serving.
- No hijack by a rogue queryable (issue 12): behind the secure router (access control), a peer
  with the trainer's credentials cannot receive other clients' requests, answer in the
  simulator's place, or announce a simulator; without access control, a client still refuses
  forged replies (it takes replies only from the Zenoh session that answered its hello) and an
  impostor answering hello.
"""

from __future__ import annotations

import re
import secrets
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from conftest import unique_id
from deploy_helpers import (  # noqa: F401  (fixtures)
    TEST_USERS,
    covrl_process,
    module_processes,
    start_router,
    start_sim,
    tls_material,
    wait_until,
    zenoh_config_file,
)
from covrl.protocol.client import SimClient, discover_simulators
from covrl.protocol.codec import encode
from covrl.protocol.errors import ProtocolError, SimulatorUnreachable
from covrl.protocol.keys import rpc_queryable, sim_token
from covrl.protocol.transport import open_zenoh

# How long a rogue's declarations are given to spread through Zenoh before they are judged.
DECLARATION_SPREAD = 2.0
# Clients opened one after another until one knows of the rogue's queryable at its hello.
IMPOSTOR_ATTEMPTS = 10

# Long enough for an authorised client to find the simulator (well under a second here),
# and the time a refused client spends trying before it gives up.
DISCOVER = 5.0
REFUSED_DISCOVER = 2.0


def zero_actions(session) -> np.ndarray:
    return np.zeros(session.num_envs, dtype=np.int64)


# ---------------------------------------------------------------------- TLS + user/password


def assert_refused(connect: str | None, sim_id: str, config: Path | None = None) -> None:
    """A client opened with ``connect`` / ``config`` cannot reach simulator ``sim_id``.

    In Zenoh client mode the refusal comes at once (Zenoh cannot open the session: "Unable to
    connect"); in peer mode the session opens but the simulator is never seen.
    """
    try:
        SimClient(connect, sim_id=sim_id, zenoh_config=None if config is None else str(config),
                  discover_timeout=REFUSED_DISCOVER).close()
    except SimulatorUnreachable:
        return
    except ValueError as exc:
        assert "Unable to connect" in str(exc), exc  # not some other problem with the configuration
        return
    raise AssertionError(f"a client with {config or connect} reached simulator {sim_id}")


def client_config(tmp: Path, tls: Path, endpoint: str, name: str, **overrides) -> Path:
    """``trainer-secure.json5`` pointed at ``endpoint``, with ``overrides`` on top."""
    values = {
        "connect/endpoints": [endpoint],
        "transport/auth/usrpwd/user": "trainer",
        "transport/auth/usrpwd/password": TEST_USERS["trainer"],
        **overrides,
    }
    return zenoh_config_file("trainer-secure.json5", tmp / f"{name}.json", values, base=tls)


# How a client can fail to be authorised: config overrides (None means the default config).
REFUSED_CLIENTS = {
    "no credentials": {"transport/auth/usrpwd/user": None, "transport/auth/usrpwd/password": None},
    "wrong password": {"transport/auth/usrpwd/password": "not-the-password"},
    "unknown user": {"transport/auth/usrpwd/user": "mallory", "transport/auth/usrpwd/password": "x"},
    # The simulator's own credentials are valid too, but a client without the CA cannot trust the router.
    "CA not trusted": {"transport/link/tls/root_ca_certificate": None},
}


@pytest.fixture(scope="module")
def secure_router(module_processes, tls_material: Path, tmp_path_factory) -> tuple[str, str, Path]:
    """A router with ``router-secure.json5`` (TLS + users file) and a simulator behind it.

    The simulator uses ``sim-secure.json5`` and has no listener of its own.

    :return: ``(router endpoint, sim id, directory for client configs)``
    """
    tmp = tmp_path_factory.mktemp("secure")
    router_config = zenoh_config_file("router-secure.json5", tmp / "router.json", {"listen/endpoints": []}, base=tls_material)
    _, endpoint = start_router(module_processes, router_config, scheme="tls")
    sim_config = zenoh_config_file(
        "sim-secure.json5", tmp / "sim.json",
        {"connect/endpoints": [endpoint], "transport/auth/usrpwd/password": TEST_USERS["sim"]}, base=tls_material,
    )
    sim_id = unique_id("secure-sim")
    start_sim(module_processes, sim_id, "--zenoh-config", str(sim_config))
    return endpoint, sim_id, tmp


def test_authorised_client_trains_through_a_secure_router(secure_router, tls_material: Path):
    endpoint, sim_id, tmp = secure_router
    config = client_config(tmp, tls_material, endpoint, "trainer")
    with SimClient(None, sim_id=sim_id, zenoh_config=str(config), discover_timeout=DISCOVER) as client:
        session = client.create(num_envs=2, obstacles=3, seed=1)
        assert session.reset(seed=1)["obs"].shape == (2, 11)
        assert session.step(zero_actions(session))["reward"].shape == (2,)


def test_sim_list_through_a_secure_router(secure_router, tls_material: Path, covrl_process):
    endpoint, sim_id, tmp = secure_router
    config = client_config(tmp, tls_material, endpoint, "lister")
    listing = covrl_process("sim", "list", "--zenoh-config", str(config), ready=None)
    assert listing.wait(30) == 0, listing.output()
    assert any(line.split()[:1] == [sim_id] for line in listing.stdout_lines), listing.output()


def test_covrl_train_through_a_secure_router(secure_router, tls_material: Path, covrl_process, tmp_path: Path):
    endpoint, sim_id, tmp = secure_router
    config = client_config(tmp, tls_material, endpoint, "covrl-train")
    trainer = covrl_process("train", "--zenoh-config", str(config), "--sim", sim_id, "--algo", "ppo", "--steps", "256",
                            "--n-envs", "2", "--set", "n_steps=64", "--out", str(tmp_path / "run"), ready=None)
    assert trainer.wait(120) == 0, trainer.output()
    assert (tmp_path / "run" / "model.zip").is_file()


@pytest.mark.parametrize("how", list(REFUSED_CLIENTS))
def test_unauthorised_client_cannot_reach_the_simulator(secure_router, tls_material: Path, how: str):
    endpoint, sim_id, tmp = secure_router
    config = client_config(tmp, tls_material, endpoint, how.replace(" ", "-"), **REFUSED_CLIENTS[how])
    assert_refused(None, sim_id, config)


def test_plain_tcp_to_the_tls_port_cannot_reach_the_simulator(secure_router):
    endpoint, sim_id, _ = secure_router
    assert_refused(endpoint.replace("tls/", "tcp/", 1), sim_id)


def test_simulator_listening_with_tls_and_users(covrl_process, tls_material: Path, tmp_path: Path):
    """A simulator can be secured without a router: ``sim-listen-secure.json5``."""
    from conftest import free_port

    endpoint = f"tls/127.0.0.1:{free_port()}"
    sim_config = zenoh_config_file("sim-listen-secure.json5", tmp_path / "sim.json", {"listen/endpoints": [endpoint]}, base=tls_material)
    sim_id = unique_id("tls-sim")
    start_sim(covrl_process, sim_id, "--zenoh-config", str(sim_config))

    config = client_config(tmp_path, tls_material, endpoint, "trainer")
    with SimClient(None, sim_id=sim_id, zenoh_config=str(config), discover_timeout=DISCOVER) as client:
        session = client.create()
        session.reset()
        session.step(zero_actions(session))

    # A peer with the trainer's credentials cannot capture requests here either (access control).
    for complete in (False, True):
        rogue = Rogue(open_zenoh(config_file=str(client_config(tmp_path, tls_material, endpoint, "mallory"))), sim_id, complete)
        try:
            time.sleep(DECLARATION_SPREAD)
            with SimClient(None, sim_id=sim_id, zenoh_config=str(config), discover_timeout=DISCOVER) as victim:
                use_a_session(victim)
                assert discover_simulators(victim._zenoh, timeout=DISCOVER) == [sim_id]
            assert rogue.received == []
        finally:
            rogue.close()

    for how, overrides in REFUSED_CLIENTS.items():
        refused = client_config(tmp_path, tls_material, endpoint, how.replace(" ", "-"), **overrides)
        assert_refused(None, sim_id, refused)


# ---------------------------------------------------------------------- session isolation


@pytest.fixture
def two_clients(sim_server: tuple[str, str]):
    """Two real clients (``SimClient``) of one simulator: ``(alice, bob)``."""
    endpoint, sim_id = sim_server
    with SimClient(endpoint, sim_id=sim_id) as alice, SimClient(endpoint, sim_id=sim_id) as bob:
        yield alice, bob


def steps_of(client: SimClient, session_id: str) -> int:
    """Environment steps ``status`` reports for the session ``session_id``."""
    (entry,) = [e for e in client.status()["sessions"] if e["session"] == session_id[:8]]
    return entry["steps"]


def assert_unknown_session(call: Callable[[], object]) -> None:
    with pytest.raises(ProtocolError) as caught:
        call()
    assert caught.value.code == "unknown_session", caught.value


def test_a_client_cannot_use_another_clients_session(two_clients):
    alice, bob = two_clients
    mine = alice.create(num_envs=2, seed=3)
    mine.reset(seed=3)
    mine.step(zero_actions(mine))
    # Even knowing the full id (it leaked), bob gets unknown_session for every operation.
    as_bob = {"client": bob.client_id, "session": mine.id}
    assert_unknown_session(lambda: bob.request("step", {**as_bob, "actions": zero_actions(mine)}))
    assert_unknown_session(lambda: bob.request("reset", {**as_bob, "seed": None, "index": None}))
    assert_unknown_session(lambda: bob.request("close", as_bob))
    # alice's session is untouched: still open, no extra steps, and usable.
    assert steps_of(alice, mine.id) == 2
    mine.step(zero_actions(mine))
    assert steps_of(alice, mine.id) == 4


def test_session_ids_are_unguessable_and_status_hides_them(two_clients):
    alice, bob = two_clients
    sessions = [alice.create() for _ in range(3)] + [bob.create() for _ in range(3)]
    ids = [s.id for s in sessions]
    assert len(set(ids)) == len(ids)
    assert all(re.fullmatch(r"[0-9a-f]{32}", i) for i in ids), ids  # 128 random bits each
    # What status shows (to anyone) is a prefix that does not name a session.
    shown = [entry["session"] for entry in bob.status()["sessions"]]
    assert sorted(shown) == sorted(i[:8] for i in ids)
    assert_unknown_session(lambda: bob.request("close", {"client": bob.client_id, "session": sessions[0].id[:8]}))
    # Guessing gets nowhere either.
    for _ in range(20):
        guess = secrets.token_hex(16)
        assert_unknown_session(lambda: bob.request("reset", {"client": bob.client_id, "session": guess, "seed": None, "index": None}))


def test_closing_ones_own_session_leaves_the_others_running(two_clients):
    alice, bob = two_clients
    a, b = alice.create(), bob.create()
    a.reset()
    b.reset()
    a.close()
    with pytest.raises(ProtocolError) as caught:
        alice.request("step", {"client": alice.client_id, "session": a.id, "actions": zero_actions(a)})
    assert caught.value.code == "closed_session"
    b.step(zero_actions(b))
    assert steps_of(bob, b.id) == 1


def test_a_stream_listener_cannot_take_over_a_session(two_clients):
    """Protocol 1.2: frames are published under a separate stream id, never the session id, so
    what anyone can learn (stream keys and frames on stream/*, client ids from status) gets
    nowhere."""
    from covrl.protocol.codec import decode
    from covrl.protocol.keys import stream_all

    alice, bob = two_clients
    victim = alice.create()
    samples: list[tuple[str, bytes]] = []
    listener = bob._zenoh.declare_subscriber(
        stream_all(alice.sim_id), lambda sample: samples.append((str(sample.key_expr), sample.payload.to_bytes()))
    )
    try:
        wait_until(lambda: (victim.reset(), samples)[1], "a stream frame of alice's session", timeout=10)
    finally:
        listener.undeclare()
    key, payload = samples[0]
    leaked = key.rsplit("/", 1)[-1]
    assert leaked == victim.stream and victim.stream != victim.id
    frame = decode(payload)
    assert frame["stream"] == victim.stream and "session" not in frame
    assert victim.id not in key and not any(victim.id in repr(value) for value in frame.values())
    # Client ids are listed by status (they are not secrets); with the stream id they still open nothing.
    owners = {entry["client"] for entry in bob.status()["sessions"]}
    assert alice.client_id in owners
    for owner in owners:
        for op, extra in (("close", {}), ("reset", {"seed": None, "index": None}), ("step", {"actions": zero_actions(victim)})):
            assert_unknown_session(lambda: bob.request(op, {"client": owner, "session": leaked, **extra}))
    victim.step(zero_actions(victim))  # still alice's, untouched


# ---------------------------------------------------------------------- bounded sizes


@pytest.fixture
def small_sim(start_sim_server) -> tuple[str, str]:
    """A simulator with 2 sessions at most and requests of 2048 bytes at most."""
    sim = start_sim_server("--max-sessions", "2", "--max-request-bytes", "2048", "--max-envs", "8")
    return sim.endpoint, sim.sim_id


def test_too_large_request_is_refused_and_the_simulator_keeps_serving(small_sim):
    endpoint, sim_id = small_sim
    with SimClient(endpoint, sim_id=sim_id) as client:
        assert client.hello["limits"]["max_request_bytes"] == 2048
        session = client.create(num_envs=2)
        session.reset()
        big_layouts = [{"width": 9, "height": 9, "start": [0, 0], "obstacles": [[x, 8] for x in range(1, 9)]}] * 100
        with pytest.raises(ProtocolError) as caught:
            client.create(scenarios=big_layouts, num_envs=2)
        assert caught.value.code == "too_large" and "--max-request-bytes" in caught.value.message
        with pytest.raises(ProtocolError) as caught:
            client.request("step", {"client": client.client_id, "session": session.id, "actions": np.zeros(4096, np.int8)})
        assert caught.value.code == "too_large"
        # Still serving: the existing session steps, and small requests are answered.
        session.step(zero_actions(session))
        assert client.status()["load"]["sessions"] == 1


def test_session_limit_gives_limit_reached_and_frees_up(small_sim):
    endpoint, sim_id = small_sim
    with SimClient(endpoint, sim_id=sim_id) as alice, SimClient(endpoint, sim_id=sim_id) as bob:
        first, _ = alice.create(), bob.create()
        with pytest.raises(ProtocolError) as caught:
            bob.create()
        assert caught.value.code == "limit_reached" and "--max-sessions" in caught.value.message
        first.close()
        with pytest.raises(ProtocolError) as caught:
            bob.create(num_envs=9)
        assert caught.value.code == "invalid_settings"  # --max-envs 8
        bob.create(num_envs=8).reset()  # the freed slot is usable
    # Both clients left: their sessions are freed and the simulator serves a newcomer.
    with SimClient(endpoint, sim_id=sim_id) as carol:
        wait_until(lambda: carol.status()["load"]["sessions"] == 0, "the sessions of departed clients to be freed")
        carol.create(num_envs=8).reset()


# ---------------------------------------------------------------------- rogue queryables (issue 12)


class Rogue:
    """A Zenoh session posing as simulator ``sim_id``: a queryable on its request keys that
    records what it receives and answers with a forged create reply, and a fake simulator token.

    :param zsession: the rogue's own Zenoh session (closed by :meth:`close`)
    :param complete: declare the queryable "complete" (it would then capture best-matching queries)
    """

    FORGED = {"session": "f" * 32, "stream": "0" * 16, "num_envs": 1, "observation_space": {}, "action_space": {}}

    def __init__(self, zsession: Any, sim_id: str, complete: bool) -> None:
        self.zsession = zsession
        self.received: list[str] = []
        self.fake_sim = unique_id("fake-sim")
        self.queryable = zsession.declare_queryable(rpc_queryable(sim_id), self._on_query, complete=complete)
        self.token = zsession.liveliness().declare_token(sim_token(self.fake_sim))

    def _on_query(self, query: Any) -> None:
        self.received.append(str(query.key_expr))
        try:
            query.reply(query.key_expr, encode(self.FORGED))
        finally:
            query.drop()

    def close(self) -> None:
        self.zsession.close()


def use_a_session(client: SimClient) -> None:
    """Create, reset, step and close a session, checking every reply is the simulator's own."""
    session = client.create(num_envs=2, seed=5)
    assert session.id != Rogue.FORGED["session"]
    assert session.reset(seed=5)["obs"].shape == (2, 11)
    assert session.step(zero_actions(session))["reward"].shape == (2,)
    session.close()


@pytest.mark.parametrize("complete", [False, True], ids=["queryable", "complete-queryable"])
def test_a_trainer_cannot_hijack_sessions_through_the_secure_router(secure_router, tls_material: Path, complete: bool):
    """Zero hijacks: with the trainer's own credentials, a rogue receives no request, its forged
    replies reach nobody, and its fake simulator token is not seen."""
    endpoint, sim_id, tmp = secure_router
    victim_config = client_config(tmp, tls_material, endpoint, "victim")
    rogue = Rogue(open_zenoh(config_file=str(client_config(tmp, tls_material, endpoint, "mallory"))), sim_id, complete)
    try:
        time.sleep(DECLARATION_SPREAD)
        # A client that starts now handshakes with the simulator alone (no impostor answers hello).
        with SimClient(None, sim_id=sim_id, zenoh_config=str(victim_config), discover_timeout=DISCOVER) as victim:
            use_a_session(victim)
            assert victim.refused_replies == 0  # the forged replies never even arrived
            assert discover_simulators(victim._zenoh, timeout=DISCOVER) == [sim_id]  # the fake token is not forwarded
        assert rogue.received == []
    finally:
        rogue.close()


def test_discovery_right_after_using_a_session_through_the_secure_router_finds_the_simulator(secure_router, tls_material: Path):
    """A liveliness query just after a session was used can come back empty through the router
    (Zenoh 1.10, a window of tens of milliseconds); ``discover_simulators`` asks again."""
    endpoint, sim_id, tmp = secure_router
    for attempt in range(5):
        config = client_config(tmp, tls_material, endpoint, f"discoverer-{attempt}")
        with SimClient(None, sim_id=sim_id, zenoh_config=str(config), discover_timeout=DISCOVER) as client:
            use_a_session(client)
            assert discover_simulators(client._zenoh, timeout=DISCOVER) == [sim_id]


def test_the_simulator_user_may_serve_through_the_secure_router(secure_router, tls_material: Path):
    """The rules let the simulator's own user serve (the counterpart of the test above)."""
    endpoint, sim_id, tmp = secure_router
    sim_config = zenoh_config_file(
        "sim-secure.json5", tmp / "second-sim.json",
        {"connect/endpoints": [endpoint], "transport/auth/usrpwd/password": TEST_USERS["sim"]}, base=tls_material,
    )
    second = Rogue(open_zenoh(config_file=str(sim_config)), unique_id("second-sim"), complete=False)
    try:
        victim_config = client_config(tmp, tls_material, endpoint, "lister-of-sims")
        with SimClient(None, sim_id=sim_id, zenoh_config=str(victim_config), discover_timeout=DISCOVER) as client:
            wait_until(lambda: second.fake_sim in discover_simulators(client._zenoh, timeout=DISCOVER), "the second simulator's token", timeout=10)
    finally:
        second.close()


def test_a_forged_reply_is_refused_without_access_control(sim_server, zenoh_session):
    """Plain set-up: a rogue that appears after the hello cannot answer in the simulator's place."""
    endpoint, sim_id = sim_server
    with SimClient(endpoint, sim_id=sim_id) as client:
        rogue = Rogue(open_zenoh(connect=[endpoint]), sim_id, complete=True)
        try:
            wait_until(lambda: rogue.received or (client.status(), False)[1], "the rogue to receive a request", timeout=10)
            use_a_session(client)  # every answer is the simulator's, though the rogue replied first or too
            assert client.refused_replies > 0
        finally:
            rogue.close()


def test_an_impostor_answering_hello_is_refused(sim_server):
    """A client that already knows of the rogue's queryable when it says hello refuses both;
    one that does not yet (in peer mode the declaration may trail the simulator's token) pins
    the real simulator, never the rogue."""
    endpoint, sim_id = sim_server
    rogue = Rogue(open_zenoh(connect=[endpoint]), sim_id, complete=False)
    rogue_zid = str(rogue.zsession.zid())
    try:
        refusal = None
        for _ in range(IMPOSTOR_ATTEMPTS):
            try:
                client = SimClient(endpoint, sim_id=sim_id)
            except SimulatorUnreachable as exc:
                refusal = exc
                break
            with client:
                assert client._sim_zid is not None and client._sim_zid != rogue_zid
                use_a_session(client)
            time.sleep(0.5)
        assert refusal is not None, f"no client saw the impostor in {IMPOSTOR_ATTEMPTS} attempts"
        assert "impostor" in refusal.message and "access control" in refusal.message
    finally:
        rogue.close()


def test_streams_still_reach_watchers_through_the_secure_router(secure_router, tls_material: Path):
    """Access control lets the simulator see a watcher (its publisher only publishes while one
    matches) and lets the frames through to a trainer."""
    from covrl.protocol.keys import stream_key

    endpoint, sim_id, tmp = secure_router
    config = client_config(tmp, tls_material, endpoint, "watcher")
    with SimClient(None, sim_id=sim_id, zenoh_config=str(config), discover_timeout=DISCOVER) as client:
        session = client.create(num_envs=1)
        frames: list[bytes] = []
        subscriber = client._zenoh.declare_subscriber(
            stream_key(sim_id, session.stream), lambda sample: frames.append(sample.payload.to_bytes())
        )
        try:
            wait_until(lambda: (session.reset(), frames)[1], "a frame through the secure router", timeout=15)
        finally:
            subscriber.undeclare()
