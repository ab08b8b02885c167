"""The Gymnasium ids of covrl's environment, registered when the ``trainer`` package is imported.

``gymnasium.make(ENV_ID)`` gives a :class:`covrl.trainer.remote_env.RemoteCoverageEnv` (wrapped in
:class:`covrl.trainer.memory.RobotMemoryEnv` for an observation the agent computes, ``egocentric`` or
``local``: the simulator is then asked for the paper's) and ``gymnasium.make_vec(ENV_ID,
num_envs=N)`` a :class:`covrl.trainer.gym_vector.CoverageVectorEnv` (one batched session per
simulator, not N single environments). Without ``connect`` either
one starts a local simulator process and stops it on ``close()``.
"""

from __future__ import annotations

import gymnasium as gym

ENV_ID = "covrl/Coverage-v0"


def register_envs() -> None:
    """Register :data:`ENV_ID` with Gymnasium (a second call changes nothing)."""
    if ENV_ID in gym.registry:
        return
    gym.register(
        id=ENV_ID,
        entry_point="covrl.trainer.memory:make_coverage_env",
        vector_entry_point="covrl.trainer.gym_vector:CoverageVectorEnv",
        # The simulator truncates episodes itself (max_steps, the grid's rules.episode.episode_cap by default): no TimeLimit wrapper.
        max_episode_steps=None,
    )
