"""Agents that drive a batch of environments: trained policies, the random baseline, planners.

Every agent sees only what a policy sees — the observations and the ``info`` position of each
step reply — and answers with one action per environment, so every row of an evaluation is
measured through the same protocol. The evaluation loop (:mod:`evaluation.runner`) calls

1. :meth:`Agent.start` once, with the settings the simulator echoed for the session;
2. :meth:`Agent.begin` whenever episodes that count start (the first reset, and autoresets);
3. :meth:`Agent.act` once per step, with the whole batch;
4. :meth:`Agent.retire` for environments whose later episodes do not count (every scenario
   has been dealt), so that an agent can stop spending time on them.
"""

from __future__ import annotations

import inspect
from typing import Any, Callable

import numpy as np

from evaluation.bitgrid import bit_grid
from evaluation.planner import PLANNERS
from evaluation.robot_map import RobotMap

# Columns of the ``paper`` observation that hold the eight ray readings (E, NE, ..., SE).
PAPER_RAYS = slice(2, 10)


class Agent:
    """Base class: an agent acting in ``num_envs`` environments at once.

    :param name: the row label in the results table.
    """

    #: observation preset the agent needs (``None``: whatever the session uses).
    observation: str | None = None
    #: reward preset to ask for (``None``: the simulator's default).
    reward: str | None = None
    #: coverage rule at reset to ask for, ``"start"`` or ``"window"`` (``None``: the simulator's default).
    initial_coverage: str | None = None

    def __init__(self, name: str) -> None:
        self.name = name

    def session_settings(self) -> dict[str, Any]:
        """Settings this agent needs in the session (merged into ``create``'s settings)."""
        wanted = {"observation": self.observation, "reward": self.reward, "initial_coverage": self.initial_coverage}
        return {key: value for key, value in wanted.items() if value is not None}

    def start(self, settings: dict[str, Any], num_envs: int) -> None:
        """Called once per session with the settings in force (``create``'s reply)."""

    def begin(self, index: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Episodes start in environments ``index``; ``obs`` and ``info`` rows are theirs, in that order."""

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """Actions for every environment, ``(num_envs,)`` integers, from the current batch state."""
        raise NotImplementedError

    def retire(self, index: np.ndarray) -> None:
        """Environments ``index`` play nothing that counts any more: any action will do there."""


class RandomAgent(Agent):
    """The paper's baseline: uniform random actions.

    :param seed: seed of the action generator (same seed, same actions).
    """

    def __init__(self, name: str = "random", seed: int | None = 0) -> None:
        super().__init__(name)
        self.rng = np.random.default_rng(seed)
        self.num_envs = 0

    def start(self, settings: dict[str, Any], num_envs: int) -> None:
        """Remember the batch size."""
        self.num_envs = num_envs

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """Uniform actions in 0..3."""
        return self.rng.integers(0, 4, size=self.num_envs, dtype=np.int64)


class PlannerAgent(Agent):
    """A classical online planner per environment, each with its own map (no prior map).

    Each robot builds its map from its positions (``info["position"]``) and its ray readings
    (the ``paper`` observation), then a planner of :data:`evaluation.planner.PLANNERS` picks
    its move.

    :param planner: ``"frontier"`` or ``"rollout"``.
    :param name: the row label (default: the planner's name).
    """

    observation = "paper"

    def __init__(self, planner: str = "rollout", name: str | None = None) -> None:
        super().__init__(name or planner)
        if planner not in PLANNERS:
            raise ValueError(f"unknown planner {planner!r}; choose one of {', '.join(PLANNERS)}")
        self._planner_class = PLANNERS[planner]
        self.robots: list[RobotMap | None] = []  # None: retired environment
        self._fresh = np.zeros(0, dtype=bool)

    def start(self, settings: dict[str, Any], num_envs: int) -> None:
        """Build the grid geometry and the planner for the session's grid size."""
        if settings.get("observation", "paper") != "paper":
            raise ValueError(f"{self.name} reads the 'paper' observation, the session uses {settings['observation']!r}")
        self.grid = bit_grid(int(settings["width"]), int(settings["height"]))
        self.coverage_rule = settings.get("initial_coverage", "start")
        self.planner = self._planner_class(self.grid)
        self.robots = [None] * num_envs
        self._fresh = np.zeros(num_envs, dtype=bool)

    def begin(self, index: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Give each new episode a blank map holding only what the robot senses at its start."""
        for row, i in enumerate(index):
            self.robots[i] = RobotMap(self.grid, info["position"][row], obs[row, PAPER_RAYS], self.coverage_rule)
            self._fresh[i] = True

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """Record the last step on each map (episodes that just began already are), then plan."""
        actions = np.zeros(len(self.robots), dtype=np.int64)
        for i, robot in enumerate(self.robots):
            if robot is None:  # retired: action 0 is as good as any
                continue
            if not self._fresh[i]:
                robot.moved(info["position"][i], obs[i, PAPER_RAYS])
            actions[i] = self.planner.act(robot)
        self._fresh[:] = False
        return actions

    def retire(self, index: np.ndarray) -> None:
        """Stop planning for environments ``index`` (their episodes are not counted)."""
        for i in index:
            self.robots[i] = None


class PolicyAgent(Agent):
    """A trained SB3 policy, queried on the whole batch at once (``model.predict``).

    :param model: an SB3 model (anything with ``predict(obs, deterministic=...)``).
    :param env_settings: the environment settings it was trained with (``settings["env"]`` of
        :func:`trainer.checkpoints.load_policy`); its observation and reward presets and its
        initial coverage rule are used.
    :param name: the row label.
    :param deterministic: take the most likely action instead of sampling.
    :param seed: seed of torch's generator at the start of each session, so that sampled actions
        repeat from run to run (``None``: not seeded).
    """

    def __init__(
        self, model: Any, env_settings: dict[str, Any], name: str, deterministic: bool = False, seed: int | None = 0
    ) -> None:
        super().__init__(name)
        self.model = model
        self.observation = env_settings.get("observation", "paper")
        self.reward = env_settings.get("reward", "paper")
        self.initial_coverage = env_settings.get("initial_coverage", "start")
        self.deterministic = deterministic
        self.seed = seed
        self._recurrent = "episode_start" in _parameters(model.predict)
        self._masked = "action_masks" in _parameters(model.predict)  # sb3-contrib's MaskablePPO
        self._state: Any = None
        self._starts = np.zeros(0, dtype=bool)

    def start(self, settings: dict[str, Any], num_envs: int) -> None:
        """Reset the recurrent state (if the policy has one) and seed the sampling."""
        if self.seed is not None:
            import torch

            torch.manual_seed(self.seed)
        self._state = None
        self._starts = np.ones(num_envs, dtype=bool)

    def begin(self, index: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Mark episode starts (recurrent policies clear their memory there)."""
        self._starts[index] = True

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """``model.predict`` on the batch."""
        kwargs: dict[str, Any] = {"deterministic": self.deterministic}
        if self._masked and "action_mask" in info:
            kwargs["action_masks"] = np.array(info["action_mask"], dtype=bool)  # decoded arrays are read-only
        if self._recurrent:
            actions, self._state = self.model.predict(obs, state=self._state, episode_start=self._starts, **kwargs)
        else:
            actions, _ = self.model.predict(obs, **kwargs)
        self._starts[:] = False
        return np.asarray(actions, dtype=np.int64).reshape(-1)


def _parameters(function: Callable) -> tuple[str, ...]:
    try:
        return tuple(inspect.signature(function).parameters)
    except (TypeError, ValueError):
        return ()


# Built-in agents (``covrl eval --agent NAME``): name -> factory(seed) -> Agent.
AGENTS: dict[str, Callable[[int | None], Agent]] = {
    "random": lambda seed: RandomAgent("random", seed),
    "frontier": lambda seed: PlannerAgent("frontier"),
    "rollout": lambda seed: PlannerAgent("rollout"),
}


def make_agent(name: str, seed: int | None = 0) -> Agent:
    """Build the built-in agent ``name``.

    :param seed: seed of agents that draw random numbers.
    :raises ValueError: naming the built-in agents when ``name`` is not one.
    """
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; built-in agents: {', '.join(AGENTS)} (or pass --model PATH)")
    return AGENTS[name](seed)
