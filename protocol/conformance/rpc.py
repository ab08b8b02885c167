"""Raw requests to one simulator: :class:`Rpc` sends a payload and checks the single reply.

Every request of the suite goes through :meth:`Rpc.raw`, which fails the running check when
the simulator does not answer exactly once with a decodable map (section 1), so no check has
to repeat that.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from covrl.protocol.codec import decode, encode
from covrl.protocol.conformance.checks import CheckFailed, expect
from covrl.protocol.errors import ProtocolError
from covrl.protocol.keys import rpc_key


@dataclass
class Reply:
    """One decoded reply: ``ok`` and the reply map, or not ``ok`` and the Error map.

    :param ok: True for an ok reply
    :param value: the decoded reply map, or the Error map
    :param key: the key expression an ok reply was sent on (None for an err reply)
    """

    ok: bool
    value: Any
    key: str | None = None

    @property
    def code(self) -> str | None:
        """The error code of an err reply (None for an ok reply)."""
        return None if self.ok else self.value["code"]


class Rpc:
    """Sends raw requests to one simulator and checks each gets exactly one well-formed reply.

    :param zsession: an open Zenoh session
    :param sim_id: the simulator's id
    :param timeout: query timeout in seconds
    """

    def __init__(self, zsession: zenoh.Session, sim_id: str, timeout: float) -> None:
        self.zsession = zsession
        self.sim_id = sim_id
        self.timeout = timeout

    def raw(self, op: str, payload: bytes, timeout: float | None = None) -> Reply:
        """Send ``payload`` as-is to operation ``op``.

        :param op: the operation (the last chunk of the key expression)
        :param payload: the request bytes
        :param timeout: seconds to wait (default: the suite's timeout)
        :return: the decoded reply
        :raises CheckFailed: no reply, more than one, or a reply that is not a map / Error map
        """
        wait = self.timeout if timeout is None else timeout
        replies = list(self.zsession.get(rpc_key(self.sim_id, op), payload=payload, timeout=wait))
        expect(replies, f"no reply to {op!r} within {wait:.1f} s (a simulator must answer every query)")
        expect(len(replies) == 1, f"{len(replies)} replies to {op!r}; the protocol requires exactly one")
        reply = replies[0]
        ok = reply.ok is not None
        sample = reply.ok if ok else reply.err
        try:
            value = decode(sample.payload.to_bytes())
        except ProtocolError as exc:
            raise CheckFailed(f"the {'ok' if ok else 'err'} reply to {op!r} cannot be decoded: {exc.message}") from None
        expect(isinstance(value, dict), f"the reply to {op!r} is not a map (got {type(value).__name__})")
        if not ok:
            expect(isinstance(value.get("code"), str) and isinstance(value.get("message"), str),
                   f"the err reply to {op!r} is not an Error map {{code: str, message: str}}: {value!r:.200}")
        return Reply(ok, value, str(sample.key_expr) if ok else None)

    def call(self, op: str, request: Any, timeout: float | None = None) -> Reply:
        """Encode ``request`` and send it to ``op``.

        :param op: the operation
        :param request: the request (usually a map)
        :param timeout: seconds to wait
        :return: the decoded reply
        """
        return self.raw(op, encode(request), timeout)

    def ok(self, op: str, request: Any, timeout: float | None = None) -> dict[str, Any]:
        """Send a request that must succeed.

        :return: the reply map
        :raises CheckFailed: on an err reply
        """
        reply = self.call(op, request, timeout)
        expect(reply.ok, f"{op} failed: [{reply.code}] {reply.value.get('message')}")
        return reply.value

    def error(self, op: str, request: Any, code: str | Sequence[str], what: str, raw: bool = False) -> str:
        """Send a request that must fail with error ``code``.

        :param op: the operation
        :param request: the request, or the payload bytes when ``raw``
        :param code: the expected code (or any of several)
        :param what: what is wrong with the request, for the message
        :param raw: send ``request`` unencoded
        :return: the error message
        :raises CheckFailed: when the request succeeds or fails with another code
        """
        codes = (code,) if isinstance(code, str) else tuple(code)
        reply = self.raw(op, request) if raw else self.call(op, request)
        expect(not reply.ok, f"{op} with {what} was accepted; expected error {'/'.join(codes)}")
        expect(reply.code in codes,
               f"{op} with {what}: got [{reply.code}] {reply.value['message']!r}, expected {'/'.join(codes)}")
        return reply.value["message"]
