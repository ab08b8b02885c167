"""Hostile and careless clients of one simulator, for a bounded time (run by ``test_soak.py``).

    python tests/soak_attackers.py ENDPOINT SIM_ID SECONDS [NAME,NAME...]

Runs in its own process (so that its threads do not share the measuring trainer's GIL) one
thread per kind of attacker (or only those NAMEd), each with its own Zenoh session, until
SECONDS have passed; then
prints one JSON line of counts: ``{"fuzz": ..., "heavy": ..., "hog": ..., "ghost": ..., "rogue": ...}``.

- fuzz: random bytes and random maps to every operation, as fast as replies come;
- heavy: the heaviest session the budget accepts (64 x 64, 2,000 obstacles), reset over and
  over, and the issue's refused requests (dense 64-environment resets, impossible completable);
- hog: creates sessions under fresh client ids until the simulator refuses, and holds them;
- ghost: creates without a liveliness token, and clients that vanish leaving their sessions open;
- rogue: a "complete" queryable on the simulator's request keys that forges every reply.
"""

from __future__ import annotations

import json
import os
import secrets
import sys
import threading
import time
from typing import Any, Callable

import numpy as np
import zenoh

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from covrl.protocol.codec import encode  # noqa: E402
from covrl.protocol.keys import client_token, rpc_key, rpc_queryable  # noqa: E402
from covrl.protocol.transport import open_zenoh  # noqa: E402
from covrl.protocol.version import PROTOCOL_VERSION  # noqa: E402

OPS = ("hello", "create", "reset", "step", "close", "status")
TIMEOUT = 10.0
# Zenoh ids of this process's rogue sessions: the other attackers ignore their forged replies
# (they attack the simulator, not each other).
ROGUE_ZIDS: set[str] = set()


class Attacker:
    """One attacker's Zenoh session and request helper.

    :param endpoint: the simulator's endpoint
    :param sim_id: the simulator's id
    :param token: declare a client liveliness token for ``client_id``
    """

    def __init__(self, endpoint: str, sim_id: str, token: bool = True) -> None:
        self.sim_id = sim_id
        self.client_id = f"attacker-{secrets.token_hex(4)}"
        self.zsession = open_zenoh(connect=[endpoint])
        self.tokens = [self.zsession.liveliness().declare_token(client_token(self.client_id))] if token else []

    def request(self, op: str, payload: Any, raw: bool = False) -> Any:
        """Send one request; return the first reply (or None)."""
        data = payload if raw else encode(payload)
        replies = self.zsession.get(rpc_key(self.sim_id, op), payload=data, timeout=TIMEOUT, target=zenoh.QueryTarget.ALL)
        for reply in replies:
            if reply.replier_id is None or str(reply.replier_id.zid) not in ROGUE_ZIDS:
                return reply
        return None

    def hello(self, client_id: str | None = None) -> None:
        """Handshake as ``client_id`` (default: our own)."""
        self.request("hello", {"protocol": PROTOCOL_VERSION, "client": client_id or self.client_id, "capabilities": []})

    def create(self, client_id: str | None = None, **settings: Any) -> str | None:
        """Create a session; return its id, or None when refused."""
        reply = self.request("create", {"client": client_id or self.client_id, "settings": settings})
        if reply is None or reply.ok is None:
            return None
        from covrl.protocol.codec import decode_map

        return decode_map(reply.ok.payload.to_bytes(), "create reply")["session"]

    def close(self) -> None:
        """Close the Zenoh session (its tokens disappear)."""
        self.zsession.close()


def fuzz(endpoint: str, sim_id: str, until: float) -> int:
    """Random bytes and maps to every operation; returns the number sent."""
    rng = np.random.default_rng(1)
    attacker = Attacker(endpoint, sim_id)
    sent = 0
    while time.monotonic() < until:
        op = OPS[int(rng.integers(len(OPS)))]
        if rng.random() < 0.5:
            attacker.request(op, rng.bytes(int(rng.integers(0, 4096))), raw=True)
        else:
            attacker.request(op, {"client": attacker.client_id, "session": secrets.token_hex(16),
                                  "settings": {"num_envs": int(rng.integers(-5, 5000))}, "actions": [9] * 3})
        sent += 1
    attacker.close()
    return sent


