"""The state every check shares: the simulator under test, its hello reply, and session helpers.

:class:`Harness` holds the Zenoh session, the :class:`~covrl.protocol.conformance.rpc.Rpc` to the
simulator (set by the ``discovery`` check), the ``hello`` reply (set by the ``hello`` check)
and the sessions the running check opened, which are closed after it. Its helpers create,
reset and step sessions and check every reply's format on the way, so that a check reads as
the rule it verifies.
"""

from __future__ import annotations

import contextlib
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from covrl.protocol.conformance.checks import CheckFailed, CheckSkipped, check_space, expect, field
from covrl.protocol.conformance.replies import check_reset_reply, check_step_reply
from covrl.protocol.conformance.rpc import Rpc
from covrl.protocol.keys import client_token, validate_id
from covrl.protocol.version import CAPABILITIES, PROTOCOL_VERSION

# Default settings of PROTOCOL.md section 4.2 (``seed`` is left out: null means fresh entropy,
# and a simulator may echo the seed it drew).
DEFAULT_SETTINGS: dict[str, Any] = {
    "width": 9, "height": 9, "obstacles": 0, "scenarios": None, "num_envs": 1, "max_steps": 500,
    "observation": "paper", "reward": "paper", "autoreset": True, "completable": False,
    "initial_coverage": "start",
}
SETTING_KEYS = (*DEFAULT_SETTINGS, "seed")


@dataclass
class SessionInfo:
    """A session opened by the suite: its id, owner, settings, spaces and stream id (if any).

    :param action_mask: the simulator lists the ``action_mask`` capability, so infos carry it
    """

    id: str
    client: str
    num_envs: int
    settings: dict[str, Any]
    observation_space: dict[str, Any]
    action_space: dict[str, Any]
    stream: str | None = None
    action_mask: bool = False

    @property
    def grid(self) -> tuple[int, int]:
        """The session's ``(width, height)``."""
        return self.settings.get("width", 9), self.settings.get("height", 9)


