"""Injected time: logic asks a clock for ``now()`` and ``sleep()``, so tests can control it."""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    """What mission logic needs of time."""

    def now(self) -> float:
        """Seconds on a monotonic scale."""

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` (may return early if the clock is stopped)."""


class MonotonicClock:
    """The real clock: :func:`time.monotonic`, interruptible sleep."""

    def __init__(self) -> None:
        self._wake = threading.Event()

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def unix(self) -> float:
        """Wall-clock time (for logs and JSON)."""
        return time.time()


def wait_until(clock: Clock, predicate, timeout: float, poll: float = 0.02) -> bool:
    """Poll ``predicate()`` until true or ``timeout`` seconds pass; returns its last value."""
    deadline = clock.now() + timeout
    while True:
        if predicate():
            return True
        if clock.now() >= deadline:
            return bool(predicate())
        clock.sleep(poll)
