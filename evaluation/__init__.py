"""Evaluation of coverage agents: metrics, the batched evaluation loop, baselines and planners, pictures.

Modules (one job each):

- :mod:`evaluation.metrics`: success, coverage, redundancy, lower bound; per episode and per agent.
- :mod:`evaluation.runner`: one episode per scenario, many at a time, in one session.
- :mod:`evaluation.agents`: trained policies, the random baseline and the classical planners.
- :mod:`evaluation.planner`, :mod:`evaluation.robot_map`, :mod:`evaluation.bitgrid`: the planners,
  the robot's own map, and bit-mask cell sets.
- :mod:`evaluation.episodes`, :mod:`evaluation.replay`, :mod:`evaluation.report`: trajectory files,
  an independent replay of the rules, the results table and CSV.
- :mod:`evaluation.render`, :mod:`evaluation.plot`, :mod:`evaluation.watch`: episode pictures,
  training curves and the live terminal view.
- in-process sessions for fast bulk checks: :mod:`sim_server.in_process`.
- :mod:`evaluation.cli`: ``covrl eval``, ``covrl render``, ``covrl plot``, ``covrl watch``.
"""

from evaluation.agents import AGENTS, Agent, PlannerAgent, PolicyAgent, RandomAgent, make_agent
from evaluation.episodes import Episode, read_trajectories, write_trajectories
from evaluation.metrics import EpisodeMetrics, Summary, episode_metrics, summarize
from evaluation.replay import Replay, replay, replay_episode
from evaluation.runner import Evaluation, evaluate, run_episodes

__all__ = [
    "AGENTS", "Agent", "PlannerAgent", "PolicyAgent", "RandomAgent", "make_agent",
    "Episode", "read_trajectories", "write_trajectories",
    "EpisodeMetrics", "Summary", "episode_metrics", "summarize",
    "Replay", "replay", "replay_episode",
    "Evaluation", "evaluate", "run_episodes",
]  # fmt: skip
