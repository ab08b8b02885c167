"""Liveliness (PROTOCOL.md section 8): a dead client's sessions are closed, and the simulator
outlives every bad request.

Settled in 1.3: once a client's token has gone, requests of that client naming its sessions get
``closed_session``, as after a ``close``.
"""

from __future__ import annotations

import secrets
import time

from covrl.protocol.conformance.checks import expect, field
from covrl.protocol.conformance.harness import Harness
from covrl.protocol.keys import SIM_TOKEN_ALL, client_token


def check_client_liveliness(h: Harness) -> str:
    """When a client's liveliness token disappears, the simulator closes its sessions (section 8)."""
    client = f"conformance-{secrets.token_hex(4)}"
    token = h.zsession.liveliness().declare_token(client_token(client))
    try:
        h.rpc.ok("hello", h.hello_request(client))
        info = h.create(client=client, **h.base_settings())
        h.reset(info)
    finally:
        token.undeclare()
    deadline = time.monotonic() + h.timeout
    request = {"client": client, "session": info.id, "seed": None, "index": None}
    while True:
        reply = h.rpc.call("reset", request)
        if not reply.ok:
            expect(reply.code == "closed_session",
                   f"after the client's token vanished, reset got [{reply.code}] {reply.value['message']!r}, "
                   "expected closed_session (the session was closed, as by close)")
            return "the session was closed after the client's token disappeared: reset got closed_session"
        expect(time.monotonic() < deadline, f"the session still works {h.timeout:.1f} s after its client's token disappeared")
        time.sleep(0.1)


def check_alive_after_errors(h: Harness) -> str:
    """After the error storm the simulator still answers ``hello`` and its token is alive."""
    reply = h.rpc.ok("hello", h.hello_request(h.client))
    field(reply, "protocol", "hello reply")
    tokens = [str(r.ok.key_expr) for r in h.zsession.liveliness().get(SIM_TOKEN_ALL, timeout=h.timeout) if r.ok]
    expect(f"covrl/alive/sim/{h.sim_id}" in tokens, "the simulator's liveliness token disappeared")
    return "hello still answered and the liveliness token is still there"
