"""Replay recorded actions on a layout with the rules of PROTOCOL.md 7, independently of the simulator.

Only the layout helpers (coverability) and the reward presets are shared with the simulator;
moves, collisions, sensing coverage and episode ends are recomputed here from the rules, so a
replay that agrees with a recorded trajectory checks the simulator as well as the recording.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from covrl.evaluation.episodes import Episode
from covrl.rules.grid import MOVES
from covrl.rules.reward import REWARDS
from covrl.rules.scenarios import Scenario, coverable_mask


@dataclass
class Replay:
    """What happened, step by step, when the actions were replayed.

    :param positions: the robot's cells, the start first, then one per step.
    :param covered: covered free cells after reset and after each step, ``(steps + 1, height, width)`` bool.
    :param rewards: the reward of each step.
    :param collided: the last step hit an obstacle.
    :param success: the episode ended with every coverable cell covered.
    :param truncated: the episode reached the step cap without terminating.
    :param coverable: coverable free cells of the layout.
    :param initial_coverage: the coverage rule at reset that was replayed.
    :param max_steps: the episode cap that was replayed.
    """

    positions: list[tuple[int, int]] = field(default_factory=list)
    covered: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 0), dtype=bool))
    rewards: list[float] = field(default_factory=list)
    collided: bool = False
    success: bool = False
    truncated: bool = False
    coverable: int = 0
    initial_coverage: str = "start"
    max_steps: int = 500

    @property
    def steps(self) -> int:
        """Steps replayed."""
        return len(self.rewards)

    def episode(self, scenario: int, actions: Sequence[int], agent: str = "") -> Episode:
        """The replay as an :class:`~covrl.evaluation.episodes.Episode` of ``scenario`` (its index) with ``actions``."""
        return Episode(
            scenario=scenario,
            positions=list(self.positions),
            actions=[int(a) for a in actions],
            collided=self.collided,
            success=self.success,
            steps=self.steps,
            ret=float(np.sum(np.asarray(self.rewards, dtype=np.float32), dtype=np.float32)),
            truncated=self.truncated,
            covered_start=int(self.covered[0].sum()),
            covered=int(self.covered[-1].sum()),
            coverable=self.coverable,
            agent=agent,
            initial_coverage=self.initial_coverage,
            max_steps=self.max_steps,
        )


def replay(
    scenario: Scenario,
    actions: Sequence[int],
    initial_coverage: str = "start",
    max_steps: int = 500,
    reward: str = "paper",
) -> Replay:
    """Replay ``actions`` from the start of ``scenario``.

    :param scenario: the layout.
    :param actions: actions 0 east, 1 west, 2 north, 3 south.
    :param initial_coverage: ``"start"`` or ``"window"``, as in the session settings.
    :param max_steps: the episode cap.
    :param reward: reward preset name.
    :raises ValueError: when an action is not in 0..3, or actions remain after the episode ended.
    """
    width, height = scenario.width, scenario.height
    obstacles = scenario.obstacle_grid()
    coverable = coverable_mask(obstacles, scenario.start)
    reward_fn = REWARDS[reward]
    x, y = scenario.start
    covered = np.zeros((height, width), dtype=bool)
    if initial_coverage == "window":
        _cover(covered, obstacles, x, y)
    else:
        covered[y, x] = True
    result = Replay(
        positions=[(x, y)], coverable=int(coverable.sum()), initial_coverage=initial_coverage, max_steps=max_steps
    )
    frames = [covered.copy()]
    done = False  # even a layout covered at reset takes one step to end (PROTOCOL.md 7)
    for t, action in enumerate(actions):
        if done:
            raise ValueError(f"{len(actions)} actions, but the episode ended after {t} steps")
        if not 0 <= int(action) < len(MOVES):
            raise ValueError(f"action {action} at step {t} is not in 0..{len(MOVES) - 1}")
        dx, dy = MOVES[int(action)]
        nx, ny = x + dx, y + dy
        inside = 0 <= nx < width and 0 <= ny < height
        collided = inside and bool(obstacles[ny, nx])
        gained = 0
        if not collided:
            if inside:
                x, y = nx, ny
            before = int(covered.sum())
            _cover(covered, obstacles, x, y)
            gained = int(covered.sum()) - before
        completed = not collided and int(covered.sum()) == result.coverable
        step_reward = reward_fn(np.array([gained]), np.array([collided]), np.array([completed]))
        result.rewards.append(float(step_reward[0]))
        result.positions.append((x, y))
        frames.append(covered.copy())
        result.collided, result.success = collided, completed
        result.truncated = not (collided or completed) and t + 1 >= max_steps
        done = collided or completed or result.truncated
    result.covered = np.stack(frames)
    return result


def replay_episode(episode: Episode, scenario: Scenario) -> Replay:
    """Replay a recorded episode's actions on its scenario, with the episode's coverage rule and cap."""
    return replay(scenario, episode.actions, episode.initial_coverage, episode.max_steps)


def _cover(covered: np.ndarray, obstacles: np.ndarray, x: int, y: int) -> None:
    """Cover the free cells of the 3x3 window of ``(x, y)``."""
    window = slice(max(0, y - 1), y + 2), slice(max(0, x - 1), x + 2)
    covered[window] |= ~obstacles[window]
