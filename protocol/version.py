"""Protocol version and capability flags (PROTOCOL.md sections 4.1 and 9)."""

from __future__ import annotations

import re

from covrl.protocol.errors import ProtocolError

# The protocol version this implementation speaks.
PROTOCOL_VERSION: str = "1.4.0"

# Every capability flag the protocol defines (a simulator lists the ones it supports): those of
# 1.0, and ``lookahead`` (1.4).
CAPABILITIES: tuple[str, ...] = ("autoreset", "scenarios", "seeding", "stream", "action_mask", "lookahead")

_VERSION_RE = re.compile(r"(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)")


def parse_version(version: str) -> tuple[int, int, int]:
    """Parse a semantic version ``"MAJOR.MINOR.PATCH"``.

    :param version: the version string, e.g. ``"1.0.0"``
    :return: ``(major, minor, patch)``
    :raises ProtocolError: code ``bad_request`` when ``version`` is not ``MAJOR.MINOR.PATCH``
    """
    match = _VERSION_RE.fullmatch(version) if isinstance(version, str) else None
    if match is None:
        raise ProtocolError(
            "bad_request",
            f"protocol version {version!r} is not a semantic version MAJOR.MINOR.PATCH "
            f"(this side speaks {PROTOCOL_VERSION}); send e.g. \"protocol\": \"{PROTOCOL_VERSION}\"",
        )
    major, minor, patch = match.groups()
    return int(major), int(minor), int(patch)


def check_compatible(client_version: str, server_version: str = PROTOCOL_VERSION) -> None:
    """Check that a client and a simulator can talk: their MAJOR versions must be equal.

    MINOR and PATCH differences are accepted (each side then uses only what both define).

    :param client_version: the version the client announced in ``hello``
    :param server_version: the version the simulator speaks
    :raises ProtocolError: code ``version_mismatch`` naming both versions when the MAJORs
        differ; code ``bad_request`` when a version is malformed
    """
    client_major = parse_version(client_version)[0]
    server_major = parse_version(server_version)[0]
    if client_major != server_major:
        newer = "client" if client_major > server_major else "simulator"
        older = "simulator" if newer == "client" else "client"
        raise ProtocolError(
            "version_mismatch",
            f"client speaks protocol {client_version}, simulator speaks {server_version}: "
            f"major versions differ; upgrade the {older} (or use a {newer} that speaks "
            f"protocol {client_major if older == 'client' else server_major}.x)",
        )
