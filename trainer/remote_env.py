"""One coverage environment living in a remote simulator, as a ``gymnasium.Env``.

The environment is a session of one environment created with ``autoreset=False``
(PROTOCOL.md 4.2): every ``reset`` and ``step`` is one request to the simulator. It is
registered as ``covrl/Coverage-v0`` (:mod:`covrl.trainer.registration`); many environments stepped
together in batched requests are :class:`covrl.trainer.gym_vector.CoverageVectorEnv`.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np

from covrl.agents.spaces import to_gym_space
from covrl.protocol.client import SimClient
from covrl.rules.episode import episode_cap
from covrl.trainer.env_resources import EnvResources
from covrl.trainer.episode_view import RENDER_MODES, EpisodeView


Obstacles = int | tuple[int, int] | list[int]  # a count, or [low, high] drawn per layout (protocol 1.1)


def env_settings(
    obstacles: Obstacles = 0,
    seed: int | None = None,
    width: int = 9,
    height: int = 9,
    scenarios: list[dict[str, Any]] | None = None,
    observation: str = "paper",
    reward: str = "paper",
    max_steps: int | None = None,
    completable: bool = False,
    initial_coverage: str = "start",
) -> dict[str, Any]:
    """
    Collect the world settings of PROTOCOL.md 4.2 that the trainer's environments share.

    With ``scenarios``, ``width`` and ``height`` are the scenarios' own (they must all share one size).
    Without ``max_steps`` the cap is the grid's :func:`~covrl.rules.episode.episode_cap` (500 on 9 x 9).

    :return: a dict usable both as ``create`` settings and as keyword arguments of
        :class:`RemoteCoverageEnv` / :class:`covrl.trainer.vec_env.RemoteVecEnv`.
    """
    if scenarios:
        width, height = scenarios[0]["width"], scenarios[0]["height"]
    return {
        "width": int(width),
        "height": int(height),
        "obstacles": int(obstacles) if np.ndim(obstacles) == 0 else [int(n) for n in obstacles],
        "scenarios": scenarios,
        "seed": None if seed is None else int(seed),
        "max_steps": episode_cap(int(width), int(height)) if max_steps is None else int(max_steps),
        "observation": observation,
        "reward": reward,
        "completable": bool(completable),
        "initial_coverage": initial_coverage,
    }


def row_info(info: dict[str, Any], i: int) -> dict[str, Any]:
    """
    Pick environment ``i`` out of a batched protocol info block, as NumPy values.

    :param info: a reply's ``info`` (or ``final["info"]``) map of arrays with one row per environment.
    :param i: the row to take.
    :return: a per-environment dict of NumPy scalars and arrays (copies): ``position`` (int32
        array of 2), ``covered`` (int32), ``collided`` (bool_), and, when present,
        ``action_mask`` (bool array of 4), ``coverable`` (int32), ``success`` (bool_),
        ``length`` (int32) and ``return`` (float32). ``scenario`` is left out (a list, which
        the callers handle).
    """
    out: dict[str, Any] = {}
    for key, value in info.items():
        if key == "scenario":
            continue
        row = np.asarray(value)[i]
        out[key] = row.copy() if isinstance(row, np.ndarray) else row
    if "position" in out:
        out["position"] = out["position"].astype(np.int32)
    return out


def info_at(info: dict[str, Any], i: int) -> dict[str, Any]:
    """
    Pick environment ``i`` out of a batched protocol info block, as plain Python values (SB3's infos).

    :param info: a reply's ``info`` (or ``final["info"]``) map of arrays with one row per environment.
    :param i: the row to take.
    :return: :func:`row_info` with its scalars as Python ``int``, ``bool`` and ``float``;
        ``position`` and ``action_mask`` stay arrays.
    """
    return {key: value.item() if np.ndim(value) == 0 else value for key, value in row_info(info, i).items()}


def infos_at(info: dict[str, Any], n: int) -> list[dict[str, Any]]:
    """
    Every environment's :func:`info_at` of a batched protocol info block, one conversion per field.

    :param info: a reply's ``info`` map of arrays with one row per environment.
    :param n: the number of environments (rows).
    :return: ``[info_at(info, i) for i in range(n)]``, built without a NumPy call per row.
    """
    columns: dict[str, list[Any]] = {}
    for key, value in info.items():
        if key == "scenario":
            continue
        value = np.array(value, dtype=np.int32 if key == "position" else None)  # a copy of the block
        columns[key] = value.tolist() if value.ndim == 1 else list(value)  # Python scalars, or rows of the copy
    return [{key: column[i] for key, column in columns.items()} for i in range(n)]


class RemoteCoverageEnv(gym.Env):
    """
    The coverage task of the paper, simulated by a remote covrl simulator.

    Observation and action spaces come from the simulator (``create`` reply); with the
    ``paper`` presets they are ``Box(0, 1, (11,), float32)`` and ``Discrete(4)``. The defaults
    are ``covrl train``'s: the open 9 x 9 grid (no obstacles), the paper's observation and reward.

    ``info`` values are NumPy scalars and arrays, ``scenario`` aside:

    - ``position`` (int32 ``(2,)``): the robot's cell ``(x, y)``;
    - ``covered`` (int32): covered free cells; ``coverable`` (int32): the free cells that can be
      covered in this layout (the episode succeeds when both are equal);
    - ``collided`` (bool_): the last move hit an obstacle (the episode is over);
    - ``action_mask`` (bool ``(4,)``, when the simulator sends it): the moves the robot's rays
      do not show to be blocked (also :meth:`action_masks`);
    - ``is_success`` (bool_, only on the step that ends an episode): every coverable cell covered;
    - ``scenario`` (dict ``{"width", "height", "start", "obstacles"}``): the episode's layout.

    :param connect: Zenoh endpoint(s) to reach the simulator, e.g. ``"tcp/127.0.0.1:7447"``;
        ``None`` (the default, with no ``client``) starts a local simulator process on a free
        loopback port and stops it on :meth:`close`, as ``covrl train`` does.
    :param obstacles: obstacles per random layout, or ``[low, high]`` to draw the count per layout.
    :param seed: seed of the session's layout generator (``None``: fresh entropy).
        ``reset(seed=...)`` re-seeds it.
    :param width: grid width in cells.
    :param height: grid height in cells.
    :param scenarios: explicit Scenario maps instead of random layouts (PROTOCOL.md section 7);
        they set the grid size.
    :param observation: observation preset name.
    :param reward: reward preset name.
    :param max_steps: episode cap; reaching it truncates the episode (default: the grid's,
        :func:`covrl.rules.episode.episode_cap`: 500 on 9 x 9).
    :param sim_id: id of the simulator to use (default: the first one discovered).
    :param client: an open :class:`covrl.protocol.client.SimClient` to use instead of opening one;
        it is left open by :meth:`close`.
    :param completable: redraw random layouts until every free cell is coverable.
    :param initial_coverage: ``"start"`` (the paper) or ``"window"``.
    :param render_mode: ``None``, ``"rgb_array"`` (an ``(H, W, 3)`` uint8 picture of the grid,
        the path and the robot, as in covrl's GIFs) or ``"ansi"`` (the grid as text).

    An environment that is garbage-collected without :meth:`close` still frees its session on
    the simulator (and its client and local simulator).
    """

    metadata: dict[str, Any] = {"render_modes": list(RENDER_MODES), "render_fps": 8}

    def __init__(
        self,
        connect: str | list[str] | None = None,
        obstacles: Obstacles = 0,
        seed: int | None = None,
        width: int = 9,
        height: int = 9,
        scenarios: list[dict[str, Any]] | None = None,
        observation: str = "paper",
        reward: str = "paper",
        max_steps: int | None = None,
        sim_id: str | None = None,
        client: SimClient | None = None,
        completable: bool = False,
        initial_coverage: str = "start",
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode {render_mode!r} is not supported: use None or one of {', '.join(RENDER_MODES)}")
        self.render_mode = render_mode
        self.settings = env_settings(
            obstacles, seed, width, height, scenarios, observation, reward, max_steps, completable, initial_coverage
        )
        resources = EnvResources(connect, sim_id, client)
        try:
            self.client = resources.client
            self.session = self.client.create(**self.settings, num_envs=1, autoreset=False)
        except BaseException:
            resources.release()
            raise
        resources.on_release(self.session.close)
        self._release = resources.bind(self)
        self.local_simulator = resources.local
        self.observation_space = to_gym_space(self.session.observation_space)
        self.action_space = to_gym_space(self.session.action_space)
        self._scenario: dict[str, Any] | None = None
        self._coverable: np.int32 | None = None
        self._mask = np.ones(int(self.action_space.n), dtype=bool)
        self._view: EpisodeView | None = None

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
        info = row_info(reply["info"], 0)
        self._coverable = info.get("coverable")
        self._remember_mask(reply)
        info["scenario"] = copy.deepcopy(self._scenario)
        self._view = EpisodeView(self._scenario, self.settings["initial_coverage"], self.settings["max_steps"])
        return self._obs(reply["obs"][0]), info

    def step(self, action: int | np.integer | np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """
        Move the robot one cell.

        :param action: 0 east, 1 west, 2 north, 3 south.
        :return: observation, reward, terminated, truncated, info (gymnasium API).
        """
        actions = np.asarray(action, dtype=np.int64).reshape(1)
        reply = self.session.step(actions)
        if self._view is not None:
            self._view.record(int(actions[0]))
        self._remember_mask(reply)
        info = row_info(reply["info"], 0)
        info["coverable"] = self._coverable
        info["scenario"] = copy.deepcopy(self._scenario)  # fresh objects on every call (gymnasium's rule)
        final = reply.get("final")
        if final is not None:
            info["is_success"] = row_info(final["info"], 0).get("success", np.False_)
        return (
            self._obs(reply["obs"][0]),
            float(reply["reward"][0]),
            bool(reply["terminated"][0]),
            bool(reply["truncated"][0]),
            info,
        )

    def render(self) -> np.ndarray | str | None:
        """
        Draw the current state in the ``render_mode`` given at construction.

        :return: an ``(H, W, 3)`` uint8 array (``"rgb_array"``), a string (``"ansi"``), or
            ``None`` without a render mode.
        :raises gymnasium.error.ResetNeeded: before the first :meth:`reset`.
        """
        if self.render_mode is None:
            return None
        if self._view is None:
            raise gym.error.ResetNeeded("call reset() before render(): there is no episode to draw yet")
        return self._view.rgb() if self.render_mode == "rgb_array" else self._view.ansi()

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
        """Close the session and, when this environment opened them, the client and the local simulator. Safe to call twice."""
        release = getattr(self, "_release", None)
        if release is not None:
            release()

    def _obs(self, row: np.ndarray) -> np.ndarray:
        return np.array(row, dtype=self.observation_space.dtype)
