"""Training curves drawn with matplotlib (Agg, no display): of a run, from its TensorBoard logs,
or of a ``covrl imitate`` checkpoint, from the per-round record it carries.

Every directory under the run that holds ``events.out.tfevents.*`` files is read with
TensorBoard's ``EventAccumulator``; each scalar tag gets one panel, each event directory one
line (labelled by its path relative to the run). An imitation checkpoint gets one panel per
round statistic, one line per ``covrl imitate`` run it went through (``--init`` chains them).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

from covrl.rules.files import write_atomic

DEFAULT_TAGS = ("rollout/ep_rew_mean", "rollout/ep_len_mean", "coverage/success_rate")


def event_dirs(run: str | Path) -> list[Path]:
    """Directories under ``run`` (itself included) that hold TensorBoard event files, sorted."""
    run = Path(run)
    return sorted({path.parent for path in run.rglob("events.out.tfevents.*")})


def load_scalars(
    run: str | Path, tags: tuple[str, ...] = DEFAULT_TAGS, until: int | None = None
) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Read scalar series from every event directory of ``run``.

    :param run: the run directory (``covrl train --out DIR``).
    :param tags: the scalar tags to read.
    :param until: keep only the points logged at or before this step (the curves of a milestone
        while the run goes on).
    :return: ``{tag: {label: (steps, values)}}``, only tags and directories that have data.
    :raises ValueError: when ``run`` holds no event file.
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = Path(run)
    dirs = event_dirs(run)
    if not dirs:
        raise ValueError(f"no TensorBoard event files under {run}; train with: covrl train --out {run}")
    series: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for directory in dirs:
        accumulator = EventAccumulator(str(directory), size_guidance={"scalars": 0})
        accumulator.Reload()
        available = set(accumulator.Tags().get("scalars", []))
        label = str(directory.relative_to(run)) if directory != run else run.name
        for tag in tags:
            if tag in available:
                events = [e for e in accumulator.Scalars(tag) if until is None or e.step <= until]
                if not events:
                    continue
                steps = np.array([e.step for e in events])
                values = np.array([e.value for e in events])
                series.setdefault(tag, {})[label] = (steps, values)
    return series


# Round statistics of covrl imitate (trainer.imitation), in panel order.
IMITATION_TAGS = ("success", "length", "agreement")


def imitation_series(settings: dict) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """The per-round statistics of a ``covrl imitate`` checkpoint's settings, as plot series.

    :param settings: the checkpoint's settings (:func:`covrl.agents.checkpoints.read_settings`).
    :return: ``{statistic: {"run N": (steps, values)}}``, the first run first, each round at the
        environment step count it ended on.
    :raises ValueError: when the checkpoint was not trained by ``covrl imitate``.
    """
    phases, phase = [], settings.get("imitation")
    if not phase:
        raise ValueError("the checkpoint holds no imitation record (it was not trained by covrl imitate)")
    while phase:
        phases.insert(0, phase)
        phase = phase.get("before")
    series: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    done = 0
    for number, phase in enumerate(phases, start=1):
        history, per_round = phase["history"], phase["steps"] / phase["rounds"]
        steps = np.array([entry.get("steps", done + per_round * (k + 1)) for k, entry in enumerate(history)])
        for tag in IMITATION_TAGS:
            series.setdefault(tag, {})[f"run {number}"] = (steps, np.array([entry[tag] for entry in history]))
        done = steps[-1] if len(steps) else done
    return series


def plot_curves(run: str | Path, out: str | Path, tags: tuple[str, ...] = DEFAULT_TAGS, until: int | None = None) -> Path:
    """Draw one panel per tag found in the run's logs and save the figure (atomically).

    :param run: the run directory.
    :param out: the image path (format from the suffix, e.g. ``curves.png``).
    :param tags: scalar tags to draw, in panel order.
    :param until: draw only up to this step (see :func:`load_scalars`).
    :return: the path written.
    :raises ValueError: when none of ``tags`` is logged in the run.
    """
    series = load_scalars(run, tags, until)
    found = [tag for tag in tags if tag in series]
    if not found:
        before = "" if until is None else f" at or before step {until}"
        raise ValueError(f"none of {', '.join(tags)} is logged under {run}{before}; pick tags with --tag")
    return _draw(series, found, Path(run).name, out)


def plot_imitation(checkpoint: str | Path, out: str | Path) -> Path:
    """Draw a ``covrl imitate`` checkpoint's round statistics (see :func:`imitation_series`).

    :raises ValueError: when ``checkpoint`` is not a covrl checkpoint trained by ``covrl imitate``.
    """
    from covrl.agents.checkpoints import read_settings

    series = imitation_series(read_settings(checkpoint))
    return _draw(series, list(IMITATION_TAGS), f"{Path(checkpoint).stem}: DAgger rounds (the policy's own episodes)", out)


def axis_steps_label(steps: float, _position: object = None) -> str:
    """A step count as an axis label: ``0``, ``500``, ``200k``, ``1.5M``, ``40M``.

    Unlike :func:`covrl.evaluation.paper.steps_label` (milestone file names, which stay exact
    integers such as ``2048``), a tick between round numbers may read ``1.5M``.
    """
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(steps) >= scale:
            return f"{steps / scale:.4g}{suffix}"
    return f"{steps:.4g}"


def _draw(series: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]], found: list[str], title: str, out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    figure, axes = plt.subplots(1, len(found), figsize=(4.5 * len(found), 3.4), squeeze=False)
    for axis, tag in zip(axes[0], found):
        for label, (steps, values) in series[tag].items():
            axis.plot(steps, values, label=label, linewidth=1.2, marker="o" if len(steps) < 30 else None, markersize=3)
        axis.set_title(tag)
        axis.set_xlabel("steps")
        axis.xaxis.set_major_formatter(FuncFormatter(axis_steps_label))  # 200k, 1.5M: long integers overlap
        axis.grid(alpha=0.3)
        if len(series[tag]) > 1:
            axis.legend(fontsize=7)
    figure.suptitle(title)
    figure.tight_layout()
    buffer = io.BytesIO()
    suffix = Path(out).suffix.lstrip(".").lower() or "png"
    figure.savefig(buffer, format=suffix, dpi=110)
    plt.close(figure)
    return write_atomic(out, buffer.getvalue())


def add_plot_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``plot`` to the ``covrl`` subcommands."""
    parser = subparsers.add_parser(
        "plot",
        help="draw a run's training curves from its TensorBoard logs",
        description="Plot scalar curves (default: mean episode reward, mean episode length, success rate) "
        "over training steps from the TensorBoard event files under a run directory, or a covrl imitate "
        "checkpoint's DAgger rounds (success, episode length, agreement with the planner).",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", metavar="DIR", help="run directory (covrl train --out DIR)")
    source.add_argument("--model", metavar="FILE", help="a covrl imitate checkpoint: its DAgger rounds' statistics")
    parser.add_argument("--out", required=True, metavar="FILE", help="image to write, e.g. curves.png")
    parser.add_argument("--tag", action="append", metavar="TAG", help=f"scalar tag to plot (repeatable; default {', '.join(DEFAULT_TAGS)})")
    parser.add_argument("--until", type=int, metavar="STEPS",
                        help="draw a run's curves only up to this step (a milestone's curves while the run goes on)")
    parser.set_defaults(func=run_plot)
    return parser


def run_plot(args: argparse.Namespace) -> int:
    """``covrl plot``: 0 on success, 2 when the run has no such logs (or the model no such record)."""
    try:
        if args.model:
            path = plot_imitation(args.model, args.out)
        else:
            path = plot_curves(args.run, args.out, tuple(args.tag) if args.tag else DEFAULT_TAGS, args.until)
    except (OSError, ValueError) as exc:
        print(f"covrl plot: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0
