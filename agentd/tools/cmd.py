"""Operator tools on the bus: fleet commands (`agentd cmd`) and the router (`agentd router`)."""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time
from collections.abc import Mapping

import numpy as np

from agentd.bus import wire
from agentd.config import schema
from agentd.config.machine_settings import check_endpoint
from agentd.control.errors import InvalidSettings

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["CommandRefused", "OffsetsError", "PathFileError", "check_path_command", "fleet_reference", "load_offsets",
           "load_path_file", "path_fields", "run_router", "send_command"]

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


class PathFileError(schema.ConfigError, OffsetsError):
    """A path file for `agentd cmd path` is wrong: ``"<file>: <key>: <what>"``."""

    EXAMPLE = "path.speed=0.5"


class CommandRefused(OffsetsError):
    """A goto or path the mission cannot fly, refused before it is sent (nothing was sent);
    the text names the waypoint and why."""


def load_path_file(path: str):
    """Read a path file for `agentd cmd path` (:class:`agentd.agent.steering.PathCommandSettings`)::

        [path]
        waypoints = [[2.0, 0.0, 1.0], [2.0, 2.0, 1.0]]
        speed = 0.5          # m/s, or times = [4.0, 8.0] (arrival after the command, s)
        headings = [0.0, 90.0]   # optional, deg

    Raises :class:`PathFileError` naming the file and key."""
    from agentd.agent.steering import PathCommandFile

    data = schema.read_toml(path, PathFileError, "path file")
    return schema.validate(PathCommandFile, data, str(path), PathFileError).path


def path_fields(command: str, points_m, *, speed_m_s: float = 0.0, times_s=(), headings_deg=()) -> dict:
    """The CmdMsg fields of a goto or path."""
    return {"points_m": np.asarray(points_m, float).reshape(-1, 3), "speed_m_s": float(speed_m_s),
            "times_s": tuple(float(t) for t in times_s), "headings_deg": tuple(float(h) for h in headings_deg)}


def fleet_reference(mission, states: Mapping[str, "wire.StateMsg"]):
    """(reference point (3,), heading rad, offsets (N, 3)) of the fleet from the newest states
    heard of it: the path's reference where an agent flies one, else the formation's point
    (the mean of the controlled agents' x - d, as the daemons take it); the offsets as the
    agents publish them (the mission's for an agent not heard). None if no controlled agent was heard."""
    from agentd.agent.steering import formation_point

    offsets = np.array([a.offset_m for a in mission.agents], float)
    index = {a.id: i for i, a in enumerate(mission.agents)}
    heard = {k: m for k, m in states.items() if k in index}
    for k, m in heard.items():
        offsets[index[k]] = m.offset_m
    ctl = [m for k, m in heard.items() if mission.agents[index[k]].controlled]
    if not ctl:
        return None
    moving = [m for m in ctl if m.path_seq >= 0]
    if moving:
        newest = max(moving, key=lambda m: m.tick)
        return np.asarray(newest.reference_m, float), float(newest.heading_rad), offsets
    return formation_point([m.position_m for m in ctl], [m.offset_m for m in ctl]), 0.0, offsets


