"""Zenoh key expressions of the protocol (PROTOCOL.md section 2) and id validation."""

from __future__ import annotations

import re
from typing import Any

ID_PATTERN = re.compile(r"[A-Za-z0-9_.-]{1,64}")

SIM_TOKEN_PREFIX = "covrl/alive/sim/"
CLIENT_TOKEN_PREFIX = "covrl/alive/client/"

# Liveliness key expression matching every simulator token (discovery).
SIM_TOKEN_ALL = SIM_TOKEN_PREFIX + "*"
# Liveliness key expression matching every client token (the simulator watches it).
CLIENT_TOKEN_ALL = CLIENT_TOKEN_PREFIX + "*"


def validate_id(value: Any, what: str = "id") -> str:
    """Check that ``value`` is a valid id: 1 to 64 characters of ``[A-Za-z0-9_.-]``.

    :param value: the candidate id
    :param what: what the id names, for the error message (``"simulator id"``, ...)
    :return: ``value`` unchanged
    :raises ValueError: when ``value`` is not a valid id
    """
    if not isinstance(value, str) or ID_PATTERN.fullmatch(value) is None:
        raise ValueError(
            f"invalid {what} {value!r}: use 1 to 64 characters of letters, digits, '_', '.', '-'"
        )
    return value


def rpc_key(sim: str, op: str) -> str:
    """Key expression to query for operation ``op`` of simulator ``sim``.

    :param sim: simulator id
    :param op: operation name (``"hello"``, ``"step"``, ...)
    :return: ``"covrl/sim/{sim}/rpc/{op}"``
    """
    return f"covrl/sim/{validate_id(sim, 'simulator id')}/rpc/{validate_id(op, 'operation')}"


def rpc_queryable(sim: str) -> str:
    """Key expression the simulator declares its queryable on.

    :param sim: simulator id
    :return: ``"covrl/sim/{sim}/rpc/*"``
    """
    return f"covrl/sim/{validate_id(sim, 'simulator id')}/rpc/*"


def op_from_rpc_key(key: Any) -> str:
    """Operation name of a query's key expression (its last chunk).

    :param key: ``"covrl/sim/{sim}/rpc/{op}"`` (str or ``zenoh.KeyExpr``)
    :return: ``op``
    """
    return str(key).rsplit("/", 1)[-1]


def stream_key(sim: str, stream: str) -> str:
    """Key expression of a session's step stream (PROTOCOL.md section 6).

    :param sim: simulator id
    :param stream: the session's stream id, the ``stream`` of its ``create`` reply (protocol
        1.2; never the session id, which is a secret)
    :return: ``"covrl/sim/{sim}/stream/{stream}"``
    """
    return (
        f"covrl/sim/{validate_id(sim, 'simulator id')}/stream/"
        f"{validate_id(stream, 'stream id')}"
    )


def stream_all(sim: str) -> str:
    """Key expression matching the streams of every session of a simulator (anyone may subscribe).

    :param sim: simulator id
    :return: ``"covrl/sim/{sim}/stream/*"``
    """
    return f"covrl/sim/{validate_id(sim, 'simulator id')}/stream/*"


def sim_token(sim: str) -> str:
    """Liveliness token key of a simulator.

    :param sim: simulator id
    :return: ``"covrl/alive/sim/{sim}"``
    """
    return SIM_TOKEN_PREFIX + validate_id(sim, "simulator id")


def client_token(client: str) -> str:
    """Liveliness token key of a client.

    :param client: client id
    :return: ``"covrl/alive/client/{client}"``
    """
    return CLIENT_TOKEN_PREFIX + validate_id(client, "client id")


def _id_from_token(key: Any, prefix: str, what: str) -> str:
    text = str(key)
    if not text.startswith(prefix):
        raise ValueError(f"{text!r} is not a {what} liveliness token (expected {prefix}<id>)")
    return validate_id(text[len(prefix):], f"{what} id")


def sim_id_from_token(key: Any) -> str:
    """Simulator id of a simulator liveliness token key.

    :param key: ``"covrl/alive/sim/{sim}"`` (str or ``zenoh.KeyExpr``)
    :return: ``sim``
    :raises ValueError: when ``key`` is not a simulator token key
    """
    return _id_from_token(key, SIM_TOKEN_PREFIX, "simulator")


def client_id_from_token(key: Any) -> str:
    """Client id of a client liveliness token key.

    :param key: ``"covrl/alive/client/{client}"`` (str or ``zenoh.KeyExpr``)
    :return: ``client``
    :raises ValueError: when ``key`` is not a client token key
    """
    return _id_from_token(key, CLIENT_TOKEN_PREFIX, "client")
