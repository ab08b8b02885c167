"""``covrl bench [sim|channel|train|gym|update|teacher|exp1|all] [--json] [--out FILE] [--quick]``.

Runs the suites in one process (starting the simulator and echo processes it needs), then
prints the Markdown report (or, with ``--json``, the raw results) and, with ``--out``, writes
the Markdown report to a file: ``covrl bench all --out BENCHMARKS.md`` regenerates the
repository's ``BENCHMARKS.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

SUITES = ("sim", "channel", "train", "gym", "update", "teacher", "exp1")


def _suite_runner(name: str) -> Callable[[bool], list[dict[str, Any]]]:
    """The ``run(quick)`` function of suite ``name`` (imported late: torch loads slowly)."""
    if name == "sim":
        from covrl.benchmarks.core import run
    elif name == "channel":
        from covrl.benchmarks.channel import run
    elif name == "gym":
        from covrl.benchmarks.gym_api import run
    elif name == "update":
        from covrl.benchmarks.update import run
    elif name == "teacher":
        from covrl.benchmarks.teacher import run
    elif name == "exp1":
        from covrl.benchmarks.exp1 import run
    else:
        from covrl.benchmarks.training import run
    return run


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``bench`` to the ``covrl`` command.

    :param subparsers: the ``covrl`` command's subparsers
    """
    parser = subparsers.add_parser(
        "bench",
        help="benchmark the simulator, the Zenoh channel, PPO training and the gymnasium vector env",
        description="Measure simulator steps/s, Zenoh step latency against a raw echo, and SB3 PPO "
        "frames per second remote versus in-process, and env-steps/s of gymnasium.make_vec against SB3's "
        "RemoteVecEnv, the imitation teacher's labelling in this process and in worker processes, and the wall time of the paper's Exp 1 (PPO, 500k steps) through Zenoh and in-process "
        "(the longest suite: minutes); print a Markdown report or JSON.",
    )
    parser.add_argument("suite", nargs="?", choices=(*SUITES, "all"), default="all", help="what to measure (default: all)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON instead of Markdown")
    parser.add_argument("--out", metavar="FILE", help="also write the Markdown report to FILE (e.g. BENCHMARKS.md)")
    parser.add_argument("--quick", action="store_true", help="short loops and one repeat: a smoke run, not for the report")
    parser.set_defaults(func=run_bench_command)


def command_line(args: argparse.Namespace) -> str:
    """The ``covrl bench`` command that reproduces ``args`` (written into the report)."""
    words = ["covrl", "bench", args.suite]
    if args.quick:
        words.append("--quick")
    if args.out:
        words += ["--out", Path(args.out).name if Path(args.out).is_absolute() else args.out]
    return " ".join(words)


def run_bench(suites: tuple[str, ...], quick: bool, command: str) -> dict[str, Any]:
    """Run ``suites`` and collect their results with the machine's description and the targets.

    :param suites: names among :data:`SUITES`
    :param quick: smoke-run sizes
    :param command: the command line, for the report
    :return: ``{"command", "started", "seconds", "quick", "machine", "load_after", "suites", "targets"}``
    """
    from covrl.benchmarks.machine import describe_machine, load_average
    from covrl.benchmarks.targets import evaluate

    results: dict[str, Any] = {
        "command": command,
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "quick": quick,
        "machine": describe_machine(),
        "suites": {},
    }
    start = time.monotonic()
    for name in suites:
        print(f"covrl bench: running {name} ...", file=sys.stderr, flush=True)
        results["suites"][name] = _suite_runner(name)(quick)
    results["seconds"] = time.monotonic() - start
    results["load_after"] = load_average()
    results["targets"] = evaluate(results["suites"])
    return results


def run_bench_command(args: argparse.Namespace) -> int:
    """``covrl bench``: run, then print Markdown or JSON and optionally write ``--out``.

    :return: 0
    """
    from covrl.benchmarks.report import render

    suites = SUITES if args.suite == "all" else (args.suite,)
    results = run_bench(suites, args.quick, command_line(args))
    markdown = render(results)
    if args.out:
        Path(args.out).write_text(markdown)
        print(f"covrl bench: wrote {args.out}", file=sys.stderr)
    print(json.dumps(results, indent=2) if args.json else markdown)
    return 0
