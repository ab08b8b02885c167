"""``covrl watch``: a live terminal view of a running session, fed by the simulator's step stream.

The simulator publishes a Frame on ``covrl/sim/{sim}/stream/{stream}`` after each step and
reset while someone listens (PROTOCOL.md section 6); ``{stream}`` is the session's stream id
(the ``stream`` of its ``create`` reply, ``RemoteSession.stream``, also in the simulator's log),
not its session id, which stays a secret. This viewer subscribes to one stream (or to ``/*``,
every session's), and draws one environment of each frame: the grid (north up), the
covered cells, the obstacles, the robot, the step count and the last reward. Frames that arrive
faster than ``--fps`` are skipped (the newest is drawn).
"""

from __future__ import annotations

import argparse
import queue
import sys
import time
from typing import Any, TextIO

import numpy as np

# Grid codes of a frame (PROTOCOL.md 6) -> (plain text, ANSI-coloured text); two characters per cell.
_CELLS = {
    0: (". ", "\x1b[2m· \x1b[0m"),  # uncovered free
    1: (": ", "\x1b[42m  \x1b[0m"),  # covered free
    2: ("+ ", "\x1b[2m+ \x1b[0m"),  # obstacle not yet sensed
    3: ("# ", "\x1b[47m  \x1b[0m"),  # sensed obstacle
}
_ROBOT = ("@ ", "\x1b[1;41m@ \x1b[0m")
_CLEAR = "\x1b[H\x1b[2J"


def format_frame(frame: dict[str, Any], row: int, colour: bool = False) -> str:
    """Draw environment ``frame["index"][row]`` of a stream frame as text.

    :param frame: a decoded Frame (PROTOCOL.md 6).
    :param row: the row of the frame's arrays to draw.
    :param colour: use ANSI colours (else plain characters: ``.`` uncovered, ``:`` covered,
        ``+`` obstacle not yet sensed, ``#`` sensed obstacle, ``@`` the robot).
    """
    grid = np.asarray(frame["grid"][row])
    x, y = (int(v) for v in frame["position"][row])
    style = 1 if colour else 0
    lines = []
    for gy in range(grid.shape[0] - 1, -1, -1):  # north up
        cells = [_ROBOT[style] if (gx, gy) == (x, y) else _CELLS.get(int(grid[gy, gx]), ("? ", "? "))[style] for gx in range(grid.shape[1])]
        lines.append("".join(cells).rstrip() if not colour else "".join(cells))
    steps = frame.get("steps")
    step_text = f"step {int(steps[row])}  " if steps is not None else ""
    done = "  episode ended" if bool(frame["done"][row]) else ""
    header = (
        f"stream {str(frame.get('stream', '?'))[:16]}  env {int(frame['index'][row])}  "
        f"frame {frame.get('seq', '?')} ({frame.get('kind', '?')})  {step_text}"
        f"covered {int(frame['covered'][row])}/{int(frame['coverable'][row])}  "
        f"reward {float(frame['reward'][row]):+.2f}{done}"
    )
    return "\n".join([header, *lines])


def pick_row(frame: dict[str, Any], env: int) -> int | None:
    """The row of environment ``env`` in ``frame``, or None when the frame does not describe it."""
    index = np.asarray(frame["index"]).tolist()
    return index.index(env) if env in index else None


def watch(
    zsession: Any,
    key: str,
    env: int = 0,
    frames: int | None = None,
    fps: float = 20.0,
    colour: bool = False,
    clear: bool = False,
    timeout: float | None = None,
    out: TextIO = sys.stdout,
) -> int:
    """Subscribe to ``key`` and draw frames until ``frames`` were drawn (or forever).

    :param zsession: an open Zenoh session.
    :param key: the stream key expression (one stream, or ``.../stream/*``).
    :param env: the environment to draw.
    :param frames: stop after drawing this many frames (None: run until interrupted).
    :param fps: most frames drawn per second; older pending frames are skipped.
    :param colour: ANSI colours.
    :param clear: clear the screen before each frame (a live view); else frames follow each other.
    :param timeout: give up after this many seconds without a frame (None: wait forever).
    :param out: where to draw.
    :return: 0, or 1 on a timeout.
    """
    from covrl.protocol.codec import decode

    pending: queue.Queue[bytes] = queue.Queue()
    subscriber = zsession.declare_subscriber(key, lambda sample: pending.put(sample.payload.to_bytes()))
    drawn, last = 0, 0.0
    try:
        while frames is None or drawn < frames:
            try:
                data = pending.get(timeout=timeout)
            except queue.Empty:
                print(f"covrl watch: no frame on {key} for {timeout:g} s; is a session stepping?", file=sys.stderr)
                return 1
            while not pending.empty():  # draw the newest
                data = pending.get_nowait()
            frame = decode(data)
            row = pick_row(frame, env)
            if row is None:
                continue
            out.write((_CLEAR if clear else "") + format_frame(frame, row, colour) + "\n")
            out.flush()
            drawn += 1
            wait = 1.0 / fps - (time.monotonic() - last)
            if wait > 0 and (frames is None or drawn < frames):
                time.sleep(wait)
            last = time.monotonic()
    finally:
        subscriber.undeclare()
    return 0


