"""The two ends of the local-remote split: `LearnerEndpoint` (workstation) and `RobotEndpoint`.

Transitions flow robot -> learner, reliably; policies flow learner -> robot, newest wins.

Delivery (go-back-N with persisted acknowledgements):

- The robot numbers every transition ``0, 1, 2, ...`` and keeps each one until the learner says
  it is *persisted* (in a checkpoint), not merely received.
- The learner accepts transitions only in order: a batch starting past the next expected number
  is dropped (a gap), a repeat is dropped (a duplicate), an overlap keeps only the new tail. So
  `LearnerEndpoint.transitions_received` is exactly the number of distinct transitions seen.
- Every batch and ping is answered with an ``ack`` carrying ``received`` (next expected number),
  ``persisted`` and the learner's ``incarnation`` (random per process). The robot rewinds to
  ``received`` and resends when the incarnation changes (a restarted learner) or when no ack has
  advanced for ``resend_after`` seconds (lost messages, a cut link).

A robot side may open its stream with a *hello*: its run's config (``hello=`` arrays, e.g. the
config as JSON bytes), resent with each heartbeat until an ack says the learner holds it. A
learner that ``require_hello`` takes no transition before it, so it can build its agent and
replay buffer from the robot's config first. At the end the robot calls `RobotEndpoint.finish`:
its pings then say ``done``, and the learner's `LearnerEndpoint.robot_done` turns True once it
holds every transition.

The two classes are the two ends of one protocol, so they share this module (longer than most,
for that reason). Neither endpoint has threads: call ``poll`` regularly (the robot once per
control cycle with ``timeout=0``; it never blocks then). ZeroMQ reconnects TCP links by
itself in the background.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import zmq

from mintime.errors import UserError
from mintime.remote import wire
from mintime.remote.sockets import MAX_FRAMES, count_rejection, recv_frames, socket_options
from mintime.remote.wire import (
    ACK,
    DEFAULT_MAX_MESSAGE_BYTES,
    HELLO,
    PING,
    POLICY,
    TRANSITIONS,
    MessageError,
    TransportError,
)

#: At most this many transitions go in one message (resends are batched).
MAX_BATCH = 256
#: A poll handles at most this many messages before it returns.
MAX_MESSAGES_PER_POLL = 1000


@dataclass(frozen=True)
class TransitionBatch:
    """Consecutive new transitions ``first_seq, first_seq + 1, ...``, stacked on axis 0."""

    first_seq: int
    arrays: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(next(iter(self.arrays.values())))


@dataclass(frozen=True)
class Policy:
    """Policy weights as published by the learner; a larger ``version`` is newer."""

    version: int
    arrays: dict[str, np.ndarray]


class LearnerEndpoint:
    """The learner's side: receives transitions from robots and publishes policies to them.

    One ROUTER socket serves every peer, so a peer without the token, or sending garbage, has
    its messages dropped and logged while the good peer's traffic goes on.

    ``resume_from`` is the number of transitions already persisted by a previous run of this
    learner (its checkpoint's count): the robot then resends everything from there.

    Transitions come from one robot's stream (a random id the robot picks): the learner locks
    onto the first stream it hears, or onto ``stream`` (e.g. saved in its checkpoint), and
    rejects other robots' messages, so two streams' sequence numbers can never mix.
    """

    def __init__(
        self,
        address: str,
        token: str,
        *,
        resume_from: int = 0,
        stream: str | None = None,
        hello: Mapping[str, np.ndarray] | None = None,
        require_hello: bool = False,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        peer_timeout: float = 5.0,
    ) -> None:
        self._key = wire.token_key(token)
        self._stream = stream
        self.hello: dict[str, np.ndarray] | None = None if hello is None else dict(hello)
        """The robot stream's hello (its run's config), once received (or given on resume)."""
        self._require_hello = require_hello
        self._robot_total: int | None = None  # transitions in the robot's finished run
        self._max = max_message_bytes
        self._peer_timeout = peer_timeout
        self._incarnation = os.urandom(8).hex()
        self._received = int(resume_from)
        self._persisted = int(resume_from)
        self._peers: dict[bytes, float] = {}  # peer identity -> last valid message (monotonic)
        self._peer_versions: dict[bytes, int] = {}  # policy version each peer reports holding
        self._policy: Policy | None = None
        self._policy_frames: list = []  # the policy's message, encoded (and signed) once
        self._policy_sent: dict[bytes, float] = {}
        self._rejections: dict[bytes, int] = {}
        self.duplicates = 0
        """Transitions that arrived again (after a resend) and were dropped."""
        self.gaps = 0
        """Batches dropped because an earlier transition was missing (the robot goes back)."""
        self._context = zmq.Context.instance()
        self._socket = self._context.socket(zmq.ROUTER)
        socket_options(self._socket, max_message_bytes)
        self._socket.setsockopt(zmq.ROUTER_MANDATORY, 0)  # a vanished peer's replies are dropped
        # ZeroMQ closes sockets in the background, so a port this process (or a killed learner)
        # just released can take a moment to come free: retry "address in use" for a second.
        deadline = time.monotonic() + 1.0
        while True:
            try:
                self._socket.bind(address)
                break
            except zmq.ZMQError as e:
                if e.errno == zmq.EADDRINUSE and time.monotonic() < deadline:
                    time.sleep(0.02)
                    continue
                self._socket.close()
                raise UserError(f"cannot listen on {address}: {e}") from None
        self.address = self._socket.getsockopt_string(zmq.LAST_ENDPOINT)
        """The bound address (with the real port when ``address`` asked for ``*``)."""

    @classmethod
    def bind(cls, address: str, token: str, **kwargs) -> LearnerEndpoint:
        """Listen on ``address`` (e.g. ``tcp://0.0.0.0:5555``)."""
        return cls(address, token, **kwargs)

    @property
    def transitions_received(self) -> int:
        """Distinct transitions received (this run and the resumed ones)."""
        return self._received

    @property
    def transitions_persisted(self) -> int:
        return self._persisted

    @property
    def robot_done(self) -> bool:
        """The robot said its run is over, and every transition it sent is here."""
        return self._robot_total is not None and self._received >= self._robot_total

    @property
    def stream(self) -> str | None:
        """The robot stream this learner takes transitions from (None until one is heard)."""
        return self._stream

    @property
    def rejected(self) -> int:
        """Messages dropped as malformed, oversized or unauthenticated."""
        return sum(self._rejections.values())

    def peers(self) -> list[bytes]:
        """Identities of peers heard from within ``peer_timeout``."""
        now = time.monotonic()
        for peer in [p for p, t in self._peers.items() if now - t > 10 * self._peer_timeout]:
            del self._peers[peer]  # (each reconnect is a new identity: forget old ones)
            self._peer_versions.pop(peer, None)
            self._policy_sent.pop(peer, None)
        return [p for p, t in self._peers.items() if now - t < self._peer_timeout]

    def poll(self, timeout: float = 0.0) -> list[TransitionBatch]:
        """Handle incoming messages for up to ``timeout`` seconds; return the new transitions.

        Returns as soon as something was received (after draining what is already queued), and
        after at most `MAX_MESSAGES_PER_POLL` messages, so a flood cannot stall the caller.
        """
        batches: list[TransitionBatch] = []
        deadline = time.monotonic() + timeout
        for _ in range(MAX_MESSAGES_PER_POLL):
            remaining = max(0.0, deadline - time.monotonic())
            wait_ms = 0 if batches else int(remaining * 1000)
            if not self._socket.poll(wait_ms, zmq.POLLIN):
                if batches or time.monotonic() >= deadline:
                    break
                continue
            frames = recv_frames(self._socket, MAX_FRAMES)
            peer, body = (frames[0], frames[1:]) if frames else (b"", [])
            try:
                if frames is None:
                    raise MessageError(f"more than {MAX_FRAMES} frames")
                message = wire.decode(self._key, body, self._max,
                                      frozenset([HELLO, TRANSITIONS, PING]))
                self._check_stream(message.meta.get("stream"))
                if message.type == TRANSITIONS:
                    batch = self._accept(message)
                    if batch is not None:
                        batches.append(batch)
                elif message.type == HELLO and self.hello is None:
                    self.hello = message.arrays  # (a repeat, after the ack was lost, is ignored)
                if message.type != TRANSITIONS and message.meta.get("done") is True:
                    self._robot_total = message.seq  # (its pings' seq: transitions sent)
            except MessageError as e:
                count_rejection(self._rejections, peer, e)
                continue
            self._peers[peer] = time.monotonic()
            version = message.meta.get("policy_version", -1)
            self._peer_versions[peer] = version if type(version) is int else -1
            self._send(peer, ACK, self._received, meta=self._ack_meta())
            self._offer_policy(peer)
        return batches

    def _check_stream(self, stream: object) -> None:
        if not isinstance(stream, str) or not stream:
            raise MessageError("message names no stream")
        if self._stream is None:
            self._stream = stream
        elif stream != self._stream:
            raise MessageError(f"from robot stream {stream}, but this learner has {self._stream}")

    def _accept(self, message: wire.Message) -> TransitionBatch | None:
        arrays = message.arrays
        lengths = {a.shape[0] if a.ndim else -1 for a in arrays.values()}
        if not arrays or len(lengths) != 1 or not 0 < (n := lengths.pop()) <= MAX_BATCH:
            raise MessageError(f"a transitions message stacks 1..{MAX_BATCH} rows in every array")
        first = message.seq
        if self.hello is None and self._require_hello:
            return None  # the robot resends once its hello is acknowledged
        if first > self._received:
            self.gaps += 1
            return None  # a gap: something before it was lost; the robot will go back
        skip = self._received - first
        self.duplicates += min(skip, n)
        if skip >= n:
            return None
        new = {name: a[skip:] for name, a in arrays.items()}
        self._received += n - skip
        return TransitionBatch(first_seq=first + skip, arrays=new)

    def ack_persisted(self, count: int) -> None:
        """Say that transitions ``0 .. count-1`` are safe in a checkpoint (robots may drop them)."""
        if not 0 <= count <= self._received:
            raise ValueError(f"persisted {count} outside 0..{self._received} received")
        self._persisted = max(self._persisted, int(count))
        for peer in self.peers():
            self._send(peer, ACK, self._received, meta=self._ack_meta())

    def publish_policy(self, version: int, arrays: Mapping[str, np.ndarray]) -> None:
        """Send policy weights to every live peer; also offered later to peers that lack them."""
        # A snapshot: the caller's arrays may share memory with a network that keeps training.
        self._policy = Policy(int(version), {k: np.array(v, copy=True) for k, v in arrays.items()})
        self._policy_frames = wire.encode(self._key, POLICY, self._policy.version,
                                          self._policy.arrays)
        self._policy_sent.clear()
        for peer in self.peers():
            self._offer_policy(peer)

    def _offer_policy(self, peer: bytes) -> None:
        policy = self._policy
        if policy is None or self._peer_versions.get(peer, -1) >= policy.version:
            return
        now = time.monotonic()
        if now - self._policy_sent.get(peer, -np.inf) < 0.5:
            return  # sent recently; the peer's next message will tell if it arrived
        self._policy_sent[peer] = now
        with contextlib.suppress(zmq.Again):
            self._socket.send_multipart([peer, *self._policy_frames], zmq.NOBLOCK)

    def _ack_meta(self) -> dict[str, int | str]:
        return {"persisted": self._persisted, "incarnation": self._incarnation,
                "hello": self.hello is not None}

    def _send(self, peer: bytes, type_: str, seq: int, arrays=None, meta=None) -> None:
        frames = wire.encode(self._key, type_, seq, arrays, meta)
        with contextlib.suppress(zmq.Again):  # the peer is not reading; it will ask again
            self._socket.send_multipart([peer, *frames], zmq.NOBLOCK)

    def close(self) -> None:
        self._socket.close()

    def __enter__(self) -> LearnerEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RobotEndpoint:
    """The robot's side: streams transitions reliably and keeps the newest policy.

    ``send`` never blocks: a transition is stored until the learner reports it persisted, and
    (re)sent whenever the link allows. ``latest_policy`` keeps returning the last policy received
    while no learner is reachable; ``learner_alive`` turns False after ``learner_timeout``
    seconds without a valid message, so the caller can stop (``--on-learner-loss stop``).

    ``stream`` names this robot's stream of transitions (a random id by default). A robot
    side resumed from its own checkpoint continues its earlier run's stream: pass the saved
    ``stream``, ``first_seq`` (the saved `transitions_sent`) and ``unpersisted`` (the saved
    `unpersisted_transitions()`), and those are resent as needed.
    """

    def __init__(
        self,
        address: str,
        token: str,
        *,
        first_seq: int = 0,
        stream: str | None = None,
        unpersisted: TransitionBatch | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        learner_timeout: float = 5.0,
        heartbeat: float = 0.25,
        resend_after: float = 1.0,
        window: int = 4096,
        max_unpersisted: int | None = None,
        hello: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        self._key = wire.token_key(token)
        self.stream = stream or os.urandom(8).hex()
        self._hello = None if hello is None else {k: np.array(v) for k, v in hello.items()}
        self._hello_acked = hello is None  # transitions wait until the learner holds it
        self._done = False
        """The id of this robot's stream of transitions."""
        self._address = address
        self._max = max_message_bytes
        self._learner_timeout = learner_timeout
        self._heartbeat = heartbeat
        self._resend_after = resend_after
        self._window = window
        self._max_unpersisted = max_unpersisted
        self._next_seq = int(first_seq)  # the number the next transition gets
        self._pending: deque[dict[str, np.ndarray]] = deque()  # seqs _pending_base, ... unpersisted
        base = int(first_seq) if unpersisted is None else unpersisted.first_seq
        if unpersisted is not None and base + len(unpersisted) != first_seq:
            raise ValueError(f"unpersisted transitions {base}..{base + len(unpersisted) - 1} "
                             f"do not end just before first_seq {first_seq}")
        self._pending_base = base  # the learner holds at least this many
        self._cursor = base  # next seq to transmit
        self._high = base  # one past the highest seq transmitted by this process
        self.retransmitted = 0
        """Transitions sent again (after a loss, a cut link or a learner restart)."""
        self._acked = base  # the learner's `received` in its last ack
        self._last_progress = time.monotonic()
        self._last_sent = -np.inf
        self._last_heard = -np.inf
        self._started = time.monotonic()
        self._incarnation: str | None = None
        self._policy: Policy | None = None
        self._rejections: dict[bytes, int] = {}
        self._schema: dict[str, tuple[np.dtype, tuple[int, ...]]] | None = None
        self._batch_rows = MAX_BATCH  # rows per message, so that one fits in max_message_bytes
        if unpersisted is not None:
            for i in range(len(unpersisted)):
                self._store({name: a[i] for name, a in unpersisted.arrays.items()})
        self._context = zmq.Context.instance()
        self._socket = self._open()
        self._heartbeat_now()

    @classmethod
    def connect(cls, address: str, token: str, **kwargs) -> RobotEndpoint:
        """Connect to a learner at ``address`` (e.g. ``tcp://workstation:5555``)."""
        return cls(address, token, **kwargs)

    def _open(self) -> zmq.Socket:
        sock = self._context.socket(zmq.DEALER)
        socket_options(sock, self._max)
        sock.setsockopt(zmq.IMMEDIATE, 1)  # queue only on a live connection; else keep pending
        sock.setsockopt(zmq.SNDHWM, 2 * self._window // MAX_BATCH + 16)
        try:
            sock.connect(self._address)
        except zmq.ZMQError as e:
            sock.close()
            raise UserError(f"cannot connect to {self._address}: {e}") from None
        return sock

    def reconnect(self) -> None:
        """Close the socket and open a new one (what a cut link looks like); nothing is lost."""
        self._socket.close()
        self._socket = self._open()
        self._cursor = self._acked

    @property
    def transitions_sent(self) -> int:
        """Transitions handed to `send` (each numbered once, however often it is resent)."""
        return self._next_seq

    @property
    def transitions_acknowledged(self) -> int:
        """Transitions the learner has said it received."""
        return self._acked

    @property
    def transitions_persisted(self) -> int:
        """Transitions the learner has said are in its checkpoint (dropped here)."""
        return self._pending_base

    @property
    def unpersisted(self) -> int:
        """Transitions held here until the learner persists them."""
        return len(self._pending)

    @property
    def rejected(self) -> int:
        return sum(self._rejections.values())

    def send(self, transition: Mapping[str, np.ndarray]) -> int:
        """Queue one transition (a dict of arrays, one row) for the learner; return its number."""
        if self._max_unpersisted is not None and len(self._pending) >= self._max_unpersisted:
            raise TransportError(
                f"{len(self._pending)} transitions not yet persisted by the learner"
            )
        self._store(transition)
        seq = self._next_seq
        self._next_seq += 1
        self._transmit()
        return seq

    def _store(self, transition: Mapping[str, np.ndarray]) -> None:
        row = {k: np.array(v, copy=True) for k, v in transition.items()}  # callers reuse buffers
        schema = {k: (a.dtype, a.shape) for k, a in row.items()}
        if self._schema is None:
            row_bytes = sum(a.nbytes for a in row.values())
            room = self._max - wire.MAX_HEADER_BYTES - 1024  # the header, MAC, framing
            if row_bytes > room:
                raise ValueError(f"a transition of {row_bytes} bytes cannot fit in a message of "
                                 f"at most {self._max} bytes (max_message_bytes)")
            self._batch_rows = max(1, min(MAX_BATCH, room // max(row_bytes, 1)))
            self._schema = schema
        elif schema != self._schema:
            raise ValueError(f"transition {schema} does not match the first one {self._schema}")
        self._pending.append(row)

    def unpersisted_transitions(self) -> TransitionBatch | None:
        """Every transition the learner has not yet persisted, stacked (None if there is none):
        what the robot side's own checkpoint saves so that a crash here loses nothing."""
        if not self._pending:
            return None
        names = self._pending[0]
        arrays = {name: np.stack([row[name] for row in self._pending]) for name in names}
        return TransitionBatch(first_seq=self._pending_base, arrays=arrays)

    def latest_policy(self) -> Policy | None:
        """The newest policy received so far (None before the first)."""
        return self._policy

    def learner_alive(self) -> bool:
        """Whether a valid message came from the learner within ``learner_timeout`` seconds."""
        return time.monotonic() - self._last_heard < self._learner_timeout

    def learner_lost(self) -> bool:
        """No valid message from the learner for ``learner_timeout`` seconds, counted from the
        last one or, before the first, from the connect (for ``--on-learner-loss stop``)."""
        return time.monotonic() - max(self._last_heard, self._started) >= self._learner_timeout

    def flush(self, timeout: float, persisted: bool = False) -> bool:
        """Poll until the learner has received (or, with ``persisted``, checkpointed) every
        transition sent, for at most ``timeout`` seconds; return whether it has."""
        deadline = time.monotonic() + timeout
        target = self.transitions_persisted if persisted else self.transitions_acknowledged
        while target < self._next_seq:
            if time.monotonic() >= deadline:
                return False
            self.poll(0.01)
            target = self.transitions_persisted if persisted else self.transitions_acknowledged
        return True

    def poll(self, timeout: float = 0.0) -> Policy | None:
        """Handle acks and policies, resend what is due; return a policy newer than before, if any.

        With ``timeout=0`` it never blocks.
        """
        newer: Policy | None = None
        wait_ms = int(timeout * 1000)
        for _ in range(MAX_MESSAGES_PER_POLL):
            if not self._socket.poll(wait_ms, zmq.POLLIN):
                break
            wait_ms = 0
            frames = recv_frames(self._socket, MAX_FRAMES)
            try:
                if frames is None:
                    raise MessageError(f"more than {MAX_FRAMES} frames")
                message = wire.decode(self._key, frames, self._max, frozenset([ACK, POLICY]))
            except MessageError as e:
                count_rejection(self._rejections, b"learner", e)
                continue
            self._last_heard = time.monotonic()
            if message.type == ACK:
                self._on_ack(message)
            elif self._policy is None or message.seq > self._policy.version:
                self._policy = newer = Policy(message.seq, message.arrays)
        now = time.monotonic()
        if self._cursor > self._acked and now - self._last_progress > self._resend_after:
            self._cursor = self._acked  # go back: something after `acked` did not arrive
            self._last_progress = now
        self._transmit()
        if now - self._last_sent > self._heartbeat:
            self._heartbeat_now()
        return newer

    def _heartbeat_now(self) -> None:
        """A ping, or the hello while the learner does not hold it."""
        if self._hello_acked:
            self._send(PING, self._next_seq, None)
        else:
            self._send(HELLO, self._next_seq, self._hello)

    def finish(self) -> None:
        """Say that the run is over (no more transitions): the learner can checkpoint all."""
        self._done = True
        self._heartbeat_now()

    def _on_ack(self, message: wire.Message) -> None:
        received = message.seq
        persisted, incarnation = message.meta.get("persisted"), message.meta.get("incarnation")
        if type(persisted) is not int or not isinstance(incarnation, str) or persisted > received:
            count_rejection(self._rejections, b"learner", MessageError("bad ack"))
            return
        if received > self._next_seq:
            raise TransportError(
                f"the learner holds {received} transitions of this stream but only "
                f"{self._next_seq} were sent from here: this robot side was resumed from a "
                "checkpoint older than the learner's data"
            )
        if received < self._pending_base:
            raise TransportError(
                f"the learner holds {received} transitions, but {self._pending_base} were "
                "already dropped here as persisted: was it restarted without --resume?"
            )
        if self._hello is not None:
            self._hello_acked = message.meta.get("hello") is True
        if incarnation != self._incarnation:
            self._incarnation = incarnation  # a (re)started learner: resend from what it holds
            self._cursor = received
        if received != self._acked:
            self._last_progress = time.monotonic()
        self._acked = received
        self._cursor = max(self._cursor, received)
        while self._pending_base < persisted:
            self._pending.popleft()
            self._pending_base += 1

    def _transmit(self) -> None:
        """Send pending transitions from the cursor, in batches, within the window."""
        while (self._hello_acked and self._cursor < self._next_seq
               and self._cursor - self._acked < self._window):
            start = self._cursor - self._pending_base
            stop = min(start + self._batch_rows, len(self._pending))
            rows = [self._pending[i] for i in range(start, stop)]
            arrays = {name: np.stack([r[name] for r in rows]) for name in rows[0]}
            if not self._send(TRANSITIONS, self._cursor, arrays):
                return
            self.retransmitted += max(0, min(self._high, self._cursor + len(rows)) - self._cursor)
            self._cursor += len(rows)
            self._high = max(self._high, self._cursor)

    def _send(self, type_: str, seq: int, arrays) -> bool:
        version = -1 if self._policy is None else self._policy.version
        meta = {"policy_version": version, "stream": self.stream}
        if self._done:
            meta["done"] = True
        frames = wire.encode(self._key, type_, seq, arrays, meta)
        try:
            self._socket.send_multipart(frames, zmq.NOBLOCK)
        except zmq.Again:
            return False  # no live connection or queue full: stays pending
        self._last_sent = time.monotonic()
        return True

    def close(self) -> None:
        self._socket.close()

    def __enter__(self) -> RobotEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
