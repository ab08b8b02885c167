"""``python -m covrl.sim_server``: the simulator commands without the ``covrl`` wrapper.

``python -m covrl.sim_server serve ...`` is ``covrl sim serve ...``; ``list``, ``router`` and
``scenarios`` are there too.
"""

from __future__ import annotations

import argparse
import sys

from covrl.sim_server.cli import add_list_parser, add_router_parser, add_scenarios_parser, add_serve_parser


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``python -m covrl.sim_server`` with the ``serve``, ``list``, ``router`` and ``scenarios`` subcommands."""
    parser = argparse.ArgumentParser(prog="python -m covrl.sim_server", description="covrl coverage simulator.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in (add_serve_parser, add_list_parser, add_router_parser, add_scenarios_parser):
        add(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``python -m covrl.sim_server`` with ``argv`` (default: the process arguments); return the exit code."""
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
