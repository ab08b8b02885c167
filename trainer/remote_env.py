"""One coverage environment living in a remote simulator, as a ``gymnasium.Env``.

The environment is a session of one environment created with ``autoreset=False``
(PROTOCOL.md 4.2): every ``reset`` and ``step`` is one request to the simulator.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np

from protocol.client import SimClient
from protocol.errors import ProtocolError
from trainer.spaces import to_gym_space


Obstacles = int | tuple[int, int] | list[int]  # a count, or [low, high] drawn per layout (protocol 1.1)


def env_settings(
    obstacles: Obstacles = 5,
    seed: int | None = None,
    width: int = 9,
    height: int = 9,
    scenarios: list[dict[str, Any]] | None = None,
    observation: str = "paper",
    reward: str = "paper",
    max_steps: int = 500,
    completable: bool = False,
    initial_coverage: str = "start",
) -> dict[str, Any]:
    """
    Collect the world settings of PROTOCOL.md 4.2 that the trainer's environments share.

    With ``scenarios``, ``width`` and ``height`` are the scenarios' own (they must all share one size).

    :return: a dict usable both as ``create`` settings and as keyword arguments of
        :class:`RemoteCoverageEnv` / :class:`trainer.vec_env.RemoteVecEnv`.
    """
    if scenarios:
        width, height = scenarios[0]["width"], scenarios[0]["height"]
    return {
        "width": int(width),
        "height": int(height),
        "obstacles": int(obstacles) if np.ndim(obstacles) == 0 else [int(n) for n in obstacles],
        "scenarios": scenarios,
        "seed": None if seed is None else int(seed),
        "max_steps": int(max_steps),
        "observation": observation,
        "reward": reward,
        "completable": bool(completable),
        "initial_coverage": initial_coverage,
    }


def info_at(info: dict[str, Any], i: int) -> dict[str, Any]:
    """
    Pick environment ``i`` out of a batched protocol info block.

    :param info: a reply's ``info`` (or ``final["info"]``) map of arrays with one row per environment.
    :param i: the row to take.
    :return: a plain per-environment dict: ``position`` (int32 array of 2), ``covered`` (int),
        ``collided`` (bool) and, when present, ``coverable`` (int), ``success`` (bool),
        ``length`` (int) and ``return`` (float).
    """
    out: dict[str, Any] = {}
    for key, value in info.items():
        if key == "scenario":
            continue  # scenarios are a list, handled by the callers
        row = value[i]
        if key == "position":
            out[key] = np.array(row, dtype=np.int32)
        elif key in ("collided", "success"):
            out[key] = bool(row)
        elif key == "return":
            out[key] = float(row)
        elif np.ndim(row) == 0 and np.issubdtype(np.asarray(row).dtype, np.integer):
            out[key] = int(row)
        else:
            out[key] = np.array(row)
    return out


class RemoteCoverageEnv(gym.Env):
    """
    The coverage task of the paper, simulated by a remote covrl simulator.

    Observation and action spaces come from the simulator (``create`` reply); with the
    ``paper`` presets they are ``Box(0, 1, (11,), float32)`` and ``Discrete(4)``.
    ``info`` carries ``position``, ``covered``, ``collided``, ``coverable`` and ``scenario`` (the
    layout of the current episode); the step that ends an episode adds ``is_success``.

    :param connect: Zenoh endpoint(s) to reach the simulator, e.g. ``"tcp/127.0.0.1:7447"``.
    :param obstacles: obstacles per random layout, or ``[low, high]`` to draw the count per layout.
    :param seed: seed of the session's layout generator (``None``: fresh entropy).
        ``reset(seed=...)`` re-seeds it.
    :param width: grid width in cells.
    :param height: grid height in cells.
    :param scenarios: explicit Scenario maps instead of random layouts (PROTOCOL.md section 7);
        they set the grid size.
    :param observation: observation preset name.
    :param reward: reward preset name.
    :param max_steps: episode cap; reaching it truncates the episode.
    :param sim_id: id of the simulator to use (default: the first one discovered).
    :param client: an open :class:`protocol.client.SimClient` to use instead of opening one;
        it is left open by :meth:`close`.
    :param completable: redraw random layouts until every free cell is coverable.
    :param initial_coverage: ``"start"`` (the paper) or ``"window"``.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        connect: str | list[str] | None = "tcp/127.0.0.1:7447",
        obstacles: Obstacles = 5,
        seed: int | None = None,
        width: int = 9,
        height: int = 9,
        scenarios: list[dict[str, Any]] | None = None,
        observation: str = "paper",
        reward: str = "paper",
        max_steps: int = 500,
        sim_id: str | None = None,
        client: SimClient | None = None,
        completable: bool = False,
        initial_coverage: str = "start",
    ) -> None:
        super().__init__()
        self.render_mode = None
        self.settings = env_settings(
            obstacles, seed, width, height, scenarios, observation, reward, max_steps, completable, initial_coverage
        )
        self._owns_client = client is None
        self.client = client if client is not None else SimClient(connect, sim_id=sim_id)
        try:
            self.session = self.client.create(**self.settings, num_envs=1, autoreset=False)
        except BaseException:
            self._close_client()
            raise
        self.observation_space = to_gym_space(self.session.observation_space)
        self.action_space = to_gym_space(self.session.action_space)
        self._scenario: dict[str, Any] | None = None
        self._coverable: int | None = None
        self._mask = np.ones(int(self.action_space.n), dtype=bool)
        self._closed = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """
        Start a new episode.

        :param seed: re-seeds the simulator's layout generator for this session (and
            ``self.np_random``); ``None`` continues the current sequence of layouts.
        :param options: unused.
        :return: the first observation and its info.
        """
        super().reset(seed=seed)
        reply = self.session.reset(seed=seed)
        self._scenario = reply["info"]["scenario"][0]
        info = info_at(reply["info"], 0)
        self._coverable = info.get("coverable")
        self._remember_mask(reply)
        info["scenario"] = copy.deepcopy(self._scenario)
        return self._obs(reply["obs"][0]), info

    def step(self, action: int | np.integer | np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """
        Move the robot one cell.

        :param action: 0 east, 1 west, 2 north, 3 south.
        :return: observation, reward, terminated, truncated, info (gymnasium API).
        """
        actions = np.asarray(action, dtype=np.int64).reshape(1)
        reply = self.session.step(actions)
        self._remember_mask(reply)
        info = info_at(reply["info"], 0)
        info["coverable"] = self._coverable
        info["scenario"] = copy.deepcopy(self._scenario)  # fresh objects on every call (gymnasium's rule)
        final = reply.get("final")
        if final is not None:
            info["is_success"] = info_at(final["info"], 0).get("success", False)
        return (
            self._obs(reply["obs"][0]),
            float(reply["reward"][0]),
            bool(reply["terminated"][0]),
            bool(reply["truncated"][0]),
            info,
        )

    def action_masks(self) -> np.ndarray:
        """
        The moves the robot does not know to be blocked (what sb3-contrib's MaskablePPO asks for).

        :return: bool array ``(4,)``; all true when the simulator sends no ``action_mask``.
        """
        return self._mask.copy()

    def _remember_mask(self, reply: dict[str, Any]) -> None:
        mask = reply["info"].get("action_mask")
        if mask is not None:
            self._mask = np.array(mask[0], dtype=bool)

    def close(self) -> None:
        """Close the session and, when this environment opened it, the client. Safe to call twice."""
        if getattr(self, "_closed", True):
            return
        self._closed = True
        try:
            self.session.close()
        except ProtocolError:
            pass  # the simulator is gone or already forgot the session: nothing left to free
        self._close_client()

    def _close_client(self) -> None:
        if self._owns_client:
            self.client.close()

    def _obs(self, row: np.ndarray) -> np.ndarray:
        return np.array(row, dtype=self.observation_space.dtype)
