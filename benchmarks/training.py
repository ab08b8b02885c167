"""Suite ``train``: SB3 PPO frames per second, remote simulator versus in-process world.

Both sides use the same :class:`~covrl.trainer.vec_env.RemoteVecEnv` class: once with a
:class:`~covrl.protocol.client.SimClient` to a ``python -m covrl.sim_server serve`` process, once with
:class:`~covrl.sim_server.in_process.InProcessClient` (the same :class:`CoverageWorld` code in this
process). Two settings are measured:

- ``paper``: the paper's PPO hyperparameters (:data:`covrl.trainer.hyperparams.PAPER_HYPERPARAMS`:
  ``n_steps`` 2048, ``batch_size`` 64, 10 epochs, ...) on one environment;
- ``throughput``: 16 environments, ``n_steps`` 256 (4096 steps per rollout) and
  ``batch_size`` 1024, the other hyperparameters the paper's.

Three ways are timed, in alternation: ``remote`` (SB3's synchronous loop through Zenoh, the
old way), ``overlap`` (through Zenoh with the overlapped collector of :mod:`covrl.trainer.overlap`:
the environments in :data:`OVERLAP_GROUPS` groups, one
:class:`~covrl.trainer.eager_vec_env.EagerRemoteVecEnv` (one session) each, so that the simulator
steps one group while the policy acts for the other; with one environment only the
bookkeeping overlaps), ``lookahead`` (through Zenoh, each step answered from the previous reply's
lookahead while its request is in flight, :mod:`covrl.protocol.lookahead`: the simulator
computes while the policy runs, for one environment too) and ``in_process``.

Torch runs on one thread, as ``covrl train`` does by default. ``fps`` is SB3's: timesteps over
the whole ``learn`` (rollouts and gradient updates); ``rollout_fps`` counts only the time
spent collecting rollouts, where the simulator and the transport are.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from typing import Any

import torch
from stable_baselines3.common.callbacks import BaseCallback

from covrl.agents.checkpoints import algorithm_class
from covrl.benchmarks.timing import median
from covrl.protocol.client import SimClient
from covrl.protocol.local import LocalSimulator
from covrl.sim_server.in_process import InProcessClient
from covrl.trainer.eager_vec_env import EagerRemoteVecEnv
from covrl.trainer.grouped_vec_env import split_groups
from covrl.trainer.hyperparams import default_hyperparams
from covrl.trainer.overlap import overlapped_class
from covrl.trainer.training_log import quiet_logger
from covrl.agents.torch_settings import configure_torch
from covrl.trainer.vec_env import RemoteVecEnv

OBSTACLES = 5
# name -> (environments, overrides of the paper's PPO hyperparameters)
SETTINGS: dict[str, tuple[int, dict[str, Any]]] = {
    "paper": (1, {}),
    "throughput": (16, {"n_steps": 256, "batch_size": 1024}),
}
# Groups of the overlapped collector: two where there are environments to split, else one.
OVERLAP_GROUPS = {"paper": 1, "throughput": 2}
# A smoke run: tiny rollouts and one epoch, so that the suite finishes in seconds.
QUICK_OVERRIDES: dict[str, Any] = {"n_steps": 64, "batch_size": 64, "n_epochs": 1}


class RolloutTimer(BaseCallback):
    """Measures the wall time of ``learn`` and of its rollout phases."""

    def __init__(self) -> None:
        super().__init__()
        self.rollout_seconds = 0.0
        self.total_seconds = 0.0
        self._rollout_start = self._training_start = 0.0

    def _on_training_start(self) -> None:
        self._training_start = time.perf_counter()

    def _on_rollout_start(self) -> None:
        self._rollout_start = time.perf_counter()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.rollout_seconds += time.perf_counter() - self._rollout_start

    def _on_training_end(self) -> None:
        self.total_seconds = time.perf_counter() - self._training_start


def hyperparams_of(setting: str, quick: bool) -> tuple[int, dict[str, Any]]:
    """The environment count and PPO keyword arguments of ``setting``."""
    n_envs, overrides = SETTINGS[setting]
    params = {**default_hyperparams("ppo"), **overrides, **(QUICK_OVERRIDES if quick else {})}
    return n_envs, params


def time_ppo(client: Any, n_envs: int, params: dict[str, Any], rollouts: int, groups: int | None = None,
             lookahead: bool = False) -> dict[str, float]:
    """Train PPO for ``rollouts`` rollouts on a fresh RemoteVecEnv over ``client``; time it.

    :param client: a :class:`SimClient` or an :class:`InProcessClient`
    :param groups: collect with the overlapped collector over this many groups (one
        EagerRemoteVecEnv each); ``None``: one RemoteVecEnv and SB3's own loop
    :param lookahead: the RemoteVecEnv answers steps from the simulator's lookaheads (``groups`` None)
    :return: ``{"fps", "rollout_fps"}``
    """
    cls = algorithm_class("ppo")
    if groups is None:
        env = RemoteVecEnv(n_envs, client=client, obstacles=OBSTACLES, seed=0, lookahead=lookahead)
    else:
        cls = overlapped_class(cls)
        env = split_groups(n_envs, groups, lambda share, offset: EagerRemoteVecEnv(share, client=client, obstacles=OBSTACLES, seed=offset))
    try:
        model = cls("MlpPolicy", env, seed=0, device="cpu", verbose=0, **params)
        model.set_logger(quiet_logger())
        timer = RolloutTimer()
        model.learn(total_timesteps=rollouts * params["n_steps"] * n_envs, callback=timer)
        steps = model.num_timesteps
    finally:
        env.close()
    return {"fps": steps / timer.total_seconds, "rollout_fps": steps / timer.rollout_seconds}


def run(quick: bool = False) -> list[dict[str, Any]]:
    """Run the ``train`` suite: each setting, remote and in-process in alternation.

    :param quick: tiny rollouts, one repeat (a smoke run, not for the report)
    :return: one result per setting: ``{"setting", "n_envs", "hyperparams", "groups", "remote",
        "overlap", "lookahead", "in_process", "ratios", "overlap_ratios", "lookahead_ratios"}``
        (medians over repeats of ``fps`` and ``rollout_fps``; ``ratios`` are remote over
        in-process, ``overlap_ratios`` overlap over in-process, ``lookahead_ratios`` lookahead over in-process)
    """
    configure_torch()  # as covrl train does: one thread (the simulator needs the other core)
    rollouts, repeats = (1, 1) if quick else (2, 3)
    results = []
    with ExitStack() as stack:
        simulator = stack.enter_context(LocalSimulator(extra_args=("--log-level", "warning")))
        clients = {"remote": stack.enter_context(SimClient(simulator.endpoint, sim_id=simulator.sim_id)),
                   "in_process": InProcessClient()}  # fmt: skip
        time_ppo(clients["in_process"], 1, hyperparams_of("paper", quick=True)[1], 1)  # warm torch up
        for setting in SETTINGS:
            n_envs, params = hyperparams_of(setting, quick)
            kinds = {"remote": (clients["remote"], None, False), "overlap": (clients["remote"], OVERLAP_GROUPS[setting], False),
                     "lookahead": (clients["remote"], None, True), "in_process": (clients["in_process"], None, False)}  # fmt: skip
            runs: dict[str, list[dict[str, float]]] = {kind: [] for kind in kinds}
            for _ in range(repeats):
                for kind, (client, groups, lookahead) in kinds.items():
                    runs[kind].append(time_ppo(client, n_envs, params, rollouts, groups, lookahead))
            result: dict[str, Any] = {
                "setting": setting,
                "n_envs": n_envs,
                "timesteps": rollouts * params["n_steps"] * n_envs,
                "torch_threads": torch.get_num_threads(),
                "hyperparams": {k: v for k, v in params.items() if k != "policy_kwargs"},
                "groups": OVERLAP_GROUPS[setting],
            }
            for kind, timings in runs.items():
                result[kind] = {key: median([t[key] for t in timings]) for key in ("fps", "rollout_fps")}
                result[kind]["repeats"] = len(timings)
            for name, kind in (("ratios", "remote"), ("overlap_ratios", "overlap"), ("lookahead_ratios", "lookahead")):
                result[name] = {key: result[kind][key] / result["in_process"][key] for key in ("fps", "rollout_fps")}
            results.append(result)
    return results
