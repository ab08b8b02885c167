"""The episode cap: how many steps an episode may last before it is truncated.

The paper caps its 9 x 9 episodes at 500 steps, about 6.2 steps per cell. covrl's clients
(``covrl train``, ``covrl imitate``, ``covrl eval``, the Gymnasium and VecEnv faces) keep that ratio
on every grid unless told otherwise, rounded up, and send it as the session's ``max_steps``:

    episode_cap(width, height) = ceil(500 * width * height / 81)

which is 500 on the paper's 9 x 9 grid (nothing changes there), 1,581 on 16 x 16 and 6,321 on
32 x 32. A fixed 500 would cut a 32 x 32 episode off before a good planner can finish (the
``rollout`` planner needs about 440 steps with 12% obstacles) and so would count slowness as failure.
The protocol's own default (a ``create`` without ``max_steps``) stays 500 on every grid: a client
that wants the rule sends it.
"""

from __future__ import annotations

#: The paper's cap and the cells of its grid.
PAPER_MAX_STEPS = 500
PAPER_CELLS = 9 * 9


def episode_cap(width: int, height: int) -> int:
    """The default ``max_steps`` of a ``width`` x ``height`` grid: the paper's 500 steps per 81 cells, rounded up.

    :raises ValueError: when a side is not a positive integer.
    """
    if width < 1 or height < 1:
        raise ValueError(f"a grid needs positive sides, got {width} x {height}")
    return -(-PAPER_MAX_STEPS * width * height // PAPER_CELLS)
