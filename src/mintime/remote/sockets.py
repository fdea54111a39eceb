"""ZeroMQ socket helpers shared by both protocols of `mintime.remote` (the learner / robot
endpoints and the env server): socket options, bounded multipart receive, rejection logs."""

from __future__ import annotations

import logging

import zmq

from mintime.remote import wire
from mintime.remote.wire import MessageError

log = logging.getLogger("mintime.remote")


def socket_options(sock: zmq.Socket, max_message_bytes: int) -> None:
    sock.setsockopt(zmq.LINGER, 0)  # closing never blocks; unsent data is resent anyway
    # A single frame over the limit makes ZeroMQ drop that peer's connection (only that one).
    sock.setsockopt(zmq.MAXMSGSIZE, max_message_bytes)
    sock.setsockopt(zmq.RECONNECT_IVL, 100)
    sock.setsockopt(zmq.RECONNECT_IVL_MAX, 1000)
    # ZeroMQ-level heartbeats find a dead TCP link (a pulled cable) and let it reconnect.
    sock.setsockopt(zmq.HEARTBEAT_IVL, 1000)
    sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, 5000)


def recv_frames(sock: zmq.Socket, max_frames: int) -> list[bytes] | None:
    """One multipart message, or None (after discarding it) if it has more than ``max_frames``.

    Read frame by frame so that a peer sending millions of tiny frames cannot make us build a
    list of millions of objects.
    """
    frames = [sock.recv()]
    too_many = False
    while sock.getsockopt(zmq.RCVMORE):
        frame = sock.recv()  # the rest of a message must be read even when it is dropped
        too_many = too_many or len(frames) >= max_frames
        if not too_many:
            frames.append(frame)
    return None if too_many else frames


#: Frames in the largest valid message: mac, header and the arrays (+1 routing frame).
MAX_FRAMES = 2 + wire.MAX_ARRAYS + 1


def count_rejection(counts: dict[bytes, int], peer: bytes, error: MessageError) -> None:
    """Log a rejected message: the 1st, 10th, 100th, ... per peer, so a flood cannot flood logs."""
    if len(counts) > 10_000:
        counts.clear()  # many distinct bad peers: forget old ones rather than grow without bound
    n = counts.get(peer, 0) + 1
    counts[peer] = n
    if n == 10 ** (len(str(n)) - 1):
        log.warning("rejected message %d from peer %s: %s", n, peer.hex() or "?", error)
