"""Simulated vehicles outside their daemons: `agentd emulate plant` (one) and `agentd emulate
plants` (many in one process, :class:`PlantHost`: what `agentd launch` starts).

The plant (``kinematic``, ``dynamic`` or ``rotorpy``, as :func:`sim.plants.make_plant`
knows them) is flown by the same wall-clock model the in-daemon drivers use
(:class:`drivers.plant_driver.PlantDriver`: the command watchdog, landing at
:data:`drivers.plant_driver.LAND_SPEED_M_S` to z = 0 and staying landed), but here on a
thread of this process, stepped at :data:`STEP_RATE_HZ`. A daemon speaks to it over
UDP (:class:`drivers.plant_link.PlantLink`); when that daemon dies (SIGKILL), the vehicle
does what a real one does on an offboard-link loss: it flies on its last velocity command
until ``command_timeout_s`` has passed since that command, then brakes to a hover.

One implementation for one vehicle and for many: :class:`LinkedVehicle` is one vehicle's
side of the link without sockets or threads (apply a datagram, advance the flight model,
encode the state); :class:`PlantHost` drives N of them with one step thread, one receive
thread (``selectors`` over the N sockets) and an optional truth thread of the caller's
(:meth:`sim.emulators.truth.TruthStream.many`). Each vehicle keeps its own UDP port, flight model,
watchdog, driver session and counters. :class:`PlantVehicle` is the host of one.

Link protocol, version 1 (the codec and the full key list: :mod:`drivers.plant_link_proto`):
UDP datagrams on ``--host:--port``, each one msgpack map ``{v: 1, type, seq, t, ...}``.

- driver -> vehicle: ``hello`` / ``ping`` (keep-alive), ``vel`` (``vel`` [vx, vy, vz] world
  ENU m/s, ``yr`` yaw rate rad/s), ``hold``, ``land``; each with the driver's session id
  ``sid``. A command older (by ``seq``) than one already applied from the same session is
  dropped; a new session takes the vehicle over (a restarted daemon).
- vehicle -> driver: ``state`` (position, velocity, yaw, landed/landing, the newest applied
  ``ack``, its boot id ``vid``, plant, command timeout, timeouts so far) at
  ``state_rate_hz`` (200 Hz), to the address that last sent it a valid datagram; a
  ``hello`` is answered at once.

Every datagram is validated (type, shape, finite values, limits); a bad one is dropped and
counted by reason, never fatal. The vehicle's truth (:mod:`sim.emulators.truth`) is sampled by an
optional :class:`sim.emulators.truth.TruthStream` through :meth:`LinkedVehicle.truth_sample`.

The spec file of `agentd emulate plants` (:func:`load_spec`) is a JSON list of objects,
one per vehicle: ``id`` (its agent id) and the fields of :class:`PlantVehicleSettings`
(``port`` and ``start_enu_m`` required, the others default as there; the truth rate is
the host's).
"""

from __future__ import annotations

import json
import logging
import math
import secrets
import selectors
import socket
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from agentd.control.errors import InvalidSettings
from drivers import plant_link_proto as proto
from sim.plants import PLANTS

__all__ = ["STEP_RATE_HZ", "EmulatorError", "InvalidVehicleSettings", "LinkedVehicle", "PlantHost", "PlantVehicle",
           "PlantVehicleSettings", "load_spec", "vehicles_from_spec"]

log = logging.getLogger("sim.plant_vehicle")

STEP_RATE_HZ = 200.0  #: plant steps per second (at least; more when a stream asks for more)
RX_TIMEOUT_S = 0.1  #: the receive thread's blocking wait
RX_BURST = 64  #: datagrams read from one socket before the receive thread looks at the others
COUNTERS = ("datagrams", "hellos", "pings", "setpoints", "holds", "lands", "old_seq", "driver_changes",
            "states_sent", "send_errors", "apply_errors", "step_errors")


class EmulatorError(Exception):
    """The vehicle cannot do what was asked (bad settings, the port in use, started twice)."""


