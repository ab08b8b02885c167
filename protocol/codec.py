"""MessagePack codec with NumPy arrays (PROTOCOL.md sections 1 and 3).

``encode`` packs any msgpack-able value; NumPy arrays become Array maps
``{"dtype": "<f4", "shape": [...], "data": <raw C-order bytes>}`` and NumPy scalars become
native numbers. ``decode`` turns every map with exactly the keys ``dtype``, ``shape`` and
``data`` back into an ``np.ndarray``, validating it.

Decoded arrays are zero-copy, **read-only** views on the received bytes
(``np.frombuffer``); call ``.copy()`` (or ``np.array(a)``) before writing into one.
"""

from __future__ import annotations

import reprlib
import threading
from typing import Any

import msgpack
import numpy as np

from covrl.protocol.errors import ProtocolError

# NumPy type strings allowed in an Array (explicit byte order, PROTOCOL.md section 3).
ALLOWED_DTYPES: tuple[str, ...] = (
    "|b1", "|u1", "|i1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f4", "<f8",
)
_DTYPES: dict[str, np.dtype] = {name: np.dtype(name) for name in ALLOWED_DTYPES}
# The wire name of each allowed dtype, looked up by dtype (native and "<" forms are equal).
_WIRE_NAMES: dict[np.dtype, str] = {dtype: name for name, dtype in _DTYPES.items()}
# One msgpack Packer per thread (the server encodes on several Zenoh threads at once).
_packers = threading.local()
# The deepest nesting a decoded value may have (PROTOCOL.md section 1): the payload's map is
# level 1, each map or array inside another adds a level, an Array counts as one level.
MAX_DEPTH = 32
# Short reprs for error messages: never deep (a deeply nested value must not blow the stack).
_short = reprlib.Repr()
_short.maxlevel, _short.maxstring, _short.maxother = 3, 60, 60


def _to_wire_dtype(obj: np.ndarray) -> tuple[np.ndarray, str]:
    """An array whose dtype is not an allowed one as such: convert big-endian input, or refuse."""
    dtype = obj.dtype
    if dtype.byteorder == ">":  # big-endian input: the wire is little-endian
        dtype = dtype.newbyteorder("<")
        obj = obj.astype(dtype)
    name = dtype.str
    if name not in _DTYPES:
        raise TypeError(
            f"cannot encode an array of dtype {obj.dtype} ({name!r}): the protocol allows "
            f"{', '.join(ALLOWED_DTYPES)}; convert it first, e.g. a.astype(np.float32)"
        )
    return obj, name


def _default(obj: Any) -> Any:
    """msgpack hook for the types it does not know: NumPy arrays and scalars."""
    if isinstance(obj, np.ndarray):
        name = _WIRE_NAMES.get(obj.dtype)
        if name is None:
            obj, name = _to_wire_dtype(obj)
        if not obj.flags.c_contiguous:
            obj = np.ascontiguousarray(obj)
        # A memoryview is packed as msgpack bin without an extra copy.
        return {"dtype": name, "shape": list(obj.shape), "data": memoryview(obj)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode an object of type {type(obj).__name__}: {obj!r:.100}")


def encode(obj: Any) -> bytes:
    """Encode a value as one MessagePack value (``bin`` for bytes, ``str`` for text).

    :param obj: dicts, lists/tuples, str, bytes, int, float, bool, None, NumPy arrays of an
        allowed dtype (:data:`ALLOWED_DTYPES`; big-endian arrays are converted) and NumPy scalars
    :return: the encoded bytes
    :raises TypeError: for an object or array dtype the protocol cannot carry
    """
    packer = getattr(_packers, "packer", None)
    if packer is None:  # a Packer resets its buffer after each pack, even one that raised
        packer = _packers.packer = msgpack.Packer(default=_default, use_bin_type=True)
    return packer.pack(obj)


def _bad_array(obj: dict, reason: str) -> ProtocolError:
    shown = {k: (f"<{len(v)} bytes>" if k == "data" and isinstance(v, bytes) else v)
             for k, v in obj.items()}
    return ProtocolError("bad_request", f"malformed Array {_short.repr(shown)}: {reason}")


def _check_depth(value: Any) -> None:
    """Refuse a decoded value nested deeper than :data:`MAX_DEPTH` (walked without recursion).

    :raises ProtocolError: code ``bad_request`` naming the limit
    """
    pending = [(value, 1)]
    while pending:
        item, depth = pending.pop()
        children = item.values() if isinstance(item, dict) else item
        if depth > MAX_DEPTH:
            raise ProtocolError(
                "bad_request",
                f"payload is nested more than {MAX_DEPTH} levels deep (maps and arrays); "
                "send a flatter value (no protocol message needs more than a few levels)",
            )
        pending.extend((child, depth + 1) for child in children if isinstance(child, (dict, list)))


def _object_hook(obj: dict) -> Any:
    """msgpack hook: turn Array maps into validated NumPy arrays, leave other maps alone."""
    if len(obj) != 3 or "data" not in obj or "shape" not in obj or "dtype" not in obj:
        return obj
    name, shape, data = obj["dtype"], obj["shape"], obj["data"]
    dtype = _DTYPES.get(name) if type(name) is str else None
    if dtype is None:
        raise _bad_array(obj, f"dtype must be one of {', '.join(ALLOWED_DTYPES)}")
    if type(shape) is not list:
        raise _bad_array(obj, "shape must be a list of non-negative integers")
    count = 1
    for dim in shape:
        if type(dim) is not int or dim < 0:
            raise _bad_array(obj, "shape must be a list of non-negative integers")
        count *= dim
    if type(data) is not bytes:
        raise _bad_array(obj, "data must be msgpack bin (raw bytes)")
    expected = count * dtype.itemsize
    if len(data) != expected:
        raise _bad_array(
            obj,
            f"data is {len(data)} bytes, shape {shape} of {name} needs exactly {expected}",
        )
    array = np.frombuffer(data, dtype)
    return array if len(shape) == 1 else array.reshape(shape)  # frombuffer is already 1-D


def decode(data: bytes | bytearray | memoryview) -> Any:
    """Decode one MessagePack value, turning Array maps into NumPy arrays.

    :param data: the encoded bytes (exactly one MessagePack value)
    :return: the decoded value; arrays are read-only views on ``data``
    :raises ProtocolError: code ``bad_request`` when ``data`` is not exactly one MessagePack
        value (with string map keys), holds a malformed Array, or is nested more than
        :data:`MAX_DEPTH` levels deep
    """
    try:
        value = msgpack.unpackb(data, raw=False, object_hook=_object_hook)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several types (ExtraData, ValueError, ...)
        raise ProtocolError(
            "bad_request",
            f"payload is not a valid MessagePack value ({type(exc).__name__}: {exc}); "
            "send one MessagePack map encoded with bin for bytes and str for text",
        ) from None
    if isinstance(value, (dict, list)):
        _check_depth(value)
    return value


def decode_map(data: bytes | bytearray | memoryview, what: str = "request") -> dict[str, Any]:
    """Decode a payload that must be a MessagePack map (every request and reply is one).

    :param data: the encoded bytes
    :param what: what the payload is, for the error message (e.g. ``"step request"``)
    :return: the decoded map
    :raises ProtocolError: code ``bad_request`` when the payload is not valid or not a map
    """
    obj = decode(data)
    if not isinstance(obj, dict):
        raise ProtocolError(
            "bad_request",
            f"the {what} must be a MessagePack map, got {type(obj).__name__}: {_short.repr(obj)}",
        )
    return obj