def heavy(endpoint: str, sim_id: str, until: float) -> int:
    """The heaviest accepted session, reset over and over, plus refused heavy requests."""
    attacker = Attacker(endpoint, sim_id)
    attacker.hello()
    session = attacker.create(num_envs=1, width=64, height=64, obstacles=2000)
    done = 0
    while time.monotonic() < until:
        attacker.create(num_envs=64, width=64, height=64, obstacles=2000)
        attacker.create(num_envs=1, width=64, height=64, obstacles=4000, completable=True)
        if session is not None:
            attacker.request("reset", {"client": attacker.client_id, "session": session, "seed": None, "index": None})
        done += 1
    attacker.close()
    return done


def hog(endpoint: str, sim_id: str, until: float) -> int:
    """Sessions under fresh client ids until refused, held to the end; returns how many."""
    attacker = Attacker(endpoint, sim_id)
    held = 0
    refused_in_a_row = 0
    while time.monotonic() < until and refused_in_a_row < 20:
        client_id = f"hog-{secrets.token_hex(4)}"
        attacker.tokens.append(attacker.zsession.liveliness().declare_token(client_token(client_id)))
        attacker.hello(client_id)
        for _ in range(16):
            if attacker.create(client_id, num_envs=400) is None:
                refused_in_a_row += 1
                break
            held += 1
            refused_in_a_row = 0
    while time.monotonic() < until:
        time.sleep(0.2)
    attacker.close()
    return held


def ghost(endpoint: str, sim_id: str, until: float) -> int:
    """Tokenless creates, and clients that vanish with their sessions open; returns rounds."""
    rounds = 0
    while time.monotonic() < until:
        tokenless = Attacker(endpoint, sim_id, token=False)
        tokenless.hello()
        for _ in range(8):
            tokenless.create(num_envs=16)
        tokenless.close()
        vanishing = Attacker(endpoint, sim_id)
        vanishing.hello()
        for _ in range(4):
            vanishing.create(num_envs=16)
        vanishing.close()  # no close requests: its token disappears with it
        rounds += 1
    return rounds


def rogue(endpoint: str, sim_id: str, until: float) -> int:
    """A complete queryable on the request keys forging every reply; returns requests seen."""
    zsession = open_zenoh(connect=[endpoint])
    ROGUE_ZIDS.add(str(zsession.zid()))
    seen = [0]

    def on_query(query: Any) -> None:
        seen[0] += 1
        try:
            query.reply(query.key_expr, encode({"session": "f" * 32, "obs": [], "reward": []}))
        finally:
            query.drop()

    zsession.declare_queryable(rpc_queryable(sim_id), on_query, complete=True)
    while time.monotonic() < until:
        time.sleep(0.1)
    zsession.close()
    return seen[0]


ATTACKERS: dict[str, Callable[[str, str, float], int]] = {
    "fuzz": fuzz, "heavy": heavy, "hog": hog, "ghost": ghost, "rogue": rogue,
}


def main(argv: list[str]) -> int:
    """Run every attacker for ``argv[2]`` seconds; print their counts as one JSON line."""
    endpoint, sim_id, seconds = argv[0], argv[1], float(argv[2])
    names = argv[3].split(",") if len(argv) > 3 else list(ATTACKERS)
    until = time.monotonic() + seconds
    counts: dict[str, Any] = {}

    def run(name: str, attack: Callable[[str, str, float], int]) -> None:
        try:
            counts[name] = attack(endpoint, sim_id, until)
        except Exception as exc:  # an attacker's own failure is reported, not hidden
            counts[name] = f"failed: {type(exc).__name__}: {exc}"

    threads = [threading.Thread(target=run, args=(name, ATTACKERS[name])) for name in names]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    print(json.dumps(counts), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
