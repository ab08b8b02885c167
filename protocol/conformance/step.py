"""``step`` (PROTOCOL.md section 4.4): the batched step, the forms of ``actions``, autoreset,
and the errors of a step.

Settled in 1.3: ``actions`` is an integer Array or a flat list of integers; anything that is
not an integer (1.7, 2.0, true, a string) is ``invalid_action``; the checks of a step run in
the order ``wrong_action_count``, ``invalid_action``, ``needs_reset``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from covrl.protocol.conformance.checks import CheckFailed, check_scenario, expect
from covrl.protocol.conformance.harness import Harness, random_actions
from covrl.protocol.conformance.replies import RETURN_ATOL, RETURN_RTOL, compare_env, first_difference
from covrl.protocol.reference_world import ReferenceEnv


def check_step_before_reset(h: Harness) -> str:
    """The first operation on a new session must be ``reset``: ``step`` gets ``needs_reset``."""
    info = h.create(**h.base_settings(num_envs=2))
    h.step_error(info, np.zeros(2, np.int64), "needs_reset", "a session that was never reset")
    return "step before reset refused with needs_reset"


def check_step(h: Harness) -> str:
    """A batched ``step`` of N environments: shapes and dtypes of every field, finite rewards."""
    n = 6
    info = h.create(**h.base_settings(num_envs=n, obstacles=8, max_steps=10))
    h.reset(info)
    rng = np.random.default_rng(0)
    for _ in range(25):
        h.step(info, random_actions(rng, n))
    return f"25 steps of {n} environments: every field well formed, rewards finite"


def check_integer_action_dtypes(h: Harness) -> str:
    """Actions of any integer dtype are accepted (section 3)."""
    n = 3
    info = h.create(**h.base_settings(num_envs=n))
    h.reset(info)
    dtypes = ["|u1", "|i1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8"]
    for dtype in dtypes:
        h.step(info, np.array([0, 2, 1], dtype=dtype))
    return f"actions accepted as {', '.join(dtypes)}"


def check_step_action_forms(h: Harness) -> str:
    """A flat list of integers is accepted as ``actions``; non-integers (fractional or integral
    floats, booleans, strings, nested or huge values) are ``invalid_action``; an Array of another
    shape is ``wrong_action_count`` (1.3, section 4.4)."""
    info = h.create(**h.base_settings(num_envs=3))
    h.reset(info)
    h.step(info, [0, 2, 1])
    not_integers: list[Any] = [
        [0, 1.7, 0], np.array([0, 1.7, 0]), [0, 2.0, 0], np.array([0, 2, 0], dtype="<f4"),
        [True, 0, 0], np.array([True, False, True]), ["0", 0, 0], [0, None, 0], [0, [1], 0], [0, 2**64 - 1, -1],
    ]
    for actions in not_integers:
        h.step_error(info, actions, "invalid_action", f"actions {_shown(actions)}")
    h.step_error(info, np.zeros((3, 1), np.int64), "wrong_action_count", "actions of shape [3, 1]")
    h.step(info, np.zeros(3, np.int64))  # the refused steps changed nothing
    return f"a plain list accepted; {len(not_integers)} non-integer action lists refused with invalid_action"


def check_step_error_order(h: Harness) -> str:
    """With several problems, a step gets the first of ``wrong_action_count``, ``invalid_action``,
    ``needs_reset`` (1.3, section 4.4), before the first reset and after an episode ended."""
    info = h.create(**h.base_settings(num_envs=3, max_steps=1, autoreset=False))
    for when in ("before the first reset", "with every episode ended"):
        h.step_error(info, np.array([9, 9]), "wrong_action_count", f"2 invalid actions for 3 environments {when}")
        h.step_error(info, [0, 1.5], "wrong_action_count", f"2 actions, one fractional, for 3 environments {when}")
        h.step_error(info, np.array([0, 9, 0]), "invalid_action", f"action 9 {when}")
        h.step_error(info, [0, 1.5, 0], "invalid_action", f"action 1.5 {when}")
        h.step_error(info, np.zeros(3, np.int64), "needs_reset", f"valid actions {when}")
        if when == "before the first reset":
            h.reset(info)
            reply = h.step(info, np.zeros(3, np.int64))
            expect(np.all(reply["truncated"]), "every episode reached max_steps = 1 but not all are truncated")
    return "wrong_action_count before invalid_action before needs_reset, before the first reset and after episodes ended"


def check_autoreset(h: Harness) -> str:
    """With autoreset, an ended episode's summary is in ``final`` and obs[i] is the new episode's."""
    h.require("autoreset")
    n = 5
    info = h.create(num_envs=n, obstacles=10, max_steps=30, autoreset=True)
    reply = h.reset(info)
    lengths, returns = np.zeros(n, int), np.zeros(n)
    rng = np.random.default_rng(3)
    for t in range(200):
        reply = h.step(info, random_actions(rng, n))
        lengths += 1
        returns += reply["reward"]
        if reply["final"] is None:
            continue
        final, reset = reply["final"], reply["reset"]
        width, height = info.grid
        for j, i in enumerate(final["index"].tolist()):
            expect(final["info"]["length"][j] == lengths[i],
                   f"final length of env {i} is {final['info']['length'][j]}, its episode took {lengths[i]} steps")
            expect(math.isclose(float(final["info"]["return"][j]), returns[i], rel_tol=RETURN_RTOL, abs_tol=RETURN_ATOL),
                   f"final return of env {i} is {final['info']['return'][j]:.4f}, its rewards sum to {returns[i]:.4f}")
            scenario = check_scenario(reset["scenario"][j], width, height, f"reset scenario of env {i}")
            compare_env(info, ReferenceEnv(scenario, 30), reply["obs"][i], reply["info"], i,
                        f"obs[{i}] after autoreset (new episode)")
            lengths[i], returns[i] = 0, 0.0
        return (f"episode of env {final['index'].tolist()} ended at step {t}: final well formed, "
                f"reset scenario valid, obs[i] is the new episode's first observation")
    raise CheckFailed("no episode ended in 200 steps with max_steps 30")


def check_no_autoreset(h: Harness) -> str:
    """With autoreset false, ``final`` is given, ``reset`` is null, and stepping again gets ``needs_reset``."""
    n = 3
    info = h.create(num_envs=n, max_steps=4, autoreset=False)
    h.reset(info)
    actions = np.array([0, 2, 1], dtype=np.int64)
    for _ in range(3):
        reply = h.step(info, actions)
        expect(reply["final"] is None, "an episode ended before max_steps in an obstacle-free grid")
    reply = h.step(info, actions)
    expect(reply["final"] is not None and sorted(reply["final"]["index"].tolist()) == list(range(n)),
           "every episode reached max_steps = 4 but final does not list them all")
    expect(np.all(reply["truncated"]), "episodes at max_steps must be truncated")
    expect(np.allclose(reply["final"]["obs"], reply["obs"][reply["final"]["index"]]),
           "with autoreset false obs[i] must be the last observation (= final obs)")
    h.step_error(info, actions, "needs_reset", "ended environments not reset (autoreset false)")
    h.reset(info, index=[0, 1])
    h.step_error(info, actions, "needs_reset", "environment 2 ended and not reset")
    h.reset(info, index=[2])
    h.step(info, actions)
    return "final given, reset null, needs_reset until every ended environment is reset"


def check_rejected_step_changes_nothing(h: Harness) -> str:
    """A rejected step (wrong count, invalid action) changes nothing: a twin session with the
    same seed that never received it stays identical."""
    h.require("seeding")
    n = 3
    settings = h.base_settings(num_envs=n, obstacles=10, max_steps=12, seed=99)
    twin_a, twin_b = h.create(**settings), h.create(**settings)
    rng = np.random.default_rng(5)
    actions = [random_actions(rng, n) for _ in range(30)]
    replies_a, replies_b = [h.reset(twin_a)], [h.reset(twin_b)]
    for t, a in enumerate(actions):
        if t % 5 == 2:
            h.step_error(twin_a, np.zeros(n + 1, np.int64), "wrong_action_count", f"{n + 1} actions")
            h.step_error(twin_a, np.array([0, 9, 0]), "invalid_action", "action 9")
        replies_a.append(h.step(twin_a, a))
        replies_b.append(h.step(twin_b, a))
    difference = first_difference(replies_a, replies_b)
    expect(difference is None, f"after rejected steps the session diverged from its twin: {difference}")
    return "12 rejected steps left the session identical to its twin over 30 steps"


def _shown(actions: Any) -> str:
    """``actions`` for a message: a list as written, an Array as its values and dtype."""
    if isinstance(actions, np.ndarray):
        return f"{actions.tolist()} as an Array of {actions.dtype.str}"
    return repr(actions)
