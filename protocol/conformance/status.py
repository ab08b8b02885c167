"""``status`` (PROTOCOL.md section 4.6): the reply, the request's forms, the load figures.

Settled in 1.3: the request is any map (``{}``), its fields ignored; ``steps_per_second`` is
the environment steps of the last 10 seconds divided by 10.
"""

from __future__ import annotations

import numpy as np

from covrl.protocol.codec import encode
from covrl.protocol.conformance.checks import expect, field
from covrl.protocol.conformance.harness import Harness

# The window of ``load.steps_per_second`` (section 4.6).
RATE_WINDOW_SECONDS = 10.0


def check_status(h: Harness) -> str:
    """``status`` answers ``{}`` with simulator, protocol, sessions (ids shortened) and load."""
    info = h.create(**h.base_settings(num_envs=2))
    h.reset(info)
    h.step(info, np.zeros(2, np.int64))
    reply = h.rpc.ok("status", {})
    simulator = field(reply, "simulator", "status reply")
    expect(field(simulator, "id", "status simulator") == h.sim_id, "status simulator id differs from hello's")
    expect(isinstance(field(reply, "protocol", "status reply"), str), "status protocol must be a str")
    sessions = field(reply, "sessions", "status reply")
    expect(isinstance(sessions, list), "status sessions must be a list")
    ours = None
    for entry in sessions:
        for key, kind in (("session", str), ("client", str), ("num_envs", int), ("steps", int), ("created", (int, float))):
            expect(isinstance(field(entry, key, "status session"), kind), f"status session {key} has the wrong type")
        expect(len(entry["session"]) <= 8, f"status reveals a session id of {len(entry['session'])} characters (at most 8)")
        if entry["client"] == h.client and info.id.startswith(entry["session"]):
            ours = entry
    expect(ours is not None, f"status does not list our session {info.id[:8]}")
    expect(ours["num_envs"] == 2, f"status lists num_envs {ours['num_envs']} for a session of 2")
    expect(info.id not in repr(reply), "status reveals a full session id")
    load = field(reply, "load", "status reply")
    for key, kind in (("sessions", int), ("envs", int), ("steps_per_second", (int, float))):
        expect(isinstance(field(load, key, "status load"), kind), f"status load {key} has the wrong type")
    return f"{len(sessions)} sessions listed with shortened ids; load {load}"


def check_status_request_and_load(h: Harness) -> str:
    """``status`` takes any map and ignores its fields, refuses a non-map with ``bad_request``;
    ``steps`` counts environment steps and ``steps_per_second`` covers the last 10 s (1.3, section 4.6)."""
    h.rpc.ok("status", {"client": h.client})
    for payload, what in ((b"", "an empty payload"), (encode([]), "a list")):
        h.rpc.error("status", payload, "bad_request", what, raw=True)
    n, steps = 4, 5
    info = h.create(**h.base_settings(num_envs=n))
    h.reset(info)
    for _ in range(steps):
        h.step(info, np.zeros(n, np.int64))
    reply = h.rpc.ok("status", {})
    ours = [e for e in field(reply, "sessions", "status reply")
            if isinstance(e, dict) and e.get("client") == h.client and info.id.startswith(str(e.get("session")))]
    expect(len(ours) == 1, f"status lists {len(ours)} entries for our session {info.id[:8]}")
    expect(ours[0]["steps"] == n * steps, f"status steps is {ours[0]['steps']} after {steps} steps of {n} environments "
                                          f"(it counts environment steps: {n * steps})")
    rate = field(field(reply, "load", "status reply"), "steps_per_second", "status load")
    least = n * steps / RATE_WINDOW_SECONDS
    expect(isinstance(rate, (int, float)) and rate >= least,
           f"status steps_per_second is {rate!r} right after {n * steps} environment steps; over a 10 s window it is at least {least}")
    return f"status with fields accepted, non-maps refused; steps {n * steps}, steps_per_second {rate:.1f} >= {least}"
