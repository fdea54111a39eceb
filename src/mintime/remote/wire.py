"""The wire format of the local-remote split: a signed, typed header plus raw array frames.

A message is a list of ZeroMQ frames::

    [mac, header, array_0, array_1, ...]

- ``header`` is msgpack: ``{"v": 1, "type": str, "seq": int, "meta": {str: scalar},
  "arrays": [[name, dtype, shape], ...]}``. ``dtype`` is a NumPy dtype string with explicit
  byte order (``"<f4"``, ``"|u1"``, ...), taken from `ALLOWED_DTYPES`.
- ``array_i`` is the raw little-endian C-order bytes of array ``i``.
- ``mac`` is HMAC-SHA256, keyed by the shared token, over a protocol tag and every other frame,
  each prefixed by its length (so frames cannot be re-cut without breaking the MAC).

Nothing from the network is ever unpickled. `decode` checks, in this order: frame count, total
size, MAC (constant-time), header size, header schema, message type, dtypes, shapes against
byte counts. Any failure raises a `MessageError` subclass; the message is then dropped by the
endpoint and the peer's connection is left alone.
"""

from __future__ import annotations

import hashlib
import hmac
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
_MAC_TAG = b"mintime-remote-v1\x00"
MAC_BYTES = 32  # SHA-256 digest size

#: Default upper bound on one message (all frames together).
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_HEADER_BYTES = 64 * 1024
MAX_ARRAYS = 256
MAX_NDIM = 8
MAX_NAME_CHARS = 128
MAX_META_ITEMS = 32

#: Dtypes that may cross the wire: booleans, integers and floats, little-endian.
ALLOWED_DTYPES = frozenset(
    ["|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8"]
)

#: Message types. Robot -> learner: hello (the run's config), transitions, ping. Learner ->
#: robot: ack, policy. Actor -> env server (`--mode remote`): call; env server -> actor: reply.
HELLO = "hello"
TRANSITIONS = "transitions"
PING = "ping"
ACK = "ack"
POLICY = "policy"
CALL = "call"
REPLY = "reply"
MESSAGE_TYPES = frozenset([HELLO, TRANSITIONS, PING, ACK, POLICY, CALL, REPLY])


class TransportError(Exception):
    """Base class of the remote transport's errors."""


class MessageError(TransportError):
    """A message that does not follow the wire format (it is dropped, never half-used)."""


class OversizedMessage(MessageError):
    """A message (or its header) larger than the configured maximum."""


class AuthenticationError(MessageError):
    """A message without a valid signature: the peer lacks the token, or the bytes changed."""


@dataclass(frozen=True)
class Message:
    """One decoded message. ``arrays`` are writable copies, owned by the receiver."""

    type: str
    seq: int
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)


def token_key(token: str | bytes) -> bytes:
    """The HMAC key for a shared token. An empty token is refused (it would authenticate anyone)."""
    key = token.encode("utf-8") if isinstance(token, str) else bytes(token)
    if not key:
        raise ValueError("the shared token must not be empty")
    return key


def token_from(args: Any) -> str:
    """A command's `--token`, else $MINTIME_TOKEN (which `ps` does not show); a UserError if
    neither."""
    import os

    from mintime.errors import UserError

    token = args.token or os.environ.get("MINTIME_TOKEN", "")
    if not token:
        raise UserError("--token SECRET (or the MINTIME_TOKEN environment variable) is needed")
    return token


def _mac(key: bytes, frames: Iterable[bytes | memoryview]) -> bytes:
    h = hmac.new(key, _MAC_TAG, hashlib.sha256)
    for frame in frames:
        h.update(len(frame).to_bytes(8, "little"))
        h.update(frame)
    return h.digest()


def _wire_array(array: np.ndarray) -> np.ndarray:
    """`array` as a contiguous little-endian array of an allowed dtype (a bug if impossible)."""
    array = np.asarray(array)
    if array.dtype.byteorder == ">" or (array.dtype.byteorder == "=" and not _little_endian()):
        array = array.astype(array.dtype.newbyteorder("<"))
    if array.dtype.str not in ALLOWED_DTYPES:
        raise TypeError(f"dtype {array.dtype} cannot be sent (allowed: {sorted(ALLOWED_DTYPES)})")
    return np.require(array, requirements="C")  # (np.ascontiguousarray would make 0-d 1-d)


def _little_endian() -> bool:
    return np.little_endian


