"""The wire format of the local-remote split: one ZeroMQ frame per message, a small signed
header first, then the arrays' raw bytes.

A message is exactly one frame::

    mac (32 bytes) | len(header) (4 bytes, little-endian) | header | body

- ``header`` is msgpack: ``{"v": 2, "type": str, "seq": int, "sid": str, "to": str, "n": int,
  "echo": int, "meta": {str: scalar}, "arrays": [[name, dtype, shape], ...],
  "body": [nbytes, sha256]}``. ``dtype`` is a NumPy dtype string with explicit byte order
  (``"<f4"``, ``"|u1"``, ...), taken from `ALLOWED_DTYPES`. ``sid`` / ``to`` / ``n`` / ``echo``
  bind the message to a session (the sender's session id, the receiver's as the sender knows
  it, the sender's message number, the last number it heard from the receiver): the endpoints
  use them to refuse replays.
- ``body`` is the arrays' raw little-endian C-order bytes, one after the other.
- ``mac`` is HMAC-SHA256, keyed by the shared token, over a protocol tag, the header's length
  and the header. The header commits to the body's length and SHA-256, so the body is checked
  only after the small header is authenticated: a forged message costs a hash of at most
  `MAX_HEADER_BYTES` bytes, never of its body.

Being one frame, a message is bounded by ZeroMQ's ``MAXMSGSIZE`` before it is allocated (see
`mintime.remote.sockets`, which also keeps peers without the token from connecting at all).
Nothing from the network is ever unpickled. `decode` checks, in this order: one frame, size,
header length, header MAC (constant-time), header schema and version, message type, body
length and digest, dtypes and shapes against the body's length. Any failure raises a
`MessageError` subclass; the message is then dropped by the endpoint.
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

from mintime.errors import UserError

PROTOCOL_VERSION = 2
_MAC_TAG = b"mintime-remote-v2\x00"
MAC_BYTES = 32  # SHA-256 digest size
_PREFIX = MAC_BYTES + 4  # the MAC and the header's length

#: Default upper bound on one message (its one frame).
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_HEADER_BYTES = 64 * 1024
MAX_ARRAYS = 256
MAX_NDIM = 8
MAX_DIM = 2**31  # no array axis is longer (a shape like [0, 2**64-1] is refused)
MAX_NAME_CHARS = 128
MAX_META_ITEMS = 32
MAX_INT = 2**62  # seq, n, echo
#: The least number of non-whitespace characters in a shared token.
MIN_TOKEN_CHARS = 16
#: ... and at least this many different ones (a repeated character or pair carries no secret).
MIN_TOKEN_DISTINCT = 6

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


class StaleMessage(MessageError):
    """A message of the current session older than one already taken: a replay, or a late one
    from a socket since reopened (counted, not logged)."""


class AuthenticationError(MessageError):
    """A message without a valid signature: the peer lacks the token, or the bytes changed."""


@dataclass(frozen=True)
class Message:
    """One decoded message. ``arrays`` are writable copies, owned by the receiver. ``session``
    is the sender's session id, ``to`` the receiver's (as the sender knows it, "" before it
    knows), ``n`` the sender's message number and ``echo`` the last number it heard from us."""

    type: str
    seq: int
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    session: str = ""
    to: str = ""
    n: int = 0
    echo: int = 0


def check_token(token: str | bytes | None) -> str | bytes:
    """``token`` if it is strong enough to be the only thing keeping others off the robot; else
    a UserError saying why and how to make one."""
    text = token.decode("utf-8", "replace") if isinstance(token, bytes) else (token or "")
    visible = "".join(text.split())
    if len(visible) < MIN_TOKEN_CHARS or len(set(visible)) < MIN_TOKEN_DISTINCT:
        raise UserError(
            f"the token must have at least {MIN_TOKEN_CHARS} non-whitespace characters, not one "
            f"pattern repeated (it is "
            "the only thing that keeps others off the robot); generate one with: "
            "python -c 'import secrets; print(secrets.token_urlsafe(24))'")
    return token


