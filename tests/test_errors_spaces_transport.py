"""protocol.errors, protocol.spaces and protocol.transport's configuration (no network)."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from covrl.protocol.codec import decode, encode
from covrl.protocol.errors import (
    CLIENT_ERROR_CODES,
    ERROR_CODES,
    ProtocolError,
    RequestTimeout,
    SimulatorLost,
    SimulatorUnreachable,
)
from covrl.protocol.spaces import box, discrete, validate_space
from covrl.protocol.transport import make_config, open_zenoh, validate_endpoint

# -- errors ----------------------------------------------------------------------------------

def test_error_codes_are_those_of_section_5():
    assert ERROR_CODES == (
        "bad_request", "too_large", "unknown_op", "version_mismatch", "no_handshake",
        "invalid_settings", "limit_reached", "unknown_session", "closed_session", "needs_reset",
        "wrong_action_count", "invalid_action", "internal",
    )
    assert CLIENT_ERROR_CODES == ("unreachable", "lost", "timeout")
    assert not set(ERROR_CODES) & set(CLIENT_ERROR_CODES)


@pytest.mark.parametrize(
    "cls, code", [(SimulatorUnreachable, "unreachable"), (SimulatorLost, "lost"), (RequestTimeout, "timeout")]
)
def test_client_side_errors(cls, code):
    error = cls("what to do")
    assert isinstance(error, ProtocolError)
    assert (error.code, error.message) == (code, "what to do")
    assert "what to do" in str(error)
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is cls and (again.code, again.message) == (code, "what to do")


def test_error_map_round_trip():
    error = ProtocolError("needs_reset", "reset first")
    assert error.to_dict() == {"code": "needs_reset", "message": "reset first"}
    back = ProtocolError.from_dict(decode(encode(error.to_dict())))
    assert type(back) is ProtocolError and (back.code, back.message) == ("needs_reset", "reset first")
    assert isinstance(ProtocolError.from_dict({"code": "lost", "message": "m"}), SimulatorLost)
    # Unknown keys are ignored; unknown codes are kept (clients switch on code).
    assert ProtocolError.from_dict({"code": "new_code", "message": "m", "x": 1}).code == "new_code"


@pytest.mark.parametrize("payload", [None, "Timeout", {"code": "x"}, {"code": 1, "message": "m"}, [1]])
def test_malformed_error_maps_become_internal(payload):
    error = ProtocolError.from_dict(payload)
    assert error.code == "internal"
    assert "not an Error map" in error.message


def test_pickled_protocol_error_keeps_code():
    again = pickle.loads(pickle.dumps(ProtocolError("invalid_action", "action 7 is outside Discrete(4)")))
    assert (again.code, again.message) == ("invalid_action", "action 7 is outside Discrete(4)")


# -- spaces ----------------------------------------------------------------------------------

def test_box_space_round_trips_and_validates():
    space = box(0.0, 1.0, shape=(11,))
    assert space["type"] == "box" and space["shape"] == [11] and space["dtype"] == "<f4"
    assert space["low"].shape == (11,) and space["high"].dtype == np.float32
    back = validate_space(decode(encode(space)))
    np.testing.assert_array_equal(back["high"], np.ones(11, np.float32))


def test_box_from_arrays_and_integer_dtype():
    space = box(np.zeros((2, 3)), np.full((2, 3), 3), dtype=np.uint8)
    assert space["shape"] == [2, 3] and space["dtype"] == "|u1"
    assert validate_space(decode(encode(space)))["low"].dtype == np.uint8


@pytest.mark.parametrize(
    "args, kwargs", [((1.0, 0.0), {"shape": (2,)}), ((0, 1), {"dtype": np.float16}), ((np.zeros(2), np.ones(3)), {})]
)
def test_box_rejects_bad_arguments(args, kwargs):
    with pytest.raises(ValueError):
        box(*args, **kwargs)


def test_discrete_space():
    assert discrete(4) == {"type": "discrete", "n": 4, "start": 0}
    assert validate_space(decode(encode(discrete(4)))) == {"type": "discrete", "n": 4, "start": 0}
    for bad in (0, -1, 2.0, True, "4"):
        with pytest.raises(ValueError):
            discrete(bad)


@pytest.mark.parametrize(
    "space",
    [
        None,
        [],
        {"type": "tuple"},
        {"type": "discrete", "n": 0, "start": 0},
        {"type": "discrete", "n": 4, "start": 1},
        {"type": "discrete", "n": "4", "start": 0},
        {"type": "box", "shape": [2], "dtype": "<f2", "low": np.zeros(2), "high": np.ones(2)},
        {"type": "box", "shape": [2], "dtype": "<f4", "low": np.zeros(3, np.float32), "high": np.ones(2, np.float32)},
        {"type": "box", "shape": [2], "dtype": "<f4", "low": [0, 0], "high": np.ones(2, np.float32)},
        {"type": "box", "shape": "2", "dtype": "<f4", "low": np.zeros(2, np.float32), "high": np.ones(2, np.float32)},
        {"type": "box", "shape": [2], "dtype": "<f4", "low": np.ones(2, np.float32), "high": np.zeros(2, np.float32)},
    ],
)
def test_validate_space_rejects_malformed_spaces(space):
    with pytest.raises(ProtocolError) as info:
        validate_space(space)
    assert info.value.code == "bad_request"


# -- transport configuration -----------------------------------------------------------------

@pytest.mark.parametrize(
    "endpoint", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1", "udp/10.0.0.1:7447#iface=eth0",
                 "unixsock-stream/some/socket"]
)
def test_valid_endpoints(endpoint):
    assert validate_endpoint(endpoint) == endpoint


@pytest.mark.parametrize(
    "endpoint", ["127.0.0.1:7447", "tcp127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "tcp/:7447",
                 "tcp/127.0.0.1:0", "", "tcp/"]
)
def test_malformed_endpoints_name_the_endpoint(endpoint):
    with pytest.raises(ValueError) as info:
        make_config(connect=[endpoint])
    assert repr(endpoint) in str(info.value)
    assert "tcp/127.0.0.1:7447" in str(info.value)  # shows the expected form


def test_listen_port_zero_is_allowed():
    assert validate_endpoint("tcp/127.0.0.1:0", listen=True) == "tcp/127.0.0.1:0"


def test_explicit_endpoints_disable_multicast_and_replace_defaults():
    config = make_config(connect="tcp/127.0.0.1:7000", listen=["tcp/127.0.0.1:0"])
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_no_endpoints_keeps_zenoh_scouting():
    config = make_config()
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is not False


def test_config_file_endpoints_are_kept_and_flags_added(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text(
        '{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:7001"] },'
        ' listen: { endpoints: { peer: ["tcp/127.0.0.1:0"] } } }'
    )
    config = make_config(connect=["tcp/127.0.0.1:7002"], listen=["tcp/127.0.0.1:7003"], config_file=str(path))
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0", "tcp/127.0.0.1:7003"]


def test_config_file_mode_is_respected(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "client" }')
    assert json.loads(make_config(config_file=str(path)).get_json("mode")) == "client"


def test_unreadable_config_file_is_value_error(tmp_path):
    with pytest.raises(ValueError, match="cannot load Zenoh config file"):
        make_config(config_file=str(tmp_path / "missing.json5"))


def test_a_refused_client_mode_connection_mentions_credentials_and_tls(tmp_path):
    """A router that refuses a client (bad credentials, untrusted TLS) looks like one that is not
    there: "Unable to connect". The message says what to check, and no listen port is involved."""
    from conftest import free_port

    path = tmp_path / "client.json5"
    path.write_text('{ mode: "client", connect: { timeout_ms: 500 }, scouting: { multicast: { enabled: false } } }')
    with pytest.raises(ValueError) as info:
        open_zenoh(connect=[f"tcp/127.0.0.1:{free_port()}"], config_file=str(path))
    message = str(info.value)
    assert "Unable to connect" in message and str(path) in message
    assert "credentials" in message and "TLS" in message
    assert "listen port" not in message


def test_open_hints_follow_the_configuration():
    from covrl.protocol.transport import _open_hints

    assert "a listen port may already be in use" in _open_hints(make_config(listen=["tcp/127.0.0.1:7000"]))
    assert "credentials" not in _open_hints(make_config(listen=["tcp/127.0.0.1:7000"]))
    assert "credentials" in _open_hints(make_config(connect=["tcp/127.0.0.1:7000"]))
    assert "listen port" not in _open_hints(make_config())  # the default listener is on port 0
