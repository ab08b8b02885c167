"""Fuzzing a real simulator through real Zenoh: whatever arrives, it answers and keeps serving.

A bounded Hypothesis loop sends queries to ``covrl/sim/{sim}/rpc/{op}`` for every operation,
unknown operations and wildcard ones, with payloads that are random bytes, random MessagePack
values, valid requests with mutated fields (aimed at a real session), malformed Arrays and
payloads over ``--max-request-bytes``. Every query must get exactly one reply: an ok reply, or
an err reply carrying an Error of PROTOCOL.md section 5 (never ``internal``, which would be a
simulator bug). Random publications and liveliness tokens on the simulator's key space follow.
Afterwards the process is alive and a fresh client trains on it.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from conftest import free_port, unique_id, wait_for_simulator
from deploy_helpers import module_processes, start_sim  # noqa: F401  (fixture)
from covrl.protocol.client import SimClient
from covrl.protocol.codec import ALLOWED_DTYPES, decode, encode
from covrl.protocol.errors import ERROR_CODES
from covrl.protocol.keys import client_token, rpc_queryable, stream_key
from covrl.protocol.transport import open_zenoh
from covrl.protocol.version import PROTOCOL_VERSION

MAX_REQUEST_BYTES = 4096
MAX_ENVS = 4
OPERATIONS = ("hello", "create", "reset", "step", "close", "status")
QUERY_TIMEOUT = 10.0
EXAMPLES = 200

FUZZ_SETTINGS = settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    derandomize=True,  # the same examples on every run: a failure in CI reproduces locally
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large],
)


def any_rpc_key(sim_id: str, op: str) -> str:
    """``covrl/sim/{sim}/rpc/{op}`` for any key chunk ``op``, wildcards included
    (``protocol.keys.rpc_key`` accepts only valid operation names)."""
    return rpc_queryable(sim_id)[: -len("*")] + op


class Target:
    """The fuzzed simulator and what the requests aim at.

    :ivar zsession: a raw Zenoh session connected to the simulator
    :ivar client: the fuzzing client's id (it completed hello, so ``create`` gets far)
    :ivar session: a real, reset session of that client with 2 environments
    :ivar victim: another real session of that client, the target of ``close`` requests
    """

    def __init__(self, endpoint: str, sim_id: str) -> None:
        self.endpoint, self.sim_id = endpoint, sim_id
        self.client = unique_id("fuzzer")
        self.zsession = open_zenoh(connect=[endpoint])
        self.token = self.zsession.liveliness().declare_token(client_token(self.client))
        wait_for_simulator(self.zsession, sim_id)
        assert self.ask("hello", encode({"protocol": PROTOCOL_VERSION, "client": self.client, "capabilities": []}))[0]
        self.session = self._create()
        self.victim = self._create()
        assert self.ask("reset", encode({"client": self.client, "session": self.session, "seed": 0, "index": None}))[0]

    def _create(self) -> str:
        ok, reply = self.ask("create", encode({"client": self.client, "settings": {"num_envs": 2}}))
        assert ok, reply
        return reply["session"]

    def ask(self, op: str, payload: bytes) -> tuple[bool, object]:
        """Send one query; assert exactly one reply; return ``(ok, decoded value)``."""
        replies = list(self.zsession.get(any_rpc_key(self.sim_id, op), payload=payload, timeout=QUERY_TIMEOUT))
        assert len(replies) == 1, f"{op}: {len(replies)} replies to {payload[:60]!r}"
        reply = replies[0]
        if reply.ok is not None:
            return True, decode(reply.ok.payload.to_bytes())
        return False, decode(reply.err.payload.to_bytes())

    def close(self) -> None:
        self.zsession.close()


@pytest.fixture(scope="module")
def target(module_processes) -> Target:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim_id = unique_id("fuzz-sim")
    process = start_sim(
        module_processes, sim_id, "--listen", endpoint, "--max-request-bytes", str(MAX_REQUEST_BYTES),
        "--max-envs", str(MAX_ENVS), "--max-sessions", "16",
    )
    fuzz_target = Target(endpoint, sim_id)
    fuzz_target.process = process
    yield fuzz_target
    fuzz_target.close()


# ---------------------------------------------------------------------- strategies

# Key chunks that the queryable covrl/sim/{sim}/rpc/* matches: a chunk starting with "@" is
# verbatim in Zenoh (no wildcard matches it), so no queryable would even receive the query.
KEY_CHUNK = st.text(alphabet="abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.~+=@%", min_size=1, max_size=24).filter(
    lambda chunk: not chunk.startswith("@")
)
# Half real operations, half unknown or wildcard ones.
OPS = st.one_of(st.sampled_from(OPERATIONS), st.sampled_from(OPERATIONS), KEY_CHUNK, st.sampled_from(["*", "**", "hello$*", "st$*"]))

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=24), st.binary(max_size=48),
)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4), max_leaves=12)

# Maps shaped like Arrays, mostly wrong: unknown dtypes, negative or huge shapes, short data.
fake_arrays = st.fixed_dictionaries({
    "dtype": st.one_of(st.sampled_from(ALLOWED_DTYPES), st.sampled_from([">i4", "<f2", "|O", "<U4", "", "<c16"]), values),
    "shape": st.one_of(st.lists(st.integers(min_value=-3, max_value=2**40), max_size=4), values),
    "data": st.one_of(st.binary(max_size=64), values),
})
real_arrays = hnp.arrays(
    dtype=st.sampled_from([np.int8, np.int64, np.uint64, np.uint8, np.float32, np.float64, np.bool_]),
    shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
)
field_values = st.one_of(values, fake_arrays, real_arrays)

SETTING_KEYS = ("width", "height", "obstacles", "scenarios", "num_envs", "seed", "max_steps", "observation",
                "reward", "autoreset", "completable", "initial_coverage")
plausible_settings = st.dictionaries(
    st.sampled_from(SETTING_KEYS),
    st.one_of(st.integers(min_value=-5, max_value=70), st.sampled_from(["paper", "window", "start", "nope"]), st.booleans(), values),
    max_size=6,
)


def templates(target: Target) -> dict[str, dict]:
    """A valid request of each operation, aimed at the target's real sessions."""
    mine = {"client": target.client, "session": target.session}
    return {
        "hello": {"protocol": PROTOCOL_VERSION, "client": target.client, "capabilities": ["stream"]},
        "create": {"client": target.client, "settings": {"num_envs": 1}},
        "reset": {**mine, "seed": None, "index": None},
        "step": {**mine, "actions": np.zeros(2, dtype=np.int64)},
        "close": {"client": target.client, "session": target.victim},
        "status": {},
    }


