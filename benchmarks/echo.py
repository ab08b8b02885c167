"""The channel's floor: a process whose queryable answers every query with the query's bytes.

``python -m covrl.benchmarks.echo --listen tcp/127.0.0.1:PORT --id NAME`` declares a queryable on the
simulator's own key expression ``covrl/sim/{NAME}/rpc/*`` and replies to each query with its
payload, unchanged: the same Zenoh path as a real step (one query, one reply, same key shape,
another process) with no decoding, no simulation and no encoding. It follows the simulator's
startup contract, printing ``covrl-sim <id> ready on <endpoint>`` once serving, so that
:class:`~covrl.protocol.local.LocalSimulator` can start and stop it; it stops on SIGINT/SIGTERM.

:class:`EchoClient` is the matching client: one declared querier, as
:class:`~covrl.protocol.client.SimClient` uses for its requests.
"""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from covrl.protocol.keys import rpc_key, rpc_queryable, validate_id
from covrl.protocol.local import LocalSimulator
from covrl.protocol.transport import open_zenoh
from covrl.sim_server.cli import StopSignal

# How long EchoClient waits for the echo's queryable to be reachable.
CONNECT_TIMEOUT = 10.0


def _reply_with_payload(query: zenoh.Query) -> None:
    """Queryable callback: answer with the request bytes."""
    query.reply(query.key_expr, query.payload if query.payload is not None else b"")


def serve(listen: str, echo_id: str, low_latency: bool = False) -> int:
    """Serve echoes on ``listen`` until SIGINT/SIGTERM (with Zenoh's low-latency transport if asked).

    :return: the exit code (0)
    """
    stop = StopSignal()
    zsession = open_zenoh(listen=[listen], low_latency=low_latency)
    queryable = zsession.declare_queryable(rpc_queryable(echo_id), _reply_with_payload)
    print(f"covrl-sim {echo_id} ready on {listen}", flush=True)
    stop.wait()
    queryable.undeclare()
    zsession.close()
    return 0


class EchoProcess(LocalSimulator):
    """A ``python -m covrl.benchmarks.echo`` child process on a free loopback port (a context manager).

    :param echo_id: the id in its key expression (default: ``echo-`` + random hex)
    :param low_latency: open Zenoh with its low-latency transport (clients must too)
    """

    def __init__(self, echo_id: str | None = None, low_latency: bool = False) -> None:
        super().__init__(sim_id=echo_id)
        self.command = [sys.executable, "-m", "covrl.benchmarks.echo", "--listen", self.endpoint, "--id", self.sim_id]
        if low_latency:
            self.command.append("--low-latency")


class EchoClient:
    """Sends echo requests to an :class:`EchoProcess`, on the key a ``step`` request uses.

    :param endpoint: the echo's endpoint
    :param echo_id: the echo's id
    :param timeout: query timeout in seconds
    :param low_latency: Zenoh's low-latency transport (as the echo process must have)
    :raises TimeoutError: when the echo does not answer within ``CONNECT_TIMEOUT`` seconds
    """

    def __init__(self, endpoint: str, echo_id: str, timeout: float = 5.0, low_latency: bool = False) -> None:
        self._zenoh = open_zenoh(connect=[endpoint], low_latency=low_latency)
        self._querier = self._zenoh.declare_querier(
            rpc_key(echo_id, "step"), timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE
        )
        deadline = time.monotonic() + CONNECT_TIMEOUT
        while self._try_echo(b"ping") != b"ping":
            if time.monotonic() > deadline:
                self.close()
                raise TimeoutError(f"the echo {echo_id} on {endpoint} did not answer in {CONNECT_TIMEOUT:g} s")
            time.sleep(0.05)

    def _try_echo(self, payload: bytes) -> bytes | None:
        reply = self._querier.get(payload=payload).recv()
        return reply.ok.payload.to_bytes() if reply.ok is not None else None

    def echo(self, payload: bytes) -> bytes:
        """One request/reply round trip; returns the reply bytes.

        :raises RuntimeError: on an err reply (a timeout)
        """
        echoed = self._try_echo(payload)
        if echoed is None:
            raise RuntimeError("the echo answered with an error (timeout?)")
        return echoed

    def close(self) -> None:
        """Undeclare the querier and close Zenoh."""
        self._querier.undeclare()
        self._zenoh.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m covrl.benchmarks.echo --listen EP --id NAME``."""
    parser = argparse.ArgumentParser(prog="python -m covrl.benchmarks.echo", description=__doc__.splitlines()[0])
    parser.add_argument("--listen", required=True, metavar="EP", help="endpoint to listen on, e.g. tcp/127.0.0.1:7448")
    parser.add_argument("--id", required=True, type=lambda s: validate_id(s, "echo id"), help="id in the key expression")
    parser.add_argument("--low-latency", action="store_true", help="Zenoh's low-latency transport, QoS off")
    args = parser.parse_args(argv)
    return serve(args.listen, args.id, args.low_latency)


if __name__ == "__main__":
    sys.exit(main())