def add_watch_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``watch`` to the ``covrl`` subcommands."""
    parser = subparsers.add_parser(
        "watch",
        help="live terminal view of a running session (the simulator's step stream)",
        description="Subscribe to a simulator's step stream and draw one environment of every frame: grid, "
        "robot, covered cells, step and reward. Without --stream, every session of the simulator is shown.",
    )
    parser.add_argument("--connect", action="append", metavar="EP", help="Zenoh endpoint (default tcp/127.0.0.1:7447)")
    parser.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 configuration file")
    parser.add_argument("--sim", metavar="ID", help="simulator id (default: the only simulator found)")
    parser.add_argument("--stream", metavar="ID", help="the session's stream id, the 'stream' of its create reply "
                        "(default: all sessions, stream/*)")
    # Protocol 1.1 streams were keyed by the session id; 1.2 keeps that id secret (refused with a hint).
    parser.add_argument("--session", metavar="ID", help=argparse.SUPPRESS)
    parser.add_argument("--env", type=int, default=0, metavar="N", help="environment to draw (default %(default)s)")
    parser.add_argument("--frames", type=int, default=None, metavar="N", help="exit after drawing N frames")
    parser.add_argument("--fps", type=float, default=20.0, help="most frames drawn per second (default %(default)s)")
    parser.add_argument("--timeout", type=float, default=None, metavar="SECONDS", help="exit with code 1 after this long without a frame")
    parser.add_argument("--plain", action="store_true", help="no colours, no screen clearing (default when not a terminal)")
    parser.set_defaults(func=run_watch)
    return parser


def run_watch(args: argparse.Namespace) -> int:
    """``covrl watch``: 0 when done or interrupted, 1 on a timeout, 2 on bad arguments or no simulator."""
    from covrl.protocol.client import DEFAULT_ENDPOINT, discover_simulators
    from covrl.protocol.keys import stream_all, stream_key
    from covrl.protocol.transport import open_zenoh

    if args.fps <= 0 or (args.frames is not None and args.frames < 1):
        print("covrl watch: --fps must be positive and --frames at least 1", file=sys.stderr)
        return 2
    if args.session is not None:
        print("covrl watch: --session is gone (protocol 1.2): streams no longer carry the session id, "
              "which is a secret; pass the session's stream id (the 'stream' of its create reply) "
              "with --stream, or leave both out to watch every session", file=sys.stderr)  # fmt: skip
        return 2
    connect = args.connect or ([] if args.zenoh_config else [DEFAULT_ENDPOINT])
    try:
        zsession = open_zenoh(connect=connect, config_file=args.zenoh_config)
    except ValueError as exc:
        print(f"covrl watch: {exc}", file=sys.stderr)
        return 2
    try:
        sim = args.sim
        if sim is None:
            found = discover_simulators(zsession, timeout=2.0)
            if not found:
                print(f"covrl watch: no simulator found via {', '.join(connect) or args.zenoh_config}; "
                      "start one with: covrl sim serve --listen tcp/127.0.0.1:7447", file=sys.stderr)  # fmt: skip
                return 2
            if len(found) > 1:
                print(f"covrl watch: several simulators ({', '.join(found)}); pick one with --sim", file=sys.stderr)
                return 2
            sim = found[0]
        try:
            key = stream_key(sim, args.stream) if args.stream else stream_all(sim)
        except ValueError as exc:
            print(f"covrl watch: {exc}", file=sys.stderr)
            return 2
        live = sys.stdout.isatty() and not args.plain
        print(f"covrl watch: watching {key} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        try:
            return watch(zsession, key, args.env, args.frames, args.fps, colour=live, clear=live, timeout=args.timeout)
        except KeyboardInterrupt:
            return 0
    finally:
        zsession.close()
