"""Suite ``sim``: the simulator core (:class:`~covrl.sim_server.world.CoverageWorld`), no transport.

Random actions with the paper's observation, so episodes end often (collisions with obstacles,
truncation at the episode cap) and autoresets are part of the cost, as in training: on the paper's
9x9 grid, and on 16x16 and 32x32 grids at its higher obstacle density (12%), which cost more per
reset (more cells and obstacle bodies) but not per step.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from covrl.benchmarks.timing import calibrate, repeat_loops, summarise
from covrl.sim_server.settings import WorldSettings
from covrl.sim_server.world import CoverageWorld

ENV_COUNTS = (1, 16, 64, 256)
OBSTACLE_COUNTS = (0, 5)
#: Larger grids (side, obstacles: 12% of the cells) and their environment counts.
LARGE_GRIDS = ((16, 32), (32, 123))
LARGE_ENV_COUNTS = (1, 16, 64)


def make_world(num_envs: int, obstacles: int, seed: int = 0, size: int = 9) -> CoverageWorld:
    """A reset world of ``num_envs`` ``size`` x ``size`` environments with ``obstacles`` random obstacles each."""
    settings = {"num_envs": num_envs, "obstacles": obstacles, "seed": seed, "width": size, "height": size}
    world = CoverageWorld(WorldSettings.from_dict(settings))
    world.reset(seed=seed)
    return world


def random_actions(num_envs: int, count: int, seed: int = 0) -> np.ndarray:
    """``count`` rows of ``num_envs`` uniform actions in 0..3, drawn up front (int64)."""
    return np.random.default_rng(seed).integers(0, 4, size=(count, num_envs), dtype=np.int64)


def bench_world(num_envs: int, obstacles: int, seconds: float, repeats: int, size: int = 9) -> dict[str, Any]:
    """Time ``CoverageWorld.step`` with random actions.

    :param num_envs: environments stepped per call
    :param obstacles: obstacles per layout
    :param size: grid side in cells
    :param seconds: target duration of one timed loop
    :param repeats: timed loops (the figures are medians over them)
    :return: the :func:`~covrl.benchmarks.timing.summarise` figures plus ``num_envs``, ``obstacles`` and ``size``
    """
    world = make_world(num_envs, obstacles, size=size)
    actions = random_actions(num_envs, 4096)

    def step(i: int) -> None:
        world.step(actions[i % len(actions)])

    calls = calibrate(step, seconds)
    result = summarise(repeat_loops(step, calls, repeats), num_envs)
    return {"num_envs": num_envs, "obstacles": obstacles, "size": size, **result}


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Run the ``sim`` suite: every environment count on 9x9 with 0 and 5 obstacles, then the larger grids.

    :param quick: short loops and fewer repeats, one environment on the larger grids (a smoke run, not for the report)
    :return: one result per (size, obstacles, num_envs)
    """
    seconds, repeats = (0.05, 2) if quick else (0.5, 5)
    cases = [(9, obstacles, n) for obstacles in OBSTACLE_COUNTS for n in ENV_COUNTS]
    cases += [(size, obstacles, n) for size, obstacles in LARGE_GRIDS for n in (LARGE_ENV_COUNTS[:1] if quick else LARGE_ENV_COUNTS)]
    return [bench_world(num_envs, obstacles, seconds, repeats, size) for size, obstacles, num_envs in cases]
