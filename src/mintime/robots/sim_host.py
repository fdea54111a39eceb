"""A simulated robot hosted outside the task's process: its SDK stand-in served on loopback.

The kill tests (tests/test_robot_kill.py, the mobile robots' too) SIGKILL the process running
a task and then look at the device. So the simulated world must live elsewhere (here: threads
of the test process), run on the wall clock, and be reachable by an address the task's
``robot`` option takes.

Host side::

    host = SimHost(world)            # any object; served as the root handle
    host.start()                     # binds 127.0.0.1 on a free port, starts the threads
    host.address                     # "simhost://127.0.0.1:PORT" (give it as robot=...)
    with host.lock: world.qd         # read the world consistently (calls hold the same lock)
    host.connections                 # the number of open client connections
    host.close()                     # idempotent; also a context manager (start / close)

Hooks the world may define (duck-typed, all optional):

- ``world.tick(now)``: called every `tick` seconds (default 2 ms) with ``time.monotonic()``,
  under `lock`: the wall clock (integrate the motion up to `now`, apply a controller timeout
  at its deadline: a world should compute such times from `now`, not assume it is called on
  time, so that a busy machine delays the check, not the modelled stop);
- ``world.disconnected(connection)``: a client connection (an int id) closed (the process
  died or closed it), under `lock`;
- `current_connection()` (this module) gives, inside a served call, the id of the connection
  making it (e.g. to remember which connection started a controller).

Client side (in the task's process)::

    is_address("simhost://127.0.0.1:PORT") -> True
    root = connect(address)          # a Remote of the world (one socket per call of connect)
    sdk = root.sdk()                 # attribute access and calls go over the socket
    close_remote(root)               # closes its socket (any Remote of that connection)

A `Remote` stands for an object on the host: ``remote.name`` fetches the attribute (a plain
value, or a method / another Remote), ``remote(...)`` and ``remote.method(...)`` call it,
``bool(remote)`` asks the host. Arguments and results are plain data only (JSON: numbers,
strings, lists, dicts, None; NumPy arrays as dtype + shape + base64 bytes; dataclass instances
as read-only snapshots of their fields with the host's ``bool()``; any other object as a
handle, a Remote). Never pickle: nothing received is executed. An exception raised on the host
is raised in the client as the builtin exception of the same name when there is one (else a
RuntimeError), with the host's message; a lost connection raises ConnectionError.

Per-robot logic lives in the worlds (ur5_sim, franka_sim, vector_sim), not here. Frames are
length-prefixed (4 bytes, big-endian) UTF-8 JSON objects, at most `MAX_FRAME` bytes.
"""

from __future__ import annotations

import base64
import builtins
import contextlib
import dataclasses
import itertools
import json
import socket
import struct
import threading
import time
import types
from typing import Any

import numpy as np

#: The prefix of a sim host's address (``robot=simhost://127.0.0.1:PORT``).
SCHEME = "simhost://"
#: The largest frame either side accepts (a camera image fits easily).
MAX_FRAME = 64 * 1024 * 1024
_HEADER = struct.Struct(">I")
_local = threading.local()


def is_address(robot: Any) -> bool:
    """Whether `robot` (a task's ``robot`` option) names a sim host."""
    return isinstance(robot, str) and robot.strip().startswith(SCHEME)


def current_connection() -> int | None:
    """Inside a call served by a SimHost: the id of the connection making it."""
    return getattr(_local, "connection", None)


def _send(sock: socket.socket, message: Any) -> None:
    data = json.dumps(message, separators=(",", ":")).encode()
    sock.sendall(_HEADER.pack(len(data)) + data)


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _recv(sock: socket.socket) -> Any:
    """The next message, or None at EOF."""
    header = _recv_exact(sock, _HEADER.size)
    if header is None:
        return None
    (size,) = _HEADER.unpack(header)
    if size > MAX_FRAME:
        raise ConnectionError(f"sim host: a frame of {size} bytes is over the limit")
    data = _recv_exact(sock, size)
    if data is None:
        return None
    return json.loads(data)


