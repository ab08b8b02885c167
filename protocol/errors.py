"""Protocol errors: the error codes of PROTOCOL.md section 5 and the exceptions that carry them.

Every failure a simulator reports travels as ``{"code": str, "message": str}``; on the client
side it becomes a :class:`ProtocolError` whose ``code`` you can switch on. Three more codes never
travel on the wire: they are raised by the client itself when the simulator cannot be found
(``unreachable``), went away (``lost``) or did not answer in time (``timeout``).
"""

from __future__ import annotations

from typing import Any

# Codes a simulator may put in an err reply (PROTOCOL.md section 5), in the order of the table.
ERROR_CODES: tuple[str, ...] = (
    "bad_request",
    "too_large",
    "unknown_op",
    "version_mismatch",
    "no_handshake",
    "invalid_settings",
    "limit_reached",
    "unknown_session",
    "closed_session",
    "needs_reset",
    "wrong_action_count",
    "invalid_action",
    "internal",
)

# Codes raised locally by the client; they never appear in a reply.
CLIENT_ERROR_CODES: tuple[str, ...] = ("unreachable", "lost", "timeout")


class ProtocolError(Exception):
    """A protocol-level failure: a machine-readable ``code`` and a ``message`` for people.

    :param code: one of :data:`ERROR_CODES` (wire errors) or :data:`CLIENT_ERROR_CODES`
    :param message: what went wrong and what to do about it
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(code, message)
        self.code = code
        self.message = message

    def __str__(self) -> str:
        return f"{self.message} [{self.code}]"

    def __repr__(self) -> str:
        return f"{type(self).__name__}(code={self.code!r}, message={self.message!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        # Keeps subclasses with a different __init__ signature picklable (multiprocessing).
        return _rebuild, (type(self), self.code, self.message)

    def to_dict(self) -> dict[str, str]:
        """Return the Error map ``{"code", "message"}`` to send in an err reply.

        :return: the Error map of PROTOCOL.md section 3
        """
        return {"code": self.code, "message": self.message}

    @classmethod
    def from_dict(cls, error: Any) -> ProtocolError:
        """Build the exception for a decoded err reply.

        Known client-side codes map to their subclass. A payload that is not a valid Error map
        becomes ``ProtocolError("internal", ...)`` describing what was received.

        :param error: the decoded payload of an err reply
        :return: the exception to raise (not raised here)
        """
        if (
            isinstance(error, dict)
            and isinstance(error.get("code"), str)
            and isinstance(error.get("message"), str)
        ):
            code, message = error["code"], error["message"]
            subclass = _BY_CODE.get(code)
            return subclass(message) if subclass is not None else ProtocolError(code, message)
        return ProtocolError(
            "internal",
            f"the simulator sent an err reply that is not an Error map: {error!r:.200}",
        )


class SimulatorUnreachable(ProtocolError):
    """No simulator answered (discovery or the first contact failed). Code ``"unreachable"``.

    :param message: which endpoint/simulator was tried and how to start one
    """

    CODE = "unreachable"

    def __init__(self, message: str) -> None:
        super().__init__(self.CODE, message)


class SimulatorLost(ProtocolError):
    """The simulator's liveliness token disappeared: it died or the network split. Code ``"lost"``.

    :param message: which simulator was lost and what to do
    """

    CODE = "lost"

    def __init__(self, message: str) -> None:
        super().__init__(self.CODE, message)


class RequestTimeout(ProtocolError):
    """The simulator is alive but did not answer a request in time. Code ``"timeout"``.

    The simulator may still execute the request later (e.g. a step), so the session's state is
    unknown afterwards: reset it, or create a new session.

    :param message: which operation timed out, after how long, and what to do
    """

    CODE = "timeout"

    def __init__(self, message: str) -> None:
        super().__init__(self.CODE, message)


_BY_CODE: dict[str, type[ProtocolError]] = {
    cls.CODE: cls for cls in (SimulatorUnreachable, SimulatorLost, RequestTimeout)
}


def _rebuild(cls: type[ProtocolError], code: str, message: str) -> ProtocolError:
    """Unpickle helper for :meth:`ProtocolError.__reduce__`."""
    error = ProtocolError.__new__(cls)
    ProtocolError.__init__(error, code, message)
    return error
