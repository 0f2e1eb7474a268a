"""Python's cyclic garbage collector, run where a tick has time to spare.

CPython collects reference cycles when the count of new container objects trips a
threshold, wherever the program happens to be: in a daemon, most often in the middle of a
tick. A young-generation pass costs a daemon about 0.2 ms of CPU, a middle-generation pass
2-4 ms (measured in the daemons of ``make demo``'s fleet, docs/results/realtime.md): on a
10 ms clock that alone can push a tick past its deadline. :class:`IdleCollector` turns the
automatic collector off and runs the same generations, by the same counts and thresholds,
after a tick has published, when the time left before the next grid time allows. A daemon
that never has that time (overloaded) still collects, once the count is far past its
threshold, so memory stays bounded either way.
"""

from __future__ import annotations

import gc
import time

__all__ = ["IdleCollector"]

#: Collect in a tick's spare time only when at least this much of the period is left.
ROOM_FRACTION_OF_T = 0.25
#: Collect whatever the time left once the young generation holds this many times its threshold.
OVERDUE_FACTOR = 20


class IdleCollector:
    """The cyclic collector of this process, run by :meth:`collect` between ticks.

    :meth:`start` disables the automatic collector (and :meth:`stop` enables it again);
    :meth:`collect` then runs the generation the automatic collector would have run by now,
    if any is due and there is room. Counts what it ran (``collections``, by generation),
    how many were overdue (run without room) and the longest pass."""

    def __init__(self, period_s: float):
        self.room_s = ROOM_FRACTION_OF_T * period_s
        self.thresholds = gc.get_threshold()
        self.collections = [0, 0, 0]
        self.overdue = 0
        self.max_s = 0.0
        self._was_enabled = False  #: the automatic collector was on at start(): stop() turns it on again

    def start(self) -> None:
        self._was_enabled = gc.isenabled()
        gc.disable()

    def stop(self) -> None:
        if self._was_enabled:
            gc.enable()

    def due(self, counts: tuple[int, int, int] | None = None) -> int | None:
        """The generation the automatic collector would collect at ``counts`` (default
        ``gc.get_count()``: the young generation's new objects, and how many collections of
        each younger generation ran since the older one's last); None: none is due."""
        t0, t1, t2 = self.thresholds
        c0, c1, c2 = gc.get_count() if counts is None else counts
        if t0 <= 0 or c0 < t0:
            return None
        return 2 if c2 >= t2 and c1 >= t1 else 1 if c1 >= t1 else 0

    def collect(self, room_s: float) -> int | None:
        """Run the due generation if ``room_s`` (the time left before the next tick) allows,
        or if it is overdue. The generation run, or None."""
        counts = gc.get_count()
        gen = self.due(counts)
        if gen is None:
            return None
        if room_s < self.room_s and counts[0] < OVERDUE_FACTOR * self.thresholds[0]:
            return None
        t = time.perf_counter()
        gc.collect(gen)
        self.max_s = max(self.max_s, time.perf_counter() - t)
        self.collections[gen] += 1
        self.overdue += room_s < self.room_s
        return gen

    def summary(self) -> dict:
        return {"collections": list(self.collections), "overdue": self.overdue, "max_ms": round(self.max_s * 1e3, 3)}
