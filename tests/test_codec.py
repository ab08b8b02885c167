"""protocol.codec: MessagePack payloads with NumPy Arrays (PROTOCOL.md sections 1, 3 and 5)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from covrl.protocol.codec import ALLOWED_DTYPES, MAX_DEPTH, decode, decode_map, encode
from covrl.protocol.errors import ProtocolError


def sample_array(dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    """An array of ``dtype`` and ``shape`` with distinct-ish values (0/1 for bool)."""
    values = np.arange(int(np.prod(shape)), dtype=np.int64) % (2 if dtype == "|b1" else 100)
    # np.asarray: arithmetic on a 0-d array gives a NumPy scalar, not an array.
    return np.asarray(values.astype(dtype).reshape(shape))


def array_map(dtype: str, shape: list, data: bytes) -> bytes:
    """A hand-built Array map, encoded without going through encode()."""
    return msgpack.packb({"dtype": dtype, "shape": shape, "data": data}, use_bin_type=True)


def test_allowed_dtypes_are_those_of_the_spec():
    assert ALLOWED_DTYPES == (
        "|b1", "|u1", "|i1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f4", "<f8",
    )


@pytest.mark.parametrize("dtype", ALLOWED_DTYPES)
@pytest.mark.parametrize("shape", [(), (0,), (3,), (2, 3), (2, 0, 4), (2, 3, 4)])
def test_round_trip_every_dtype_and_shape(dtype, shape):
    array = sample_array(dtype, shape)
    out = decode(encode({"a": array}))["a"]
    assert isinstance(out, np.ndarray)
    assert out.dtype == np.dtype(dtype)
    assert out.dtype.str == dtype
    assert out.shape == shape
    np.testing.assert_array_equal(out, array)


@pytest.mark.parametrize("dtype", ALLOWED_DTYPES)
def test_wire_form_is_the_spec_array_map(dtype):
    array = sample_array(dtype, (2, 3))
    raw = msgpack.unpackb(encode(array), raw=False)
    assert raw == {"dtype": dtype, "shape": [2, 3], "data": array.tobytes(order="C")}
    assert isinstance(raw["data"], bytes)


def test_zero_dimensional_array_has_empty_shape():
    raw = msgpack.unpackb(encode(np.array(2.5, dtype=np.float32)), raw=False)
    assert raw == {"dtype": "<f4", "shape": [], "data": np.float32(2.5).tobytes()}
    out = decode(encode(np.array(7, dtype="<i8")))
    assert out.shape == () and out.dtype == np.int64 and int(out) == 7


def test_empty_array_has_empty_data():
    raw = msgpack.unpackb(encode(np.zeros((0, 11), np.float32)), raw=False)
    assert raw == {"dtype": "<f4", "shape": [0, 11], "data": b""}
    assert decode(encode(np.zeros((0, 11), np.float32))).shape == (0, 11)


def test_non_contiguous_arrays_are_sent_in_c_order():
    base = np.arange(12, dtype=np.int32).reshape(3, 4)
    for view in (base.T, base[:, ::2], np.asfortranarray(base)):
        out = decode(encode(view))
        np.testing.assert_array_equal(out, view)
        assert msgpack.unpackb(encode(view), raw=False)["data"] == np.ascontiguousarray(view).tobytes()


def test_big_endian_arrays_are_sent_little_endian():
    array = np.arange(5, dtype=">i4")
    raw = msgpack.unpackb(encode(array), raw=False)
    assert raw["dtype"] == "<i4"
    np.testing.assert_array_equal(decode(encode(array)), array)


def test_numpy_scalars_become_native_values():
    out = decode(encode({"f": np.float32(1.5), "i": np.int64(-3), "b": np.bool_(True), "u": np.uint8(7)}))
    assert out == {"f": 1.5, "i": -3, "b": True, "u": 7}
    assert type(out["i"]) is int and type(out["b"]) is bool and type(out["f"]) is float


def test_nested_structures_and_native_types_round_trip():
    value = {
        "client": "c-1",
        "seed": None,
        "flag": False,
        "ratio": 0.25,
        "blob": b"\x00\x01",
        "scenarios": [{"width": 9, "height": 9, "start": [0, 0], "obstacles": [[1, 2], [3, 4]]}],
        "info": {"position": np.array([[1, 2], [3, 4]], dtype="<i4")},
    }
    out = decode(encode(value))
    assert out["scenarios"] == value["scenarios"]
    assert out["blob"] == b"\x00\x01" and isinstance(out["blob"], bytes)
    assert (out["seed"], out["flag"], out["ratio"], out["client"]) == (None, False, 0.25, "c-1")
    np.testing.assert_array_equal(out["info"]["position"], value["info"]["position"])


def test_bytes_and_text_use_bin_and_str_types():
    packed = encode({"t": "x", "b": b"x"})
    # fixmap(2), fixstr "t", fixstr "x", fixstr "b", bin8 len 1 "x"
    assert packed == b"\x82\xa1t\xa1x\xa1b\xc4\x01x"


def test_tuples_encode_as_lists():
    assert decode(encode({"shape": (2, 3)})) == {"shape": [2, 3]}


def test_decoded_arrays_are_read_only_views():
    out = decode(encode(np.arange(4, dtype="<f4")))
    assert not out.flags.writeable
    copy = out.copy()
    copy[0] = 9.0
    assert copy[0] == 9.0


def test_maps_with_other_keys_stay_maps():
    value = {"dtype": "<f4", "shape": [1], "data": b"\x00" * 4, "extra": 1}
    assert decode(encode(value)) == value
    assert decode(encode({"dtype": "<f4", "shape": [1]})) == {"dtype": "<f4", "shape": [1]}


@pytest.mark.parametrize(
    "dtype", ["<f2", "<c8", "|O", "<U3", "|S2", "<M8[s]", "|V4"]
)
def test_encode_refuses_dtypes_outside_the_spec(dtype):
    with pytest.raises(TypeError, match="allows"):
        encode(np.zeros(2, dtype=dtype))


def test_encode_refuses_unknown_objects():
    with pytest.raises(TypeError, match="cannot encode"):
        encode({"x": object()})


# -- malformed Arrays are bad_request ----------------------------------------------------------

@pytest.mark.parametrize(
    "dtype, shape, data, reason",
    [
        ("<f4", [2], b"\x00" * 7, "bytes"),          # one byte short
        ("<f4", [2], b"\x00" * 9, "bytes"),          # one byte too many
        ("<i8", [], b"\x00" * 4, "bytes"),           # 0-d needs one item
        ("|u1", [0], b"\x00", "bytes"),              # empty array with data
        ("<f4", [2, 3], b"\x00" * 20, "bytes"),
        (">f4", [1], b"\x00" * 4, "dtype"),          # big-endian is not on the wire
        ("=f4", [1], b"\x00" * 4, "dtype"),          # no implicit byte order
        ("float32", [1], b"\x00" * 4, "dtype"),
        ("<f2", [1], b"\x00" * 2, "dtype"),
        ("|O", [1], b"\x00" * 8, "dtype"),
        (5, [1], b"\x00", "dtype"),
        ("<f4", [-1], b"", "shape"),
        ("<f4", [1.0], b"\x00" * 4, "shape"),
        ("<f4", [True], b"\x00" * 4, "shape"),
        ("<f4", 1, b"\x00" * 4, "shape"),
        ("<f4", "1", b"\x00" * 4, "shape"),
        ("<f4", [1], "abcd", "data"),                # str instead of bin
        ("<f4", [1], [0, 0, 0, 0], "data"),
        ("<f4", [1], None, "data"),
    ],
)
def test_malformed_arrays_are_bad_request(dtype, shape, data, reason):
    with pytest.raises(ProtocolError) as info:
        decode(array_map(dtype, shape, data))
    assert info.value.code == "bad_request"
    assert reason in info.value.message


def test_malformed_array_nested_in_a_request_is_bad_request():
    payload = msgpack.packb(
        {"client": "c", "actions": {"dtype": "<i8", "shape": [4], "data": b"\x00" * 8}},
        use_bin_type=True,
    )
    with pytest.raises(ProtocolError) as info:
        decode_map(payload)
    assert info.value.code == "bad_request"
    assert "needs exactly 32" in info.value.message


def test_huge_shape_does_not_allocate():
    with pytest.raises(ProtocolError) as info:
        decode(array_map("<f8", [2**40, 2**40], b""))
    assert info.value.code == "bad_request"


# -- payloads that are not MessagePack maps ------------------------------------------------------

@pytest.mark.parametrize(
    "payload",
    [b"", b"\xc1", b"\x92\x01", b"\x81\xa1a", b"\x01\x02", b"\x80\x80", b"\xdc\xff\xff"],
    ids=["empty", "never-used-byte", "truncated-array", "truncated-map", "extra-data",
         "two-maps", "huge-array-header"],
)
def test_invalid_msgpack_is_bad_request(payload):
    with pytest.raises(ProtocolError) as info:
        decode(payload)
    assert info.value.code == "bad_request"
    assert "MessagePack" in info.value.message


@pytest.mark.parametrize("value", [1, "hello", [1, 2], None, True, 2.5, b"raw"])
def test_non_map_payloads_are_bad_request_for_decode_map(value):
    data = encode(value)
    assert decode(data) == value  # decode itself accepts any value
    with pytest.raises(ProtocolError) as info:
        decode_map(data, "step request")
    assert info.value.code == "bad_request"
    assert "step request must be a MessagePack map" in info.value.message


def test_non_string_map_keys_are_bad_request():
    with pytest.raises(ProtocolError) as info:
        decode_map(msgpack.packb({1: "x"}))
    assert info.value.code == "bad_request"


def nested_lists(levels: int) -> bytes:
    """MessagePack bytes of ``levels`` one-element arrays nested around a nil (packb refuses
    to nest this deep itself)."""
    return b"\x91" * levels + b"\xc0"


def test_values_nested_up_to_the_limit_decode():
    payload = b"\x81" + msgpack.packb("x") + nested_lists(MAX_DEPTH - 1)  # {"x": [[...]]}: MAX_DEPTH levels
    value = decode_map(payload)
    for _ in range(MAX_DEPTH):
        value = value["x"] if isinstance(value, dict) else value[0]
    assert value is None


def test_an_array_counts_as_one_level():
    value = {"x": []}
    inner = value["x"]
    for _ in range(MAX_DEPTH - 3):
        inner.append([])
        inner = inner[0]
    inner.append(np.arange(3))  # the map, MAX_DEPTH - 2 lists, then the Array: MAX_DEPTH levels
    assert decode_map(encode(value)) is not None


@pytest.mark.parametrize("levels", [MAX_DEPTH + 1, 100, 1000, 1023, 5000])
def test_deeper_nesting_is_bad_request_naming_the_limit(levels):
    """Issue 12: 1,000-deep arrays once got internal (a RecursionError formatting the message)."""
    for payload in (nested_lists(levels), b"\x81" + msgpack.packb("x") + nested_lists(levels - 1)):
        with pytest.raises(ProtocolError) as info:
            decode_map(payload)
        assert info.value.code == "bad_request"
        assert levels > 1024 or f"more than {MAX_DEPTH} levels" in info.value.message


def test_decode_accepts_bytes_like_inputs():
    data = encode({"a": np.arange(3, dtype="<i4")})
    for view in (bytearray(data), memoryview(data)):
        np.testing.assert_array_equal(decode_map(view)["a"], [0, 1, 2])


def test_unknown_keys_survive_decoding():
    assert decode_map(encode({"client": "c", "future_field": {"x": 1}}))["future_field"] == {"x": 1}


@settings(max_examples=200, deadline=None)
@given(
    hnp.arrays(
        dtype=st.sampled_from(ALLOWED_DTYPES),
        shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
    )
)
def test_round_trip_property(array):
    out = decode(encode(array))
    assert out.dtype == array.dtype and out.shape == array.shape
    assert out.tobytes() == array.tobytes()  # bitwise (NaNs included)