def token_key(token: str | bytes) -> bytes:
    """The HMAC key for a shared token; a UserError for a weak one (see `check_token`)."""
    check_token(token)
    return token.encode("utf-8") if isinstance(token, str) else bytes(token)


def token_from(args: Any) -> str:
    """A command's `--token`, else $MINTIME_TOKEN (which `ps` does not show), checked by
    `check_token`; a UserError if neither or weak."""
    import os

    token = args.token or os.environ.get("MINTIME_TOKEN", "")
    if not token:
        raise UserError("--token SECRET (or the MINTIME_TOKEN environment variable) is needed")
    check_token(token)
    return token


def _mac(key: bytes, parts: Iterable[bytes | memoryview]) -> bytes:
    h = hmac.new(key, _MAC_TAG, hashlib.sha256)
    for part in parts:
        h.update(part)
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


@dataclass(frozen=True)
class Body:
    """The arrays of a message, laid out and hashed once (a policy is sent to many sessions:
    only its small header is signed again for each)."""

    descriptors: list[list[Any]]
    data: bytes
    digest: bytes

    @classmethod
    def of(cls, arrays: Mapping[str, np.ndarray] | None) -> Body:
        wire = {name: _wire_array(a) for name, a in (arrays or {}).items()}
        data = b"".join(a.reshape(-1).view(np.uint8).data for a in wire.values())
        return cls([[name, a.dtype.str, list(a.shape)] for name, a in wire.items()], data,
                   hashlib.sha256(data).digest())


def seal(key: bytes, type: str, seq: int, body: Body, meta: Mapping[str, Any] | None = None,
         *, session: str = "", to: str = "", n: int = 0, echo: int = 0) -> bytes:
    """The one frame of a signed message. ``key`` comes from `token_key`."""
    if type not in MESSAGE_TYPES:
        raise ValueError(f"unknown message type {type!r}")
    header = msgpack.packb(
        {"v": PROTOCOL_VERSION, "type": type, "seq": int(seq), "sid": session, "to": to,
         "n": int(n), "echo": int(echo), "meta": dict(meta or {}),
         "arrays": body.descriptors, "body": [len(body.data), body.digest]},
        use_bin_type=True,
    )
    length = len(header).to_bytes(4, "little")
    return b"".join([_mac(key, [length, header]), length, header, body.data])


def encode(
    key: bytes,
    type: str,
    seq: int,
    arrays: Mapping[str, np.ndarray] | None = None,
    meta: Mapping[str, Any] | None = None,
    **session: Any,
) -> list[bytes]:
    """The frames (one) of a signed message; ``session`` = `seal`'s session, to, n, echo."""
    return [seal(key, type, seq, Body.of(arrays), meta, **session)]


