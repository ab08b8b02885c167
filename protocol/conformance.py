"""Black-box conformance suite for covrl simulators (``covrl conformance``).

Modeled on dm_env_rpc's compliance tests: every check talks to a running simulator over raw
Zenoh queries, using only what ``PROTOCOL.md`` defines (this module never imports the
simulator's code), and yields a :class:`CheckResult` with a reason. Checks for optional
features (``autoreset``, ``seeding``, ``scenarios``, ``stream``) are skipped when the simulator
does not list the capability in ``hello``.

Use it from Python::

    from protocol.conformance import run_conformance
    results = run_conformance("tcp/127.0.0.1:7447")
    assert all(r.passed for r in results)

or from the shell: ``covrl conformance --connect tcp/127.0.0.1:7447``.
"""

from __future__ import annotations

import contextlib
import math
import random
import secrets
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from protocol.codec import decode, encode
from protocol.errors import ProtocolError
from protocol.keys import SIM_TOKEN_ALL, client_token, rpc_key, sim_id_from_token, stream_all, stream_key, validate_id
from protocol.reference_world import PAPER_OBS_SIZE, ReferenceEnv, Scenario, coverable_cells
from protocol.version import CAPABILITIES, PROTOCOL_VERSION, parse_version

# Default settings of PROTOCOL.md section 4.2 (``seed`` is left out: null means fresh entropy,
# and a simulator may echo the seed it drew).
DEFAULT_SETTINGS: dict[str, Any] = {
    "width": 9, "height": 9, "obstacles": 0, "scenarios": None, "num_envs": 1, "max_steps": 500,
    "observation": "paper", "reward": "paper", "autoreset": True, "completable": False,
    "initial_coverage": "start",
}
SETTING_KEYS = (*DEFAULT_SETTINGS, "seed")
# The largest request this suite sends to test ``too_large``; above it the check is skipped.
MAX_TOO_LARGE_PROBE = 64 * 1024 * 1024
# The most sessions the suite opens to test ``limit_reached``; with more room the check is skipped.
MAX_SESSIONS_TO_FILL = 16
# Tolerances when comparing a simulator's float32 values with the reference model.
OBS_ATOL = 1e-5
REWARD_ATOL = 1e-4


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------


