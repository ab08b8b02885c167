"""SB3 callbacks of ``covrl train``: checkpoints, coverage statistics, progress, periodic evaluation.

SB3 itself logs ``rollout/ep_rew_mean`` and ``rollout/ep_len_mean`` from the ``episode``
infos of :class:`covrl.trainer.vec_env.RemoteVecEnv`; :class:`CoverageStatsCallback` adds
``coverage/success_rate`` and ``coverage/coverage_rate``; :class:`PeriodicEvaluationCallback`
adds ``eval/*`` and keeps the best model, like SB3's ``EvalCallback`` (on a fixed scenario file).
"""

from __future__ import annotations

import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm

from covrl.evaluation.paper import steps_label


def paper_milestones(obstacles: int | list[int]) -> list[int]:
    """
    :param obstacles: obstacles per layout (or a ``[low, high]`` range).
    :return: the step counts at which the paper saved models: 100k, 300k, 500k without
        obstacles (Exp 1), 10M, 20M, 40M with obstacles (Exp 2).
    """
    return [100_000, 300_000, 500_000] if max(np.atleast_1d(obstacles)) == 0 else [10_000_000, 20_000_000, 40_000_000]


class MilestoneCheckpointCallback(BaseCallback):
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
    Training progress with the few figures that matter: steps/s, mean episode reward, success.

    When stderr is a terminal: a tqdm bar there, in environment steps. Otherwise (a pipe, a
    log file): one line on stdout every ``lines``-th of the run, about ``lines`` lines in all.

    :param total: the step count at which training stops.
    :param stats: the coverage statistics whose success rate is shown.
    :param lines: progress lines of a run when stderr is not a terminal; 0 shows no progress at all.
    """

    def __init__(self, total: int, stats: CoverageStatsCallback | None = None, lines: int = 10) -> None:
        super().__init__()
        self.total = total
        self.stats = stats
        self.lines = lines
        self.bar: tqdm | None = None
        self._every = max(1, total // max(1, lines))
        self._next_line = 0
        self._started = (0.0, 0)

    def _on_training_start(self) -> None:
        self._started = (time.monotonic(), self.num_timesteps)
        self._next_line = (self.num_timesteps // self._every + 1) * self._every if self.lines else self.total + 1
        if self.lines and sys.stderr.isatty():
            self.bar = tqdm(total=self.total, initial=self.num_timesteps, unit="step", unit_scale=True)

    def figures(self) -> dict[str, str]:
        """The mean reward of the recent episodes and their success rate, as shown."""
        shown: dict[str, str] = {}
        episodes = self.model.ep_info_buffer if self.model is not None else None
        if episodes:
            shown["reward"] = f"{np.mean([e['r'] for e in episodes]):.2f}"
        if self.stats is not None and self.stats.successes:
            shown["success"] = f"{self.stats.success_rate:.2f}"
        return shown

    def _on_step(self) -> bool:
        if self.bar is not None:
            self.bar.update(self.num_timesteps - self.bar.n)  # however the steps arrive (groups, resumes)
            if self.n_calls % 256 == 0:
                self.bar.set_postfix(self.figures(), refresh=False)
        elif self.num_timesteps >= self._next_line:
            self._next_line += self._every
            self._say_line()
        return True

    def _say_line(self) -> None:
        start, steps_at_start = self._started
        rate = (self.num_timesteps - steps_at_start) / max(time.monotonic() - start, 1e-9)
        figures = "".join(f", {name} {value}" for name, value in self.figures().items())
        print(f"  {self.num_timesteps:>{len(str(self.total))}}/{self.total} steps, {rate:.0f} steps/s{figures}", flush=True)

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.set_postfix(self.figures(), refresh=False)
            self.bar.close()
            self.bar = None


class PeriodicEvaluationCallback(BaseCallback):
    """
    Evaluate the policy every ``every`` steps and keep the best model, like SB3's ``EvalCallback``.

    ``evaluate(model)`` plays the fixed evaluation scenarios once each (see
    :func:`covrl.trainer.periodic_eval.scenario_evaluator`) and returns their summary; the callback
    logs ``eval/success_rate`` (%), ``eval/mean_steps`` and ``eval/coverage`` (%), and saves the
    model with ``save_best()`` whenever it beats the best so far: more successes, or as many in
    fewer steps on average.

    :param evaluate: ``evaluate(model) -> evaluation.metrics.Summary``.
    :param every: steps between evaluations (the first after ``every`` steps).
    :param save_best: ``save_best() -> Path`` writes the current model as the best one.
    """

    def __init__(self, evaluate: Callable[[Any], Any], every: int, save_best: Callable[[], Path]) -> None:
        super().__init__()
        if every < 1:
            raise ValueError(f"the evaluation period must be a positive number of steps, got {every}")
        self.evaluate = evaluate
        self.every = every
        self.save_best = save_best
        self.best: tuple[float, float] | None = None  # (success %, -mean steps) of the best model
        self.best_path: Path | None = None
        self.evaluations: list[tuple[int, Any]] = []  # (num_timesteps, summary)
        self._last = 0

    def _on_training_start(self) -> None:
        self._last = self.num_timesteps

    def _on_step(self) -> bool:
        if self.num_timesteps // self.every > self._last // self.every:
            self.run_evaluation()
        self._last = self.num_timesteps
        return True

    def run_evaluation(self) -> Any:
        """Evaluate now, log the figures, save the model if it is the best so far; return the summary."""
        summary = self.evaluate(self.model)
        self.evaluations.append((self.num_timesteps, summary))
        self.logger.record("eval/success_rate", summary.success)
        self.logger.record("eval/mean_steps", summary.mean_steps)
        self.logger.record("eval/coverage", summary.coverage)
        score = (summary.success, -summary.mean_steps)
        if self.best is None or score > self.best:
            self.best = score
            self.best_path = self.save_best()
        return summary
