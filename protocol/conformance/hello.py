"""``hello`` (PROTOCOL.md section 4.1): the handshake, version negotiation, optional fields.

``check_hello`` stores the reply in the harness; every later check relies on it (the runner
skips them when it failed).
"""

from __future__ import annotations

import secrets

from covrl.protocol.conformance.checks import CheckFailed, expect, field
from covrl.protocol.conformance.harness import Harness
from covrl.protocol.errors import ProtocolError
from covrl.protocol.keys import client_token
from covrl.protocol.version import PROTOCOL_VERSION, parse_version


def check_hello(h: Harness) -> str:
    """``hello`` succeeds and its reply has protocol, simulator, capabilities, limits, presets."""
    if h.rpc is None:
        raise CheckFailed("no simulator discovered")
    h.tokens.append(h.zsession.liveliness().declare_token(client_token(h.client)))
    reply = h.rpc.ok("hello", h.hello_request(h.client))
    version = field(reply, "protocol", "hello reply")
    try:
        major = parse_version(version)[0]
    except ProtocolError as exc:
        raise CheckFailed(f"hello reply protocol: {exc.message}") from None
    expect(major == parse_version(PROTOCOL_VERSION)[0], f"hello reply protocol {version} has another MAJOR than {PROTOCOL_VERSION}")
    simulator = field(reply, "simulator", "hello reply")
    for key in ("id", "name", "version"):
        expect(isinstance(field(simulator, key, "hello simulator"), str), f"hello simulator {key} must be a str")
    expect(simulator["id"] == h.sim_id, f"hello simulator id {simulator['id']!r} is not the token's {h.sim_id!r}")
    capabilities = field(reply, "capabilities", "hello reply")
    expect(isinstance(capabilities, list) and all(isinstance(c, str) for c in capabilities),
           f"hello capabilities must be a list of str, got {capabilities!r}")
    limits = field(reply, "limits", "hello reply")
    for key in ("max_request_bytes", "max_sessions", "max_envs_per_session"):
        value = field(limits, key, "hello limits")
        expect(type(value) is int and value >= 1, f"hello limits {key} must be a positive int, got {value!r}")
    presets = field(reply, "presets", "hello reply")
    for key in ("observation", "reward"):
        names = field(presets, key, "hello presets")
        expect(isinstance(names, list) and all(isinstance(p, str) for p in names), f"hello presets {key} must be a list of str")
        expect("paper" in names, f"hello presets {key} lacks the default 'paper' preset: {names}")
    h.hello = reply
    return (f"{simulator['name']} {simulator['version']} speaks {version}; "
            f"capabilities {capabilities}; limits {limits}")


def check_hello_minor_version(h: Harness) -> str:
    """A client of the same MAJOR but another MINOR/PATCH is accepted (section 4.1)."""
    major, minor, patch = parse_version(PROTOCOL_VERSION)
    accepted = []
    for version in (f"{major}.{minor + 1}.0", f"{major}.{minor}.{patch + 7}"):
        h.rpc.ok("hello", h.hello_request(h.client, version))
        accepted.append(version)
    return f"hello with protocol {' and '.join(accepted)} accepted"


def check_hello_capabilities_optional(h: Harness) -> str:
    """``hello`` without ``capabilities`` is the same as an empty list (1.3, section 4.1)."""
    request = h.hello_request(h.client)
    del request["capabilities"]
    h.rpc.ok("hello", request)
    h.rpc.ok("hello", {**request, "capabilities": []})
    return "hello without capabilities, and with an empty list, accepted"


def check_version_mismatch(h: Harness) -> str:
    """A client of MAJOR+1 is refused with ``version_mismatch`` naming both versions."""
    major = parse_version(PROTOCOL_VERSION)[0]
    client_version = f"{major + 1}.0.0"
    message = h.rpc.error("hello", h.hello_request(f"conformance-{secrets.token_hex(4)}", client_version),
                          "version_mismatch", f"protocol {client_version}")
    sim_version = h.hello["protocol"]
    expect(client_version in message and sim_version in message,
           f"version_mismatch message must name {client_version} and {sim_version}: {message!r}")
    return f"protocol {client_version} refused: {message!r}"