@dataclass
class CheckResult:
    """The outcome of one conformance check.

    :param name: the check's name, e.g. ``"error_unknown_op"``
    :param passed: True when the check passed (or was skipped)
    :param reason: what was verified, or what went wrong
    :param skipped: True when the check did not apply (capability not listed, ...)
    """

    name: str
    passed: bool
    reason: str
    skipped: bool = False

    @property
    def status(self) -> str:
        """``"PASS"``, ``"FAIL"`` or ``"SKIP"``."""
        if self.skipped:
            return "SKIP"
        return "PASS" if self.passed else "FAIL"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict ``{"name", "status", "passed", "skipped", "reason"}``."""
        return {"name": self.name, "status": self.status, "passed": self.passed,
                "skipped": self.skipped, "reason": self.reason}


class CheckFailed(Exception):
    """Raised inside a check when the simulator does something the protocol forbids."""


class CheckSkipped(Exception):
    """Raised inside a check when it does not apply to this simulator."""


def expect(condition: Any, reason: str) -> None:
    """Fail the current check with ``reason`` unless ``condition`` holds.

    :param condition: what must be true
    :param reason: the failure message
    :raises CheckFailed: when ``condition`` is false
    """
    if not condition:
        raise CheckFailed(reason)


def field(mapping: Any, key: str, what: str) -> Any:
    """Return ``mapping[key]``, failing the check when ``mapping`` is not a map or lacks ``key``.

    :param mapping: a decoded map
    :param key: the field name
    :param what: the map's name for the message, e.g. ``"step reply"``
    :return: the value
    :raises CheckFailed: when the field is missing
    """
    expect(isinstance(mapping, dict), f"{what} is not a map (got {type(mapping).__name__})")
    expect(key in mapping, f"{what} has no {key!r} field (fields: {sorted(mapping)})")
    return mapping[key]


def expect_array(value: Any, what: str, shape: Sequence[int], dtype: str) -> np.ndarray:
    """Check that ``value`` is an Array of the given shape and dtype.

    :param value: the decoded value
    :param what: its name for the message, e.g. ``"step reply reward"``
    :param shape: the expected shape
    :param dtype: the expected NumPy type string, e.g. ``"<f4"``
    :return: the array
    :raises CheckFailed: when it is not an Array, or the shape or dtype differ
    """
    expect(isinstance(value, np.ndarray), f"{what} is not an Array (got {type(value).__name__})")
    expect(value.dtype.str == dtype, f"{what} has dtype {value.dtype.str}, expected {dtype}")
    expect(list(value.shape) == list(shape), f"{what} has shape {list(value.shape)}, expected {list(shape)}")
    return value


def check_space(space: Any, what: str) -> dict[str, Any]:
    """Check that ``space`` is a well-formed Space map (section 3).

    :param space: the decoded Space
    :param what: its name for the message
    :return: the space
    :raises CheckFailed: naming the first problem
    """
    kind = field(space, "type", what)
    if kind == "discrete":
        n = field(space, "n", what)
        expect(type(n) is int and n >= 1, f"{what} n must be an int >= 1, got {n!r}")
        expect(space.get("start", 0) == 0 and type(space.get("start", 0)) is int,
               f"{what} start must be 0, got {space.get('start')!r}")
        return space
    expect(kind == "box", f"{what} type must be 'box' or 'discrete', got {kind!r}")
    shape, dtype = field(space, "shape", what), field(space, "dtype", what)
    expect(isinstance(shape, list) and all(type(d) is int and d >= 0 for d in shape),
           f"{what} shape must be a list of non-negative ints, got {shape!r}")
    expect(isinstance(dtype, str), f"{what} dtype must be a str, got {dtype!r}")
    low = expect_array(field(space, "low", what), f"{what} low", shape, dtype)
    high = expect_array(field(space, "high", what), f"{what} high", shape, dtype)
    expect(not np.any(low > high), f"{what} has low > high somewhere")
    return space


def expect_in_space(value: Any, space: dict[str, Any], k: int, what: str) -> np.ndarray:
    """Check that ``value`` is a batch of ``k`` elements of ``space`` (shape ``(k, *shape)``).

    :param value: the decoded batch
    :param space: a Space map checked by :func:`check_space`
    :param k: the batch size
    :param what: its name for the message
    :return: the batch
    :raises CheckFailed: on a wrong shape or dtype, or a value outside the space
    """
    if space["type"] == "discrete":
        expect(isinstance(value, np.ndarray) and value.dtype.kind in "iu" and list(value.shape) == [k],
               f"{what} must be an integer Array of shape [{k}]")
        expect(np.all((value >= 0) & (value < space["n"])), f"{what} has values outside Discrete({space['n']})")
        return value
    array = expect_array(value, what, [k, *space["shape"]], space["dtype"])
    if array.dtype.kind == "f":
        expect(np.all(np.isfinite(array)), f"{what} holds non-finite values")
    outside = ~((array >= space["low"]) & (array <= space["high"]))
    if np.any(outside):
        where = np.argwhere(outside)[0].tolist()
        raise CheckFailed(f"{what} has values outside the space, e.g. {array[tuple(where)]} at {where}")
    return array


def check_scenario(value: Any, width: int, height: int, what: str) -> Scenario:
    """Check a Scenario map against the session's grid.

    :param value: the decoded Scenario
    :param width: the session's grid width
    :param height: the session's grid height
    :param what: its name for the message
    :return: the parsed scenario
    :raises CheckFailed: when it is malformed or of another size
    """
    try:
        scenario = Scenario.from_map(value)
    except ValueError as exc:
        raise CheckFailed(f"{what}: {exc}") from None
    expect((scenario.width, scenario.height) == (width, height),
           f"{what} is {scenario.width}x{scenario.height}, the session grid is {width}x{height}")
    return scenario


# ---------------------------------------------------------------------------------------------
# Raw requests
# ---------------------------------------------------------------------------------------------


@dataclass
class Reply:
    """One decoded reply: ``ok`` and the reply map, or not ``ok`` and the Error map."""

    ok: bool
    value: Any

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
        body = (reply.ok if ok else reply.err).payload.to_bytes()
        try:
            value = decode(body)
        except ProtocolError as exc:
            raise CheckFailed(f"the {'ok' if ok else 'err'} reply to {op!r} cannot be decoded: {exc.message}") from None
        expect(isinstance(value, dict), f"the reply to {op!r} is not a map (got {type(value).__name__})")
        if not ok:
            expect(isinstance(value.get("code"), str) and isinstance(value.get("message"), str),
                   f"the err reply to {op!r} is not an Error map {{code: str, message: str}}: {value!r:.200}")
        return Reply(ok, value)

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


# ---------------------------------------------------------------------------------------------
# The suite
# ---------------------------------------------------------------------------------------------


@dataclass
class SessionInfo:
    """A session opened by the suite: its id, owner, settings, spaces and stream id (if any)."""

    id: str
    client: str
    num_envs: int
    settings: dict[str, Any]
    observation_space: dict[str, Any]
    action_space: dict[str, Any]
    stream: str | None = None


class ConformanceSuite:
    """Runs every check against one simulator.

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
        self._tokens: list[Any] = []
        self._opened: list[tuple[str, str]] = []  # (client, session id) to close after each check

    # -- running ---------------------------------------------------------------------------

    def checks(self) -> list[tuple[str, Callable[[], str]]]:
        """The checks in the order they run: ``(name, method)``; each method returns its reason."""
        return [
            ("discovery", self.check_discovery),
            ("hello", self.check_hello),
            ("hello_minor_version", self.check_hello_minor_version),
            ("version_mismatch", self.check_version_mismatch),
            ("create", self.check_create),
            ("create_settings_echo", self.check_create_settings_echo),
            ("step_before_reset", self.check_step_before_reset),
            ("reset", self.check_reset),
            ("reset_index", self.check_reset_index),
            ("random_layouts", self.check_random_layouts),
            ("step", self.check_step),
            ("integer_action_dtypes", self.check_integer_action_dtypes),
            ("world_rules", self.check_world_rules),
            ("autoreset", self.check_autoreset),
            ("no_autoreset", self.check_no_autoreset),
            ("seeding", self.check_seeding),
            ("rejected_step_changes_nothing", self.check_rejected_step_changes_nothing),
            ("scenarios", self.check_scenarios),
            ("unknown_fields_ignored", self.check_unknown_fields_ignored),
            ("status", self.check_status),
            ("stream", self.check_stream),
            ("client_liveliness", self.check_client_liveliness),
            ("error_unknown_op", self.check_error_unknown_op),
            ("error_bad_request_msgpack", self.check_error_bad_request_msgpack),
            ("error_bad_request_random_bytes", self.check_error_bad_request_random_bytes),
            ("error_bad_request_not_map", self.check_error_bad_request_not_map),
            ("error_bad_request_fields", self.check_error_bad_request_fields),
            ("error_too_large", self.check_error_too_large),
            ("error_no_handshake", self.check_error_no_handshake),
            ("error_invalid_settings", self.check_error_invalid_settings),
            ("error_unknown_session", self.check_error_unknown_session),
            ("error_other_client_session", self.check_error_other_client_session),
            ("error_closed_session", self.check_error_closed_session),
            ("error_wrong_action_count", self.check_error_wrong_action_count),
            ("error_invalid_action", self.check_error_invalid_action),
            ("error_limit_reached", self.check_error_limit_reached),
            ("alive_after_errors", self.check_alive_after_errors),
        ]

    def run(self) -> list[CheckResult]:
        """Run every check and return the results (the suite never raises for a bad simulator)."""
        results = []
        try:
            for name, method in self.checks():
                results.append(self._run_one(name, method))
        finally:
            self._cleanup()
        return results

    def _run_one(self, name: str, method: Callable[[], str]) -> CheckResult:
        """Run one check, turning its outcome (or exception) into a result; close its sessions."""
        if name not in ("discovery", "hello") and self.hello is None:
            return CheckResult(name, True, "not run: needs a simulator that answers hello", skipped=True)
        try:
            reason = method()
            return CheckResult(name, True, reason)
        except CheckSkipped as exc:
            return CheckResult(name, True, str(exc), skipped=True)
        except CheckFailed as exc:
            return CheckResult(name, False, str(exc))
        except Exception as exc:  # a reply so malformed that the suite tripped over it
            line = traceback.extract_tb(exc.__traceback__)[-1].lineno
            return CheckResult(name, False, f"unexpected {type(exc).__name__} while checking (conformance.py:{line}): {exc}")
        finally:
            self._close_sessions()

    def _cleanup(self) -> None:
        """Close every session still open and undeclare the suite's client tokens."""
        self._close_sessions()
        for token in self._tokens:
            with contextlib.suppress(Exception):
                token.undeclare()
        self._tokens.clear()

    # -- helpers ---------------------------------------------------------------------------

    def _require(self, capability: str) -> None:
        """Skip the current check unless the simulator lists ``capability``."""
        if capability not in self.hello["capabilities"]:
            raise CheckSkipped(f"the simulator does not list the {capability!r} capability")

    @property
    def _limits(self) -> dict[str, int]:
        """The ``limits`` of the hello reply."""
        return self.hello["limits"]

    def _new_client(self) -> str:
        """Declare a new client's liveliness token and complete its hello; return its id."""
        client = f"conformance-{secrets.token_hex(4)}"
        self._tokens.append(self.zsession.liveliness().declare_token(client_token(client)))
        self.rpc.ok("hello", self._hello_request(client))
        return client

    def _hello_request(self, client: str, version: str = PROTOCOL_VERSION) -> dict[str, Any]:
        """A hello request from ``client`` speaking ``version``."""
        return {"protocol": version, "client": client, "capabilities": list(CAPABILITIES)}

    def _base_settings(self, **settings: Any) -> dict[str, Any]:
        """Settings for a test session; autoreset follows the simulator's capability."""
        if "autoreset" not in self.hello["capabilities"]:
            settings.setdefault("autoreset", False)
        return settings

    def _create(self, client: str | None = None, **settings: Any) -> SessionInfo:
        """Create a session (closed again at the end of the check) and check its reply."""
        client = client or self.client
        reply = self.rpc.ok("create", {"client": client, "settings": settings}, timeout=2 * self.timeout)
        session_id = field(reply, "session", "create reply")
        expect(isinstance(session_id, str), f"create reply session must be a str, got {session_id!r}")
        try:
            validate_id(session_id, "session id")
        except ValueError as exc:
            raise CheckFailed(str(exc)) from None
        self._opened.append((client, session_id))
        info = SessionInfo(
            id=session_id,
            client=client,
            num_envs=field(reply, "num_envs", "create reply"),
            settings=field(reply, "settings", "create reply"),
            observation_space=check_space(field(reply, "observation_space", "create reply"), "observation_space"),
            action_space=check_space(field(reply, "action_space", "create reply"), "action_space"),
            stream=reply.get("stream"),
        )
        if "stream" in self.hello["capabilities"]:
            # Section 4.2 (1.2): a separate stream id, never the session id (which is a secret).
            expect(isinstance(info.stream, str), f"create reply stream must be a str (the stream capability is listed), got {info.stream!r}")
            try:
                validate_id(info.stream, "stream id")
            except ValueError as exc:
                raise CheckFailed(str(exc)) from None
            expect(session_id not in info.stream and info.stream not in session_id,
                   "create reply stream id is (or contains) the session id; it must be a separate random id")
        expect(info.num_envs == settings.get("num_envs", 1),
               f"create reply num_envs is {info.num_envs!r}, asked for {settings.get('num_envs', 1)}")
        expect(isinstance(info.settings, dict), "create reply settings is not a map")
        return info

    def _close_sessions(self) -> None:
        """Close the sessions the current check opened (errors ignored: some are closed already)."""
        for client, session_id in self._opened:
            with contextlib.suppress(Exception):
                self.rpc.call("close", {"client": client, "session": session_id})
        self._opened.clear()

    def _reset(self, info: SessionInfo, seed: int | None = None, index: list[int] | None = None) -> dict[str, Any]:
        """Reset ``info`` (must succeed) and check the reply's format."""
        reply = self.rpc.ok("reset", {"client": info.client, "session": info.id, "seed": seed, "index": index})
        self._check_reset_reply(info, reply, list(range(info.num_envs)) if index is None else index)
        return reply

    def _step(self, info: SessionInfo, actions: np.ndarray) -> dict[str, Any]:
        """Step ``info`` (must succeed) and check the reply's format."""
        reply = self.rpc.ok("step", {"client": info.client, "session": info.id, "actions": actions})
        self._check_step_reply(info, reply)
        return reply

    def _grid(self, info: SessionInfo) -> tuple[int, int]:
        """The session's ``(width, height)``."""
        return info.settings.get("width", 9), info.settings.get("height", 9)

    def _check_reset_reply(self, info: SessionInfo, reply: dict[str, Any], index: list[int]) -> list[Scenario]:
        """Check the shapes, dtypes and scenario format of a reset reply; return its scenarios."""
        k = len(index)
        expect_in_space(field(reply, "obs", "reset reply"), info.observation_space, k, "reset obs")
        got_index = expect_array(field(reply, "index", "reset reply"), "reset index", [k], "<i4")
        expect(got_index.tolist() == list(index), f"reset index is {got_index.tolist()}, expected {list(index)}")
        rinfo = field(reply, "info", "reset reply")
        position = expect_array(field(rinfo, "position", "reset info"), "reset info position", [k, 2], "<i4")
        covered = expect_array(field(rinfo, "covered", "reset info"), "reset info covered", [k], "<i4")
        collided = expect_array(field(rinfo, "collided", "reset info"), "reset info collided", [k], "|b1")
        coverable = expect_array(field(rinfo, "coverable", "reset info"), "reset info coverable", [k], "<i4")
        scenarios = field(rinfo, "scenario", "reset info")
        expect(isinstance(scenarios, list) and len(scenarios) == k, f"reset info scenario must be a list of {k} Scenarios")
        width, height = self._grid(info)
        parsed = [check_scenario(s, width, height, f"reset info scenario[{j}]") for j, s in enumerate(scenarios)]
        self._check_action_mask(rinfo, k, "reset info")
        for j, scenario in enumerate(parsed):
            expect(tuple(position[j]) == scenario.start,
                   f"reset env {index[j]}: position {position[j].tolist()} is not the scenario start {list(scenario.start)}")
            expect(not collided[j], f"reset env {index[j]}: collided is true at reset")
            expect(coverable[j] == len(coverable_cells(scenario)),
                   f"reset env {index[j]}: coverable is {coverable[j]}, section 7 gives {len(coverable_cells(scenario))}")
            expect(1 <= covered[j] <= coverable[j], f"reset env {index[j]}: covered {covered[j]} not in 1..coverable")
        return parsed

    def _check_step_reply(self, info: SessionInfo, reply: dict[str, Any]) -> None:
        """Check the shapes and dtypes of every field of a step reply."""
        n = info.num_envs
        expect_in_space(field(reply, "obs", "step reply"), info.observation_space, n, "step obs")
        reward = expect_array(field(reply, "reward", "step reply"), "step reward", [n], "<f4")
        expect(np.all(np.isfinite(reward)), f"step reward holds non-finite values: {reward.tolist()}")
        terminated = expect_array(field(reply, "terminated", "step reply"), "step terminated", [n], "|b1")
        truncated = expect_array(field(reply, "truncated", "step reply"), "step truncated", [n], "|b1")
        sinfo = field(reply, "info", "step reply")
        expect_array(field(sinfo, "position", "step info"), "step info position", [n, 2], "<i4")
        expect_array(field(sinfo, "covered", "step info"), "step info covered", [n], "<i4")
        expect_array(field(sinfo, "collided", "step info"), "step info collided", [n], "|b1")
        self._check_action_mask(sinfo, n, "step info")
        ended = np.flatnonzero(terminated | truncated).tolist()
        final, reset = field(reply, "final", "step reply"), field(reply, "reset", "step reply")
        if not ended:
            expect(final is None, "step final must be null when no episode ended")
            expect(reset is None, "step reset must be null when no episode ended")
            return
        expect(final is not None, f"environments {ended} ended but step final is null")
        k = len(ended)
        final_index = expect_array(field(final, "index", "final"), "final index", [k], "<i4")
        expect(sorted(final_index.tolist()) == ended,
               f"final index is {final_index.tolist()}, the environments that ended are {ended}")
        expect_in_space(field(final, "obs", "final"), info.observation_space, k, "final obs")
        finfo = field(final, "info", "final")
        for key, shape, dtype in (("position", [k, 2], "<i4"), ("covered", [k], "<i4"), ("collided", [k], "|b1"),
                                  ("coverable", [k], "<i4"), ("success", [k], "|b1"), ("length", [k], "<i4"),
                                  ("return", [k], "<f4")):
            expect_array(field(finfo, key, "final info"), f"final info {key}", shape, dtype)
        expect(np.all(np.isfinite(finfo["return"])), "final info return holds non-finite values")
        if info.settings.get("autoreset", True):
            expect(reset is not None, f"environments {ended} ended with autoreset on but step reset is null")
            reset_index = expect_array(field(reset, "index", "reset"), "step reset index", [k], "<i4")
            expect(reset_index.tolist() == final_index.tolist(),
                   f"step reset index {reset_index.tolist()} differs from final index {final_index.tolist()}")
            scenarios = field(reset, "scenario", "step reset")
            expect(isinstance(scenarios, list) and len(scenarios) == k, f"step reset scenario must be a list of {k} Scenarios")
            width, height = self._grid(info)
            for j, s in enumerate(scenarios):
                check_scenario(s, width, height, f"step reset scenario[{j}]")
        else:
            expect(reset is None, "step reset must be null with autoreset false")

    def _check_action_mask(self, info: dict[str, Any], k: int, what: str) -> None:
        """With the ``action_mask`` capability, ``info`` must carry ``action_mask`` Array[k, 4] |b1."""
        if "action_mask" in self.hello["capabilities"]:
            expect_array(field(info, "action_mask", what), f"{what} action_mask", [k, 4], "|b1")

    def _random_actions(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` uniformly random actions of Discrete(4), as int64."""
        return rng.integers(0, 4, size=n).astype(np.int64)

    # -- checks: discovery and handshake ----------------------------------------------------

    def check_discovery(self) -> str:
        """A liveliness ``get`` on ``covrl/alive/sim/*`` lists the simulator (section 8)."""
        deadline = time.monotonic() + self.timeout
        seen: list[str] = []
        while True:
            seen = []
            for reply in self.zsession.liveliness().get(SIM_TOKEN_ALL, timeout=min(1.0, self.timeout)):
                if reply.ok is not None:
                    try:
                        seen.append(sim_id_from_token(reply.ok.key_expr))
                    except ValueError as exc:
                        raise CheckFailed(f"malformed simulator token: {exc}") from None
            if (self.sim_id in seen) if self.sim_id else seen:
                break
            if time.monotonic() > deadline:
                wanted = f"token covrl/alive/sim/{self.sim_id}" if self.sim_id else "simulator token (covrl/alive/sim/*)"
                raise CheckFailed(f"no {wanted} within {self.timeout:.1f} s (simulators seen: {', '.join(seen) or 'none'}); "
                                  "is the simulator running and the endpoint right?")
            time.sleep(0.1)
        if self.sim_id is None:
            self.sim_id = sorted(seen)[0]
        self.rpc = Rpc(self.zsession, self.sim_id, self.timeout)
        others = sorted(set(seen) - {self.sim_id})
        return f"token covrl/alive/sim/{self.sim_id} present" + (f" (also seen: {', '.join(others)})" if others else "")

    def check_hello(self) -> str:
        """``hello`` succeeds and its reply has protocol, simulator, capabilities, limits, presets."""
        if self.rpc is None:
            raise CheckFailed("no simulator discovered")
        self._tokens.append(self.zsession.liveliness().declare_token(client_token(self.client)))
        reply = self.rpc.ok("hello", self._hello_request(self.client))
        version = field(reply, "protocol", "hello reply")
        try:
            major = parse_version(version)[0]
        except ProtocolError as exc:
            raise CheckFailed(f"hello reply protocol: {exc.message}") from None
        expect(major == parse_version(PROTOCOL_VERSION)[0], f"hello reply protocol {version} has another MAJOR than {PROTOCOL_VERSION}")
        simulator = field(reply, "simulator", "hello reply")
        for key in ("id", "name", "version"):
            expect(isinstance(field(simulator, key, "hello simulator"), str), f"hello simulator {key} must be a str")
        expect(simulator["id"] == self.sim_id, f"hello simulator id {simulator['id']!r} is not the token's {self.sim_id!r}")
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
        self.hello = reply
        return (f"{simulator['name']} {simulator['version']} speaks {version}; "
                f"capabilities {capabilities}; limits {limits}")

    def check_hello_minor_version(self) -> str:
        """A client of the same MAJOR but another MINOR/PATCH is accepted (section 4.1)."""
        major, minor, patch = parse_version(PROTOCOL_VERSION)
        accepted = []
        for version in (f"{major}.{minor + 1}.0", f"{major}.{minor}.{patch + 7}"):
            self.rpc.ok("hello", self._hello_request(self.client, version))
            accepted.append(version)
        return f"hello with protocol {' and '.join(accepted)} accepted"

    def check_version_mismatch(self) -> str:
        """A client of MAJOR+1 is refused with ``version_mismatch`` naming both versions."""
        major = parse_version(PROTOCOL_VERSION)[0]
        client_version = f"{major + 1}.0.0"
        message = self.rpc.error("hello", self._hello_request(f"conformance-{secrets.token_hex(4)}", client_version),
                                 "version_mismatch", f"protocol {client_version}")
        sim_version = self.hello["protocol"]
        expect(client_version in message and sim_version in message,
               f"version_mismatch message must name {client_version} and {sim_version}: {message!r}")
        return f"protocol {client_version} refused: {message!r}"

    # -- checks: create, reset, step ---------------------------------------------------------

    def check_create(self) -> str:
        """``create`` returns a session id, num_envs and well-formed spaces (``paper``: Box(0, 1, (11,)))."""
        first = self._create(**self._base_settings())
        second = self._create(**self._base_settings())
        expect(first.id != second.id, "two creates returned the same session id")
        expect(len(first.id) >= 22, f"session id {first.id[:8]}... has {len(first.id)} characters: too short to hold 128 random bits")
        action = first.action_space
        expect(action["type"] == "discrete" and action["n"] == 4, f"action space must be Discrete(4), got {action!r}")
        obs = first.observation_space
        expect(obs["type"] == "box" and obs["shape"] == [PAPER_OBS_SIZE] and obs["dtype"] == "<f4",
               f"the paper observation space must be Box shape [11] <f4, got {obs['type']} {obs.get('shape')} {obs.get('dtype')}")
        expect(np.all(obs["low"] == 0) and np.all(obs["high"] == 1), "the paper observation space must be Box(0, 1)")
        return f"session {first.id[:8]}...: Discrete(4) actions, Box(0, 1, (11,), <f4) observations"

    def check_create_settings_echo(self) -> str:
        """``create`` echoes the settings in force with the defaults filled in."""
        info = self._create(**self._base_settings())
        for key in SETTING_KEYS:
            field(info.settings, key, "create reply settings")
        expected = dict(DEFAULT_SETTINGS, **self._base_settings())
        for key, value in expected.items():
            expect(info.settings[key] == value and type(info.settings[key]) is type(value),
                   f"create reply settings {key} is {info.settings[key]!r}, the default is {value!r}")
        given = self._base_settings(width=7, height=5, num_envs=3, max_steps=40, seed=11, initial_coverage="window")
        info = self._create(**given)
        for key, value in given.items():
            expect(info.settings.get(key) == value, f"create reply settings {key} is {info.settings.get(key)!r}, asked for {value!r}")
        return "every setting echoed; defaults filled in; explicit values kept"

    def check_step_before_reset(self) -> str:
        """The first operation on a new session must be ``reset``: ``step`` gets ``needs_reset``."""
        info = self._create(**self._base_settings(num_envs=2))
        self.rpc.error("step", {"client": self.client, "session": info.id, "actions": np.zeros(2, np.int64)},
                       "needs_reset", "a session that was never reset")
        return "step before reset refused with needs_reset"

    def check_reset(self) -> str:
        """``reset`` returns obs in the space, shape (N, 11), info fields and valid scenarios."""
        n = 4
        info = self._create(**self._base_settings(num_envs=n, obstacles=10, seed=5))
        reply = self._reset(info)
        scenarios = [Scenario.from_map(s) for s in reply["info"]["scenario"]]
        for i, scenario in enumerate(scenarios):
            self._compare_env(ReferenceEnv(scenario, 500), reply["obs"][i], reply["info"], i, f"reset env {i}")
        return f"{n} environments reset: obs {list(reply['obs'].shape)} in space, info and scenarios valid"

    def check_reset_index(self) -> str:
        """``reset`` with ``index`` resets only those environments, in the order given."""
        info = self._create(**self._base_settings(num_envs=4, obstacles=5))
        self._reset(info)
        reply = self._reset(info, index=[3, 1])
        return f"reset index [3, 1] returned obs {list(reply['obs'].shape)} for those environments, in that order"

    def check_random_layouts(self) -> str:
        """Random layouts have the asked obstacle count, a start with a free 4-neighbour, and
        with ``completable`` every free cell coverable (section 7)."""
        width, height, obstacles = 6, 6, 14
        for completable in (False, True):
            info = self._create(**self._base_settings(num_envs=8, width=width, height=height, obstacles=obstacles,
                                                      completable=completable))
            reply = self._reset(info)
            for j, raw in enumerate(reply["info"]["scenario"]):
                s = Scenario.from_map(raw)
                expect(len(s.obstacles) == obstacles, f"env {j} layout has {len(s.obstacles)} obstacles, asked for {obstacles}")
                expect(any(s.free(s.start[0] + dx, s.start[1] + dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))),
                       f"env {j} layout start {list(s.start)} has no free 4-neighbour (such layouts are redrawn)")
                if completable:
                    free = width * height - obstacles
                    expect(reply["info"]["coverable"][j] == free,
                           f"completable env {j}: {reply['info']['coverable'][j]} of {free} free cells coverable")
        return f"{width}x{height} with {obstacles} obstacles, completable false and true: layouts follow section 7"

    def check_step(self) -> str:
        """A batched ``step`` of N environments: shapes and dtypes of every field, finite rewards."""
        n = 6
        info = self._create(**self._base_settings(num_envs=n, obstacles=8, max_steps=10))
        self._reset(info)
        rng = np.random.default_rng(0)
        for _ in range(25):
            self._step(info, self._random_actions(rng, n))
        return f"25 steps of {n} environments: every field well formed, rewards finite"

    def check_integer_action_dtypes(self) -> str:
        """Actions of any integer dtype are accepted (section 3)."""
        n = 3
        info = self._create(**self._base_settings(num_envs=n))
        self._reset(info)
        dtypes = ["|u1", "|i1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8"]
        for dtype in dtypes:
            self._step(info, np.array([0, 2, 1], dtype=dtype))
        return f"actions accepted as {', '.join(dtypes)}"

    def _compare_env(self, ref: ReferenceEnv, obs: np.ndarray, info: dict[str, Any], i: int, where: str) -> None:
        """Compare environment ``i`` of a reply (its obs row and info arrays) with the reference."""
        expect(tuple(info["position"][i]) == ref.position,
               f"{where}: position {info['position'][i].tolist()}, section 7 gives {list(ref.position)}")
        expect(info["covered"][i] == len(ref.covered), f"{where}: covered {info['covered'][i]}, section 7 gives {len(ref.covered)}")
        expect(bool(info["collided"][i]) == ref.collided, f"{where}: collided {bool(info['collided'][i])}, section 7 gives {ref.collided}")
        if "action_mask" in self.hello["capabilities"] and "action_mask" in info:
            mask, expected_mask = info["action_mask"][i], ref.action_mask()
            expect(np.array_equal(mask, expected_mask),
                   f"{where}: action_mask {mask.tolist()}, the rays give {expected_mask.tolist()} (E, W, N, S)")
        expected = ref.observation()
        expect(np.allclose(obs, expected, atol=OBS_ATOL),
               f"{where}: paper obs {np.round(obs, 4).tolist()}, section 7 gives {np.round(expected, 4).tolist()}")

    def _drive(self, info: SessionInfo, steps: int, seed: int) -> tuple[int, int]:
        """Step ``info`` with random actions, comparing everything with the reference model.

        :return: (episodes ended, autoresets seen)
        """
        settings = info.settings
        initial = settings.get("initial_coverage", "start")
        reply = self._reset(info)
        refs = [ReferenceEnv(Scenario.from_map(s), settings["max_steps"], initial) for s in reply["info"]["scenario"]]
        for i, ref in enumerate(refs):
            self._compare_env(ref, reply["obs"][i], reply["info"], i, f"reset env {i}")
        rng = np.random.default_rng(seed)
        ended_total = resets = 0
        for t in range(steps):
            actions = self._random_actions(rng, info.num_envs)
            reply = self._step(info, actions)
            outcomes = [ref.step(int(a)) for ref, a in zip(refs, actions)]
            ended = []
            for i, out in enumerate(outcomes):
                where = f"step {t} env {i} (action {actions[i]})"
                expect(abs(float(reply["reward"][i]) - out.reward) <= REWARD_ATOL,
                       f"{where}: reward {reply['reward'][i]:.4f}, the paper reward is {out.reward:.4f}")
                expect(bool(reply["terminated"][i]) == out.terminated,
                       f"{where}: terminated {bool(reply['terminated'][i])}, section 7 gives {out.terminated}")
                expect(bool(reply["truncated"][i]) == out.truncated,
                       f"{where}: truncated {bool(reply['truncated'][i])}, section 7 gives {out.truncated}")
                if out.terminated or out.truncated:
                    ended.append(i)
                else:
                    self._compare_env(refs[i], reply["obs"][i], reply["info"], i, where)
            if not ended:
                continue
            final = reply["final"]
            order = final["index"].tolist()
            for j, i in enumerate(order):
                ref, where = refs[i], f"step {t} final env {i}"
                self._compare_env(ref, final["obs"][j], final["info"], j, where)
                finfo = final["info"]
                expect(finfo["coverable"][j] == ref.coverable, f"{where}: coverable {finfo['coverable'][j]}, expected {ref.coverable}")
                expect(bool(finfo["success"][j]) == outcomes[i].success, f"{where}: success {bool(finfo['success'][j])}, expected {outcomes[i].success}")
                expect(finfo["length"][j] == ref.length, f"{where}: length {finfo['length'][j]}, the episode took {ref.length} steps")
                expect(math.isclose(float(finfo["return"][j]), ref.episode_return, rel_tol=1e-4, abs_tol=1e-3),
                       f"{where}: return {finfo['return'][j]:.4f}, the episode's rewards sum to {ref.episode_return:.4f}")
            ended_total += len(order)
            if settings.get("autoreset", True):
                for j, i in enumerate(reply["reset"]["index"].tolist()):
                    refs[i] = ReferenceEnv(Scenario.from_map(reply["reset"]["scenario"][j]), settings["max_steps"], initial)
                    self._compare_env(refs[i], reply["obs"][i], reply["info"], i, f"step {t} env {i} after autoreset")
                resets += len(order)
            else:
                for i in order:
                    self._compare_env(refs[i], reply["obs"][i], reply["info"], i, f"step {t} env {i} (ended)")
                again = self._reset(info, index=order)
                for j, i in enumerate(order):
                    refs[i] = ReferenceEnv(Scenario.from_map(again["info"]["scenario"][j]), settings["max_steps"], initial)
                    self._compare_env(refs[i], again["obs"][j], again["info"], j, f"reset env {i} after step {t}")
        return ended_total, resets

    def check_world_rules(self) -> str:
        """Positions, coverage, collisions, rewards, episode ends and the paper observation follow
        section 7 step by step, including after autoresets, for both initial coverages."""
        total = 0
        for initial in ("start", "window"):
            info = self._create(**self._base_settings(num_envs=8, width=7, height=6, obstacles=12, max_steps=25,
                                                      initial_coverage=initial))
            ended, _ = self._drive(info, 120, seed=1 if initial == "start" else 2)
            total += ended
        expect(total > 0, "no episode ended in 240 steps of 8 environments with max_steps 25")
        return f"240 steps x 8 environments match the reference rules ({total} episodes ended)"

    def check_autoreset(self) -> str:
        """With autoreset, an ended episode's summary is in ``final`` and obs[i] is the new episode's."""
        self._require("autoreset")
        n = 5
        info = self._create(num_envs=n, obstacles=10, max_steps=30, autoreset=True)
        reply = self._reset(info)
        lengths, returns = np.zeros(n, int), np.zeros(n)
        rng = np.random.default_rng(3)
        for t in range(200):
            reply = self._step(info, self._random_actions(rng, n))
            lengths += 1
            returns += reply["reward"]
            if reply["final"] is None:
                continue
            final, reset = reply["final"], reply["reset"]
            width, height = self._grid(info)
            for j, i in enumerate(final["index"].tolist()):
                expect(final["info"]["length"][j] == lengths[i],
                       f"final length of env {i} is {final['info']['length'][j]}, its episode took {lengths[i]} steps")
                expect(math.isclose(float(final["info"]["return"][j]), returns[i], rel_tol=1e-4, abs_tol=1e-3),
                       f"final return of env {i} is {final['info']['return'][j]:.4f}, its rewards sum to {returns[i]:.4f}")
                scenario = check_scenario(reset["scenario"][j], width, height, f"reset scenario of env {i}")
                ref = ReferenceEnv(scenario, 30)
                self._compare_env(ref, reply["obs"][i], reply["info"], i, f"obs[{i}] after autoreset (new episode)")
                lengths[i], returns[i] = 0, 0.0
            return (f"episode of env {final['index'].tolist()} ended at step {t}: final well formed, "
                    f"reset scenario valid, obs[i] is the new episode's first observation")
        raise CheckFailed("no episode ended in 200 steps with max_steps 30")

    def check_no_autoreset(self) -> str:
        """With autoreset false, ``final`` is given, ``reset`` is null, and stepping again gets ``needs_reset``."""
        n = 3
        info = self._create(num_envs=n, max_steps=4, autoreset=False)
        self._reset(info)
        actions = np.array([0, 2, 1], dtype=np.int64)
        for _ in range(3):
            reply = self._step(info, actions)
            expect(reply["final"] is None, "an episode ended before max_steps in an obstacle-free grid")
        reply = self._step(info, actions)
        expect(reply["final"] is not None and sorted(reply["final"]["index"].tolist()) == list(range(n)),
               "every episode reached max_steps = 4 but final does not list them all")
        expect(np.all(reply["truncated"]), "episodes at max_steps must be truncated")
        expect(np.allclose(reply["final"]["obs"], reply["obs"][reply["final"]["index"]]),
               "with autoreset false obs[i] must be the last observation (= final obs)")
        self.rpc.error("step", {"client": self.client, "session": info.id, "actions": actions}, "needs_reset",
                       "ended environments not reset (autoreset false)")
        self._reset(info, index=[0, 1])
        self.rpc.error("step", {"client": self.client, "session": info.id, "actions": actions}, "needs_reset",
                       "environment 2 ended and not reset")
        self._reset(info, index=[2])
        self._step(info, actions)
        return "final given, reset null, needs_reset until every ended environment is reset"

    def _run_actions(self, info: SessionInfo, actions: list[np.ndarray], seed: int | None = None) -> list[Any]:
        """Reset ``info`` (with ``seed``) then step it through ``actions``; return the replies."""
        replies: list[Any] = [self._reset(info, seed=seed)]
        for a in actions:
            replies.append(self._step(info, a))
        return replies

    @staticmethod
    def _same_replies(a: list[Any], b: list[Any]) -> str | None:
        """Compare two reply sequences; return the first difference or None."""
        for t, (ra, rb) in enumerate(zip(a, b)):
            for key in ("obs", "reward", "terminated", "truncated"):
                if key in ra and not np.array_equal(ra[key], rb[key]):
                    return f"reply {t}: {key} differs ({np.asarray(ra[key]).tolist()} vs {np.asarray(rb[key]).tolist()})"
            sa, sb = ra.get("info", {}).get("scenario"), rb.get("info", {}).get("scenario")
            if sa is not None and [Scenario.from_map(s) for s in sa] != [Scenario.from_map(s) for s in sb]:
                return f"reply {t}: the reset scenarios differ"
        return None

    def check_seeding(self) -> str:
        """Two sessions with the same seed and the same actions give identical obs and rewards;
        so does ``reset(seed=...)`` on two sessions created without a seed."""
        self._require("seeding")
        n = 4
        rng = np.random.default_rng(4)
        actions = [self._random_actions(rng, n) for _ in range(60)]
        settings = self._base_settings(num_envs=n, obstacles=12, max_steps=15, seed=12345)
        first = self._run_actions(self._create(**settings), actions)
        second = self._run_actions(self._create(**settings), actions)
        difference = self._same_replies(first, second)
        expect(difference is None, f"same seed 12345, same actions: {difference}")
        settings = self._base_settings(num_envs=n, obstacles=12, max_steps=15)
        third = self._run_actions(self._create(**settings), actions, seed=777)
        fourth = self._run_actions(self._create(**settings), actions, seed=777)
        difference = self._same_replies(third, fourth)
        expect(difference is None, f"reset(seed=777), same actions: {difference}")
        ended = sum(r["final"] is not None for r in first[1:])
        return f"create seed and reset seed: 60 identical steps each ({ended} with ended episodes)"

    def check_rejected_step_changes_nothing(self) -> str:
        """A rejected step (wrong count, invalid action) changes nothing: a twin session with the
        same seed that never received it stays identical."""
        self._require("seeding")
        n = 3
        settings = self._base_settings(num_envs=n, obstacles=10, max_steps=12, seed=99)
        twin_a, twin_b = self._create(**settings), self._create(**settings)
        rng = np.random.default_rng(5)
        actions = [self._random_actions(rng, n) for _ in range(30)]
        replies_a, replies_b = [self._reset(twin_a)], [self._reset(twin_b)]
        for t, a in enumerate(actions):
            if t % 5 == 2:
                self.rpc.error("step", {"client": self.client, "session": twin_a.id, "actions": np.zeros(n + 1, np.int64)},
                               "wrong_action_count", f"{n + 1} actions")
                self.rpc.error("step", {"client": self.client, "session": twin_a.id, "actions": np.array([0, 9, 0])},
                               "invalid_action", "action 9")
            replies_a.append(self._step(twin_a, a))
            replies_b.append(self._step(twin_b, a))
        difference = self._same_replies(replies_a, replies_b)
        expect(difference is None, f"after rejected steps the session diverged from its twin: {difference}")
        return "12 rejected steps left the session identical to its twin over 30 steps"

    def check_scenarios(self) -> str:
        """A session from explicit scenarios reports scenario i for environment i at the first reset,
        starts at its start, then hands out the next scenarios of the list, wrapping around."""
        self._require("scenarios")
        width, height = 6, 5
        maps = [
            {"width": width, "height": height, "start": [0, 0], "obstacles": [[2, 2], [3, 2]]},
            {"width": width, "height": height, "start": [5, 4], "obstacles": [[0, 4], [1, 3], [4, 0]]},
            {"width": width, "height": height, "start": [2, 1], "obstacles": []},
        ]
        scenarios = [Scenario.from_map(m) for m in maps]
        info = self._create(**self._base_settings(num_envs=2, width=width, height=height, scenarios=maps))
        expect(info.settings.get("scenarios") is not None, "create reply settings scenarios is null")
        reply = self._reset(info)
        for i in range(2):
            got = Scenario.from_map(reply["info"]["scenario"][i])
            expect(got == scenarios[i], f"env {i} first reset reports {got.to_map()}, expected scenario {i} {maps[i]}")
            self._compare_env(ReferenceEnv(scenarios[i], 500), reply["obs"][i], reply["info"], i, f"env {i} at its scenario")
        handed = []
        for expected_index in (2, 0, 1):
            again = self._reset(info, index=[0])
            got = Scenario.from_map(again["info"]["scenario"][0])
            expect(got == scenarios[expected_index],
                   f"after scenarios {handed or [0, 1]}, the next reset got {got.to_map()}, expected scenario {expected_index} (the next one, wrapping around)")
            handed.append(expected_index)
        for bad, what in (
            ({"width": width, "height": height, "start": [2, 2], "obstacles": [[2, 2]]}, "start on an obstacle"),
            ({"width": width, "height": height, "start": [0, 0], "obstacles": [[9, 1]]}, "an obstacle outside the grid"),
            ({"width": width, "height": height, "start": [0, 0], "obstacles": [[1, 1], [1, 1]]}, "a repeated obstacle"),
            ({"width": width, "height": height, "start": [6, 0], "obstacles": []}, "a start outside the grid"),
        ):
            self.rpc.error("create", {"client": self.client, "settings": self._base_settings(width=width, height=height, scenarios=[bad])},
                           "invalid_settings", f"a scenario with {what}")
        return "scenario i at env i's first reset; later resets take 2, 0, 1; malformed scenarios refused"

    def check_unknown_fields_ignored(self) -> str:
        """Unknown map keys are ignored (section 1): in hello, create, its settings, reset, step and close."""
        extra = {"x_future_field": [1, "two", {"three": 3.0}]}
        self.rpc.ok("hello", {**self._hello_request(self.client), **extra})
        reply = self.rpc.ok("create", {"client": self.client, "settings": self._base_settings(num_envs=2, **extra),
                                       **extra}, timeout=2 * self.timeout)
        session_id = field(reply, "session", "create reply")
        self._opened.append((self.client, session_id))
        request = {"client": self.client, "session": session_id, **extra}
        self.rpc.ok("reset", {**request, "seed": None, "index": None})
        self.rpc.ok("step", {**request, "actions": np.zeros(2, np.int64)})
        self.rpc.ok("status", extra)
        self.rpc.ok("close", request)
        return "an unknown field in every request (and in settings) was ignored"

    def check_status(self) -> str:
        """``status`` answers ``{}`` with simulator, protocol, sessions (ids shortened) and load."""
        info = self._create(**self._base_settings(num_envs=2))
        self._reset(info)
        self._step(info, np.zeros(2, np.int64))
        reply = self.rpc.ok("status", {})
        simulator = field(reply, "simulator", "status reply")
        expect(field(simulator, "id", "status simulator") == self.sim_id, "status simulator id differs from hello's")
        expect(isinstance(field(reply, "protocol", "status reply"), str), "status protocol must be a str")
        sessions = field(reply, "sessions", "status reply")
        expect(isinstance(sessions, list), "status sessions must be a list")
        ours = None
        for entry in sessions:
            for key, kind in (("session", str), ("client", str), ("num_envs", int), ("steps", int), ("created", (int, float))):
                expect(isinstance(field(entry, key, "status session"), kind), f"status session {key} has the wrong type")
            expect(len(entry["session"]) <= 8, f"status reveals a session id of {len(entry['session'])} characters (at most 8)")
            if entry["client"] == self.client and info.id.startswith(entry["session"]):
                ours = entry
        expect(ours is not None, f"status does not list our session {info.id[:8]}")
        expect(ours["num_envs"] == 2, f"status lists num_envs {ours['num_envs']} for a session of 2")
        expect(info.id not in repr(reply), "status reveals a full session id")
        load = field(reply, "load", "status reply")
        for key, kind in (("sessions", int), ("envs", int), ("steps_per_second", (int, float))):
            expect(isinstance(field(load, key, "status load"), kind), f"status load {key} has the wrong type")
        return f"{len(sessions)} sessions listed with shortened ids; load {load}"

    def check_stream(self) -> str:
        """With ``stream``, a subscriber on the session's stream key gets well-formed Frames;
        no frame is published under the session id or carries it (section 6)."""
        self._require("stream")
        n = 2
        info = self._create(**self._base_settings(num_envs=n))
        width, height = self._grid(info)
        ours = stream_key(self.sim_id, info.stream)
        frames: list[Any] = []
        leaks: list[str] = []
        lock = threading.Lock()

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            with lock:
                if key == ours:
                    frames.append(sample.payload.to_bytes())
                elif info.id in key:
                    leaks.append(key)

        # Every stream of the simulator, as anyone may watch them: the session id must not show.
        subscriber = self.zsession.declare_subscriber(stream_all(self.sim_id), on_sample)
        try:
            self._reset(info)
            deadline = time.monotonic() + self.timeout
            while not frames:  # the simulator may publish only once it sees a matching subscriber
                expect(time.monotonic() < deadline, f"no Frame on the stream within {self.timeout:.1f} s")
                self._step(info, np.zeros(n, np.int64))
                time.sleep(0.05)
            time.sleep(0.2)  # let frames of the warm-up steps arrive before forgetting them
            with lock:
                frames.clear()
            expected = [self._reset(info)] + [self._step(info, np.array([2, 0], np.int64)) for _ in range(3)]
            while len(frames) < len(expected):
                expect(time.monotonic() < deadline + self.timeout,
                       f"{len(frames)} Frames for {len(expected)} operations with a subscriber listening")
                time.sleep(0.02)
        finally:
            subscriber.undeclare()
        expect(not leaks, f"Frames published under the session id ({leaks[0] if leaks else ''}); use the stream id")
        decoded = []
        for raw in frames[:len(expected)]:
            try:
                decoded.append(decode(raw))
            except ProtocolError as exc:
                raise CheckFailed(f"a Frame cannot be decoded: {exc.message}") from None
        seqs = []
        for frame, (kind, reply) in zip(decoded, zip(["reset", "step", "step", "step"], expected)):
            expect(field(frame, "stream", "Frame") == info.stream, "Frame stream is not the stream id of the create reply")
            expect(not any(isinstance(value, str) and info.id in value for value in frame.values()),
                   "a Frame carries the session id (a secret that grants control of the session)")
            seqs.append(field(frame, "seq", "Frame"))
            expect(field(frame, "kind", "Frame") == kind, f"Frame kind {frame['kind']!r}, expected {kind!r}")
            index = field(frame, "index", "Frame")
            expect(isinstance(index, np.ndarray) and index.dtype.str == "<i4" and index.ndim == 1, "Frame index must be Array[k] <i4")
            k = len(index)
            for key, shape, dtype in (("position", [k, 2], "<i4"), ("covered", [k], "<i4"), ("coverable", [k], "<i4"),
                                      ("steps", [k], "<i4"), ("reward", [k], "<f4"), ("done", [k], "|b1"),
                                      ("grid", [k, height, width], "|u1")):
                expect_array(field(frame, key, "Frame"), f"Frame {key}", shape, dtype)
            step_number = len(seqs) - 1  # frames are [reset, step, step, step]
            expect(np.all(frame["steps"] == step_number), f"Frame steps {frame['steps'].tolist()}, expected {step_number}")
            expect(not np.any(frame["done"]), f"Frame done {frame['done'].tolist()} though no episode ended")
            if kind == "reset":
                expect(np.all(frame["reward"] == 0), f"reset Frame reward {frame['reward'].tolist()}, expected 0")
            else:
                expect(np.allclose(frame["reward"], reply["reward"][index]), "step Frame reward differs from the step reply's")
            expect(np.all(frame["grid"] <= 3), "Frame grid holds values above 3")
            expect_in_space(field(frame, "obs", "Frame"), info.observation_space, k, "Frame obs")
            positions = reply["info"]["position"][index]
            expect(np.array_equal(frame["position"], positions), f"Frame position {frame['position'].tolist()} differs from the {kind} reply's")
            for j, (x, y) in enumerate(frame["position"].tolist()):
                expect(frame["grid"][j, y, x] == 1, f"Frame grid [{y}][{x}] (the robot's cell) is not covered free (1)")
        expect(all(type(s) is int for s in seqs) and seqs == list(range(seqs[0], seqs[0] + len(seqs))),
               f"Frame seq must count up by one, got {seqs}")
        return f"{len(decoded)} Frames (seq {seqs}) well formed and matching the replies"

    def check_client_liveliness(self) -> str:
        """When a client's liveliness token disappears, the simulator closes its sessions (section 8)."""
        client = f"conformance-{secrets.token_hex(4)}"
        token = self.zsession.liveliness().declare_token(client_token(client))
        try:
            self.rpc.ok("hello", self._hello_request(client))
            info = self._create(client=client, **self._base_settings())
            self._reset(info)
        finally:
            token.undeclare()
        deadline = time.monotonic() + self.timeout
        request = {"client": client, "session": info.id, "seed": None, "index": None}
        while True:
            reply = self.rpc.call("reset", request)
            if not reply.ok:
                expect(reply.code in ("closed_session", "unknown_session"),
                       f"after the client's token vanished, reset got [{reply.code}], expected closed_session")
                return f"the session was closed after the client's token disappeared ([{reply.code}])"
            expect(time.monotonic() < deadline, f"the session still works {self.timeout:.1f} s after its client's token disappeared")
            time.sleep(0.1)

    # -- checks: errors (section 5) -------------------------------------------------------------

    def check_error_unknown_op(self) -> str:
        """A query on an operation that does not exist gets ``unknown_op``."""
        self.rpc.error("no_such_op", {"client": self.client}, "unknown_op", "an unknown operation")
        self.rpc.error("Step", {"client": self.client}, "unknown_op", "a miscased operation")
        return "no_such_op and Step refused with unknown_op"

    def check_error_bad_request_msgpack(self) -> str:
        """A payload that is not MessagePack gets ``bad_request``."""
        for payload, what in ((b"\xc1", "the never-used byte 0xc1"), (b"\x82\xa1a", "a truncated map"),
                              (b"", "an empty payload"), (encode({"a": 1}) + b"\x01", "trailing bytes")):
            for op in ("hello", "step"):
                self.rpc.error(op, payload, "bad_request", what, raw=True)
        return "malformed MessagePack refused with bad_request by hello and step"

    def check_error_bad_request_random_bytes(self) -> str:
        """Random bytes get ``bad_request`` from every operation."""
        rng = random.Random(20240601)
        count = 0
        for op in ("hello", "create", "reset", "step", "close"):
            for size in (1, 7, 64, 1000):
                payload = rng.randbytes(size)
                self.rpc.error(op, payload, "bad_request", f"{size} random bytes {payload[:8].hex()}...", raw=True)
                count += 1
        return f"{count} random payloads refused with bad_request"

    def check_error_bad_request_not_map(self) -> str:
        """A MessagePack value that is not a map gets ``bad_request``."""
        for value in ([1, 2, 3], "hello", 42, None, b"\x00\x01", 1.5, True):
            for op in ("hello", "create", "step"):
                self.rpc.error(op, encode(value), "bad_request", f"the non-map {value!r}", raw=True)
        return "lists, strings, numbers, null, bin and bool refused with bad_request"

    def check_error_bad_request_fields(self) -> str:
        """Missing fields, wrong types and malformed Arrays get ``bad_request``."""
        info = self._create(**self._base_settings(num_envs=2))
        self._reset(info)
        bad_array = {"dtype": "<i8", "shape": [2], "data": b"\x00" * 15}
        cases = [
            ("hello", {"client": self.client, "capabilities": []}, "no protocol"),
            ("hello", {"protocol": 1, "client": self.client, "capabilities": []}, "a non-str protocol"),
            ("create", {"client": self.client, "settings": [1, 2]}, "settings that are not a map"),
            ("step", {"client": self.client, "session": info.id}, "no actions"),
            ("step", {"client": self.client, "actions": np.zeros(2, np.int64)}, "no session"),
            ("step", {"session": info.id, "actions": np.zeros(2, np.int64)}, "no client"),
            ("step", {"client": self.client, "session": info.id, "actions": bad_array}, "an Array whose data is 15 bytes for [2] <i8"),
            ("step", {"client": self.client, "session": info.id, "actions": {"dtype": "<i9", "shape": [2], "data": b"\x00" * 16}},
             "an Array of dtype <i9"),
            ("reset", {"client": self.client, "session": 12345, "seed": None, "index": None}, "a non-str session"),
        ]
        for op, request, what in cases:
            self.rpc.error(op, request, "bad_request", what)
        return f"{len(cases)} malformed requests refused with bad_request"

    def check_error_too_large(self) -> str:
        """A payload longer than ``limits.max_request_bytes`` gets ``too_large``."""
        limit = self._limits["max_request_bytes"]
        if limit >= MAX_TOO_LARGE_PROBE:
            raise CheckSkipped(f"max_request_bytes is {limit}: too large to probe (limit {MAX_TOO_LARGE_PROBE})")
        # A valid hello made longer than the limit by an unknown field (which must be ignored).
        request = dict(self._hello_request(self.client), padding=b"")
        overhead = len(encode(request))  # includes the 2-byte header of the empty bin
        request["padding"] = b"\x00" * (limit + 1 - overhead)
        payload = encode(request)  # the padding's bin header is at least 2 bytes: > limit
        self.rpc.error("hello", payload, "too_large", f"a {len(payload)}-byte hello (limit {limit})", raw=True)
        return f"a valid hello of {len(payload)} bytes (limit {limit}) refused with too_large"

    def check_error_no_handshake(self) -> str:
        """``create`` from a client that never sent ``hello`` gets ``no_handshake``."""
        stranger = f"conformance-{secrets.token_hex(4)}"
        token = self.zsession.liveliness().declare_token(client_token(stranger))
        try:
            self.rpc.error("create", {"client": stranger, "settings": {}}, "no_handshake", "a client that never sent hello")
            self.rpc.error("hello", self._hello_request(stranger, f"{parse_version(PROTOCOL_VERSION)[0] + 1}.0.0"),
                           "version_mismatch", "a wrong MAJOR")
            self.rpc.error("create", {"client": stranger, "settings": {}}, "no_handshake",
                           "a client whose only hello was refused")
        finally:
            token.undeclare()
        return "create without a completed hello refused with no_handshake"

    def check_error_invalid_settings(self) -> str:
        """Out-of-range settings and unknown presets get ``invalid_settings``."""
        max_envs = self._limits["max_envs_per_session"]
        cases = [
            {"width": 1}, {"width": 65}, {"height": 0}, {"height": 65},
            {"obstacles": -1}, {"width": 4, "height": 4, "obstacles": 15},
            {"num_envs": 0}, {"num_envs": max_envs + 1}, {"seed": -1}, {"seed": 2**63},
            {"observation": "no-such-preset"}, {"reward": "no-such-preset"},
            {"initial_coverage": "everywhere"},
        ]
        for settings in cases:
            self.rpc.error("create", {"client": self.client, "settings": settings}, "invalid_settings", f"settings {settings}")
        return f"{len(cases)} invalid settings refused with invalid_settings"

    def check_error_unknown_session(self) -> str:
        """A session id that was never created gets ``unknown_session``."""
        fake = secrets.token_hex(16)
        for op, extra in (("reset", {"seed": None, "index": None}), ("step", {"actions": np.zeros(1, np.int64)}), ("close", {})):
            self.rpc.error(op, {"client": self.client, "session": fake, **extra}, "unknown_session", "a session id never created")
        return "reset, step and close on an unknown session refused with unknown_session"

    def check_error_other_client_session(self) -> str:
        """Requests naming another client's session get ``unknown_session``; the session survives."""
        info = self._create(**self._base_settings(num_envs=2))
        self._reset(info)
        other = self._new_client()
        for op, extra in (("reset", {"seed": None, "index": None}), ("step", {"actions": np.zeros(2, np.int64)}), ("close", {})):
            self.rpc.error(op, {"client": other, "session": info.id, **extra}, "unknown_session", "another client's session")
        self._step(info, np.zeros(2, np.int64))
        return "another client's reset, step and close refused with unknown_session; the owner still steps"

    def check_error_closed_session(self) -> str:
        """``close`` replies ``{"closed": id}``; later requests naming it get ``closed_session``."""
        info = self._create(**self._base_settings())
        self._reset(info)
        reply = self.rpc.ok("close", {"client": self.client, "session": info.id})
        expect(field(reply, "closed", "close reply") == info.id, f"close reply closed is {reply['closed']!r}, not the session id")
        for op, extra in (("reset", {"seed": None, "index": None}), ("step", {"actions": np.zeros(1, np.int64)}), ("close", {})):
            self.rpc.error(op, {"client": self.client, "session": info.id, **extra}, "closed_session", "a closed session")
        return "reset, step and close after close refused with closed_session"

    def check_error_wrong_action_count(self) -> str:
        """``len(actions) != num_envs`` gets ``wrong_action_count``."""
        info = self._create(**self._base_settings(num_envs=3))
        self._reset(info)
        for count in (0, 2, 4):
            self.rpc.error("step", {"client": self.client, "session": info.id, "actions": np.zeros(count, np.int64)},
                           "wrong_action_count", f"{count} actions for 3 environments")
        self._step(info, np.zeros(3, np.int64))
        return "0, 2 and 4 actions for 3 environments refused with wrong_action_count"

    def check_error_invalid_action(self) -> str:
        """An action outside ``Discrete(4)`` gets ``invalid_action``."""
        info = self._create(**self._base_settings(num_envs=3))
        self._reset(info)
        for actions in (np.array([0, 4, 0]), np.array([-1, 0, 0]), np.array([0, 0, 2**40])):
            self.rpc.error("step", {"client": self.client, "session": info.id, "actions": actions},
                           "invalid_action", f"actions {actions.tolist()}")
        self._step(info, np.zeros(3, np.int64))
        return "actions 4, -1 and 2**40 refused with invalid_action"

    def check_error_limit_reached(self) -> str:
        """``create`` beyond ``limits.max_sessions`` gets ``limit_reached`` (run only when the limit
        is small enough to fill: at most MAX_SESSIONS_TO_FILL free sessions)."""
        status = self.rpc.ok("status", {})
        held = field(field(status, "load", "status reply"), "sessions", "status load")
        room = self._limits["max_sessions"] - held
        if room > MAX_SESSIONS_TO_FILL:
            raise CheckSkipped(f"{room} sessions free (max_sessions {self._limits['max_sessions']}): too many "
                               f"to fill (at most {MAX_SESSIONS_TO_FILL}); start the simulator with a lower limit")
        request = {"client": self.client, "settings": self._base_settings()}
        for _ in range(room + 1):  # one more than fits (another client may take some meanwhile)
            reply = self.rpc.call("create", request, timeout=2 * self.timeout)
            if not reply.ok:
                break
            self._opened.append((self.client, reply.value["session"]))
        expect(not reply.ok, f"{room + 1} creates with {room} sessions free all succeeded; expected limit_reached")
        expect(reply.code == "limit_reached",
               f"create at the session limit: got [{reply.code}] {reply.value['message']!r}, expected limit_reached")
        filled = len(self._opened)
        self._close_sessions()
        self._create(**self._base_settings())  # closing freed the room again
        return (f"the create after {filled} more sessions (max_sessions {self._limits['max_sessions']}) "
                "refused with limit_reached; closing one made room again")

    def check_alive_after_errors(self) -> str:
        """After the error storm the simulator still answers ``hello`` and its token is alive."""
        reply = self.rpc.ok("hello", self._hello_request(self.client))
        field(reply, "protocol", "hello reply")
        tokens = [str(r.ok.key_expr) for r in self.zsession.liveliness().get(SIM_TOKEN_ALL, timeout=self.timeout) if r.ok]
        expect(f"covrl/alive/sim/{self.sim_id}" in tokens, "the simulator's liveliness token disappeared")
        return "hello still answered and the liveliness token is still there"


# ---------------------------------------------------------------------------------------------
# Entry points
# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _zenoh_for(target: zenoh.Session | str | Sequence[str] | None, config_file: str | None) -> Iterator[zenoh.Session]:
    """Yield ``target`` if it is a Zenoh session, else a session connected to it (closed afterwards)."""
    if isinstance(target, zenoh.Session):
        yield target
        return
    from protocol.transport import open_zenoh

    zsession = open_zenoh(connect=target, config_file=config_file)
    try:
        yield zsession
    finally:
        zsession.close()


def run_conformance(
    zsession_or_endpoint: zenoh.Session | str | Sequence[str] | None,
    sim_id: str | None = None,
    timeout: float = 5.0,
    config_file: str | None = None,
) -> list[CheckResult]:
    """Run the conformance suite against one simulator.

    :param zsession_or_endpoint: an open Zenoh session, or endpoint(s) to connect to
        (e.g. ``"tcp/127.0.0.1:7447"``); None uses Zenoh's defaults (multicast scouting)
    :param sim_id: the simulator to test; None: the first simulator discovered
    :param timeout: seconds to wait for discovery and for each reply
    :param config_file: a Zenoh JSON5 configuration file (only when endpoints are given)
    :return: one :class:`CheckResult` per check, in order
    :raises ValueError: on a malformed endpoint or an unusable Zenoh configuration
    """
    if sim_id is not None:
        validate_id(sim_id, "simulator id")
    with _zenoh_for(zsession_or_endpoint, config_file) as zsession:
        return ConformanceSuite(zsession, sim_id, timeout).run()


def format_results(results: list[CheckResult]) -> str:
    """Render results as ``STATUS name: reason`` lines and a summary line.

    :param results: what :func:`run_conformance` returned
    :return: the text to print
    """
    lines = [f"{r.status} {r.name}: {r.reason}" for r in results]
    failed = sum(r.status == "FAIL" for r in results)
    skipped = sum(r.skipped for r in results)
    passed = len(results) - failed - skipped
    lines.append(f"{passed} passed, {failed} failed, {skipped} skipped")
    return "\n".join(lines)


def all_passed(results: list[CheckResult]) -> bool:
    """Whether no check failed (skipped checks do not fail the suite)."""
    return all(r.passed for r in results)
