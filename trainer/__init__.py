"""covrl trainer: remote coverage environments for gymnasium / SB3 and the ``covrl train`` job.

``RemoteCoverageEnv`` (one environment, ``gymnasium.Env``) and ``RemoteVecEnv`` (N environments,
SB3 ``VecEnv``) talk to a covrl simulator over Zenoh. They are imported on first use, so that
``covrl`` commands that never train do not load torch.
"""

from __future__ import annotations

from typing import Any

__all__ = ["RemoteCoverageEnv", "RemoteVecEnv"]


def __getattr__(name: str) -> Any:
    if name == "RemoteCoverageEnv":
        from trainer.remote_env import RemoteCoverageEnv

        return RemoteCoverageEnv
    if name == "RemoteVecEnv":
        from trainer.vec_env import RemoteVecEnv

        return RemoteVecEnv
    raise AttributeError(f"module 'trainer' has no attribute {name!r}")
