"""The compiled PPO and A2C updates (trainer/compiled_update.py, compiled_a2c_update.py) are SB3's: same seed, same data, same parameters.

Each case trains from the same seed on the same layouts in this process: with SB3's
``PPO.train()``, with the compiled minibatch step, and with the step switched off. Rollouts
depend on the parameters, so after three updates the runs agree only if every update did; the
random generators must end in the same state too (the compiled update draws SB3's minibatch
permutations, no more, no fewer), and so must Adam's state, which checkpoints carry.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.logger import Logger
from torch._dynamo.utils import counters

from covrl.sim_server.in_process import InProcessClient
from covrl.trainer import compiled_update
from covrl.trainer.compiled_a2c_update import CompiledA2CUpdate
from covrl.trainer.compiled_update import CompiledPPOUpdate, compiled_update_class, worth_compiling
from covrl.trainer.hyperparams import model_kwargs, resolve_hyperparams
from covrl.trainer.overlap import OverlappedA2C, OverlappedPPO
from covrl.trainer.vec_env import RemoteVecEnv

SMALL = ["n_steps=64", "batch_size=32", "n_epochs=3"]


class _Recorder(Logger):
    """SB3's logger keeping every ``record`` (the train/ values of the last update)."""

    def __init__(self) -> None:
        super().__init__(folder=None, output_formats=[])
        self.last: dict[str, Any] = {}

    def record(self, key: str, value: Any, exclude: Any = None) -> None:
        self.last[key] = value


def _train(cls: type, overrides: list[str], compile_update: bool = True) -> tuple[Any, dict[str, np.ndarray], _Recorder, Any]:
    np.random.seed(1)
    torch.manual_seed(0)
    env = RemoteVecEnv(2, client=InProcessClient(), obstacles=3, seed=7)
    try:
        kwargs = model_kwargs(resolve_hyperparams("ppo", overrides=SMALL + overrides))
        model = cls("MlpPolicy", env, seed=3, device="cpu", verbose=0, **kwargs)
        model.compile_update = compile_update
        logger = _Recorder()
        model.set_logger(logger)
        model.initial = {k: v.detach().clone().numpy() for k, v in model.policy.state_dict().items()}
        model.learn(total_timesteps=2 * 64 * 3)
        params = {k: v.detach().clone().numpy() for k, v in model.policy.state_dict().items()}
    finally:
        env.close()
    return model, params, logger, (np.random.get_state()[1].copy(), torch.get_rng_state().clone())


needs_cxx = pytest.mark.skipif(
    shutil.which(os.environ.get("CXX", "g++")) is None, reason="no C++ compiler here: torch.compile cannot run"
)


