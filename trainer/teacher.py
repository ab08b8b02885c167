"""The imitation's teacher: the ``rollout`` planner labelling the student's states with their best moves.

The teacher sees exactly what the student sees: its map is read back out of the student's
``egocentric`` observation (:func:`covrl.rules.observation.egocentric_memory`), or, for
observations that do not hold it (``local``), out of the environments' robot memories. Labelling
is most of an imitation round's time; with a :class:`~covrl.agents.planner_pool.PlannerPool` the
planner runs in worker processes while the caller steps its environments (:meth:`RolloutTeacher.submit`),
with the same labels.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from covrl.agents.planner_pool import PlannerPool
from covrl.agents.planners import RolloutPlanner
from covrl.agents.robot_map import RobotMap
from covrl.rules.bitgrid import bit_grid
from covrl.rules.observation import egocentric_memory

#: ``covrl imitate --teacher`` choices.
TEACHERS = ("rollout", "privileged")


class RolloutTeacher:
    """The ``rollout`` planner, reading its map out of the student's observations or memories.

    :param width: grid width in cells.
    :param height: grid height in cells.
    :param privileged: give the planner the true layout of each episode (the obstacles the
        robot has not seen yet too) instead of only what the observation holds. The student
        still sees only its observation: it learns which move is best on average over the
        layouts that fit what it has seen ("learning by cheating", Chen et al., 2019).
    :param from_memory: read the map from the environment's robot memories instead of the
        observation (observations that do not hold it, e.g. ``local``).
    :param lookahead: the planner's moves simulated before its base policy
        (:class:`~covrl.agents.planners.RolloutPlanner`; 1 is the ``rollout`` planner).
    :param pool: worker processes to plan in (default: plan in this process).
    """

    def __init__(self, width: int, height: int, privileged: bool = False, from_memory: bool = False,
                 lookahead: int = 1, pool: PlannerPool | None = None) -> None:  # fmt: skip
        self.width, self.height = width, height
        self.privileged = privileged
        self.from_memory = from_memory
        self.grid = bit_grid(width, height)
        self.planner = RolloutPlanner(self.grid, lookahead=lookahead)
        self.pool = pool

    def best_moves(self, obs: np.ndarray, layouts: list[dict[str, Any] | None] | None = None) -> np.ndarray:
        """Boolean ``(k, 4)``: the moves the planner rates best in each of the ``k`` observations.

        :param layouts: the Scenario map of each observation's episode (needed when privileged).
        """
        position, covered, obstacles = egocentric_memory(obs, self.width, self.height)
        return self.submit_on(position, covered, obstacles, layouts)()

    def label(self, env: Any, obs: np.ndarray) -> np.ndarray:
        """The best moves in ``env``'s current states: :meth:`submit`, waited for."""
        return self.submit(env, obs)()

    def submit(self, env: Any, obs: np.ndarray) -> Callable[[], np.ndarray]:
        """Start labelling ``env``'s current states, read from ``obs`` or from its robots' memories (``from_memory``).

        The states are read now, so ``env`` may be stepped before the labels are collected.

        :return: a function returning the boolean ``(num_envs, 4)`` best moves (it waits for the
            pool's workers, if any; without a pool they are computed before this returns).
        """
        if not self.from_memory:
            position, covered, obstacles = egocentric_memory(obs, self.width, self.height)
        else:
            memory = env.memory  # a trainer.vec_env.RobotMemoryVecEnv's
            position, covered, obstacles = memory.position, memory.covered_grid, memory.seen_obstacles
        return self.submit_on(position, covered, obstacles, env.scenarios)

    def submit_on(
        self, position: np.ndarray, covered: np.ndarray, obstacles: np.ndarray, layouts: list[dict[str, Any] | None] | None = None
    ) -> Callable[[], np.ndarray]:
        """:meth:`submit` on robot maps: cells ``(k, 2)``, covered cells and seen obstacles ``(k, height, width)``."""
        if self.privileged:
            if layouts is None or any(layout is None for layout in layouts):
                raise ValueError("a privileged teacher needs the layout of every episode")
            obstacles = np.zeros_like(obstacles)
            for i, layout in enumerate(layouts):
                for x, y in layout["obstacles"]:
                    obstacles[i, y, x] = True
        grid = self.grid
        robots = [(grid.cell(int(position[i][0]), int(position[i][1])), grid.mask_of(covered[i]), grid.mask_of(obstacles[i]))
                  for i in range(len(position))]  # fmt: skip
        if self.pool is not None:
            collect = self.pool.submit(self.width, self.height, self.planner.lookahead, robots)
        else:
            moves = [self.planner.best_moves(RobotMap.from_masks(grid, *robot)) for robot in robots]
            collect = lambda: moves  # noqa: E731 - already computed

        def labels() -> np.ndarray:
            out = np.zeros((len(robots), 4), dtype=bool)
            for i, best in enumerate(collect()):
                out[i, best] = True
            return out

        return labels
