"""The coverage world (PROTOCOL.md section 7): layouts, the rules step by step against the
reference model, seeding, scenario lists, and a coverage already complete at reset.
"""

from __future__ import annotations

import math

import numpy as np

from covrl.protocol.conformance.checks import expect
from covrl.protocol.conformance.harness import Harness, SessionInfo, random_actions
from covrl.protocol.conformance.replies import REWARD_ATOL, RETURN_ATOL, RETURN_RTOL, compare_env, first_difference
from covrl.protocol.reference_world import ReferenceEnv, Scenario


def check_random_layouts(h: Harness) -> str:
    """Random layouts have the asked obstacle count, a start with a free 4-neighbour, and
    with ``completable`` every free cell coverable (section 7)."""
    width, height, obstacles = 6, 6, 14
    for completable in (False, True):
        info = h.create(**h.base_settings(num_envs=8, width=width, height=height, obstacles=obstacles,
                                          completable=completable))
        reply = h.reset(info)
        for j, raw in enumerate(reply["info"]["scenario"]):
            s = Scenario.from_map(raw)
            expect(len(s.obstacles) == obstacles, f"env {j} layout has {len(s.obstacles)} obstacles, asked for {obstacles}")
            expect(any(s.free(s.start[0] + dx, s.start[1] + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))),
                   f"env {j} layout start {list(s.start)} has no free 4-neighbour (such layouts are redrawn)")
            if completable:
                free = width * height - obstacles
                expect(reply["info"]["coverable"][j] == free,
                       f"completable env {j}: {reply['info']['coverable'][j]} of {free} free cells coverable")
    return f"{width}x{height} with {obstacles} obstacles, completable false and true: layouts follow section 7"


def _drive(h: Harness, info: SessionInfo, steps: int, seed: int) -> int:
    """Step ``info`` with random actions, comparing everything with the reference model.

    :return: the number of episodes that ended
    """
    settings = info.settings
    initial = settings.get("initial_coverage", "start")
    reply = h.reset(info)
    refs = [ReferenceEnv(Scenario.from_map(s), settings["max_steps"], initial) for s in reply["info"]["scenario"]]
    for i, ref in enumerate(refs):
        compare_env(info, ref, reply["obs"][i], reply["info"], i, f"reset env {i}")
    rng = np.random.default_rng(seed)
    ended_total = 0
    for t in range(steps):
        actions = random_actions(rng, info.num_envs)
        reply = h.step(info, actions)
        outcomes = [ref.step(int(a)) for ref, a in zip(refs, actions)]
        ended = []
        for i, out in enumerate(outcomes):
            where = f"step {t} env {i} (action {actions[i]})"
            expect(abs(float(reply["reward"][i]) - out.reward) <= REWARD_ATOL,
                   f"{where}: reward {reply['reward'][i]:.4f}, the paper reward is {out.reward:.4f}")
            expect(bool(reply["terminated"][i]) == out.terminated,
                   f"{where}: terminated {bool(reply['terminated'][i])}, section 7 gives {out.terminated}")
            expect(bool(reply["truncated"][i]) == out.truncated,
                   f"{where}: truncated {bool(reply['truncated'][i])}, section 7 gives {out.truncated}")
            if out.terminated or out.truncated:
                ended.append(i)
            else:
                compare_env(info, refs[i], reply["obs"][i], reply["info"], i, where)
        if not ended:
            continue
        final = reply["final"]
        order = final["index"].tolist()
        for j, i in enumerate(order):
            ref, where = refs[i], f"step {t} final env {i}"
            compare_env(info, ref, final["obs"][j], final["info"], j, where)
            finfo = final["info"]
            expect(finfo["coverable"][j] == ref.coverable, f"{where}: coverable {finfo['coverable'][j]}, expected {ref.coverable}")
            expect(bool(finfo["success"][j]) == outcomes[i].success, f"{where}: success {bool(finfo['success'][j])}, expected {outcomes[i].success}")
            expect(finfo["length"][j] == ref.length, f"{where}: length {finfo['length'][j]}, the episode took {ref.length} steps")
            expect(math.isclose(float(finfo["return"][j]), ref.episode_return, rel_tol=RETURN_RTOL, abs_tol=RETURN_ATOL),
                   f"{where}: return {finfo['return'][j]:.4f}, the episode's rewards sum to {ref.episode_return:.4f}")
        ended_total += len(order)
        if settings.get("autoreset", True):
            for j, i in enumerate(reply["reset"]["index"].tolist()):
                refs[i] = ReferenceEnv(Scenario.from_map(reply["reset"]["scenario"][j]), settings["max_steps"], initial)
                compare_env(info, refs[i], reply["obs"][i], reply["info"], i, f"step {t} env {i} after autoreset")
        else:
            for i in order:
                compare_env(info, refs[i], reply["obs"][i], reply["info"], i, f"step {t} env {i} (ended)")
            again = h.reset(info, index=order)
            for j, i in enumerate(order):
                refs[i] = ReferenceEnv(Scenario.from_map(again["info"]["scenario"][j]), settings["max_steps"], initial)
                compare_env(info, refs[i], again["obs"][j], again["info"], j, f"reset env {i} after step {t}")
    return ended_total


def check_world_rules(h: Harness) -> str:
    """Positions, coverage, collisions, rewards, episode ends and the paper observation follow
    section 7 step by step, including after autoresets, for both initial coverages."""
    total = 0
    for initial in ("start", "window"):
        info = h.create(**h.base_settings(num_envs=8, width=7, height=6, obstacles=12, max_steps=25,
                                          initial_coverage=initial))
        total += _drive(h, info, 120, seed=1 if initial == "start" else 2)
    expect(total > 0, "no episode ended in 240 steps of 8 environments with max_steps 25")
    return f"240 steps x 8 environments match the reference rules ({total} episodes ended)"


