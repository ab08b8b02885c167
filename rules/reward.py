"""Reward presets: name -> function of one batched step's outcome.

A preset is called once per step for all environments with

- ``gained``: int array (N,), free cells newly covered by this step;
- ``collided``: bool array (N,), the move hit an obstacle;
- ``completed``: bool array (N,), this step covered the last coverable cell;

and returns the float32 rewards (N,).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]

# The paper's terms (eqs. 22-25 and the completion bonus).
STEP_PENALTY = -0.1  # r_step, every step
COVER_REWARD = 0.1  # r_c, per newly covered cell
COLLISION_PENALTY = -10.0  # r_mov on a collision
SAFE_MOVE_REWARD = 0.01  # r_mov otherwise
COMPLETION_BONUS = 10.0  # once, when the area is covered


def paper_reward(gained: np.ndarray, collided: np.ndarray, completed: np.ndarray) -> np.ndarray:
    """The paper's reward: ``r_step + r_c + r_mov`` plus the completion bonus.

    ``r_step = -0.1``; ``r_c = 0.1 * (c_t - c_{t-1})`` (zero when nothing new is covered);
    ``r_mov = -10`` on a collision, ``+0.01`` otherwise; ``+10`` on the step that completes
    the coverage.
    """
    reward = STEP_PENALTY + COVER_REWARD * gained + np.where(collided, COLLISION_PENALTY, SAFE_MOVE_REWARD)
    reward = reward + COMPLETION_BONUS * completed
    return reward.astype(np.float32)


REWARDS: dict[str, RewardFn] = {"paper": paper_reward}
