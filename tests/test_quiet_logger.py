"""``quiet_logger``: a ``learn`` with it leaves nothing in the temporary directory; SB3's own logger does."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from stable_baselines3 import A2C

from covrl.sim_server.in_process import InProcessClient
from covrl.trainer.training_log import quiet_logger
from covrl.trainer.vec_env import RemoteVecEnv


def _learn_a2c(quiet: bool) -> None:
    env = RemoteVecEnv(1, client=InProcessClient(), obstacles=5, seed=0)
    try:
        model = A2C("MlpPolicy", env, n_steps=5, seed=0, device="cpu", verbose=0)
        if quiet:
            model.set_logger(quiet_logger())
        model.learn(total_timesteps=10)
        assert model.num_timesteps == 10
    finally:
        env.close()


@pytest.mark.parametrize("quiet", [True, False])
def test_learn_leaves_the_temporary_directory_empty_only_with_quiet_logger(
    quiet: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("SB3_LOGDIR", raising=False)  # the suite's conftest points it elsewhere
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    _learn_a2c(quiet)
    made = sorted(path.name for path in tmp_path.glob("SB3-*"))  # (torch may cache there too)
    if quiet:
        assert made == []
    else:  # the control: SB3's default logger makes its SB3-<time> folder
        assert len(made) == 1, made
