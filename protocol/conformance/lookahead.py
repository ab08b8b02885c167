"""Lookahead (PROTOCOL.md section 4.7, protocol 1.4): the ``lookahead`` field of ``reset`` and
``step`` replies predicts the next step, for every action, exactly.

Both checks run only on a simulator that lists the ``lookahead`` capability.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from covrl.protocol.conformance.checks import CheckFailed, expect
from covrl.protocol.conformance.harness import Harness, random_actions
from covrl.protocol.lookahead import PREDICTED_FIELDS


def check_lookahead(h: Harness) -> str:
    """Over random steps of 3 environments (collisions, completed coverage and the step cap
    included), every step's reply equals the previous reply's lookahead entries of the actions sent."""
    h.require("lookahead")
    n, steps = 3, 300
    info = h.create(**h.base_settings(num_envs=n, obstacles=6, max_steps=25, seed=4, lookahead=True))
    ahead = _lookahead(h.reset(info, seed=4), n, "reset reply")
    rng = np.random.default_rng(1)
    ended = 0
    for t in range(steps):
        actions = random_actions(rng, n)
        reply = h.step(info, actions)
        final = reply.get("final") or {}
        last = dict(zip(np.asarray(final.get("index", []), dtype=int).tolist(), range(len(final.get("index", [])))))
        for i, a in enumerate(actions.tolist()):
            where = f"step {t + 1}, environment {i}, action {a}"
            ends = bool(ahead["terminated"][a][i] or ahead["truncated"][a][i])
            expect(ends == (i in last), f"{where}: the lookahead says the episode {'ends' if ends else 'goes on'}, the step says otherwise")
            for key in ("reward", "terminated", "truncated"):
                _same(ahead[key][a][i], np.asarray(reply[key])[i], f"{where}: {key}")
            if i in last:  # the episode ended: the lookahead holds its last state, as Final does
                _same(ahead["obs"][a][i], np.asarray(final["obs"])[last[i]], f"{where}: obs (the Final obs)")
                ended += 1
                continue
            _same(ahead["obs"][a][i], np.asarray(reply["obs"])[i], f"{where}: obs")
            for key, value in reply["info"].items():
                if key in ahead["info"]:
                    _same(ahead["info"][key][a][i], np.asarray(value)[i], f"{where}: info {key}")
        ahead = _lookahead(reply, n, f"step {t + 1} reply")
    expect(ended > 0, f"no episode ended in {steps} steps of {n} environments with a 25-step cap")
    return f"{steps} steps of {n} environments, {ended} episode ends: every reply as its lookahead said"


def check_lookahead_needs_autoreset(h: Harness) -> str:
    """``lookahead`` with ``autoreset`` false is ``invalid_settings``; without the setting no
    reply carries a lookahead."""
    h.require("lookahead")
    message = h.rpc.error(
        "create", {"client": h.client, "settings": {"lookahead": True, "autoreset": False}}, "invalid_settings",
        "lookahead true with autoreset false",
    )
    info = h.create(**h.base_settings())
    plain = [h.reset(info), h.step(info, np.zeros(1, np.int64))]
    expect(all("lookahead" not in reply for reply in plain), "a session created without lookahead got replies with a lookahead")
    return f"refused with invalid_settings ({message[:60]}); no lookahead unless asked for"


def _lookahead(reply: dict[str, Any], n: int, what: str) -> dict[str, Any]:
    """The reply's lookahead, its shapes checked: ``[4, n, ...]`` for every field."""
    ahead = reply.get("lookahead")
    if not isinstance(ahead, dict) or not isinstance(ahead.get("info"), dict):
        raise CheckFailed(f"{what} has no lookahead map (the session was created with lookahead true)")
    for key in PREDICTED_FIELDS:
        shape = np.shape(ahead.get(key))
        expect(shape[:2] == (4, n), f"{what}: lookahead {key} has shape {list(shape)}, expected [4, {n}, ...]")
    for key, value in ahead["info"].items():
        expect(np.shape(value)[:2] == (4, n), f"{what}: lookahead info {key} has shape {list(np.shape(value))}, expected [4, {n}, ...]")
    return ahead


def _same(predicted: Any, actual: Any, what: str) -> None:
    expect(np.array_equal(np.asarray(predicted), np.asarray(actual)),
           f"{what} is {np.asarray(actual).tolist()!r:.80}, the lookahead said {np.asarray(predicted).tolist()!r:.80}")
