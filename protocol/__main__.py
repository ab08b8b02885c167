"""``python -m covrl.protocol conformance ...``: the protocol's commands without the ``covrl`` script."""

import argparse
import sys

from covrl.protocol.cli import register


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the chosen protocol subcommand; return its exit code."""
    parser = argparse.ArgumentParser(prog="python -m covrl.protocol", description="covrl protocol tools")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    register(subparsers)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
