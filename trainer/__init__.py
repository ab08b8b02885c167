"""covrl trainer: remote coverage environments for gymnasium / SB3 and the ``covrl train`` job.

``RemoteCoverageEnv`` (one environment, ``gymnasium.Env``), ``CoverageVectorEnv`` (N
environments, ``gymnasium.vector.VectorEnv``) and ``RemoteVecEnv`` (N environments, SB3
``VecEnv``) talk to a covrl simulator over Zenoh. They are imported on first use, so that
``covrl`` commands that never train do not load torch. Importing the package registers the
Gymnasium id ``covrl/Coverage-v0`` (:mod:`covrl.trainer.registration`) when gymnasium is installed.
"""

from __future__ import annotations

from typing import Any

__all__ = ["CoverageVectorEnv", "RemoteCoverageEnv", "RemoteVecEnv", "ENV_ID"]

try:
    from covrl.trainer.registration import ENV_ID, register_envs
except ModuleNotFoundError as exc:  # gymnasium is in the "train" extra
    if exc.name != "gymnasium":
        raise
else:
    register_envs()


def __getattr__(name: str) -> Any:
    if name == "RemoteCoverageEnv":
        from covrl.trainer.remote_env import RemoteCoverageEnv

        return RemoteCoverageEnv
    if name == "CoverageVectorEnv":
        from covrl.trainer.gym_vector import CoverageVectorEnv

        return CoverageVectorEnv
    if name == "RemoteVecEnv":
        from covrl.trainer.vec_env import RemoteVecEnv

        return RemoteVecEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
