"""N coverage environments in one or more remote simulators, as an SB3 ``VecEnv``.

Each simulator holds one session of its share of the environments, created with
``autoreset=True``: one ``step_wait`` is one batched ``step`` request per simulator (issued
concurrently when there are several), and the simulator resets ended environments itself.
The reply's ``final`` block becomes SB3's ``terminal_observation``, ``TimeLimit.truncated``,
``episode`` and ``is_success`` infos, so no ``Monitor`` wrapper is needed.

:class:`RobotMemoryVecEnv` wraps a VecEnv on the ``paper`` observation in its robots' memories
(:class:`covrl.agents.memory.RobotMemory`): the ``egocentric`` observation and the action masks are
computed on the trainer's side, so a simulator needs only the paper's sensors.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn, VecEnvWrapper

from covrl.agents.memory import AGENT_SIDE_OBSERVATIONS, RobotMemory
from covrl.agents.spaces import to_gym_space
from covrl.protocol.client import RemoteSession, SimClient
from covrl.protocol.errors import ProtocolError
from covrl.protocol.lookahead import LookaheadSession, create_lookahead_session
from covrl.protocol.presets import check_presets
from covrl.rules.observation import PAPER_RAYS
from covrl.trainer.memory import check_paper_space, setting
from covrl.trainer.remote_env import Obstacles, env_settings, info_at, infos_at


def split_envs(n_envs: int, n_parts: int) -> list[int]:
    """
    Split ``n_envs`` environments as evenly as possible over ``n_parts`` simulators.

    :return: the share of each simulator, larger shares first, all at least 1.
    :raises ValueError: when there are fewer environments than simulators.
    """
    if n_parts < 1 or n_envs < n_parts:
        raise ValueError(f"n_envs ({n_envs}) must be at least the number of simulators ({n_parts})")
    return [n_envs // n_parts + (1 if i < n_envs % n_parts else 0) for i in range(n_parts)]


class RemoteVecEnv(VecEnv):
    """
    ``n_envs`` coverage environments stepped by remote simulators in batched requests.

    With ``clients=[c1, c2, ...]`` the environments are split over those simulators (one
    session on each); otherwise one simulator is used, through ``client`` or a client opened on
    ``connect`` / ``sim_id``. Environment ``g`` of the whole vector is environment ``g - offset``
    of its simulator's session.

    :param n_envs: number of environments in total.
    :param connect: Zenoh endpoint(s) of the simulator, when neither ``client`` nor ``clients`` is given.
    :param obstacles: obstacles per random layout, or ``[low, high]`` to draw the count per layout.
    :param seed: seed of the layout generators; the session whose first environment is ``g``
        gets ``seed + g`` (``None``: fresh entropy). ``VecEnv.seed()`` re-seeds at the next reset.
    :param width: grid width in cells.
    :param height: grid height in cells.
    :param scenarios: explicit Scenario maps (they set the grid size); environment ``g`` starts
        with scenario ``g`` (wrapping).
    :param observation: observation preset name.
    :param reward: reward preset name.
    :param max_steps: episode cap; reaching it truncates the episode (default: the grid's,
        :func:`covrl.rules.episode.episode_cap`: 500 on 9 x 9).
    :param sim_id: id of the simulator to use with ``connect``.
    :param client: one open :class:`covrl.protocol.client.SimClient` to use (left open by :meth:`close`).
    :param clients: several open clients, one per simulator, to spread the environments over.
    :param completable: redraw random layouts until every free cell is coverable.
    :param initial_coverage: ``"start"`` (the paper) or ``"window"``.
    :param lookahead: answer each step that ends no episode from the previous reply's lookahead
        and send it without waiting (:mod:`covrl.protocol.lookahead`): the simulator computes
        while the policy runs. Same observations, rewards and infos as without; needs
        simulators that list the ``lookahead`` capability (protocol 1.4).
    """

    def __init__(
        self,
        n_envs: int = 1,
        connect: str | list[str] | None = "tcp/127.0.0.1:7447",
        obstacles: Obstacles = 5,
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
        lookahead: bool = False,
    ) -> None:
        self.settings = env_settings(
            obstacles, seed, width, height, scenarios, observation, reward, max_steps, completable, initial_coverage
        )
        if clients is not None and client is not None:
            raise ValueError("pass either client or clients, not both")
        self._owned_clients: list[SimClient] = []
        if clients is None:
            if client is None:
                client = SimClient(connect, sim_id=sim_id)
                self._owned_clients.append(client)
            clients = [client]
        self.clients = list(clients)
        self.sessions: list[RemoteSession | LookaheadSession] = []
        self.offsets: list[int] = []
        self._pool: ThreadPoolExecutor | None = None
        try:
            offset = 0
            for sim_client, share in zip(self.clients, split_envs(n_envs, len(self.clients))):
                check_presets(sim_client, self.settings)
                if lookahead:
                    session = create_lookahead_session(sim_client, **self._session_settings(offset), num_envs=share)
                else:
                    session = sim_client.create(**self._session_settings(offset), num_envs=share, autoreset=True)
                self.sessions.append(session)
                self.offsets.append(offset)
                offset += share
        except BaseException:
            self.close()
            raise
        if len(self.sessions) > 1:
            self._pool = ThreadPoolExecutor(max_workers=len(self.sessions), thread_name_prefix="covrl-vecenv")

        observation_space = to_gym_space(self.sessions[0].observation_space)
        action_space = to_gym_space(self.sessions[0].action_space)
        for sim_client, session in zip(self.clients[1:], self.sessions[1:]):
            same_obs = to_gym_space(session.observation_space) == observation_space
            if not same_obs or to_gym_space(session.action_space) != action_space:
                self.close()
                raise ValueError(f"simulator {sim_client.sim_id} has other spaces than {self.clients[0].sim_id}")
        self.render_mode = None  # read by VecEnv.__init__ through get_attr
        super().__init__(n_envs, observation_space, action_space)
        self.scenarios: list[dict[str, Any] | None] = [None] * n_envs  # layout of each env's current episode
        self._actions: np.ndarray | None = None
        self._masks = np.ones((n_envs, int(self.action_space.n)), dtype=bool)
        self._t_start = time.time()

    # --- VecEnv API -----------------------------------------------------------------

    def reset(self) -> VecEnvObs:
        """
        Reset every environment (one ``reset`` request per simulator).

        Seeds set with :meth:`seed` are used once: the session whose first environment is ``g``
        is re-seeded with ``seeds[g]``.

        :return: the first observations, shape ``(n_envs, *obs_shape)``.
        """
        seeds = [self._seeds[offset] for offset in self.offsets]
        replies = self._map(lambda session, seed: session.reset(seed=seed), seeds)
        for offset, reply in zip(self.offsets, replies):
            info = reply["info"]
            for k, local in enumerate(np.asarray(reply["index"])):
                g = offset + int(local)
                self.scenarios[g] = info["scenario"][k]
                self.reset_infos[g] = info_at(info, k)
                self.reset_infos[g]["scenario"] = self.scenarios[g]
        self._reset_seeds()
        self._reset_options()
        self._remember_masks(replies)
        return self._concat([reply["obs"] for reply in replies])

    def step_async(self, actions: np.ndarray) -> None:
        """
        Remember the actions for :meth:`step_wait`.

        :param actions: one integer action per environment.
        """
        self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        """
        Step every environment once: one batched ``step`` request per simulator.

        For an environment whose episode ended, the returned observation is the first one of
        its next episode (the simulator reset it) and its info holds SB3's
        ``terminal_observation``, ``TimeLimit.truncated``, ``episode`` (``r``, ``l``, ``t``) and
        ``is_success``, with ``position`` / ``covered`` / ``collided`` / ``coverable`` describing
        the last state of the ended episode; the new episode's start goes to ``reset_infos``.
        Every info has ``position``, ``covered``, ``collided`` and ``TimeLimit.truncated``; the
        layout (``scenario``) is in the infos of ended episodes and in ``reset_infos``.

        :return: observations, rewards, dones, infos.
        """
        assert self._actions is not None, "step_async must be called before step_wait"
        actions = [self._actions[offset : offset + session.num_envs] for offset, session in zip(self.offsets, self.sessions)]
        replies = self._map(lambda session, acts: session.step(acts), actions)
        rewards = np.concatenate([np.asarray(reply["reward"], dtype=np.float32) for reply in replies])
        terminated = np.concatenate([np.asarray(reply["terminated"], dtype=bool) for reply in replies])
        truncated = np.concatenate([np.asarray(reply["truncated"], dtype=bool) for reply in replies])
        infos: list[dict[str, Any]] = []
        for reply in replies:
            infos.extend(infos_at(reply["info"], len(reply["reward"])))
        for info in infos:
            info["TimeLimit.truncated"] = False
        for offset, reply in zip(self.offsets, replies):
            if reply.get("final") is not None:
                self._record_final(offset, reply["final"], infos, terminated, truncated)
            if reply.get("reset") is not None:
                self._record_reset(offset, reply["reset"], reply["info"])
        self._actions = None
        self._remember_masks(replies)
        return self._concat([reply["obs"] for reply in replies]), rewards, terminated | truncated, infos

    def close(self) -> None:
        """Close the sessions, the clients this object opened, and the request threads."""
        for session in self.sessions:
            try:
                session.close()
            except ProtocolError:
                pass  # the simulator is gone or already forgot the session
        self.sessions = []
        for sim_client in self._owned_clients:
            sim_client.close()
        self._owned_clients = []
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Return ``attr_name`` of this object once per index: remote environments have no Python attributes."""
        if not hasattr(self, attr_name):
            raise AttributeError(f"remote environments have no attribute {attr_name!r}")
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Remote environments have no Python attributes to set."""
        raise AttributeError(f"cannot set {attr_name!r}: the environments live in the simulator")

    def action_masks(self) -> np.ndarray:
        """
        The moves each environment's robot does not know to be blocked, from the last reply.

        :return: bool array ``(n_envs, 4)``; all true when the simulator sends no ``action_mask``.
        """
        return self._masks.copy()

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """
        Only ``action_masks`` (what sb3-contrib's MaskablePPO calls) is answered, from the last
        reply; remote environments have no other Python methods.
        """
        if method_name == "action_masks":
            return [self._masks[i].copy() for i in self._get_indices(indices)]
        raise AttributeError(f"cannot call {method_name!r}: the environments live in the simulator")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """Remote environments are never wrapped by gymnasium wrappers."""
        return [False for _ in self._get_indices(indices)]

    # --- helpers --------------------------------------------------------------------

    def _session_settings(self, offset: int) -> dict[str, Any]:
        settings = dict(self.settings)
        if settings["seed"] is not None:
            settings["seed"] = settings["seed"] + offset
        scenarios = settings["scenarios"]
        if scenarios:
            start = offset % len(scenarios)
            settings["scenarios"] = scenarios[start:] + scenarios[:start]
        return settings

    def _map(self, request: Callable[[Any, Any], dict], args: list[Any]) -> list[dict]:
        """Run ``request(session, arg)`` for every session, concurrently when there are several."""
        if self._pool is None:
            return [request(session, arg) for session, arg in zip(self.sessions, args)]
        return list(self._pool.map(request, self.sessions, args))

    def _remember_masks(self, replies: list[dict]) -> None:
        for offset, session, reply in zip(self.offsets, self.sessions, replies):
            mask = reply["info"].get("action_mask")
            if mask is None:
                continue
            if "index" in reply:  # a reset reply names the environments it reset
                self._masks[offset + np.asarray(reply["index"], dtype=np.int64)] = mask
            else:  # a step reply covers the whole session
                self._masks[offset : offset + session.num_envs] = mask

    def _concat(self, parts: list[np.ndarray]) -> np.ndarray:
        dtype = self.observation_space.dtype
        if len(parts) == 1:
            return np.array(parts[0], dtype=dtype)
        return np.concatenate([np.asarray(part, dtype=dtype) for part in parts])

    def _record_final(
        self,
        offset: int,
        final: dict[str, Any],
        infos: list[dict[str, Any]],
        terminated: np.ndarray,
        truncated: np.ndarray,
    ) -> None:
        obs = np.asarray(final["obs"], dtype=self.observation_space.dtype)
        elapsed = round(time.time() - self._t_start, 6)
        for k, local in enumerate(np.asarray(final["index"])):
            g = offset + int(local)
            ended = info_at(final["info"], k)
            info = infos[g]
            info.pop("action_mask", None)  # the step's mask is for the new episode's first state
            info.update(
                position=ended["position"], covered=ended["covered"], collided=ended["collided"], coverable=ended["coverable"]
            )
            info["scenario"] = self.scenarios[g]  # the layout of the episode that ended
            info["terminal_observation"] = obs[k].copy()
            info["TimeLimit.truncated"] = bool(truncated[g] and not terminated[g])
            info["is_success"] = ended["success"]
            info["episode"] = {"r": ended["return"], "l": ended["length"], "t": elapsed}

    def _record_reset(self, offset: int, reset: dict[str, Any], step_info: dict[str, Any]) -> None:
        for k, local in enumerate(np.asarray(reset["index"])):
            g = offset + int(local)
            self.scenarios[g] = reset["scenario"][k]
            start = info_at(step_info, int(local))
            start["scenario"] = self.scenarios[g]
            self.reset_infos[g] = start


class RobotMemoryVecEnv(VecEnvWrapper):
    """A batch of environments on the ``paper`` observation, seen through their robots' memories.

    The wrapped VecEnv autoresets (as SB3's do): for an environment whose episode ended, its
    ``infos[i]["terminal_observation"]`` (the paper's) is recorded as the episode's last step
    and replaced by the memory's observation of it, then the memory restarts from the
    returned observation, the new episode's first. :meth:`action_masks` and
    ``env_method("action_masks")`` give the masks ``MaskablePPO`` reads.

    :param venv: a VecEnv whose observations are the paper's, e.g. a
        :class:`~covrl.trainer.vec_env.RemoteVecEnv` created with ``observation="paper"``.
    :param observation: ``"egocentric"`` or ``"paper"`` (then only the masks are added).
    :param width: grid width (default: ``venv.settings["width"]``).
    :param height: grid height (default: from the settings too).
    :param initial_coverage: the sessions' coverage rule at reset (default: from the settings, else ``"start"``).
    """

    def __init__(
        self,
        venv: VecEnv,
        observation: str = "egocentric",
        width: int | None = None,
        height: int | None = None,
        initial_coverage: str | None = None,
    ) -> None:
        if observation not in ("paper", *AGENT_SIDE_OBSERVATIONS):
            raise ValueError(f"observation {observation!r} is not computed agent-side; choose paper, egocentric or local")
        check_paper_space(venv.observation_space, "the vectorized environment")
        self.memory = RobotMemory(
            venv.num_envs,
            int(setting(venv, "width", width, 9)),
            int(setting(venv, "height", height, 9)),
            str(setting(venv, "initial_coverage", initial_coverage, "start")),
        )
        self.observation = observation
        space = venv.observation_space if observation == "paper" else self.memory.observation_space(observation)
        super().__init__(venv, observation_space=space)
        self.reset_infos = venv.reset_infos  # the same list: the wrapped VecEnv fills it
        self._actions: np.ndarray | None = None

    def reset(self) -> VecEnvObs:
        """Reset every environment; the memories start from the first observations."""
        obs = self.venv.reset()
        self.reset_infos = self.venv.reset_infos
        if self.observation == "paper":
            self.memory.rays[:] = np.asarray(obs)[:, PAPER_RAYS] >= 0.5
        else:
            self.memory.reset(obs)
        return self._observe(obs)

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the actions (the memory needs them) and pass them on."""
        self._actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step, remember what every robot sensed, and restart the memories of ended episodes."""
        assert self._actions is not None, "step_async must be called before step_wait"
        obs, rewards, dones, infos = self.venv.step_wait()
        if self.observation == "paper":  # nothing to remember: the masks are the current rays
            self.memory.rays[:] = np.asarray(obs)[:, PAPER_RAYS] >= 0.5
        else:
            done = np.flatnonzero(dones)
            ended = self.memory.step_autoreset(self._actions, obs, done, [infos[i]["terminal_observation"] for i in done], self.observation)
            for i, remembered in zip(done, ended):
                infos[i]["terminal_observation"] = remembered
        self._actions = None
        masks = self.memory.action_mask()
        for i, info in enumerate(infos):
            if "terminal_observation" not in info:  # an ended episode's info describes its end, not the next start
                info["action_mask"] = masks[i]
        self.reset_infos = self.venv.reset_infos
        return self._observe(obs), rewards, dones, infos

    def action_masks(self) -> np.ndarray:
        """The moves each robot does not know to be blocked, bool ``(num_envs, 4)``."""
        return self.memory.action_mask()

    def has_attr(self, attr_name: str) -> bool:
        """``action_masks`` is answered here; anything else by the wrapped VecEnv."""
        return attr_name == "action_masks" or self.venv.has_attr(attr_name)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """``action_masks`` (what sb3-contrib's MaskablePPO calls) from the memories; other methods go to the wrapped VecEnv."""
        if method_name == "action_masks":
            masks = self.memory.action_mask()
            return [masks[i] for i in self._get_indices(indices)]
        return self.venv.env_method(method_name, *method_args, indices=indices, **method_kwargs)

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        if self.observation == "paper":
            return obs
        return self.memory.observe(self.observation)