class SimHost:
    """Serves `world` on 127.0.0.1 (see the module docstring). `tick`: the wall-clock period
    of ``world.tick(now)`` (s); `port`: 0 picks a free one."""

    def __init__(self, world: Any, *, tick: float = 0.002, host: str = "127.0.0.1",
                 port: int = 0) -> None:
        self.world = world
        self.tick = float(tick)
        self.lock = threading.RLock()
        self._bind = (host, int(port))
        self._server: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._clients: dict[int, socket.socket] = {}
        self._handles: dict[int, Any] = {0: world}
        self._ids: dict[int, int] = {id(world): 0}
        self._next_handle = itertools.count(1)
        self._next_connection = itertools.count(1)
        self._closed = threading.Event()
        self.address = ""

    # -- life --------------------------------------------------------------------------------
    def start(self) -> SimHost:
        if self._server is not None:
            return self
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(self._bind)
        server.listen(8)
        self._server = server
        host, port = server.getsockname()[:2]
        self.address = f"{SCHEME}{host}:{port}"
        for target, name in ((self._accept, "sim host accept"), (self._ticker, "sim host tick")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def close(self) -> None:
        """Stop serving (closes every connection and joins the threads); idempotent."""
        if self._closed.is_set():
            return
        self._closed.set()
        if self._server is not None:
            with contextlib.suppress(OSError):
                self._server.shutdown(socket.SHUT_RDWR)
            self._server.close()
        with self.lock:
            clients = list(self._clients.values())
        for sock in clients:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)

    def __enter__(self) -> SimHost:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def connections(self) -> int:
        with self.lock:
            return len(self._clients)

    # -- threads -----------------------------------------------------------------------------
    def _ticker(self) -> None:
        tick = getattr(self.world, "tick", None)
        if tick is None:
            return
        while not self._closed.wait(self.tick):
            with self.lock:
                tick(time.monotonic())

    def _accept(self) -> None:
        assert self._server is not None
        while not self._closed.is_set():
            try:
                sock, _ = self._server.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            connection = next(self._next_connection)
            with self.lock:
                self._clients[connection] = sock
            thread = threading.Thread(target=self._serve, args=(sock, connection),
                                      name=f"sim host connection {connection}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def _serve(self, sock: socket.socket, connection: int) -> None:
        try:
            while True:
                try:
                    request = _recv(sock)
                except (OSError, ValueError):
                    return
                if request is None:
                    return
                reply = self._answer(request, connection)
                try:
                    _send(sock, reply)
                except OSError:
                    return
        finally:
            sock.close()
            with self.lock:
                self._clients.pop(connection, None)
                hook = getattr(self.world, "disconnected", None)
                if hook is not None and not self._closed.is_set():
                    hook(connection)

    def _answer(self, request: Any, connection: int) -> dict[str, Any]:
        with self.lock:
            _local.connection = connection
            try:
                target = self._handles[int(request["h"])]
                op = request["op"]
                if op == "get":
                    value = getattr(target, str(request["a"]))
                    if callable(value) and not isinstance(value, type):
                        return {"ok": {"$": "m"}}
                    return {"ok": self._encode(value)}
                if op == "call":
                    name = request.get("a")
                    fn = target if name is None else getattr(target, str(name))
                    args = [self._decode(a) for a in request.get("args", [])]
                    kwargs = {str(k): self._decode(v) for k, v in request.get("kw", {}).items()}
                    return {"ok": self._encode(fn(*args, **kwargs))}
                if op == "bool":
                    return {"ok": bool(target)}
                raise ValueError(f"sim host: unknown operation {op!r}")
            except Exception as error:  # the client raises it; the host keeps serving
                return {"err": [type(error).__name__, str(error)]}
            finally:
                _local.connection = None

    # -- plain data --------------------------------------------------------------------------
    def _handle(self, obj: Any) -> dict[str, Any]:
        key = id(obj)
        if key not in self._ids or self._handles.get(self._ids[key]) is not obj:
            handle = next(self._next_handle)
            self._ids[key] = handle
            self._handles[handle] = obj
        return {"$": "h", "id": self._ids[key]}

    def _encode(self, value: Any) -> Any:
        return encode(value, self._handle)

    def _decode(self, value: Any) -> Any:
        return decode(value, lambda handle: self._handles[int(handle)])


def encode(value: Any, handle: Any) -> Any:
    """`value` as plain JSON data; objects that are not data become ``handle(obj)``."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        array = np.ascontiguousarray(value)
        return {"$": "nd", "t": array.dtype.str, "s": list(array.shape),
                "b": base64.b64encode(array.tobytes()).decode("ascii")}
    if isinstance(value, list | tuple):
        return [encode(v, handle) for v in value]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {"$": "map", "v": {k: encode(v, handle) for k, v in value.items()}}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: encode(getattr(value, f.name), handle)
                  for f in dataclasses.fields(value)}
        return {"$": "dc", "n": type(value).__name__, "f": fields, "b": bool(value)}
    if isinstance(value, Remote):
        return {"$": "h", "id": value._handle}
    return handle(value)


def decode(value: Any, resolve: Any) -> Any:
    """The inverse of `encode`: handles become ``resolve(id)``."""
    if isinstance(value, list):
        return [decode(v, resolve) for v in value]
    if not isinstance(value, dict):
        return value
    kind = value.get("$")
    if kind == "nd":
        data = base64.b64decode(value["b"])
        return np.frombuffer(data, dtype=np.dtype(value["t"])).reshape(value["s"]).copy()
    if kind == "map":
        return {k: decode(v, resolve) for k, v in value["v"].items()}
    if kind == "dc":
        return Snapshot(value["n"], {k: decode(v, resolve) for k, v in value["f"].items()},
                        bool(value["b"]))
    if kind == "h":
        return resolve(value["id"])
    if kind == "m":
        return value
    raise ValueError(f"sim host: unknown value kind {kind!r}")


class Snapshot(types.SimpleNamespace):
    """A dataclass instance from the host: its fields as attributes, and its ``bool()``."""

    def __init__(self, name: str, fields: dict[str, Any], truth: bool) -> None:
        super().__init__(**fields)
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_truth", truth)

    def __bool__(self) -> bool:
        return self._truth

    def __repr__(self) -> str:
        return f"{self._name}(snapshot)"


class _Client:
    """One socket to a SimHost; calls are serialised (one request, one reply)."""

    def __init__(self, host: str, port: int, timeout: float) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(None)
        self.lock = threading.Lock()

    def request(self, message: dict[str, Any]) -> Any:
        with self.lock:
            try:
                _send(self.sock, message)
                reply = _recv(self.sock)
            except OSError as error:
                raise ConnectionError(f"sim host connection lost: {error}") from None
        if reply is None:
            raise ConnectionError("sim host connection lost")
        if "err" in reply:
            name, text = reply["err"]
            kind = getattr(builtins, str(name), None)
            if not (isinstance(kind, type) and issubclass(kind, Exception)):
                kind = RuntimeError
            raise kind(text)
        return decode(reply["ok"], lambda handle: Remote(self, int(handle)))

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


class Remote:
    """An object on a SimHost (see the module docstring)."""

    def __init__(self, client: _Client, handle: int) -> None:
        object.__setattr__(self, "_client", client)
        object.__setattr__(self, "_handle", handle)
        object.__setattr__(self, "_methods", {})

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        methods = self._methods
        if name in methods:
            return methods[name]
        value = self._client.request({"op": "get", "h": self._handle, "a": name})
        if isinstance(value, dict) and value.get("$") == "m":
            def method(*args: Any, **kwargs: Any) -> Any:
                return self._call(name, args, kwargs)
            methods[name] = method
            return method
        return value

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("a Remote is read-only")

    def _call(self, name: str | None, args: Any, kwargs: Any) -> Any:
        return self._client.request({
            "op": "call", "h": self._handle, "a": name,
            "args": [encode(a, _no_handle) for a in args],
            "kw": {k: encode(v, _no_handle) for k, v in kwargs.items()}})

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self._call(None, args, kwargs)

    def __bool__(self) -> bool:
        return bool(self._client.request({"op": "bool", "h": self._handle}))

    def __repr__(self) -> str:
        return f"Remote(handle {self._handle})"



def close_remote(remote: Remote) -> None:
    """Close `remote`'s connection (every Remote of it stops working)."""
    remote._client.close()


def _no_handle(value: Any) -> Any:
    raise TypeError(f"sim host: cannot send {type(value).__name__} (plain data and Remotes "
                    f"only)")


def parse_address(address: str) -> tuple[str, int]:
    """(host, port) of ``simhost://HOST:PORT``; a ValueError otherwise."""
    text = address.strip()
    if not text.startswith(SCHEME):
        raise ValueError(f"not a sim host address: {address!r}")
    host, _, port = text[len(SCHEME):].rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"a sim host address is simhost://HOST:PORT, got {address!r}")
    return host, int(port)


def connect(address: str, timeout: float = 5.0) -> Remote:
    """The world served at `address` (a Remote, on a new connection); ConnectionError (an
    OSError) when nothing listens there."""
    host, port = parse_address(address)
    return Remote(_Client(host, port, timeout), 0)
