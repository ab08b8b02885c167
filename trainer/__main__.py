"""``python -m covrl.trainer ...`` is ``covrl train ...``."""

import argparse
import sys

from covrl.trainer.cli import register


def main(argv: list[str] | None = None) -> int:
    """
    Parse ``argv`` as the arguments of ``covrl train`` and run it.

    :return: the exit code.
    """
    parser = argparse.ArgumentParser(prog="python -m covrl.trainer")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["train", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
