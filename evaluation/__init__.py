"""Evaluation of coverage agents: metrics, the batched evaluation loop, the paper's tables, pictures.

Modules (one job each):

- :mod:`covrl.evaluation.metrics`: success, coverage, redundancy, lower bound; per episode and per agent.
- :mod:`covrl.evaluation.runner`: one episode per scenario, many at a time, in one session.
- the agents it evaluates (trained policies, the random baseline, the classical planners) are
  the :mod:`covrl.agents` package's (:mod:`covrl.agents.batch`); the lower bound on steps is :mod:`covrl.rules.bounds`.
- :mod:`covrl.evaluation.episodes`, :mod:`covrl.evaluation.replay`, :mod:`covrl.evaluation.report`: trajectory files,
  an independent replay of the rules, the results table and CSV.
- :mod:`covrl.evaluation.render`, :mod:`covrl.evaluation.plot`, :mod:`covrl.evaluation.watch`: episode pictures,
  training curves and the live terminal view.
- in-process sessions for fast bulk checks: :mod:`covrl.sim_server.in_process`.
- :mod:`covrl.evaluation.cli`: ``covrl eval``, ``covrl render``, ``covrl plot``, ``covrl watch``.
"""

from covrl.evaluation.episodes import Episode, read_trajectories, write_trajectories
from covrl.evaluation.metrics import EpisodeMetrics, Summary, episode_metrics, summarize
from covrl.evaluation.replay import Replay, replay, replay_episode
from covrl.evaluation.runner import Evaluation, evaluate, run_episodes

__all__ = [
    "Episode", "read_trajectories", "write_trajectories",
    "EpisodeMetrics", "Summary", "episode_metrics", "summarize",
    "Replay", "replay", "replay_episode",
    "Evaluation", "evaluate", "run_episodes",
]  # fmt: skip
