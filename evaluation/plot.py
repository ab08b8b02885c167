"""Training curves of a run from its TensorBoard logs, drawn with matplotlib (Agg, no display).

Every directory under the run that holds ``events.out.tfevents.*`` files is read with
TensorBoard's ``EventAccumulator``; each scalar tag gets one panel, each event directory one
line (labelled by its path relative to the run).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

from covrl.files import write_atomic

DEFAULT_TAGS = ("rollout/ep_rew_mean", "rollout/ep_len_mean", "coverage/success_rate")


def event_dirs(run: str | Path) -> list[Path]:
    """Directories under ``run`` (itself included) that hold TensorBoard event files, sorted."""
    run = Path(run)
    return sorted({path.parent for path in run.rglob("events.out.tfevents.*")})


def load_scalars(run: str | Path, tags: tuple[str, ...] = DEFAULT_TAGS) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Read scalar series from every event directory of ``run``.

    :param run: the run directory (``covrl train --out DIR``).
    :param tags: the scalar tags to read.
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
                events = accumulator.Scalars(tag)
                steps = np.array([e.step for e in events])
                values = np.array([e.value for e in events])
                series.setdefault(tag, {})[label] = (steps, values)
    return series


def plot_curves(run: str | Path, out: str | Path, tags: tuple[str, ...] = DEFAULT_TAGS) -> Path:
    """Draw one panel per tag found in the run's logs and save the figure (atomically).

    :param run: the run directory.
    :param out: the image path (format from the suffix, e.g. ``curves.png``).
    :param tags: scalar tags to draw, in panel order.
    :return: the path written.
    :raises ValueError: when none of ``tags`` is logged in the run.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = load_scalars(run, tags)
    found = [tag for tag in tags if tag in series]
    if not found:
        raise ValueError(f"none of {', '.join(tags)} is logged under {run}; pick tags with --tag")
    figure, axes = plt.subplots(1, len(found), figsize=(4.5 * len(found), 3.4), squeeze=False)
    for axis, tag in zip(axes[0], found):
        for label, (steps, values) in series[tag].items():
            axis.plot(steps, values, label=label, linewidth=1.2)
        axis.set_title(tag)
        axis.set_xlabel("steps")
        axis.grid(alpha=0.3)
        if len(series[tag]) > 1:
            axis.legend(fontsize=7)
    figure.suptitle(Path(run).name)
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
        "over training steps from the TensorBoard event files under a run directory.",
    )
    parser.add_argument("--run", required=True, metavar="DIR", help="run directory (covrl train --out DIR)")
    parser.add_argument("--out", required=True, metavar="FILE", help="image to write, e.g. curves.png")
    parser.add_argument("--tag", action="append", metavar="TAG", help=f"scalar tag to plot (repeatable; default {', '.join(DEFAULT_TAGS)})")
    parser.set_defaults(func=run_plot)
    return parser


def run_plot(args: argparse.Namespace) -> int:
    """``covrl plot``: 0 on success, 2 when the run has no such logs."""
    try:
        path = plot_curves(args.run, args.out, tuple(args.tag) if args.tag else DEFAULT_TAGS)
    except (OSError, ValueError) as exc:
        print(f"covrl plot: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0
