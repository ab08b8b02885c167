"""Discovery (PROTOCOL.md section 8): the simulator's liveliness token lists it.

The first check of the suite: it finds the simulator to test and sets up the harness's
:class:`~covrl.protocol.conformance.rpc.Rpc`.
"""

from __future__ import annotations

import time

from covrl.protocol.conformance.checks import CheckFailed
from covrl.protocol.conformance.harness import Harness
from covrl.protocol.conformance.rpc import Rpc
from covrl.protocol.keys import SIM_TOKEN_ALL, sim_id_from_token


def check_discovery(h: Harness) -> str:
    """A liveliness ``get`` on ``covrl/alive/sim/*`` lists the simulator (section 8)."""
    deadline = time.monotonic() + h.timeout
    seen: list[str] = []
    while True:
        seen = []
        for reply in h.zsession.liveliness().get(SIM_TOKEN_ALL, timeout=min(1.0, h.timeout)):
            if reply.ok is not None:
                try:
                    seen.append(sim_id_from_token(reply.ok.key_expr))
                except ValueError as exc:
                    raise CheckFailed(f"malformed simulator token: {exc}") from None
        if (h.sim_id in seen) if h.sim_id else seen:
            break
        if time.monotonic() > deadline:
            wanted = f"token covrl/alive/sim/{h.sim_id}" if h.sim_id else "simulator token (covrl/alive/sim/*)"
            raise CheckFailed(f"no {wanted} within {h.timeout:.1f} s (simulators seen: {', '.join(seen) or 'none'}); "
                              "is the simulator running and the endpoint right?")
        time.sleep(0.1)
    if h.sim_id is None:
        h.sim_id = sorted(seen)[0]
    h.rpc = Rpc(h.zsession, h.sim_id, h.timeout)
    others = sorted(set(seen) - {h.sim_id})
    return f"token covrl/alive/sim/{h.sim_id} present" + (f" (also seen: {', '.join(others)})" if others else "")
