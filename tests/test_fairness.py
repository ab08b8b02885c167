"""Fairness of a shared simulator (issue 12), black-box against real simulator processes.

- The work a session may ask for is bounded at ``create`` (``invalid_settings`` naming the
  budget): the issue's 64-environment dense 64 x 64 reset is refused before it is spent, and so
  are ``completable`` settings no layout can meet.
- A heavy session that is accepted does not freeze light ones: light steps keep being answered
  while its resets run.
- One client cannot take every session slot (``--max-sessions-per-client``).
- The scheduler of heavy requests takes clients in turn and bounds how many wait.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

from conftest import RawClient
from covrl.protocol.errors import ProtocolError
from covrl.sim_server.budget import DEFAULT_MAX_REQUEST_WORK, LIGHT_SESSION_WORK, estimate
from covrl.sim_server.scheduler import FairScheduler, Task
from covrl.sim_server.settings import WorldSettings


def assert_error(reply: Any, code: str, *words: str) -> None:
    """``reply`` is an err reply with ``code`` whose message contains ``words``."""
    assert not reply.ok, f"expected {code}, got an ok reply"
    assert reply.value["code"] == code, reply.value
    for word in words:
        assert word in reply.value["message"], reply.value["message"]


def create(client: RawClient, **settings: Any) -> Any:
    """Send a create request; return the reply (ok or not)."""
    return client.request("create", {"client": client.client_id, "settings": settings})


def steps(client: RawClient, session: str, num_envs: int) -> Any:
    return client.request("step", {"client": client.client_id, "session": session,
                                   "actions": np.zeros(num_envs, dtype=np.int64)})


@pytest.fixture
def client(sim_server: tuple[str, str]):
    endpoint, sim_id = sim_server
    with RawClient(endpoint, sim_id) as raw_client:
        yield raw_client


def test_the_issues_dense_reset_is_refused_at_create_naming_the_budget(client: RawClient):
    # 64 environments of 64 x 64 with 2,000 obstacles: a reset held the simulator for 5-6 s.
    reply = create(client, num_envs=64, width=64, height=64, obstacles=2000)
    assert_error(reply, "invalid_settings", "max_request_work", "--max-request-work", "at most 1 environment(s)")
    # What fits the budget is accepted, and so is every current use.
    assert create(client, num_envs=1, width=64, height=64, obstacles=2000).ok
    assert create(client, num_envs=64, obstacles=10, completable=True).ok
    assert create(client, num_envs=400).ok


def test_impossible_completable_settings_are_refused_at_create(client: RawClient):
    # 64 x 64 with 4,000 obstacles, completable: the reset searched ~10 s, then answered internal.
    reply = create(client, num_envs=1, width=64, height=64, obstacles=4000, completable=True)
    assert_error(reply, "invalid_settings", "completable", "too rare", "fewer obstacles")
    assert client.request("status", {}).ok


def test_completable_rarity_counts_in_the_work_estimate():
    easy = estimate(WorldSettings.from_dict({"obstacles": 0, "completable": True}))
    dense = estimate(WorldSettings.from_dict({"width": 16, "height": 16, "obstacles": 60, "completable": True}))
    assert easy.expected_draws == 1.0
    assert dense.expected_draws > 1.0  # some trial layouts were not completable
    assert dense.reset_work_per_env > estimate(WorldSettings.from_dict({"width": 16, "height": 16, "obstacles": 60})).reset_work_per_env


def test_a_heavy_session_does_not_freeze_light_ones(sim_server: tuple[str, str]):
    endpoint, sim_id = sim_server
    with RawClient(endpoint, sim_id) as heavy, RawClient(endpoint, sim_id) as light:
        settings = {"num_envs": 1, "width": 64, "height": 64, "obstacles": 2000}
        assert estimate(WorldSettings.from_dict(settings)).reset_work > LIGHT_SESSION_WORK
        big = create(heavy, **settings).value["session"]
        small = create(light, num_envs=4).value["session"]
        assert light.request("reset", {"client": light.client_id, "session": small, "seed": 0, "index": None}).ok
        # Odd while a heavy reset is in flight; each reset adds 2 (its start and its end).
        phase = [0]
        done = threading.Event()
        light_steps_within_one_reset = 0

        def reset_heavily() -> None:
            for _ in range(3):
                phase[0] += 1
                assert heavy.request("reset", {"client": heavy.client_id, "session": big, "seed": None, "index": None}).ok
                phase[0] += 1
            done.set()

        worker = threading.Thread(target=reset_heavily)
        worker.start()
        while not done.is_set():
            before = phase[0]
            reply = steps(light, small, 4)
            assert reply.ok, reply.value
            if before % 2 == 1 and phase[0] == before:  # started and answered within one heavy reset
                light_steps_within_one_reset += 1
        worker.join()
        # A heavy reset takes 0.3-1 s here, a light step a few ms. The simulator that served
        # everything inline answered about 2 light steps per heavy reset (5 in 3 resets); now
        # they run as if alone (hundreds). At least 10 per reset leaves room for a loaded machine.
        assert light_steps_within_one_reset >= 30, f"{light_steps_within_one_reset} light steps during 3 heavy resets"


def test_one_client_cannot_take_every_session(start_sim_server):
    sim = start_sim_server("--max-sessions", "8", "--max-sessions-per-client", "3")
    with RawClient(sim.endpoint, sim.sim_id) as hog, RawClient(sim.endpoint, sim.sim_id) as other:
        for _ in range(3):
            assert create(hog).ok
        assert_error(create(hog), "limit_reached", "--max-sessions-per-client", hog.client_id)
        assert create(other).ok  # the others still get slots
        hello = hog.request("hello", {"protocol": "1.0.0", "client": hog.client_id, "capabilities": []})
        assert hello.value["limits"]["max_sessions_per_client"] == 3
        assert hello.value["limits"]["max_request_work"] == DEFAULT_MAX_REQUEST_WORK


def test_the_scheduler_takes_clients_in_turn_and_bounds_the_waiting():
    scheduler = FairScheduler(max_waiting_per_client=3)
    order: list[str] = []
    gate = threading.Event()
    finished = threading.Semaphore(0)

    def task(name: str, wait: bool = False) -> Task:
        def run() -> None:
            if wait:
                gate.wait(10)
            order.append(name)
            finished.release()
        return Task(run, lambda exc: order.append(f"refused {name}"))

    try:
        scheduler.submit("blocker", task("blocker", wait=True))  # holds the worker
        for number in range(3):
            scheduler.submit("hog", task(f"hog-{number}"))
        with pytest.raises(ProtocolError) as caught:
            scheduler.submit("hog", task("hog-3"))
        assert caught.value.code == "limit_reached" and "wait for their replies" in caught.value.message
        scheduler.submit("polite", task("polite"))
        gate.set()
        for _ in range(5):
            assert finished.acquire(timeout=10)
        # The polite client's one request went right after the hog's first, not after all three.
        assert order == ["blocker", "hog-0", "polite", "hog-1", "hog-2"]
    finally:
        scheduler.close()