def check_path_command(mission, command: str, fields: Mapping, *, start=None, prefix: str = "") -> None:
    """Refuse (:class:`CommandRefused`) a goto or path that ``mission`` cannot fly, naming the
    waypoint: a slot outside the workspace anywhere along it, a waypoint within D of a post,
    a speed above the input bounds. ``start``: (reference point, heading rad, offsets (N, 3))
    where the fleet is (:func:`fleet_reference`); None checks the waypoints and the legs
    between them alone, with the mission's offsets (the leg from where the fleet is is then
    the daemons' to check). ``prefix`` goes before the waypoint's name (a file's)."""
    from agentd.agent.steering import continued_path, path_check, unwrap_headings_rad, waypoint_names
    from agentd.control.path import FormationPath

    T = mission.mpc.controller.T
    pts = np.asarray(fields["points_m"], float).reshape(-1, 3)
    names = waypoint_names(command, len(pts), prefix)
    speed, times, hd = fields["speed_m_s"], tuple(fields["times_s"]), tuple(fields["headings_deg"])
    if start is not None:
        point, heading, offsets = start
        path = FormationPath.resting(T, point, heading)
        new = continued_path(path, 0, None, T, pts, speed_m_s=speed, times_s=times, headings_deg=hd)
        first = len(new.points_m) - len(pts)  # 1, or 0 when the first waypoint is where the reference is
    else:
        offsets = np.array([a.offset_m for a in mission.agents], float)
        if times:
            t = np.asarray(times, float) - times[0]
        else:
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            t = np.concatenate([[0.0], np.cumsum(seg) / speed])
        keep = np.concatenate([[True], np.diff(t) > 0])
        h = unwrap_headings_rad(hd, math.radians(hd[0])) if hd else np.zeros(len(pts))
        new = FormationPath(T, pts[keep], t[keep], h[keep])
        names = [n for n, k in zip(names, keep) if k]
        first = 0
    found = path_check(new, mission, offsets, names, first)
    if found is not None:
        raise CommandRefused(f"{found[0]}: {found[1]} (not sent)")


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
    it: the command's mode, (a formation change) the new offset in their state, or (a goto
    or path) the new path's number in their state. It also keeps the newest state of each
    agent (for the check of a goto or path before it is sent)."""

    def __init__(self, command: str, offsets, path_seq: int | None = None):
        self.command = command
        self.offsets = {k: tuple(v) for k, v in (offsets or {}).items()}
        self.path_seq = path_seq
        self.since = math.inf  # local time of the put; nothing before it counts
        self.done: set[str] = set()
        self.states: dict[str, wire.StateMsg] = {}
        self.lock = threading.Lock()

    def on_sample(self, sample) -> None:
        p = wire.parse_agent_key(str(sample.key_expr))
        if p is None or p[2] not in ("state", "status"):
            return
        try:
            msg = wire.decode(sample.payload.to_bytes(), p[2], p[1])
        except wire.WireError:
            return  # a bad message on the bus is not ours to judge here
        if p[2] == "state":
            with self.lock:
                old = self.states.get(msg.sender)
                if old is None or msg.tick >= old.tick:
                    self.states[msg.sender] = msg
        if time.time() < self.since:
            return
        if self.command == "formation":
            want = self.offsets.get(msg.sender)
            ok = p[2] == "state" and want is not None and all(abs(a - b) < 1e-6 for a, b in zip(msg.offset_m, want))
        elif self.command in wire.PATH_COMMANDS:
            ok = p[2] == "state" and msg.path_seq == self.path_seq
        else:
            ok = msg.mode in _ACTED[self.command]
        if ok:
            with self.lock:
                self.done.add(msg.sender)

    def confirmed(self) -> set[str]:
        with self.lock:
            return set(self.done)

    def newest_states(self) -> dict[str, "wire.StateMsg"]:
        with self.lock:
            return dict(self.states)

    def targets(self, alive) -> set[str]:
        """Who must confirm: the agents a formation file names, else every agent alive."""
        return set(self.offsets) if self.command == "formation" else set(alive)


def send_command(fleet: str, command: str, connect, *, offsets=None, path: Mapping | None = None, check=None,
                 wait_s: float = 3.0, sender: str = "operator", confirm_s: float = 0.0) -> dict:
    """Publish one fleet command and report which agents were alive to hear it.

    Waits (at most ``wait_s``) until at least one daemon subscribes to the command key,
    so that a command sent right after the fleet starts is not lost in the void. With
    ``confirm_s`` > 0 it then watches, for at most that long, the agents' states and
    status for the sign that each acted on it (``agents_confirmed``): a router's access
    control drops a command it denies without telling the sender, and a landed daemon
    refuses a start; neither is visible otherwise. A daemon that refuses a goto or path
    (it cannot be flown from where the fleet is) does not confirm it either.

    ``path``: the fields of a goto or path (:func:`path_fields`). ``check(states)``: called
    with the newest state of each agent heard (a dict, maybe empty) before the command is
    sent; it raises (:class:`CommandRefused`) to send nothing. The command's stamp is the
    time it is sent: every daemon takes it from that tick on."""
    import dataclasses

    import zenoh

    from agentd.bus.transport import open_session, tool_settings

    msg = wire.CmdMsg(sender=sender, seq=time.time_ns() & (2**62 - 1), stamp_s=time.time(), command=command,
                      offsets=offsets or {}, **(path or {}))  # a bad field fails here, before anything is opened
    seq = wire.path_seq_of(msg) if command in wire.PATH_COMMANDS else None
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
        conf = _Confirmations(command, offsets, seq)
        watch = [session.declare_subscriber(f"dmpc/{fleet}/agent/*/{kind}", conf.on_sample)
                 for kind in ("state", "status")] if (confirm_s > 0 or check is not None) else []
        pub = session.declare_publisher(wire.cmd_key(fleet, command), congestion_control=zenoh.CongestionControl.BLOCK)
        try:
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
            if check is not None:
                until = time.monotonic() + 1.0  # a state of every agent alive (they come every tick)
                while time.monotonic() < until:
                    with lock:
                        want = set(alive)
                    if want and want <= set(conf.newest_states()):
                        break
                    time.sleep(0.02)
                check(conf.newest_states())  # raises to send nothing
            msg = dataclasses.replace(msg, stamp_s=time.time())  # stamped as it goes (the same seq)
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
        finally:
            pub.undeclare()
            sub.undeclare()
            for w in watch:
                w.undeclare()
    finally:
        session.close()
    out = {"fleet": fleet, "command": command, "subscribers_matched": bool(matched), "agents_alive": heard,
           "offsets": {k: list(v) for k, v in (offsets or {}).items()}}
    if seq is not None:
        out.update(path_seq=seq, points_m=msg.points_m.tolist(), speed_m_s=msg.speed_m_s, times_s=list(msg.times_s),
                   headings_deg=list(msg.headings_deg))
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
