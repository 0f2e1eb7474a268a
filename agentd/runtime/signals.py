"""SIGTERM and SIGINT as a :class:`threading.Event`, without the deadlock.

A signal handler runs in the main thread, between two bytecodes of whatever it was doing.
If that was ``event.wait()``, the main thread may hold the event's internal lock at that
moment, and a handler that calls ``event.set()`` waits for that same lock forever. This
was seen: a daemon stuck in ``Event.set`` from its SIGTERM handler, inside its own
``stop.wait()``, until it was SIGKILLed 15 s later (about one daemon in sixty).

So the handler here only writes one byte to a pipe, which takes no lock of Python's; a
helper thread reads it, sets the event and runs the optional ``then`` callback.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["StopSignals"]

log = logging.getLogger("agentd.signals")

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopSignals:
    """While active (in the main thread only; elsewhere it does nothing), SIGTERM and SIGINT
    set ``event`` and then call ``then()`` (from a helper thread). With ``once``, the
    signals after the first are ignored, to the end of the process, so that a landing is
    not cut short by a second one (systemd escalates to SIGKILL by itself)."""

    def __init__(self, event: threading.Event, *, once: bool = False, then: Callable[[], None] | None = None):
        self._event = event
        self._once = once
        self._then = then
        self._old: dict[int, Any] = {}
        self._pipe: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self.received = False  #: a signal came

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is not threading.main_thread():
            return self
        self._pipe = os.pipe()
        self._thread = threading.Thread(target=self._relay, args=(self._pipe[0],), name="stop-signals", daemon=True)
        self._thread.start()
        for sig in SIGNALS:
            self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():  # once a signal came, `once` keeps ignoring them to the exit
            signal.signal(sig, signal.SIG_IGN if (self._once and self.received) else old)
        self._old.clear()
        if self._pipe is not None:
            r, w = self._pipe
            self._pipe = None
            os.close(w)  # the relay reads end-of-file and returns
            if self._thread is not None:
                self._thread.join(timeout=1.0)
            os.close(r)

    def _handler(self, signum, _frame) -> None:
        # no locks in here: the main thread may be holding the event's
        self.received = True
        if self._once:
            for sig in SIGNALS:
                signal.signal(sig, signal.SIG_IGN)
        pipe = self._pipe
        if pipe is not None:
            try:
                os.write(pipe[1], b"\0")
            except OSError:
                pass

    def _relay(self, r: int) -> None:
        while True:
            try:
                got = os.read(r, 1)
            except OSError:
                return
            if not got:
                return
            self._event.set()
            if self._then is not None:
                try:
                    self._then()
                except Exception:  # the stop itself has happened; say what failed after it
                    log.exception("after the stop signal")