class InvalidVehicleSettings(EmulatorError, ValueError):
    """A field of :class:`PlantVehicleSettings` is out of range; the text starts with the field."""


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class PlantVehicleSettings:
    """One simulated vehicle. Validated when built (:class:`InvalidVehicleSettings`)."""

    plant: str = "kinematic"  #: kinematic, dynamic or rotorpy
    host: str = "127.0.0.1"  #: address of the UDP socket
    port: int = 0  #: UDP port (0 = any free port)
    start_enu_m: tuple[float, float, float] = (0.0, 0.0, 1.0)  #: start position, hovering, world ENU (m)
    tau_s: float = 0.0  #: kinematic: velocity time constant (s)
    vehicle: str = "generic_1kg"  #: dynamic: parameter set (generic_1kg, bebop2)
    rate_hz: float = 0.0  #: dynamic / rotorpy: the plant's internal rate (Hz); 0 = its default (1000 / 200)
    command_timeout_s: float = 0.5  #: no velocity command for this long: brake to a hover (s); 0 = never
    state_rate_hz: float = 200.0  #: state datagrams to the driver per second (>= 50)
    truth_rate_hz: float = 100.0  #: ground-truth samples per second (>= 1), when a truth stream is attached

    def __post_init__(self) -> None:
        def bad(name: str, what: str) -> InvalidVehicleSettings:
            return InvalidVehicleSettings(f"{name}: must be {what}; got {getattr(self, name)!r}")

        if self.plant not in PLANTS:
            raise bad("plant", " or ".join(PLANTS))
        if not isinstance(self.host, str) or not self.host:
            raise bad("host", "an address of this machine")
        if not isinstance(self.port, int) or isinstance(self.port, bool) or not 0 <= self.port <= 65535:
            raise bad("port", "a UDP port 0-65535 (0 = any free port)")
        p = self.start_enu_m
        if isinstance(p, (str, bytes)) or not hasattr(p, "__len__") or len(p) != 3 or not all(_finite(c) for c in p):
            raise bad("start_enu_m", "3 finite numbers")
        object.__setattr__(self, "start_enu_m", tuple(float(c) for c in p))
        for name in ("tau_s", "command_timeout_s", "rate_hz"):
            if not _finite(getattr(self, name)) or getattr(self, name) < 0:
                raise bad(name, "a finite number >= 0")
        if self.vehicle not in ("generic_1kg", "bebop2"):
            raise bad("vehicle", "generic_1kg or bebop2")
        if not _finite(self.state_rate_hz) or not 50 <= self.state_rate_hz <= 1000:
            raise bad("state_rate_hz", "a rate of 50 to 1000 Hz")
        if not _finite(self.truth_rate_hz) or not 1 <= self.truth_rate_hz <= 1000:
            raise bad("truth_rate_hz", "a rate of 1 to 1000 Hz")


def _flight_model(s: PlantVehicleSettings, log_name: str = ""):
    """The in-daemon plant driver that flies the plant (its watchdog and landing); its
    settings' errors name our fields."""
    from drivers.dynamic import DynamicDriverSettings
    from drivers.kinematic import KinematicDriverSettings
    from drivers.rotorpy_driver import RotorpyDriverSettings

    start = np.asarray(s.start_enu_m, float)
    try:
        if s.plant == "kinematic":
            from drivers.kinematic import KinematicDriver

            return KinematicDriver(KinematicDriverSettings(tau_s=s.tau_s, command_timeout_s=s.command_timeout_s), start,
                                   log_name=log_name)
        if s.plant == "dynamic":
            from drivers.dynamic import DynamicDriver

            return DynamicDriver(DynamicDriverSettings(vehicle=s.vehicle, rate_hz=s.rate_hz or 1000.0,
                                                       command_timeout_s=s.command_timeout_s), start, log_name=log_name)
        from drivers.rotorpy_driver import RotorpyDriver

        if RotorpyDriver.unavailable:  # sim.plants.rotorpy_plant.RotorpyMissing names the extra
            raise EmulatorError(RotorpyDriver.unavailable)
        return RotorpyDriver(RotorpyDriverSettings(rate_hz=s.rate_hz or 200.0, command_timeout_s=s.command_timeout_s), start,
                             log_name=log_name)
    except InvalidSettings as e:  # rate_hz out of the plant's range
        field = e.field.rsplit(".", 1)[-1]
        raise InvalidVehicleSettings(f"{field}: {e.message}") from None


