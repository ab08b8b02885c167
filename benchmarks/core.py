"""Suite ``sim``: the simulator core (:class:`~sim_server.world.CoverageWorld`), no transport.

Random actions on 9x9 grids with the paper's observation, so episodes end often (collisions
with obstacles, truncation at 500 steps) and autoresets are part of the cost, as in training.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from benchmarks.timing import calibrate, repeat_loops, summarise
from sim_server.settings import WorldSettings
from sim_server.world import CoverageWorld

ENV_COUNTS = (1, 16, 64, 256)
OBSTACLE_COUNTS = (0, 5)


def make_world(num_envs: int, obstacles: int, seed: int = 0) -> CoverageWorld:
    """A reset world of ``num_envs`` 9x9 environments with ``obstacles`` random obstacles each."""
    world = CoverageWorld(WorldSettings.from_dict({"num_envs": num_envs, "obstacles": obstacles, "seed": seed}))
    world.reset(seed=seed)
    return world


def random_actions(num_envs: int, count: int, seed: int = 0) -> np.ndarray:
    """``count`` rows of ``num_envs`` uniform actions in 0..3, drawn up front (int64)."""
    return np.random.default_rng(seed).integers(0, 4, size=(count, num_envs), dtype=np.int64)


def bench_world(num_envs: int, obstacles: int, seconds: float, repeats: int) -> dict[str, Any]:
    """Time ``CoverageWorld.step`` with random actions.

    :param num_envs: environments stepped per call
    :param obstacles: obstacles per layout
    :param seconds: target duration of one timed loop
    :param repeats: timed loops (the figures are medians over them)
    :return: the :func:`~benchmarks.timing.summarise` figures plus ``num_envs`` and ``obstacles``
    """
    world = make_world(num_envs, obstacles)
    actions = random_actions(num_envs, 4096)

    def step(i: int) -> None:
        world.step(actions[i % len(actions)])

    calls = calibrate(step, seconds)
    result = summarise(repeat_loops(step, calls, repeats), num_envs)
    return {"num_envs": num_envs, "obstacles": obstacles, **result}


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Run the ``sim`` suite: every environment count with 0 and 5 obstacles.

    :param quick: short loops and fewer repeats (a smoke run, not for the report)
    :return: one result per (obstacles, num_envs)
    """
    seconds, repeats = (0.05, 2) if quick else (0.5, 5)
    return [
        bench_world(num_envs, obstacles, seconds, repeats)
        for obstacles in OBSTACLE_COUNTS
        for num_envs in ENV_COUNTS
    ]
