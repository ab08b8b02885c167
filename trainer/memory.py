"""The robot's memory, kept on the agent's side from the paper's observation alone.

A simulator need only implement the paper's sensors (PROTOCOL.md section 7: the ``paper``
observation is the position, the eight rays and the covered count). Everything the robot
*remembers* — the cells it has covered and the obstacles its rays have met — follows from that
sequence of observations and the protocol's rules, so the trainer keeps it itself:

- :class:`RobotMemory` is the batched memory (pure NumPy): it reads paper observations and
  builds the ``egocentric`` planes and the action mask exactly as covrl's simulator does
  (:class:`sim_server.observations.EgocentricObservation` builds the planes from it, the same
  code as in the simulator; ``tests/test_memory.py`` checks them identical step by step);
- :class:`RobotMemoryEnv` is the ``gymnasium.Wrapper`` of one environment (e.g. a
  :class:`~trainer.remote_env.RemoteCoverageEnv` on the ``paper`` preset);
- :class:`trainer.vec_env.RobotMemoryVecEnv` is the SB3 ``VecEnvWrapper`` of a batch (e.g. a
  :class:`~trainer.vec_env.RemoteVecEnv`), autoresets included (it lives beside the VecEnv, so
  that this module needs no SB3);
- :func:`simulator_settings` turns a run's environment settings into what the simulator is
  asked for (the ``paper`` preset where the observation is computed here), and
  :func:`check_presets` checks that the simulator offers it before a session is created.

Both wrappers answer ``action_masks()`` the way sb3-contrib's ``MaskablePPO`` asks for masks.

The rules (PROTOCOL.md section 7) that make the memory exact:

- the robot's cell is the paper observation's scaled position, ``round(x * (width - 1))``;
- a ray reading 1 means an obstacle on the adjacent cell in its direction (E, NE, N, NW, W, SW,
  S, SE); past the grid edge rays read 0;
- a step collided when the robot stayed although its move's target lies on the grid (a move off
  the grid also stays, but is no collision); a collision senses and covers nothing;
- coverage: at reset the start cell (``initial_coverage: window``: its 3x3 window), after each
  step that did not collide the robot's cell and its 8 neighbours, obstacle cells never — every
  cell of the window is one the rays at the robot's cell have just read, so "not a known
  obstacle" is "free" there, and the number of covered cells equals the observation's count.
"""

from __future__ import annotations

import warnings
from types import SimpleNamespace
from typing import Any, Sequence

import gymnasium as gym
import numpy as np

from agents.local_window import LOCAL_SIZE, local_window
from protocol.errors import ProtocolError
from rules.grid import MOVES
from rules.rays import RAY_DIRECTIONS
from sim_server.observations import OBSERVATIONS
from trainer.spaces import to_gym_space

#: Observation presets this module computes from the paper's observation (``local``: :mod:`agents.local_window`).
AGENT_SIDE_OBSERVATIONS = ("egocentric", "local")
#: Length of the paper observation: x, y, eight rays, covered.
PAPER_SIZE = 11
PAPER_RAYS = slice(2, 10)

_MOVES = np.array(MOVES, dtype=np.int32)  # (4, 2) dx, dy per action
_RAYS = np.array(RAY_DIRECTIONS, dtype=np.int32)  # (8, 2) dx, dy per ray
# The ray that looks the way each action moves (E, W, N, S): the robot knows that move is blocked.
_RAY_OF_ACTION = np.array([RAY_DIRECTIONS.index(move) for move in MOVES])
_WINDOW = np.arange(3)  # a 3x3 window's offsets in grids padded by one cell


