"""`agentd launch`: a whole fleet of real daemon processes on this machine.

One ``agentd run`` process per agent of the mission (each with a machine file written
into a work directory), optionally a Zenoh router and a recorder, all on 127.0.0.1 with
free ports. The launcher watches the bus itself (:class:`FleetWatch`: every state
message, tick by tick), sends ``start`` once every daemon's liveliness token is up,
stops everything cleanly at the end and prints a JSON summary. It exits non-zero on a
violation (a pair closer than D, an agent inside an obstacle), a crashed process, or the
timeout.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agentd.bus import wire
from agentd.config.mission import Mission
from agentd.control.geometry import pair_indices
from sim.batch.result import formation_errors, obstacle_clearances, pairwise_horizontal_distances

__all__ = ["FleetWatch", "LaunchOptions", "free_port", "launch"]

log = logging.getLogger("agentd.launch")

EXIT_OK, EXIT_FAILED, EXIT_TIMEOUT = 0, 1, 3
WORKSPACE_SLACK_M = 0.001  #: a vehicle this far outside the workspace is still in (rounding, not a breach)


#: where the ports a launch hands out come from: below the system's ephemeral range, from
#: which the kernel picks the local port of every socket bound to port 0 or connecting out.
#: A port picked from that range and released could be taken by one of the fleet's own
#: sockets (a daemon's vehicle link, a Zenoh session's connection) before the process it
#: was meant for binds it: seen once in a test run ("cannot bind ... Address already in use").
_POOL_LOW = 20000


def _ephemeral_low() -> int:
    """The first port of the kernel's ephemeral range (Linux's default when unknown)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def _free_ports(kind: int, n: int) -> list[int]:
    """``n`` distinct ports of socket ``kind`` on 127.0.0.1, free a moment ago, all bound at
    once (one at a time, the system may hand out a port twice), taken below the ephemeral
    range when it leaves room there, else from it."""
    import random

    low, high = _POOL_LOW, _ephemeral_low() - 1
    rng = random.SystemRandom()
    for _ in range(50 if high - low >= 10 * n else 0):
        socks = []
        try:
            for port in rng.sample(range(low, high + 1), n):
                s = socket.socket(socket.AF_INET, kind)
                socks.append(s)
                s.bind(("127.0.0.1", port))
            return [s.getsockname()[1] for s in socks]
        except OSError:  # in use: draw again
            continue
        finally:
            for s in socks:
                s.close()
    socks = [socket.socket(socket.AF_INET, kind) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago, outside the ephemeral range
    (:data:`_POOL_LOW`)."""
    return _free_ports(socket.SOCK_STREAM, 1)[0]


# --------------------------------------------------------------------------- the watcher


class FleetWatch:
    """Follows a fleet on the bus, tick by tick, from its state messages.

    A tick is *closed* once a state of a tick 3 or more ahead has arrived; a closed tick's
    positions (for an agent whose message is missing, where its last state's plan puts it) enter the
    figures: minimum horizontal pair distance (and its pair), minimum obstacle clearance,
    ticks below D, formation error (largest pairwise ||z_i - z_j||, offsets as the agents
    publish them). Ticks close from the first one at which every agent has published a
    state; :meth:`flush` closes the last ones once the daemons have stopped.

    The flight's tick 0 (``start_tick``) is the first tick of a state message in one of
    :data:`agentd.bus.wire.FLIGHT_MODES`: the first tick the fleet flew after its start command
    (the daemons tick idle until then). ``ticks_to_formation`` counts from it: the first
    closed tick from ``start_tick`` on (and past the last timed fault) whose formation error
    is within the tolerance. The replay report counts the same way from a recording
    (agentd/tools/replay.py), so the two agree on the same flight.

    An agent that publishes no state for a tick is taken where a motion-capture pose
    (``dmpc/<fleet>/mocap/<id>``) of that tick puts it, if one came, else where its
    vehicle's true pose of that tick puts it (below), else where the plan of its last
    published state puts it at that tick (the plan its daemon flies on without a new one,
    held at its end). Neither the place it was last seen nor the plan alone is where a
    vehicle of a starved daemon is: it may have braked on its command timeout, off the
    plan. Poses come from the room's motion capture, or, in a simulated driver dropout,
    from the fault injection (drivers/faulty.py): the daemons withhold their state while
    their vehicle flies blind, and the referee must still see it.

    The ground truth: every simulated vehicle process publishes its true pose at >= 100 Hz
    on ``dmpc/<fleet>/truth/<id>`` (whatever its daemon does, dead or alive). Those
    streams go to a :class:`agentd.agent.referee.StreamReferee`, which judges every pair, post
    and the workspace on the vehicles' true motion between the ticks (the ``*_continuous``
    figures). The tick figures stay what the daemons published, side by side."""

    LAG = 3

    def __init__(self, session, mission: Mission):
        import zenoh

        self.mission = mission
        self.ids = mission.ids
        self._index = {a: i for i, a in enumerate(self.ids)}
        self.D = mission.mpc.avoidance.D
        self.T_s = mission.mpc.controller.T
        self.tol = mission.sim.formation_tolerance_m
        self._obstacles = tuple(mission.mpc.obstacles)
        ws = mission.mpc.workspace
        self._room = (np.asarray(ws.min_m, float), np.asarray(ws.max_m, float)) if ws.bounded else None
        self.max_excursion_m = 0.0  #: farthest a published position was outside the workspace
        from agentd.agent.referee import StreamReferee

        # judged from the start command's stamp (mark_start) to the last state message in a
        # flight mode (after mark_end): the flight, as the replay report judges it
        self.truth = StreamReferee(self.ids, self.D, mission.mpc.obstacles, ws if ws.bounded else None, start_s=math.inf)
        self.end_tick: int | None = None  #: the last tick of the flight (mark_end)
        self._end_wall_s: float | None = None  #: when mark_end was called
        self.last_flight_stamp_s: float | None = None  #: stamp of the newest state in a flight mode
        self._lock = threading.Lock()
        self._by_tick: dict[int, dict[str, wire.StateMsg]] = {}
        self._last: dict[str, wire.StateMsg] = {}
        # per agent, its newest motion-capture poses: (tick, position (3,) m world ENU)
        self._poses: dict[str, deque[tuple[int, np.ndarray]]] = {a: deque(maxlen=64) for a in self.ids}
        self.pose_ticks = 0  #: agent-ticks placed by a motion-capture pose instead of a state
        # per agent, its newest true poses: (tick, position (3,) m world ENU), as the poses
        self._truths: dict[str, deque[tuple[int, np.ndarray]]] = {a: deque(maxlen=512) for a in self.ids}
        self.truth_ticks = 0  #: agent-ticks placed by the vehicle's true pose instead of a state
        #: agent-ticks closed without that agent's state of the tick (placed at an older state
        #: or pose: its state came later than LAG ticks, or never), and the oldest such placement
        self.stale_agent_ticks = 0
        self.max_stale_ticks = 0
        #: state messages that came after their tick had closed (so the recording, not these
        #: figures, has them): with none, the figures are those of the recording's states
        self.late_states = 0
        self.alive: set[str] = set()
        self.ever_alive: set[str] = set()
        self.lost_events: list[tuple[str, float]] = []
        self.modes: dict[str, str] = {}
        self.drops = wire.DropCounter()
        self.closed_ticks = 0
        self.first_tick: int | None = None
        self.start_tick: int | None = None  #: the first tick of a state in a flight mode: tick 0 of the counts
        self.min_distance_m = float("inf")
        self.closest_pair: tuple[str, str] | None = None  #: the pair at min_distance_m
        self.min_clearance_m = float("inf")
        self.violation_ticks = 0
        self.formation_error_m = float("inf")
        self.reached_tick: int | None = None
        self.reached_s: float | None = None
        self.fallback_ticks = 0
        # with a fault schedule, the formation counts only once its last timed fault is over
        T = mission.mpc.controller.T
        self.fault_end_ticks = int(math.ceil(mission.faults.last_end_s() / T - 1e-9))
        self._newest = -1
        self._closed_upto = -1
        self._zenoh = zenoh  # before the subscribers: the liveliness history arrives at once
        f = mission.fleet
        self._subs = [
            session.declare_subscriber(f"dmpc/{f}/agent/*/state", self._on_state),
            session.declare_subscriber(f"dmpc/{f}/mocap/*", self._on_pose),
            session.declare_subscriber(f"dmpc/{f}/truth/*", self._on_truth),
            session.liveliness().declare_subscriber(f"dmpc/{f}/agent/*/alive", self._on_alive, history=True),
        ]

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception as e:  # the session may already be closed: nothing left to undeclare
                log.debug("watch subscriber not undeclared on close: %s", e)

    def _on_alive(self, sample) -> None:
        p = wire.parse_agent_key(str(sample.key_expr))
        if p is None or p[1] not in self._index:
            return
        with self._lock:
            if sample.kind == self._zenoh.SampleKind.PUT:
                self.alive.add(p[1])
                self.ever_alive.add(p[1])
            else:
                self.alive.discard(p[1])
                self.lost_events.append((p[1], time.time()))

    def _decode(self, sample, kind: str):
        """The sample's message of ``kind`` from a mission agent, or None (counted as a drop)."""
        key = str(sample.key_expr)
        p = wire.parse_agent_key(key)
        if p is None or p[1] not in self._index:
            self.drops.add(key[:120], "unknown_sender")
            return None
        try:
            return wire.decode(sample.payload.to_bytes(), kind, p[1])
        except wire.WireError as e:
            self.drops.add(key, e)
            return None

    def _on_state(self, sample) -> None:
        msg = self._decode(sample, "state")
        if msg is None:
            return
        with self._lock:
            self._by_tick.setdefault(msg.tick, {})[msg.sender] = msg
            self.modes[msg.sender] = msg.mode
            if msg.mode in wire.FLIGHT_MODES:
                if self.start_tick is None or msg.tick < self.start_tick:
                    self.start_tick = msg.tick
                if self.last_flight_stamp_s is None or msg.stamp_s > self.last_flight_stamp_s:
                    self.last_flight_stamp_s = msg.stamp_s
            if msg.tick > self._newest:
                self._newest = msg.tick
            self._close_ticks()

    def _on_pose(self, sample) -> None:
        msg = self._decode(sample, "mocap")
        if msg is None:
            return
        with self._lock:
            self._poses[msg.sender].append((self._tick_of(msg.stamp_s), np.asarray(msg.position_m, float)))

    def _tick_of(self, stamp_s: float) -> int:
        """The tick whose period holds wall time ``stamp_s`` (phase offsets ignored)."""
        return int(math.floor(stamp_s / self.T_s))

    def _on_truth(self, sample) -> None:
        msg = self._decode(sample, "truth")
        if msg is None:
            return
        with self._lock:  # judged later, in snapshot(): the callback stays tiny
            self.truth.add(msg.sender, msg.stamp_s, msg.position_m)
            q = self._truths.get(msg.sender)
            if q is not None:
                q.append((self._tick_of(msg.stamp_s), msg.position_m))

    def _position(self, agent: str, t: int) -> np.ndarray:
        """Where ``agent`` was at closed tick ``t``: its state of that tick, else a newer
        motion-capture pose than its last state (the newest up to tick t), else its
        vehicle's newest true pose within tick t's period, else where its last state's plan
        puts it at t (:meth:`agentd.bus.wire.StateMsg.position_at`: what a daemon that
        publishes nothing new flies, up to the plan's end)."""
        last = self._last[agent]
        if last.tick < t:
            best, best_tick = None, last.tick
            for k, pos in self._poses[agent]:
                if last.tick < k <= t:
                    best, best_tick = pos, k
            self.stale_agent_ticks += 1
            self.max_stale_ticks = max(self.max_stale_ticks, t - best_tick)
            if best is not None:
                self.pose_ticks += 1
                return best
            for k, pos in reversed(self._truths[agent]):  # the newest of tick t
                if k < t:
                    break
                if k == t:
                    self.truth_ticks += 1
                    return np.asarray(pos, float)
            return last.position_at(t)
        return np.asarray(last.position_m, float)

    def mark_start(self, start_s: float | None = None) -> None:
        """The start command goes out, stamped ``start_s`` (wall time s; None: now): the
        vehicles' true motion is judged from that instant on. (The ticks count from the first
        state in a flight mode, whenever it comes.)"""
        with self._lock:
            self.truth.start_s = time.time() if start_s is None else float(start_s)

    def mark_end(self) -> None:
        """The flight is over (the daemons are told to stop and land): the workspace is
        judged on the ticks no further (landing goes below a room's floor), the true motion
        up to the last state message in a flight mode (the daemons' last ticks before they
        stop; their landing comes after it)."""
        with self._lock:
            self._end_wall_s = time.time()
            self.end_tick = self._newest

    def flush(self) -> None:
        """Close every tick still open (call once the daemons have stopped: no newer state
        comes to close them)."""
        with self._lock:
            self._close_ticks(self._newest)

    def _close_ticks(self, limit: int | None = None) -> None:
        if limit is None:
            limit = self._newest - self.LAG
        for t in sorted(k for k in self._by_tick if k <= limit):
            msgs = self._by_tick.pop(t)
            for a, m in msgs.items():  # a late state never replaces a newer one
                if a not in self._last or m.tick > self._last[a].tick:
                    self._last[a] = m
            if t <= self._closed_upto:
                self.late_states += len(msgs)
                continue
            self._closed_upto = t
            if len(self._last) < len(self.ids):
                continue  # not every agent heard yet
            self._close(t, msgs)

    def _close(self, t: int, msgs: dict[str, wire.StateMsg]) -> None:
        if self.first_tick is None:
            self.first_tick = t
        self.closed_ticks += 1
        st = [self._last[a] for a in self.ids]
        pos = np.array([self._position(a, t) for a in self.ids])
        off = np.array([m.offset_m for m in st])
        if any(m.mode == "fallback" for m in msgs.values()):
            self.fallback_ticks += 1
        # the batch simulator's own metrics (sim.batch.result), on this one tick
        d = pairwise_horizontal_distances(pos[None])[0]
        iu = pair_indices(len(st))
        dmin = float(d[iu].min()) if iu[0].size else float("inf")
        clear = obstacle_clearances(pos[None], self._obstacles)[0]
        cmin = float(clear.min()) if clear.size else float("inf")
        if dmin < self.min_distance_m:
            k = int(np.argmin(d[iu]))
            self.min_distance_m = dmin
            self.closest_pair = (self.ids[iu[0][k]], self.ids[iu[1][k]])
        self.min_clearance_m = min(self.min_clearance_m, cmin)
        flying = self.start_tick is not None and t >= self.start_tick  # ticks of the flight (from its tick 0)
        in_flight = flying and (self.end_tick is None or t <= self.end_tick)  # and not yet told to stop
        if self._room is not None and in_flight:
            lo, hi = self._room
            self.max_excursion_m = max(self.max_excursion_m, float(np.maximum(np.maximum(lo - pos, pos - hi), 0).max()))
        if dmin < self.D or cmin < self.D:
            self.violation_ticks += 1
        err = float(formation_errors(pos[None], off)[0])
        self.formation_error_m = err
        if flying and self.reached_tick is None and err <= self.tol and t - self.start_tick >= self.fault_end_ticks:
            self.reached_tick = t - self.start_tick
            self.reached_s = time.time()

    def snapshot(self) -> dict:
        with self._lock:
            if self._end_wall_s is not None:
                last = self.last_flight_stamp_s
                self.truth.end_s = last if last is not None else self._end_wall_s
            self.truth.advance()
            T = self.mission.mpc.controller.T
            return {
                **self.truth.snapshot(),
                "workspace_excursion_m": round(self.max_excursion_m, 4) if self._room is not None else None,
                "formation_reached": self.reached_tick is not None,
                "ticks_to_formation": self.reached_tick,
                "start_grid_tick": self.start_tick,
                "formation_grid_tick": None if self.reached_tick is None else self.reached_tick + self.start_tick,
                "time_to_formation_s": None if self.reached_tick is None else round(self.reached_tick * T, 3),
                "fault_end_s": round(self.fault_end_ticks * T, 3),
                "time_to_reform_s": None if self.reached_tick is None else round((self.reached_tick - self.fault_end_ticks) * T, 3),
                "formation_error_m": None if not np.isfinite(self.formation_error_m) else round(self.formation_error_m, 4),
                "min_distance_m": None if not np.isfinite(self.min_distance_m) else round(self.min_distance_m, 4),
                "closest_pair": list(self.closest_pair) if self.closest_pair else None,
                "min_obstacle_clearance_m": None if not np.isfinite(self.min_clearance_m) else round(self.min_clearance_m, 4),
                "violation_ticks": self.violation_ticks,
                "fallback_ticks": self.fallback_ticks,
                "ticks_watched": self.closed_ticks,
                "agents_alive": sorted(self.alive),
                "modes": dict(self.modes),
                "lost_events": [a for a, _ in self.lost_events],
                "watch_drops": self.drops.snapshot()["total"],
                "pose_ticks": self.pose_ticks,
                "truth_ticks": self.truth_ticks,
                "stale_agent_ticks": self.stale_agent_ticks,
                "max_stale_ticks": self.max_stale_ticks,
                "late_states": self.late_states,
            }


# --------------------------------------------------------------------------- processes


@dataclass
class _Proc:
    name: str
    argv: list[str]
    log_path: Path
    popen: subprocess.Popen | None = None
    cpu_s: float | None = None  #: CPU seconds since the last :meth:`mark_cpu`
    cpu_mark_s: float = 0.0
    rss_peak_mb: float | None = None
    returncode: int | None = None
    _termed: bool = False

    def start(self, env: dict) -> None:
        self._log = open(self.log_path, "wb")
        self.popen = subprocess.Popen(self.argv, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                      stdin=subprocess.DEVNULL, start_new_session=True)

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def mark_cpu(self) -> None:
        """Count CPU time from now on (start-up imports are not the flight's cost)."""
        self.sample_usage()
        self.cpu_mark_s = self.cpu_s or 0.0
        self.cpu_s = 0.0

    def sample_usage(self) -> None:
        """CPU seconds and peak RSS from /proc (Linux); None elsewhere."""
        if self.popen is None:
            return
        pid = self.popen.pid
        try:
            with open(f"/proc/{pid}/stat") as f:
                parts = f.read().rsplit(")", 1)[1].split()
            tck = os.sysconf("SC_CLK_TCK")
            self.cpu_s = (int(parts[11]) + int(parts[12])) / tck - self.cpu_mark_s
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        self.rss_peak_mb = int(line.split()[1]) / 1024.0
        except (OSError, IndexError, ValueError):
            pass

    def kill(self) -> None:
        """SIGKILL (a crash, for fault injection); the exit status is kept."""
        if self.popen is not None and self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(5.0)
        self.returncode = self.popen.returncode if self.popen is not None else None

    def terminate(self) -> None:
        """SIGTERM once (a second one could land while Python is exiting, and kill it)."""
        if self.popen is not None and self.popen.poll() is None and not self._termed:
            self._termed = True
            self.popen.send_signal(signal.SIGTERM)

    def stop(self, timeout_s: float) -> None:
        if self.popen is None:
            return
        if self.popen.poll() is None:
            try:
                self.terminate()
                self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s of SIGTERM: killing it (its stacks, from SIGUSR1, are "
                            "in its log)", self.name, timeout_s)
                try:
                    self.popen.send_signal(signal.SIGUSR1)  # a daemon writes where every thread is
                    self.popen.wait(timeout=1.0)
                except subprocess.TimeoutExpired:
                    pass
                self.popen.kill()
                self.popen.wait(timeout=5)
        self.returncode = self.popen.returncode
        self._log.close()

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


@dataclass
class LaunchOptions:
    mission_path: str
    mission_overrides: tuple[str, ...] = ()
    driver: str = "kinematic"
    record: str | None = None
    record_foxglove: bool = False  #: the recording also holds the Foxglove channels (agentd record --foxglove)
    report: str | None = None
    view: bool = False  #: serve the fleet live to Foxglove (agentd view)
    view_port: int = 8765  #: its WebSocket port (0: any free port)
    until_formation: bool = False
    duration_s: float | None = None
    timeout_s: float = 120.0
    settle_s: float = 1.0
    zenoh: str = "router"  #: "router": everyone connects to one router; "mesh": peers connect to each other
    #: spread the daemons' tick phases over the period (they share this machine's cores). Off by
    #: default: the planes compare the agents' positions at one instant, and a daemon planning
    #: one tick ahead needs its neighbours' messages of the tick before by its own phase
    stagger: bool = False
    workdir: str | None = None
    log_level: str = "warning"
    startup_timeout_s: float = 60.0
    machine_set: tuple[str, ...] = ()  #: machine-file overrides given to every daemon
    emulate: bool = False  #: start one vehicle emulator per agent for the driver to fly
    emulate_plant: str = "simple"  #: "simple": each emulator's own plant; "dynamic": the 12-state quadrotor (sim.plants.dynamic)
    kills: tuple[tuple[str, float, float], ...] = ()  #: (agent, flight time s, down s): SIGKILL its daemon, restart it later
    vehicle_timeout_s: float | None = None  #: vehicles outside the daemons: their own setpoint timeout (s); None: the drivers' default
    in_process_plant: bool = False  #: kinematic/dynamic/rotorpy: the plant flies inside its daemon, not in the vehicle process
    progress: bool = True
    extra: dict = field(default_factory=dict)


class HostProbe:
    """Measures this machine's scheduling stalls while the fleet flies: a thread that
    sleeps 5 ms at a time and records every wake-up more than ``threshold_s`` late. A
    stall seen here too is the host's (other load, the hypervisor), not a daemon's."""

    def __init__(self, threshold_s: float = 0.010):
        self.threshold_s = threshold_s
        self.stalls: list[tuple[float, float]] = []  # (wall time, lateness s)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="host-probe", daemon=True)

    def start(self) -> "HostProbe":
        self._t.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            time.sleep(0.005)
            late = time.monotonic() - t0 - 0.005
            if late > self.threshold_s:
                self.stalls.append((time.time(), late))

    def stop(self) -> dict:
        self._stop.set()
        self._t.join(timeout=1.0)
        return {"host_stalls_over_10ms": len(self.stalls),
                "host_stall_max_ms": round(max((s for _, s in self.stalls), default=0.0) * 1e3, 2)}


def _agentd(*args: str) -> list[str]:
    return [sys.executable, "-m", "agentd.cli", *args]


def _wait_file(path: Path, procs: list[_Proc], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        for p in procs:
            if not p.alive():
                raise RuntimeError(f"{p.name} exited (status {p.popen.returncode}) before {what}:\n{p.tail()}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what}: not ready within {timeout_s:.0f} s")
        time.sleep(0.05)


def _interrupt_on_sigterm() -> Callable[[], None]:
    """SIGTERM stops a launch as SIGINT does (KeyboardInterrupt in the main thread, so the
    fleet it started is stopped in its ``finally``): without it a SIGTERM ended the
    launcher at once and left the router, the vehicles and the daemons flying. Returns the
    function that puts the old handler back (nothing outside the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: a second one must not cut the clean-up short
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, old)


def launch(opt: LaunchOptions, mission: Mission) -> tuple[int, dict]:
    """Run the fleet; returns (exit status, summary). SIGTERM and SIGINT stop it, and
    everything it started, as KeyboardInterrupt."""
    restore = _interrupt_on_sigterm()
    try:
        return _launch(opt, mission)
    finally:
        restore()


def _launch(opt: LaunchOptions, mission: Mission) -> tuple[int, dict]:
    return _Launch(opt, mission).run()


class _Launch:
    """One launch, phase by phase: the transport, the tools, the watcher, the vehicles, the
    daemons, the start, the flight, the shutdown, then the figures and the verdict."""

    def __init__(self, opt: LaunchOptions, mission: Mission):
        self.opt, self.mission = opt, mission
        self.work = Path(opt.workdir) if opt.workdir else Path(tempfile.mkdtemp(prefix="agentd-launch-"))
        self.work.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ)
        self.env["PYTHONUNBUFFERED"] = "1"
        self.mission_abs = str(Path(opt.mission_path).resolve())
        self.ids = mission.ids
        self.procs: list[_Proc] = []
        self.daemons: dict[str, _Proc] = {}
        self.status = EXIT_OK
        self.problems: list[str] = []
        self.watch: FleetWatch | None = None
        self.session = None
        self.host: _Proc | None = None  # the process of the simulated vehicles (`agentd emulate plants`)
        self.t_start = time.time()
        self.summary: dict = {"mission": mission.name, "fleet": mission.fleet, "agents": len(self.ids), "driver": opt.driver,
                              "T_s": mission.mpc.controller.T, "zenoh": opt.zenoh, "workdir": str(self.work)}

    def run(self) -> tuple[int, dict]:
        try:
            self._transport()
            self._tools()
            self._watcher()
            tables, vehicles = self._vehicles()
            self._daemons(tables, vehicles)
            self._start()
            self._fly()
        except RuntimeError as e:
            self.status = EXIT_FAILED
            self.problems.append(str(e))
        finally:
            self._shutdown()
        self._figures()
        self._verdict()
        self._report()
        self.summary["problems"] = self.problems
        self.summary["exit_status"] = self.status
        return self.status, self.summary

    # ----------------------------------------------------------------- start-up
    def _transport(self) -> None:
        """The router (or, for a mesh, nothing yet) and the endpoints every part uses."""
        opt, work = self.opt, self.work
        self.ports = {a: free_port() for a in self.ids}
        if opt.zenoh == "router":
            router_ep = f"tcp/127.0.0.1:{free_port()}"
            ready = work / "router.ready"
            r = _Proc("router", _agentd("router", "--listen", router_ep, "--ready-file", str(ready)), work / "router.log")
            r.start(self.env)
            self.procs.append(r)
            _wait_file(ready, [r], 20.0, "the router")
            self.tool_eps = [router_ep]
        else:
            # mesh: the daemons do not exist yet, so the tools listen and every daemon
            # connects to them (and to the daemons started before it)
            self.tool_eps = []
        self.rec_listen = f"tcp/127.0.0.1:{free_port()}"
        self.watch_listen = f"tcp/127.0.0.1:{free_port()}"
        self.view_listen = f"tcp/127.0.0.1:{free_port()}"

    def _start_tool(self, name: str, args: list[str], listen_ep: str, what: str) -> Path:
        """Start one bus tool of the launch (connected to the router, or listening for the
        daemons of a mesh); returns its ready file once it is there."""
        ready = self.work / f"{name}.ready"
        argv = _agentd(*args, "--ready-file", str(ready), "--quiet")
        for ep in self.tool_eps:
            argv += ["--connect", ep]
        if self.opt.zenoh == "mesh":
            argv += ["--listen", listen_ep]
        p = _Proc(name, argv, self.work / f"{name}.log")
        p.start(self.env)
        self.procs.append(p)
        _wait_file(ready, [p], 20.0, what)
        return ready

    def _tools(self) -> None:
        """The recorder, and the live view (a Foxglove WebSocket server fed from the bus); both
        get the mission, so their Foxglove channels are advertised before the fleet flies."""
        opt, mission = self.opt, self.mission
        mission_args = ["--mission", self.mission_abs, *(x for ov in opt.mission_overrides for x in ("--mission-set", ov))]
        if opt.record:
            self._start_tool("recorder", ["record", "--fleet", mission.fleet, "--out", str(Path(opt.record).resolve()),
                                          *(["--foxglove", *mission_args] if opt.record_foxglove else [])],
                             self.rec_listen, "the recorder")
        if opt.view:
            ready = self._start_tool("view", ["view", "--fleet", mission.fleet, "--port", str(opt.view_port), *mission_args],
                                     self.view_listen, "the live view")
            self.summary["view"] = {"url": f"ws://127.0.0.1:{ready.read_text().strip()}"}
            if opt.progress:
                print(f"agentd launch: live view on {self.summary['view']['url']} (Foxglove: Open connection -> Foxglove WebSocket)",
                      file=sys.stderr, flush=True)

    def _watcher(self) -> None:
        """The launcher's own session (watching, and sending start)."""
        from agentd.bus.transport import open_session, tool_settings

        opt = self.opt
        if opt.zenoh == "router":
            self.session = open_session(tool_settings(self.tool_eps), what="agentd launch")
        else:
            self.session = open_session(tool_settings((), listen=[self.watch_listen]), what="agentd launch")
        self.watch = FleetWatch(self.session, self.mission)
        if opt.kills:  # a killed daemon's fault ends when it is restarted
            T = self.mission.mpc.controller.T
            last = max(at + d for _, at, d in opt.kills)
            self.watch.fault_end_ticks = max(self.watch.fault_end_ticks, int(math.ceil(last / T - 1e-9)))

    def _vehicles(self) -> tuple[dict[str, dict], bool]:
        """Vehicle emulators (one per agent), when the driver speaks to a vehicle; the
        simulated plants fly outside the daemons, all in one vehicle process, unless
        in_process_plant. Returns each agent's driver tables and whether that process is due."""
        opt = self.opt
        self.bus_eps = self.tool_eps if opt.zenoh == "router" else [self.watch_listen]
        vehicles = opt.driver in PLANT_DRIVERS and not opt.in_process_plant and not opt.emulate
        tables: dict[str, dict] = {}
        if opt.emulate:
            tables = _start_emulators(opt, self.mission, self.work, self.env, self.procs, self.bus_eps)
        elif vehicles:
            tables = {a: {opt.driver: {"vehicle_link": f"udp/127.0.0.1:{port}"}}
                      for a, port in zip(self.ids, free_udp_ports(len(self.ids)))}
        return tables, vehicles

    def _daemons(self, tables: dict[str, dict], vehicles: bool) -> None:
        """The daemons, their machine files first (a vehicle process flies what its daemon's
        file says)."""
        from agentd.config.machine import write_machine_file

        opt, work, ids = self.opt, self.work, self.ids
        to_start: list[tuple[str, list[str]]] = []
        for k, a in enumerate(ids):
            cfg_path = work / f"{a}.toml"
            if opt.zenoh == "router":
                listen, connect, mode = (), self.tool_eps, "client"
            else:
                listen = (f"tcp/127.0.0.1:{self.ports[a]}",)
                connect = tuple(f"tcp/127.0.0.1:{self.ports[b]}" for b in ids[:k]) + (self.watch_listen,)
                if opt.record:
                    connect += (self.rec_listen,)
                if opt.view:
                    connect += (self.view_listen,)
                mode = "peer"
            dtables = tables.get(a)
            if opt.kills and opt.driver in ("kinematic", "dynamic") and dtables is None:
                # a plant inside a SIGKILLed daemon is where it was when the new one starts (a
                # vehicle process needs no file: it simply flies on)
                dtables = {opt.driver: {"state_file": str(work / f"{a}.plant.json")}}
            write_machine_file(
                cfg_path, mission_path=self.mission_abs, agent_id=a, driver=opt.driver, listen=listen, connect=connect,
                mode=mode, daemon={"start": "command",
                                   "tick_offset_s": _phase(k, len(ids), self.mission.mpc.controller.T, opt.stagger)},
                log={"level": opt.log_level}, driver_tables=dtables,
            )
            argv = _agentd("run", "--config", str(cfg_path), "--stats", str(work / f"{a}.stats.json"))
            for ov in opt.mission_overrides:
                argv += ["--mission-set", ov]
            for ov in opt.machine_set:
                argv += ["--set", ov]
            to_start.append((a, argv))
        if vehicles:
            self.host, host_ready = _start_plant_vehicles(opt, self.mission, work, self.env, self.procs, self.bus_eps)
        for a, argv in to_start:
            p = _Proc(a, argv, work / f"{a}.log")
            p.start(self.env)
            self.procs.append(p)
            self.daemons[a] = p
        if vehicles:  # started beside the daemons, whose drivers say hello until it answers
            _wait_file(host_ready, [self.host], 30.0, "the vehicle host")

    def _start(self) -> None:
        """Wait for every daemon to tick (its driver started), then send start."""
        opt, watch = self.opt, self.watch
        deadline = time.monotonic() + opt.startup_timeout_s
        while set(self.ids) - set(watch.modes):
            dead = [p for p in self.procs if not p.alive()]
            if dead:
                raise RuntimeError(f"{dead[0].name} exited (status {dead[0].popen.returncode}) during start-up:\n{dead[0].tail()}")
            if time.monotonic() > deadline:
                missing = sorted(set(self.ids) - set(watch.modes))
                raise RuntimeError(f"daemons not up within {opt.startup_timeout_s:.0f} s: {', '.join(missing)}")
            time.sleep(0.05)
        time.sleep(max(0.3, 3 * self.mission.mpc.controller.T))  # a few ticks: every daemon hears every other once
        for p in [*self.daemons.values(), *([self.host] if self.host is not None else [])]:
            p.mark_cpu()
        watch.mark_start(_send(self.session, self.mission.fleet, "start"))
        self.t_fly = time.time()
        self.probe = HostProbe().start()
        self.summary["startup_s"] = round(self.t_fly - self.t_start, 3)
        if opt.progress:
            print(f"agentd launch: {len(self.ids)} daemons up in {self.t_fly - self.t_start:.1f} s; started", file=sys.stderr)

    # ----------------------------------------------------------------- the flight
    def _fly(self) -> None:
        """Fly until formation (and the settle time), the duration, the timeout or a dead
        process; SIGKILL and restart the daemons of --kill on their times."""
        self._kills = sorted(self.opt.kills, key=lambda x: x[1])
        self._down: dict[str, tuple[_Proc, float]] = {}  # agent -> (killed process, restart at flight time)
        self._restarted: list[tuple[str, float]] = []  # (agent, wall time), until its new daemon is started
        self.summary["kills"] = []
        reached_at = None
        next_print = time.monotonic() + 2.0
        while True:
            now = time.time()
            snap = self.watch.snapshot()
            self._kill_and_restart(now)
            if self._dead_while_flying():
                break
            if snap["formation_reached"] and reached_at is None:
                reached_at = now
            if self._done(now, snap, reached_at):
                break
            if self.opt.progress and time.monotonic() >= next_print:
                next_print += 2.0
                print(f"agentd launch: t = {now - self.t_fly:5.1f} s, formation error {snap['formation_error_m']} m, "
                      f"min distance {snap['min_distance_m']} m", file=sys.stderr)
            time.sleep(0.05)
        self.summary["flight_s"] = round(time.time() - self.t_fly, 3)
        self.summary.update(self.probe.stop())

    def _kill_and_restart(self, now: float) -> None:
        opt, t_fly = self.opt, self.t_fly
        while self._kills and now - t_fly >= self._kills[0][1]:
            a, at_s, down_s = self._kills.pop(0)
            p = self.daemons[a]
            p.sample_usage()
            p.kill()
            self._down[a] = (p, at_s + down_s)
            self.summary["kills"].append({"agent": a, "at_s": round(now - t_fly, 3), "down_s": down_s})
            if opt.progress:
                print(f"agentd launch: t = {now - t_fly:5.1f} s, SIGKILL {a} (restart in {down_s:g} s)", file=sys.stderr)
        for a, (old, when) in list(self._down.items()):
            if now - t_fly >= when:
                del self._down[a]
                p = _Proc(a, old.argv, self.work / f"{a}.restart.log")
                p.start(self.env)
                self.procs[self.procs.index(old)] = p
                self.daemons[a] = p
                self._restarted.append((a, now))
        for a, since in list(self._restarted):  # a restarted daemon ticks idle until it gets a start
            if self.watch.modes.get(a) == "idle":
                _send(self.session, self.mission.fleet, "start")  # the flying daemons ignore it
                self._restarted.remove((a, since))
            elif now - since > opt.startup_timeout_s:
                raise RuntimeError(f"{a} restarted but not ticking within {opt.startup_timeout_s:.0f} s:\n{self.daemons[a].tail()}")

    def _dead_while_flying(self) -> bool:
        dead = [p for p in self.procs if not p.alive() and p.name not in self._down]
        if dead:
            self.status = EXIT_FAILED
            for p in dead:
                self.problems.append(f"{p.name} exited with status {p.popen.returncode} while flying:\n{p.tail()}")
        return bool(dead)

    def _done(self, now: float, snap: dict, reached_at: float | None) -> bool:
        opt, flown = self.opt, now - self.t_fly
        if opt.until_formation and reached_at is not None and now - reached_at >= opt.settle_s:
            return True
        if opt.duration_s is not None and flown >= opt.duration_s:
            return True
        if flown >= opt.timeout_s:
            if opt.until_formation or opt.duration_s is None:
                self.status = EXIT_TIMEOUT
                self.problems.append(f"timeout after {opt.timeout_s:.0f} s"
                                     + ("" if snap["formation_reached"] else " without reaching the formation"))
            return True
        return False

    def _shutdown(self) -> None:
        """SIGTERM the daemons (all at once), then the other processes; the watcher's last
        figures include the ticks still open when the daemons stopped."""
        watch, summary = self.watch, self.summary
        for p in [*self.daemons.values(), *([self.host] if self.host is not None else [])]:
            p.sample_usage()
        in_flight = watch.snapshot() if watch is not None else {}
        if watch is not None:
            watch.mark_end()
        for p in self.daemons.values():
            p.terminate()
        for p in self.daemons.values():
            p.stop(15.0)
        others = [p for p in self.procs if p.name not in self.daemons]
        # the daemons' last messages reach the recorder and the live view (written and sent
        # on their threads), and this watcher (on loopback, well under a millisecond)
        time.sleep(0.3 if self.opt.record or self.opt.view else 0.05)
        for p in others:  # all at once: each takes its own time to close its session
            p.terminate()
        for p in others:
            p.stop(15.0)
        if watch is not None:
            watch.flush()  # the daemons have stopped: the ticks still open close now
            summary.update(watch.snapshot())  # the figures include the last ticks before the stop
            summary["agents_alive"] = in_flight.get("agents_alive", [])  # at the end of the flight
            summary["lost_events"] = in_flight.get("lost_events", [])  # tokens lost during the flight
            summary["modes"] = in_flight.get("modes", {})
            watch.close()
        if self.session is not None:
            self.session.close()

    # ----------------------------------------------------------------- figures and verdict
    def _figures(self) -> None:
        """Figures from the daemons' own stats, the emulators and the vehicle host."""
        per_agent = {}
        for a, p in self.daemons.items():
            st = None
            try:
                st = json.loads((self.work / f"{a}.stats.json").read_text())
            except (OSError, ValueError):
                self.problems.append(f"{a}: no stats file (exit status {p.returncode})")
            per_agent[a] = {
                "exit_status": p.returncode,
                "cpu_s": p.cpu_s,
                "rss_peak_mb": None if p.rss_peak_mb is None else round(p.rss_peak_mb, 1),
                **({k: st[k] for k in ("ticks", "deadline_misses", "failed_ticks", "plan_steps", "plan_brakes", "late_results",
                                       "unknown_ticks", "waits", "kept_published", "starved_grid_times", "fallbacks",
                                       "tick_lag_ms", "tick_work_ms", "controller_ms", "plan_step_lag_ms", "state_age_ms",
                                       "drops", "gc", "model")
                    if k in st} if st else {}),
            }
            if p.returncode not in (0, None) and self.status == EXIT_OK:
                self.status = EXIT_FAILED
                self.problems.append(f"{a} exited with status {p.returncode}:\n{p.tail(80 if p.returncode == -9 else 15)}")
        self.summary["per_agent"] = per_agent
        caveat = next((m["horizon_caveat"] for m in (f.get("model") or {} for f in per_agent.values())
                       if m.get("horizon_caveat")), None)
        if caveat:  # the daemons logged it; the operator reads the summary
            self.summary["horizon_caveat"] = caveat
        emus = _emulator_figures(self.procs, self.problems)
        if emus:
            self.summary["emulators"] = emus
        host = self.host
        if host is not None and host.cpu_s is not None and self.summary.get("flight_s"):
            # every simulated vehicle in one process: its share of a core while the fleet flew
            self.summary["vehicle_host_cpu_percent"] = round(100.0 * host.cpu_s / self.summary["flight_s"], 1)
        self.summary.update(_fleet_figures(per_agent, self.summary.get("flight_s")))

    def _verdict(self) -> None:
        """A pair or a post closer than D, or a vehicle outside the workspace, fails the launch."""
        summary, D = self.summary, self.mission.mpc.avoidance.D
        if summary.get("violation_ticks"):
            self.status = EXIT_FAILED
            self.problems.append(f"{summary['violation_ticks']} ticks with a pair closer than D = {D} m or an agent within D of an obstacle")
        if summary.get("violation_s_continuous"):
            self.status = EXIT_FAILED
            self.problems.append(f"the vehicles' true motion came closer than D = {D} m (pairs or posts) for "
                                 f"{summary['violation_s_continuous']} s, closest {summary.get('min_distance_continuous_m')} m "
                                 f"({', '.join(summary.get('closest_pair_continuous') or [])})")
        excursion_m = max(summary.get("workspace_excursion_continuous_m") or 0.0, summary.get("workspace_excursion_m") or 0.0)
        if excursion_m > WORKSPACE_SLACK_M:
            self.status = EXIT_FAILED
            self.problems.append(f"a vehicle left the workspace by {excursion_m} m")

    def _report(self) -> None:
        opt = self.opt
        if not opt.record:
            return
        self.summary["record"] = str(opt.record)
        if opt.report:
            try:
                from agentd.tools.replay import load_recording, report

                self.summary["report"] = {"dir": opt.report, "metrics": report(load_recording(opt.record), opt.report)["fleet"]}
            except Exception as e:  # the flight's verdict stands; say why the report is missing
                self.problems.append(f"replay report failed: {type(e).__name__}: {e}")


#: driver -> the emulator it flies (`agentd emulate KIND`)
EMULATED = {"mavlink": "px4", "mavsdk": "px4", "bebop": "bebop"}
#: the simulated plants' drivers: by default the plants fly outside the daemons, all in one vehicle
#: process (`agentd emulate plants`), each at its own UDP port
PLANT_DRIVERS = ("kinematic", "dynamic", "rotorpy")


VEHICLE_HOST = "vehicle host"  #: the name of the `agentd emulate plants` process in problems and logs


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago, outside the ephemeral range (:func:`free_udp_ports`)."""
    return free_udp_ports(1)[0]


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct UDP ports on 127.0.0.1 that were free a moment ago, outside the
    ephemeral range (:data:`_POOL_LOW`): the vehicle host binds them while the daemons'
    drivers open their own sockets."""
    return _free_ports(socket.SOCK_DGRAM, n)


def _start_emulators(opt: LaunchOptions, mission: Mission, work: Path, env: dict, procs: list,
                     bus_eps: list[str]) -> dict[str, dict]:
    """One emulator per agent, on the ground below the agent's start; returns each agent's
    ``[driver.<name>]`` table pointing at its emulator. Every emulator publishes its
    ground truth on ``dmpc/<fleet>/truth/<id>`` through ``bus_eps``; a Bebop emulator
    also its true pose as the agent's motion-capture pose."""
    kind = EMULATED.get(opt.driver)
    if kind is None:
        raise RuntimeError(f"--emulate: no emulator for driver {opt.driver!r} (emulated: {', '.join(sorted(EMULATED))})")
    tables: dict[str, dict] = {}
    ready = []
    for k, ag in enumerate(mission.agents):
        x, y, _ = ag.start_m
        flag = work / f"{ag.id}.emulator.ready"
        if kind == "px4":
            port = free_udp_port()
            argv = _agentd("emulate", "px4", "--sysid", str(k + 1), "--port", str(port), f"--start={x},{y},0",
                           "--fleet", mission.fleet, "--id", ag.id, "--connect", bus_eps[0])
            if opt.emulate_plant == "dynamic":
                argv += ["--plant", "dynamic"]
            if opt.vehicle_timeout_s is not None:
                argv += ["--loss-timeout", repr(float(opt.vehicle_timeout_s))]
            common = {"sysid": k + 1, "origin_enu_m": [float(x), float(y), 0.0]}
            tables[ag.id] = {"mavlink": {"url": f"udpin:127.0.0.1:{port}", **common},
                             "mavsdk": {"url": f"udpin://127.0.0.1:{port}", **common}}
        else:
            port = free_port()
            argv = _agentd("emulate", "bebop", "--port", str(port), f"--start={x},{y},0",
                           "--fleet", mission.fleet, "--id", ag.id)
            if opt.emulate_plant == "dynamic":
                argv += ["--plant", "dynamic"]
            for ep in bus_eps:
                argv += ["--connect", ep]
            tables[ag.id] = {"bebop": {"host": "127.0.0.1", "discovery_port": port, "d2c_port": 0}}
        p = _Proc(f"emulator {ag.id}", argv + ["--ready-file", str(flag)], work / f"{ag.id}.emulator.log")
        p.start(env)
        procs.append(p)
        ready.append((flag, p))
    for flag, p in ready:
        _wait_file(flag, [p], 30.0, p.name)
    return tables


#: a launch's simulated vehicles send their state this many times per control period, within
#: the vehicle process's 50-200 Hz: a daemon reads the newest once per tick, and each
#: datagram costs the vehicle host and the daemon's link thread as much at T = 0.1 s as at 0.01
STATE_SAMPLES_PER_TICK = 5.0


def vehicle_state_rate_hz(T_s: float) -> float:
    """The state rate of a launch's simulated vehicles for the control period ``T_s``: at
    least STATE_SAMPLES_PER_TICK per tick (a measurement at most T / 5 old when a tick reads
    it), within the vehicle process's bounds."""
    return float(min(200.0, max(50.0, STATE_SAMPLES_PER_TICK / T_s)))


def _start_plant_vehicles(opt: LaunchOptions, mission: Mission, work: Path, env: dict, procs: list,
                          bus_eps: list[str]) -> tuple[_Proc, Path]:
    """One `agentd emulate plants` for all the agents (``work/vehicles.json``): each
    vehicle flies the plant its daemon's machine file (``work/<id>.toml``, with
    ``opt.machine_set``) describes: the driver's plant, start and settings, at its own
    ``vehicle_link`` port. The command timeout is ``opt.vehicle_timeout_s`` when set, else
    the driver's ``command_timeout_s``, the state rate :func:`vehicle_state_rate_hz` of the
    mission's T. The ground truth of every vehicle goes out through
    ``bus_eps``. Returns the host's process as soon as it is started, and its ready file: the
    caller waits for that after starting the daemons, whose drivers say hello every 0.1 s
    until their vehicle answers, so that the two start side by side."""
    from agentd.config.machine import load_machine

    spec = []
    for a in mission.ids:
        cfg = load_machine(work / f"{a}.toml", overrides=opt.machine_set, mission_overrides=opt.mission_overrides)
        st = cfg.driver_settings[opt.driver]
        start = st.start_m if st.start_m is not None else cfg.mission.agents[cfg.mission.index(a)].start_m
        timeout_s = opt.vehicle_timeout_s if opt.vehicle_timeout_s is not None else st.command_timeout_s
        v = {"id": a, "plant": opt.driver, "port": int(st.vehicle_link.rpartition(":")[2]),
             "start_enu_m": [float(c) for c in start], "command_timeout_s": float(timeout_s),
             "state_rate_hz": vehicle_state_rate_hz(mission.mpc.controller.T)}
        if opt.driver == "kinematic":
            v["tau_s"] = float(st.tau_s)
        elif opt.driver == "dynamic":
            v.update(vehicle=st.vehicle, rate_hz=float(st.rate_hz))
        else:
            v["rate_hz"] = float(st.rate_hz)
        spec.append(v)
    spec_path, flag = work / "vehicles.json", work / "vehicles.ready"
    spec_path.write_text(json.dumps(spec, indent=1) + "\n")
    argv = _agentd("emulate", "plants", "--spec", str(spec_path), "--fleet", mission.fleet, "--connect", bus_eps[0],
                   "--ready-file", str(flag))
    p = _Proc(VEHICLE_HOST, argv, work / "vehicles.log")
    p.start(env)
    procs.append(p)
    return p, flag


def _emulator_figures(procs: list[_Proc], problems: list[str]) -> dict:
    """Per agent, from the last line (the JSON summary) of each emulator's log: the
    setpoints it received, its failsafes, the longest gap between setpoints (and a Bebop's
    PCMD periods). The vehicle host's summary has a section per vehicle."""
    emus = {}
    for p in procs:
        if not (p.name.startswith("emulator ") or p.name == VEHICLE_HOST):
            continue
        try:
            last = json.loads(p.log_path.read_text().strip().splitlines()[-1])
            sections = last["vehicles"].items() if p.name == VEHICLE_HOST else [(p.name.split(" ", 1)[1], last)]
            for agent, sec in sections:
                counters = sec.get("counters", {})
                emus[agent] = {
                    "setpoints": counters.get("setpoints", counters.get("pcmd")),
                    "failsafes": sec.get("failsafes"), "max_setpoint_gap_s": sec.get("max_setpoint_gap_s"),
                    "pcmd_period_ms": sec.get("pcmd_period_ms"),
                }
        except (OSError, ValueError, KeyError, IndexError, AttributeError):
            problems.append(f"{p.name}: no summary in its log")
    return emus


def _phase(k: int, n: int, T_s: float, stagger: bool) -> float:
    """Tick phase of the k-th of n daemons: spread evenly over the period when they share
    one machine, so they do not all wake at once and queue for the cores."""
    return round(k * T_s / n, 6) if stagger and n > 1 else 0.0


def _fleet_figures(per_agent: dict, flight_s: float | None) -> dict:
    def vals(key, sub):
        return [a[key][sub] for a in per_agent.values() if isinstance(a.get(key), dict) and a[key].get(sub) is not None]

    cpu = [a["cpu_s"] for a in per_agent.values() if a.get("cpu_s") is not None]
    rss = [a["rss_peak_mb"] for a in per_agent.values() if a.get("rss_peak_mb") is not None]
    return {
        "deadline_misses": sum(a.get("deadline_misses", 0) for a in per_agent.values()),
        # grid times a daemon had no tick for in time and flew its published plan's input (of those,
        # past the plan's end with a last input not at rest: braked); ticks whose late answer was not flown
        "plan_steps": sum(a.get("plan_steps", 0) for a in per_agent.values()),
        "plan_brakes": sum(a.get("plan_brakes", 0) for a in per_agent.values()),
        "late_results": sum(a.get("late_results", 0) for a in per_agent.values()),
        # ticks that kept the plan in force: a neighbour's plan in force was unknown, and in the way
        "unknown_ticks": sum(a.get("unknown_ticks", 0) for a in per_agent.values()),
        "starved_grid_times": sum(a.get("starved_grid_times", 0) for a in per_agent.values()),
        "plan_step_lag_max_ms_worst": max(vals("plan_step_lag_ms", "max"), default=None),
        "fallbacks": sum(a.get("fallbacks", 0) for a in per_agent.values()),
        "tick_lag_p99_ms_worst": max(vals("tick_lag_ms", "p99"), default=None),
        "tick_lag_max_ms_worst": max(vals("tick_lag_ms", "max"), default=None),
        "tick_work_p99_ms_worst": max(vals("tick_work_ms", "p99"), default=None),
        "state_age_median_ms": float(np.median(vals("state_age_ms", "median"))) if vals("state_age_ms", "median") else None,
        "state_age_p99_ms_worst": max(vals("state_age_ms", "p99"), default=None),
        "rss_peak_mb_per_daemon": round(float(np.mean(rss)), 1) if rss else None,
        "cpu_percent_per_daemon": round(100.0 * float(np.mean(cpu)) / flight_s, 1) if cpu and flight_s else None,
        "cpu_s_total": round(float(np.sum(cpu)), 2) if cpu else None,
    }


def _send(session, fleet: str, command: str, offsets=None) -> float:
    """Put a fleet command; returns its stamp (wall time s)."""
    msg = wire.CmdMsg(sender="launcher", seq=time.time_ns() & (2**62 - 1), stamp_s=time.time(), command=command, offsets=offsets or {})
    session.put(wire.cmd_key(fleet, command), wire.encode(msg))
    return msg.stamp_s