# --------------------------------------------------------------------------- the spec file

#: spec keys: the vehicle's id and the settings fields (the truth rate is the host's, one for all)
SPEC_KEYS = ("id",) + tuple(f.name for f in fields(PlantVehicleSettings) if f.name != "truth_rate_hz")
SPEC_REQUIRED = ("id", "port", "start_enu_m")


def vehicles_from_spec(data, where: str = "spec") -> dict[str, PlantVehicleSettings]:
    """The vehicles of a parsed spec (a list of objects, see the module text), by id in
    order. :class:`InvalidVehicleSettings` in one line naming ``where``, the vehicle and
    the field: unknown or missing keys, a bad id, a duplicate id or port, a bad value."""
    from agentd.config.mission import is_valid_name

    if not isinstance(data, list) or not data:
        raise InvalidVehicleSettings(f"{where}: must be a non-empty JSON list of vehicles (objects); got "
                                     f"{type(data).__name__}{'' if data else ' (empty)'}")
    out: dict[str, PlantVehicleSettings] = {}
    ports: dict[int, str] = {}
    for k, v in enumerate(data):
        name = v.get("id") if isinstance(v, dict) else None
        who = f"{where}: vehicle {k + 1}" + (f" ({name})" if isinstance(name, str) else "")
        if not isinstance(v, dict):
            raise InvalidVehicleSettings(f"{who}: must be an object with {', '.join(SPEC_REQUIRED)}; got {type(v).__name__}")
        unknown = sorted(set(v) - set(SPEC_KEYS))
        if unknown:
            raise InvalidVehicleSettings(f"{who}: unknown key {unknown[0]!r} (keys: {', '.join(SPEC_KEYS)})")
        missing = [key for key in SPEC_REQUIRED if key not in v]
        if missing:
            raise InvalidVehicleSettings(f"{who}: {missing[0]}: required")
        if not is_valid_name(name):
            raise InvalidVehicleSettings(f"{who}: id: must be 1 to 64 characters of [A-Za-z0-9_.-], not starting "
                                         f"with '-' or '.'; got {name!r}")
        if name in out:
            raise InvalidVehicleSettings(f"{who}: id: {name!r} twice")
        try:
            st = PlantVehicleSettings(**{key: val for key, val in v.items() if key != "id"})
        except InvalidVehicleSettings as e:
            raise InvalidVehicleSettings(f"{who}: {e}") from None
        if st.port and st.port in ports:
            raise InvalidVehicleSettings(f"{who}: port: {st.port} is also vehicle {ports[st.port]}'s")
        ports[st.port] = name
        out[name] = st
    return out


