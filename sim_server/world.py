"""The coverage world: N environments of the paper's grid, stepped together.

This is the simulator core, with no transport. The server encodes what :meth:`CoverageWorld.reset`
and :meth:`CoverageWorld.step` return and adds nothing; their maps are the ``reset`` and ``step``
replies of PROTOCOL.md sections 4.3 and 4.4.

**Action space**: ``Discrete(4)``: 0 east (x+1), 1 west (x-1), 2 north (y+1), 3 south (y-1).

**Observation space**: set by the observation preset (:mod:`covrl.sim_server.observations`); the
default, ``paper``, is ``Box(0, 1, (11,), float32)``: position, eight ray readings, covered count.

**Rewards**: set by the reward preset (:mod:`covrl.rules.reward`); the default, ``paper``, is
``-0.1`` per step, ``+0.1`` per newly covered cell, ``-10`` for a collision or ``+0.01`` for a
safe move, and ``+10`` on completing the coverage.

**Starting state**: a layout from the scenario list or the paper's random rule (uniform start
with a free neighbour, then uniform distinct obstacles); the start cell is covered (with
``initial_coverage="window"``, its 3x3 window).

**Episode end**: terminated on a collision (the robot stays) or when every coverable free cell
is covered (success); truncated after ``max_steps`` steps. A move off the grid leaves the robot in
place and is not a collision. After every non-colliding step the robot's cell and its eight
neighbours are covered.

**Arguments**: a :class:`~covrl.sim_server.settings.WorldSettings`.

Physics: each environment has a pymunk space (:class:`~covrl.sim_server.physics.CellPhysics`). Moves
are checked with a pymunk sweep of the robot's body and the sensors are pymunk ray queries.
The world is static within an episode, so the eight readings of a cell are queried once per
episode, the first time the robot stands on it, and remembered until the next reset; so is the
outcome of each move from each cell, swept the first time it is tried. The robot's body is
placed on its cell when its rays are cast (nothing else reads the body's position).
"""

from __future__ import annotations

import reprlib

import numpy as np

from covrl.protocol.errors import ProtocolError
from covrl.protocol.spaces import discrete
from covrl.rules.grid import MOVES
from covrl.rules.rays import RAY_DIRECTIONS, RAY_OF_MOVE
from covrl.rules.reward import REWARDS
from covrl.rules.scenarios import Scenario, coverable_mask, random_layout
from covrl.sim_server.observations import OBSERVATIONS
from covrl.sim_server.physics import CellPhysics
from covrl.sim_server.settings import WorldSettings

_MOVES = np.array(MOVES, dtype=np.int32)  # (4, 2) dx, dy per action
# The ray that looks the way each action moves (E, W, N, S) — the robot knows that move is blocked.
_RAY_OF_ACTION = np.array(RAY_OF_MOVE)
# Offsets of a 3x3 window (dy, dx), applied to grids padded by one cell.
_WINDOW_DY, _WINDOW_DX = (a.ravel() for a in np.mgrid[-1:2, -1:2])
_RAY_OFFSETS = np.array(RAY_DIRECTIONS)  # (8, 2) dx, dy per ray
# Outcomes of a move in the per-episode move memory.
_UNKNOWN, _FREE, _BLOCKED, _OFF_GRID = -1, 0, 1, 2


def _fresh_move_memory(width: int, height: int) -> np.ndarray:
    """The move memory of a new episode, ``(height, width, 4)``: off-grid moves known, the rest unknown."""
    y, x = np.mgrid[0:height, 0:width]
    tx, ty = x[..., None] + _MOVES[:, 0], y[..., None] + _MOVES[:, 1]
    inside = (tx >= 0) & (tx < width) & (ty >= 0) & (ty < height)
    return np.where(inside, _UNKNOWN, _OFF_GRID).astype(np.int8)


def _list_of_ints(values: list, low: int, high: int, code: str, what: str) -> np.ndarray:
    """A list from the wire whose items must all be integers in ``low..high``, as an int64 array.

    Booleans, floats (even integral ones such as 2.0), strings and nested lists are refused:
    PROTOCOL.md 1.3 takes a list of integers as an Array would be taken, nothing looser.

    :raises ProtocolError: ``code``, with ``what`` and the first offending item.
    """
    for position, value in enumerate(values):
        # np.integer: in-process callers pass lists of NumPy integers (the wire only has int).
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
            raise ProtocolError(code, f"{what}; item {position} is {reprlib.repr(value)}")
    return np.array(values, dtype=np.int64)


