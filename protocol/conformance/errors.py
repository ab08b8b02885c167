"""Errors (PROTOCOL.md section 5): every code a simulator can send, provoked on purpose.

The checks run late in the suite, as an error storm: ``alive_after_errors`` then checks the
simulator is still serving. Settled in 1.3: a payload nested more than 32 levels deep is
``bad_request`` (never ``internal``).
"""

from __future__ import annotations

import random
import secrets

import numpy as np

from covrl.protocol.codec import MAX_DEPTH, encode
from covrl.protocol.conformance.checks import CheckSkipped, expect, field
from covrl.protocol.conformance.harness import Harness
from covrl.protocol.keys import client_token
from covrl.protocol.version import PROTOCOL_VERSION, parse_version

# The largest request this suite sends to test ``too_large``; above it the check is skipped.
MAX_TOO_LARGE_PROBE = 64 * 1024 * 1024
# The most sessions the suite opens to test ``limit_reached``; with more room the check is skipped.
MAX_SESSIONS_TO_FILL = 16

def check_error_unknown_op(h: Harness) -> str:
    """A query on an operation that does not exist gets ``unknown_op``."""
    h.rpc.error("no_such_op", {"client": h.client}, "unknown_op", "an unknown operation")
    h.rpc.error("Step", {"client": h.client}, "unknown_op", "a miscased operation")
    return "no_such_op and Step refused with unknown_op"


def check_error_bad_request_msgpack(h: Harness) -> str:
    """A payload that is not MessagePack gets ``bad_request``."""
    for payload, what in ((b"\xc1", "the never-used byte 0xc1"), (b"\x82\xa1a", "a truncated map"),
                          (b"", "an empty payload"), (encode({"a": 1}) + b"\x01", "trailing bytes")):
        for op in ("hello", "step"):
            h.rpc.error(op, payload, "bad_request", what, raw=True)
    return "malformed MessagePack refused with bad_request by hello and step"


def check_error_bad_request_random_bytes(h: Harness) -> str:
    """Random bytes get ``bad_request`` from every operation."""
    rng = random.Random(20240601)
    count = 0
    for op in ("hello", "create", "reset", "step", "close"):
        for size in (1, 7, 64, 1000):
            payload = rng.randbytes(size)
            h.rpc.error(op, payload, "bad_request", f"{size} random bytes {payload[:8].hex()}...", raw=True)
            count += 1
    return f"{count} random payloads refused with bad_request"


def check_error_bad_request_not_map(h: Harness) -> str:
    """A MessagePack value that is not a map gets ``bad_request``."""
    for value in ([1, 2, 3], "hello", 42, None, b"\x00\x01", 1.5, True):
        for op in ("hello", "create", "step"):
            h.rpc.error(op, encode(value), "bad_request", f"the non-map {value!r}", raw=True)
    return "lists, strings, numbers, null, bin and bool refused with bad_request"


def check_error_bad_request_fields(h: Harness) -> str:
    """Missing fields, wrong types and malformed Arrays get ``bad_request``."""
    info = h.create(**h.base_settings(num_envs=2))
    h.reset(info)
    bad_array = {"dtype": "<i8", "shape": [2], "data": b"\x00" * 15}
    cases = [
        ("hello", {"client": h.client, "capabilities": []}, "no protocol"),
        ("hello", {"protocol": 1, "client": h.client, "capabilities": []}, "a non-str protocol"),
        ("create", {"client": h.client, "settings": [1, 2]}, "settings that are not a map"),
        ("step", {"client": h.client, "session": info.id}, "no actions"),
        ("step", {"client": h.client, "actions": np.zeros(2, np.int64)}, "no session"),
        ("step", {"session": info.id, "actions": np.zeros(2, np.int64)}, "no client"),
        ("step", {"client": h.client, "session": info.id, "actions": bad_array}, "an Array whose data is 15 bytes for [2] <i8"),
        ("step", {"client": h.client, "session": info.id, "actions": {"dtype": "<i9", "shape": [2], "data": b"\x00" * 16}},
         "an Array of dtype <i9"),
        ("reset", {"client": h.client, "session": 12345, "seed": None, "index": None}, "a non-str session"),
    ]
    for op, request, what in cases:
        h.rpc.error(op, request, "bad_request", what)
    return f"{len(cases)} malformed requests refused with bad_request"


