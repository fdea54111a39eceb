"""ZeroMQ socket helpers shared by both protocols of `mintime.remote` (the learner / robot
endpoints and the env server): the connection's authentication, socket options and bounds,
binding, one-frame receive, rejection logs.

Every connection is a CurveZMQ connection whose keys are derived from the shared token (the
server's and the client's key pairs are HMACs of the token), so a peer without the token fails
ZeroMQ's handshake and never gets a message into the socket: what it can make a listener hold
is the one handshake frame being read, at most ``max_message_bytes`` per TCP connection (and
only as many bytes as it actually sends). A side effect: the traffic is encrypted.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import sys
import time

import zmq
from zmq.utils import z85

from mintime.errors import UserError
from mintime.remote.wire import MessageError, StaleMessage

log = logging.getLogger("mintime.remote")

#: Messages a socket queues per peer before ZeroMQ stops reading that peer's connection: its
#: default. (A lower one is reached easily, and libzmq 4.3.5 aborts with "Assertion failed:
#: !_io_error (stream_engine_base.cpp:310)" when a peer whose input is paused at the mark
#: disconnects: seen with a mark of 64 and four misbehaving peers.)
RCVHWM = 1000


def _key_pair(key: bytes, role: bytes) -> tuple[bytes, bytes]:
    secret = z85.encode(hmac.new(key, b"mintime-curve-" + role, hashlib.sha256).digest())
    return zmq.curve_public(secret), secret


def socket_options(sock: zmq.Socket, max_message_bytes: int, key: bytes, server: bool) -> None:
    """Options every mintime socket has; ``key`` is the token's (`wire.token_key`)."""
    sock.setsockopt(zmq.LINGER, 0)  # closing never blocks; unsent data is resent anyway
    # A message is one frame: over the limit, ZeroMQ drops that peer's connection (only that one)
    # before allocating it.
    sock.setsockopt(zmq.MAXMSGSIZE, max_message_bytes)
    sock.setsockopt(zmq.RCVHWM, RCVHWM)
    sock.setsockopt(zmq.RECONNECT_IVL, 100)
    sock.setsockopt(zmq.RECONNECT_IVL_MAX, 1000)
    # ZeroMQ-level heartbeats find a dead TCP link (a pulled cable) and let it reconnect.
    sock.setsockopt(zmq.HEARTBEAT_IVL, 1000)
    sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, 5000)
    server_public, server_secret = _key_pair(key, b"server")
    if server:
        sock.curve_server = True
        sock.curve_secretkey = server_secret
    else:
        sock.curve_serverkey = server_public
        sock.curve_publickey, sock.curve_secretkey = _key_pair(key, b"client")


def bind(sock: zmq.Socket, address: str) -> str:
    """Bind ``sock``; the bound address. A UserError if impossible; a warning (one line on
    stderr) when it listens on every interface."""
    host = address.split("://", 1)[-1].rsplit(":", 1)[0]
    if host in ("*", "0.0.0.0", "[::]", "::"):
        print(f"warning: listening on every network interface ({address}): anyone who can reach "
              "this port can try to connect; only the token keeps them out", file=sys.stderr)
    # ZeroMQ closes sockets in the background, so a port this process (or a killed learner)
    # just released can take a moment to come free: retry "address in use" for a second.
    deadline = time.monotonic() + 1.0
    while True:
        try:
            sock.bind(address)
            return sock.getsockopt_string(zmq.LAST_ENDPOINT)
        except zmq.ZMQError as e:
            if e.errno == zmq.EADDRINUSE and time.monotonic() < deadline:
                time.sleep(0.02)
                continue
            sock.close()
            raise UserError(f"cannot listen on {address}: {e}") from None


def recv_message(sock: zmq.Socket, routed: bool) -> tuple[bytes, memoryview | None]:
    """One message (``routed``: after its ROUTER identity): (peer, its frame), or (peer, None),
    after discarding it, if it is not exactly one frame (no valid message is)."""
    peer = sock.recv() if routed else b"learner"
    if routed and not sock.getsockopt(zmq.RCVMORE):
        return peer, None
    frame = sock.recv(copy=False).buffer  # (not copied: a large frame is read in place)
    if not sock.getsockopt(zmq.RCVMORE):
        return peer, frame
    while sock.getsockopt(zmq.RCVMORE):
        sock.recv()  # the rest must be read even when it is dropped
    return peer, None


#: Why `recv_message` returned no frame.
NOT_ONE_FRAME = "a message is one frame (a peer speaking another protocol?)"


def count_rejection(counts: dict[bytes, int], peer: bytes, error: MessageError) -> None:
    """Log a rejected message: the 1st, 10th, 100th, ... per peer, so a flood cannot flood logs."""
    if len(counts) > 10_000:
        counts.clear()  # many distinct bad peers: forget old ones rather than grow without bound
    n = counts.get(peer, 0) + 1
    counts[peer] = n
    if n == 10 ** (len(str(n)) - 1) and not isinstance(error, StaleMessage):
        log.warning("rejected message %d from peer %s: %s", n, peer.hex() or "?", error)
