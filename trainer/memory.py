"""The robot's memory in a training run: its gymnasium wrapper and the settings asked of the simulator.

The memory itself is :class:`covrl.agents.memory.RobotMemory` (pure NumPy, the agents' side). Here:

- :class:`RobotMemoryEnv` is the ``gymnasium.Wrapper`` of one environment (e.g. a
  :class:`~covrl.trainer.remote_env.RemoteCoverageEnv` on the ``paper`` preset);
- :class:`covrl.trainer.vec_env.RobotMemoryVecEnv` is the SB3 ``VecEnvWrapper`` of a batch (e.g. a
  :class:`~covrl.trainer.vec_env.RemoteVecEnv`), autoresets included (it lives beside the VecEnv, so
  that this module needs no SB3);
- :func:`simulator_settings` turns a run's environment settings into what the simulator is
  asked for (the ``paper`` preset where the observation is computed agent-side), and
  :func:`covrl.protocol.presets.check_presets` checks that the simulator offers it before a session is created.

Both wrappers answer ``action_masks()`` the way sb3-contrib's ``MaskablePPO`` asks for masks.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from covrl.agents.memory import AGENT_SIDE_OBSERVATIONS, RobotMemory
from covrl.rules.observation import PAPER_SIZE
from covrl.trainer.remote_env import RemoteCoverageEnv


def simulator_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """The settings to ask the simulator for: the ``paper`` preset where the observation is computed agent-side.

    :param settings: environment settings (:func:`covrl.trainer.remote_env.env_settings`), with the
        observation the policy sees.
    :return: a copy, ``observation`` replaced by ``"paper"`` when it is one of :data:`AGENT_SIDE_OBSERVATIONS`.
    """
    out = dict(settings)
    if out.get("observation", "paper") in AGENT_SIDE_OBSERVATIONS:
        out["observation"] = "paper"
    return out


def check_paper_space(space: gym.Space, what: str) -> None:
    """:raises ValueError: when ``space`` is not the paper observation's Box (what ``what`` gives)."""
    if not isinstance(space, gym.spaces.Box) or space.shape != (PAPER_SIZE,):
        raise ValueError(
            f"{what} gives observations {space}, not the paper observation Box(0, 1, ({PAPER_SIZE},)) that the robot's "
            "memory is built from; create it with observation='paper'"
        )


def setting(env: Any, key: str, given: Any, default: Any) -> Any:
    """``given``, else ``env.settings[key]`` (a Remote env's settings), else ``default``."""
    if given is not None:
        return given
    return (getattr(env, "settings", None) or {}).get(key, default)


def make_coverage_env(observation: str = "paper", **kwargs: Any) -> gym.Env:
    """The environment ``gymnasium.make("covrl/Coverage-v0", ...)`` builds.

    :param observation: a preset of the simulator, or one the agent computes (``egocentric``,
        ``local``): then a :class:`~covrl.trainer.remote_env.RemoteCoverageEnv` on the paper's
        observation inside a :class:`RobotMemoryEnv`, so that any simulator with the paper's
        sensors serves it.
    :param kwargs: the other arguments of :class:`~covrl.trainer.remote_env.RemoteCoverageEnv`.
    """
    if observation in AGENT_SIDE_OBSERVATIONS:
        return RobotMemoryEnv(RemoteCoverageEnv(observation="paper", **kwargs), observation)
    return RemoteCoverageEnv(observation=observation, **kwargs)


class RobotMemoryEnv(gym.Wrapper):
    """One environment on the ``paper`` observation, seen through the robot's memory.

    The observation becomes ``observation`` (``"egocentric"``: the robot-centred planes of its
    memory; ``"paper"``: unchanged), ``info["action_mask"]`` and :meth:`action_masks` the moves
    its rays do not show blocked (what ``MaskablePPO`` reads).

    :param env: an environment whose observations are the paper's, e.g. a
        :class:`~covrl.trainer.remote_env.RemoteCoverageEnv` created with ``observation="paper"``.
    :param observation: ``"egocentric"`` or ``"paper"``.
    :param width: grid width (default: ``env.unwrapped.settings["width"]``).
    :param height: grid height (default: from the settings too).
    :param initial_coverage: the session's coverage rule at reset (default: from the settings, else ``"start"``).
    """

    def __init__(
        self,
        env: gym.Env,
        observation: str = "egocentric",
        width: int | None = None,
        height: int | None = None,
        initial_coverage: str | None = None,
    ) -> None:
        super().__init__(env)
        if observation not in ("paper", *AGENT_SIDE_OBSERVATIONS):
            raise ValueError(f"observation {observation!r} is not computed agent-side; choose paper, egocentric or local")
        check_paper_space(env.observation_space, "the environment")
        base = env.unwrapped
        self.memory = RobotMemory(
            1,
            int(setting(base, "width", width, 9)),
            int(setting(base, "height", height, 9)),
            str(setting(base, "initial_coverage", initial_coverage, "start")),
        )
        self.observation = observation
        if observation != "paper":
            self.observation_space = self.memory.observation_space(observation)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode: the memory holds what the robot senses at its start."""
        obs, info = self.env.reset(seed=seed, options=options)
        self.memory.reset(np.asarray(obs)[None])
        info["action_mask"] = self.action_masks()
        return self._observe(obs), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Step and remember what the robot sensed."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.memory.step(np.asarray(action).reshape(1), np.asarray(obs)[None])
        info["action_mask"] = self.action_masks()
        return self._observe(obs), reward, terminated, truncated, info

    def action_masks(self) -> np.ndarray:
        """The moves the robot does not know to be blocked, bool ``(4,)``."""
        return self.memory.action_mask()[0]

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        if self.observation == "paper":
            return obs
        return self.memory.observe(self.observation)[0]
