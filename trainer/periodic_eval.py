"""The evaluation behind ``covrl train --eval-scenarios FILE --eval-every N``.

Every ``N`` steps the policy being trained plays each layout of a fixed scenario file once,
exactly as ``covrl eval`` would (a session of its own on the training simulator, sampled moves
seeded with 0), and :class:`covrl.trainer.callbacks.PeriodicEvaluationCallback` logs the figures and
keeps the best model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import torch

from covrl.agents.batch import PolicyAgent
from covrl.evaluation.metrics import Summary, episode_metrics, summarize
from covrl.evaluation.runner import evaluate
from covrl.rules.scenarios import Scenario, read_scenarios

# Environments stepped together while evaluating (at most one per scenario).
EVAL_ENVS = 64


def read_eval_scenarios(path: str | Path, env_settings: dict[str, Any]) -> list[Scenario]:
    """
    Read the evaluation layouts and check that they fit the training grid.

    :raises ValueError: when the file cannot be read, holds no layout, or its grid is not the training one.
    """
    try:
        scenarios = read_scenarios(path)
    except OSError as exc:
        raise ValueError(f"--eval-scenarios {path}: {exc.strerror or exc}") from None
    if not scenarios:
        raise ValueError(f"--eval-scenarios {path} holds no layout; write some with covrl scenarios")
    size, trained = (scenarios[0].width, scenarios[0].height), (env_settings["width"], env_settings["height"])
    if size != trained:
        raise ValueError(
            f"--eval-scenarios {path} has {size[0]}x{size[1]} layouts, the policy trains on a "
            f"{trained[0]}x{trained[1]} grid; pass layouts of the training grid"
        )
    return scenarios


def scenario_evaluator(
    scenarios: list[Scenario], client_of: Callable[[], Any], env_settings: dict[str, Any], seed: int = 0
) -> Callable[[Any], Summary]:
    """
    ``evaluate(model)``: play every scenario once with the model and summarise, as ``covrl eval`` does.

    :param scenarios: the layouts (see :func:`read_eval_scenarios`).
    :param client_of: returns the :class:`~covrl.protocol.client.SimClient` to open the evaluation
        session on (called at each evaluation: after a reconnect it is a new one).
    :param env_settings: the training environment's settings (observation, reward, coverage rule); the
        episodes run to the grid's cap, as in ``covrl eval``, whatever the training cap.
    :param seed: seed of the sampled moves; torch's global generator is restored afterwards, so
        training goes on as if no evaluation had happened.
    """

    def evaluate_model(model: Any) -> Summary:
        agent = PolicyAgent(model, env_settings, name="eval", deterministic=False, seed=seed)
        training_rng = torch.get_rng_state()
        try:
            client = client_of()  # the training simulator: the session fits the policy it trains
            # The grid's cap, as covrl eval plays (a run may train with shorter episodes: --max-steps).
            result = evaluate(lambda settings: client.create(**settings), agent, scenarios, EVAL_ENVS)
        finally:
            torch.set_rng_state(training_rng)
        return summarize("eval", [episode_metrics(e, scenarios[e.scenario]) for e in result.episodes])

    return evaluate_model


def evaluation_callbacks(
    eval_scenarios: str | Path | None,
    eval_every: int | None,
    default_every: int,
    env_settings: dict[str, Any],
    client_of: Callable[[], Any],
    save_best: Callable[[], Path],
) -> list[Any]:
    """
    The periodic evaluation of a training run, if one was asked for.

    :param eval_scenarios: the scenario file (``None``: no evaluation).
    :param eval_every: steps between evaluations (default ``default_every``).
    :param default_every: the period without ``eval_every`` (the run's checkpoint period).
    :param env_settings: the training environment's settings.
    :param client_of: returns the client of the simulator to evaluate on.
    :param save_best: saves the current model as the run's best one.
    :return: ``[]`` or one :class:`~covrl.trainer.callbacks.PeriodicEvaluationCallback`.
    :raises ValueError: ``eval_every`` without ``eval_scenarios``, a period below 1, or a bad scenario file.
    """
    from covrl.trainer.callbacks import PeriodicEvaluationCallback

    if eval_scenarios is None:
        if eval_every is not None:
            raise ValueError("--eval-every needs --eval-scenarios FILE: the layouts to evaluate on")
        return []
    every = default_every if eval_every is None else eval_every
    if every < 1:
        raise ValueError(f"--eval-every must be a positive number of steps, got {every}")
    scenarios = read_eval_scenarios(eval_scenarios, env_settings)
    return [PeriodicEvaluationCallback(scenario_evaluator(scenarios, client_of, env_settings), every, save_best)]
