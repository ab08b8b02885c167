"""The floor of any two-process request/reply: a raw TCP socket ping-pong, no Zenoh.

``python -m covrl.benchmarks.socket_floor --port PORT --id NAME`` accepts one connection on
``127.0.0.1:PORT`` and sends every length-prefixed message back unchanged. It follows the
simulator's startup contract (it prints ``covrl-sim <id> ready on tcp/127.0.0.1:PORT`` once
listening), so :class:`SocketEchoProcess` starts and stops it like a local simulator.
:class:`SocketEchoClient` is the other side: one blocking round trip per call, Nagle off.
"""

from __future__ import annotations

import argparse
import socket
import struct
import sys

from covrl.protocol.keys import validate_id
from covrl.protocol.local import LocalSimulator

_LENGTH = struct.Struct("!I")


def _recv_exactly(sock: socket.socket, size: int) -> bytes:
    """Read ``size`` bytes from ``sock``; b"" when the peer closed first."""
    chunks, missing = [], size
    while missing:
        chunk = sock.recv(missing)
        if not chunk:
            return b""
        chunks.append(chunk)
        missing -= len(chunk)
    return b"".join(chunks)


def _recv_message(sock: socket.socket) -> bytes | None:
    """One length-prefixed message, or None when the peer closed the connection."""
    header = _recv_exactly(sock, _LENGTH.size)
    if not header:
        return None
    (size,) = _LENGTH.unpack(header)
    return _recv_exactly(sock, size) if size else b""


def serve(port: int, echo_id: str) -> int:
    """Echo the messages of one connection on ``127.0.0.1:port`` until it closes.

    :return: the exit code (0)
    """
    with socket.create_server(("127.0.0.1", port)) as server:
        print(f"covrl-sim {echo_id} ready on tcp/127.0.0.1:{port}", flush=True)
        connection, _ = server.accept()
        with connection:
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while (message := _recv_message(connection)) is not None:
                connection.sendall(_LENGTH.pack(len(message)) + message)
    return 0


class SocketEchoProcess(LocalSimulator):
    """A ``python -m covrl.benchmarks.socket_floor`` child process on a free loopback port (a context manager)."""

    def __init__(self) -> None:
        super().__init__(sim_id=None)
        self.command = [sys.executable, "-m", "covrl.benchmarks.socket_floor", "--port", str(self.port), "--id", self.sim_id]


class SocketEchoClient:
    """Round trips to a :class:`SocketEchoProcess`.

    :param port: the echo's port on 127.0.0.1
    """

    def __init__(self, port: int) -> None:
        self._sock = socket.create_connection(("127.0.0.1", port), timeout=10.0)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def echo(self, payload: bytes) -> bytes:
        """Send ``payload`` and wait for it to come back.

        :raises ConnectionError: when the echo closed the connection
        """
        self._sock.sendall(_LENGTH.pack(len(payload)) + payload)
        echoed = _recv_message(self._sock)
        if echoed is None:
            raise ConnectionError("the socket echo closed the connection")
        return echoed

    def close(self) -> None:
        """Close the connection (the echo process then exits)."""
        self._sock.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m covrl.benchmarks.socket_floor --port PORT --id NAME``."""
    parser = argparse.ArgumentParser(prog="python -m covrl.benchmarks.socket_floor", description=__doc__.splitlines()[0])
    parser.add_argument("--port", required=True, type=int, help="loopback port to listen on")
    parser.add_argument("--id", required=True, type=lambda s: validate_id(s, "echo id"), help="name in the ready line")
    args = parser.parse_args(argv)
    return serve(args.port, args.id)


if __name__ == "__main__":
    sys.exit(main())
