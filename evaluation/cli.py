"""Command line of the evaluation side: ``covrl eval``, ``render``, ``plot``, ``watch`` and ``results``.

``register(subparsers)`` adds them to the ``covrl`` command; each subparser sets
``func(args) -> int`` (the exit code). Heavy libraries (SB3, Pillow, matplotlib, TensorBoard)
are imported only by the command that needs them.
"""

from __future__ import annotations

import argparse

from covrl.evaluation.evaluate_cmd import add_eval_parser
from covrl.evaluation.plot import add_plot_parser
from covrl.evaluation.render import add_render_parser
from covrl.evaluation.results import add_results_parser
from covrl.evaluation.watch import add_watch_parser


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``eval``, ``render``, ``plot``, ``watch`` and ``results`` to ``subparsers``.

    :param subparsers: the ``covrl`` command's subparsers.
    """
    add_eval_parser(subparsers)
    add_render_parser(subparsers)
    add_plot_parser(subparsers)
    add_watch_parser(subparsers)
    add_results_parser(subparsers)
