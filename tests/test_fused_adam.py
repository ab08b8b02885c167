"""The fused Adam kernel that covrl asks for by default trains the very same PPO.

Same seed, same layouts, same hyperparameters: one PPO with SB3's plain (for-loop) Adam, one
with the fused kernel that :func:`covrl.trainer.hyperparams.model_kwargs` turns on. Their rollouts
and updates must agree to float rounding, so their parameters end up equal within tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from covrl.agents.checkpoints import algorithm_class
from covrl.sim_server.in_process import InProcessClient
from covrl.trainer.hyperparams import model_kwargs, resolve_hyperparams
from covrl.trainer.vec_env import RemoteVecEnv

SMALL = ["n_steps=64", "batch_size=32", "n_epochs=2"]


def _trained(algo: str, overrides: list[str]) -> tuple[object, dict[str, np.ndarray], dict[str, np.ndarray]]:
    torch.manual_seed(0)
    env = RemoteVecEnv(2, client=InProcessClient(), obstacles=3, seed=7)
    try:
        kwargs = model_kwargs(resolve_hyperparams(algo, overrides=SMALL + overrides))
        model = algorithm_class(algo)("MlpPolicy", env, seed=3, device="cpu", verbose=0, **kwargs)
        before = {k: v.detach().clone().numpy() for k, v in model.policy.state_dict().items()}
        model.learn(total_timesteps=2 * 64 * 3)
        after = {k: v.detach().clone().numpy() for k, v in model.policy.state_dict().items()}
    finally:
        env.close()
    return model, before, after


# The fused kernel does not depend on the algorithm: MaskablePPO (which covrl's long runs of the
# egocentric observation train with it) stands for PPO too, whose long runs use the compiled
# update (tests/test_compiled_update.py) and whose short ones this same kernel.
@pytest.mark.parametrize("algo", ["maskable_ppo"])
def test_fused_adam_gives_the_same_parameters(algo: str) -> None:
    fused, start_fused, end_fused = _trained(algo, [])
    plain, start_plain, end_plain = _trained(
        algo, ["policy_kwargs={net_arch: {pi: [64, 64], vf: [64, 64]}, optimizer_kwargs: {fused: false}}"]
    )
    assert fused.policy.optimizer.defaults["fused"] is True
    assert not plain.policy.optimizer.defaults["fused"]
    for key in start_fused:
        np.testing.assert_array_equal(start_fused[key], start_plain[key])  # same initialisation
    moved = max(float(np.abs(end_fused[k] - start_fused[k]).max()) for k in end_fused)
    assert moved > 1e-3, "training did not change the parameters: the comparison would prove nothing"
    for key in end_fused:
        np.testing.assert_allclose(end_fused[key], end_plain[key], rtol=1e-4, atol=1e-5, err_msg=key)


def test_a2c_keeps_its_rmsprop() -> None:
    """A2C replaces SB3's default optimizer by RMSprop with the paper-era settings: untouched."""
    env = RemoteVecEnv(1, client=InProcessClient(), obstacles=0, seed=0)
    try:
        model = algorithm_class("a2c")("MlpPolicy", env, seed=0, device="cpu", **model_kwargs(resolve_hyperparams("a2c")))
    finally:
        env.close()
    optimizer = model.policy.optimizer
    assert isinstance(optimizer, torch.optim.RMSprop)
    assert optimizer.defaults["alpha"] == 0.99 and optimizer.defaults["eps"] == 1e-5