class CoverageWorld:
    """N independent environments of the coverage world, reset and stepped in batches.

    :param settings: the session's settings (grid, layouts, presets, episode cap, seed).
    """

    def __init__(self, settings: WorldSettings) -> None:
        self.settings = settings
        self.num_envs = n = settings.num_envs
        h, w = settings.height, settings.width
        self._observation = OBSERVATIONS[settings.observation]
        self._reward = REWARDS[settings.reward]
        self.observation_space = self._observation.space(settings)
        self.action_space = discrete(len(MOVES))
        self._rng = np.random.default_rng(settings.seed)
        self._next_scenario = 0
        self._physics = [CellPhysics(w, h) for _ in range(n)]
        self._env_index = np.arange(n)

        # Per-environment state. Grids are indexed [env, y, x]; the padded ones have a one-cell
        # border (never free, never covered) so that 3x3 windows need no bounds checks.
        self.scenarios: list[Scenario | None] = [None] * n
        self.position = np.zeros((n, 2), dtype=np.int32)
        self.sensors = np.zeros((n, 8), dtype=np.int8)
        self.covered = np.zeros(n, dtype=np.int32)  # covered free cells
        self.coverable = np.zeros(n, dtype=np.int32)
        self.steps = np.zeros(n, dtype=np.int32)
        self.episode_return = np.zeros(n, dtype=np.float64)
        self.collided = np.zeros(n, dtype=bool)
        self.last_reward = np.zeros(n, dtype=np.float32)  # reward of the last step (for the stream)
        self.last_done = np.zeros(n, dtype=bool)  # the last step ended the episode (for the stream)
        self.ended = np.ones(n, dtype=bool)  # no episode running (before the first reset)
        self._free_padded = np.zeros((n, h + 2, w + 2), dtype=bool)
        self._covered_padded = np.zeros((n, h + 2, w + 2), dtype=bool)
        # Flat views of the padded grids, and the flat offsets of a 3x3 window in them: the
        # coverage update of a step is then one gather and one scatter for all environments.
        self._free_flat = self._free_padded.reshape(-1)
        self._covered_flat = self._covered_padded.reshape(-1)
        self._window_offsets = _WINDOW_DY * (w + 2) + _WINDOW_DX
        self._env_cells = np.arange(n) * ((h + 2) * (w + 2))  # flat index of each env's [0, 0]
        self.obstacles = np.zeros((n, h, w), dtype=bool)  # the truth; only frames use it
        self.seen_obstacles = np.zeros((n, h, w), dtype=bool)  # obstacles a ray has met
        self._visited = np.zeros((n, h, w), dtype=bool)  # cells the robot stood on this episode
        self._ray_memory = np.full((n, h, w, 8), -1, dtype=np.int8)  # -1: cell not sensed this episode
        self._new_episode_moves = _fresh_move_memory(w, h)
        self._move_memory = np.empty((n, h, w, 4), dtype=np.int8)  # [env, y, x, action]: _FREE, ...
        self.total_steps = 0
        self.episodes = 0
        self._ahead: tuple[CoverageWorld, dict] | None = None  # the last lookahead's branches and reply

    # ------------------------------------------------------------------ views

    @property
    def covered_grid(self) -> np.ndarray:
        """Covered free cells, ``(N, height, width)`` bool (a view)."""
        return self._covered_padded[:, 1:-1, 1:-1]

    def action_mask(self, index: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Moves not known to hit an obstacle, ``(k, 4)`` bool, from the current ray readings."""
        return self.sensors[index][:, _RAY_OF_ACTION] == 0

    # ------------------------------------------------------------------ reset

    def reset(self, seed: int | None = None, index: list[int] | np.ndarray | None = None) -> dict:
        """Start new episodes in environments ``index`` (all when None).

        :param seed: re-seed the layout generator first (same seed, same layouts).
        :return: the ``reset`` reply of PROTOCOL.md 4.3: ``obs``, ``info`` (position, covered,
            collided, coverable, scenario list, action_mask) and ``index``; with the
            ``lookahead`` setting also ``lookahead`` (:meth:`lookahead`).
        :raises ProtocolError: ``bad_request`` when ``index`` names no environment of the session.
        """
        self._ahead = None
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._next_scenario = 0
        index = self._check_index(index)
        for i in index:
            self._start_episode(int(i), self._draw_scenario())
        reply = {
            "obs": self._observation.build(self, index),
            "info": {**self._info(index), "coverable": self.coverable[index], "scenario": self._scenario_dicts(index)},
            "index": index.astype(np.int32),
        }
        if self.settings.lookahead:
            reply["lookahead"] = self.lookahead()
        return reply

    def _check_index(self, index: list[int] | np.ndarray | None) -> np.ndarray:
        if index is None:
            return self._env_index.copy()
        what = f"reset field 'index' must be null or a non-empty list or Array of distinct environments in 0..{self.num_envs - 1}"
        if isinstance(index, list):
            index = _list_of_ints(index, 0, self.num_envs - 1, "bad_request", what)
        if index.ndim != 1 or index.size == 0 or not np.issubdtype(index.dtype, np.integer):
            raise ProtocolError("bad_request", what)
        if index.min() < 0 or index.max() >= self.num_envs or len(np.unique(index)) != len(index):
            raise ProtocolError("bad_request", what)
        return index.astype(np.int64)

    def _draw_scenario(self) -> Scenario:
        s = self.settings
        if s.scenarios is not None:
            scenario = s.scenarios[self._next_scenario % len(s.scenarios)]
            self._next_scenario += 1
            return scenario
        return random_layout(self._rng, s.width, s.height, s.obstacle_count(self._rng), completable=s.completable)

    def _start_episode(self, i: int, scenario: Scenario) -> None:
        obstacles = scenario.obstacle_grid()
        x, y = scenario.start
        self.scenarios[i] = scenario
        self.obstacles[i] = obstacles
        self._free_padded[i, 1:-1, 1:-1] = ~obstacles
        self.coverable[i] = int(coverable_mask(obstacles, scenario.start).sum())
        self._physics[i].load(scenario.obstacles, scenario.start)
        self._ray_memory[i] = -1
        self._move_memory[i] = self._new_episode_moves
        self.seen_obstacles[i] = False
        self._visited[i] = False
        self._covered_padded[i] = False
        if self.settings.initial_coverage == "window":
            self._covered_padded[i, y : y + 3, x : x + 3] = self._free_padded[i, y : y + 3, x : x + 3]
        else:
            self._covered_padded[i, y + 1, x + 1] = True
        self.position[i] = (x, y)
        self._sense(np.array([i]))
        self.covered[i] = int(self._covered_padded[i].sum())
        self.steps[i] = 0
        self.episode_return[i] = 0.0
        self.collided[i] = False
        self.ended[i] = False
        self.last_reward[i] = 0.0
        self.episodes += 1

    # ------------------------------------------------------------------ step

    def step(self, actions: np.ndarray) -> dict:
        """Step every environment once with ``actions[i]`` for environment i.

        :param actions: integer array of shape ``(num_envs,)``, values in 0..3.
        :return: the ``step`` reply of PROTOCOL.md 4.4: ``obs``, ``reward``, ``terminated``,
            ``truncated``, ``info`` (position, covered, collided, action_mask), ``final`` and ``reset``;
            with the ``lookahead`` setting also ``lookahead`` (:meth:`lookahead`).
        :raises ProtocolError: ``wrong_action_count``, ``invalid_action`` or ``needs_reset``;
            the world is unchanged then.
        """
        actions = self._check_actions(actions)
        ahead, self._ahead = self._ahead, None
        reply, completed = self._commit(ahead, actions) if ahead is not None else self._advance(actions)
        done = (reply["terminated"] | reply["truncated"]).nonzero()[0]
        if done.size:
            reply["final"] = self._final(done, reply["obs"][done], completed[done])
            if self.settings.autoreset:
                reply["reset"] = self._autoreset(done, reply)
            else:
                self.ended[done] = True
        if self.settings.lookahead:
            reply["lookahead"] = self.lookahead()
        return reply

    def lookahead(self) -> dict:
        """What the next step would return for each action, every environment alike (PROTOCOL.md 4.7).

        Entry ``[a, i]`` of each array is what a step would give environment ``i`` for action
        ``a``: the step reply's ``obs``, ``reward``, ``terminated``, ``truncated`` and ``info``
        fields, as they would be before an autoreset (for a branch that ends the episode, its last
        state). The world is left as it was; only the per-episode memories of ray readings and
        move outcomes (which a later step would fill with the same values) keep what was swept.
        The next :meth:`step` commits the branches of its actions instead of stepping again.

        :return: ``{"obs": (4, N, *obs_shape), "reward", "terminated", "truncated": (4, N),
            "info": {"position": (4, N, 2), "covered", "collided": (4, N), "action_mask": (4, N, 4)}}``
        """
        k, n = len(MOVES), self.num_envs
        branches = self._branches(k)
        reply = branches._advance(np.repeat(np.arange(k, dtype=np.int64), n))[0]
        self._ahead = (branches, reply)
        # What the branches swept is what later steps would sweep: keep it (-1, unknown, is the least value).
        for memory in ("_ray_memory", "_move_memory"):
            np.max(getattr(branches, memory).reshape(k, *getattr(self, memory).shape), axis=0, out=getattr(self, memory))
        def by_action(value: np.ndarray) -> np.ndarray:  # entry [a * n + i] -> [a, i]
            return value.reshape(k, n, *value.shape[1:])

        lookahead = {key: by_action(reply[key]) for key in ("obs", "reward", "terminated", "truncated")}
        lookahead["info"] = {key: by_action(value) for key, value in reply["info"].items()}
        return lookahead

    # The per-environment arrays a step reads or changes.
    _ENV_STATE = ("position", "sensors", "covered", "coverable", "steps", "episode_return", "collided", "last_reward",
                  "last_done", "seen_obstacles", "_visited", "_ray_memory", "_move_memory", "_free_padded", "_covered_padded")

    def _branches(self, k: int) -> CoverageWorld:
        """A world of ``k`` copies of these environments (copy ``j`` holds environments ``j*N .. j*N+N-1``),
        sharing their physics: one batched step of it computes ``k`` branches for the price of
        about one step (with few environments NumPy's cost is per call, not per element)."""
        branches = object.__new__(CoverageWorld)
        branches.settings, branches._observation, branches._reward = self.settings, self._observation, self._reward
        branches.num_envs = k * self.num_envs
        branches._physics = self._physics * k
        branches._env_index = np.arange(branches.num_envs)
        for name in self._ENV_STATE:
            setattr(branches, name, np.concatenate([getattr(self, name)] * k))
        branches._free_flat = branches._free_padded.reshape(-1)
        branches._covered_flat = branches._covered_padded.reshape(-1)
        branches._window_offsets = self._window_offsets
        branches._env_cells = np.arange(branches.num_envs) * self._free_padded[0].size
        branches.total_steps = 0
        return branches

    # What a commit copies back: the per-environment state but the memories (a lookahead keeps every branch's sweep in those).
    _STEP_STATE = tuple(name for name in _ENV_STATE if name not in ("_ray_memory", "_move_memory"))

    def _commit(self, ahead: tuple[CoverageWorld, dict], actions: np.ndarray) -> tuple[dict, np.ndarray]:
        """:meth:`_advance` from the lookahead's branches: environment i takes the state and the
        reply of its branch ``actions[i]``, which the lookahead computed from this very state."""
        branches, branch_reply = ahead
        rows = actions * self.num_envs + self._env_index
        for name in self._STEP_STATE:
            getattr(self, name)[...] = getattr(branches, name)[rows]  # in place: the flat views stay valid
        self.total_steps += self.num_envs
        reply = {key: branch_reply[key][rows] for key in ("obs", "reward", "terminated", "truncated")}
        reply["info"] = {key: value[rows] for key, value in branch_reply["info"].items()}
        reply["final"] = reply["reset"] = None
        return reply, ~self.collided & (self.covered == self.coverable)

    def _advance(self, actions: np.ndarray) -> tuple[dict, np.ndarray]:
        """Step every environment with checked ``actions``; no episode is ended or reset here.

        :return: the step reply with ``final`` and ``reset`` still null, and which environments
            completed their coverage.
        """
        n = self.num_envs

        # Moves: off-grid moves stay put; the rest are swept through pymunk (once per episode).
        outcome = self._move_memory[self._env_index, self.position[:, 1], self.position[:, 0], actions]
        unknown = (outcome == _UNKNOWN).nonzero()[0]
        # Python ints for pymunk: arithmetic on NumPy scalars is several times slower.
        for i, (x, y), a in zip(unknown.tolist(), self.position[unknown].tolist(), actions[unknown].tolist()):
            dx, dy = MOVES[a]
            blocked = self._physics[i].move_blocked(x, y, dx, dy)
            outcome[i] = self._move_memory[i, y, x, a] = _BLOCKED if blocked else _FREE
        collided = outcome == _BLOCKED
        moves = (outcome == _FREE).nonzero()[0]
        self.position[moves] += _MOVES[actions[moves]]

        # Sensing and coverage for every environment that did not collide.
        safe = (~collided).nonzero()[0]
        self._sense(safe)
        gained = np.zeros(n, dtype=np.int32)
        if safe.size:
            # Flat indices of the 3x3 windows in the padded grids, shape (k, 9).
            centre = self._env_cells[safe] + (self.position[safe, 1] + 1) * (self.settings.width + 2) + self.position[safe, 0] + 1
            window = centre[:, None] + self._window_offsets
            free = self._free_flat[window]
            covered = self._covered_flat[window]
            gained[safe] = (free > covered).sum(axis=1)  # free and not yet covered
            self._covered_flat[window] = free | covered
        self.covered += gained

        completed = ~collided & (self.covered == self.coverable)
        reward = self._reward(gained, collided, completed)
        self.steps += 1
        self.episode_return += reward
        self.collided[:] = collided
        self.total_steps += n
        terminated = collided | completed
        truncated = ~terminated & (self.steps >= self.settings.max_steps)
        self.last_reward[:] = reward  # copies: resets below must not touch the reply's arrays
        self.last_done[:] = terminated | truncated

        reply = {
            "obs": self._observation.build(self, self._env_index),
            "reward": reward,
            "terminated": terminated,
            "truncated": truncated,
            "info": self._info(self._env_index),
            "final": None,
            "reset": None,
        }
        return reply, completed

    def _check_actions(self, actions: list | np.ndarray) -> np.ndarray:
        """The actions of a step as int64, checked in the order of PROTOCOL.md 4.4:
        ``wrong_action_count``, then ``invalid_action``, then ``needs_reset``."""
        if isinstance(actions, list):  # a list of lists is two-dimensional, like an Array of shape [n, m]
            count = None if actions and all(isinstance(a, list) for a in actions) else len(actions)
        else:
            count = actions.shape[0] if actions.ndim == 1 else None
        if count is None:
            raise ProtocolError(
                "wrong_action_count",
                f"step field 'actions' must be one-dimensional, one action per environment ({self.num_envs}); "
                f"got {'a list of lists' if isinstance(actions, list) else f'shape {list(actions.shape)}'}",
            )
        if count != self.num_envs:
            raise ProtocolError(
                "wrong_action_count",
                f"the session has {self.num_envs} environments, the step sent {count} actions; send one per environment",
            )
        space = f"actions are integers in Discrete({len(MOVES)}) (0 east, 1 west, 2 north, 3 south)"
        if isinstance(actions, list):
            checked = _list_of_ints(actions, 0, len(MOVES) - 1, "invalid_action", f"step field 'actions': {space}")
        elif actions.dtype.kind not in "iu":  # signed or unsigned integers
            raise ProtocolError("invalid_action", f"step field 'actions' must hold integers, got dtype {actions.dtype}; {space}")
        else:
            checked = actions.astype(np.int64)
            # One test for both bounds: a value in 0..3 has no bit outside 0b11 (a negative one has,
            # and so has an unsigned one too large for int64, which wraps to a negative).
            if (checked & ~(len(MOVES) - 1)).any():
                bad = np.flatnonzero((actions < 0) | (actions >= len(MOVES)))
                raise ProtocolError(
                    "invalid_action", f"action {int(actions[bad[0]])} of environment {int(bad[0])} is outside the space: {space}"
                )
        if self.ended.any():
            ended = np.flatnonzero(self.ended)
            raise ProtocolError(
                "needs_reset",
                f"environment(s) {ended[:8].tolist()} have no running episode; send reset first",
            )
        return checked

    def _sense(self, index: np.ndarray) -> None:
        """Update the ray readings of environments ``index`` at their current cells."""
        if not index.size:
            return
        x, y = self.position[index, 0], self.position[index, 1]
        readings = self._ray_memory[index, y, x]
        unsensed = (readings[:, 0] < 0).nonzero()[0]  # cells whose rays were never cast this episode
        for k, i, cx, cy in zip(unsensed.tolist(), index[unsensed].tolist(), x[unsensed].tolist(), y[unsensed].tolist()):
            physics = self._physics[i]
            physics.place_robot(cx, cy)
            readings[k] = self._ray_memory[i, cy, cx] = physics.sense()
        self.sensors[index] = readings
        first = (~self._visited[index, y, x]).nonzero()[0]  # first visit of the cell this episode
        if not first.size:
            return  # cells already visited: their obstacles are already in seen_obstacles
        self._visited[index[first], y[first], x[first]] = True
        # Remember obstacles the rays met (for memory-based observations and the stream).
        hit_env, hit_ray = np.nonzero(readings[first] == 1)
        if hit_env.size:
            hit_env = first[hit_env]
            directions = _RAY_OFFSETS[hit_ray]
            self.seen_obstacles[index[hit_env], y[hit_env] + directions[:, 1], x[hit_env] + directions[:, 0]] = True

    def _info(self, index: np.ndarray) -> dict:
        # Indexing with an integer array already copies.
        return {
            "position": self.position[index],
            "covered": self.covered[index],
            "collided": self.collided[index],
            "action_mask": self.action_mask(index),
        }

    def _final(self, done: np.ndarray, obs: np.ndarray, completed: np.ndarray) -> dict:
        return {
            "index": done.astype(np.int32),
            "obs": obs,
            "info": {
                "position": self.position[done].copy(),
                "covered": self.covered[done].copy(),
                "collided": self.collided[done].copy(),
                "coverable": self.coverable[done].copy(),
                "success": completed,
                "length": self.steps[done].copy(),
                "return": self.episode_return[done].astype(np.float32),
            },
        }

    def _autoreset(self, done: np.ndarray, reply: dict) -> dict:
        for i in done:
            self._start_episode(int(i), self._draw_scenario())
        reply["obs"][done] = self._observation.build(self, done)
        for key, value in self._info(done).items():
            reply["info"][key][done] = value
        return {"index": done.astype(np.int32), "scenario": self._scenario_dicts(done)}

    def _scenario_dicts(self, index: np.ndarray) -> list[dict]:
        return [self.scenarios[i].to_dict() for i in index]

    # ------------------------------------------------------------------ stream

    def frame(self, kind: str, index: np.ndarray | None = None) -> dict:
        """A stream Frame (PROTOCOL.md section 6) of environments ``index`` (all when None), without ``stream``/``seq``.

        ``grid`` codes: 0 uncovered free, 1 covered free, 2 obstacle not yet sensed, 3 sensed obstacle.
        """
        index = self._env_index if index is None else np.asarray(index)
        grid = self.covered_grid[index].astype(np.uint8)
        grid[self.obstacles[index]] = 2
        grid[self.seen_obstacles[index]] = 3
        return {
            "kind": kind,
            "index": index.astype(np.int32),
            "position": self.position[index].copy(),
            "covered": self.covered[index].copy(),
            "coverable": self.coverable[index].copy(),
            "steps": self.steps[index].copy(),
            "reward": self.last_reward[index].copy(),
            "done": self.last_done[index].copy(),
            "grid": grid,
            "obs": self._observation.build(self, index),
        }
