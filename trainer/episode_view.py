"""Pictures of a running episode for ``render()``: an RGB array or a text grid.

The environment knows the layout of its episode (the ``scenario`` of its reset) and the moves
it sent; the coverage is recomputed from them with the rules of PROTOCOL.md 7
(:mod:`covrl.evaluation.replay`) and drawn like covrl's GIFs (:func:`covrl.evaluation.render.draw_frame`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from covrl.evaluation.render import draw_frame
from covrl.evaluation.replay import Replay, replay
from covrl.rules.scenarios import Scenario

RENDER_MODES = ("rgb_array", "ansi")
# Text cells, north row first: robot, start, obstacle, covered free cell, uncovered free cell.
ANSI_CELLS = {"robot": "R", "start": "S", "obstacle": "#", "covered": "+", "free": "."}


@dataclass
class EpisodeView:
    """
    The layout and the moves of one episode, drawn on demand.

    :param scenario: the episode's layout as the simulator sent it
        (``{"width", "height", "start", "obstacles"}``).
    :param initial_coverage: ``"start"`` or ``"window"``, as in the session settings.
    :param max_steps: the episode cap of the session.
    :param cell: pixels per cell of the RGB frames.
    """

    scenario: dict[str, Any]
    initial_coverage: str = "start"
    max_steps: int = 500
    cell: int = 32
    actions: list[int] = field(default_factory=list)

    def record(self, action: int) -> None:
        """Remember one move sent to the simulator."""
        self.actions.append(int(action))

    def replayed(self) -> tuple[Scenario, Replay]:
        """The layout and the episode so far, replayed with the protocol's rules."""
        layout = Scenario.from_dict(self.scenario)
        # Only the path and the coverage are drawn: the paper reward preset is as good as any.
        return layout, replay(layout, self.actions, self.initial_coverage, self.max_steps, "paper")

    def rgb(self) -> np.ndarray:
        """
        :return: the current state as an ``(H, W, 3)`` uint8 image: grid north up, obstacles,
            covered cells, the path, the start (green ring), the robot (red disc), a caption line.
        """
        layout, played = self.replayed()
        return np.asarray(draw_frame(layout, played, played.steps, self.cell), dtype=np.uint8)

    def ansi(self) -> str:
        """
        :return: the current state as text, north row first: ``R`` robot, ``S`` start, ``#``
            obstacle, ``+`` covered free cell, ``.`` uncovered free cell, then a line
            ``step T | covered C/K``.
        """
        layout, played = self.replayed()
        obstacles = layout.obstacle_grid()
        covered = played.covered[-1]
        robot, start = played.positions[-1], played.positions[0]
        rows = []
        for y in reversed(range(layout.height)):
            row = []
            for x in range(layout.width):
                kind = (
                    "robot" if (x, y) == robot
                    else "start" if (x, y) == start
                    else "obstacle" if obstacles[y, x]
                    else "covered" if covered[y, x]
                    else "free"
                )  # fmt: skip
                row.append(ANSI_CELLS[kind])
            rows.append("".join(row))
        rows.append(f"step {played.steps} | covered {int(covered.sum())}/{played.coverable}")
        return "\n".join(rows) + "\n"