@st.composite
def mutated_request(draw, target: Target) -> tuple[str, bytes]:
    """A valid request of a random operation with some fields replaced, dropped or added."""
    op = draw(st.sampled_from(OPERATIONS))
    request = dict(templates(target)[op])
    for key in list(request):
        choice = draw(st.integers(min_value=0, max_value=5))
        if choice == 0:
            del request[key]
        elif choice == 1:
            request[key] = draw(field_values)
    if op == "create" and draw(st.booleans()):
        request["settings"] = draw(plausible_settings)
    request.update(draw(st.dictionaries(st.text(max_size=10), values, max_size=2)))
    try:
        return op, encode(request)
    except Exception:  # something msgpack cannot carry (e.g. a dict key that is not a str): send junk
        return op, b"\xc1" + repr(request).encode()[:200]


@st.composite
def oversized(draw, target: Target) -> tuple[str, bytes]:
    """A payload just over the simulator's limit: valid MessagePack padded, or plain bytes."""
    op = draw(OPS)
    extra = draw(st.integers(min_value=1, max_value=2 * MAX_REQUEST_BYTES))
    if draw(st.booleans()):
        return op, encode({**templates(target)["step"], "pad": b"\x00" * (MAX_REQUEST_BYTES + extra)})
    return op, bytes([draw(st.integers(0, 255))]) * (MAX_REQUEST_BYTES + extra)


def fuzz_queries(target: Target) -> st.SearchStrategy[tuple[str, bytes]]:
    """(op, payload) pairs of every kind."""
    return st.one_of(
        st.tuples(OPS, st.binary(max_size=300)),
        st.tuples(OPS, values.map(lambda value: encode(value) if _packable(value) else b"\x92\xc1")),
        mutated_request(target),
        oversized(target),
    )


def _packable(value: object) -> bool:
    try:
        encode(value)
    except Exception:
        return False
    return True


# ---------------------------------------------------------------------- tests


