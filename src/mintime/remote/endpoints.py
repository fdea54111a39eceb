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
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import zmq

from mintime.errors import UserError
from mintime.remote import wire
from mintime.remote.sockets import (
    NOT_ONE_FRAME,
    bind,
    count_rejection,
    recv_message,
    socket_options,
)
from mintime.remote.wire import (
    ACK,
    DEFAULT_MAX_MESSAGE_BYTES,
    HELLO,
    PING,
    POLICY,
    TRANSITIONS,
    MessageError,
    StaleMessage,
    TransportError,
)

#: At most this many transitions go in one message (resends are batched).
MAX_BATCH = 256
#: A poll handles at most this many messages before it returns.
MAX_MESSAGES_PER_POLL = 1000
#: Sessions remembered as ended (their messages, replayed, are refused).
MAX_RETIRED = 64
#: Seconds of learner silence after which the robot reopens its socket: ZeroMQ reconnects by
#: itself, except after a failed handshake (bytes that were not a learner's, e.g. a replay).
REOPEN_AFTER = 2.0
#: Seconds a poll may run past its deadline (a poll(0) drains the queue for this long).
GRACE = 0.005


def _session_id() -> str:
    return os.urandom(8).hex()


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


_EMPTY = wire.Body.of(None)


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
        check_batch: Callable[[Mapping[str, np.ndarray]], None] | None = None,
    ) -> None:
        self._key = wire.token_key(token)
        self._stream = stream
        self.check_batch = check_batch
        """Called with each transitions message's arrays before they are taken; a MessageError
        from it rejects the message (e.g. rows whose shapes are not the hello's spaces)."""
        self.hello: dict[str, np.ndarray] | None = None if hello is None else dict(hello)
        """The robot stream's hello (its run's config), once received (or given on resume)."""
        self._require_hello = require_hello
        self._robot_total: int | None = None  # transitions in the robot's finished run
        self._max = max_message_bytes
        self._peer_timeout = peer_timeout
        self._incarnation = _session_id()  # also this learner's session id
        self._n = 0  # the number of the last message sent (each session direction counts up)
        self._robot: str | None = None  # the robot session taken from
        self._robot_n = -1  # the number of its last message taken
        self._robot_echo = 0  # the largest of our numbers it has echoed
        self._retired: deque[str] = deque(maxlen=MAX_RETIRED)
        self._peer_sessions: dict[bytes, str] = {}  # peer identity -> its robot session
        self.replays = 0
        """Messages refused as replayed or stale (outside the robot's current session)."""
        self._received = int(resume_from)
        self._persisted = int(resume_from)
        self._peers: dict[bytes, float] = {}  # peer identity -> last valid message (monotonic)
        self._peer_versions: dict[bytes, int] = {}  # policy version each peer reports holding
        self._policy: Policy | None = None
        self._policy_body: wire.Body | None = None  # the policy's arrays, laid out once
        self._policy_sent: dict[bytes, float] = {}
        self._rejections: dict[bytes, int] = {}
        self.duplicates = 0
        """Transitions that arrived again (after a resend) and were dropped."""
        self.gaps = 0
        """Batches dropped because an earlier transition was missing (the robot goes back)."""
        self._context = zmq.Context.instance()
        self._socket = self._context.socket(zmq.ROUTER)
        socket_options(self._socket, max_message_bytes, self._key, server=True)
        self._socket.setsockopt(zmq.ROUTER_MANDATORY, 0)  # a vanished peer's replies are dropped
        self.address = bind(self._socket, address)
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
            self._peer_sessions.pop(peer, None)
        return [p for p, t in self._peers.items() if now - t < self._peer_timeout]

    def poll(self, timeout: float = 0.0) -> list[TransitionBatch]:
        """Handle incoming messages for up to ``timeout`` seconds; return the new transitions.

        Returns as soon as something was received (after draining what is already queued), at
        the deadline (a flood cannot hold it longer: each message costs at most a header's MAC
        before it is refused) and after at most `MAX_MESSAGES_PER_POLL` messages.
        """
        batches: list[TransitionBatch] = []
        deadline = time.monotonic() + timeout
        for _ in range(MAX_MESSAGES_PER_POLL):
            remaining = deadline - time.monotonic()
            wait_ms = 0 if batches or remaining <= 0 else int(remaining * 1000) + 1
            if not self._socket.poll(wait_ms, zmq.POLLIN):
                if batches or time.monotonic() >= deadline:
                    break
                continue
            peer, frame = recv_message(self._socket, routed=True)
            try:
                if frame is None:
                    raise MessageError(NOT_ONE_FRAME)
                message = wire.decode(self._key, frame, self._max,
                                      frozenset([HELLO, TRANSITIONS, PING]))
                stream = message.meta.get("stream")
                if not isinstance(stream, str) or not stream:
                    raise MessageError("message names no stream")
                if self._stream is not None and stream != self._stream:
                    raise MessageError(
                        f"from robot stream {stream}, but this learner has {self._stream}")
                if self._in_session(message):
                    self._take(peer, message, batches)
                else:  # a robot that does not know this learner yet: tell it who we are
                    self._send(peer, message.session, message.n)
            except MessageError as e:
                count_rejection(self._rejections, peer, e)
            if time.monotonic() >= deadline + GRACE:
                break  # the deadline holds, flood or not (a poll(0) drains for GRACE at most)
        return batches

    def _in_session(self, message: wire.Message) -> bool:
        """Whether ``message`` belongs to the robot's current session (or starts a newer one),
        so it may be acted on. False for a message addressed to no learner or another
        incarnation (it is answered, nothing more); a MessageError for a replay."""
        if message.to != self._incarnation:
            return False
        session = message.session
        if session == self._robot:
            if message.n <= self._robot_n:
                self.replays += 1
                raise StaleMessage(f"replayed message {message.n} of robot session {session}")
        elif not session or session in self._retired or message.echo < self._robot_echo:
            self.replays += 1
            raise MessageError(f"message of an ended robot session {session}")
        return True

    def _take(self, peer: bytes, message: wire.Message, batches: list[TransitionBatch]) -> None:
        """Act on an in-session message: take its transitions, hello or done; answer it."""
        if message.type == TRANSITIONS:
            batch = self._accept(message)
            if batch is not None:
                batches.append(batch)
        if self._stream is None:
            self._stream = message.meta["stream"]
        if self._robot is not None and message.session != self._robot:
            self._retired.append(self._robot)  # a new robot session (a restarted robot side)
        self._robot, self._robot_n = message.session, message.n
        self._robot_echo = max(self._robot_echo, message.echo)
        if message.type == HELLO and self.hello is None:
            self.hello = message.arrays  # (a repeat, after the ack was lost, is ignored)
        if message.type != TRANSITIONS and message.meta.get("done") is True:
            self._robot_total = message.seq  # (its pings' seq: transitions sent)
        self._peers[peer] = time.monotonic()
        self._peer_sessions[peer] = message.session
        version = message.meta.get("policy_version", -1)
        self._peer_versions[peer] = version if type(version) is int else -1
        self._send(peer, message.session, message.n)
        self._offer_policy(peer)

    def _accept(self, message: wire.Message) -> TransitionBatch | None:
        arrays = message.arrays
        lengths = {a.shape[0] if a.ndim else -1 for a in arrays.values()}
        if not arrays or len(lengths) != 1 or not 0 < (n := lengths.pop()) <= MAX_BATCH:
            raise MessageError(f"a transitions message stacks 1..{MAX_BATCH} rows in every array")
        if self.check_batch is not None:
            self.check_batch(arrays)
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
            self._send(peer, self._peer_sessions[peer], self._robot_n)

    def publish_policy(self, version: int, arrays: Mapping[str, np.ndarray]) -> None:
        """Send policy weights to every live peer; also offered later to peers that lack them."""
        # A snapshot: the caller's arrays may share memory with a network that keeps training.
        self._policy = Policy(int(version), {k: np.array(v, copy=True) for k, v in arrays.items()})
        self._policy_body = wire.Body.of(self._policy.arrays)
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
        self._send(peer, self._peer_sessions[peer], self._robot_n, POLICY)

    def _ack_meta(self) -> dict[str, int | str]:
        return {"persisted": self._persisted, "incarnation": self._incarnation,
                "hello": self.hello is not None}

    def reject_hello(self, reason: str) -> None:
        """The hello taken is not usable (not a run config): forget it (and the stream it came
        with, if nothing was received yet), count and log it, and wait for another."""
        peer = next(iter(self._peer_sessions), b"")
        count_rejection(self._rejections, peer, MessageError(f"bad hello: {reason}"))
        self.hello = None
        if self._received == 0:
            self._stream = None

    def _send(self, peer: bytes, session: str, echo: int, type_: str = ACK) -> None:
        """An ack (or the policy) to ``peer``, in its robot ``session``."""
        self._n += 1
        if type_ == POLICY:
            seq, body, meta = self._policy.version, self._policy_body, {}
        else:
            seq, body, meta = self._received, _EMPTY, self._ack_meta()
        frame = wire.seal(self._key, type_, seq, body, meta, session=self._incarnation,
                          to=session, n=self._n, echo=max(0, echo))
        with contextlib.suppress(zmq.Again):  # the peer is not reading; it will ask again
            self._socket.send_multipart([peer, frame], zmq.NOBLOCK)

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
        self.stream = stream or _session_id()
        self._session = _session_id()  # this process's session (a resumed stream gets a new one)
        self._n = 0  # the number of the last message sent
        self._learner: str | None = None  # the learner session (its incarnation) heard
        self._learner_n = 0  # the number of its last message taken
        self._echo = 0  # the largest of our numbers it has echoed
        self._retired: deque[str] = deque(maxlen=MAX_RETIRED)
        self.replays = 0
        """Messages refused as replayed or stale (not of this session, or older)."""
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
        self._opened = time.monotonic()
        sock = self._context.socket(zmq.DEALER)
        socket_options(sock, self._max, self._key, server=False)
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
            _, frame = recv_message(self._socket, routed=False)
            try:
                if frame is None:
                    raise MessageError(NOT_ONE_FRAME)
                message = wire.decode(self._key, frame, self._max, frozenset([ACK, POLICY]))
                self._check_session(message)
            except MessageError as e:
                count_rejection(self._rejections, b"learner", e)
                continue
            self._last_heard = time.monotonic()
            if message.type == ACK:
                self._on_ack(message)
            elif self._policy is None or message.seq > self._policy.version:
                self._policy = newer = Policy(message.seq, message.arrays)
        now = time.monotonic()
        if now - max(self._last_heard, self._opened) > REOPEN_AFTER:
            self.reconnect()
        if self._cursor > self._acked and now - self._last_progress > self._resend_after:
            self._cursor = self._acked  # go back: something after `acked` did not arrive
            self._last_progress = now
        self._transmit()
        if now - self._last_sent > self._heartbeat:
            self._heartbeat_now()
        return newer

    def _check_session(self, message: wire.Message) -> None:
        """Take ``message`` only if it is addressed to this session and newer than anything
        taken, from the learner heard or from a newer one (which answers a newer message of
        ours than any the old one did); a MessageError otherwise (a replay)."""
        learner = message.session
        if message.to != self._session:
            self.replays += 1
            raise MessageError("a message for another robot session")
        if learner == self._learner:
            if message.n <= self._learner_n:
                self.replays += 1
                raise StaleMessage(f"replayed message {message.n} of learner {learner}")
        elif not learner or learner in self._retired or message.echo <= self._echo:
            self.replays += 1
            raise MessageError(f"stale message of learner {learner}")
        elif self._learner is not None:
            self._retired.append(self._learner)
        self._learner, self._learner_n = learner, message.n
        self._echo = max(self._echo, message.echo)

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
        while (self._learner is not None and self._hello_acked and self._cursor < self._next_seq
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
        self._n += 1
        frame = wire.encode(self._key, type_, seq, arrays, meta, session=self._session,
                            to=self._learner or "", n=self._n, echo=self._learner_n)[0]
        try:
            self._socket.send(frame, zmq.NOBLOCK)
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
