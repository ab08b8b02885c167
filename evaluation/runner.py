"""Run one episode per scenario with an agent, many scenarios at a time, in one session.

The session is created with the scenario list and ``autoreset`` (PROTOCOL.md 4.2 and 7):
environment i plays scenario i first, and every later reset of any environment takes the next
scenario of the list. The loop follows the ``reset`` blocks of the step replies to know which
scenario each environment is playing (and checks each dealt layout against the list), records
positions and actions per environment, and stops once every scenario has exactly one finished
episode. Environments dealt a scenario a second time (the list wraps around) keep stepping
but their episodes are ignored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from covrl.agents.batch import Agent
from covrl.evaluation.episodes import Episode
from covrl.protocol.errors import ProtocolError
from covrl.rules.episode import episode_cap
from covrl.rules.scenarios import Scenario


class SessionLike(Protocol):
    """What the loop needs from a session: :class:`covrl.protocol.client.RemoteSession` or :class:`~covrl.sim_server.in_process.InProcessSession`."""

    num_envs: int
    settings: dict[str, Any]

    def reset(self, seed: int | None = None, index: Sequence[int] | None = None) -> dict:
        """The ``reset`` reply of PROTOCOL.md 4.3."""

    def step(self, actions: np.ndarray) -> dict:
        """The ``step`` reply of PROTOCOL.md 4.4."""

    def close(self) -> None:
        """Close the session."""


def session_settings(agent: Agent, scenarios: Sequence[Scenario], num_envs: int = 64, max_steps: int | None = None) -> dict[str, Any]:
    """The ``create`` settings of an evaluation session.

    :param agent: the agent (adds the observation and reward presets it needs).
    :param scenarios: the layouts, one episode each.
    :param num_envs: environments stepped together (at most one per scenario).
    :param max_steps: episode cap (default: the grid's :func:`~covrl.rules.episode.episode_cap`, 500 on 9 x 9).
    """
    width, height = scenarios[0].width, scenarios[0].height
    return {
        "scenarios": [s.to_dict() for s in scenarios],
        "width": width,
        "height": height,
        "num_envs": max(1, min(num_envs, len(scenarios))),
        "max_steps": episode_cap(width, height) if max_steps is None else max_steps,
        "autoreset": True,
        **agent.session_settings(),
    }


@dataclass
class Evaluation:
    """One agent's evaluation: its episodes and the session settings they were played with.

    :param agent: the agent's row label.
    :param settings: the settings in force (``create``'s echo), e.g. ``initial_coverage``, ``max_steps``.
    :param episodes: one episode per scenario, in scenario order.
    """

    agent: str
    settings: dict[str, Any]
    episodes: list[Episode]


def evaluate(
    open_session: Callable[[dict[str, Any]], SessionLike],
    agent: Agent,
    scenarios: Sequence[Scenario],
    num_envs: int = 64,
    max_steps: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Evaluation:
    """Open a session for ``agent``, play every scenario once, close the session.

    A simulator bounds what one request may cost (covrl's: PROTOCOL.md 4.2, a work budget), so a
    session of many environments on a large grid may be refused with ``invalid_settings``: then
    the session is asked for again with half the environments, down to one (the episodes of the
    planners and of policies taking their most likely move do not depend on how many play at
    once; those of agents that sample their moves do, since the draws are made per batch).

    :param open_session: creates a session from settings, e.g. ``lambda s: client.create(**s)``.
    :param agent: the agent.
    :param scenarios: the layouts (all of one grid size).
    :param num_envs: the most environments stepped together.
    :param max_steps: episode cap (default: the grid's :func:`~covrl.rules.episode.episode_cap`).
    :param progress: called with the number of episodes finished, after each step that ends one.
    :return: the episodes (one per scenario, in scenario order) and the session's settings.
    """
    if not scenarios:
        raise ValueError("no scenarios to evaluate on; pass a scenario file with at least one layout")
    session = open_fitting(open_session, session_settings(agent, scenarios, num_envs, max_steps))
    try:
        episodes = run_episodes(session, agent, scenarios, progress)
    finally:
        session.close()
    return Evaluation(agent.name, dict(session.settings), episodes)


def open_fitting(open_session: Callable[[dict[str, Any]], SessionLike], settings: dict[str, Any]) -> SessionLike:
    """``open_session(settings)``, halving ``settings["num_envs"]`` while the simulator refuses the
    settings (``invalid_settings``) and more than one environment is asked for.

    :raises ProtocolError: the refusal of one environment, or any other error.
    """
    while True:
        try:
            return open_session(settings)
        except ProtocolError as exc:
            if exc.code != "invalid_settings" or settings["num_envs"] <= 1:
                raise
            settings = {**settings, "num_envs": settings["num_envs"] // 2}


class _Track:
    """The episode an environment is playing: its scenario and what happened so far."""

    def __init__(self, scenario: int | None, position: np.ndarray, covered: int) -> None:
        self.scenario = scenario  # None: a repeated scenario whose episode is ignored
        self.positions = [(int(position[0]), int(position[1]))]
        self.actions: list[int] = []
        self.covered_start = int(covered)


def run_episodes(
    session: SessionLike,
    agent: Agent,
    scenarios: Sequence[Scenario],
    progress: Callable[[int], None] | None = None,
) -> list[Episode]:
    """Play every scenario once in an open autoreset session created with ``scenarios``.

    :return: one :class:`Episode` per scenario, in scenario order.
    :raises RuntimeError: when the simulator deals a layout that is not the next of the list, or
        fails to end the episodes within the step cap.
    """
    n, total = session.num_envs, len(scenarios)
    wanted = [s.to_dict() for s in scenarios]
    agent.start(session.settings, n)
    reply = session.reset()
    info = reply["info"]
    tracks: list[_Track] = []
    for i in range(n):
        _check_dealt(wanted, i, info["scenario"][i], i)
        tracks.append(_Track(i if i < total else None, info["position"][i], info["covered"][i]))
    dealt = n
    agent.begin(np.arange(n), reply["obs"], info)
    obs = reply["obs"]
    results: list[Episode | None] = [None] * total
    finished = 0
    max_steps = int(session.settings.get("max_steps", 500))
    coverage_rule = str(session.settings.get("initial_coverage", "start"))
    budget = max_steps * (math.ceil(total / n) + 1)  # steps after which every episode must have ended
    steps = 0
    while finished < total:
        steps += 1
        if steps > budget:
            raise RuntimeError(
                f"the simulator ended only {finished} of {total} episodes in {budget} steps with max_steps={max_steps}; "
                "check that it truncates episodes at max_steps (PROTOCOL.md 7)"
            )
        actions = np.asarray(agent.act(obs, info), dtype=np.int64)
        out = session.step(actions)
        obs, info, final, reset = out["obs"], out["info"], out.get("final"), out.get("reset")
        ended = {} if final is None else {int(i): k for k, i in enumerate(final["index"])}
        for i, track in enumerate(tracks):
            if track.scenario is None:
                continue
            track.actions.append(int(actions[i]))
            # An ended episode's last position is in `final`; `info` already shows the next episode.
            position = final["info"]["position"][ended[i]] if i in ended else info["position"][i]
            track.positions.append((int(position[0]), int(position[1])))
            if i in ended:
                truncated = bool(out["truncated"][i])
                results[track.scenario] = _episode(track, final["info"], ended[i], truncated, agent.name, coverage_rule, max_steps)
                finished += 1
        if reset is not None:
            index = np.asarray(reset["index"], dtype=np.int64)
            counts = np.zeros(len(index), dtype=bool)
            for k, i in enumerate(index):
                _check_dealt(wanted, dealt, reset["scenario"][k], int(i))
                counts[k] = dealt < total
                tracks[i] = _Track(dealt if counts[k] else None, info["position"][i], info["covered"][i])
                dealt += 1
            if counts.any():
                starting = index[counts]
                agent.begin(starting, obs[starting], {key: v[starting] for key, v in info.items() if isinstance(v, np.ndarray)})
            if not counts.all():
                agent.retire(index[~counts])
        elif ended:
            raise RuntimeError("the simulator ended episodes without resetting them; evaluation needs autoreset sessions")
        if progress is not None and ended:
            progress(finished)
    return [episode for episode in results if episode is not None]


def _layout_key(scenario: dict) -> tuple:
    """A scenario map reduced to what defines the layout (obstacle order does not matter)."""
    return (
        int(scenario["width"]),
        int(scenario["height"]),
        tuple(int(v) for v in scenario["start"]),
        tuple(sorted(tuple(int(v) for v in cell) for cell in scenario.get("obstacles") or [])),
    )


def _check_dealt(wanted: list[dict], number: int, scenario: dict, env: int) -> None:
    expected = wanted[number % len(wanted)]
    if _layout_key(scenario) != _layout_key(expected):
        raise RuntimeError(
            f"environment {env} was dealt {scenario}, but the next layout of the list is scenario "
            f"{number % len(wanted)} {expected}; the simulator must deal scenarios in list order (PROTOCOL.md 7)"
        )


def _episode(
    track: _Track, info: dict[str, Any], k: int, truncated: bool, agent: str, coverage_rule: str, max_steps: int
) -> Episode:
    return Episode(
        scenario=int(track.scenario),
        positions=track.positions,
        actions=track.actions,
        collided=bool(info["collided"][k]),
        success=bool(info["success"][k]),
        steps=int(info["length"][k]),
        ret=float(info["return"][k]),
        truncated=truncated,
        covered_start=track.covered_start,
        covered=int(info["covered"][k]),
        coverable=int(info["coverable"][k]),
        agent=agent,
        initial_coverage=coverage_rule,
        max_steps=max_steps,
    )
