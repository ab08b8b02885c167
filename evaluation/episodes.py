"""One finished episode of an evaluation, and the trajectory file (one JSON line per episode).

A trajectory line is::

    {"scenario": k, "agent": "rollout", "positions": [[x, y], ...], "actions": [a, ...],
     "collided": false, "success": true, "steps": n, "return": r, "truncated": false,
     "covered_start": 1, "covered": 81, "coverable": 81,
     "initial_coverage": "start", "max_steps": 500}

``scenario`` is the line number (from 0) of the layout in the scenario file, ``positions[0]``
is the start and there is one position per step after it (``len(positions) == steps + 1``);
``actions[t]`` led from ``positions[t]`` to ``positions[t + 1]``. Only the keys up to
``return`` are required when reading.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any, Iterable

from covrl.rules.files import read_json_lines, write_atomic


@dataclass
class Episode:
    """One episode as the simulator reported it.

    :param scenario: index of the layout in the scenario list.
    :param positions: the robot's cells ``(x, y)``, the start first, then one per step.
    :param actions: the actions taken, one per step.
    :param collided: the episode ended on a collision.
    :param success: every coverable cell was covered (the simulator's ``final.info.success``).
    :param steps: episode length (``final.info.length``).
    :param ret: the episode's return (sum of rewards).
    :param truncated: the episode hit the step cap.
    :param covered_start: covered free cells at the start.
    :param covered: covered free cells at the end.
    :param coverable: coverable free cells of the layout.
    :param agent: the agent's row label.
    :param initial_coverage: the session's ``initial_coverage`` rule (``"start"`` or ``"window"``).
    :param max_steps: the session's episode cap.
    """

    scenario: int
    positions: list[tuple[int, int]] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    collided: bool = False
    success: bool = False
    steps: int = 0
    ret: float = 0.0
    truncated: bool = False
    covered_start: int | None = None
    covered: int | None = None
    coverable: int | None = None
    agent: str = ""
    initial_coverage: str = "start"
    max_steps: int = 500

    def to_json(self) -> dict[str, Any]:
        """The trajectory line of the episode (plain JSON types)."""
        return {
            "scenario": self.scenario,
            "agent": self.agent,
            "positions": [[int(x), int(y)] for x, y in self.positions],
            "actions": [int(a) for a in self.actions],
            "collided": bool(self.collided),
            "success": bool(self.success),
            "steps": int(self.steps),
            "return": round(float(self.ret), 6),
            "truncated": bool(self.truncated),
            "covered_start": self.covered_start,
            "covered": self.covered,
            "coverable": self.coverable,
            "initial_coverage": self.initial_coverage,
            "max_steps": self.max_steps,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "Episode":
        """Parse a trajectory line.

        :raises ValueError: when a required key is missing or the positions do not match the steps.
        """
        missing = [key for key in ("scenario", "positions", "actions", "collided", "success", "steps", "return") if key not in data]
        if missing:
            raise ValueError(f"trajectory line is missing {', '.join(missing)}")
        episode = cls(
            scenario=int(data["scenario"]),
            positions=[(int(p[0]), int(p[1])) for p in data["positions"]],
            actions=[int(a) for a in data["actions"]],
            collided=bool(data["collided"]),
            success=bool(data["success"]),
            steps=int(data["steps"]),
            ret=float(data["return"]),
            truncated=bool(data.get("truncated", False)),
            covered_start=data.get("covered_start"),
            covered=data.get("covered"),
            coverable=data.get("coverable"),
            agent=str(data.get("agent", "")),
            initial_coverage=str(data.get("initial_coverage", "start")),
            max_steps=int(data.get("max_steps", 500)),
        )
        if len(episode.actions) != episode.steps or len(episode.positions) != episode.steps + 1:
            raise ValueError(
                f"trajectory has {episode.steps} steps but {len(episode.actions)} actions and "
                f"{len(episode.positions)} positions (expected steps and steps + 1)"
            )
        return episode


def write_trajectories(path: str | os.PathLike, episodes: Iterable[Episode]) -> None:
    """Write one JSON line per episode, atomically."""
    write_atomic(path, "".join(json.dumps(e.to_json(), separators=(",", ":")) + "\n" for e in episodes))


def read_trajectories(path: str | os.PathLike) -> list[Episode]:
    """Read a trajectory file written by :func:`write_trajectories` (blank lines are skipped).

    :raises ValueError: naming the file and line of the first bad episode.
    """
    episodes = read_json_lines(path, Episode.from_json, (ValueError, TypeError, KeyError, IndexError))
    if not episodes:
        raise ValueError(f"{path} holds no episode; write one with covrl eval --trajectories {path}")
    return episodes
