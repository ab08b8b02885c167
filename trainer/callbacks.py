"""SB3 callbacks of ``covrl train``: checkpoints, coverage statistics, progress bar.

SB3 itself logs ``rollout/ep_rew_mean`` and ``rollout/ep_len_mean`` from the ``episode``
infos of :class:`trainer.vec_env.RemoteVecEnv`; :class:`CoverageStatsCallback` adds
``coverage/success_rate`` and ``coverage/coverage_rate``.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm


def paper_milestones(obstacles: int | list[int]) -> list[int]:
    """
    :param obstacles: obstacles per layout (or a ``[low, high]`` range).
    :return: the step counts at which the paper saved models: 100k, 300k, 500k without
        obstacles (Exp 1), 10M, 20M, 40M with obstacles (Exp 2).
    """
    return [100_000, 300_000, 500_000] if max(np.atleast_1d(obstacles)) == 0 else [10_000_000, 20_000_000, 40_000_000]


def steps_label(steps: int) -> str:
    """
    :return: ``steps`` written short: ``100000`` -> ``"100k"``, ``40000000`` -> ``"40M"``.
    """
    for unit, size in (("M", 1_000_000), ("k", 1_000)):
        if steps >= size and steps % size == 0:
            return f"{steps // size}{unit}"
    return str(steps)


class CheckpointCallback(BaseCallback):
    """
    Save the model when training crosses a milestone and every ``save_every`` steps.

    Environment steps arrive ``n_envs`` at a time, so a checkpoint is taken at the first step
    count at or past each milestone / multiple of ``save_every``; when both fall on the same
    step, only the milestone is written.

    :param save: ``save(name) -> Path`` saves the model under ``checkpoints/<name>.zip``.
    :param milestones: step counts saved as ``milestone_<label>``, e.g. ``milestone_100k``.
    :param save_every: period of the ``step_<num_timesteps>`` checkpoints (``None``: never).
    """

    def __init__(self, save: Callable[[str], Path], milestones: list[int], save_every: int | None) -> None:
        super().__init__()
        self.save = save
        self.milestones = sorted(milestones)
        self.save_every = save_every
        self.saved: list[Path] = []
        self._last = 0

    def _on_training_start(self) -> None:
        self._last = self.num_timesteps

    def _on_step(self) -> bool:
        now = self.num_timesteps
        before = len(self.saved)
        for milestone in self.milestones:
            if self._last < milestone <= now:
                self.saved.append(self.save(f"milestone_{steps_label(milestone)}"))
        # A milestone saved at this very step already is the periodic checkpoint: not twice.
        if self.save_every and now // self.save_every > self._last // self.save_every and len(self.saved) == before:
            self.saved.append(self.save(step_checkpoint_name(now)))
        self._last = now
        return True


def step_checkpoint_name(num_timesteps: int) -> str:
    """
    :return: the name of the periodic / final / emergency checkpoint at ``num_timesteps``.
    """
    return f"step_{num_timesteps:09d}"


class CoverageStatsCallback(BaseCallback):
    """
    Track finished episodes and log ``coverage/success_rate`` and ``coverage/coverage_rate``.

    Both are means over the last ``window`` episodes (like SB3's ``rollout/ep_rew_mean``);
    coverage rate is ``covered / coverable`` at the end of an episode. They are recorded at the
    end of each rollout and written with SB3's next log dump.

    :param window: number of recent episodes averaged.
    """

    def __init__(self, window: int = 100) -> None:
        super().__init__()
        self.successes: deque[float] = deque(maxlen=window)
        self.coverage: deque[float] = deque(maxlen=window)
        self.episodes = 0

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"]):
            if done and "episode" in info:
                self.episodes += 1
                self.successes.append(float(info.get("is_success", False)))
                coverable = info.get("coverable") or 0
                self.coverage.append(info["covered"] / coverable if coverable > 0 else 0.0)
        return True

    def _on_rollout_end(self) -> None:
        if self.successes:
            self.logger.record("coverage/success_rate", self.success_rate)
            self.logger.record("coverage/coverage_rate", self.coverage_rate)

    @property
    def success_rate(self) -> float:
        """Share of the recent episodes that covered every coverable cell (``nan`` before any)."""
        return float(np.mean(self.successes)) if self.successes else float("nan")

    @property
    def coverage_rate(self) -> float:
        """Mean ``covered / coverable`` at the end of the recent episodes (``nan`` before any)."""
        return float(np.mean(self.coverage)) if self.coverage else float("nan")


class ProgressCallback(BaseCallback):
    """
    A tqdm progress bar in environment steps with steps/s and the recent success rate.

    tqdm hides it when stderr is not a terminal.

    :param total: the step count at which training stops.
    :param stats: optional coverage statistics to show beside the bar.
    """

    def __init__(self, total: int, stats: CoverageStatsCallback | None = None) -> None:
        super().__init__()
        self.total = total
        self.stats = stats
        self.bar: tqdm | None = None

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total, initial=self.num_timesteps, unit="step", unit_scale=True, disable=None)

    def _on_step(self) -> bool:
        assert self.bar is not None
        self.bar.update(self.training_env.num_envs)
        if self.stats is not None and self.stats.successes and self.n_calls % 256 == 0:
            self.bar.set_postfix(success=f"{self.stats.success_rate:.2f}", refresh=False)
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()
