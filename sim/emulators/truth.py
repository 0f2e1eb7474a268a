"""The ground truth of a simulated vehicle process, for the referee.

Every vehicle process of a launch (`agentd emulate plant|px4|bebop` with ``--fleet F --id
ID --connect EP``, or `agentd emulate plants`, many vehicles in one process) publishes
the true pose of each of its vehicles on ``dmpc/<fleet>/truth/<id>`` as
:class:`agentd.bus.wire.TruthMsg`, at a fixed rate (100 Hz by default), whatever its daemon
knows or says: the launcher's watcher judges the flight from it, also while a daemon is
dead and its vehicle flies on.

:class:`TruthStream` is a thread that samples the vehicle and hands each sample to a
sink (:meth:`TruthStream.many`: all the vehicles of one process, one thread and one
session for them all); :class:`ZenohTruth` is the sink that publishes it. A failing sink
never stops the vehicle: its errors are counted (and the first one logged).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

import numpy as np

__all__ = ["DEFAULT_TRUTH_RATE_HZ", "TruthStream", "ZenohTruth"]

log = logging.getLogger("sim.truth")

DEFAULT_TRUTH_RATE_HZ = 100.0

#: what a vehicle gives: (position (3,) world ENU m, velocity (3,) world ENU m/s, yaw rad, wall time s of the sample)
Sample = tuple[np.ndarray, np.ndarray, float, float]


class ZenohTruth:
    """Publishes :class:`agentd.bus.wire.TruthMsg` on ``dmpc/<fleet>/truth/<agent_id>`` through
    an open Zenoh ``session``; call it with one sample."""

    def __init__(self, session, fleet: str, agent_id: str):
        from agentd.bus.wire import truth_key

        self.key = truth_key(fleet, agent_id)  # ValueError for a bad fleet or id
        self.agent_id = agent_id
        self._pub = session.declare_publisher(self.key)
        self._seq = 0

    def __call__(self, position_m, velocity_m_s, yaw_rad: float, stamp_s: float) -> None:
        from agentd.bus.wire import encode_fields

        self._seq += 1
        self._pub.put(encode_fields("truth", sender=self.agent_id, seq=self._seq, stamp_s=float(stamp_s),
                                    position_m=np.asarray(position_m, float), velocity_m_s=np.asarray(velocity_m_s, float),
                                    yaw_rad=float(yaw_rad)))

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # noqa: BLE001 - the session may be closed already
            pass


class TruthStream:
    """Calls ``sink(*sample())`` at ``rate_hz`` on its own thread until :meth:`close`, for
    one vehicle (``TruthStream(sample, sink)``) or for many in one thread
    (:meth:`TruthStream.many`: every period, each source once, in order). ``published`` and
    ``errors`` count the calls (all sources); ``published_by`` / ``errors_by`` per source.
    One failing sink never stops the others (the first error of each is logged). A
    context manager."""

    def __init__(self, sample: Callable[[], Sample], sink: Callable[..., None], rate_hz: float = DEFAULT_TRUTH_RATE_HZ,
                 *, name: str = "truth"):
        self._init([(sample, sink)], rate_hz, name)

    @classmethod
    def many(cls, sources: list[tuple[Callable[[], Sample], Callable[..., None]]],
             rate_hz: float = DEFAULT_TRUTH_RATE_HZ, *, name: str = "truth", origin_s: float | None = None) -> "TruthStream":
        """One thread publishing every (sample, sink) of ``sources`` each period, at the
        monotonic times ``origin_s + k / rate_hz`` (default: from its start). A host whose
        step thread runs on a grid of its own puts this one between its steps, so the two
        threads do not contend for the interpreter."""
        self = cls.__new__(cls)
        self._init(list(sources), rate_hz, name, origin_s)
        return self

    def _init(self, sources: list, rate_hz: float, name: str, origin_s: float | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0; got {rate_hz!r}")
        self._sources, self.period_s, self._origin_s = sources, 1.0 / rate_hz, origin_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.published_by = [0] * len(sources)
        self.errors_by = [0] * len(sources)

    @property
    def published(self) -> int:
        return sum(self.published_by)

    @property
    def errors(self) -> int:
        return sum(self.errors_by)

    def start(self) -> "TruthStream":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def __enter__(self) -> "TruthStream":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        next_t = now = time.monotonic()
        if self._origin_s is not None:  # the first time of the grid from now on
            next_t = self._origin_s + math.ceil((now - self._origin_s) / self.period_s) * self.period_s
        sources, published, errors = self._sources, self.published_by, self.errors_by
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            for k, (sample, sink) in enumerate(sources):
                try:
                    sink(*sample())
                    published[k] += 1
                except Exception as e:  # noqa: BLE001 - the referee's view must never take the vehicle down
                    errors[k] += 1
                    if errors[k] == 1:
                        log.warning("ground truth not published%s: %s: %s (counting further errors)",
                                    f" ({getattr(sink, 'key', '')})" if len(sources) > 1 else "", type(e).__name__, e)
            next_t += self.period_s
            now = time.monotonic()
            if next_t < now - 0.1:  # fell far behind (a stalled machine): do not race to catch up, keep the grid
                next_t += math.ceil((now - next_t) / self.period_s) * self.period_s