def encode(
    key: bytes,
    type: str,
    seq: int,
    arrays: Mapping[str, np.ndarray] | None = None,
    meta: Mapping[str, Any] | None = None,
) -> list[bytes | memoryview]:
    """The frames of one signed message. ``key`` comes from `token_key`."""
    if type not in MESSAGE_TYPES:
        raise ValueError(f"unknown message type {type!r}")
    wire = {name: _wire_array(a) for name, a in (arrays or {}).items()}
    header = msgpack.packb(
        {
            "v": PROTOCOL_VERSION,
            "type": type,
            "seq": int(seq),
            "meta": dict(meta or {}),
            "arrays": [[name, a.dtype.str, list(a.shape)] for name, a in wire.items()],
        },
        use_bin_type=True,
    )
    bodies = [memoryview(a.reshape(-1).view(np.uint8)) for a in wire.values()]
    return [_mac(key, [header, *bodies]), header, *bodies]


def decode(
    key: bytes,
    frames: list[bytes],
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    allowed_types: frozenset[str] = MESSAGE_TYPES,
) -> Message:
    """Check and decode one message's frames; raise a `MessageError` subclass if anything is off."""
    if len(frames) < 2:
        raise MessageError(f"a message has at least 2 frames (mac, header), got {len(frames)}")
    total = sum(len(f) for f in frames)
    if total > max_message_bytes:
        raise OversizedMessage(f"message of {total} bytes exceeds the maximum {max_message_bytes}")
    mac, header_bytes, bodies = frames[0], frames[1], frames[2:]
    if len(mac) != MAC_BYTES:
        raise AuthenticationError("message is not signed")
    if not hmac.compare_digest(_mac(key, frames[1:]), bytes(mac)):
        raise AuthenticationError("bad signature (wrong token or altered message)")
    if len(header_bytes) > MAX_HEADER_BYTES:
        raise OversizedMessage(f"header of {len(header_bytes)} bytes exceeds {MAX_HEADER_BYTES}")
    try:
        header = msgpack.unpackb(bytes(header_bytes), raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types for bad input
        raise MessageError(f"header is not valid msgpack: {e}") from None
    type_, seq, meta, descriptors = _check_header(header, allowed_types)
    if len(descriptors) != len(bodies):
        raise MessageError(f"header describes {len(descriptors)} arrays, got {len(bodies)} frames")
    arrays: dict[str, np.ndarray] = {}
    for (name, dtype_str, shape), body in zip(descriptors, bodies, strict=True):
        dtype = np.dtype(dtype_str)
        expected = math.prod(shape) * dtype.itemsize
        if len(body) != expected:
            raise MessageError(
                f"array {name!r}: {dtype_str}{tuple(shape)} needs {expected} bytes, got {len(body)}"
            )
        arrays[name] = np.frombuffer(body, dtype=dtype).reshape(shape).copy()
    return Message(type=type_, seq=seq, arrays=arrays, meta=meta)


def _check_header(
    header: Any, allowed_types: frozenset[str]
) -> tuple[str, int, dict[str, Any], list[tuple[str, str, list[int]]]]:
    if not isinstance(header, dict) or set(header) != {"v", "type", "seq", "meta", "arrays"}:
        raise MessageError("header must be a map with keys v, type, seq, meta, arrays")
    if header["v"] != PROTOCOL_VERSION:
        raise MessageError(f"protocol version {header['v']!r}, expected {PROTOCOL_VERSION}")
    type_ = header["type"]
    if not isinstance(type_, str) or type_ not in allowed_types:
        raise MessageError(f"unexpected message type {type_!r}")
    seq = header["seq"]
    if type(seq) is not int or seq < 0:
        raise MessageError(f"seq must be a non-negative integer, got {seq!r}")
    meta = header["meta"]
    if not isinstance(meta, dict) or len(meta) > MAX_META_ITEMS:
        raise MessageError("meta must be a small map")
    for k, v in meta.items():
        if not isinstance(k, str) or not (v is None or isinstance(v, bool | int | float | str)):
            raise MessageError(f"meta item {k!r} must map a string to a scalar")
    descriptors = header["arrays"]
    if not isinstance(descriptors, list) or len(descriptors) > MAX_ARRAYS:
        raise MessageError(f"arrays must be a list of at most {MAX_ARRAYS} descriptors")
    checked: list[tuple[str, str, list[int]]] = []
    names: set[str] = set()
    for d in descriptors:
        if not (isinstance(d, list) and len(d) == 3):
            raise MessageError("an array descriptor is [name, dtype, shape]")
        name, dtype_str, shape = d
        if not isinstance(name, str) or not 0 < len(name) <= MAX_NAME_CHARS or name in names:
            raise MessageError(f"bad or repeated array name {name!r}")
        if not isinstance(dtype_str, str) or dtype_str not in ALLOWED_DTYPES:
            raise MessageError(f"array {name!r}: dtype {dtype_str!r} is not allowed")
        if (
            not isinstance(shape, list)
            or len(shape) > MAX_NDIM
            or not all(type(n) is int and n >= 0 for n in shape)
        ):
            raise MessageError(f"array {name!r}: bad shape {shape!r}")
        names.add(name)
        checked.append((name, dtype_str, shape))
    return type_, seq, meta, checked
