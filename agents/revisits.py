"""A move choice for trained policies that does not go round in circles: avoid revisiting states.

A policy that takes its most likely move is a fixed map from observations to moves, so once its
robot comes back to a state it has been in, with nothing new covered on the way, it makes the
same moves again and loops until the step cap (covrl's PPO policies on the paper's observation:
25-41% success on five obstacles that way). Sampling the moves breaks the loops, but at a cost in
steps and, where a pocket is left, in success. :class:`RevisitAvoidance` breaks them directly,
from the robot's own memory (:class:`~covrl.agents.memory.RobotMemory`, kept agent-side from the
paper's observation):

- the robot's *state* is its cell and its covered count; every state is counted each time the
  robot is in it (one table per episode);
- of the moves the rays do not show blocked, take the one whose resulting state (by the memory's
  reckoning, :meth:`~covrl.agents.memory.RobotMemory.move_outcomes`) the robot has been in the
  fewest times; among those, the policy's most likely one (then the lowest action number).

A move that covers something always leads to a new state, so the rule changes the policy's
choice only where its most likely move leads back to where the robot has been with nothing new
covered. The choice is deterministic, and a policy never collides with an obstacle its rays show.
It is a rule on top of the trained policy, not part of it: results with it are reported as such
(``covrl eval --avoid-revisits``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from covrl.agents.memory import RobotMemory


class RevisitAvoidance:
    """Visit counts of ``num_envs`` robots' states, and the move choice that avoids revisiting them.

    :param num_envs: robots (environments).
    """

    def __init__(self, num_envs: int) -> None:
        self._visits: list[dict[tuple[int, int, int], int]] = [{} for _ in range(int(num_envs))]

    def reset(self, index: Sequence[int] | np.ndarray) -> None:
        """New episodes in environments ``index``: forget their robots' visits."""
        for i in np.asarray(index, dtype=np.int64).reshape(-1):
            self._visits[i].clear()

    def choose(self, memory: RobotMemory, scores: np.ndarray) -> np.ndarray:
        """Count every robot's current state as visited, then choose its move.

        :param memory: the robots' memories, up to date with the last step.
        :param scores: ``(num_envs, 4)`` the policy's preference for each move, higher first
            (its logits or probabilities).
        :return: ``(num_envs,)`` the chosen moves.
        """
        scores = np.asarray(scores, dtype=np.float64)
        if scores.shape != (len(self._visits), 4):
            raise ValueError(f"expected scores of shape ({len(self._visits)}, 4), one per move, got {scores.shape}")
        landing, after = memory.move_outcomes()
        allowed = memory.action_mask()
        cells, after, counts = landing.tolist(), after.tolist(), memory.covered_count().tolist()
        positions = memory.position.tolist()
        chosen = np.zeros(len(self._visits), dtype=np.int64)
        for i, visits in enumerate(self._visits):
            here = (*positions[i], counts[i])
            visits[here] = visits.get(here, 0) + 1
            moves = np.flatnonzero(allowed[i]) if allowed[i].any() else range(4)
            chosen[i] = min((visits.get((*cells[i][a], after[i][a]), 0), -scores[i, a], a) for a in moves)[2]
        return chosen
