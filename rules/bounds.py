"""The lower bound on the moves of a coverage episode.

Once the robot's own window is covered (after any step), a move uncovers at
most the 3 cells that enter the window, so an episode needs at least
``1 + ceil(max(0, remaining - first) / 3)`` moves, where ``remaining = coverable - covered at
start`` and ``first`` is the most the first step can uncover (the best of the start's own window
and its free neighbours' windows, from the layout). When the start's window is covered at reset
(``initial_coverage="window"``) ``first <= 3`` and this is at least ``ceil(remaining / 3)``;
with the paper's rule (only the start cell covered) the first step can uncover up to 8 cells,
which ``ceil(remaining / 3)`` would miss (it says 27 on the open 9 x 9 grid, where search finds
25-26; this bound says 25 from an inner start). It is at least 1: an episode ends on a step.
"""

from __future__ import annotations

import math

import numpy as np

from covrl.rules.grid import MOVES
from covrl.rules.scenarios import Scenario, coverable_mask


def lower_bound(scenario: Scenario, initial_coverage: str = "start") -> int:
    """Fewest moves that can cover every coverable cell of ``scenario`` (see the module docstring).

    :param scenario: the layout.
    :param initial_coverage: ``"start"`` (the paper: only the start cell covered at reset) or ``"window"``.
    :return: the bound; 1 when nothing is left to cover at the start (an episode ends on a step).
    """
    obstacles = scenario.obstacle_grid()
    coverable = coverable_mask(obstacles, scenario.start)
    x, y = scenario.start
    covered = np.zeros_like(coverable)
    if initial_coverage == "window":
        covered[_window(x, y)] = True
        covered &= ~obstacles
    else:
        covered[y, x] = True
    remaining = int((coverable & ~covered).sum())
    if remaining == 0:
        return 1
    # The first step lands on the start (a move off the grid) or on a free neighbour.
    landings = [(x, y)] + [
        (x + dx, y + dy)
        for dx, dy in MOVES
        if 0 <= x + dx < scenario.width and 0 <= y + dy < scenario.height and not obstacles[y + dy, x + dx]
    ]
    first = max(int((coverable & ~covered)[_window(*cell)].sum()) for cell in landings)
    return fewest_moves(remaining, first)


def fewest_moves(remaining: int, first: int = 8) -> int:
    """The bound of the module docstring from its two numbers: ``1 + ceil(max(0, remaining - first) / 3)``.

    :param remaining: coverable cells not covered at the start.
    :param first: the most the first step can uncover (8 with the paper's rule, whatever the layout).
    """
    return 1 + math.ceil(max(0, remaining - first) / 3)


def _window(x: int, y: int) -> tuple[slice, slice]:
    """Index of the 3x3 window of cell ``(x, y)`` in a ``[y, x]`` grid (clipped at the edges)."""
    return slice(max(0, y - 1), y + 2), slice(max(0, x - 1), x + 2)
