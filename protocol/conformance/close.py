"""``close`` (PROTOCOL.md section 4.5): the reply, and ``closed_session`` afterwards."""

from __future__ import annotations

import numpy as np

from covrl.protocol.conformance.checks import expect, field
from covrl.protocol.conformance.harness import Harness


def check_error_closed_session(h: Harness) -> str:
    """``close`` replies ``{"closed": id}``; later requests naming it get ``closed_session``."""
    info = h.create(**h.base_settings())
    h.reset(info)
    reply = h.rpc.ok("close", {"client": h.client, "session": info.id})
    expect(field(reply, "closed", "close reply") == info.id, f"close reply closed is {reply['closed']!r}, not the session id")
    for op, extra in (("reset", {"seed": None, "index": None}), ("step", {"actions": np.zeros(1, np.int64)}), ("close", {})):
        h.rpc.error(op, {"client": h.client, "session": info.id, **extra}, "closed_session", "a closed session")
    return "reset, step and close after close refused with closed_session"
