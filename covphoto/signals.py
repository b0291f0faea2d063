"""Turn a process's stop signals into a :class:`threading.Event`, safely (a leaf module, for the commands).

A signal handler runs in the main thread between two bytecodes, possibly inside ``Event.wait`` on the very
event it would set, with the event's (non-reentrant) lock held: ``event.set()`` in the handler then waits
for that lock forever.  ``covphoto sim`` hung so, once in a few hundred SIGHUPs.  Here the handler only
puts the signal's name on a :class:`queue.SimpleQueue` (its ``put`` is reentrant, made for such callers) and
a watcher thread sets the event.
"""

from __future__ import annotations

import contextlib
import queue
import signal
import threading
from collections.abc import Callable, Iterable, Iterator

#: What a terminal, a service manager or a closing SSH session sends to stop a process.
STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None
)


@contextlib.contextmanager
def event_on_signals(
    stop: threading.Event,
    signals: Iterable[signal.Signals] = STOP_SIGNALS,
    on_signal: Callable[[str], None] | None = None,
) -> Iterator[list[str]]:
    """Within the block, each of ``signals`` sets ``stop`` instead of its default action.

    Parameters
    ----------
    stop : threading.Event
        Set (from a watcher thread, never from the handler) when one of ``signals`` arrives.
    signals : iterable of signal.Signals
        The signals to catch; SIGINT, SIGTERM and SIGHUP by default.
    on_signal : callable, optional
        Called with the signal's name (``"SIGHUP"``) in the watcher thread before ``stop`` is set, for each
        signal received: where a command says what it is doing about it.

    Yields
    ------
    list of str
        The names of the signals received, in order (appended before ``stop`` is set).

    Notes
    -----
    Signal dispositions can only change on the main thread: called from another, this catches nothing and
    yields an empty list.  The previous handlers are put back on exit.
    """
    received: list[str] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return
    names: queue.SimpleQueue[str | None] = queue.SimpleQueue()

    def handler(signum: int, _frame: object) -> None:
        names.put(signal.Signals(signum).name)

    def watch() -> None:
        while (name := names.get()) is not None:
            received.append(name)
            if on_signal is not None:
                on_signal(name)
            stop.set()

    watcher = threading.Thread(target=watch, name="stop signals", daemon=True)
    watcher.start()
    old = {s: signal.signal(s, handler) for s in signals}
    try:
        yield received
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        names.put(None)
        watcher.join()
