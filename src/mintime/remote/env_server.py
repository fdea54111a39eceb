"""`--mode remote` (ReLoD's remote-only): a thin env server on the robot's computer.

    robot's computer:  mintime env-server --listen tcp://0.0.0.0:5556 --token SECRET
    workstation:       mintime train --env ENV --mode remote --remote tcp://ROBOT:5556 \\
                           --token SECRET ...

The robot's computer runs only the GoalEnv (physics or the robot's driver, and the goal
test); the workstation runs everything else: the formulation (rewards, time limit, reset
penalty), the actor, the learner (in its own process, as `--mode async`) and the run
directory. Each `reset` / `step` is one signed request and one reply on the wire of
`mintime.remote.wire` (types `call` and `reply`); observations travel as raw arrays (pixels as
uint8), the info's scalars in the header.

Both ends bind every message to a session: the client first says ``hello`` (answered with the
server's random session id), then each call names the server's session and the client's
(its random client id), and the server takes a call only if its number is not below the last
one of that client (a replayed old call is refused, never executed again) and not from a
client replaced by a newer one. A request that gets no reply within `RESEND_AFTER` s is sent again
with the same number, and the server answers a repeat from its cache instead of stepping
twice, so a dropped link costs time but never a double step. After `CALL_TIMEOUT` s without an
answer the client raises `TransportError` (one line on stderr, exit status 2; the last
checkpoint is kept).

The env's state stays on the robot's computer: a remote env cannot be restored exactly, so a
resumed run starts with a reset (as a physical robot does).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import traceback
from collections import deque
from typing import Any

import numpy as np
import zmq

from mintime.envs.base import GoalEnv
from mintime.errors import UserError
from mintime.remote import wire
from mintime.remote.sockets import (
    NOT_ONE_FRAME,
    bind,
    count_rejection,
    recv_message,
    socket_options,
)
from mintime.remote.spaces import from_json_bytes, json_bytes, space_from_dict, space_to_dict
from mintime.remote.wire import CALL, REPLY, MessageError, TransportError, token_from
from mintime.runtime import one_line, stop_signals

RESEND_AFTER = 1.0
CALL_TIMEOUT = 10.0
METHODS = ("hello", "make", "reset", "step", "close")
#: Clients remembered as replaced (their calls, replayed, are refused).
MAX_RETIRED = 64


def obs_arrays(obs: Any) -> dict[str, np.ndarray]:
    if isinstance(obs, dict):
        return {f"obs.{k}": np.asarray(v) for k, v in obs.items()}
    return {"obs": np.asarray(obs)}


def obs_from_arrays(arrays: dict[str, np.ndarray]) -> Any:
    if "obs" in arrays:
        return arrays["obs"]
    return {name[4:]: a for name, a in arrays.items() if name.startswith("obs.")}


def info_meta(info: dict[str, Any]) -> dict[str, Any]:
    """The info's scalars (goal_reached, goal_distance, ...), at most `MAX_META_ITEMS`."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        if isinstance(value, bool | np.bool_):
            out[key] = bool(value)
        elif isinstance(value, int | float | np.integer | np.floating):
            out[key] = float(value) if isinstance(value, float | np.floating) else int(value)
        if len(out) == wire.MAX_META_ITEMS - 2:
            break
    return out