class RobotMemory:
    """The memory of ``num_envs`` robots: their cells, last ray readings, covered cells and seen obstacles.

    Feed it every paper observation of every episode: :meth:`reset` with the first one,
    :meth:`step` with each one after a step (for an episode that ended, its last observation,
    before any autoreset). It then answers :meth:`egocentric` and :meth:`action_mask`.

    Grids are indexed ``[env, y, x]``; ``covered_grid`` and ``seen_obstacles`` are views of
    grids padded by one cell (the border is "off the grid": never covered, never free), the
    attributes :class:`~sim_server.observations.EgocentricObservation` reads from a world.

    :param num_envs: robots (environments) remembered.
    :param width: grid width in cells.
    :param height: grid height in cells.
    :param initial_coverage: ``"start"`` (the paper) or ``"window"``, as in the session settings.
    """

    def __init__(self, num_envs: int, width: int, height: int, initial_coverage: str = "start") -> None:
        if initial_coverage not in ("start", "window"):
            raise ValueError(f"initial_coverage must be 'start' or 'window', got {initial_coverage!r}")
        if width < 2 or height < 2:
            raise ValueError(f"the grid must be at least 2 x 2 cells, got {width} x {height}")
        self.num_envs, self.width, self.height = int(num_envs), int(width), int(height)
        self.initial_coverage = initial_coverage
        self.settings = SimpleNamespace(width=self.width, height=self.height)  # what EgocentricObservation reads
        n, h, w = self.num_envs, self.height, self.width
        self.position = np.zeros((n, 2), dtype=np.int32)
        self.rays = np.zeros((n, 8), dtype=np.int8)
        self._covered = np.zeros((n, h + 2, w + 2), dtype=bool)
        self._obstacles = np.ones((n, h + 2, w + 2), dtype=bool)  # the border counts as an obstacle
        self._obstacles[:, 1:-1, 1:-1] = False
        self._all = np.arange(n)
        self._egocentric = OBSERVATIONS["egocentric"]
        self._warned = False

    # ------------------------------------------------------------------ views

    @property
    def covered_grid(self) -> np.ndarray:
        """Covered cells, ``(num_envs, height, width)`` bool (a view)."""
        return self._covered[:, 1:-1, 1:-1]

    @property
    def seen_obstacles(self) -> np.ndarray:
        """Obstacles the rays have met, ``(num_envs, height, width)`` bool (a view)."""
        return self._obstacles[:, 1:-1, 1:-1]

    def covered_count(self, index: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """Covered cells per robot, ``(k,)``."""
        return self.covered_grid[self._index(index)].sum(axis=(1, 2))

    def egocentric(self, index: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """The ``egocentric`` observations of robots ``index`` (all when None), ``(k, 3 * (2h-1) * (2w-1))`` float32."""
        index = self._index(index)
        if not index.size:  # the preset's reshape needs at least one row
            return np.zeros((0, 3 * (2 * self.height - 1) * (2 * self.width - 1)), dtype=np.float32)
        return self._egocentric.build(self, index)

    def observe(self, observation: str, index: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """The ``observation`` (one of :data:`AGENT_SIDE_OBSERVATIONS`) of robots ``index`` (all when None), ``(k, n)`` float32."""
        if observation == "local":
            index = self._index(index)
            return local_window(self.position[index], self.covered_grid[index], self.seen_obstacles[index])
        return self.egocentric(index)

    def action_mask(self, index: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """Moves not known to hit an obstacle, ``(k, 4)`` bool: the protocol's ``action_mask``."""
        return self.rays[self._index(index)][:, _RAY_OF_ACTION] == 0

    def observation_space(self, observation: str = "egocentric") -> gym.spaces.Box:
        """The gymnasium space of the ``egocentric``, ``local`` (the same on every grid) or ``paper`` observation on this grid."""
        if observation == "local":
            return gym.spaces.Box(-1.0, 1.0, (LOCAL_SIZE,), dtype=np.float32)
        return to_gym_space(OBSERVATIONS[observation].space(self.settings))

    # ------------------------------------------------------------------ updates

    def reset(self, obs: np.ndarray, index: np.ndarray | Sequence[int] | None = None) -> None:
        """Start new episodes in robots ``index`` (all when None) from their first paper observations ``obs`` ``(k, 11)``."""
        index = self._index(index)
        position, rays, covered = self._read(obs, len(index))
        self._covered[index] = False
        self._obstacles[index, 1:-1, 1:-1] = False
        self.position[index] = position
        self.rays[index] = rays
        self._sense(index)
        if self.initial_coverage == "window":
            self._cover(index)
        else:
            self._covered[index, position[:, 1] + 1, position[:, 0] + 1] = True
        self._check(index, covered)

    def step(self, actions: np.ndarray | Sequence[int], obs: np.ndarray, index: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """Record one step of robots ``index`` (all when None): they took ``actions`` and then observed ``obs`` ``(k, 11)``.

        :return: which of them collided, ``(k,)`` bool (those remember nothing new).
        """
        index = self._index(index)
        actions = np.asarray(actions, dtype=np.int64).reshape(-1)
        position, rays, covered = self._read(obs, len(index))
        if len(actions) != len(index) or ((actions < 0) | (actions >= len(MOVES))).any():
            raise ValueError(f"expected {len(index)} actions in 0..{len(MOVES) - 1}, got {actions.tolist()}")
        old = self.position[index]
        target = old + _MOVES[actions]
        on_grid = (target[:, 0] >= 0) & (target[:, 0] < self.width) & (target[:, 1] >= 0) & (target[:, 1] < self.height)
        collided = on_grid & (position == old).all(axis=1)
        safe = ~collided
        moved = index[safe]
        self.position[moved] = position[safe]
        self.rays[moved] = rays[safe]
        self._sense(moved)
        self._cover(moved)
        self._check(index, covered)
        return collided

    # ------------------------------------------------------------------ helpers

    def _index(self, index: np.ndarray | Sequence[int] | None) -> np.ndarray:
        return self._all if index is None else np.asarray(index, dtype=np.int64).reshape(-1)

    def _read(self, obs: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cells ``(k, 2)``, rays ``(k, 8)`` and covered counts ``(k,)`` of paper observations."""
        obs = np.asarray(obs)
        if obs.shape != (k, PAPER_SIZE):
            raise ValueError(
                f"expected {k} paper observations of {PAPER_SIZE} values (x, y, 8 rays, covered), got shape {obs.shape}"
            )
        position = np.rint(obs[:, :2] * (self.width - 1, self.height - 1)).astype(np.int32)
        if (position < 0).any() or (position[:, 0] >= self.width).any() or (position[:, 1] >= self.height).any():
            raise ValueError(f"a paper observation puts the robot off the {self.width}x{self.height} grid: {obs[:, :2].tolist()}")
        rays = (obs[:, PAPER_RAYS] >= 0.5).astype(np.int8)
        covered = np.rint(obs[:, 10] * (self.width * self.height)).astype(np.int64)
        return position, rays, covered

    def _sense(self, index: np.ndarray) -> None:
        """Remember the obstacles the current rays of robots ``index`` read."""
        if not index.size:
            return
        cells = self.position[index, None, :] + 1 + _RAYS[None]  # (k, 8, 2) in padded coordinates
        env = index[:, None]
        self._obstacles[env, cells[..., 1], cells[..., 0]] |= self.rays[index] == 1

    def _cover(self, index: np.ndarray) -> None:
        """Cover the 3x3 windows of robots ``index`` but the obstacles in them (all sensed: they are the rays' cells)."""
        if not index.size:
            return
        ys = self.position[index, 1, None] + _WINDOW  # padded rows of the window: y - 1 + 1 .. y + 1 + 1
        xs = self.position[index, 0, None] + _WINDOW
        window = (index[:, None, None], ys[:, :, None], xs[:, None, :])
        self._covered[window] |= ~self._obstacles[window]

    def _check(self, index: np.ndarray, covered: np.ndarray) -> None:
        """Warn once when a simulator's covered counts disagree with the memory (it does not follow PROTOCOL.md 7)."""
        if self._warned or not index.size:
            return
        mine = self.covered_grid[index].sum(axis=(1, 2))
        if (mine != covered).any():
            self._warned = True
            k = int(np.flatnonzero(mine != covered)[0])
            warnings.warn(
                f"the simulator says robot {int(index[k])} covered {int(covered[k])} cells, its memory by the rules of "
                f"PROTOCOL.md section 7 says {int(mine[k])}: the egocentric observation and the action mask may not "
                "match what the simulator simulates",
                RuntimeWarning,
                stacklevel=3,
            )


def simulator_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """The settings to ask the simulator for: the ``paper`` preset where the observation is computed agent-side.

    :param settings: environment settings (:func:`trainer.remote_env.env_settings`), with the
        observation the policy sees.
    :return: a copy, ``observation`` replaced by ``"paper"`` when it is one of :data:`AGENT_SIDE_OBSERVATIONS`.
    """
    out = dict(settings)
    if out.get("observation", "paper") in AGENT_SIDE_OBSERVATIONS:
        out["observation"] = "paper"
    return out


def check_presets(client: Any, settings: dict[str, Any]) -> None:
    """
    Check that the simulator offers the presets ``settings`` ask for, before creating a session.

    :param client: a :class:`~protocol.client.SimClient` (its ``hello`` reply lists the presets); a
        client without one (an in-process stand-in) is not checked.
    :param settings: ``create`` settings; ``observation`` and ``reward`` default to ``"paper"``.
    :raises ProtocolError: ``invalid_settings`` naming the missing preset and what the simulator offers.
    """
    presets = (getattr(client, "hello", None) or {}).get("presets")
    if not isinstance(presets, dict):
        return
    sim = getattr(client, "sim_id", "") or "?"
    for kind in ("observation", "reward"):
        wanted = settings.get(kind) or "paper"
        offered = presets.get(kind)
        if isinstance(offered, list) and wanted not in offered:
            raise ProtocolError(
                "invalid_settings",
                f"simulator {sim} has no {kind} preset {wanted!r}: it offers {', '.join(map(str, offered)) or 'none'}",
            )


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


class RobotMemoryEnv(gym.Wrapper):
    """One environment on the ``paper`` observation, seen through the robot's memory.

    The observation becomes ``observation`` (``"egocentric"``: the robot-centred planes of its
    memory; ``"paper"``: unchanged), ``info["action_mask"]`` and :meth:`action_masks` the moves
    its rays do not show blocked (what ``MaskablePPO`` reads).

    :param env: an environment whose observations are the paper's, e.g. a
        :class:`~trainer.remote_env.RemoteCoverageEnv` created with ``observation="paper"``.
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