def random_actions(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` uniformly random actions of Discrete(4), as int64."""
    return rng.integers(0, 4, size=n).astype(np.int64)


class Harness:
    """What the checks share while the suite runs against one simulator.

    :param zsession: an open Zenoh session that can reach the simulator
    :param sim_id: the simulator to test; None: the first one discovered
    :param timeout: seconds to wait for each reply (and for discovery)
    """

    def __init__(self, zsession: zenoh.Session, sim_id: str | None = None, timeout: float = 5.0) -> None:
        self.zsession = zsession
        self.sim_id = sim_id
        self.timeout = timeout
        self.client = f"conformance-{secrets.token_hex(4)}"
        self.rpc: Rpc | None = None
        self.hello: dict[str, Any] | None = None
        self.tokens: list[Any] = []
        self.opened: list[tuple[str, str]] = []  # (client, session id) to close after each check

    # -- the simulator's hello ---------------------------------------------------------------

    @property
    def capabilities(self) -> list[str]:
        """The ``capabilities`` of the hello reply."""
        return self.hello["capabilities"]

    @property
    def limits(self) -> dict[str, int]:
        """The ``limits`` of the hello reply."""
        return self.hello["limits"]

    def require(self, capability: str) -> None:
        """Skip the current check unless the simulator lists ``capability``."""
        if capability not in self.capabilities:
            raise CheckSkipped(f"the simulator does not list the {capability!r} capability")

    # -- clients -----------------------------------------------------------------------------

    def hello_request(self, client: str, version: str = PROTOCOL_VERSION) -> dict[str, Any]:
        """A hello request from ``client`` speaking ``version``."""
        return {"protocol": version, "client": client, "capabilities": list(CAPABILITIES)}

    def new_client(self) -> str:
        """Declare a new client's liveliness token and complete its hello; return its id."""
        client = f"conformance-{secrets.token_hex(4)}"
        self.tokens.append(self.zsession.liveliness().declare_token(client_token(client)))
        self.rpc.ok("hello", self.hello_request(client))
        return client

    # -- sessions ----------------------------------------------------------------------------

    def base_settings(self, **settings: Any) -> dict[str, Any]:
        """Settings for a test session; autoreset follows the simulator's capability."""
        if "autoreset" not in self.capabilities:
            settings.setdefault("autoreset", False)
        return settings

    def create(self, client: str | None = None, **settings: Any) -> SessionInfo:
        """Create a session (closed again at the end of the check) and check its reply."""
        client = client or self.client
        reply = self.rpc.ok("create", {"client": client, "settings": settings}, timeout=2 * self.timeout)
        session_id = field(reply, "session", "create reply")
        expect(isinstance(session_id, str), f"create reply session must be a str, got {session_id!r}")
        _expect_id(session_id, "session id")
        self.opened.append((client, session_id))
        info = SessionInfo(
            id=session_id,
            client=client,
            num_envs=field(reply, "num_envs", "create reply"),
            settings=field(reply, "settings", "create reply"),
            observation_space=check_space(field(reply, "observation_space", "create reply"), "observation_space"),
            action_space=check_space(field(reply, "action_space", "create reply"), "action_space"),
            stream=reply.get("stream"),
            action_mask="action_mask" in self.capabilities,
        )
        if "stream" in self.capabilities:
            # Section 4.2 (1.2): a separate stream id, never the session id (which is a secret).
            expect(isinstance(info.stream, str), f"create reply stream must be a str (the stream capability is listed), got {info.stream!r}")
            _expect_id(info.stream, "stream id")
            expect(session_id not in info.stream and info.stream not in session_id,
                   "create reply stream id is (or contains) the session id; it must be a separate random id")
        expect(info.num_envs == settings.get("num_envs", 1),
               f"create reply num_envs is {info.num_envs!r}, asked for {settings.get('num_envs', 1)}")
        expect(isinstance(info.settings, dict), "create reply settings is not a map")
        return info

    def reset(self, info: SessionInfo, seed: int | None = None, index: list[int] | None = None) -> dict[str, Any]:
        """Reset ``info`` (must succeed) and check the reply's format."""
        reply = self.rpc.ok("reset", {"client": info.client, "session": info.id, "seed": seed, "index": index})
        check_reset_reply(info, reply, list(range(info.num_envs)) if index is None else index)
        return reply

    def step(self, info: SessionInfo, actions: Any) -> dict[str, Any]:
        """Step ``info`` (must succeed) and check the reply's format."""
        reply = self.rpc.ok("step", {"client": info.client, "session": info.id, "actions": actions})
        check_step_reply(info, reply)
        return reply

    def step_error(self, info: SessionInfo, actions: Any, code: str, what: str) -> str:
        """Send a step of ``info`` that must fail with ``code``; return the error message."""
        return self.rpc.error("step", {"client": info.client, "session": info.id, "actions": actions}, code, what)

    def run_actions(self, info: SessionInfo, actions: Sequence[np.ndarray], seed: int | None = None) -> list[Any]:
        """Reset ``info`` (with ``seed``) then step it through ``actions``; return the replies."""
        replies: list[Any] = [self.reset(info, seed=seed)]
        for a in actions:
            replies.append(self.step(info, a))
        return replies

    def close_sessions(self) -> None:
        """Close the sessions the current check opened (errors ignored: some are closed already)."""
        for client, session_id in self.opened:
            with contextlib.suppress(Exception):
                self.rpc.call("close", {"client": client, "session": session_id})
        self.opened.clear()

    def cleanup(self) -> None:
        """Close every session still open and undeclare the suite's client tokens."""
        self.close_sessions()
        for token in self.tokens:
            with contextlib.suppress(Exception):
                token.undeclare()
        self.tokens.clear()


def _expect_id(value: str, what: str) -> None:
    """Fail the check unless ``value`` is a valid id (section 2)."""
    try:
        validate_id(value, what)
    except ValueError as exc:
        raise CheckFailed(str(exc)) from None
