"""`agentd record`: a session that records a fleet's bus to MCAP until stopped.

The file format and the writer are the runtime's (:mod:`agentd.runtime.recorder`, which a
daemon also uses to keep its own copy); this adds the tool around it: the session, the
stop conditions, progress lines, the ready file and the optional Foxglove channels.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time

from agentd.bus.transport import open_session
from agentd.bus.wire import is_valid_name
from agentd.config.machine_settings import ZenohSettings
from agentd.runtime.recorder import McapRecorder, RecordingError, subscribe_fleet
from agentd.runtime.signals import StopSignals

__all__ = ["run_record"]


def _write_ready_file(path: str, fleet: str) -> None:
    """Write ``path`` atomically (a temporary file renamed over it)."""
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump({"pid": os.getpid(), "fleet": fleet, "listening": True}, f)
        f.write("\n")
    os.replace(tmp, path)


def _progress_line(rec: McapRecorder, elapsed_s: float, last: tuple[float, int]) -> tuple[float, int]:
    n = sum(rec.counts().values())
    dt_s = max(elapsed_s - last[0], 1e-9)
    print(f"agentd record: {n} messages ({(n - last[1]) / dt_s:.0f}/s), {len(rec.counts())} keys, "
          f"{rec.dropped} dropped, {elapsed_s:.0f} s", file=sys.stderr, flush=True)
    return elapsed_s, n


def run_record(fleet: str, out: str, zenoh: ZenohSettings, *, duration_s: float | None = None,
               stop: threading.Event | None = None, ready_file: str | None = None,
               progress: bool = False, progress_period_s: float = 5.0, foxglove: bool = False, mission=None) -> dict:
    """Record every message of ``dmpc/<fleet>/**`` and the fleet's liveliness tokens to
    ``out`` until SIGTERM/SIGINT (when run in the main thread), ``duration_s`` or ``stop``.

    ``foxglove``: also write the derived Foxglove channels (:mod:`agentd.tools.export`) into the
    same file, the raw channels unchanged; the mission drawn is ``mission`` or the first
    valid config message heard.

    Returns ``{"out", "messages", "per_key": {key: n}, "dropped", "duration_s"}``.
    Raises :class:`agentd.bus.transport.TransportError` when the session cannot be opened.
    """
    if not is_valid_name(fleet):
        raise RecordingError(f"invalid fleet name {fleet!r}: 1 to 64 characters of [A-Za-z0-9_.-], not starting with '-' or '.'")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be a finite number > 0, not {duration_s!r}")
    halt = threading.Event()
    start_ns = time.time_ns()
    meta = {"fleet": fleet, "start_time_ns": str(start_ns), "tool": "agentd record",
            "start_time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(start_ns / 1e9))}
    derive = None
    if foxglove:
        from agentd.tools.export import Deriver, foxglove_available

        need = foxglove_available()
        if need:
            raise RecordingError(f"--foxglove: {need}")
        derive = Deriver(mission, source=f"fleet {fleet}")
    rec = McapRecorder(out, metadata=meta, derive=derive)
    t0_s = time.monotonic()
    try:
        try:
            session = open_session(zenoh, what="agentd record")
        except BaseException:  # nothing was recorded: leave no empty file behind
            rec.close()
            os.remove(out)
            raise
        try:
            subs = subscribe_fleet(session, fleet, rec)
            if ready_file:
                _write_ready_file(ready_file, fleet)
            with StopSignals(halt):
                _wait(rec, halt, stop, duration_s, t0_s, progress, progress_period_s)
            for s in subs:
                s.undeclare()
        finally:
            session.close()
    finally:
        rec.close()
    counts = rec.counts()
    out_d = {"out": str(out), "messages": sum(counts.values()), "per_key": dict(sorted(counts.items())),
             "dropped": rec.dropped, "duration_s": round(time.monotonic() - t0_s, 3)}
    if derive is not None:
        out_d["foxglove"] = rec.derived_summary()
    return out_d


def _wait(rec: McapRecorder, halt: threading.Event, stop: threading.Event | None, duration_s: float | None,
          t0_s: float, progress: bool, progress_period_s: float) -> None:
    """Block until a stop condition (bounded polls of 0.1 s), printing progress lines."""
    last = (0.0, 0)
    while not halt.is_set() and not (stop is not None and stop.is_set()) and rec.error is None:
        elapsed_s = time.monotonic() - t0_s
        if duration_s is not None and elapsed_s >= duration_s:
            return
        if progress and elapsed_s - last[0] >= progress_period_s:
            last = _progress_line(rec, elapsed_s, last)
        left_s = 0.1 if duration_s is None else min(0.1, max(duration_s - elapsed_s, 0.0))
        halt.wait(left_s)
