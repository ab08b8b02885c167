"""Checks of reply contents: the reset and step replies' formats, and one environment's state
against the reference model of section 7.

The harness runs :func:`check_reset_reply` and :func:`check_step_reply` on every reset and step
the suite sends, so every check also checks the formats. :func:`compare_env` compares one
environment of a reply with :class:`~covrl.protocol.reference_world.ReferenceEnv`; it checks shapes
before values, so a simulator whose observation has another shape fails with a message.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from covrl.protocol.conformance.checks import check_scenario, expect, expect_array, expect_in_space, field
from covrl.protocol.reference_world import ReferenceEnv, Scenario, coverable_cells

if TYPE_CHECKING:
    from covrl.protocol.conformance.harness import SessionInfo

# Tolerances when comparing a simulator's float32 values with the reference model.
OBS_ATOL = 1e-5
REWARD_ATOL = 1e-4
# ... and an episode's float32 return with the sum of its rewards.
RETURN_RTOL, RETURN_ATOL = 1e-4, 1e-3


def check_action_mask(session: SessionInfo, info: dict[str, Any], k: int, what: str) -> None:
    """With the ``action_mask`` capability, ``info`` must carry ``action_mask`` Array[k, 4] |b1."""
    if session.action_mask:
        expect_array(field(info, "action_mask", what), f"{what} action_mask", [k, 4], "|b1")


def check_reset_reply(session: SessionInfo, reply: dict[str, Any], index: list[int]) -> list[Scenario]:
    """Check the shapes, dtypes and scenario format of a reset reply; return its scenarios."""
    k = len(index)
    expect_in_space(field(reply, "obs", "reset reply"), session.observation_space, k, "reset obs")
    got_index = expect_array(field(reply, "index", "reset reply"), "reset index", [k], "<i4")
    expect(got_index.tolist() == list(index), f"reset index is {got_index.tolist()}, expected {list(index)}")
    rinfo = field(reply, "info", "reset reply")
    position = expect_array(field(rinfo, "position", "reset info"), "reset info position", [k, 2], "<i4")
    covered = expect_array(field(rinfo, "covered", "reset info"), "reset info covered", [k], "<i4")
    collided = expect_array(field(rinfo, "collided", "reset info"), "reset info collided", [k], "|b1")
    coverable = expect_array(field(rinfo, "coverable", "reset info"), "reset info coverable", [k], "<i4")
    scenarios = field(rinfo, "scenario", "reset info")
    expect(isinstance(scenarios, list) and len(scenarios) == k, f"reset info scenario must be a list of {k} Scenarios")
    width, height = session.grid
    parsed = [check_scenario(s, width, height, f"reset info scenario[{j}]") for j, s in enumerate(scenarios)]
    check_action_mask(session, rinfo, k, "reset info")
    for j, scenario in enumerate(parsed):
        expect(tuple(position[j]) == scenario.start,
               f"reset env {index[j]}: position {position[j].tolist()} is not the scenario start {list(scenario.start)}")
        expect(not collided[j], f"reset env {index[j]}: collided is true at reset")
        expect(coverable[j] == len(coverable_cells(scenario)),
               f"reset env {index[j]}: coverable is {coverable[j]}, section 7 gives {len(coverable_cells(scenario))}")
        expect(1 <= covered[j] <= coverable[j], f"reset env {index[j]}: covered {covered[j]} not in 1..coverable")
    return parsed


def check_step_reply(session: SessionInfo, reply: dict[str, Any]) -> None:
    """Check the shapes and dtypes of every field of a step reply."""
    n = session.num_envs
    expect_in_space(field(reply, "obs", "step reply"), session.observation_space, n, "step obs")
    reward = expect_array(field(reply, "reward", "step reply"), "step reward", [n], "<f4")
    expect(np.all(np.isfinite(reward)), f"step reward holds non-finite values: {reward.tolist()}")
    terminated = expect_array(field(reply, "terminated", "step reply"), "step terminated", [n], "|b1")
    truncated = expect_array(field(reply, "truncated", "step reply"), "step truncated", [n], "|b1")
    sinfo = field(reply, "info", "step reply")
    expect_array(field(sinfo, "position", "step info"), "step info position", [n, 2], "<i4")
    expect_array(field(sinfo, "covered", "step info"), "step info covered", [n], "<i4")
    expect_array(field(sinfo, "collided", "step info"), "step info collided", [n], "|b1")
    check_action_mask(session, sinfo, n, "step info")
    ended = np.flatnonzero(terminated | truncated).tolist()
    final, reset = field(reply, "final", "step reply"), field(reply, "reset", "step reply")
    if not ended:
        expect(final is None, "step final must be null when no episode ended")
        expect(reset is None, "step reset must be null when no episode ended")
        return
    expect(final is not None, f"environments {ended} ended but step final is null")
    k = len(ended)
    final_index = expect_array(field(final, "index", "final"), "final index", [k], "<i4")
    expect(sorted(final_index.tolist()) == ended,
           f"final index is {final_index.tolist()}, the environments that ended are {ended}")
    expect_in_space(field(final, "obs", "final"), session.observation_space, k, "final obs")
    finfo = field(final, "info", "final")
    for key, shape, dtype in (("position", [k, 2], "<i4"), ("covered", [k], "<i4"), ("collided", [k], "|b1"),
                              ("coverable", [k], "<i4"), ("success", [k], "|b1"), ("length", [k], "<i4"),
                              ("return", [k], "<f4")):
        expect_array(field(finfo, key, "final info"), f"final info {key}", shape, dtype)
    expect(np.all(np.isfinite(finfo["return"])), "final info return holds non-finite values")
    if session.settings.get("autoreset", True):
        expect(reset is not None, f"environments {ended} ended with autoreset on but step reset is null")
        reset_index = expect_array(field(reset, "index", "reset"), "step reset index", [k], "<i4")
        expect(reset_index.tolist() == final_index.tolist(),
               f"step reset index {reset_index.tolist()} differs from final index {final_index.tolist()}")
        scenarios = field(reset, "scenario", "step reset")
        expect(isinstance(scenarios, list) and len(scenarios) == k, f"step reset scenario must be a list of {k} Scenarios")
        width, height = session.grid
        for j, s in enumerate(scenarios):
            check_scenario(s, width, height, f"step reset scenario[{j}]")
    else:
        expect(reset is None, "step reset must be null with autoreset false")


def compare_env(session: SessionInfo, ref: ReferenceEnv, obs: np.ndarray, info: dict[str, Any], i: int, where: str) -> None:
    """Compare environment ``i`` of a reply (its obs row and info arrays) with the reference."""
    expect(tuple(info["position"][i]) == ref.position,
           f"{where}: position {info['position'][i].tolist()}, section 7 gives {list(ref.position)}")
    expect(info["covered"][i] == len(ref.covered), f"{where}: covered {info['covered'][i]}, section 7 gives {len(ref.covered)}")
    expect(bool(info["collided"][i]) == ref.collided, f"{where}: collided {bool(info['collided'][i])}, section 7 gives {ref.collided}")
    if session.action_mask and "action_mask" in info:
        mask, expected_mask = info["action_mask"][i], ref.action_mask()
        expect(np.array_equal(mask, expected_mask),
               f"{where}: action_mask {mask.tolist()}, the rays give {expected_mask.tolist()} (E, W, N, S)")
    expected = ref.observation()
    expect(np.shape(obs) == expected.shape,
           f"{where}: the paper observation has shape {list(np.shape(obs))}, section 7 gives {list(expected.shape)}")
    expect(np.allclose(obs, expected, atol=OBS_ATOL),
           f"{where}: paper obs {np.round(obs, 4).tolist()}, section 7 gives {np.round(expected, 4).tolist()}")


def first_difference(a: list[Any], b: list[Any]) -> str | None:
    """Compare two sequences of reset/step replies; return their first difference, or None."""
    for t, (ra, rb) in enumerate(zip(a, b)):
        for key in ("obs", "reward", "terminated", "truncated"):
            if key in ra and not np.array_equal(ra[key], rb[key]):
                return f"reply {t}: {key} differs ({np.asarray(ra[key]).tolist()} vs {np.asarray(rb[key]).tolist()})"
        sa, sb = ra.get("info", {}).get("scenario"), rb.get("info", {}).get("scenario")
        if sa is not None and [Scenario.from_map(s) for s in sa] != [Scenario.from_map(s) for s in sb]:
            return f"reply {t}: the reset scenarios differ"
    return None
