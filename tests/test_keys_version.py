"""protocol.keys and protocol.version: key expressions, ids, version compatibility."""

from __future__ import annotations

import pytest
import zenoh

from covrl.protocol import keys
from covrl.protocol.errors import ProtocolError
from covrl.protocol.version import CAPABILITIES, PROTOCOL_VERSION, check_compatible, parse_version

# -- ids -------------------------------------------------------------------------------------

@pytest.mark.parametrize("value", ["a", "sim-0a1b2c3d", "A_b.c-9", "x" * 64, "..", "-"])
def test_valid_ids(value):
    assert keys.validate_id(value) == value


@pytest.mark.parametrize(
    "value", ["", "x" * 65, "a/b", "a*", "**", "a b", "é", "a$b", "a?b", "a#b", None, 5, b"ab"]
)
def test_invalid_ids_raise_value_error_naming_them(value):
    with pytest.raises(ValueError, match="invalid simulator id"):
        keys.validate_id(value, "simulator id")


# -- key expressions -------------------------------------------------------------------------

def test_key_expressions_are_those_of_the_spec():
    assert keys.rpc_key("s1", "step") == "covrl/sim/s1/rpc/step"
    assert keys.rpc_queryable("s1") == "covrl/sim/s1/rpc/*"
    assert keys.stream_key("s1", "abc") == "covrl/sim/s1/stream/abc"
    assert keys.stream_all("s1") == "covrl/sim/s1/stream/*"
    assert keys.sim_token("s1") == "covrl/alive/sim/s1"
    assert keys.client_token("c1") == "covrl/alive/client/c1"
    assert keys.SIM_TOKEN_ALL == "covrl/alive/sim/*"
    assert keys.CLIENT_TOKEN_ALL == "covrl/alive/client/*"


def test_key_builders_validate_ids():
    for build in (
        lambda: keys.rpc_key("bad/sim", "step"),
        lambda: keys.rpc_key("s", "*"),
        lambda: keys.rpc_queryable("**"),
        lambda: keys.stream_key("s", "a/b"),
        lambda: keys.stream_all(""),
        lambda: keys.sim_token("a b"),
        lambda: keys.client_token("x" * 65),
    ):
        with pytest.raises(ValueError):
            build()


def test_keys_are_valid_zenoh_key_expressions_and_match_their_wildcards():
    ke = zenoh.KeyExpr
    assert ke(keys.rpc_queryable("s1")).intersects(ke(keys.rpc_key("s1", "hello")))
    assert not ke(keys.rpc_queryable("s1")).intersects(ke(keys.rpc_key("s2", "hello")))
    assert ke(keys.stream_all("s1")).intersects(ke(keys.stream_key("s1", "0123456789abcdef")))
    assert ke(keys.SIM_TOKEN_ALL).intersects(ke(keys.sim_token("s1")))
    assert not ke(keys.SIM_TOKEN_ALL).intersects(ke(keys.client_token("s1")))
    assert ke(keys.CLIENT_TOKEN_ALL).intersects(ke(keys.client_token("c1")))
    # Ids with dots and dashes are plain chunks for Zenoh too.
    assert str(ke(keys.sim_token("a.b-c_d"))) == "covrl/alive/sim/a.b-c_d"


def test_ids_from_tokens():
    assert keys.sim_id_from_token("covrl/alive/sim/s-1") == "s-1"
    assert keys.sim_id_from_token(zenoh.KeyExpr("covrl/alive/sim/s-1")) == "s-1"
    assert keys.client_id_from_token(zenoh.KeyExpr("covrl/alive/client/c.2")) == "c.2"
    for bad in ("covrl/alive/client/c", "covrl/alive/sim/", "covrl/alive/sim/a/b", "other/s"):
        with pytest.raises(ValueError):
            keys.sim_id_from_token(bad)
    with pytest.raises(ValueError):
        keys.client_id_from_token("covrl/alive/sim/s")


def test_op_from_rpc_key():
    assert keys.op_from_rpc_key("covrl/sim/s1/rpc/step") == "step"
    assert keys.op_from_rpc_key(zenoh.KeyExpr(keys.rpc_key("s1", "hello"))) == "hello"


# -- versions --------------------------------------------------------------------------------

def test_protocol_version_and_capabilities():
    assert PROTOCOL_VERSION == "1.4.0"
    assert parse_version(PROTOCOL_VERSION) == (1, 4, 0)
    assert CAPABILITIES == ("autoreset", "scenarios", "seeding", "stream", "action_mask", "lookahead")


@pytest.mark.parametrize(
    "text, parsed", [("1.0.0", (1, 0, 0)), ("0.10.3", (0, 10, 3)), ("12.345.6789", (12, 345, 6789))]
)
def test_parse_version(text, parsed):
    assert parse_version(text) == parsed


@pytest.mark.parametrize(
    "text", ["", "1", "1.0", "1.0.0.0", "v1.0.0", "1.0.0-rc1", "01.0.0", "1.-1.0", " 1.0.0", "1.0.x",
             None, 1, [1, 0, 0]]
)
def test_parse_version_rejects_malformed_versions(text):
    with pytest.raises(ProtocolError) as info:
        parse_version(text)
    assert info.value.code == "bad_request"
    assert "MAJOR.MINOR.PATCH" in info.value.message


@pytest.mark.parametrize("client", ["1.0.0", "1.0.7", "1.3.0", "1.99.99"])
def test_minor_and_patch_differences_are_compatible(client):
    check_compatible(client, "1.0.0")
    check_compatible("1.0.0", client)


@pytest.mark.parametrize("older", ["1.0.0", "1.1.0", "1.2.0", "1.2.5"])
def test_this_version_talks_to_every_older_1_x(older):
    """1.3 is a MINOR release: 1.3 clients accept 1.0-1.2 simulators and the other way round."""
    check_compatible(PROTOCOL_VERSION, older)
    check_compatible(older, PROTOCOL_VERSION)


@pytest.mark.parametrize("client, server", [("2.0.0", "1.0.0"), ("1.0.0", "2.1.0"), ("0.9.0", "1.0.0")])
def test_major_mismatch_names_both_versions(client, server):
    with pytest.raises(ProtocolError) as info:
        check_compatible(client, server)
    assert info.value.code == "version_mismatch"
    assert f"client speaks protocol {client}, simulator speaks {server}" in info.value.message
    assert "upgrade" in info.value.message


def test_check_compatible_defaults_to_our_version_and_rejects_garbage():
    check_compatible("1.2.3")
    with pytest.raises(ProtocolError) as info:
        check_compatible("one", "1.0.0")
    assert info.value.code == "bad_request"
