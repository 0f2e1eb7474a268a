"""Operator tools on the bus: fleet commands (`agentd cmd`) and the router (`agentd router`)."""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time
from collections.abc import Mapping

from agentd.bus import wire
from agentd.config.machine_settings import check_endpoint
from agentd.control.errors import InvalidSettings

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["OffsetsError", "load_offsets", "run_router", "send_command"]

log = logging.getLogger("agentd.cmd")


class OffsetsError(ValueError):
    """An offsets file for a formation change is wrong; the text names the file and key."""


def load_offsets(path: str, known_ids: tuple[str, ...] | None = None) -> dict[str, tuple[float, float, float]]:
    """Read a formation-change file::

        [offsets]
        a1 = [0.0, 0.0, 0.0]
        a2 = [1.0, 0.0, 0.0]

    Every value is 3 finite numbers (world ENU, m); ids must be valid names (and, when
    ``known_ids`` is given, ids of the mission)."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise OffsetsError(f"{path}: no such offsets file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise OffsetsError(f"{path}: cannot read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise OffsetsError(f"{path}: TOML syntax error: {e}") from None
    extra = sorted(set(data) - {"offsets"})
    if extra:
        raise OffsetsError(f"{path}: {extra[0]}: unknown key; the file holds one table [offsets] mapping agent id -> [x, y, z]")
    offs = data.get("offsets")
    if not isinstance(offs, Mapping) or not offs:
        raise OffsetsError(f"{path}: offsets: required table [offsets] with at least one `id = [x, y, z]` line")
    out: dict[str, tuple[float, float, float]] = {}
    for k, v in offs.items():
        if not wire.is_valid_name(k):
            raise OffsetsError(f"{path}: offsets.{k}: not a valid agent id")
        if known_ids is not None and k not in known_ids:
            raise OffsetsError(f"{path}: offsets.{k}: not an agent of the mission (ids: {', '.join(known_ids)})")
        ok = isinstance(v, list) and len(v) == 3 and all(
            isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in v
        )
        if not ok:
            raise OffsetsError(f"{path}: offsets.{k}: expected [x, y, z], 3 finite numbers in metres; found {v!r}")
        out[k] = (float(v[0]), float(v[1]), float(v[2]))
    if len(out) > wire.MAX_AGENTS:
        raise OffsetsError(f"{path}: offsets: at most {wire.MAX_AGENTS} agents")
    return out


def _endpoints(flag: str, eps) -> tuple[str, ...]:
    for ep in eps:
        try:
            check_endpoint(flag, ep)
        except InvalidSettings as e:
            raise OffsetsError(f"{flag}: {e.message}") from None
    return tuple(eps)


#: the modes a daemon's state or status shows once it has acted on a command
_ACTED = {"start": ("flying", "fallback"), "hold": ("hold",), "land": ("land",)}


class _Confirmations:
    """Which agents show, in a state or status sent after the command, that they acted on
    it: the command's mode, or (a formation change) the new offset in their state."""

    def __init__(self, command: str, offsets):
        self.command = command
        self.offsets = {k: tuple(v) for k, v in (offsets or {}).items()}
        self.since = math.inf  # local time of the put; nothing before it counts
        self.done: set[str] = set()
        self.lock = threading.Lock()

    def on_sample(self, sample) -> None:
        p = wire.parse_agent_key(str(sample.key_expr))
        if p is None or p[2] not in ("state", "status") or time.time() < self.since:
            return
        try:
            msg = wire.decode(sample.payload.to_bytes(), p[2], p[1])
        except wire.WireError:
            return  # a bad message on the bus is not ours to judge here
        if self.command == "formation":
            want = self.offsets.get(msg.sender)
            ok = p[2] == "state" and want is not None and all(abs(a - b) < 1e-6 for a, b in zip(msg.offset_m, want))
        else:
            ok = msg.mode in _ACTED[self.command]
        if ok:
            with self.lock:
                self.done.add(msg.sender)

    def confirmed(self) -> set[str]:
        with self.lock:
            return set(self.done)

    def targets(self, alive) -> set[str]:
        """Who must confirm: the agents a formation file names, else every agent alive."""
        return set(self.offsets) if self.command == "formation" else set(alive)