def check_error_too_large(h: Harness) -> str:
    """A payload longer than ``limits.max_request_bytes`` gets ``too_large``."""
    limit = h.limits["max_request_bytes"]
    if limit >= MAX_TOO_LARGE_PROBE:
        raise CheckSkipped(f"max_request_bytes is {limit}: too large to probe (limit {MAX_TOO_LARGE_PROBE})")
    # A valid hello made longer than the limit by an unknown field (which must be ignored).
    request = dict(h.hello_request(h.client), padding=b"")
    overhead = len(encode(request))  # includes the 2-byte header of the empty bin
    request["padding"] = b"\x00" * (limit + 1 - overhead)
    payload = encode(request)  # the padding's bin header is at least 2 bytes: > limit
    h.rpc.error("hello", payload, "too_large", f"a {len(payload)}-byte hello (limit {limit})", raw=True)
    return f"a valid hello of {len(payload)} bytes (limit {limit}) refused with too_large"


def check_error_no_handshake(h: Harness) -> str:
    """``create`` from a client that never sent ``hello`` gets ``no_handshake``."""
    stranger = f"conformance-{secrets.token_hex(4)}"
    token = h.zsession.liveliness().declare_token(client_token(stranger))
    try:
        h.rpc.error("create", {"client": stranger, "settings": {}}, "no_handshake", "a client that never sent hello")
        h.rpc.error("hello", h.hello_request(stranger, f"{parse_version(PROTOCOL_VERSION)[0] + 1}.0.0"),
                       "version_mismatch", "a wrong MAJOR")
        h.rpc.error("create", {"client": stranger, "settings": {}}, "no_handshake",
                       "a client whose only hello was refused")
    finally:
        token.undeclare()
    return "create without a completed hello refused with no_handshake"


def check_error_invalid_settings(h: Harness) -> str:
    """Out-of-range settings and unknown presets get ``invalid_settings``."""
    max_envs = h.limits["max_envs_per_session"]
    cases = [
        {"width": 1}, {"width": 65}, {"height": 0}, {"height": 65},
        {"obstacles": -1}, {"width": 4, "height": 4, "obstacles": 15},
        {"num_envs": 0}, {"num_envs": max_envs + 1}, {"seed": -1}, {"seed": 2**63},
        {"observation": "no-such-preset"}, {"reward": "no-such-preset"},
        {"initial_coverage": "everywhere"},
    ]
    for settings in cases:
        h.rpc.error("create", {"client": h.client, "settings": settings}, "invalid_settings", f"settings {settings}")
    return f"{len(cases)} invalid settings refused with invalid_settings"


def check_error_unknown_session(h: Harness) -> str:
    """A session id that was never created gets ``unknown_session``."""
    fake = secrets.token_hex(16)
    for op, extra in (("reset", {"seed": None, "index": None}), ("step", {"actions": np.zeros(1, np.int64)}), ("close", {})):
        h.rpc.error(op, {"client": h.client, "session": fake, **extra}, "unknown_session", "a session id never created")
    return "reset, step and close on an unknown session refused with unknown_session"


def check_error_other_client_session(h: Harness) -> str:
    """Requests naming another client's session get ``unknown_session``; the session survives."""
    info = h.create(**h.base_settings(num_envs=2))
    h.reset(info)
    other = h.new_client()
    for op, extra in (("reset", {"seed": None, "index": None}), ("step", {"actions": np.zeros(2, np.int64)}), ("close", {})):
        h.rpc.error(op, {"client": other, "session": info.id, **extra}, "unknown_session", "another client's session")
    h.step(info, np.zeros(2, np.int64))
    return "another client's reset, step and close refused with unknown_session; the owner still steps"


