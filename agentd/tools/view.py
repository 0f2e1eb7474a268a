"""`agentd view --fleet F --connect EP`: the fleet in Foxglove while it flies.

A Zenoh session subscribes to what the scene is made of (:data:`SCENE_KEYS`: the agents'
states and configs, the fleet commands) and the liveliness tokens, as `agentd record`
does for every key; a worker thread turns the messages into the derived channels of
:mod:`agentd.tools.foxglove_scene` (the same scene, poses, metrics and log as `agentd export`)
and logs them to a Foxglove WebSocket server (foxglove-sdk ``start_server``). Open
``ws://HOST:PORT`` in Foxglove (Open connection -> Foxglove WebSocket) and import
``deploy/foxglove/fleet.json``.

The bus callbacks only queue (at most :data:`MAX_QUEUED` messages, more are dropped and
counted), so a slow viewer never slows the bus; nothing is published on the bus. The
mission is the first valid config message heard (daemons publish theirs every few
seconds) or ``--mission``. A port that cannot be bound is a :class:`ViewError`, which
the CLI reports with exit status 4.
"""

from __future__ import annotations

import collections
import os
import sys
import threading
import time
from dataclasses import dataclass, field

from agentd.errors import UsageError
from agentd.tools.export import Deriver, foxglove_available
from agentd.tools.foxglove_scene import Derived, Topic
from agentd.runtime.recorder import subscribe_fleet
from agentd.bus.transport import TransportError
from agentd.bus.wire import is_valid_name

__all__ = ["FleetView", "ViewError", "run_view"]

MAX_QUEUED = 50_000
#: the keys below ``dmpc/<fleet>/`` the scene is made of (agentd.tools.export.Deriver). Not
#: the vehicles' truth streams (100 Hz each: 3,000 messages a second for 30 vehicles, ten
#: times the states) nor the status and motion-capture messages, which it never draws
SCENE_KEYS = ("agent/*/state", "agent/*/config", "cmd/**")


class ViewError(TransportError):
    """The WebSocket server could not start (the port is taken): exit status 4, as for a bus that cannot be reached."""


@dataclass
class ViewStats:
    received: int = 0
    dropped: int = 0
    derived: int = 0
    frames: int = 0
    errors: int = 0
    per_topic: collections.Counter = field(default_factory=collections.Counter)


class FleetView:
    """A Foxglove WebSocket server fed from one fleet's bus messages (see the module text).

    ``start()`` binds the server and starts the worker; ``add(key, payload, log_ns)`` is
    what the bus callbacks call; ``close()`` stops both. ``port`` is the bound port."""

    def __init__(self, fleet: str, *, host: str = "127.0.0.1", port: int = 8765, mission=None):
        need = foxglove_available()
        if need:
            raise UsageError(f"agentd view: {need}")
        self.fleet, self.host, self._want_port = fleet, host, port
        self.deriver = Deriver(mission, source=f"fleet {fleet}")
        self.stats = ViewStats()
        self._queue: collections.deque[tuple[str, bytes, int]] = collections.deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._channels: dict[str, object] = {}
        self._server = None
        self._ctx = None
        self._thread: threading.Thread | None = None
        self.port = 0

    def start(self) -> "FleetView":
        import foxglove

        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=f"agentd {self.fleet}", host=self.host, port=self._want_port, context=self._ctx)
        except RuntimeError as e:
            raise ViewError(f"cannot serve on {self.host}:{self._want_port}: {e}") from None
        self.port = int(self._server.port)
        if self.deriver.scene is not None:
            for t in self.deriver.scene.topics():
                self._channel(t)
        self._thread = threading.Thread(target=self._run, name="view-worker", daemon=True)
        self._thread.start()
        return self

    def add(self, key: str, payload: bytes, log_ns: int) -> None:
        """Queue one bus message (any thread; never blocks); the recorder's signature, so
        that :func:`agentd.runtime.recorder.subscribe_fleet` feeds a view as it feeds a recorder."""
        if len(self._queue) >= MAX_QUEUED:
            self.stats.dropped += 1
            return
        self._queue.append((key, payload, log_ns))
        self._wake.set()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        if self._server is not None:
            self._server.stop()
            self._server = None

    def __enter__(self) -> "FleetView":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- worker
    def _channel(self, t: Topic):
        ch = self._channels.get(t.topic)
        if ch is None:
            import foxglove

            ch = foxglove.Channel(t.topic, schema=foxglove.Schema(name=t.schema_name, encoding=t.schema_encoding, data=t.schema_data),
                                  message_encoding=t.message_encoding, context=self._ctx)
            self._channels[t.topic] = ch
        return ch

    def _emit(self, items: list[Derived]) -> None:
        for d in items:
            self._channel(d.topic).log(d.data, log_time=d.log_ns)
            self.stats.derived += 1
            self.stats.per_topic[d.topic.topic] += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            while self._queue:
                key, payload, ns = self._queue.popleft()
                self.stats.received += 1
                try:
                    self._emit(self.deriver.take(key, payload, ns))
                except Exception:  # one bad frame never stops the view
                    self.stats.errors += 1
            sc = self.deriver.scene
            self.stats.frames = sc.frames if sc is not None else 0


