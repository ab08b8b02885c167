"""Which cells the failed episodes of an evaluation left uncovered, and how hard they are to see.

Reads trajectory files written by ``covrl eval --trajectories`` (one per evaluation seed, say),
replays every episode that did not succeed on its layout (:mod:`covrl.evaluation.replay`, the
rules of PROTOCOL.md 7) and lists the coverable cells it never covered. For each such cell it
counts its *viewpoints*: the reachable free cells whose 3 x 3 sensing window holds it, the only
places from which the robot can cover it. A cell in a corner walled off by an obstacle has one
or two; an open interior cell has nine. The same count over every coverable cell of the failed
episodes' layouts is printed beside it, so a policy that misses the cells with few viewpoints more often
than their share shows in one line::

    covrl eval --model M --scenarios scenarios/obstacles5-100.jsonl --seed 0 --trajectories t0.jsonl
    python -m experiments.missed_cells --scenarios scenarios/obstacles5-100.jsonl t0.jsonl t1.jsonl

Prints one line per failed episode (file, layout, steps, how it ended, the cells left with their
viewpoints), what ended them, the layouts that failed in every file, how many cells the failures
left, and the table of viewpoints.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from covrl.evaluation.episodes import Episode, read_trajectories
from covrl.evaluation.replay import replay_episode
from covrl.rules.scenarios import Scenario, coverable_mask, reachable_mask, read_scenarios


@dataclass(frozen=True)
class Missed:
    """One failed episode and the coverable cells it left uncovered.

    :param source: the trajectory file it came from.
    :param scenario: the layout's index in the scenario file.
    :param steps: the episode's length.
    :param ended: ``"collision"``, ``"cap"`` or ``"other"`` (neither: the file was cut short).
    :param cells: the uncovered coverable cells ``(x, y)``.
    :param viewpoints: for each cell, the reachable cells whose sensing window holds it.
    """

    source: str
    scenario: int
    steps: int
    ended: str
    cells: tuple[tuple[int, int], ...]
    viewpoints: tuple[int, ...]


def viewpoint_counts(scenario: Scenario) -> np.ndarray:
    """For every cell, how many reachable free cells have it in their 3 x 3 sensing window."""
    obstacles = scenario.obstacle_grid()
    reachable = reachable_mask(obstacles, scenario.start).astype(np.int32)
    padded = np.pad(reachable, 1)
    height, width = reachable.shape
    return sum(padded[1 + dy : 1 + dy + height, 1 + dx : 1 + dx + width] for dy in (-1, 0, 1) for dx in (-1, 0, 1))


def missed_cells(episode: Episode, scenario: Scenario, source: str = "") -> Missed:
    """Replay ``episode`` on ``scenario`` and name the coverable cells it never covered.

    :raises ValueError: when the replay disagrees with the recording on success (the file does
        not belong to this scenario file, or the rules changed since it was written).
    """
    played = replay_episode(episode, scenario)
    if played.success != episode.success:
        raise ValueError(
            f"{source or 'trajectory'}: layout {episode.scenario} replays as "
            f"{'a success' if played.success else 'a failure'} but was recorded as "
            f"{'a success' if episode.success else 'a failure'}; is it from this scenario file?"
        )
    left = coverable_mask(scenario.obstacle_grid(), scenario.start) & ~played.covered[-1]
    ys, xs = np.nonzero(left)
    views = viewpoint_counts(scenario)
    ended = "collision" if played.collided else "cap" if played.truncated else "other"
    return Missed(
        source=source,
        scenario=episode.scenario,
        steps=played.steps,
        ended=ended,
        cells=tuple((int(x), int(y)) for x, y in zip(xs, ys)),
        viewpoints=tuple(int(views[y, x]) for x, y in zip(xs, ys)),
    )


def failures(paths: list[Path], scenarios: list[Scenario]) -> tuple[list[Missed], int]:
    """Every failed episode of the trajectory files, and how many episodes they hold in all.

    :raises ValueError: when an episode names a layout the scenario file does not have.
    """
    found, episodes = [], 0
    for path in paths:
        for episode in read_trajectories(path):
            episodes += 1
            if not 0 <= episode.scenario < len(scenarios):
                raise ValueError(f"{path}: layout {episode.scenario} is not in the scenario file ({len(scenarios)} layouts)")
            if not episode.success:
                found.append(missed_cells(episode, scenarios[episode.scenario], str(path)))
    return found, episodes


def viewpoint_table(found: list[Missed], scenarios: list[Scenario]) -> list[str]:
    """Markdown table, by viewpoints: the share of the missed cells, and of all coverable cells of the
    failed episodes' layouts (each layout counted once per failed episode)."""
    missed = Counter(v for m in found for v in m.viewpoints)
    every: Counter[int] = Counter()
    for index, failed in Counter(m.scenario for m in found).items():  # a layout weighs once per failed episode
        scenario = scenarios[index]
        views = viewpoint_counts(scenario)[coverable_mask(scenario.obstacle_grid(), scenario.start)]
        every.update({int(v): n * failed for v, n in Counter(views.tolist()).items()})
    total_missed, total_every = sum(missed.values()), sum(every.values())
    lines = ["| viewpoints | missed cells | share | coverable cells of the failed episodes' layouts | share |", "|---|---|---|---|---|"]
    for views in sorted(set(missed) | set(every)):
        lines.append(
            f"| {views} | {missed[views]} | {100 * missed[views] / max(total_missed, 1):.1f}% "
            f"| {every[views]} | {100 * every[views] / max(total_every, 1):.1f}% |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    """Print the failed episodes of the trajectory files, the layouts failed in all, and the viewpoint table."""
    parser = argparse.ArgumentParser(prog="python -m experiments.missed_cells", description=__doc__.split("\n\n")[0])
    parser.add_argument("trajectories", nargs="+", type=Path, help="files written by covrl eval --trajectories")
    parser.add_argument("--scenarios", required=True, type=Path, help="the scenario file the evaluation played")
    args = parser.parse_args(argv)
    try:
        scenarios = read_scenarios(args.scenarios)
        found, episodes = failures(args.trajectories, scenarios)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(found)} failed episodes of {episodes} in {len(args.trajectories)} file(s)")
    ended = Counter(m.ended for m in found)
    print("ended by: " + (", ".join(f"{how} {ended[how]}" for how in ("cap", "collision", "other") if ended[how]) or "none"))
    for m in found:
        cells = ", ".join(f"({x}, {y}): {v}" for (x, y), v in zip(m.cells, m.viewpoints))
        print(f"{m.source} layout {m.scenario}: {m.steps} steps, ended by {m.ended}; left {len(m.cells)}: {cells}")
    per_file = [{m.scenario for m in found if m.source == str(p)} for p in args.trajectories]
    always = sorted(set.intersection(*per_file))  # argparse gives at least one file
    print(f"layouts failed in every file: {', '.join(map(str, always)) or 'none'}")
    left = Counter(len(m.cells) for m in found)
    print("cells left by the failed episodes: " + (", ".join(f"{n} in {left[n]}" for n in sorted(left)) or "none"))
    print()
    print("\n".join(viewpoint_table(found, scenarios)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