@needs_cxx
@pytest.mark.parametrize(
    "overrides, backend",
    [
        ([], "inductor"),  # Table 2 (but for the buffer's size), compiled as covrl train compiles it
        # Every other branch: a last minibatch of another size, early stops in the second or third
        # epoch. Traced into the same graph but not code-generated (inductor's C++ compile of a
        # second graph would add half a minute to the suite).
        (["normalize_advantage=true", "clip_range_vf=0.1", "batch_size=48", "target_kl=3e-5"], "aot_eager"),
    ],
    ids=["table2", "every-option"],
)
def test_compiled_update_gives_sb3s_parameters(overrides: list[str], backend: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(compiled_update, "_BACKEND", backend)
    monkeypatch.setattr(compiled_update, "_compiled_steps", {})
    compiled_cls = compiled_update_class(OverlappedPPO)
    sb3, sb3_params, sb3_log, sb3_rng = _train(OverlappedPPO, overrides)
    graphs_before = counters["stats"]["unique_graphs"]
    compiled, params, log, rng = _train(compiled_cls, overrides)
    # One graph per minibatch size, compiled once for all three updates (not once per update).
    assert counters["stats"]["unique_graphs"] - graphs_before == (2 if "batch_size=48" in overrides else 1)
    assert compiled.compiles_update() and not isinstance(sb3, CompiledPPOUpdate)
    moved = max(float(np.abs(params[k] - compiled.initial[k]).max()) for k in params)
    assert moved > 1e-3, "training did not change the parameters: the comparison would prove nothing"
    switched_off = _train(compiled_cls, overrides, compile_update=False)[1]
    for key in switched_off:  # compile_update=False is SB3's train() itself
        np.testing.assert_array_equal(switched_off[key], sb3_params[key], err_msg=key)
    assert compiled._n_updates == sb3._n_updates
    if "target_kl=3e-5" in overrides:
        assert 3 < sb3._n_updates < 9, "no early stop after the first epoch: the target_kl branch went untested"
    assert not compiled_update._cannot_compile, "the update was not compiled"
    for key in params:
        np.testing.assert_allclose(params[key], sb3_params[key], rtol=1e-4, atol=1e-5, err_msg=key)
    adam, sb3_adam = compiled.policy.optimizer.state_dict()["state"], sb3.policy.optimizer.state_dict()["state"]
    assert adam.keys() == sb3_adam.keys() and len(adam) == len(params)
    for index, state in adam.items():
        assert float(state["step"]) == float(sb3_adam[index]["step"])
        for moment in ("exp_avg", "exp_avg_sq"):
            np.testing.assert_allclose(state[moment], sb3_adam[index][moment], rtol=1e-3, atol=1e-7, err_msg=f"{index} {moment}")
    np.testing.assert_array_equal(rng[0], sb3_rng[0])  # the same permutations drawn
    assert torch.equal(rng[1], sb3_rng[1])
    for key, value in sb3_log.last.items():
        if key.startswith("train/") and isinstance(value, float):
            assert log.last[key] == pytest.approx(value, rel=1e-3, abs=1e-6), key


def test_covrl_train_compiles_long_runs_only() -> None:
    """Compiling takes seconds: a short run (a smoke test, a demo) does not pay for it."""
    assert worth_compiling(40_000_000) and not worth_compiling(10_000)


def test_compiled_update_is_for_ppo_and_a2c_only() -> None:
    from sb3_contrib import MaskablePPO

    with pytest.raises(ValueError, match="MaskablePPO is neither"):
        compiled_update_class(MaskablePPO)
    assert compiled_update_class(compiled_update_class(PPO)) is compiled_update_class(PPO)
    assert issubclass(compiled_update_class(OverlappedA2C), CompiledA2CUpdate)


def _train_a2c(cls: type, overrides: list[str], compile_update: bool = True) -> tuple[Any, dict[str, np.ndarray], _Recorder, Any]:
    np.random.seed(1)
    torch.manual_seed(0)
    env = RemoteVecEnv(2, client=InProcessClient(), obstacles=3, seed=7)
    try:
        model = cls("MlpPolicy", env, seed=3, device="cpu", verbose=0, **model_kwargs(resolve_hyperparams("a2c", overrides=overrides)))
        model.compile_update = compile_update
        logger = _Recorder()
        model.set_logger(logger)
        model.initial = {k: v.detach().clone().numpy() for k, v in model.policy.state_dict().items()}
        model.learn(total_timesteps=2 * 5 * 60)  # 60 updates of Table 1's 5 steps, 2 environments
        params = {k: v.detach().clone().numpy() for k, v in model.policy.state_dict().items()}
    finally:
        env.close()
    return model, params, logger, (np.random.get_state()[1].copy(), torch.get_rng_state().clone())


@needs_cxx
def test_compiled_a2c_update_gives_sb3s_parameters(monkeypatch: pytest.MonkeyPatch) -> None:
    """Table 1 as covrl train compiles it (normalize_advantage, off in Table 1, is PPO's code, tested above)."""
    overrides: list[str] = []
    monkeypatch.setattr(compiled_update, "_compiled_steps", {})
    sb3, sb3_params, sb3_log, sb3_rng = _train_a2c(OverlappedA2C, overrides)
    compiled, params, log, rng = _train_a2c(compiled_update_class(OverlappedA2C), overrides)
    assert compiled.compiles_update() and not isinstance(sb3, CompiledA2CUpdate)
    assert not compiled_update._cannot_compile, "the update was not compiled"
    moved = max(float(np.abs(params[k] - compiled.initial[k]).max()) for k in params)
    assert moved > 1e-3, "training did not change the parameters: the comparison would prove nothing"
    assert compiled._n_updates == sb3._n_updates == 60
    for key in params:
        np.testing.assert_allclose(params[key], sb3_params[key], rtol=1e-4, atol=1e-5, err_msg=key)
    state, sb3_state = compiled.policy.optimizer.state_dict()["state"], sb3.policy.optimizer.state_dict()["state"]
    assert state.keys() == sb3_state.keys() and len(state) == len(params)
    for index, entry in state.items():
        assert float(entry["step"]) == float(sb3_state[index]["step"]) == 60
        np.testing.assert_allclose(entry["square_avg"], sb3_state[index]["square_avg"], rtol=1e-3, atol=1e-8, err_msg=str(index))
    np.testing.assert_array_equal(rng[0], sb3_rng[0])  # the same permutations drawn
    assert torch.equal(rng[1], sb3_rng[1])
    for key, value in sb3_log.last.items():
        if key.startswith("train/") and isinstance(value, float):
            assert log.last[key] == pytest.approx(value, rel=1e-3, abs=1e-6), key


_NO_COMPILER = """
import warnings, torch
from covrl.sim_server.in_process import InProcessClient
from covrl.trainer.compiled_update import compiled_update_class
from covrl.trainer.hyperparams import model_kwargs, resolve_hyperparams
from covrl.trainer.overlap import OverlappedPPO
torch.set_num_threads(1)
from covrl.trainer.vec_env import RemoteVecEnv
env = RemoteVecEnv(2, client=InProcessClient(), obstacles=0, seed=0)
kwargs = model_kwargs(resolve_hyperparams("ppo", overrides=["n_steps=32", "batch_size=32", "n_epochs=1"]))
model = compiled_update_class(OverlappedPPO)("MlpPolicy", env, seed=0, device="cpu", **kwargs)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    model.learn(total_timesteps=128)
print("WARNINGS", [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)])
print("STEPS", model.num_timesteps)
from covrl.trainer import compiled_update
from covrl.trainer.overlap import OverlappedA2C
compiled_update._cannot_compile = False  # A2C's fallback too, in the same process
a2c = compiled_update_class(OverlappedA2C)("MlpPolicy", env, seed=0, device="cpu", **model_kwargs(resolve_hyperparams("a2c")))
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    a2c.learn(total_timesteps=40)
print("A2C WARNINGS", [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)])
print("A2C UPDATES", a2c._n_updates)
"""


def test_without_a_cxx_compiler_training_goes_on_with_sb3s_update_after_a_warning(tmp_path: Any) -> None:
    """A machine without g++ still trains: one warning that says what to install, then SB3's update."""
    env = {**os.environ, "CXX": str(tmp_path / "no-such-compiler"), "TORCHINDUCTOR_FX_GRAPH_CACHE": "0",
           "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}  # fmt: skip
    done = subprocess.run([sys.executable, "-c", _NO_COMPILER], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    warned = [line for line in done.stdout.splitlines() if line.startswith("WARNINGS")]
    assert warned and "could not compile" in warned[0] and "g++" in warned[0], done.stdout + done.stderr[-2000:]
    assert warned[0].count("could not compile") == 1
    assert "STEPS 128" in done.stdout
    a2c = [line for line in done.stdout.splitlines() if line.startswith("A2C WARNINGS")]
    assert a2c and a2c[0].count("could not compile A2C's update") == 1, done.stdout
    assert "A2C UPDATES 4" in done.stdout  # 40 steps on 2 environments, SB3's update every 5
