"""Suite ``update``: the cost of one PPO and one A2C gradient update with the paper's settings.

With Table 2 (``n_steps`` 2048, ``batch_size`` 64, 10 epochs, 64-64 networks) the update, not
the simulator, bounds training: 320 minibatch steps per rollout of 2048 environment steps, each
a few dozen tiny torch operations. This suite fills one rollout buffer (16 environments x 128
steps, in this process) and times ``PPO.train()`` on it, per minibatch, with:

- ``for-loop``: SB3's default ``torch.optim.Adam`` (one small kernel per operation per tensor);
- ``foreach``: Adam's multi-tensor implementation;
- ``fused``: Adam's fused kernel (covrl's default, :func:`covrl.trainer.hyperparams.model_kwargs`);
- ``compiled step``: each minibatch step (loss, gradient, clipping, Adam's arithmetic) compiled
  by ``torch.compile`` (:mod:`covrl.trainer.compiled_update`, what ``covrl train`` runs for long PPO runs).

Then A2C with Table 1 (one environment, ``n_steps`` 5: an update on five samples every five
steps): SB3's ``A2C.train()`` against the whole update compiled
(:mod:`covrl.trainer.compiled_a2c_update`).

All give the same parameters within float rounding (``tests/test_fused_adam.py``,
``tests/test_compiled_update.py``); the step is compiled in the warm-up, before timing.
Each variant is timed on the same buffer from the same initial parameters, in alternation.
"""

from __future__ import annotations

import copy
import time
from typing import Any

import torch

from covrl.agents.checkpoints import algorithm_class
from covrl.benchmarks.timing import median
from covrl.sim_server.in_process import InProcessClient
from covrl.trainer.compiled_update import compiled_update_class
from covrl.trainer.hyperparams import model_kwargs, resolve_hyperparams
from covrl.trainer.training_log import quiet_logger
from covrl.agents.torch_settings import configure_torch
from covrl.trainer.vec_env import RemoteVecEnv

# name: (Adam's keyword arguments, compiled step)
VARIANTS: dict[str, tuple[dict[str, Any], bool]] = {
    "for-loop": ({"fused": False, "foreach": False}, False),
    "foreach": ({"fused": False, "foreach": True}, False),
    "fused": ({"fused": True}, False),
    "compiled step": ({"fused": True}, True),
}


def _time_update(model: Any, start: dict[str, Any], variant: tuple[dict[str, Any], bool]) -> float:
    """Seconds of one ``model.train()`` on the filled buffer, from parameters ``start``."""
    optimizer_kwargs, model.compile_update = variant
    model.policy.load_state_dict(start)
    model.policy.optimizer = torch.optim.Adam(model.policy.parameters(), lr=model.learning_rate, **optimizer_kwargs)
    began = time.perf_counter()
    model.train()
    return time.perf_counter() - began


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Run the ``update`` suite.

    :param quick: one epoch, one repeat (a smoke run, not for the report)
    :return: one row per variant: ``{"variant", "minibatches", "ms_per_minibatch", "speedup"}``
        (median over repeats; ``speedup`` against ``for-loop``)
    """
    configure_torch()  # as covrl train does
    overrides = ["n_steps=128"] + (["n_epochs=1"] if quick else [])
    params = resolve_hyperparams("ppo", overrides=overrides)
    env = RemoteVecEnv(16, client=InProcessClient(), obstacles=5, seed=0)
    try:
        model = compiled_update_class(algorithm_class("ppo"))("MlpPolicy", env, seed=0, device="cpu", verbose=0, **model_kwargs(params))
        model.set_logger(quiet_logger())
        model.learn(total_timesteps=16 * 128)  # fills the rollout buffer (and updates once)
    finally:
        env.close()
    start = copy.deepcopy(model.policy.state_dict())
    minibatches = params["n_epochs"] * (16 * 128 // params["batch_size"])
    repeats = 1 if quick else 5
    seconds: dict[str, list[float]] = {name: [] for name in VARIANTS}
    for variant in (VARIANTS["for-loop"], VARIANTS["compiled step"]):  # warm-up; compiles the loss
        _time_update(model, start, variant)
    for _ in range(repeats):
        for name, variant in VARIANTS.items():
            seconds[name].append(_time_update(model, start, variant))
    return _rows(seconds, "for-loop", minibatches, repeats) + _a2c_rows(quick)


def _rows(seconds: dict[str, list[float]], base: str, minibatches: int, repeats: int) -> list[dict[str, Any]]:
    """One report row per variant: median ms per minibatch, and the speed-up over ``base``."""
    return [
        {
            "variant": name,
            "minibatches": minibatches,
            "repeats": repeats,
            "ms_per_minibatch": 1000 * median(times) / minibatches,
            "speedup": median(seconds[base]) / median(times),
        }
        for name, times in seconds.items()
    ]


def _a2c_rows(quick: bool) -> list[dict[str, Any]]:
    """A2C with Table 1: SB3's ``train()`` and the compiled one on one filled buffer of 5 steps."""
    params = resolve_hyperparams("a2c")
    env = RemoteVecEnv(1, client=InProcessClient(), obstacles=5, seed=0)
    try:
        model = compiled_update_class(algorithm_class("a2c"))("MlpPolicy", env, seed=0, device="cpu", verbose=0, **model_kwargs(params))
        model.set_logger(quiet_logger())
        model.learn(total_timesteps=params["n_steps"])  # fills the rollout buffer (and updates once)
    finally:
        env.close()
    start = copy.deepcopy(model.policy.state_dict())
    optimizer = copy.deepcopy(model.policy.optimizer.state_dict())
    variants = {"A2C (Table 1): SB3's update": False, "A2C (Table 1): compiled update": True}
    seconds: dict[str, list[float]] = {name: [] for name in variants}

    def update(compiled: bool) -> float:
        model.compile_update = compiled
        model.policy.load_state_dict(start)
        model.policy.optimizer.load_state_dict(optimizer)
        began = time.perf_counter()
        model.train()
        return time.perf_counter() - began

    for compiled in (True, False):  # warm-up; compiles the update
        update(compiled)
    for _ in range(20 if quick else 500):
        for name, compiled in variants.items():
            seconds[name].append(update(compiled))
    return _rows(seconds, "A2C (Table 1): SB3's update", 1, len(seconds["A2C (Table 1): SB3's update"]))
