"""Evaluation of coverage agents: metrics, the batched evaluation loop, the paper's tables, pictures.

Modules (one job each):

- :mod:`evaluation.metrics`: success, coverage, redundancy, lower bound; per episode and per agent.
- :mod:`evaluation.runner`: one episode per scenario, many at a time, in one session.
- the agents it evaluates (trained policies, the random baseline, the classical planners) are
  the :mod:`agents` package's (:mod:`agents.batch`); the lower bound on steps is :mod:`rules.bounds`.
- :mod:`evaluation.episodes`, :mod:`evaluation.replay`, :mod:`evaluation.report`: trajectory files,
  an independent replay of the rules, the results table and CSV.
- :mod:`evaluation.render`, :mod:`evaluation.plot`, :mod:`evaluation.watch`: episode pictures,
  training curves and the live terminal view.
- in-process sessions for fast bulk checks: :mod:`sim_server.in_process`.
- :mod:`evaluation.cli`: ``covrl eval``, ``covrl render``, ``covrl plot``, ``covrl watch``.
"""

from evaluation.episodes import Episode, read_trajectories, write_trajectories
from evaluation.metrics import EpisodeMetrics, Summary, episode_metrics, summarize
from evaluation.replay import Replay, replay, replay_episode
from evaluation.runner import Evaluation, evaluate, run_episodes

__all__ = [
    "Episode", "read_trajectories", "write_trajectories",
    "EpisodeMetrics", "Summary", "episode_metrics", "summarize",
    "Replay", "replay", "replay_episode",
    "Evaluation", "evaluate", "run_episodes",
]  # fmt: skip
