"""Suite ``exp1``: the wall time of the paper's Experiment 1, through Zenoh and in-process.

The paper's Exp 1 is PPO with its Table 2 on the open 9 x 9 grid for 500k steps, one
environment. This suite trains it whole, the way ``covrl train --algo ppo --steps 500000``
does (the hyperparameters through :func:`covrl.trainer.hyperparams.model_kwargs`, so Adam's fused
kernel; the minibatch step compiled, :mod:`covrl.trainer.compiled_update`, as ``covrl train`` does
for 300k steps or more; torch on one thread), twice:

- ``lookahead``: through Zenoh to a ``python -m covrl.sim_server serve`` process, each step
  answered from the simulator's previous reply while its request is in flight (what
  ``covrl train`` does for one environment, the fastest way through Zenoh in the ``train`` suite);
- ``in_process``: the same :class:`~covrl.trainer.vec_env.RemoteVecEnv` over
  :class:`~covrl.sim_server.in_process.InProcessClient` (the world in the trainer's process).

The step is compiled once before either run is timed, so neither pays for compiling. One run
of each, one after the other: a 500k-step run takes minutes, so this suite is the longest of
``covrl bench all``.
"""

from __future__ import annotations

from contextlib import ExitStack
from typing import Any

from covrl.agents.checkpoints import algorithm_class
from covrl.agents.torch_settings import configure_torch
from covrl.benchmarks.training import RolloutTimer
from covrl.protocol.client import SimClient
from covrl.protocol.local import LocalSimulator
from covrl.sim_server.in_process import InProcessClient
from covrl.trainer.compiled_update import compiled_update_class, worth_compiling
from covrl.trainer.hyperparams import model_kwargs, resolve_hyperparams
from covrl.trainer.overlap import overlapped_class
from covrl.trainer.training_log import quiet_logger
from covrl.trainer.vec_env import RemoteVecEnv

#: The paper's Exp 1: steps, obstacles.
STEPS, OBSTACLES = 500_000, 0
#: A smoke run: two tiny rollouts of one epoch, SB3's own update.
QUICK_STEPS, QUICK_OVERRIDES = 128, ["n_steps=64", "batch_size=64", "n_epochs=1"]


def train_exp1(client: Any, steps: int, overrides: list[str], compile_update: bool, lookahead: bool) -> dict[str, float]:
    """Train the paper's PPO for ``steps`` steps on one open-grid environment over ``client``; time it.

    :param client: a :class:`SimClient` or an :class:`InProcessClient`
    :param overrides: ``key=value`` overrides of Table 2 (``--set``)
    :param compile_update: compile the minibatch step (as ``covrl train`` does for long runs)
    :param lookahead: answer the steps from the simulator's lookaheads
    :return: ``{"seconds", "rollout_seconds", "timesteps", "fps"}``
    """
    cls = compiled_update_class(overlapped_class(algorithm_class("ppo")))  # covrl train's class
    env = RemoteVecEnv(1, client=client, obstacles=OBSTACLES, seed=0, lookahead=lookahead)
    try:
        model = cls("MlpPolicy", env, seed=0, device="cpu", verbose=0, **model_kwargs(resolve_hyperparams("ppo", overrides=overrides)))
        model.compile_update = compile_update
        model.set_logger(quiet_logger())
        timer = RolloutTimer()
        model.learn(total_timesteps=steps, callback=timer)
    finally:
        env.close()
    return {"seconds": timer.total_seconds, "rollout_seconds": timer.rollout_seconds,
            "timesteps": model.num_timesteps, "fps": model.num_timesteps / timer.total_seconds}  # fmt: skip


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Run the ``exp1`` suite.

    :param quick: 128 steps with tiny rollouts and SB3's own update (a smoke run, not for the report)
    :return: one row: ``{"steps", "obstacles", "compiled", "lookahead", "in_process", "ratio"}``
        (``ratio``: the wall time through Zenoh over the wall time in-process)
    """
    configure_torch()  # as covrl train does: one thread (the simulator needs the other core)
    steps, overrides = (QUICK_STEPS, QUICK_OVERRIDES) if quick else (STEPS, [])
    compile_update = not quick and worth_compiling(steps)
    with ExitStack() as stack:
        simulator = stack.enter_context(LocalSimulator(extra_args=("--log-level", "warning")))
        remote = stack.enter_context(SimClient(simulator.endpoint, sim_id=simulator.sim_id))
        if compile_update:  # compile the step once, before timing (one rollout, one epoch)
            train_exp1(InProcessClient(), 2048, ["n_epochs=1"], True, False)
        timings = {
            "lookahead": train_exp1(remote, steps, overrides, compile_update, True),
            "in_process": train_exp1(InProcessClient(), steps, overrides, compile_update, False),
        }
    return [{"steps": steps, "obstacles": OBSTACLES, "compiled": compile_update, **timings,
             "ratio": timings["lookahead"]["seconds"] / timings["in_process"]["seconds"]}]  # fmt: skip