def load_spec(path: str) -> dict[str, PlantVehicleSettings]:
    """:func:`vehicles_from_spec` of the JSON file ``path``; an unreadable or malformed file
    is an :class:`InvalidVehicleSettings` naming it."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise InvalidVehicleSettings(f"{path}: cannot read: {e.strerror or e}") from None
    try:
        data = json.loads(text)
    except ValueError as e:
        raise InvalidVehicleSettings(f"{path}: not JSON: {e}") from None
    return vehicles_from_spec(data, path)


# --------------------------------------------------------------------------- one vehicle, no I/O


class LinkedVehicle:
    """One vehicle's side of the plant link, without sockets or threads: a host hands it
    each datagram (:meth:`on_datagram`), advances it (:meth:`step`) and sends what
    :meth:`state_datagram` gives. Safe to drive from two threads (a receiving and a
    stepping one): the link state is under a lock, the flight model has its own."""

    def __init__(self, settings: PlantVehicleSettings, vehicle_id: str = ""):
        self.settings = s = settings
        self.id = vehicle_id
        self.label = f"vehicle {vehicle_id}: " if vehicle_id else ""  #: its messages' prefix ("" for the only one)
        log_name = f"agentd.driver.{s.plant}.{vehicle_id}" if vehicle_id else ""
        self._flight = _flight_model(s, log_name)
        self._vid = secrets.randbits(62)
        self._lock = threading.Lock()
        self.counters = dict.fromkeys(COUNTERS, 0)  #: what happened, by COUNTERS name (read a snapshot)
        self._bad: dict[str, int] = {}
        self._dest: tuple | None = None  # the address that last sent a valid datagram
        self._sid: int | None = None  # its session
        self._last_seq = -1  # newest seq applied from that session
        self._ack = -1
        self._tx_seq = 0
        self._flying_command_s: float | None = None  # monotonic arrival of the last non-zero velocity, None after hold/land
        self._max_gap_s = 0.0
        self._latest = None  # the newest (VehicleState, phase, timeouts) of step(), from start()
        self._state_period_s = 1.0 / s.state_rate_hz
        self._state_due_s = 0.0  # monotonic time the next state datagram is due (from start())

    def start(self) -> None:
        self._flight.start()
        self._latest = (self._flight.state(), self._flight.phase, self._flight.timeouts)
        self._state_due_s = time.monotonic()

    def close(self) -> None:
        self._flight.close()

    # ------------------------------------------------------------------ observation
    def truth_sample(self):
        """(position (3,) m, velocity (3,) m/s world ENU, yaw rad, wall time s): the plant
        at the newest :meth:`step` (only the stepping thread steps it)."""
        vs = self._latest[0]
        return vs.position_m, vs.velocity_m_s, vs.yaw_rad, vs.stamp_s

    def snapshot(self) -> dict:
        vs = self._flight.state()
        with self._lock:
            return {"position_enu_m": [float(c) for c in vs.position_m], "velocity_enu_m_s": [float(c) for c in vs.velocity_m_s],
                    "yaw_enu_rad": float(vs.yaw_rad), "phase": self._flight.phase, "failsafes": self._flight.timeouts,
                    "max_setpoint_gap_s": self._max_gap_s, "counters": dict(self.counters), "bad": dict(self._bad),
                    "driver": None if self._dest is None else f"{self._dest[0]}:{self._dest[1]}"}

    def count(self, name: str) -> None:
        with self._lock:
            self.counters[name] += 1

    # ------------------------------------------------------------------ the link
    def on_datagram(self, data: bytes, addr) -> bool:
        """Validate and apply one datagram from ``addr`` (the plant advances to now, then
        the command changes); True when it was a ``hello``, to be answered with a state at once."""
        now = time.monotonic()
        with self._lock:
            self.counters["datagrams"] += 1
        try:
            c = proto.decode_command(data)
        except proto.LinkError as e:
            with self._lock:
                self._bad[e.reason] = self._bad.get(e.reason, 0) + 1
            return False
        hello = False
        with self._lock:
            if c.sid != self._sid:
                if self._sid is not None:
                    self.counters["driver_changes"] += 1
                    log.warning("%sa new driver session from %s:%s takes the vehicle over", self.label, *addr[:2])
                self._sid, self._last_seq = c.sid, -1
            elif c.seq <= self._last_seq:
                self.counters["old_seq"] += 1
                return False
            self._last_seq = c.seq
            self._dest = addr
            if c.kind == "hello":
                self.counters["hellos"] += 1
                hello = True
            elif c.kind == "ping":
                self.counters["pings"] += 1
            else:
                self._ack = c.seq
                if c.kind == "vel":
                    self.counters["setpoints"] += 1
                    if self._flying_command_s is not None:
                        self._max_gap_s = max(self._max_gap_s, now - self._flying_command_s)
                    self._flying_command_s = now if np.any(c.velocity_world_m_s) else None
                else:
                    self.counters["holds" if c.kind == "hold" else "lands"] += 1
                    self._flying_command_s = None
        if c.kind == "vel":
            self._flight.send_velocity(c.velocity_world_m_s, c.yaw_rate_rad_s)
        elif c.kind == "hold":
            self._flight.hold()
        elif c.kind == "land":
            self._flight.land()
        if hello:
            log.info("%sdriver session from %s:%s", self.label, *addr[:2])
        return hello

    def step(self, now_s: float) -> bool:
        """Advance the plant to the present and keep its state; True when a state datagram
        is due at the monotonic time ``now_s`` (every 1 / ``state_rate_hz``)."""
        vs = self._flight.state()  # the plant advanced to now
        self._latest = (vs, self._flight.phase, self._flight.timeouts)
        if now_s < self._state_due_s:
            return False
        p = self._state_period_s
        self._state_due_s = max(self._state_due_s + p, now_s - p)
        return True

    def state_datagram(self) -> tuple[bytes, tuple] | None:
        """The newest stepped state, encoded, and the driver's address; None before any driver spoke."""
        vs, phase, timeouts = self._latest
        with self._lock:
            dest = self._dest
            if dest is None:
                return None
            self._tx_seq += 1
            data = proto.encode_state(self._tx_seq, vs.stamp_s, vs.position_m, vs.velocity_m_s, vs.yaw_rad,
                                      landed=phase == "landed", landing=phase == "landing", ack=self._ack, vid=self._vid,
                                      plant=self.settings.plant, command_timeout_s=self.settings.command_timeout_s,
                                      timeouts=timeouts)
        return data, dest


