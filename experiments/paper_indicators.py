"""What the paper's training indicators (Tables 3 and 5) say about its training episodes.

For each row of Tables 3 and 5 (mean reward and mean episode length of the training episodes at a
saved step count) and for each covrl model trained in the same setting, the success rates that
these two means allow under the paper's reward with the paper's 500-step cap (and, for the
paper's rows, with 200: :func:`covrl.evaluation.indicators.success_bounds`), and the episode caps
under which the two means can come from the paper's reward at all.

Usage::

    python -m experiments.paper_indicators            # Markdown tables on stdout
"""

from __future__ import annotations

import argparse
from pathlib import Path

from covrl.agents.checkpoints import read_settings
from covrl.evaluation.indicators import checkpoint_success_bounds, paper_success_bounds
from covrl.evaluation.paper import TRAINING_ROWS

MODELS = Path(__file__).resolve().parent.parent / "models"


def feasible_caps(mean_return: float, mean_length: float, obstacles: int, caps: range = range(26, 501)) -> list[int]:
    """The episode caps under which the two means can come from the paper's reward."""
    return [cap for cap in caps if cap >= mean_length and paper_success_bounds(mean_return, mean_length, obstacles, cap).feasible]


def _caps(caps: list[int]) -> str:
    return "none" if not caps else f"{caps[0]}-{caps[-1]}"


def paper_table() -> list[str]:
    """The Markdown table of the paper's rows."""
    lines = [
        "| table | row | mean reward / length | training success the means allow, cap 500 | cap 200 | caps that allow the means |",
        "|---|---|---|---|---|---|",
    ]
    every: set[int] | None = None
    for row in TRAINING_ROWS:
        mean_return, mean_length = row.numbers
        at_500, at_200 = (paper_success_bounds(mean_return, mean_length, row.obstacles, cap) for cap in (500, 200))
        caps = feasible_caps(mean_return, mean_length, row.obstacles)
        every = set(caps) if every is None else every & set(caps)
        lines.append(
            f"| {row.table} | {row.label} | {mean_return:.2f} / {mean_length:.2f} | {at_500.describe()} | {at_200.describe()} "
            f"| {_caps(caps)} |"
        )
    lines += ["", f"Caps that allow every row: {_caps(sorted(every or ()))}."]
    return lines


def covrl_table(models: Path = MODELS) -> list[str]:
    """The Markdown table of covrl's 9 x 9 models with the paper's observation (top-level zips and milestones)."""
    lines = ["| covrl model | mean reward / length | training success the means allow (its cap) |", "|---|---|---|"]
    paths = sorted(models.glob("*.zip")) + sorted(models.glob("*/checkpoints/milestone_*.zip"))
    for path in paths:
        settings = read_settings(path)
        bounds, training = checkpoint_success_bounds(settings), settings.get("training") or {}
        if bounds is None or settings["env"].get("observation") != "paper":
            continue
        mean_return, mean_length = training["ep_rew_mean"], training["ep_len_mean"]
        lines.append(f"| `{path.relative_to(models)}` | {mean_return:.2f} / {mean_length:.2f} | {bounds.describe()} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    """Print both tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, default=MODELS, help="folder of covrl models (default: models/)")
    args = parser.parse_args(argv)
    print("\n".join(paper_table() + [""] + covrl_table(args.models)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