def check_reply(ok: bool, value: object, op: str, payload: bytes) -> None:
    """An ok reply is a map; an err reply is an Error with a known code, never ``internal``."""
    assert isinstance(value, dict), f"{op}: reply is not a map: {value!r:.200}"
    if not ok:
        assert value.get("code") in ERROR_CODES, f"{op}: unknown error {value!r:.300}"
        assert isinstance(value.get("message"), str) and value["message"], value
        assert value["code"] != "internal", f"{op}: simulator bug on {payload[:120]!r}: {value['message']}"
        if len(payload) > MAX_REQUEST_BYTES and op in OPERATIONS:
            assert value["code"] == "too_large", value


def test_fuzzed_queries_get_one_reply_each(target: Target):
    @FUZZ_SETTINGS
    @given(query=fuzz_queries(target))
    def run(query: tuple[str, bytes]) -> None:
        op, payload = query
        ok, value = target.ask(op, payload)
        check_reply(ok, value, op, payload)

    run()
    assert target.process.process.poll() is None, target.process.output()


@FUZZ_SETTINGS
@given(chunk=KEY_CHUNK, data=st.binary(max_size=200))
def test_fuzzed_publications_and_tokens_are_ignored(target: Target, chunk: str, data: bytes):
    """Puts on the simulator's keys and odd client tokens change nothing and crash nothing."""
    target.zsession.put(any_rpc_key(target.sim_id, chunk), data)
    target.zsession.put(f"{stream_key(target.sim_id, target.session)}/{chunk}", data)
    target.zsession.put(stream_key(target.sim_id, target.session), data)
    token = target.zsession.liveliness().declare_token(f"covrl/alive/client/{chunk}/{chunk}")
    token.undeclare()
    ok, value = target.ask("status", b"\x80")
    assert ok, value


def test_simulator_still_serves_after_the_fuzzing(target: Target):
    assert target.process.process.poll() is None, target.process.output()
    with SimClient(target.endpoint, sim_id=target.sim_id) as client:
        session = client.create(num_envs=MAX_ENVS, obstacles=3, seed=5)
        session.reset(seed=5)
        for _ in range(5):
            session.step(np.zeros(MAX_ENVS, dtype=np.int64))
        assert client.status()["load"]["sessions"] >= 1
    assert "Traceback" not in target.process.log(), target.process.log()[-4000:]


# ---------------------------------------------------------------------- what fuzzing found
#
# Requests that random fuzzing once turned into ``internal`` errors (simulator bugs, now fixed).
# Each must get a client error naming the offending field.


@pytest.fixture
def fuzz_client(sim_server: tuple[str, str]):
    """A raw client (hello done) of a fresh default simulator, with one reset session."""
    from conftest import RawClient

    endpoint, sim_id = sim_server
    with RawClient(endpoint, sim_id) as client:
        client.session = client.create(num_envs=2)["session"]
        assert client.request("reset", {"client": client.client_id, "session": client.session, "seed": 0, "index": None}).ok
        yield client


@pytest.mark.parametrize(
    "settings",
    [{"reward": [1]}, {"observation": {}}, {"initial_coverage": [0, 1]}],
    ids=["reward-list", "observation-map", "initial_coverage-list"],
)
def test_a_preset_that_is_not_a_string_is_invalid_settings(fuzz_client, settings: dict):
    reply = fuzz_client.request("create", {"client": fuzz_client.client_id, "settings": settings})
    assert reply.code == "invalid_settings", reply.value
    assert next(iter(settings)) in reply.value["message"], reply.value


@pytest.mark.parametrize("ragged", [[[0], 1], [0, [0, [0]]]], ids=["list-first", "list-nested"])
@pytest.mark.parametrize("op, field, code", [("step", "actions", "invalid_action"), ("reset", "index", "bad_request")])
def test_a_ragged_list_is_a_client_error(fuzz_client, op: str, field: str, code: str, ragged: list):
    request = {"client": fuzz_client.client_id, "session": fuzz_client.session, "seed": None, "index": None, "actions": [0, 0]}
    request[field] = ragged
    reply = fuzz_client.request(op, request)
    assert not reply.ok and reply.code == code, reply.value
    assert f"'{field}'" in reply.value["message"], reply.value
    # The session is untouched and still usable.
    assert fuzz_client.request("step", {**request, "actions": [0, 0]}).ok
