"""Suite ``update``: the cost of one PPO gradient update with the paper's settings, by optimizer.

With Table 2 (``n_steps`` 2048, ``batch_size`` 64, 10 epochs, 64-64 networks) the update, not
the simulator, bounds training: 320 minibatch steps per rollout of 2048 environment steps, each
a few dozen tiny torch operations. This suite fills one rollout buffer (16 environments x 128
steps, in this process) and times ``PPO.train()`` on it, per minibatch, with:

- ``for-loop``: SB3's default ``torch.optim.Adam`` (one small kernel per operation per tensor);
- ``foreach``: Adam's multi-tensor implementation;
- ``fused``: Adam's fused kernel (covrl's default, :func:`covrl.trainer.hyperparams.model_kwargs`);
- ``compiled step``: each minibatch step (loss, gradient, clipping, Adam's arithmetic) compiled
  by ``torch.compile`` (:mod:`covrl.trainer.compiled_update`, what ``covrl train`` runs for long PPO runs).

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
    base = median(seconds["for-loop"])
    return [
        {
            "variant": name,
            "minibatches": minibatches,
            "repeats": repeats,
            "ms_per_minibatch": 1000 * median(times) / minibatches,
            "speedup": base / median(times),
        }
        for name, times in seconds.items()
    ]
