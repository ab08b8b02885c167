"""Why the paper's A2C (Table 1) learns nothing here: one cause at a time, several seeds each.

Each *condition* changes one thing against Table 1 as printed (the paper's observation, reward
and world on the open 9 x 9 grid, one environment, ``n_steps`` 5). For every condition and seed
the study trains A2C, then evaluates the final policy on ``scenarios/open-100.jsonl`` with
sampled and with most-likely actions, and records what the agent learned:

- ``success_sampled`` / ``steps_sampled`` and ``success_argmax`` / ``steps_argmax``: the paper's
  success rate and mean steps (failures counted with their length);
- ``entropy``, ``value_loss``, ``explained_variance``: SB3's training statistics, averaged over
  the last fifth of the run;
- ``state_dependence``: how much the policy's move probabilities depend on where the robot is:
  the mean total-variation distance between the policy at each cell (no obstacle in sight, at
  several coverage counts) and its average over the cells. 0 means the same distribution
  everywhere (a biased random walk), 1 a different deterministic move in every cell;
- ``drift``: that average (east, west, north, south) twenty times during training: which way
  the policy pushes the robot, and how that changes while it learns.

Training runs in this process (:class:`~covrl.sim_server.in_process.InProcessClient`: the very world
code the simulator process serves, minus Zenoh) so that the study fits in an afternoon; so
does evaluation. Models worth shipping are evaluated again through a simulator process with
``covrl eval``.

Usage::

    python -m experiments.a2c_study --steps 100000 --seeds 0 1 2 --out results/a2c-study.jsonl
    python -m experiments.a2c_study --condition table1 --condition n_envs_16 --steps 500000
    python -m experiments.a2c_study --table results/a2c-study.jsonl     # the markdown table

Rows are appended to ``--out`` as JSON Lines as soon as each run ends, so an interrupted study
keeps what it measured and ``--skip-done`` continues it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from stable_baselines3 import A2C
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from covrl.agents.batch import PolicyAgent
from covrl.agents.checkpoints import save_checkpoint
from covrl.evaluation.metrics import episode_metrics, summarize
from covrl.evaluation.runner import evaluate
from covrl.rules.scenarios import read_scenarios
from covrl.sim_server.in_process import InProcessClient, InProcessSession
from covrl.trainer.hyperparams import default_hyperparams, model_kwargs
from covrl.trainer.remote_env import env_settings
from covrl.trainer.training_log import quiet_logger
from covrl.agents.torch_settings import configure_torch
from covrl.trainer.vec_env import RemoteVecEnv

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios" / "open-100.jsonl"
# East, north-east, ..., south-east: the paper observation's ray order (PROTOCOL.md section 7).
RAY_OFFSETS = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1))


# --- Wrappers for the world semantics the paper may have had -----------------------------------


class NoTimeoutBootstrap(VecEnvWrapper):
    """SB3 before 1.4 did not bootstrap the value of an episode cut by the step cap: this hides
    ``TimeLimit.truncated`` from SB3, so a truncated episode is treated as ended."""

    def reset(self) -> np.ndarray:
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            info.pop("TimeLimit.truncated", None)
        return obs, rewards, dones, infos


class EdgeRays(VecEnvWrapper):
    """Rays that reach past the grid edge read 1, as if the grid were walled in (covrl's rays
    read 0 there: there is no body to hit). Applied to the paper observation, and to the
    terminal observations SB3 bootstraps from."""

    def __init__(self, venv: VecEnv, width: int = 9, height: int = 9) -> None:
        super().__init__(venv)
        self.width, self.height = width, height

    def _walls(self, obs: np.ndarray) -> np.ndarray:
        obs = np.array(obs, dtype=np.float32, copy=True)
        x = np.rint(obs[..., 0] * (self.width - 1)).astype(int)
        y = np.rint(obs[..., 1] * (self.height - 1)).astype(int)
        for k, (dx, dy) in enumerate(RAY_OFFSETS):
            outside = (x + dx < 0) | (x + dx >= self.width) | (y + dy < 0) | (y + dy >= self.height)
            obs[..., 2 + k] = np.where(outside, 1.0, obs[..., 2 + k])
        return obs

    def reset(self) -> np.ndarray:
        return self._walls(self.venv.reset())

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            if "terminal_observation" in info:
                info["terminal_observation"] = self._walls(info["terminal_observation"])
        return self._walls(obs), rewards, dones, infos


class EdgeRaysAgent(PolicyAgent):
    """A :class:`PolicyAgent` that sees the grid edge as :class:`EdgeRays` shows it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._edges = EdgeRays.__new__(EdgeRays)
        self._edges.width, self._edges.height = 9, 9

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        return super().act(self._edges._walls(obs), info)


