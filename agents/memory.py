"""The robot's memory, kept on the agent's side from the paper's observation alone.

A simulator need only implement the paper's sensors (PROTOCOL.md section 7: the ``paper``
observation is the position, the eight rays and the covered count). Everything the robot
*remembers* — the cells it has covered and the obstacles its rays have met — follows from that
sequence of observations and the protocol's rules, so an agent keeps it itself:
:class:`RobotMemory` is the batched memory (pure NumPy). It reads paper observations and builds
the ``egocentric`` planes (:func:`covrl.rules.observation.egocentric_observation`, the same code as in
covrl's simulator; ``tests/test_memory.py`` checks them identical step by step), the ``local``
window (:mod:`covrl.agents.local_window`) and the action mask. Its wrappers for gymnasium and SB3 are
:class:`covrl.trainer.memory.RobotMemoryEnv` and :class:`covrl.trainer.vec_env.RobotMemoryVecEnv`.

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
from typing import Sequence

import gymnasium as gym
import numpy as np

from covrl.agents.local_window import LOCAL_SIZE, local_window
from covrl.rules.grid import MOVES
from covrl.rules.observation import PAPER_SIZE, egocentric_observation, egocentric_size, read_paper
from covrl.rules.rays import RAY_DIRECTIONS, RAY_OF_MOVE

#: Observation presets this module computes from the paper's observation (``local``: :mod:`covrl.agents.local_window`).
AGENT_SIDE_OBSERVATIONS = ("egocentric", "local")
#: Observations of the same size on every grid: a policy trained on them plays any grid.
SIZE_FREE_OBSERVATIONS = ("local",)

_MOVES = np.array(MOVES, dtype=np.int32)  # (4, 2) dx, dy per action
_RAYS = np.array(RAY_DIRECTIONS, dtype=np.int32)  # (8, 2) dx, dy per ray
# The ray that looks the way each action moves (E, W, N, S): the robot knows that move is blocked.
_RAY_OF_ACTION = np.array(RAY_OF_MOVE)
_WINDOW = np.arange(3)  # a 3x3 window's offsets in grids padded by one cell


class RobotMemory:
    """The memory of ``num_envs`` robots: their cells, last ray readings, covered cells and seen obstacles.

    Feed it every paper observation of every episode: :meth:`reset` with the first one,
    :meth:`step` with each one after a step (for an episode that ended, its last observation,
    before any autoreset). It then answers :meth:`egocentric` and :meth:`action_mask`.

    Grids are indexed ``[env, y, x]``; ``covered_grid`` and ``seen_obstacles`` are views of
    grids padded by one cell (the border is "off the grid": never covered, never free), the
    attributes :func:`covrl.rules.observation.egocentric_observation` reads, as from a simulator's world.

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
        n, h, w = self.num_envs, self.height, self.width
        self.position = np.zeros((n, 2), dtype=np.int32)
        self.rays = np.zeros((n, 8), dtype=np.int8)
        self._covered = np.zeros((n, h + 2, w + 2), dtype=bool)
        self._obstacles = np.ones((n, h + 2, w + 2), dtype=bool)  # the border counts as an obstacle
        self._obstacles[:, 1:-1, 1:-1] = False
        self._all = np.arange(n)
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
        if not index.size:  # the planes' reshape needs at least one row
            return np.zeros((0, egocentric_size(self.width, self.height)), dtype=np.float32)
        return egocentric_observation(self.position, self.covered_grid, self.seen_obstacles, index)

    def observe(self, observation: str, index: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """The ``observation`` (one of :data:`AGENT_SIDE_OBSERVATIONS`) of robots ``index`` (all when None), ``(k, n)`` float32."""
        if observation == "local":
            index = self._index(index)
            return local_window(self.position[index], self.covered_grid[index], self.seen_obstacles[index])
        return self.egocentric(index)

    def action_mask(self, index: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """Moves not known to hit an obstacle, ``(k, 4)`` bool: the protocol's ``action_mask``."""
        return self.rays[self._index(index)][:, _RAY_OF_ACTION] == 0

    def move_outcomes(self, index: np.ndarray | Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """What each of the four moves would lead to for robots ``index`` (all when None), by the memory's reckoning.

        A move off the grid stays put; a move into an obstacle is not told apart (mask it with
        :meth:`action_mask`). Cells not known to be obstacles count as free, as the planners assume,
        so a count may be one or two too high where the move's window holds an obstacle no ray has met.

        :return: the cells ``(k, 4, 2)`` the moves land on, ``(x, y)``, and the covered counts ``(k, 4)`` after them.
        """
        index = self._index(index)
        here = self.position[index, None, :]  # (k, 1, 2)
        target = here + _MOVES[None]
        landing = np.where(self._on_grid(target)[..., None], target, here)
        ys = landing[..., 1, None] + _WINDOW  # (k, 4, 3): padded rows of each landing's window
        xs = landing[..., 0, None] + _WINDOW
        env = index[:, None, None, None]
        fresh = ~self._covered[env, ys[..., :, None], xs[..., None, :]] & ~self._obstacles[env, ys[..., :, None], xs[..., None, :]]
        return landing, self.covered_count(index)[:, None] + fresh.sum(axis=(2, 3))

    def observation_space(self, observation: str = "egocentric") -> gym.spaces.Box:
        """The gymnasium space of the ``egocentric``, ``local`` (the same on every grid) or ``paper`` observation on this grid."""
        if observation == "local":
            return gym.spaces.Box(-1.0, 1.0, (LOCAL_SIZE,), dtype=np.float32)
        sizes = {"paper": PAPER_SIZE, "egocentric": egocentric_size(self.width, self.height)}
        if observation not in sizes:
            raise ValueError(f"observation {observation!r} is not computed agent-side; choose paper, egocentric or local")
        return gym.spaces.Box(0.0, 1.0, (sizes[observation],), dtype=np.float32)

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
        collided = self._on_grid(target) & (position == old).all(axis=1)
        safe = ~collided
        moved = index[safe]
        self.position[moved] = position[safe]
        self.rays[moved] = rays[safe]
        self._sense(moved)
        self._cover(moved)
        self._check(index, covered)
        return collided

    def step_autoreset(self, actions: np.ndarray, obs: np.ndarray, ended: np.ndarray, last: Sequence[np.ndarray], observation: str) -> np.ndarray:
        """Record one step of every robot in autoresetting environments.

        :param obs: the step's paper observations ``(num_envs, 11)``; for an ended episode, the next one's first.
        :param ended: the robots whose episode ended in this step (indices).
        :param last: their episodes' last paper observations, in the order of ``ended``.
        :param observation: the observation to return for the ended episodes' last states.
        :return: those observations ``(len(ended), ...)``; the ended robots' memories restart from ``obs``.
        """
        ended = np.asarray(ended, dtype=np.int64)
        seen = np.array(obs, dtype=np.float32, copy=True)
        for row, final in zip(ended, last):
            seen[row] = final
        self.step(actions, seen)
        if not ended.size:
            return np.zeros((0, *self.observation_space(observation).shape), dtype=np.float32)
        remembered = self.observe(observation, ended)
        self.reset(np.asarray(obs)[ended], ended)
        return remembered

    # ------------------------------------------------------------------ helpers

    def _index(self, index: np.ndarray | Sequence[int] | None) -> np.ndarray:
        return self._all if index is None else np.asarray(index, dtype=np.int64).reshape(-1)

    def _on_grid(self, cells: np.ndarray) -> np.ndarray:
        """Which ``(..., 2)`` cells ``(x, y)`` lie on the grid, ``(...)`` bool."""
        x, y = cells[..., 0], cells[..., 1]
        return (x >= 0) & (x < self.width) & (y >= 0) & (y < self.height)

    def _read(self, obs: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cells ``(k, 2)``, rays ``(k, 8)`` and covered counts ``(k,)`` of ``k`` paper observations."""
        return read_paper(obs, self.width, self.height, count=k)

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
