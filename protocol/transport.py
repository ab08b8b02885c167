"""Open a Zenoh session for covrl (PROTOCOL.md section 1).

Peer mode. With explicit ``connect`` / ``listen`` endpoints multicast scouting is disabled,
so that a process only meets the peers it was told about (tests running side by side must not
discover each other). Without endpoints Zenoh's defaults apply: multicast scouting finds peers
on the LAN.

Zenoh's shared-memory transport is switched off in every session covrl opens: each peer
connection that carried a message above its 3 KB threshold kept a 16 MiB segment mapped for the
life of the process, and covrl's messages are small enough to copy.

Zenoh cannot be used in a process forked from one that had opened a session (its runtime
threads do not survive ``fork``; the child hangs for ever). :func:`open_zenoh` refuses at once
there, with a message that says to use the ``spawn`` start method.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence

import zenoh

# Set once a Zenoh session was opened in this process; a child forked later inherits it.
_opened_in_this_process = False
_forked_after_open = False


def _mark_fork_child() -> None:
    """``os.register_at_fork`` hook: a child forked after Zenoh started cannot use Zenoh."""
    global _forked_after_open
    if _opened_in_this_process:
        _forked_after_open = True


os.register_at_fork(after_in_child=_mark_fork_child)

FORK_MESSAGE = (
    "this process was forked from one that had already opened Zenoh (a SimClient, a "
    "RemoteCoverageEnv, a simulator), and Zenoh's runtime does not survive fork: it would hang "
    "for ever. Start worker processes with the 'spawn' start method instead, e.g. "
    "gymnasium AsyncVectorEnv(..., context='spawn'), stable-baselines3 "
    "SubprocVecEnv(..., start_method='spawn'), multiprocessing.get_context('spawn')"
)


class ForkedProcessError(RuntimeError):
    """Zenoh was asked for in a process forked after its parent had opened Zenoh."""


def check_not_forked() -> None:
    """Raise :class:`ForkedProcessError` when this process cannot use Zenoh (see the module doc).

    :raises ForkedProcessError: saying to use the ``spawn`` start method
    """
    if _forked_after_open:
        raise ForkedProcessError(FORK_MESSAGE)

# Protocols whose address is HOST:PORT (checked here: Zenoh accepts a missing or bad port).
_IP_PROTOCOLS = frozenset(("tcp", "udp", "tls", "quic", "ws"))
_ENDPOINT_RE = re.compile(r"(?P<proto>[A-Za-z0-9_-]+)/(?P<address>[^?#]+)(?P<rest>[?#].*)?")
_HOST_PORT_RE = re.compile(r"(?P<host>\[[0-9A-Fa-f:.%\w]+\]|[^:\[\]/]+):(?P<port>[0-9]{1,5})")

_ENDPOINT_HELP = (
    "an endpoint looks like <protocol>/<address>, e.g. tcp/127.0.0.1:7447 or tcp/[::1]:7447"
)


def validate_endpoint(endpoint: str, listen: bool = False) -> str:
    """Check the form of a Zenoh endpoint string.

    :param endpoint: e.g. ``"tcp/127.0.0.1:7447"``
    :param listen: whether it is a listen endpoint (port 0, "any free port", is then allowed)
    :return: ``endpoint`` unchanged
    :raises ValueError: naming the endpoint and showing the expected form
    """
    match = _ENDPOINT_RE.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if match is None:
        raise ValueError(f"malformed Zenoh endpoint {endpoint!r}: {_ENDPOINT_HELP}")
    if match["proto"] in _IP_PROTOCOLS:
        host_port = _HOST_PORT_RE.fullmatch(match["address"])
        lowest = 0 if listen else 1
        if host_port is None or not lowest <= int(host_port["port"]) <= 65535:
            raise ValueError(
                f"malformed Zenoh endpoint {endpoint!r}: {match['proto']} needs HOST:PORT with "
                f"a port in {lowest}..65535; {_ENDPOINT_HELP}"
            )
    return endpoint


def _as_list(endpoints: str | Sequence[str] | None) -> list[str]:
    if endpoints is None:
        return []
    if isinstance(endpoints, str):
        return [endpoints]
    return list(endpoints)


def _get(config: zenoh.Config, key: str) -> object:
    """Value at ``key`` of ``config`` as a Python object (``get_json`` returns JSON text)."""
    value = config.get_json(key)
    return json.loads(value) if isinstance(value, str) else value


def _add_endpoints(
    config: zenoh.Config, key: str, endpoints: list[str], mode: str, keep: bool
) -> None:
    """Set the list at ``key`` (e.g. ``connect/endpoints``) to ``endpoints``.

    With ``keep`` (a config file was given) the file's endpoints are kept and ``endpoints``
    appended; otherwise Zenoh's defaults are replaced.
    """
    current = _get(config, key) if keep else []
    if isinstance(current, dict):  # per-mode form {"peer": [...], "router": [...]}
        current = current.get(mode, [])
    current = list(current or [])
    merged = current + [e for e in endpoints if e not in current]
    try:
        config.insert_json5(key, json.dumps(merged))
    except zenoh.ZError as exc:
        raise ValueError(f"Zenoh rejected the endpoints {merged}: {exc}; {_ENDPOINT_HELP}") from None


def make_config(
    connect: str | Sequence[str] | None = None,
    listen: str | Sequence[str] | None = None,
    config_file: str | None = None,
    max_message_size: int | None = None,
    low_latency: bool = False,
) -> zenoh.Config:
    """Build the Zenoh configuration used by :func:`open_zenoh`.

    Shared memory is always switched off (see the module doc).

    :param connect: endpoints to connect to (a string or a list of strings)
    :param listen: endpoints to listen on
    :param config_file: a Zenoh JSON5 configuration file; ``connect``/``listen`` are added on top
    :param max_message_size: cap on the size of one received Zenoh message, in bytes
        (``transport.link.rx.max_message_size``; Zenoh's default is 1 GiB): a larger message is
        dropped before it is buffered. A smaller cap in ``config_file`` is kept.
    :param low_latency: Zenoh's low-latency unicast transport, QoS off
        (``transport/unicast/lowlatency``): fewer threads and queues per message. Both ends of
        a link must agree, so it is for set-ups where every peer opens Zenoh the same way (the
        benchmarks' echo); covrl's simulator and trainer keep the defaults.
    :return: the configuration
    :raises ValueError: on a malformed endpoint (the message names it) or an unreadable file
    """
    connect_list = [validate_endpoint(e) for e in _as_list(connect)]
    listen_list = [validate_endpoint(e, listen=True) for e in _as_list(listen)]
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(config_file)
        except zenoh.ZError as exc:
            raise ValueError(
                f"cannot load Zenoh config file {config_file!r}: {exc}; "
                "pass a readable Zenoh JSON5 configuration"
            ) from None
    else:
        config = zenoh.Config()
    mode = _get(config, "mode")
    if not mode:
        mode = "peer"
        config.insert_json5("mode", '"peer"')
    keep = config_file is not None
    if connect_list:
        _add_endpoints(config, "connect/endpoints", connect_list, mode, keep)
    if listen_list:
        _add_endpoints(config, "listen/endpoints", listen_list, mode, keep)
    if connect_list or listen_list:
        config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/shared_memory/enabled", "false")
    if max_message_size is not None:
        if isinstance(max_message_size, bool) or not isinstance(max_message_size, int) or max_message_size < 1:
            raise ValueError(f"max_message_size must be a positive number of bytes, got {max_message_size!r}")
        current = _get(config, "transport/link/rx/max_message_size")
        if not isinstance(current, int) or current > max_message_size:
            config.insert_json5("transport/link/rx/max_message_size", str(max_message_size))
    if low_latency:
        config.insert_json5("transport/unicast/lowlatency", "true")
        config.insert_json5("transport/unicast/qos/enabled", "false")
    return config


def open_zenoh(
    connect: str | Sequence[str] | None = None,
    listen: str | Sequence[str] | None = None,
    config_file: str | None = None,
    max_message_size: int | None = None,
    low_latency: bool = False,
) -> zenoh.Session:
    """Open a Zenoh session in peer mode (shared memory off).

    :param connect: endpoints to connect to, e.g. ``["tcp/127.0.0.1:7447"]`` (a string is
        accepted for a single endpoint)
    :param listen: endpoints to listen on, e.g. ``["tcp/0.0.0.0:7447"]``
    :param config_file: a Zenoh JSON5 configuration file, loaded first; ``connect`` and
        ``listen`` are then added to its endpoints
    :param max_message_size: cap on one received message, in bytes (see :func:`make_config`)
    :param low_latency: Zenoh's low-latency transport (see :func:`make_config`)
    :return: the open session (close it with ``session.close()``)
    :raises ValueError: on a malformed endpoint or an unusable configuration; the message
        names the culprit
    :raises ForkedProcessError: in a process forked after its parent had opened Zenoh
    """
    global _opened_in_this_process
    check_not_forked()
    config = make_config(connect, listen, config_file, max_message_size, low_latency)
    _opened_in_this_process = True
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise ValueError(
            f"cannot open Zenoh (connect={_as_list(connect)}, listen={_as_list(listen)}, "
            f"config_file={config_file!r}): {exc}. {_open_hints(config)}"
        ) from None


def _open_hints(config: zenoh.Config) -> str:
    """What to check when ``zenoh.open(config)`` failed, from what the configuration does."""
    try:
        mode = _get(config, "mode")
    except (zenoh.ZError, ValueError):
        mode = None

    def endpoints(key: str) -> list:
        try:
            value = _get(config, key)
        except (zenoh.ZError, ValueError):
            return []
        if isinstance(value, dict):  # per-mode form {"peer": [...], "router": [...]}
            value = value.get(mode, [])
        return [e for e in value or [] if not str(e).endswith(":0")]  # port 0: any free port
    hints = []
    if endpoints("listen/endpoints"):
        hints.append("a listen port may already be in use")
    if endpoints("connect/endpoints") or mode == "client":
        hints.append(
            "the router or peer to connect to may not be running, or may have refused this session: "
            "check the credentials (transport/auth/usrpwd user and password) and the TLS settings "
            "(transport/link/tls: root CA certificate, server name, client certificate)"
        )
    return "Check the endpoints and the configuration" + (f": {'; '.join(hints)}" if hints else "")
