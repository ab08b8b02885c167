"""``create`` (PROTOCOL.md section 4.2): the reply, the settings echo, and settings errors.

Which code a bad ``settings`` gets was settled in 1.3: the ``settings`` field itself of the
wrong type is ``bad_request`` (a request field, section 5); anything wrong inside it, a wrong
type included, is ``invalid_settings``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from covrl.protocol.conformance.checks import expect, field
from covrl.protocol.conformance.harness import DEFAULT_SETTINGS, SETTING_KEYS, Harness
from covrl.protocol.reference_world import PAPER_OBS_SIZE, Scenario


def check_create(h: Harness) -> str:
    """``create`` returns a session id, num_envs and well-formed spaces (``paper``: Box(0, 1, (11,)))."""
    first = h.create(**h.base_settings())
    second = h.create(**h.base_settings())
    expect(first.id != second.id, "two creates returned the same session id")
    expect(len(first.id) >= 22, f"session id {first.id[:8]}... has {len(first.id)} characters: too short to hold 128 random bits")
    action = first.action_space
    expect(action["type"] == "discrete" and action["n"] == 4, f"action space must be Discrete(4), got {action!r}")
    obs = first.observation_space
    expect(obs["type"] == "box" and obs["shape"] == [PAPER_OBS_SIZE] and obs["dtype"] == "<f4",
           f"the paper observation space must be Box shape [11] <f4, got {obs['type']} {obs.get('shape')} {obs.get('dtype')}")
    expect(np.all(obs["low"] == 0) and np.all(obs["high"] == 1), "the paper observation space must be Box(0, 1)")
    return f"session {first.id[:8]}...: Discrete(4) actions, Box(0, 1, (11,), <f4) observations"


def check_create_settings_echo(h: Harness) -> str:
    """``create`` echoes the settings in force with the defaults filled in."""
    info = h.create(**h.base_settings())
    for key in SETTING_KEYS:
        field(info.settings, key, "create reply settings")
    expected = dict(DEFAULT_SETTINGS, **h.base_settings())
    for key, value in expected.items():
        expect(info.settings[key] == value and type(info.settings[key]) is type(value),
               f"create reply settings {key} is {info.settings[key]!r}, the default is {value!r}")
    given = h.base_settings(width=7, height=5, num_envs=3, max_steps=40, seed=11, initial_coverage="window")
    info = h.create(**given)
    for key, value in given.items():
        expect(info.settings.get(key) == value, f"create reply settings {key} is {info.settings.get(key)!r}, asked for {value!r}")
    return "every setting echoed; defaults filled in; explicit values kept"


def check_create_settings_types(h: Harness) -> str:
    """``settings`` left out or null is ``{}``; ``settings`` that is not a map is ``bad_request``;
    a setting of the wrong type inside it is ``invalid_settings`` (1.3, sections 4.2 and 5)."""
    for request, what in (({"client": h.client}, "left out"), ({"client": h.client, "settings": None}, "null")):
        reply = h.rpc.ok("create", request, timeout=2 * h.timeout)
        h.opened.append((h.client, field(reply, "session", "create reply")))
        settings = field(reply, "settings", "create reply")
        expect(isinstance(settings, dict) and settings.get("num_envs") == 1 and settings.get("width") == 9,
               f"create with settings {what}: the echo {settings!r:.120} does not hold the defaults")
    not_maps: list[Any] = [[1, 2], "width=9", 5, True]
    for settings in not_maps:
        h.rpc.error("create", {"client": h.client, "settings": settings}, "bad_request", f"settings {settings!r} (not a map)")
    wrong_types: list[dict[str, Any]] = [
        {"width": "9"}, {"width": 9.0}, {"height": None}, {"num_envs": True}, {"obstacles": "2"},
        {"max_steps": [500]}, {"seed": "1"}, {"autoreset": 1}, {"completable": "yes"},
        {"observation": 3}, {"reward": ["paper"]}, {"initial_coverage": None}, {"scenarios": 5},
    ]
    for settings in wrong_types:
        h.rpc.error("create", {"client": h.client, "settings": settings}, "invalid_settings", f"settings {settings}")
    return (f"settings left out or null took the defaults; {len(not_maps)} non-maps refused with bad_request, "
            f"{len(wrong_types)} wrongly typed settings with invalid_settings")


def check_create_scenario_settings(h: Harness) -> str:
    """An empty ``scenarios`` list is ``invalid_settings``; ``obstacles`` beside ``scenarios`` is
    validated, then ignored: the layouts are the scenarios' (1.3, section 4.2)."""
    h.require("scenarios")
    layout = {"width": 5, "height": 4, "start": [0, 0], "obstacles": [[2, 2]]}
    h.rpc.error("create", {"client": h.client, "settings": h.base_settings(scenarios=[])}, "invalid_settings",
                "an empty scenarios list")
    h.rpc.error("create", {"client": h.client, "settings": h.base_settings(scenarios=[layout], obstacles=-1)},
                "invalid_settings", "scenarios with obstacles -1")
    info = h.create(**h.base_settings(num_envs=2, scenarios=[layout], obstacles=6))
    reply = h.reset(info)
    for j, raw in enumerate(reply["info"]["scenario"]):
        expect(Scenario.from_map(raw) == Scenario.from_map(layout),
               f"env {j} with scenarios and obstacles 6 got the layout {raw}, not the scenario {layout}")
    return "scenarios [] and obstacles -1 refused with invalid_settings; obstacles 6 beside one scenario ignored"