class EnvServer:
    """Serves one GoalEnv at a time to the client that last asked to `make` it."""

    def __init__(self, listen: str, token: str, quiet: bool = False) -> None:
        self._key = wire.token_key(token)
        self.quiet = quiet
        self.env: GoalEnv | None = None
        self._session = os.urandom(8).hex()
        self._client: str | None = None
        self._retired: deque[str] = deque(maxlen=MAX_RETIRED)
        self._last: tuple[str, int, bytes] | None = None  # (client, number, reply frame)
        self._rejections: dict[bytes, int] = {}
        self.requests = 0
        self.replays = 0
        """Calls refused as replayed (an old number, or a replaced client's)."""
        self._stop: int | None = None
        self._socket = zmq.Context.instance().socket(zmq.ROUTER)
        socket_options(self._socket, wire.DEFAULT_MAX_MESSAGE_BYTES, self._key, server=True)
        self.address = bind(self._socket, listen)

    def serve(self) -> int:
        if not self.quiet:
            print(f"env-server: listening on {self.address}", file=sys.stderr, flush=True)
        try:
            with stop_signals(self._on_signal):
                while self._stop is None:
                    if self._socket.poll(100, zmq.POLLIN):
                        self._handle(*recv_message(self._socket, routed=True))
        finally:
            if self.env is not None:
                self.env.close()
            self._socket.close()
        return 0

    def _handle(self, peer: bytes, frame: memoryview | None) -> None:
        try:
            if frame is None:
                raise MessageError(NOT_ONE_FRAME)
            message = wire.decode(self._key, frame, wire.DEFAULT_MAX_MESSAGE_BYTES,
                                  frozenset([CALL]))
            client, method = message.meta.get("client"), message.meta.get("method")
            if not isinstance(client, str) or not client or method not in METHODS:
                raise MessageError(f"a call names a client and one of {', '.join(METHODS)}")
            if method == "hello":  # (changes nothing: tells the client this server's session)
                self._reply(peer, self._seal(client, message.seq, {}, {}))
                return
            self._check_session(client, method, message)
        except MessageError as e:
            count_rejection(self._rejections, peer, e)
            return
        if self._last is not None and self._last[:2] == (client, message.seq):
            self._reply(peer, self._last[2])  # a resent request: the same answer, no new step
            return
        try:
            arrays, meta = self._call(client, method, message)
        except (UserError, ValueError, MessageError) as error:
            arrays, meta = {}, {"error": str(error)[:2000]}
        except Exception as error:  # the env failed: tell the client, keep serving
            traceback.print_exc(file=sys.stderr)
            arrays, meta = {}, {"error": one_line(error, with_type=True)[:2000]}
        frame = self._seal(client, message.seq, arrays, meta)
        self._last = (client, message.seq, frame)
        self.requests += 1
        self._reply(peer, frame)

    def _check_session(self, client: str, method: str, message: wire.Message) -> None:
        """A MessageError unless the call is of this server's session and new (or the resend
        of the last one): a replayed call is refused, never executed twice."""
        if message.to != self._session:
            raise MessageError("a call for another env-server session (say hello first)")
        if client in self._retired:
            self.replays += 1
            raise MessageError(f"a call of replaced client {client}")
        last = self._last[1] if self._last is not None and self._last[0] == client else 0
        if message.seq < last:
            self.replays += 1
            raise MessageError(f"replayed call {message.seq} of client {client} (now {last})")
        if method == "make" and self._client not in (None, client):
            self._retired.append(self._client)  # a new client takes over the env

    def _seal(self, client: str, seq: int, arrays: dict[str, np.ndarray],
              meta: dict[str, Any]) -> bytes:
        return wire.encode(self._key, REPLY, seq, arrays, meta, session=self._session,
                           to=client, n=seq, echo=seq)[0]

    def _call(self, client: str, method: str, message: wire.Message
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        if method == "make":
            from mintime.registry import make_goal_env

            request = from_json_bytes(message.arrays.get("request", np.zeros(0, np.uint8)))
            if self.env is not None:
                self.env.close()
                self.env = None
            self.env = make_goal_env(str(request["env"]), request.get("seed"),
                                     **dict(request.get("options", {})))
            self._client = client
            spaces = {"observation": space_to_dict(self.env.observation_space),
                      "action": space_to_dict(self.env.action_space)}
            if not self.quiet:
                print(f"env-server: serving {request['env']} to client {client}",
                      file=sys.stderr, flush=True)
            return {"spaces": json_bytes(spaces)}, {}
        if self.env is None or client != self._client:
            raise MessageError("no env made for this client (call make first)")
        if method == "reset":
            seed = message.meta.get("seed")
            options = {"keep_goal": True} if message.meta.get("keep_goal") else None
            seed = seed if type(seed) is int and seed >= 0 else None
            obs, info = self.env.reset(seed=seed, options=options)
            return obs_arrays(obs), info_meta(info)
        if method == "step":
            action = message.arrays.get("action")
            space = self.env.action_space
            if action is None or action.shape != space.shape or action.dtype.kind != "f":
                raise MessageError(f"a step needs a float action of shape {space.shape}")
            obs, _, _, _, info = self.env.step(action)
            return obs_arrays(obs), info_meta(info)
        self.env.close()
        self.env = None
        return {}, {}

    def _reply(self, peer: bytes, frame: bytes) -> None:
        with contextlib.suppress(zmq.Again):
            self._socket.send_multipart([peer, frame], zmq.NOBLOCK)

    def _on_signal(self, signum: int) -> None:
        self._stop = signum


class RemoteGoalEnv(GoalEnv):
    """The GoalEnv of an env server, on the workstation: each reset and step is one call."""

    def __init__(self, address: str, token: str, env_id: str, env_options: dict[str, Any],
                 seed: int | None = None, call_timeout: float = CALL_TIMEOUT) -> None:
        self._key = wire.token_key(token)
        self._address = address
        self._call_timeout = call_timeout
        self._client = os.urandom(8).hex()  # also this client's session id
        self._server = ""  # the server's session, from its answer to hello
        self._seq = 0
        self._socket: zmq.Socket | None = None
        self._open()
        self._info: dict[str, Any] = {"goal_reached": False, "goal_distance": 1.0}
        self.needs_reset = False
        self.calls = 0
        self.resends = 0
        self._server = self._call("hello").session
        reply = self._call("make", {"request": json_bytes(
            {"env": env_id, "options": env_options, "seed": seed})})
        spaces = from_json_bytes(reply.arrays["spaces"])
        self.observation_space = space_from_dict(spaces["observation"])
        self.action_space = space_from_dict(spaces["action"])

    def _open(self) -> None:
        if self._socket is not None:
            self._socket.close()
        self._socket = zmq.Context.instance().socket(zmq.DEALER)
        socket_options(self._socket, wire.DEFAULT_MAX_MESSAGE_BYTES, self._key, server=False)
        try:
            self._socket.connect(self._address)
        except zmq.ZMQError as e:
            raise UserError(f"cannot connect to {self._address}: {e}") from None

    def _call(self, method: str, arrays: dict[str, np.ndarray] | None = None,
              **meta: Any) -> wire.Message:
        self._seq += 1
        frames = wire.encode(self._key, CALL, self._seq, arrays,
                             {"client": self._client, "method": method, **meta},
                             session=self._client, to=self._server, n=self._seq)
        deadline = time.monotonic() + self._call_timeout
        while time.monotonic() < deadline:
            self._socket.send_multipart(frames)
            resend = time.monotonic() + RESEND_AFTER
            while (wait := min(resend, deadline) - time.monotonic()) > 0:
                if not self._socket.poll(int(wait * 1000) + 1, zmq.POLLIN):
                    continue
                try:
                    reply = wire.decode(self._key, self._socket.recv_multipart(),
                                        wire.DEFAULT_MAX_MESSAGE_BYTES, frozenset([REPLY]))
                except MessageError:
                    continue
                if reply.seq != self._seq or reply.to != self._client or (
                        self._server and reply.session != self._server):
                    continue  # the answer to an earlier, resent request (or a replay)
                self.calls += 1
                if "error" in reply.meta:
                    raise UserError(f"env server at {self._address}: {reply.meta['error']}")
                return reply
            self.resends += 1
            self._open()  # a fresh connection, in case the old one is dead
        raise TransportError(f"the env server at {self._address} did not answer {method!r} "
                             f"within {self._call_timeout:g} s")

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        keep = bool(options) and bool(options.get("keep_goal"))
        reply = self._call("reset", seed=-1 if seed is None else int(seed), keep_goal=keep)
        self._info = dict(reply.meta)
        self.needs_reset = False
        return obs_from_arrays(reply.arrays), dict(self._info)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self.needs_reset:
            raise RuntimeError("a remote env resumed from a checkpoint must be reset first")
        action = np.asarray(action, dtype=np.float32).reshape(self.action_space.shape)
        reply = self._call("step", {"action": action})
        self._info = dict(reply.meta)
        return obs_from_arrays(reply.arrays), 0.0, False, False, dict(self._info)

    def goal_reached(self) -> bool:
        return bool(self._info.get("goal_reached", False))

    def goal_distance(self) -> float:
        return float(self._info.get("goal_distance", 1.0))

    def get_state(self) -> dict[str, Any]:
        return {"remote": self._address}  # the state stays on the robot's computer

    def set_state(self, state: dict[str, Any]) -> None:
        del state
        self.needs_reset = True

    def close(self) -> None:
        if self._socket is None:
            return
        with contextlib.suppress(TransportError, UserError):
            self._call_timeout = min(self._call_timeout, 2.0)
            self._call("close")
        self._socket.close()
        self._socket = None


def make_remote(config: Any, token: str, seed: int) -> Any:
    """The run's task with its GoalEnv on the env server and its formulation here."""
    from mintime.registry import get_formulation, split_options

    env_options, formulation_options = split_options(config.env, config.formulation,
                                                     config.env_options())
    env = RemoteGoalEnv(config.remote, token, config.env, env_options, seed)
    return get_formulation(config.formulation)(env, **formulation_options)


def add_arguments(parser: Any) -> None:
    parser.add_argument("--listen", required=True, metavar="ADDRESS",
                        help="where to listen, e.g. tcp://0.0.0.0:5556")
    parser.add_argument("--token", metavar="SECRET",
                        help="the shared token (default: the MINTIME_TOKEN environment variable)")
    parser.add_argument("--quiet", action="store_true")


def command(args: Any) -> int:
    return EnvServer(args.listen, token_from(args), args.quiet).serve()
