"""``covrl conformance``: check a running simulator against PROTOCOL.md."""

from __future__ import annotations

import argparse
import json
import sys

from covrl.protocol.conformance import all_passed, format_results, run_conformance


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``conformance`` subcommand to the ``covrl`` command.

    :param subparsers: the top-level parser's subparsers
    """
    parser = subparsers.add_parser(
        "conformance",
        help="check a running simulator against the protocol (PROTOCOL.md)",
        description="Run the black-box conformance suite against a running covrl simulator. "
        "Prints PASS/FAIL/SKIP per check and exits 1 when any check failed.",
    )
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="Zenoh endpoint of the simulator or a router, e.g. tcp/127.0.0.1:7447 "
                        "(repeatable; default: Zenoh multicast scouting)")
    parser.add_argument("--sim", metavar="ID", default=None,
                        help="id of the simulator to check (default: the first one discovered)")
    parser.add_argument("--timeout", type=float, default=5.0, metavar="S",
                        help="seconds to wait for discovery and for each reply (default 5)")
    parser.add_argument("--zenoh-config", metavar="FILE", default=None, help="a Zenoh JSON5 configuration file")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the suite with the parsed arguments and print the results.

    :param args: the parsed ``conformance`` arguments
    :return: 0 when every check passed, 1 when one failed, 2 when the suite could not start
    """
    try:
        results = run_conformance(args.connect, sim_id=args.sim, timeout=args.timeout,
                                  config_file=args.zenoh_config)
    except ValueError as exc:
        print(f"covrl conformance: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps([r.to_dict() for r in results], indent=2))
    else:
        print(format_results(results))
    return 0 if all_passed(results) else 1
