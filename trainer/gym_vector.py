"""N coverage environments as a ``gymnasium.vector.VectorEnv``, stepped in batched requests.

``gymnasium.make_vec("covrl/Coverage-v0", num_envs=N)`` builds this class (the id's
``vector_entry_point``, :mod:`covrl.trainer.registration`) instead of a ``SyncVectorEnv`` of N
single environments, which would send N requests per step. Each simulator holds one
autoresetting session of its share of the environments (the sessions of
:class:`covrl.trainer.vec_env.RemoteVecEnv`), so one ``step`` is one request per simulator.

The simulator resets an ended environment in the same step, so the autoreset mode is
gymnasium's ``SAME_STEP``: the observation returned for an environment whose episode ended is
the first one of its next episode; the ended episode's last observation is in
``info["final_obs"]`` and its last info in ``info["final_info"]``, both marked by
``info["_final_obs"]`` / ``info["_final_info"]``.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from gymnasium.spaces import Space
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from covrl.agents.memory import AGENT_SIDE_OBSERVATIONS, RobotMemory
from covrl.protocol.client import SimClient
from covrl.trainer.env_resources import EnvResources
from covrl.trainer.remote_env import Obstacles
from covrl.trainer.vec_env import RemoteVecEnv

# Per-environment info of every step, as the simulator sends it (batched arrays).
STEP_INFO_KEYS = ("position", "covered", "collided", "action_mask")


class CoverageVectorEnv(VectorEnv):
    """
    ``num_envs`` coverage environments in remote simulators, one batched request per step.

    The defaults are ``covrl train``'s (the open 9 x 9 grid, the paper's observation and
    reward). Infos are dicts of arrays with one row per environment, each key ``k`` paired
    with a bool mask ``_k`` saying which rows hold it (gymnasium's vector info convention):

    - every step and reset: ``position`` (int32 ``(N, 2)``), ``covered`` (int32 ``(N,)``),
      ``collided`` (bool ``(N,)``) and ``action_mask`` (bool ``(N, 4)``, when the simulator
      sends it), describing the state that the returned observation shows;
    - ``reset()``: also ``coverable`` (int32) and ``scenario`` (object array of layout dicts);
    - a step that ended episodes: ``final_obs`` (object array, the ended episodes' last
      observations), ``final_info`` (a dict of ``position``, ``covered``, ``collided``,
      ``coverable``, ``is_success``, ``length``, ``return`` and ``scenario`` arrays with their
      masks) and ``scenario`` for the environments that started a new layout.

    :param num_envs: environments in total.
    :param connect: Zenoh endpoint(s) of the simulator; ``None`` (with no ``client``/``clients``)
        starts a local simulator process, stopped on :meth:`close`.
    :param obstacles: obstacles per random layout, or ``[low, high]`` drawn per layout.
    :param seed: seed of the layout generators: the session whose first environment is ``g``
        gets ``seed + g`` (``None``: fresh entropy); ``reset(seed=...)`` re-seeds them alike.
    :param width: grid width in cells.
    :param height: grid height in cells.
    :param scenarios: explicit Scenario maps (they set the grid size); environment ``g``
        starts with scenario ``g`` (wrapping).
    :param observation: observation preset name; ``egocentric`` and ``local`` are computed here,
        by the robots' memories (:class:`covrl.agents.memory.RobotMemory`), from the simulator's paper
        observation, so that any simulator with the paper's sensors serves them.
    :param reward: reward preset name.
    :param max_steps: episode cap; reaching it truncates the episode (default: the grid's,
        :func:`covrl.rules.episode.episode_cap`: 500 on 9 x 9).
    :param sim_id: the simulator to use with ``connect`` (default: the first one found).
    :param client: one open client to use (left open by :meth:`close`).
    :param clients: several open clients, one per simulator, to split the environments over.
    :param completable: redraw random layouts until every free cell is coverable.
    :param initial_coverage: ``"start"`` (the paper) or ``"window"``.
    :param render_mode: must be ``None``: the batched env draws nothing (single envs do).
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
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
        clients: Sequence[SimClient] | None = None,
        completable: bool = False,
        initial_coverage: str = "start",
        render_mode: str | None = None,
    ) -> None:
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError(
                f"the batched vector env does not render (render_mode {render_mode!r}); render single envs "
                "(gymnasium.make(..., render_mode=...)) or use make_vec(..., vectorization_mode='sync')"
            )
        if clients is not None and (client is not None or connect is not None):
            raise ValueError("pass clients alone: with clients, connect and client have no use")
        resources = EnvResources(connect, sim_id, client) if clients is None else None
        try:
            self._vec = RemoteVecEnv(
                int(num_envs),
                obstacles=obstacles,
                seed=seed,
                width=width,
                height=height,
                scenarios=scenarios,
                observation="paper" if observation in AGENT_SIDE_OBSERVATIONS else observation,
                reward=reward,
                max_steps=max_steps,
                clients=clients if clients is not None else [resources.client],
                completable=completable,
                initial_coverage=initial_coverage,
            )
        except BaseException:
            if resources is not None:
                resources.release()
            raise
        if resources is None:
            resources = EnvResources(None, None, clients[0])  # nothing of its own to free but the sessions
        resources.on_release(self._vec.close)
        self._release = resources.bind(self)
        self.local_simulator = resources.local
        self.num_envs = int(num_envs)
        self.settings = self._vec.settings
        self.observation = observation
        self._memory: RobotMemory | None = None
        self.single_observation_space: Space = self._vec.observation_space
        if observation in AGENT_SIDE_OBSERVATIONS:
            settings = self._vec.settings
            self._memory = RobotMemory(int(num_envs), settings["width"], settings["height"], settings["initial_coverage"])
            self.single_observation_space = self._memory.observation_space(observation)
        self.single_action_space: Space = self._vec.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self.scenarios: list[dict[str, Any] | None] = [None] * self.num_envs  # each env's current layout
        self._all = np.ones(self.num_envs, dtype=bool)
        self._masks = np.ones((self.num_envs, int(self.single_action_space.n)), dtype=bool)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Reset every environment (one ``reset`` request per simulator).

        :param seed: an int re-seeds the session whose first environment is ``g`` with
            ``seed + g``; a list gives each environment's seed (only each session's first one is
            used: a session has one layout generator); ``None`` continues the layouts.
        :param options: unused (must be ``None`` or empty).
        :return: the first observations ``(num_envs, *obs_shape)`` and the infos.
        :raises ValueError: on a seed list of the wrong length, or options.
        """
        if options:
            raise ValueError(f"reset options are not supported, got {options!r}")
        if isinstance(seed, (list, tuple)):
            if len(seed) != self.num_envs:
                raise ValueError(f"reset got {len(seed)} seeds for {self.num_envs} environments")
            seeds = [seed[offset] for offset in self._vec.offsets]
        else:
            seeds = [None if seed is None else int(seed) + offset for offset in self._vec.offsets]
            if seed is not None:
                self._np_random, self._np_random_seed = seeding.np_random(int(seed))
        replies = self._vec._map(lambda session, session_seed: session.reset(seed=session_seed), seeds)
        order = np.concatenate([offset + np.asarray(reply["index"], dtype=np.int64) for offset, reply in zip(self._vec.offsets, replies)])
        wire = self._vec.observation_space  # the simulator's (the paper's when the memories observe)
        obs = np.empty((self.num_envs, *wire.shape), dtype=wire.dtype)
        obs[order] = self._concat(replies, "obs")
        infos: dict[str, Any] = {}
        for key in (*STEP_INFO_KEYS, "coverable"):
            if key in replies[0]["info"]:
                values = self._concat([reply["info"] for reply in replies], key)
                infos[key] = np.empty_like(values)
                infos[key][order] = values
                infos[f"_{key}"] = self._all.copy()
        for g, scenario in zip(order, (s for reply in replies for s in reply["info"]["scenario"])):
            self.scenarios[g] = scenario
        infos["scenario"] = self._objects(self.scenarios)
        infos["_scenario"] = self._all.copy()
        if "action_mask" in infos:
            self._masks = infos["action_mask"].copy()
        if self._memory is not None:
            self._memory.reset(obs)
            obs = self._remembered(infos)
        return obs, infos

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """
        Step every environment once: one batched ``step`` request per simulator.

        :param actions: one integer action per environment, shape ``(num_envs,)``.
        :return: observations, rewards (float64), terminated, truncated, infos; an ended
            environment's observation is the first of its next episode (``SAME_STEP`` autoreset).
        """
        acts = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)
        sessions, offsets = self._vec.sessions, self._vec.offsets
        replies = self._vec._map(
            lambda session, part: session.step(part),
            [acts[offset : offset + session.num_envs] for offset, session in zip(offsets, sessions)],
        )
        obs = self._concat(replies, "obs").astype(self.single_observation_space.dtype, copy=True)
        rewards = self._concat(replies, "reward").astype(np.float64)
        terminated = self._concat(replies, "terminated").astype(bool)
        truncated = self._concat(replies, "truncated").astype(bool)
        infos: dict[str, Any] = {}
        step_infos = [reply["info"] for reply in replies]
        for key in STEP_INFO_KEYS:
            if key in step_infos[0]:
                infos[key] = self._concat(step_infos, key).copy()
                infos[f"_{key}"] = self._all.copy()
        if "action_mask" in infos:
            self._masks = infos["action_mask"].copy()
        if any(reply.get("final") is not None for reply in replies):
            self._add_finals(infos, replies)
        if self._memory is not None:
            obs = self._remember(acts, obs, infos)
        return obs, rewards, terminated, truncated, infos

    def action_masks(self) -> np.ndarray:
        """
        The moves each environment's robot does not know to be blocked, from the last reply.

        :return: bool array ``(num_envs, 4)``; all true when the simulator sends no ``action_mask``.
        """
        return self._masks.copy()

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """
        What ``SyncVectorEnv.call`` gives for the environments' method or attribute ``name``,
        one value per environment. The environments live in the simulator: only ``action_masks``
        (from the last reply), ``render`` (``None``: no render mode) and the attributes of
        :meth:`get_attr` are answered.

        :raises AttributeError: for any other name.
        """
        if name == "action_masks":
            return tuple(self._masks.copy())
        if name == "render":
            return (None,) * self.num_envs
        return self.get_attr(name)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """
        One value per environment of ``render_mode``, ``metadata``, ``settings``,
        ``observation_space`` or ``action_space`` (the single environment's).

        :raises AttributeError: for any other name.
        """
        values = {
            "render_mode": self.render_mode,
            "metadata": self.metadata,
            "settings": self.settings,
            "observation_space": self.single_observation_space,
            "action_space": self.single_action_space,
        }
        if name not in values:
            raise AttributeError(
                f"the environments live in the simulator: they have no Python attribute {name!r} "
                f"(available: action_masks, render, {', '.join(values)})"
            )
        return (values[name],) * self.num_envs

    def set_attr(self, name: str, values: Any) -> None:
        """Remote environments have no Python attributes to set."""
        raise AttributeError(f"cannot set {name!r}: the environments live in the simulator")

    def __enter__(self) -> "CoverageVectorEnv":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close_extras(self, **kwargs: Any) -> None:
        """Close the sessions and, when this object opened them, the client and the local simulator."""
        self._release()

    # --- helpers --------------------------------------------------------------------

    def _remember(self, actions: np.ndarray, obs: np.ndarray, infos: dict[str, Any]) -> np.ndarray:
        """Feed the step's paper observations to the memories (an ended episode's last one first,
        then the next episode's first one) and return what the memories show; ``final_obs`` too."""
        assert self._memory is not None
        rows = np.flatnonzero(infos.get("_final_obs", np.zeros(self.num_envs, dtype=bool)))
        ended = self._memory.step_autoreset(actions, obs, rows, [infos["final_obs"][g] for g in rows], self.observation)
        for g, remembered in zip(rows, ended):
            infos["final_obs"][g] = remembered
        return self._remembered(infos)

    def _remembered(self, infos: dict[str, Any]) -> np.ndarray:
        """The memories' observations; their masks are the ``action_mask`` info and :meth:`action_masks`."""
        assert self._memory is not None
        self._masks = self._memory.action_mask()
        infos["action_mask"], infos["_action_mask"] = self._masks.copy(), self._all.copy()
        return self._memory.observe(self.observation)

    def _add_finals(self, infos: dict[str, Any], replies: list[dict[str, Any]]) -> None:
        """Put the ended episodes' last observations and infos in ``final_obs`` / ``final_info``, the new layouts in ``scenario``."""
        dtype = self.single_observation_space.dtype
        final_obs = self._objects([None] * self.num_envs)
        final: dict[str, Any] = {}
        ended_layouts: list[tuple[int, Any]] = []
        started = np.zeros(self.num_envs, dtype=bool)
        for offset, reply in zip(self._vec.offsets, replies):
            block = reply.get("final")
            if block is None:
                continue
            rows = offset + np.asarray(block["index"], dtype=np.int64)
            for k, g in enumerate(rows):
                final_obs[g] = np.array(block["obs"][k], dtype=dtype)
                ended_layouts.append((int(g), self.scenarios[g]))
            values = dict(block["info"])
            values["is_success"] = values.pop("success")
            for key, column in values.items():
                if key not in final:
                    column = np.asarray(column)
                    final[key] = np.zeros((self.num_envs, *column.shape[1:]), dtype=column.dtype)
                    final[f"_{key}"] = np.zeros(self.num_envs, dtype=bool)
                final[key][rows] = column
                final[f"_{key}"][rows] = True
            reset = reply.get("reset")
            if reset is not None:
                for k, local in enumerate(np.asarray(reset["index"], dtype=np.int64)):
                    self.scenarios[offset + local] = reset["scenario"][k]
                    started[offset + local] = True
        mask = np.zeros(self.num_envs, dtype=bool)
        final["scenario"] = self._objects([None] * self.num_envs)
        for g, layout in ended_layouts:
            final["scenario"][g] = layout
            mask[g] = True
        final["_scenario"] = mask
        infos["final_obs"], infos["_final_obs"] = final_obs, mask.copy()
        infos["final_info"], infos["_final_info"] = final, mask.copy()
        infos["scenario"] = self._objects([s if started[g] else None for g, s in enumerate(self.scenarios)])
        infos["_scenario"] = started

    def _concat(self, parts: list[dict[str, Any]], key: str) -> np.ndarray:
        """``part[key]`` of every session's reply, one after the other."""
        if len(parts) == 1:
            return np.asarray(parts[0][key])
        return np.concatenate([np.asarray(part[key]) for part in parts])

    def _objects(self, items: list[Any]) -> np.ndarray:
        """An object array of ``num_envs`` items (gymnasium's batch of non-numeric values)."""
        out = np.empty(self.num_envs, dtype=object)
        out[:] = items
        return out
