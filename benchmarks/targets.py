"""The performance targets of issues 6 and 15, checked against a run's results (never in tests)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class Target:
    """One target and how a run fared.

    :param name: what is compared
    :param goal: the bound, in words (e.g. ``"<= 1.5x"``)
    :param value: the measured ratio (None when the suite did not run)
    :param met: whether the ratio is within the bound (None when not measured)
    """

    name: str
    goal: str
    value: float | None
    met: bool | None


def _channel_row(results: dict[str, Any], num_envs: int) -> dict[str, Any] | None:
    return next((r for r in results.get("channel", []) if r["num_envs"] == num_envs), None)


def _train_row(results: dict[str, Any], setting: str) -> dict[str, Any] | None:
    return next((r for r in results.get("train", []) if r["setting"] == setting), None)


def _check(name: str, goal: str, value: float | None, at_most: float | None = None, at_least: float | None = None) -> Target:
    if value is None:
        return Target(name, goal, None, None)
    met = (at_most is None or value <= at_most) and (at_least is None or value >= at_least)
    return Target(name, goal, value, met)


def evaluate(suites: dict[str, Any]) -> list[dict[str, Any]]:
    """Check the targets on the results of the suites that ran.

    :param suites: ``{"sim": [...], "channel": [...], "train": [...], "gym": [...]}`` (any subset)
    :return: one :class:`Target` (as a dict) per target
    """
    one = _channel_row(suites, 1)
    many = _channel_row(suites, 64)
    targets = [
        _check("1 env: remote step p50 / raw echo p50", "<= 1.5x",
               one and one["ratios"]["remote_p50_over_echo_p50"], at_most=1.5),
        _check("64 envs: remote / in-process env-steps/s", ">= 0.8x",
               many and many["ratios"]["remote_over_in_process_steps"], at_least=0.8),
    ]  # fmt: skip
    for setting in ("paper", "throughput"):
        row = _train_row(suites, setting)
        targets.append(
            _check(f"PPO fps ({setting} setting): remote / in-process", ">= 0.9x",
                   row and row["ratios"]["fps"], at_least=0.9)  # fmt: skip
        )
    for way, name in (("overlap", "overlapped"), ("lookahead", "lookahead")):  # issue 15: the second core
        for setting, bound in (("paper", 0.8), ("throughput", 1.0)):
            row = _train_row(suites, setting)
            targets.append(
                _check(f"PPO fps ({setting} setting): {name} remote / in-process", f">= {bound}x",
                       row and row.get(f"{way}_ratios", {}).get("fps"), at_least=bound)  # fmt: skip
            )
    make_vec = next((r for r in suites.get("gym", []) if r["kind"] == "make_vec"), None)
    targets.append(
        _check("16 envs: gymnasium.make_vec / RemoteVecEnv env-steps/s", ">= 0.9x",
               make_vec and make_vec["over_remote_vec_env"], at_least=0.9)  # fmt: skip
    )
    exp1 = next(iter(suites.get("exp1", [])), None)
    targets.append(
        _check("Exp 1 (PPO, 500k steps) wall time: through Zenoh / in-process", "<= 1.0x",
               exp1 and exp1["ratio"], at_most=1.0)  # fmt: skip
    )
    return [asdict(target) for target in targets]
