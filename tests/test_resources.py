"""Bounded resources of a shared simulator (issue 12), measured on real simulator processes.

- A memory budget for the whole simulator: with the default limits, creates are refused with
  ``limit_reached`` (naming the budget) before the simulator's RSS nears 2 GB; a closed session
  gives its share back.
- Repeated dense resets do not grow memory (a reset moves the obstacle discs it has, never removes them).
- No shared-memory segment per connection: connections that send requests above Zenoh's 3 KB
  shared-memory threshold leave no 16 MiB mappings behind.
- A Zenoh message cap that matches ``--max-request-bytes``: a 50 MB request is dropped by Zenoh
  before it is buffered (no reply, no RSS growth) and the simulator keeps serving.
"""

from __future__ import annotations

from typing import Any

import pytest

from conftest import RawClient, SimProcess
from covrl.protocol.keys import rpc_key
from covrl.protocol.transport import make_config

MB = 1024 * 1024
RSS_TARGET = 2000 * MB
ENVS_PER_SESSION = 400  # 9 x 9 environments: about what the default work budget allows  # the target: below 2 GB whatever clients ask, with default limits


def rss(sim: SimProcess) -> int:
    """The simulator process's resident set size in bytes."""
    with open(f"/proc/{sim.process.pid}/statm") as statm:
        return int(statm.read().split()[1]) * 4096


def create(client: RawClient, **settings: Any) -> Any:
    return client.request("create", {"client": client.client_id, "settings": settings})


def reset(client: RawClient, session: str) -> Any:
    return client.request("reset", {"client": client.client_id, "session": session, "seed": None, "index": None})


@pytest.fixture
def sim(start_sim_server) -> SimProcess:
    return start_sim_server()


def test_creates_stop_at_the_memory_budget_well_under_2_gb(sim: SimProcess):
    # The issue: 64 sessions x 1,024 environments were allowed, about 4.6 GB from creates alone.
    # Four clients (each may hold 16 sessions) create the largest sessions the work budget allows.
    created: list[tuple[RawClient, str]] = []
    clients = [RawClient(sim.endpoint, sim.sim_id) for _ in range(4)]
    try:
        refusal = None
        for attempt in range(64):
            client = clients[attempt % len(clients)]
            reply = create(client, num_envs=ENVS_PER_SESSION)
            if not reply.ok:
                refusal = reply.value
                break
            created.append((client, reply.value["session"]))
            if attempt < 2:
                assert reset(client, reply.value["session"]).ok
        assert refusal is not None, f"64 sessions of {ENVS_PER_SESSION} environments were all accepted"
        assert refusal["code"] == "limit_reached" and "--max-memory-mb" in refusal["message"], refusal
        assert 4 <= len(created) < 64
        peak = rss(sim)
        assert peak < RSS_TARGET, f"simulator RSS {peak / MB:.0f} MB"
        # Closing a session gives its share back: the next create fits again.
        client, session = created.pop()
        assert client.request("close", {"client": client.client_id, "session": session}).ok
        assert create(client, num_envs=ENVS_PER_SESSION).ok
        print(f"\n{len(created) + 1} sessions of {ENVS_PER_SESSION} environments fit; simulator RSS {peak / MB:.0f} MB")
    finally:
        for client in clients:
            client.close()


def test_repeated_dense_resets_do_not_grow_memory(sim: SimProcess):
    with RawClient(sim.endpoint, sim.sim_id) as client:
        session = create(client, num_envs=1, width=64, height=64, obstacles=2000).value["session"]
        assert reset(client, session).ok
        assert reset(client, session).ok
        settled = rss(sim)
        for _ in range(4):
            assert reset(client, session).ok
        grown = rss(sim) - settled
        # Before: each reset of 2,000 obstacles kept ~2 MB more per environment (8 MB here).
        assert grown < 4 * MB, f"RSS grew {grown / MB:.1f} MB over 4 resets"


def test_large_requests_leave_no_shared_memory_mappings(sim: SimProcess):
    assert make_config().get_json("transport/shared_memory/enabled") == "false"
    before = rss(sim)
    for _ in range(12):  # the issue: +240 MB after 12 such connections, in a straight line
        with RawClient(sim.endpoint, sim.sim_id) as client:
            assert client.request("status", {"padding": b"x" * 8192}).ok
    grown = rss(sim) - before
    assert grown < 60 * MB, f"RSS grew {grown / MB:.0f} MB after 12 connections"


def test_an_oversized_message_is_dropped_before_it_is_buffered(sim: SimProcess):
    with RawClient(sim.endpoint, sim.sim_id) as client:
        before = rss(sim)
        replies = list(client.zsession.get(rpc_key(sim.sim_id, "status"), payload=b"x" * (50 * MB), timeout=3.0))
        # Zenoh dropped it: no reply came from the simulator, only Zenoh's own timeout.
        assert all(reply.ok is None for reply in replies)
        grown = rss(sim) - before
        assert grown < 25 * MB, f"RSS grew {grown / MB:.0f} MB from a 50 MB request"
        # A request just over --max-request-bytes still gets its too_large reply, and serving goes on.
        over = client.request("status", b"x" * (4 * MB + 1000), raw=True)
        assert over.code == "too_large"
        assert client.request("status", {}).ok


def test_zenoh_message_cap_follows_max_request_bytes():
    config = make_config(max_message_size=2048 + 65536)
    assert config.get_json("transport/link/rx/max_message_size") == str(2048 + 65536)
    with pytest.raises(ValueError, match="max_message_size"):
        make_config(max_message_size=0)
