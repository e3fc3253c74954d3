"""Stopping a process on SIGINT / SIGTERM without a lock in the signal handler.

:class:`StopFlag` is set by either signal (or :meth:`StopFlag.set`); :meth:`StopFlag.wait`
returns as soon as it is set. The handler only writes a byte to a pipe, which is safe at any
point of the program: a handler that set a ``threading.Event`` takes the Event's lock, and
when the signal lands while the main thread itself holds that lock (inside ``Event.wait``,
between waking and returning) the handler waits for it forever and the process hangs instead
of stopping. Waiting is a ``select`` on the pipe, from any thread, without busy waiting.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
from typing import Any


class StopFlag:
    """Set by SIGINT/SIGTERM once :meth:`install` ran (main thread), or by :meth:`set`;
    ``signal`` is the number of the signal that set it (None: none)."""

    def __init__(self) -> None:
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        self._set = False
        self.signal: int | None = None

    def install(self) -> None:
        """Handle SIGINT and SIGTERM (main thread only)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum: int, _frame: Any) -> None:
        self.signal = signum
        self.set()

    def set(self) -> None:
        """Stop: every :meth:`wait` returns True from now on."""
        self._set = True
        with contextlib.suppress(OSError):  # a full pipe is readable already
            os.write(self._write, b"\0")

    @property
    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s; True if stopped."""
        if not self._set:
            select.select([self._read], [], [], max(0.0, timeout))
        return self._set

    def __del__(self) -> None:
        for fd in (self._read, self._write):
            with contextlib.suppress(OSError):
                os.close(fd)
