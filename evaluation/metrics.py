"""Evaluation metrics of coverage episodes, per episode and per agent.

Definitions (the paper names its columns but does not define them; these are ours):

- **success**: the episode covered every coverable free cell, without a collision, within the
  step cap (the simulator's ``final.info.success``).
- **coverage rate**: covered free cells / coverable free cells at the end of the episode, in %.
  Coverable cells are the free cells whose 3x3 window holds a cell reachable from the start
  (PROTOCOL.md 7); in the completable scenario sets that is every free cell.
- **redundancy rate**: moves that end on an already visited cell (including moves off the grid
  and collisions, which leave the robot in place) divided by the number of distinct cells
  visited (the start included), in %. A path that never steps on a cell twice scores 0.
- **paper redundancy**: the paper's own reading, ``(steps - free cells) / free cells`` in %
  (its Exp 2 column equals ``(mean steps - 76) / 76``); labelled as such, never mixed with ours.
- **mean steps**: over all episodes; failures count with their length (a collision ends early,
  a truncation counts the cap).
- **best episode**: the fewest steps among successful episodes.
- **lower bound**: the fewest moves that can cover every coverable cell
  (:func:`covrl.rules.bounds.lower_bound`, which says how it is reckoned).
- **steps / lower bound**: per successful episode, its steps divided by its bound; the mean.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from covrl.evaluation.episodes import Episode
from covrl.rules.bounds import lower_bound
from covrl.rules.scenarios import Scenario, coverable_mask


def revisits(positions: Sequence[Sequence[int]]) -> tuple[int, int]:
    """Count the moves of a path that end on an already visited cell.

    :param positions: cells ``(x, y)``, the start first, then one per step.
    :return: ``(moves ending on a visited cell, distinct cells visited)``.
    """
    visited = {tuple(positions[0])}
    again = 0
    for cell in positions[1:]:
        cell = tuple(cell)
        if cell in visited:
            again += 1
        visited.add(cell)
    return again, len(visited)


def redundancy_rate(positions: Sequence[Sequence[int]]) -> float:
    """Moves ending on an already visited cell per distinct visited cell, in %."""
    again, distinct = revisits(positions)
    return 100.0 * again / distinct


def paper_redundancy(steps: int, free_cells: int) -> float:
    """The paper's reading of redundancy: ``(steps - free cells) / free cells``, in % (may be negative)."""
    return 100.0 * (steps - free_cells) / free_cells


@dataclass(frozen=True)
class EpisodeMetrics:
    """The metrics of one episode.

    :param scenario: index of the layout.
    :param success: every coverable cell covered, no collision, within the cap.
    :param collided: the episode ended on a collision.
    :param steps: episode length.
    :param coverage: coverage rate, %.
    :param redundancy: redundancy rate, %.
    :param paper_redundancy: the paper's ``(steps - free) / free``, %.
    :param lower_bound: the episode's lower bound on moves.
    :param free_cells: free cells of the layout.
    """

    scenario: int
    success: bool
    collided: bool
    steps: int
    coverage: float
    redundancy: float
    paper_redundancy: float
    lower_bound: int
    free_cells: int


def episode_metrics(episode: Episode, scenario: Scenario) -> EpisodeMetrics:
    """Compute the metrics of ``episode`` played on ``scenario``.

    Coverage uses the episode's ``covered`` and ``coverable`` (as the simulator reported them);
    the lower bound uses the episode's ``initial_coverage`` rule.

    :raises ValueError: when the episode carries no covered/coverable counts.
    """
    if episode.covered is None or episode.coverable is None:
        raise ValueError(
            f"episode of scenario {episode.scenario} has no covered/coverable counts; replay it with evaluation.replay first"
        )
    free = scenario.width * scenario.height - len(scenario.obstacles)
    return EpisodeMetrics(
        scenario=episode.scenario,
        success=bool(episode.success and not episode.collided),
        collided=episode.collided,
        steps=episode.steps,
        coverage=100.0 * episode.covered / episode.coverable,
        redundancy=redundancy_rate(episode.positions),
        paper_redundancy=paper_redundancy(episode.steps, free),
        lower_bound=lower_bound(scenario, episode.initial_coverage),
        free_cells=free,
    )


@dataclass(frozen=True)
class Summary:
    """An agent's row of the results table.

    :param agent: the row label.
    :param episodes: episodes evaluated.
    :param success: successful episodes, %.
    :param mean_steps: mean length over all episodes.
    :param coverage: mean coverage rate, %.
    :param redundancy: mean redundancy rate, %.
    :param best: fewest steps of a successful episode (None without a success).
    :param mean_lower_bound: mean lower bound over all episodes.
    :param steps_over_bound: mean of steps / lower bound over successful episodes (None without a success).
    :param paper_redundancy: mean of the paper's ``(steps - free) / free``, %.
    :param collisions: episodes that ended on a collision.
    """

    agent: str
    episodes: int
    success: float
    mean_steps: float
    coverage: float
    redundancy: float
    best: int | None
    mean_lower_bound: float
    steps_over_bound: float | None
    paper_redundancy: float
    collisions: int


def summarize(agent: str, metrics: Sequence[EpisodeMetrics]) -> Summary:
    """Aggregate per-episode metrics into one table row.

    :raises ValueError: when ``metrics`` is empty.
    """
    if not metrics:
        raise ValueError(f"no episodes to summarize for {agent}")
    successes = [m for m in metrics if m.success]
    ratios = [m.steps / m.lower_bound for m in successes if m.lower_bound > 0]
    return Summary(
        agent=agent,
        episodes=len(metrics),
        success=100.0 * len(successes) / len(metrics),
        mean_steps=float(np.mean([m.steps for m in metrics])),
        coverage=float(np.mean([m.coverage for m in metrics])),
        redundancy=float(np.mean([m.redundancy for m in metrics])),
        best=min((m.steps for m in successes), default=None),
        mean_lower_bound=float(np.mean([m.lower_bound for m in metrics])),
        steps_over_bound=float(np.mean(ratios)) if ratios else None,
        paper_redundancy=float(np.mean([m.paper_redundancy for m in metrics])),
        collisions=sum(m.collided for m in metrics),
    )
