"""Suite ``teacher``: how fast the imitation's teacher labels states, in this process and in a pool.

Labelling is most of a ``covrl imitate`` round's time: the ``rollout`` planner simulates whole
coverages for every move of every state. This suite records, on random 16 x 16 and 24 x 24
layouts (about 6% obstacles), the states a robot passes through when it follows the two-move
planner (16 robots per size, in-process worlds), then times labelling them, robot after robot
as an imitation round does: in this process, and in a :class:`~covrl.agents.planner_pool.PlannerPool`
of 1 and 2 worker processes, each with the one-move (``rollout``) and the two-move planner. Every
way gives the same labels (checked here, and in ``tests/test_planner.py``). Medians over repeats
of ms per state; the speed-up is against the one-move planner in this process. A pool labels
while the caller steps its environments; this suite only waits for it, so it shows the
labelling alone, not that overlap.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from covrl.agents.planner_pool import PlannerPool
from covrl.agents.planners import RolloutPlanner
from covrl.agents.robot_map import RobotMap
from covrl.benchmarks.timing import median
from covrl.rules.bitgrid import bit_grid
from covrl.rules.observation import egocentric_memory
from covrl.sim_server.in_process import InProcessSession

#: (grid side, obstacles): the two largest sizes of the size-free planners' training mix.
GRIDS = ((16, 16), (24, 36))
ROBOTS = 16


def _states(size: int, obstacles: int, steps: int) -> list[list[tuple[int, int, int]]]:
    """Per step, the robot maps (:data:`~covrl.agents.planner_pool.Masks`) of ``ROBOTS`` robots following the two-move planner."""
    session = InProcessSession(num_envs=ROBOTS, obstacles=obstacles, observation="egocentric", seed=size,
                               autoreset=True, width=size, height=size)  # fmt: skip
    grid = bit_grid(size, size)
    planner = RolloutPlanner(grid, lookahead=2)
    obs = session.reset(seed=size)["obs"]
    batches = []
    for _ in range(steps):
        position, covered, seen = egocentric_memory(obs, size, size)
        robots = [RobotMap.from_memory(grid, position[i], covered[i], seen[i]) for i in range(ROBOTS)]
        batches.append([(r.position, r.covered, r.obstacles) for r in robots])
        obs = session.step(np.array([planner.best_moves(r)[0] for r in robots]))["obs"]
    return batches


def _fresh_pool(processes: int) -> PlannerPool:
    """A pool whose workers have started and imported the planner (an empty request answered)."""
    pool = PlannerPool(processes)
    pool.submit(9, 9, 1, [])()
    return pool


def _label(batches: list[list[tuple[int, int, int]]], size: int, lookahead: int, pool: PlannerPool | None) -> tuple[float, list]:
    """Seconds to label every batch in turn (a fresh planner, as a new run starts), and the labels."""
    grid = bit_grid(size, size)
    planner = RolloutPlanner(grid, lookahead=lookahead)
    began, labels = time.perf_counter(), []
    for robots in batches:
        if pool is None:
            labels.append([planner.best_moves(RobotMap.from_masks(grid, *robot)) for robot in robots])
        else:
            labels.append(pool.submit(size, size, lookahead, robots)())
    return time.perf_counter() - began, labels


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Run the ``teacher`` suite.

    :param quick: few states, one repeat (a smoke run, not for the report)
    :return: one row per way: ``{"lookahead", "processes", "states", "repeats", "ms_per_state",
        "speedup"}`` (``processes`` 0: in this process)
    """
    steps, repeats = (4, 1) if quick else (60, 3)
    recorded = {size: _states(size, obstacles, steps) for size, obstacles in GRIDS}
    states = sum(len(batch) for batches in recorded.values() for batch in batches)
    ways = [(lookahead, processes) for lookahead in (1, 2) for processes in (0, 1, 2)]
    seconds: dict[tuple[int, int], list[float]] = {way: [] for way in ways}
    answers: dict[tuple[int, int], list] = {}
    for _ in range(repeats):
        for lookahead, processes in ways:
            total, labels = 0.0, []
            for size, batches in recorded.items():
                if processes:  # fresh planner memos, as in this process: new workers, started before timing
                    with _fresh_pool(processes) as pool:
                        spent, got = _label(batches, size, lookahead, pool)
                else:
                    spent, got = _label(batches, size, lookahead, None)
                total += spent
                labels.append(got)
            seconds[(lookahead, processes)].append(total)
            answers.setdefault((lookahead, processes), labels)
    for lookahead, processes in ways:
        if answers[(lookahead, processes)] != answers[(lookahead, 0)]:
            raise AssertionError(f"the pool of {processes} labelled differently from this process (lookahead {lookahead})")
    base = median(seconds[(1, 0)])
    return [
        {"lookahead": lookahead, "processes": processes, "states": states, "repeats": repeats,
         "ms_per_state": 1000 * median(times) / states, "speedup": base / median(times)}
        for (lookahead, processes), times in seconds.items()
    ]  # fmt: skip