def check_complete_at_reset(h: Harness) -> str:
    """When the coverage is already complete at reset, the first step that does not collide ends
    the episode with success and the +10; one that collides gets -10 and no +10 (1.3, section 7)."""
    h.require("scenarios")
    open_grid = {"width": 3, "height": 3, "start": [1, 1], "obstacles": []}
    east_blocked = {"width": 3, "height": 3, "start": [1, 1], "obstacles": [[2, 1]]}
    info = h.create(num_envs=2, width=3, height=3, scenarios=[open_grid, east_blocked],
                    initial_coverage="window", autoreset=False)
    reset = h.reset(info)
    expect(reset["info"]["covered"].tolist() == reset["info"]["coverable"].tolist() == [9, 8],
           f"a 3x3 window from the centre covers every free cell at reset: covered {reset['info']['covered'].tolist()}, "
           f"coverable {reset['info']['coverable'].tolist()}, expected [9, 8] for both")
    reply = h.step(info, np.zeros(2, np.int64))  # east: a free move, then a collision
    expected = (-0.1 + 0.01 + 10.0, -0.1 - 10.0)
    final = reply["final"]
    successes = dict(zip(final["index"].tolist(), final["info"]["success"].tolist())) if final is not None else {}
    for i, (reward, success) in enumerate(zip(expected, (True, False))):
        expect(abs(float(reply["reward"][i]) - reward) <= REWARD_ATOL,
               f"env {i}: reward {reply['reward'][i]:.4f} for the first step of a coverage complete at reset, expected {reward:.2f}")
        expect(bool(reply["terminated"][i]), f"env {i}: the first step of a coverage complete at reset did not terminate")
        expect(successes.get(i) == success, f"env {i}: final success {successes.get(i)}, expected {success}")
    return "complete at reset: a free first step ends the episode with 9.91 (the +10), a collision with -10.10"


def check_seeding(h: Harness) -> str:
    """Two sessions with the same seed and the same actions give identical obs and rewards;
    so does ``reset(seed=...)`` on two sessions created without a seed."""
    h.require("seeding")
    n = 4
    rng = np.random.default_rng(4)
    actions = [random_actions(rng, n) for _ in range(60)]
    settings = h.base_settings(num_envs=n, obstacles=12, max_steps=15, seed=12345)
    first = h.run_actions(h.create(**settings), actions)
    second = h.run_actions(h.create(**settings), actions)
    difference = first_difference(first, second)
    expect(difference is None, f"same seed 12345, same actions: {difference}")
    settings = h.base_settings(num_envs=n, obstacles=12, max_steps=15)
    third = h.run_actions(h.create(**settings), actions, seed=777)
    fourth = h.run_actions(h.create(**settings), actions, seed=777)
    difference = first_difference(third, fourth)
    expect(difference is None, f"reset(seed=777), same actions: {difference}")
    ended = sum(r["final"] is not None for r in first[1:])
    return f"create seed and reset seed: 60 identical steps each ({ended} with ended episodes)"


def check_scenarios(h: Harness) -> str:
    """A session from explicit scenarios reports scenario i for environment i at the first reset,
    starts at its start, then hands out the next scenarios of the list, wrapping around."""
    h.require("scenarios")
    width, height = 6, 5
    maps = [
        {"width": width, "height": height, "start": [0, 0], "obstacles": [[2, 2], [3, 2]]},
        {"width": width, "height": height, "start": [5, 4], "obstacles": [[0, 4], [1, 3], [4, 0]]},
        {"width": width, "height": height, "start": [2, 1], "obstacles": []},
    ]
    scenarios = [Scenario.from_map(m) for m in maps]
    info = h.create(**h.base_settings(num_envs=2, width=width, height=height, scenarios=maps))
    expect(info.settings.get("scenarios") is not None, "create reply settings scenarios is null")
    reply = h.reset(info)
    for i in range(2):
        got = Scenario.from_map(reply["info"]["scenario"][i])
        expect(got == scenarios[i], f"env {i} first reset reports {got.to_map()}, expected scenario {i} {maps[i]}")
        compare_env(info, ReferenceEnv(scenarios[i], 500), reply["obs"][i], reply["info"], i, f"env {i} at its scenario")
    handed = []
    for expected_index in (2, 0, 1):
        again = h.reset(info, index=[0])
        got = Scenario.from_map(again["info"]["scenario"][0])
        expect(got == scenarios[expected_index],
               f"after scenarios {handed or [0, 1]}, the next reset got {got.to_map()}, expected scenario {expected_index} (the next one, wrapping around)")
        handed.append(expected_index)
    for bad, what in (
        ({"width": width, "height": height, "start": [2, 2], "obstacles": [[2, 2]]}, "start on an obstacle"),
        ({"width": width, "height": height, "start": [0, 0], "obstacles": [[9, 1]]}, "an obstacle outside the grid"),
        ({"width": width, "height": height, "start": [0, 0], "obstacles": [[1, 1], [1, 1]]}, "a repeated obstacle"),
        ({"width": width, "height": height, "start": [6, 0], "obstacles": []}, "a start outside the grid"),
    ):
        h.rpc.error("create", {"client": h.client, "settings": h.base_settings(width=width, height=height, scenarios=[bad])},
                    "invalid_settings", f"a scenario with {what}")
    return "scenario i at env i's first reset; later resets take 2, 0, 1; malformed scenarios refused"