def decode(
    key: bytes,
    frames: list[bytes] | bytes,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    allowed_types: frozenset[str] = MESSAGE_TYPES,
) -> Message:
    """Check and decode one message; raise a `MessageError` subclass if anything is off.

    The MAC is checked over the header only (at most `MAX_HEADER_BYTES`); the body only once
    the header is authentic, against the length and digest it commits to."""
    if not isinstance(frames, bytes | bytearray | memoryview):
        if len(frames) != 1:
            raise MessageError(f"a message is one frame, got {len(frames)} (a peer speaking "
                               f"another protocol than version {PROTOCOL_VERSION}?)")
        frames = frames[0]
    frame = memoryview(frames).cast("B")
    if len(frame) > max_message_bytes:
        raise OversizedMessage(
            f"message of {len(frame)} bytes exceeds the maximum {max_message_bytes}")
    if len(frame) < _PREFIX:
        raise AuthenticationError("message is not signed (too short)")
    header_length = int.from_bytes(frame[MAC_BYTES:_PREFIX], "little")
    if header_length > MAX_HEADER_BYTES:
        raise OversizedMessage(f"header of {header_length} bytes exceeds {MAX_HEADER_BYTES}")
    if _PREFIX + header_length > len(frame):
        raise AuthenticationError("message is not signed (truncated header)")
    header_bytes = frame[_PREFIX:_PREFIX + header_length]
    if not hmac.compare_digest(_mac(key, [frame[MAC_BYTES:_PREFIX], header_bytes]),
                               frame[:MAC_BYTES]):
        raise AuthenticationError("bad signature (wrong token or altered message)")
    try:
        header = msgpack.unpackb(header_bytes, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types for bad input
        raise MessageError(f"header is not valid msgpack: {e}") from None
    type_, seq, meta, descriptors, (length, digest) = _check_header(header, allowed_types)
    body = frame[_PREFIX + header_length:]
    if len(body) != length:
        raise MessageError(f"body of {len(body)} bytes, the header says {length}")
    if not hmac.compare_digest(hashlib.sha256(body).digest(), digest):
        raise AuthenticationError("bad signature (the body does not match its signed digest)")
    arrays: dict[str, np.ndarray] = {}
    offset = 0
    for name, dtype_str, shape in descriptors:
        dtype = np.dtype(dtype_str)
        count = math.prod(shape)  # (Python ints: no overflow; each dim is at most MAX_DIM)
        nbytes = count * dtype.itemsize
        if offset + nbytes > len(body):
            raise MessageError(f"array {name!r}: {dtype_str}{tuple(shape)} needs {nbytes} bytes, "
                               f"the body has {len(body) - offset} left")
        try:
            array = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
            arrays[name] = array.reshape(shape).copy()
        except (ValueError, OverflowError, MemoryError) as e:
            raise MessageError(f"array {name!r}: {dtype_str}{tuple(shape)}: {e}") from None
        offset += nbytes
    if offset != len(body):
        raise MessageError(f"the arrays need {offset} bytes, the body has {len(body)}")
    return Message(type=type_, seq=seq, arrays=arrays, meta=meta, session=header["sid"],
                   to=header["to"], n=header["n"], echo=header["echo"])


_KEYS = {"v", "type", "seq", "sid", "to", "n", "echo", "meta", "arrays", "body"}


def _small_int(value: Any) -> bool:
    return type(value) is int and 0 <= value <= MAX_INT


def _check_header(header: Any, allowed_types: frozenset[str]) -> tuple[
        str, int, dict[str, Any], list[tuple[str, str, list[int]]], tuple[int, bytes]]:
    if isinstance(header, dict) and "v" in header and header["v"] != PROTOCOL_VERSION:
        raise MessageError(f"protocol version {header['v']!r}, this mintime speaks "
                           f"{PROTOCOL_VERSION} (run the same mintime on both sides)")
    if not isinstance(header, dict) or set(header) != _KEYS:
        raise MessageError(f"header must be a map with keys {', '.join(sorted(_KEYS))}")
    type_ = header["type"]
    if not isinstance(type_, str) or type_ not in allowed_types:
        raise MessageError(f"unexpected message type {type_!r}")
    seq = header["seq"]
    if not _small_int(seq):
        raise MessageError(f"seq must be an integer in 0..2**62, got {seq!r}")
    for name in ("n", "echo"):
        if not _small_int(header[name]):
            raise MessageError(f"{name} must be an integer in 0..2**62")
    for name in ("sid", "to"):
        if not isinstance(header[name], str) or len(header[name]) > MAX_NAME_CHARS:
            raise MessageError(f"{name} must be a short string")
    body = header["body"]
    if not (isinstance(body, list) and len(body) == 2 and _small_int(body[0])
            and isinstance(body[1], bytes) and len(body[1]) == 32):
        raise MessageError("body must be [nbytes, sha256]")
    meta = header["meta"]
    if not isinstance(meta, dict) or len(meta) > MAX_META_ITEMS:
        raise MessageError("meta must be a small map")
    for k, v in meta.items():
        if not isinstance(k, str) or not (v is None or isinstance(v, bool | int | float | str)):
            raise MessageError(f"meta item {k!r} must map a string to a scalar")
        if type(v) is int and not -MAX_INT <= v <= MAX_INT:
            raise MessageError(f"meta item {k!r} out of range")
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
            or not all(type(n) is int and 0 <= n <= MAX_DIM for n in shape)
        ):
            raise MessageError(f"array {name!r}: bad shape {shape!r}")
        names.add(name)
        checked.append((name, dtype_str, shape))
    return type_, seq, meta, checked, (body[0], body[1])
