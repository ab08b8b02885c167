"""The wire (PROTOCOL.md sections 1 and 2): unknown fields are ignored, and ok replies come on
the query's own key expression (settled in 1.3).
"""

from __future__ import annotations

import numpy as np

from covrl.protocol.conformance.checks import expect, field
from covrl.protocol.conformance.harness import Harness
from covrl.protocol.keys import rpc_key


def check_unknown_fields_ignored(h: Harness) -> str:
    """Unknown map keys are ignored (section 1): in hello, create, its settings, reset, step and close."""
    extra = {"x_future_field": [1, "two", {"three": 3.0}]}
    h.rpc.ok("hello", {**h.hello_request(h.client), **extra})
    reply = h.rpc.ok("create", {"client": h.client, "settings": h.base_settings(num_envs=2, **extra),
                                **extra}, timeout=2 * h.timeout)
    session_id = field(reply, "session", "create reply")
    h.opened.append((h.client, session_id))
    request = {"client": h.client, "session": session_id, **extra}
    h.rpc.ok("reset", {**request, "seed": None, "index": None})
    h.rpc.ok("step", {**request, "actions": np.zeros(2, np.int64)})
    h.rpc.ok("status", extra)
    h.rpc.ok("close", request)
    return "an unknown field in every request (and in settings) was ignored"


def check_ok_reply_key(h: Harness) -> str:
    """Every ok reply is sent on the key expression of its query, ``covrl/sim/{sim}/rpc/{op}`` (1.3, section 2)."""
    session = {"client": h.client}
    requests = [("hello", h.hello_request(h.client)), ("status", {}),
                ("create", {**session, "settings": h.base_settings()})]
    for op, request in requests:
        reply = h.rpc.call(op, request, timeout=2 * h.timeout)
        expect(reply.ok, f"{op} failed: [{reply.code}] {reply.value.get('message')}")
        expect(reply.key == rpc_key(h.sim_id, op), f"the ok reply to {op} came on {reply.key!r}, not {rpc_key(h.sim_id, op)!r}")
        if op == "create":
            session["session"] = field(reply.value, "session", "create reply")
            h.opened.append((h.client, session["session"]))
    for op, request in (("reset", session), ("step", {**session, "actions": np.zeros(1, np.int64)}), ("close", session)):
        reply = h.rpc.call(op, request)
        expect(reply.ok, f"{op} failed: [{reply.code}] {reply.value.get('message')}")
        expect(reply.key == rpc_key(h.sim_id, op), f"the ok reply to {op} came on {reply.key!r}, not {rpc_key(h.sim_id, op)!r}")
    return "hello, status, create, reset, step and close answered on covrl/sim/{sim}/rpc/{op}"
