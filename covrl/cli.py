"""The ``covrl`` command: one entry point whose subcommands live in each package's ``cli.py``.

Each package exposes ``register(subparsers)``, which adds its subcommands and sets
``func`` on each subparser to a callable ``func(args) -> int`` (the exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Packages whose cli.register() adds subcommands, in the order of ``covrl --help``.
_COMMAND_MODULES = (
    "sim_server.cli",
    "protocol.cli",
    "trainer.cli",
    "evaluation.cli",
    "benchmarks.cli",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every subcommand that is installed."""
    parser = argparse.ArgumentParser(
        prog="covrl",
        description="Coverage path planning with deep RL: simulator, protocol and trainer.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            # Tolerate only the command module (or its package) being absent, never a broken
            # import inside it.
            if exc.name not in (name, name.partition(".")[0]):
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``covrl`` with ``argv`` (default: the process arguments) and return its exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