# --- Conditions ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Condition:
    """One change against Table 1: hyperparameter overrides, environment settings, a wrapper."""

    name: str
    what: str
    overrides: dict[str, Any] = field(default_factory=dict)
    env: dict[str, Any] = field(default_factory=dict)
    n_envs: int = 1
    wrapper: Callable[[VecEnv], VecEnv] | None = None
    edge_rays: bool = False


CONDITIONS: dict[str, Condition] = {c.name: c for c in [
    Condition("table1", "Table 1 as printed, 1 environment"),
    Condition("normalize_advantage", "advantages normalised per update", overrides={"normalize_advantage": True}),
    Condition("no_timeout_bootstrap", "SB3 < 1.4: no value bootstrap at the 500-step cap", wrapper=NoTimeoutBootstrap),
    Condition("n_envs_16", "16 environments (80 samples per update)", n_envs=16),
    Condition("edge_rays", "rays past the grid edge read 1 (a walled grid)", wrapper=EdgeRays, edge_rays=True),
    Condition("window_at_reset", "the start cell's 3x3 window is covered at reset", env={"initial_coverage": "window"}),
    Condition("cap_200", "training episodes cut at 200 steps instead of 500 (Table 3 is possible only with a cap of 160-213)",
              env={"max_steps": 200}),
    Condition("cap_150", "training episodes cut at 150 steps instead of 500", env={"max_steps": 150}),
    Condition("cap_250", "training episodes cut at 250 steps instead of 500", env={"max_steps": 250}),
    Condition("n_envs_16_cap_200", "16 environments, training episodes cut at 200 steps", n_envs=16, env={"max_steps": 200}),
    Condition("n_envs_4_cap_200", "4 environments, training episodes cut at 200 steps", n_envs=4, env={"max_steps": 200}),
    Condition("cap_300", "training episodes cut at 300 steps instead of 500", env={"max_steps": 300}),
    Condition("cap_400", "training episodes cut at 400 steps instead of 500", env={"max_steps": 400}),
    Condition("n_envs_16_n_steps_32", "16 environments, n_steps 32", n_envs=16, overrides={"n_steps": 32}),
    Condition("n_envs_4_n_steps_32", "4 environments, n_steps 32", n_envs=4, overrides={"n_steps": 32}),
    Condition("n_envs_8_n_steps_32", "8 environments, n_steps 32", n_envs=8, overrides={"n_steps": 32}),
    Condition("n_envs_16_n_steps_32_lr_2.8e-3", "16 environments, n_steps 32, learning_rate 4 x 7e-4", n_envs=16,
              overrides={"n_steps": 32, "learning_rate": 2.8e-3}),
    Condition("ent_coef_0.01", "ent_coef 0.01 instead of 0.001", overrides={"ent_coef": 0.01}),
    Condition("gae_0.95", "gae_lambda 0.95 instead of 1.0", overrides={"gae_lambda": 0.95}),
    Condition("n_steps_32", "n_steps 32 instead of 5", overrides={"n_steps": 32}),
    Condition("n_steps_16", "n_steps 16 instead of 5", overrides={"n_steps": 16}),
    Condition("n_steps_12", "n_steps 12 instead of 5", overrides={"n_steps": 12}),
    Condition("n_steps_8", "n_steps 8 instead of 5", overrides={"n_steps": 8}),
    Condition("lr_1e-4", "learning_rate 1e-4 instead of 7e-4", overrides={"learning_rate": 1e-4}),
    Condition("n_envs_16_lr_2.8e-3", "16 environments, learning_rate 4 x 7e-4", n_envs=16, overrides={"learning_rate": 2.8e-3}),
]}


