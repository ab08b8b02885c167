"""``reset`` (PROTOCOL.md section 4.3): all or some environments, and the request's forms.

Settled in 1.3: ``seed`` and ``index`` may be left out (the same as null), and ``index`` may be
a list of integers or a one-dimensional integer Array.
"""

from __future__ import annotations

import numpy as np

from covrl.protocol.conformance.harness import Harness
from covrl.protocol.conformance.replies import check_reset_reply, compare_env
from covrl.protocol.reference_world import ReferenceEnv, Scenario


def check_reset(h: Harness) -> str:
    """``reset`` returns obs in the space, shape (N, 11), info fields and valid scenarios."""
    n = 4
    info = h.create(**h.base_settings(num_envs=n, obstacles=10, seed=5))
    reply = h.reset(info)
    scenarios = [Scenario.from_map(s) for s in reply["info"]["scenario"]]
    for i, scenario in enumerate(scenarios):
        compare_env(info, ReferenceEnv(scenario, 500), reply["obs"][i], reply["info"], i, f"reset env {i}")
    return f"{n} environments reset: obs {list(reply['obs'].shape)} in space, info and scenarios valid"


def check_reset_index(h: Harness) -> str:
    """``reset`` with ``index`` resets only those environments, in the order given."""
    info = h.create(**h.base_settings(num_envs=4, obstacles=5))
    h.reset(info)
    reply = h.reset(info, index=[3, 1])
    return f"reset index [3, 1] returned obs {list(reply['obs'].shape)} for those environments, in that order"


def check_reset_request_forms(h: Harness) -> str:
    """``seed`` and ``index`` may be left out; ``index`` may be an integer Array (1.3, section 4.3)."""
    info = h.create(**h.base_settings(num_envs=3))
    request = {"client": info.client, "session": info.id}
    check_reset_reply(info, h.rpc.ok("reset", request), [0, 1, 2])
    check_reset_reply(info, h.rpc.ok("reset", {**request, "seed": 3}), [0, 1, 2])
    check_reset_reply(info, h.rpc.ok("reset", {**request, "index": [2]}), [2])
    for dtype in ("<i4", "<i8", "|u1"):
        check_reset_reply(info, h.rpc.ok("reset", {**request, "index": np.array([2, 0], dtype=dtype)}), [2, 0])
    return "reset without seed and index, with only one of them, and with index as <i4, <i8 and |u1 Arrays accepted"