def run_view(fleet: str, zenoh, *, host: str = "127.0.0.1", port: int = 8765, mission=None, duration_s: float | None = None,
             ready_file: str | None = None, progress: bool = True, stop: threading.Event | None = None,
             nice: int = 0) -> dict:
    """Serve the fleet until SIGINT/SIGTERM, ``duration_s`` or ``stop``; returns the counts.
    ``nice``: lower this process's CPU priority by that much first (os.nice), so that on a
    computer it shares with daemons the view takes only the CPU they leave."""
    from agentd.runtime.signals import StopSignals
    from agentd.bus.transport import open_session

    if not is_valid_name(fleet):
        raise UsageError(f"--fleet {fleet!r}: 1 to 64 characters of [A-Za-z0-9_.-], not starting with '-' or '.'")
    if nice > 0:
        try:
            os.nice(nice)
        except OSError:  # not permitted here: serve at the priority we have
            pass
    view = FleetView(fleet, host=host, port=port, mission=mission).start()
    halt = threading.Event()
    t0 = time.monotonic()
    try:
        session = open_session(zenoh, what="agentd view")
        try:
            subs = subscribe_fleet(session, fleet, view, SCENE_KEYS)
            if progress:
                print(f"agentd view: serving fleet {fleet} on ws://{host}:{view.port} (Foxglove: Open connection -> "
                      "Foxglove WebSocket; layout deploy/foxglove/fleet.json)", file=sys.stderr, flush=True)
            if ready_file:
                with open(ready_file, "w", encoding="utf-8") as f:
                    f.write(f"{view.port}\n")
            next_note = t0 + 5.0
            with StopSignals(halt):
                while not halt.is_set() and not (stop is not None and stop.is_set()):
                    now = time.monotonic()
                    if duration_s is not None and now - t0 >= duration_s:
                        break
                    if progress and now >= next_note:
                        s = view.stats
                        print(f"agentd view: {s.received} bus messages, {s.frames} frames, {s.derived} sent, {s.dropped} dropped",
                              file=sys.stderr, flush=True)
                        next_note += 5.0
                    halt.wait(0.1)
            for s in subs:
                s.undeclare()
        finally:
            session.close()
    finally:
        view.close()
    s = view.stats
    return {"fleet": fleet, "port": view.port, "received": s.received, "dropped": s.dropped, "frames": s.frames,
            "derived": s.derived, "errors": s.errors, "per_topic": dict(sorted(s.per_topic.items())),
            "mission_from": view.deriver.mission_from, "duration_s": round(time.monotonic() - t0, 3)}
