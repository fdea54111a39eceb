"""The few places mintime touches process-wide state: signal handlers, torch's settings, and
how an exception becomes one line for the user.

Library code calls these only where it owns the process (the CLI's commands, a learner or
sweep worker process it spawned); nothing here runs at import time.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

#: The signals that ask a run to stop cleanly (checkpoint, then exit).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stop_signals(handler: Callable[[int], Any]) -> Iterator[bool]:
    """Call `handler(signum)` on SIGINT / SIGTERM while the block runs, then put the previous
    handlers back. Outside the main thread Python allows no handlers: nothing is installed
    and the block gets False."""
    if threading.current_thread() is not threading.main_thread():
        yield False
        return

    def on_signal(signum: int, frame: Any) -> None:
        del frame
        handler(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in STOP_SIGNALS}
    try:
        yield True
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def ignore_stop_signals() -> None:
    """For a helper process whose parent decides when it stops (the terminal's Ctrl-C
    reaches the whole process group)."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)


def configure_torch(threads: int | None = None, flush_denormal: bool = True) -> None:
    """torch's intra-op threads (None: leave torch's default) and subnormal flushing.

    Subnormal floats (Adam moments of dead ReLU units) slow CPU matmuls up to 1.7x after a
    few hundred updates; flushing them is on by default. Call it before any parallel op so
    that the worker threads inherit it.
    """
    import torch

    torch.set_flush_denormal(flush_denormal)
    if threads is not None:
        torch.set_num_threads(threads)


def one_line(error: BaseException, with_type: bool = False) -> str:
    """An exception as one line for the user: the first line of its message (its type's name
    when it has none); `with_type` puts the type's name in front, for errors that are not the
    user's (a driver's, a worker's)."""
    text = (str(error).strip().splitlines() or [""])[0].strip()
    if not text:
        return type(error).__name__
    return f"{type(error).__name__}: {text}" if with_type else text
