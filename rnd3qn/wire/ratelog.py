"""Log lines rate-limited per reason, so that a flood of bad input cannot flood the log.

The first line of each reason is written in full; later ones of the same reason are only
counted, and the count goes out (`... 812 more 'malformed' in the last 10 s`) with the next line
of that reason once `interval` seconds have passed since the last one written, or at `flush()`.
Whoever counts drops keeps its own counters (`wire.codec.DropCounter` counts every message);
this only decides what reaches the log. Thread-safe: Zenoh callbacks run on its threads.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

DEFAULT_INTERVAL = 10.0
"""Seconds between two lines of one reason."""


class RateLimitedLog:
    """`emit(text)` at most once per `interval` s per reason, with the count of the ones held back.

    Args:
        emit: writes one line (a logger method, `print` to stderr, a node's own log function).
        interval: seconds between two lines of one reason.
        clock: monotonic seconds (a test may pass its own).
    """

    def __init__(
        self,
        emit: Callable[[str], None],
        interval: float = DEFAULT_INTERVAL,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.emit, self.interval, self.clock = emit, interval, clock
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def __call__(self, reason: str, text: str) -> bool:
        """Log `text` under `reason` unless one was logged less than `interval` s ago (then it
        is counted). Returns whether it was written."""
        now = self.clock()
        with self._lock:
            last = self._last.get(reason)
            if last is not None and now - last < self.interval:
                self._held[reason] = self._held.get(reason, 0) + 1
                return False
            self._last[reason] = now
            held = self._held.pop(reason, 0)
        if held and last is not None:
            text = f"{text} ({held} more '{reason}' in the last {now - last:.0f} s)"
        self.emit(text)
        return True

    def flush(self) -> None:
        """Write the counts still held back (at shutdown)."""
        with self._lock:
            held, self._held = self._held, {}
        for reason, count in sorted(held.items()):
            self.emit(f"{count} more '{reason}' not logged one by one")
