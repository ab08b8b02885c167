"""Suite ``gym``: env-steps/s of the three ways other libraries step N environments.

All three step 16 environments with random actions on one local simulator process (5
obstacles, autoresets included):

- ``RemoteVecEnv``: SB3's batched ``VecEnv`` (one request per step);
- ``make_vec``: ``gymnasium.make_vec("covrl/Coverage-v0", num_envs=16)``, the batched
  :class:`~covrl.trainer.gym_vector.CoverageVectorEnv` (one request per step);
- ``SyncVectorEnv``: ``gymnasium.vector.SyncVectorEnv`` over 16 single
  :class:`~covrl.trainer.remote_env.RemoteCoverageEnv` (16 requests per step, plus resets).

The loops alternate, and each figure is the median over the repeats.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from typing import Any, Callable

import gymnasium as gym
import numpy as np

import covrl.trainer  # noqa: F401  (registers covrl/Coverage-v0)
from covrl.benchmarks.timing import median
from covrl.protocol.client import SimClient
from covrl.protocol.local import LocalSimulator
from covrl.trainer.registration import ENV_ID
from covrl.trainer.remote_env import RemoteCoverageEnv
from covrl.trainer.vec_env import RemoteVecEnv

NUM_ENVS = 16
OBSTACLES = 5
KINDS = ("RemoteVecEnv", "make_vec", "SyncVectorEnv")


def _stepper(kind: str, client: SimClient) -> tuple[Callable[[np.ndarray], Any], Callable[[], None]]:
    """A fresh set of ``NUM_ENVS`` environments of ``kind`` over ``client``: ``(step(actions), close())``, reset already."""
    settings = dict(client=client, obstacles=OBSTACLES, seed=0)
    if kind == "RemoteVecEnv":
        vec = RemoteVecEnv(NUM_ENVS, **settings)
        vec.reset()
        return vec.step, vec.close
    if kind == "make_vec":
        env = gym.make_vec(ENV_ID, num_envs=NUM_ENVS, **settings)
    else:
        env = gym.vector.SyncVectorEnv([lambda: RemoteCoverageEnv(**settings) for _ in range(NUM_ENVS)])
    env.reset(seed=0)
    return env.step, env.close


def time_steps(kind: str, client: SimClient, steps: int) -> float:
    """
    Step ``NUM_ENVS`` environments of ``kind`` ``steps`` times with random actions.

    :return: environment steps per second.
    """
    step, close = _stepper(kind, client)
    rng = np.random.default_rng(0)
    actions = rng.integers(4, size=(steps, NUM_ENVS))
    try:
        start = time.perf_counter()
        for row in actions:
            step(row)
        elapsed = time.perf_counter() - start
    finally:
        close()
    return steps * NUM_ENVS / elapsed


def run(quick: bool = False) -> list[dict[str, Any]]:
    """
    Run the ``gym`` suite.

    :param quick: short loops, one repeat (a smoke run, not for the report).
    :return: one row per kind: ``{"kind", "num_envs", "steps_per_s", "repeats", "over_remote_vec_env"}``.
    """
    steps, repeats = (50, 1) if quick else (600, 3)
    runs: dict[str, list[float]] = {kind: [] for kind in KINDS}
    with ExitStack() as stack:
        simulator = stack.enter_context(LocalSimulator(extra_args=("--log-level", "warning")))
        client = stack.enter_context(SimClient(simulator.endpoint, sim_id=simulator.sim_id))
        for _ in range(repeats):
            for kind in KINDS:
                # The single envs step one at a time: a tenth of the loop is enough to time them.
                runs[kind].append(time_steps(kind, client, steps // 10 if kind == "SyncVectorEnv" else steps))
    base = median(runs["RemoteVecEnv"])
    return [
        {
            "kind": kind,
            "num_envs": NUM_ENVS,
            "steps_per_s": median(values),
            "repeats": len(values),
            "over_remote_vec_env": median(values) / base,
        }
        for kind, values in runs.items()
    ]
