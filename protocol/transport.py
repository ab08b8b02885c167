"""Open a Zenoh session for covrl (PROTOCOL.md section 1).

Peer mode. With explicit ``connect`` / ``listen`` endpoints multicast scouting is disabled,
so that a process only meets the peers it was told about (tests running side by side must not
discover each other). Without endpoints Zenoh's defaults apply: multicast scouting finds peers
on the LAN.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence

import zenoh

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
) -> zenoh.Config:
    """Build the Zenoh configuration used by :func:`open_zenoh`.

    :param connect: endpoints to connect to (a string or a list of strings)
    :param listen: endpoints to listen on
    :param config_file: a Zenoh JSON5 configuration file; ``connect``/``listen`` are added on top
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
    return config


def open_zenoh(
    connect: str | Sequence[str] | None = None,
    listen: str | Sequence[str] | None = None,
    config_file: str | None = None,
) -> zenoh.Session:
    """Open a Zenoh session in peer mode.

    :param connect: endpoints to connect to, e.g. ``["tcp/127.0.0.1:7447"]`` (a string is
        accepted for a single endpoint)
    :param listen: endpoints to listen on, e.g. ``["tcp/0.0.0.0:7447"]``
    :param config_file: a Zenoh JSON5 configuration file, loaded first; ``connect`` and
        ``listen`` are then added to its endpoints
    :return: the open session (close it with ``session.close()``)
    :raises ValueError: on a malformed endpoint or an unusable configuration; the message
        names the culprit
    """
    config = make_config(connect, listen, config_file)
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