# --- One run ------------------------------------------------------------------------------------


class TrainStats(BaseCallback):
    """Collects SB3's logged training statistics at every log dump."""

    KEYS = ("train/entropy_loss", "train/value_loss", "train/explained_variance")

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[dict[str, float]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        values = self.model.logger.name_to_value
        if "train/value_loss" in values:
            self.rows.append({key: float(values[key]) for key in self.KEYS if key in values})


def state_dependence(model: A2C, width: int = 9, height: int = 9) -> float:
    """Mean total-variation distance between the policy at each cell and its mean over cells."""
    obs = []
    for covered in (1, 20, 40, 60, 75):
        for x in range(width):
            for y in range(height):
                o = np.zeros(11, np.float32)
                o[0], o[1], o[10] = x / (width - 1), y / (height - 1), covered / (width * height)
                obs.append(o)
    with torch.no_grad():
        probs = model.policy.get_distribution(torch.as_tensor(np.array(obs))).distribution.probs.numpy()
    probs = probs.reshape(5, width * height, -1)
    return float(np.mean(0.5 * np.abs(probs - probs.mean(axis=1, keepdims=True)).sum(axis=-1)))


def mean_policy(model: A2C, width: int = 9, height: int = 9) -> np.ndarray:
    """The policy's move probabilities (E, W, N, S) averaged over every cell, nothing in sight."""
    obs = np.zeros((width * height, 11), np.float32)
    obs[:, 0] = np.repeat(np.arange(width), height) / (width - 1)
    obs[:, 1] = np.tile(np.arange(height), width) / (height - 1)
    obs[:, 10] = 20 / (width * height)
    with torch.no_grad():
        return model.policy.get_distribution(torch.as_tensor(obs)).distribution.probs.numpy().mean(axis=0)


class DriftTrace(BaseCallback):
    """Records :func:`mean_policy` every ``every`` steps: where the policy pushes the robot, over time."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every = every
        self.trace: list[tuple[int, list[float]]] = []

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every < self.training_env.num_envs:
            self.trace.append((self.num_timesteps, [round(float(p), 3) for p in mean_policy(self.model)]))
        return True


def evaluate_model(model: A2C, condition: Condition, deterministic: bool) -> dict[str, float]:
    """Success rate and mean steps on the open-grid scenario set, in this process."""
    scenarios = read_scenarios(SCENARIOS)
    agent_class = EdgeRaysAgent if condition.edge_rays else PolicyAgent
    settings = env_settings(obstacles=0, observation="paper", **condition.env)
    agent = agent_class(model, settings, name=condition.name, deterministic=deterministic, seed=0)
    result = evaluate(lambda s: InProcessSession(**s), agent, scenarios, num_envs=64)
    summary = summarize(agent.name, [episode_metrics(e, scenarios[e.scenario]) for e in result.episodes])
    return {"success": float(summary.success) / 100, "steps": float(summary.mean_steps)}


def run_one(condition: Condition, seed: int, steps: int, save_dir: Path | None) -> dict[str, Any]:
    """Train one A2C of ``condition`` with ``seed`` for ``steps`` steps; evaluate it."""
    configure_torch()  # as covrl train does
    params = default_hyperparams("a2c")
    params.update(condition.overrides)
    env_kwargs = env_settings(obstacles=0, seed=seed, observation="paper", **condition.env)
    venv: VecEnv = RemoteVecEnv(condition.n_envs, client=InProcessClient(), **env_kwargs)
    if condition.wrapper is not None:
        venv = condition.wrapper(venv)
    started = time.time()
    try:
        model = A2C("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **model_kwargs(params))
        model.set_logger(quiet_logger())
        stats, drift = TrainStats(), DriftTrace(max(steps // 20, 1))
        model.learn(total_timesteps=steps, callback=[stats, drift])
    finally:
        venv.close()
    train_seconds = time.time() - started
    tail = stats.rows[-max(1, len(stats.rows) // 5):]
    mean = lambda key: float(np.mean([r[key] for r in tail if key in r])) if tail else float("nan")  # noqa: E731
    row: dict[str, Any] = {
        "condition": condition.name,
        "what": condition.what,
        "seed": seed,
        "steps": steps,
        "train_seconds": round(train_seconds, 1),
        "entropy": -mean("train/entropy_loss"),
        "value_loss": mean("train/value_loss"),
        "explained_variance": mean("train/explained_variance"),
        "train_ep_len": float(np.mean([e["l"] for e in model.ep_info_buffer])) if model.ep_info_buffer else float("nan"),
        "train_ep_rew": float(np.mean([e["r"] for e in model.ep_info_buffer])) if model.ep_info_buffer else float("nan"),
        "state_dependence": state_dependence(model),
        "drift": drift.trace,
    }
    for mode, deterministic in (("sampled", False), ("argmax", True)):
        result = evaluate_model(model, condition, deterministic)
        row[f"success_{mode}"], row[f"steps_{mode}"] = result["success"], result["steps"]
    if save_dir is not None:
        settings = {"algo": "a2c", "env": env_kwargs, "hyperparams": params, "seed": seed, "n_envs": condition.n_envs,
                    "total_steps": steps, "study_condition": condition.name}  # fmt: skip
        row["checkpoint"] = str(save_checkpoint(model, save_dir / f"{condition.name}-seed{seed}-{steps}.zip", settings))
    return row


# --- The table ----------------------------------------------------------------------------------


def table(rows: list[dict[str, Any]]) -> str:
    """A markdown table: one line per condition and step count, means over seeds (and their range)."""
    lines = [
        "| condition | steps | seeds | success sampled % | success argmax % | mean steps sampled | state dependence | entropy | explained var. | min/run |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    latest = {(row["condition"], row["steps"], row["seed"]): row for row in rows}  # a run repeated: its last row
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for row in latest.values():
        groups.setdefault((row["condition"], row["steps"]), []).append(row)
    for (name, steps), group in groups.items():
        pick = lambda key: np.array([r[key] for r in group], dtype=float)  # noqa: E731
        sampled = pick("success_sampled") * 100
        lines.append(
            f"| {name} | {steps // 1000}k | {len(group)} | {sampled.mean():.0f} ({sampled.min():.0f}-{sampled.max():.0f}) "
            f"| {pick('success_argmax').mean() * 100:.0f} | {pick('steps_sampled').mean():.1f} "
            f"| {pick('state_dependence').mean():.3f} | {pick('entropy').mean():.2f} "
            f"| {pick('explained_variance').mean():.2f} | {pick('train_seconds').mean() / 60:.1f} |"
        )
    return "\n".join(lines)


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a study file (none if it does not exist)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def main(argv: list[str] | None = None) -> int:
    """``python -m experiments.a2c_study``: run conditions x seeds, append rows, print the table."""
    parser = argparse.ArgumentParser(prog="python -m experiments.a2c_study", description=__doc__.split("\n\n")[0])
    parser.add_argument("--condition", action="append", choices=sorted(CONDITIONS), help="repeatable (default: all)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--out", type=Path, default=Path("results/a2c-study.jsonl"))
    parser.add_argument("--save-dir", type=Path, default=None, help="also save every trained model there")
    parser.add_argument("--skip-done", action="store_true", help="skip condition/seed/steps already in --out")
    parser.add_argument("--table", type=Path, default=None, help="only print the table of this study file")
    args = parser.parse_args(argv)
    if args.table is not None:
        print(table(read_rows(args.table)))
        return 0
    done = {(r["condition"], r["seed"], r["steps"]) for r in read_rows(args.out)} if args.skip_done else set()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # Every condition's first seed before any second one: a broad look early, then the repeats.
    for seed in args.seeds:
        for name in args.condition or list(CONDITIONS):
            if (name, seed, args.steps) in done:
                continue
            row = run_one(CONDITIONS[name], seed, args.steps, args.save_dir)
            with args.out.open("a") as out:
                out.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)
    print(table(read_rows(args.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
