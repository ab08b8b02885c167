"""covrl simulator protocol: codec, key expressions, errors, versions, spaces, Zenoh client, a local simulator process.

The wire specification is ``PROTOCOL.md`` beside this file.
"""

from covrl.protocol.client import RemoteSession, SimClient, discover_simulators
from covrl.protocol.codec import ALLOWED_DTYPES, decode, decode_map, encode
from covrl.protocol.errors import (
    CLIENT_ERROR_CODES,
    ERROR_CODES,
    ProtocolError,
    RequestTimeout,
    SimulatorLost,
    SimulatorUnreachable,
)
from covrl.protocol.keys import (
    CLIENT_TOKEN_ALL,
    SIM_TOKEN_ALL,
    client_id_from_token,
    client_token,
    op_from_rpc_key,
    rpc_key,
    rpc_queryable,
    sim_id_from_token,
    sim_token,
    stream_all,
    stream_key,
    validate_id,
)
from covrl.protocol.spaces import box, discrete, validate_space
from covrl.protocol.transport import make_config, open_zenoh, validate_endpoint
from covrl.protocol.version import CAPABILITIES, PROTOCOL_VERSION, check_compatible, parse_version

__all__ = [
    "RemoteSession", "SimClient", "discover_simulators",
    "ALLOWED_DTYPES", "decode", "decode_map", "encode",
    "CLIENT_ERROR_CODES", "ERROR_CODES", "ProtocolError", "RequestTimeout", "SimulatorLost",
    "SimulatorUnreachable",
    "CLIENT_TOKEN_ALL", "SIM_TOKEN_ALL", "client_id_from_token", "client_token",
    "op_from_rpc_key", "rpc_key", "rpc_queryable", "sim_id_from_token", "sim_token",
    "stream_all", "stream_key", "validate_id",
    "box", "discrete", "validate_space",
    "make_config", "open_zenoh", "validate_endpoint",
    "CAPABILITIES", "PROTOCOL_VERSION", "check_compatible", "parse_version",
]