# --------------------------------------------------------------------------- the process's threads


class PlantHost:
    """N simulated vehicles (``vehicles``: id -> settings, in order) served by one process;
    a context manager.

    Two threads for all: *rx* (``selectors`` over the N non-blocking sockets: each datagram
    goes to its vehicle's :meth:`LinkedVehicle.on_datagram`, a ``hello`` is answered at
    once) and *step* (every 1 / max(:data:`STEP_RATE_HZ`, the state rates) s: advances
    every vehicle and sends the state datagrams that are due). An error in one vehicle's
    datagram or step is logged and counted (``apply_errors``, ``step_errors``), never
    stops the others. Both threads stop within a second of :meth:`close`."""

    def __init__(self, vehicles: Mapping[str, PlantVehicleSettings]):
        if not vehicles:
            raise EmulatorError("PlantHost: no vehicles")
        self.vehicles: dict[str, LinkedVehicle] = {}
        for vid, st in vehicles.items():
            try:
                self.vehicles[vid] = LinkedVehicle(st, vid)
            except EmulatorError as e:  # a flight model's settings (rate_hz out of the plant's range), rotorpy missing
                if not vid:
                    raise
                raise type(e)(f"vehicle {vid}: {e}") from None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._socks: dict[str, socket.socket] = {}
        self._bound: dict[str, int] = {}  # id -> the port bound
        self._selector: selectors.BaseSelector | None = None
        self._started = self._closed = False
        #: the step thread's period (s): 1 / max(STEP_RATE_HZ, the vehicles' state rates)
        self.step_period_s = 1.0 / max(STEP_RATE_HZ, *(v.settings.state_rate_hz for v in self.vehicles.values()))
        self.step_origin_s = 0.0  #: monotonic time of its first round (its rounds are at origin + k period), from start()
        self.steps = 0  #: step-thread rounds so far
        self.step_lag_max_s = 0.0  #: the latest a round started after it was due (s)
        self.step_work_max_s = 0.0  #: the longest round (all vehicles) took (s)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> PlantHost:
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self, before_threads=None) -> None:
        """Bind every socket (EmulatorError naming the vehicle and the endpoint when one is
        in use: none is left bound), call ``before_threads()`` if given (what the threads
        should inherit, such as a scheduling weight), and start the threads."""
        if self._started or self._closed:
            raise EmulatorError("PlantHost.start: already started (a host runs once)")
        self._started = True
        try:
            for vid, v in self.vehicles.items():
                self._socks[vid] = self._bind(v)
                self._bound[vid] = self._socks[vid].getsockname()[1]
        except EmulatorError:
            self._close_sockets()
            self._closed = True
            raise
        self._selector = sel = selectors.DefaultSelector()
        for vid, sock in self._socks.items():
            sel.register(sock, selectors.EVENT_READ, (self.vehicles[vid], sock))
        if before_threads is not None:
            before_threads()
        for v in self.vehicles.values():
            v.start()
        self.step_origin_s = time.monotonic()
        for name, fn in (("vehicle-rx", self._rx_loop), ("vehicle-step", self._step_loop)):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    @staticmethod
    def _bind(v: LinkedVehicle) -> socket.socket:
        s = v.settings
        sock = socket.socket(socket.AF_INET6 if ":" in s.host else socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((s.host, s.port))
            sock.setblocking(False)
        except OSError as e:
            sock.close()
            raise EmulatorError(f"{v.label}cannot bind udp/{s.host}:{s.port}: {e.strerror or e}") from None
        return sock

    def close(self) -> None:
        """Stop both threads, close the sockets and the flight models. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        if self._selector is not None:
            self._selector.close()
        self._close_sockets()
        for v in self.vehicles.values():
            v.close()

    def _close_sockets(self) -> None:
        for sock in self._socks.values():
            sock.close()

    def port(self, vehicle_id: str) -> int:
        """The bound UDP port of a vehicle (the one asked for, or the free one picked); 0 before start()."""
        return self._bound.get(vehicle_id, 0)

    def endpoint(self, vehicle_id: str) -> str:
        return f"udp/{self.vehicles[vehicle_id].settings.host}:{self.port(vehicle_id)}"

    def snapshot(self) -> dict:
        """Every vehicle's :meth:`LinkedVehicle.snapshot` by id, and the step thread's figures."""
        return {"vehicles": {vid: v.snapshot() for vid, v in self.vehicles.items()},
                "steps": self.steps, "step_lag_max_ms": round(self.step_lag_max_s * 1e3, 2),
                "step_work_max_ms": round(self.step_work_max_s * 1e3, 2)}

    # ------------------------------------------------------------------ the threads
    def _rx_loop(self) -> None:
        sel = self._selector
        while not self._stop.is_set():
            try:
                events = sel.select(RX_TIMEOUT_S)
            except (OSError, ValueError):  # closed under us
                if self._stop.is_set():
                    return
                continue
            for key, _ in events:
                v, sock = key.data
                for _ in range(RX_BURST):
                    try:
                        data, addr = sock.recvfrom(4096)
                    except BlockingIOError:
                        break
                    except OSError:  # closed under us, or an ICMP error of a datagram we sent: nothing to apply
                        break
                    try:
                        if v.on_datagram(data, addr):
                            self._send_state(v, sock)
                    except Exception:  # noqa: BLE001 - a bug in one datagram's handling must not ground the vehicles
                        log.exception("%sapplying a datagram failed", v.label)
                        v.count("apply_errors")

    def _step_loop(self) -> None:
        pairs = [(v, self._socks[vid]) for vid, v in self.vehicles.items()]
        period, next_t = self.step_period_s, self.step_origin_s
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            now = time.monotonic()
            self.step_lag_max_s = max(self.step_lag_max_s, now - next_t)
            for v, sock in pairs:
                try:
                    if v.step(now):
                        self._send_state(v, sock)
                except Exception:  # noqa: BLE001 - one vehicle's failure must not stop the others
                    log.exception("%sstepping failed", v.label)
                    v.count("step_errors")
            self.steps += 1
            done = time.monotonic()
            self.step_work_max_s = max(self.step_work_max_s, done - now)
            next_t += period
            if next_t < done - 0.1:  # fell far behind (a stalled machine): do not race to catch up, keep the grid
                next_t += math.ceil((done - next_t) / period) * period

    @staticmethod
    def _send_state(v: LinkedVehicle, sock: socket.socket) -> None:
        out = v.state_datagram()
        if out is None:
            return
        try:
            sock.sendto(*out)
            ok = True
        except OSError:  # the driver's socket is gone (a dead daemon), a full buffer: keep flying, keep counting
            ok = False
        v.count("states_sent" if ok else "send_errors")


class PlantVehicle:
    """One simulated vehicle serving the plant link (`agentd emulate plant`): the
    :class:`PlantHost` of one; a context manager."""

    def __init__(self, settings: PlantVehicleSettings):
        self.settings = settings
        self.host = PlantHost({"": settings})
        self._vehicle = self.host.vehicles[""]

    def __enter__(self) -> PlantVehicle:
        self.host.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        """Bind the socket (EmulatorError naming the endpoint when it is in use) and start."""
        self.host.start()

    def close(self) -> None:
        self.host.close()

    @property
    def port(self) -> int:
        """The bound UDP port (the one asked for, or the free one picked); 0 before start()."""
        return self.host.port("")

    @property
    def endpoint(self) -> str:
        return self.host.endpoint("")

    def truth_sample(self):
        return self._vehicle.truth_sample()

    def snapshot(self) -> dict:
        return self._vehicle.snapshot()