def check_error_wrong_action_count(h: Harness) -> str:
    """``len(actions) != num_envs`` gets ``wrong_action_count``."""
    info = h.create(**h.base_settings(num_envs=3))
    h.reset(info)
    for count in (0, 2, 4):
        h.rpc.error("step", {"client": h.client, "session": info.id, "actions": np.zeros(count, np.int64)},
                       "wrong_action_count", f"{count} actions for 3 environments")
    h.step(info, np.zeros(3, np.int64))
    return "0, 2 and 4 actions for 3 environments refused with wrong_action_count"


def check_error_invalid_action(h: Harness) -> str:
    """An action outside ``Discrete(4)`` gets ``invalid_action``."""
    info = h.create(**h.base_settings(num_envs=3))
    h.reset(info)
    for actions in (np.array([0, 4, 0]), np.array([-1, 0, 0]), np.array([0, 0, 2**40])):
        h.rpc.error("step", {"client": h.client, "session": info.id, "actions": actions},
                       "invalid_action", f"actions {actions.tolist()}")
    h.step(info, np.zeros(3, np.int64))
    return "actions 4, -1 and 2**40 refused with invalid_action"


def check_error_limit_reached(h: Harness) -> str:
    """``create`` beyond ``limits.max_sessions`` gets ``limit_reached`` (run only when the limit
    is small enough to fill: at most MAX_SESSIONS_TO_FILL free sessions)."""
    status = h.rpc.ok("status", {})
    held = field(field(status, "load", "status reply"), "sessions", "status load")
    room = h.limits["max_sessions"] - held
    if room > MAX_SESSIONS_TO_FILL:
        raise CheckSkipped(f"{room} sessions free (max_sessions {h.limits['max_sessions']}): too many "
                           f"to fill (at most {MAX_SESSIONS_TO_FILL}); start the simulator with a lower limit")
    request = {"client": h.client, "settings": h.base_settings()}
    for _ in range(room + 1):  # one more than fits (another client may take some meanwhile)
        reply = h.rpc.call("create", request, timeout=2 * h.timeout)
        if not reply.ok:
            break
        h.opened.append((h.client, reply.value["session"]))
    expect(not reply.ok, f"{room + 1} creates with {room} sessions free all succeeded; expected limit_reached")
    expect(reply.code == "limit_reached",
           f"create at the session limit: got [{reply.code}] {reply.value['message']!r}, expected limit_reached")
    filled = len(h.opened)
    h.close_sessions()
    h.create(**h.base_settings())  # closing freed the room again
    return (f"the create after {filled} more sessions (max_sessions {h.limits['max_sessions']}) "
            "refused with limit_reached; closing one made room again")


def _nested_arrays(levels: int) -> bytes:
    """MessagePack bytes of ``levels`` arrays nested in one another around a nil."""
    return b"\x91" * levels + b"\xc0"  # 0x91: an array of one element; 0xc0: nil


def check_error_bad_request_nesting(h: Harness) -> str:
    """A payload nested up to 32 levels is accepted; deeper is ``bad_request``, up to the 1,000
    levels that once made simulators answer ``internal`` (1.3, sections 1 and 5)."""
    fields = h.hello_request(h.client)
    # The hello map written out by hand with one more, unknown, field last (0x80 | n: a map of n).
    with_field = (bytes([0x80 | (len(fields) + 1)]) + b"".join(encode(k) + encode(v) for k, v in fields.items())
                  + encode("x_nested"))

    def hello_nested(depth: int) -> bytes:
        """A valid hello whose unknown field makes the payload ``depth`` levels deep."""
        return with_field + _nested_arrays(depth - 1)

    reply = h.rpc.raw("hello", hello_nested(MAX_DEPTH))
    expect(reply.ok, f"a hello nested {MAX_DEPTH} levels deep got [{reply.code}] {reply.value.get('message')!r}; "
                     f"receivers must accept {MAX_DEPTH} levels")
    depths = (MAX_DEPTH + 1, 100, 1000, 1023)
    for depth in depths:
        h.rpc.error("hello", hello_nested(depth), "bad_request", f"a hello nested {depth} levels deep", raw=True)
        for op in ("hello", "step"):
            h.rpc.error(op, _nested_arrays(depth), "bad_request", f"arrays nested {depth} levels deep", raw=True)
    return f"{MAX_DEPTH} levels accepted; {', '.join(map(str, depths))} levels refused with bad_request"
