"""The ``covrl`` command: one entry point whose subcommands live in each package's ``cli.py``.

Each package exposes ``register(subparsers)``, which adds its subcommands and sets
``func`` on each subparser to a callable ``func(args) -> int`` (the exit code).
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import sys

from covrl import __version__

# Packages whose cli.register() adds subcommands, in the order of ``covrl --help``.
_COMMAND_MODULES = (
    "covrl.sim_server.cli",
    "covrl.protocol.cli",
    "covrl.trainer.cli",
    "covrl.evaluation.cli",
    "covrl.benchmarks.cli",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every subcommand that is installed."""
    parser = argparse.ArgumentParser(
        prog="covrl",
        description="Coverage path planning with deep RL: simulator, protocol and trainer.",
    )
    parser.add_argument("--version", action="version", version=f"covrl {__version__} (protocol {_protocol_version()})")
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


def _protocol_version() -> str:
    from covrl.protocol.version import PROTOCOL_VERSION

    return PROTOCOL_VERSION


def command_parser(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.ArgumentParser:
    """The (sub)command parser that ``argv`` reaches, e.g. ``covrl sim list``'s for ``["sim", "list", ...]``."""
    while True:
        subparsers = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        name = next((word for word in argv if subparsers and word in subparsers[0].choices), None)
        if name is None:
            return parser
        parser = subparsers[0].choices[name]
        argv = argv[argv.index(name) + 1 :]


def refuse_unknown(parser: argparse.ArgumentParser, argv: list[str], unknown: list[str]) -> None:
    """Exit 2 on unknown arguments like argparse does, suggesting the closest option of the command (``--algorithm``: ``--algo``)."""
    command = command_parser(parser, argv)
    options = [option for action in command._actions for option in action.option_strings if option.startswith("--")]
    hints = []
    for word in unknown:
        if word.startswith("--"):
            close = difflib.get_close_matches(word.partition("=")[0], options, n=1, cutoff=0.6)
            close = close or [option for option in options if word.startswith(option) or option.startswith(word.partition("=")[0])][:1]
            if close:
                hints.append(f"{word}: did you mean {close[0]}?")
    hint = f" ({'; '.join(hints)})" if hints else f"; see {command.prog} --help"
    command.error(f"unrecognized arguments: {' '.join(unknown)}{hint}")


def main(argv: list[str] | None = None) -> int:
    """Run ``covrl`` with ``argv`` (default: the process arguments) and return its exit code
    (130 after Ctrl-C, as a shell reports a command stopped by SIGINT)."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        refuse_unknown(parser, argv, unknown)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:  # Ctrl-C in a command that has nothing of its own to say about it
        print(f"covrl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
