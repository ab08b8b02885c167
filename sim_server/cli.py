"""Command line of the simulator side: ``covrl sim serve|list``, ``covrl router``, ``covrl scenarios``.

``register(subparsers)`` adds these to the ``covrl`` command; ``python -m covrl.sim_server`` offers
the same subcommands at top level (``python -m covrl.sim_server serve ...`` == ``covrl sim serve ...``).
Each subparser sets ``func(args) -> int`` (the exit code).
"""

from __future__ import annotations

import argparse
import json
import logging
import secrets
import signal
import sys
import threading
import time
from typing import Any

import numpy as np

from covrl.protocol.keys import validate_id
from covrl.rules.floors import LAYOUTS as FLOOR_LAYOUTS
from covrl.rules.floors import aisles_layout, rooms_layout

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
DEFAULT_ROUTER_LISTEN = "tcp/0.0.0.0:7447"
# The Zenoh message cap of a simulator is its --max-request-bytes plus this much for the
# request's framing, so that a request just above the limit still gets a ``too_large`` reply
# and anything much larger is dropped by Zenoh before it is buffered.
ZENOH_MESSAGE_HEADROOM = 64 * 1024
# The Zenoh message cap of ``covrl router`` (a smaller one in its configuration file is kept);
# Zenoh's own default is 1 GiB.
ROUTER_MAX_MESSAGE_SIZE = 16 * 1024 * 1024
SWITCH_INTERVAL_SECONDS = 0.001
LOG_LEVELS = ("debug", "info", "warning", "error")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``sim`` (with ``serve`` and ``list``), ``router`` and ``scenarios`` to ``subparsers``.

    :param subparsers: the ``covrl`` command's subparsers
    """
    sim = subparsers.add_parser("sim", help="run or list coverage simulators", description="Run or list coverage simulators.")
    sim_commands = sim.add_subparsers(dest="sim_command", metavar="COMMAND", required=True)
    add_serve_parser(sim_commands)
    add_list_parser(sim_commands)
    add_router_parser(subparsers)
    add_scenarios_parser(subparsers)


# ---------------------------------------------------------------------- argument types


def _sim_id(value: str) -> str:
    try:
        return validate_id(value, "simulator id")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive_int(value: str) -> int:
    try:
        number = int(value)
    except ValueError:
        number = 0
    if number < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value!r}")
    return number


def _non_negative_int(value: str) -> int:
    try:
        number = int(value)
    except ValueError:
        number = -1
    if number < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value!r}")
    return number


def _setup_logging(level: str) -> None:
    """Log to stderr, one line per record."""
    logging.basicConfig(
        level=level.upper(), stream=sys.stderr, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )


class StopSignal:
    """Catches SIGINT and SIGTERM from the moment it is created (call from the main thread).

    Installing the handlers before Zenoh opens means a signal at any point of the startup
    still leads to a clean shutdown.
    """

    def __init__(self) -> None:
        self.name: str | None = None
        self._event = threading.Event()
        signal.signal(signal.SIGINT, self._handle)
        signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum: int, _frame: Any) -> None:
        self.name = signal.Signals(signum).name
        self._event.set()

    def wait(self) -> str:
        """Block until a signal arrives; return its name (e.g. ``"SIGTERM"``)."""
        while not self._event.wait(0.5):
            pass
        return self.name or "signal"


def describe_endpoints(listen: list[str] | None, connect: list[str] | None, config_file: str | None) -> str:
    """How a ready line names where a process can be reached.

    :return: the listen endpoints, else the connect endpoints, else the configuration used
    """
    if listen:
        return ", ".join(listen)
    if connect:
        return "connect " + ", ".join(connect)
    if config_file:
        return f"the endpoints of {config_file}"
    return "zenoh defaults (multicast scouting)"


# ---------------------------------------------------------------------- sim serve


def add_serve_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``serve``: run a simulator until SIGINT/SIGTERM."""
    from covrl.sim_server.budget import DEFAULT_MAX_MEMORY_BYTES, DEFAULT_MAX_REQUEST_WORK
    from covrl.sim_server.server import DEFAULT_MAX_ENVS, DEFAULT_MAX_REQUEST_BYTES, DEFAULT_MAX_SESSIONS
    from covrl.sim_server.session import DEFAULT_MAX_SESSIONS_PER_CLIENT

    parser = subparsers.add_parser(
        "serve",
        help="run a coverage simulator",
        description="Run a coverage simulator serving the covrl protocol over Zenoh. Prints "
        "'covrl-sim <id> ready on <endpoints>' once serving; stops cleanly on SIGINT/SIGTERM.",
    )
    parser.add_argument("--listen", action="append", metavar="EP", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", metavar="EP", help="Zenoh endpoint to connect to, e.g. a router (repeatable)")
    parser.add_argument("--id", type=_sim_id, default=None, metavar="NAME", help="simulator id (default: sim-<8 random hex>)")
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file (endpoints above are added to it)")
    parser.add_argument("--max-sessions", type=_positive_int, default=DEFAULT_MAX_SESSIONS, metavar="N", help="most sessions open at once (default %(default)s)")
    parser.add_argument("--max-envs", type=_positive_int, default=DEFAULT_MAX_ENVS, metavar="N", help="most environments per session (default %(default)s)")
    parser.add_argument("--max-request-bytes", type=_positive_int, default=DEFAULT_MAX_REQUEST_BYTES, metavar="N", help="largest request payload accepted; Zenoh drops messages over N + 64 KiB (default %(default)s)")
    parser.add_argument("--max-sessions-per-client", type=_positive_int, default=DEFAULT_MAX_SESSIONS_PER_CLIENT, metavar="N", help="most sessions one client may hold (default %(default)s)")
    parser.add_argument("--max-request-work", type=_positive_int, default=DEFAULT_MAX_REQUEST_WORK, metavar="UNITS", help="work budget of one request: a session whose full reset costs more (per environment: 200 + 50 per obstacle + cells and 25 per layout drawn) is refused (default %(default)s)")
    parser.add_argument("--max-memory-mb", type=_positive_int, default=DEFAULT_MAX_MEMORY_BYTES // (1024 * 1024), metavar="MB", help="memory budget of all sessions together, estimated at create (default %(default)s)")
    parser.add_argument("--log-level", choices=LOG_LEVELS, default="info", help="log level of the stderr log (default %(default)s)")
    parser.set_defaults(func=run_serve)
    return parser


def run_serve(args: argparse.Namespace) -> int:
    """``serve``: run a simulator in this process until SIGINT/SIGTERM, then shut down cleanly.

    Prints ``covrl-sim <id> ready on <endpoints>`` (flushed) once serving.

    :return: 0 after a clean shutdown, 2 when Zenoh cannot be opened with the given options
    """
    from covrl.protocol.transport import open_zenoh
    from covrl.sim_server.server import SIMULATOR_NAME, SimServer

    stop = StopSignal()
    _setup_logging(args.log_level)
    logger = logging.getLogger("covrl.sim")
    # Light requests run on Zenoh's threads while a heavy one runs on the scheduler's worker:
    # a shorter GIL switch interval (default 5 ms) lets them through sooner.
    sys.setswitchinterval(SWITCH_INTERVAL_SECONDS)
    sim_id = args.id or f"sim-{secrets.token_hex(4)}"
    try:
        zsession = open_zenoh(
            connect=args.connect, listen=args.listen, config_file=args.zenoh_config,
            max_message_size=args.max_request_bytes + ZENOH_MESSAGE_HEADROOM,
        )
    except ValueError as exc:
        print(f"covrl sim serve: {exc}", file=sys.stderr)
        return 2
    server = SimServer(
        zsession,
        sim_id,
        max_sessions=args.max_sessions,
        max_envs=args.max_envs,
        max_request_bytes=args.max_request_bytes,
        max_sessions_per_client=args.max_sessions_per_client,
        max_request_work=args.max_request_work,
        max_memory_bytes=args.max_memory_mb * 1024 * 1024,
    )
    try:
        server.start()
        where = describe_endpoints(args.listen, args.connect, args.zenoh_config)
        logger.info("simulator %s serving on %s", sim_id, where)
        print(f"{SIMULATOR_NAME} {sim_id} ready on {where}", flush=True)
        logger.info("received %s: shutting down", stop.wait())
    finally:
        server.close()
        zsession.close()
    logger.info("simulator %s stopped", sim_id)
    return 0


# ---------------------------------------------------------------------- sim list


def add_list_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``list``: discover simulators and show their load."""
    parser = subparsers.add_parser(
        "list",
        help="list the simulators reachable and their load",
        description="Discover simulators (liveliness tokens), ask each for its status and print a table.",
    )
    parser.add_argument("--connect", action="append", metavar="EP", help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_CONNECT})")
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file")
    parser.add_argument("--timeout", type=float, default=2.0, metavar="SECONDS", help="seconds to watch for simulators, and to wait for each status (default %(default)s)")
    parser.set_defaults(func=run_list)
    return parser


def discover(zsession: Any, duration: float) -> list[str]:
    """Collect the simulator ids whose liveliness token is seen during ``duration`` seconds.

    A liveliness subscriber with history is used rather than a one-off liveliness ``get``: right
    after Zenoh opens, the tokens known to a router may not have reached this process yet, and a
    ``get`` would miss them.

    :param zsession: an open Zenoh session
    :param duration: how long to watch, in seconds
    :return: the ids alive at the end, sorted
    """
    import zenoh

    from covrl.protocol.keys import SIM_TOKEN_ALL, sim_id_from_token

    alive: set[str] = set()
    lock = threading.Lock()

    def on_token(sample: Any) -> None:
        try:
            sim_id = sim_id_from_token(sample.key_expr)
        except ValueError:
            return
        with lock:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(sim_id)
            else:
                alive.discard(sim_id)

    subscriber = zsession.liveliness().declare_subscriber(SIM_TOKEN_ALL, on_token, history=True)
    time.sleep(duration)
    subscriber.undeclare()
    with lock:
        return sorted(alive)


def query_status(zsession: Any, sim_id: str, timeout: float) -> dict[str, Any] | None:
    """Ask simulator ``sim_id`` for its ``status`` with a raw query (no handshake needed).

    :param zsession: an open Zenoh session
    :param sim_id: the simulator id
    :param timeout: seconds to wait for the reply
    :return: the status reply, or None when the simulator did not answer with one
    """
    from covrl.protocol.codec import decode_map, encode
    from covrl.protocol.keys import rpc_key

    for reply in zsession.get(rpc_key(sim_id, "status"), payload=encode({}), timeout=timeout):
        if reply.ok is not None:
            try:
                return decode_map(reply.ok.payload.to_bytes(), "status reply")
            except Exception:
                return None
    return None


def format_status_table(rows: list[tuple[str, dict[str, Any] | None]]) -> str:
    """Render ``(sim_id, status or None)`` rows as an aligned text table.

    :return: the table, a header line then one line per simulator
    """
    lines = [("ID", "SESSIONS", "ENVS", "STEPS/S")]
    for sim_id, status in rows:
        load = (status or {}).get("load") or {}
        if status is None:
            lines.append((sim_id, "-", "-", "no answer"))
        else:
            lines.append((sim_id, str(load.get("sessions", "?")), str(load.get("envs", "?")), f"{float(load.get('steps_per_second', 0.0)):.1f}"))
    widths = [max(len(line[i]) for line in lines) for i in range(4)]
    return "\n".join(
        "  ".join(cell.ljust(width) if i == 0 else cell.rjust(width) for i, (cell, width) in enumerate(zip(line, widths)))
        for line in lines
    )


def run_list(args: argparse.Namespace) -> int:
    """``list``: print one line per simulator found: id, sessions, envs, steps/s.

    :return: 0 when simulators were found, 1 when none was (a hint is printed), 2 on bad Zenoh options
    """
    from covrl.protocol.transport import open_zenoh

    connect = args.connect or ([] if args.zenoh_config else [DEFAULT_CONNECT])
    try:
        zsession = open_zenoh(connect=connect, config_file=args.zenoh_config)
    except ValueError as exc:
        print(f"covrl sim list: {exc}", file=sys.stderr)
        return 2
    try:
        sim_ids = discover(zsession, args.timeout)
        if not sim_ids:
            where = ", ".join(connect) or args.zenoh_config
            listen = next((endpoint for endpoint in connect if endpoint.startswith("tcp/")), DEFAULT_CONNECT)
            print(f"no simulator found via {where}; start one with: covrl sim serve --listen {listen}", file=sys.stderr)
            return 1
        print(format_status_table([(sim_id, query_status(zsession, sim_id, args.timeout)) for sim_id in sim_ids]))
    finally:
        zsession.close()
    return 0


# ---------------------------------------------------------------------- router


def add_router_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``router``: run a Zenoh router in this process."""
    parser = subparsers.add_parser(
        "router",
        help="run a Zenoh router that simulators and trainers connect to",
        description="Run a Zenoh router in-process until SIGINT/SIGTERM. Prints "
        "'covrl-router ready on <endpoints>' once listening.",
    )
    parser.add_argument("--listen", action="append", metavar="EP", help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER_LISTEN})")
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file")
    parser.add_argument("--log-level", choices=LOG_LEVELS, default="info", help="log level (default %(default)s)")
    parser.set_defaults(func=run_router)
    return parser


def run_router(args: argparse.Namespace) -> int:
    """``router``: open Zenoh in router mode and wait for SIGINT/SIGTERM.

    :return: 0 after a clean shutdown, 2 when the router cannot start
    """
    import zenoh

    from covrl.protocol.transport import make_config

    stop = StopSignal()
    _setup_logging(args.log_level)
    logger = logging.getLogger("covrl.router")
    listen = args.listen or ([] if args.zenoh_config else [DEFAULT_ROUTER_LISTEN])
    try:
        config = make_config(listen=listen, config_file=args.zenoh_config, max_message_size=ROUTER_MAX_MESSAGE_SIZE)
        config.insert_json5("mode", '"router"')
        zsession = zenoh.open(config)
    except (ValueError, zenoh.ZError) as exc:
        print(f"covrl router: cannot start the router on {listen}: {exc}", file=sys.stderr)
        return 2
    where = describe_endpoints(listen, None, args.zenoh_config)
    print(f"covrl-router ready on {where}", flush=True)
    logger.info("router listening on %s", where)
    try:
        logger.info("received %s: stopping the router", stop.wait())
    finally:
        zsession.close()
    logger.info("router stopped")
    return 0


# ---------------------------------------------------------------------- scenarios


def add_scenarios_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``scenarios``: write a JSON Lines file of completable layouts (random, rooms or aisles)."""
    parser = subparsers.add_parser(
        "scenarios",
        help="generate a JSON Lines file of completable layouts: the paper's random ones, rooms or aisles",
        description="Draw completable layouts and write them as JSON Lines (one Scenario per line), the "
        "format of create's 'scenarios' setting: the paper's uniformly random obstacles (--layout random), "
        "rooms joined by doorways (rooms) or rows of shelves with aisles between them (aisles).",
    )
    parser.add_argument("--layout", choices=("random", *FLOOR_LAYOUTS), default="random", help="kind of layout (default %(default)s)")
    parser.add_argument(
        "--obstacles", type=_non_negative_int, metavar="K",
        help="obstacles per layout: required with --layout random; with rooms or aisles, furniture cells added to the walls (default 0)",
    )  # fmt: skip
    parser.add_argument("--count", type=_positive_int, required=True, metavar="N", help="number of layouts")
    parser.add_argument("--seed", type=_non_negative_int, required=True, metavar="S", help="random seed (same seed, same layouts)")
    parser.add_argument("--size", type=_positive_int, default=9, metavar="CELLS", help="grid width and height (default %(default)s)")
    parser.add_argument("--room", type=int, metavar="CELLS", help="rooms: regions wider than this are cut by a wall (default 6)")
    parser.add_argument("--door", type=int, metavar="CELLS", help="rooms: doorway width (default 1)")
    parser.add_argument("--pitch", type=int, metavar="CELLS", help="aisles: cells from one shelf row to the next (default 3)")
    parser.add_argument("--cross-aisles", type=int, metavar="N", help="aisles: gaps through every shelf row (default 1)")
    parser.add_argument("--out", metavar="FILE", help="output file, written atomically (default: stdout)")
    parser.set_defaults(func=run_scenarios)
    return parser


# The options of each floor layout: (option, keyword of its generator).
_FLOOR_OPTIONS = {"rooms": (("room", "room"), ("door", "door")), "aisles": (("pitch", "pitch"), ("cross_aisles", "cross_aisles"))}


def run_scenarios(args: argparse.Namespace) -> int:
    """``scenarios``: draw ``--count`` completable layouts from ``np.random.default_rng(--seed)``.

    :return: 0, or 2 when no such layout can be drawn (e.g. too many obstacles) or an option does
        not apply to the layout
    """
    from covrl.rules.grid import MAX_SIZE, MIN_SIZE
    from covrl.rules.scenarios import random_layout, write_scenarios

    def refuse(message: str) -> int:
        print(f"covrl scenarios: {message}", file=sys.stderr)
        return 2

    if not MIN_SIZE <= args.size <= MAX_SIZE:
        return refuse(f"--size must be in {MIN_SIZE}..{MAX_SIZE}, got {args.size}")
    given = {option: getattr(args, option) for options in _FLOOR_OPTIONS.values() for option, _ in options}
    own = dict(_FLOOR_OPTIONS.get(args.layout, ()))
    stray = [option for option, value in given.items() if value is not None and option not in own]
    if stray:
        return refuse(f"--{stray[0].replace('_', '-')} does not apply to --layout {args.layout}")
    if args.layout == "random" and args.obstacles is None:
        return refuse("--layout random needs --obstacles K (obstacles per layout)")
    rng = np.random.default_rng(args.seed)
    if args.layout == "random":
        draw = lambda: random_layout(rng, args.size, args.size, args.obstacles, completable=True)  # noqa: E731
    else:
        generator = rooms_layout if args.layout == "rooms" else aisles_layout
        options = {keyword: given[option] for option, keyword in own.items() if given[option] is not None}
        draw = lambda: generator(rng, args.size, args.size, furniture=args.obstacles or 0, **options)  # noqa: E731
    try:
        scenarios = [draw() for _ in range(args.count)]
    except ValueError as exc:
        return refuse(str(exc))
    if args.out:
        try:
            write_scenarios(args.out, scenarios)
        except OSError as exc:
            return refuse(f"--out {args.out}: cannot write it ({exc.strerror or exc}); give a file in a folder you can write to")
    else:
        for scenario in scenarios:
            sys.stdout.write(json.dumps(scenario.to_dict()) + "\n")
        sys.stdout.flush()
    return 0
