"""Ctrl-C and SIGTERM held back for the length of a block, then delivered.

``scenecl`` turns both into ``KeyboardInterrupt`` (a clean stop: the runs marked KILLED, a rerun
resumes). Raised inside a tracking store's client, it can be lost: SQLAlchemy's connection pool
catches ``BaseException`` while it returns a connection, logs the traceback and goes on, so the
run would carry on after being told to stop. Tracking calls therefore run inside
:func:`deferred_interrupts`; a signal received meanwhile goes to its handler when the call
returns.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold SIGINT and SIGTERM during the block; the first one received is raised again, to its
    own handler, when the block ends (handlers can be set in the main thread only: elsewhere
    the block runs as it is)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: received.append(signum))
                for s in SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if received:
            signal.raise_signal(received[0])  # its handler runs now, in this thread