def send_command(fleet: str, command: str, connect, *, offsets=None, wait_s: float = 3.0, sender: str = "operator",
                 confirm_s: float = 0.0) -> dict:
    """Publish one fleet command and report which agents were alive to hear it.

    Waits (at most ``wait_s``) until at least one daemon subscribes to the command key,
    so that a command sent right after the fleet starts is not lost in the void. With
    ``confirm_s`` > 0 it then watches, for at most that long, the agents' states and
    status for the sign that each acted on it (``agents_confirmed``): a router's access
    control drops a command it denies without telling the sender, and a landed daemon
    refuses a start; neither is visible otherwise."""
    import zenoh

    from agentd.bus.transport import open_session, tool_settings

    msg = wire.CmdMsg(sender=sender, seq=time.time_ns() & (2**62 - 1), stamp_s=time.time(), command=command,
                      offsets=offsets or {})
    session = open_session(tool_settings(_endpoints("--connect", connect)), what="agentd cmd")
    try:
        alive: set[str] = set()
        lock = threading.Lock()

        def on_alive(sample) -> None:
            p = wire.parse_agent_key(str(sample.key_expr))
            if p is not None and sample.kind == zenoh.SampleKind.PUT:
                with lock:
                    alive.add(p[1])

        sub = session.liveliness().declare_subscriber(f"dmpc/{fleet}/agent/*/alive", on_alive, history=True)
        conf = _Confirmations(command, offsets)
        watch = [session.declare_subscriber(f"dmpc/{fleet}/agent/*/{kind}", conf.on_sample)
                 for kind in ("state", "status")] if confirm_s > 0 else []
        pub = session.declare_publisher(wire.cmd_key(fleet, command), congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and not pub.matching_status.matching:
            time.sleep(0.02)
        matched = pub.matching_status.matching
        # the tokens alive now, asked for and answered (the subscriber's history may come late)
        for reply in session.liveliness().get(f"dmpc/{fleet}/agent/*/alive", timeout=1.0):
            p = wire.parse_agent_key(str(reply.ok.key_expr)) if reply.ok is not None else None
            if p is not None:
                with lock:
                    alive.add(p[1])
        conf.since = time.time()
        pub.put(wire.encode(msg))
        time.sleep(0.2)  # a put is asynchronous: give it time to leave before the session closes
        if confirm_s > 0:
            end = time.monotonic() + confirm_s
            while time.monotonic() < end:
                with lock:
                    targets = conf.targets(alive)
                if targets and targets <= conf.confirmed():
                    break
                time.sleep(0.05)
        with lock:
            heard = sorted(alive)
        pub.undeclare()
        sub.undeclare()
        for w in watch:
            w.undeclare()
    finally:
        session.close()
    out = {"fleet": fleet, "command": command, "subscribers_matched": bool(matched), "agents_alive": heard,
           "offsets": {k: list(v) for k, v in (offsets or {}).items()}}
    if confirm_s > 0:
        targets = conf.targets(heard)
        done = conf.confirmed()
        out["agents_confirmed"] = sorted(done & targets)
        out["agents_not_confirmed"] = sorted(targets - done)
    return out


def run_router(listen, connect=(), *, stop: threading.Event | None = None, ready_file: str | None = None) -> None:
    """A Zenoh router session relaying between every daemon and tool that connects to it."""
    from agentd.runtime.signals import StopSignals
    from agentd.bus.transport import open_session, router_settings

    stop = stop or threading.Event()
    settings = router_settings(_endpoints("--listen", listen), _endpoints("--connect", connect))
    with StopSignals(stop):
        session = open_session(settings, router=True, what="agentd router")
        serve(session, f"router listening on {', '.join(listen)}", stop, ready_file)


def serve(session, what: str, stop: threading.Event, ready_file: str | None) -> None:
    """Log ``what``, write the ready file (our pid, atomically), relay until ``stop``,
    close the session (a router's life after its session is open)."""
    try:
        log.info("%s", what)
        if ready_file:
            tmp = ready_file + ".tmp"
            with open(tmp, "w") as f:
                f.write(str(os.getpid()) + "\n")
            os.replace(tmp, ready_file)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
