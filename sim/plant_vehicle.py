"""A simulated vehicle in a process of its own: `agentd emulate plant`.

The plant (``kinematic``, ``dynamic`` or ``rotorpy``, as :func:`sim.plant.make_plant`
knows them) is flown by the same wall-clock model the in-daemon drivers use
(:class:`drivers.plant_driver.PlantDriver`: the command watchdog, landing at
:data:`drivers.plant_driver.LAND_SPEED_M_S` to z = 0 and staying landed), but here on a
thread of this process, stepped at :data:`STEP_RATE_HZ`. A daemon speaks to it over
UDP (:class:`drivers.plant_link.PlantLink`); when that daemon dies (SIGKILL), the vehicle
does what a real one does on an offboard-link loss: it flies on its last velocity command
until ``command_timeout_s`` has passed since that command, then brakes to a hover.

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
counted by reason, never fatal. The vehicle's truth (:mod:`sim.truth`) is sampled by an
optional :class:`sim.truth.TruthStream` through :meth:`PlantVehicle.truth_sample`.
"""

from __future__ import annotations

import logging
import math
import secrets
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from agentd.control.errors import InvalidSettings
from drivers import plant_link_proto as proto
from sim.plant import PLANTS

__all__ = ["STEP_RATE_HZ", "EmulatorError", "InvalidVehicleSettings", "PlantVehicle", "PlantVehicleSettings"]

log = logging.getLogger("sim.plant_vehicle")

STEP_RATE_HZ = 200.0  #: plant steps per second (at least; more when a stream asks for more)
RX_TIMEOUT_S = 0.1  #: the receive thread's blocking wait
COUNTERS = ("datagrams", "hellos", "pings", "setpoints", "holds", "lands", "old_seq", "driver_changes",
            "states_sent", "send_errors", "apply_errors")


class EmulatorError(Exception):
    """The vehicle cannot do what was asked (bad settings, the port in use, started twice)."""


class InvalidVehicleSettings(EmulatorError, ValueError):
    """A field of :class:`PlantVehicleSettings` is out of range; the text starts with the field."""


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class PlantVehicleSettings:
    """One simulated vehicle process. Validated when built (:class:`InvalidVehicleSettings`)."""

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


def _flight_model(s: PlantVehicleSettings):
    """The in-daemon plant driver that flies the plant (its watchdog and landing); its
    settings' errors name our fields."""
    from agentd.machine_settings import DynamicDriverSettings, KinematicDriverSettings, RotorpyDriverSettings

    start = np.asarray(s.start_enu_m, float)
    try:
        if s.plant == "kinematic":
            from drivers.kinematic import KinematicDriver

            return KinematicDriver(KinematicDriverSettings(tau_s=s.tau_s, command_timeout_s=s.command_timeout_s), start)
        if s.plant == "dynamic":
            from drivers.dynamic import DynamicDriver

            return DynamicDriver(DynamicDriverSettings(vehicle=s.vehicle, rate_hz=s.rate_hz or 1000.0,
                                                       command_timeout_s=s.command_timeout_s), start)
        try:
            from drivers.rotorpy_driver import RotorpyDriver
        except ImportError as e:  # sim.rotorpy_plant.RotorpyMissing names the extra
            raise EmulatorError(str(e)) from None
        return RotorpyDriver(RotorpyDriverSettings(rate_hz=s.rate_hz or 200.0, command_timeout_s=s.command_timeout_s), start)
    except InvalidSettings as e:  # rate_hz out of the plant's range
        field = e.field.rsplit(".", 1)[-1]
        raise InvalidVehicleSettings(f"{field}: {e.message}") from None


class PlantVehicle:
    """One simulated vehicle serving the plant link; a context manager.

    Two threads: *rx* (blocking receive, validates and applies commands: each advances
    the plant to the moment it arrives, then changes the command) and *step* (advances the
    plant at :data:`STEP_RATE_HZ` or the state rate, whichever is higher, keeps the newest
    state for the state datagrams and the truth, and sends the state datagrams). Both stop
    within a second of :meth:`close`."""

    def __init__(self, settings: PlantVehicleSettings):
        self.settings = s = settings
        self._flight = _flight_model(s)
        self._vid = secrets.randbits(62)
        self._lock, self._tx_lock, self._stop = threading.Lock(), threading.Lock(), threading.Event()
        self._threads: list[threading.Thread] = []
        self._sock: socket.socket | None = None
        self._port = 0
        self._started = self._closed = False
        self._counters = dict.fromkeys(COUNTERS, 0)
        self._bad: dict[str, int] = {}
        self._dest: tuple | None = None  # the address that last sent a valid datagram
        self._sid: int | None = None  # its session
        self._last_seq = -1  # newest seq applied from that session
        self._ack = -1
        self._tx_seq = 0
        self._flying_command_s: float | None = None  # monotonic arrival of the last non-zero velocity, None after hold/land
        self._max_gap_s = 0.0
        self._latest = None  # the step thread's newest (VehicleState, phase, timeouts), from start()

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> PlantVehicle:
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def endpoint(self) -> str:
        return f"udp/{self.settings.host}:{self.port}"

    def start(self) -> None:
        """Bind the socket (EmulatorError naming the endpoint when it is in use) and start."""
        if self._started or self._closed:
            raise EmulatorError("PlantVehicle.start: already started (a vehicle runs once)")
        s = self.settings
        sock = socket.socket(socket.AF_INET6 if ":" in s.host else socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((s.host, s.port))
            sock.settimeout(RX_TIMEOUT_S)
        except OSError as e:
            sock.close()
            raise EmulatorError(f"cannot bind udp/{s.host}:{s.port}: {e.strerror or e}") from None
        self._sock, self._started, self._port = sock, True, sock.getsockname()[1]
        self._flight.start()
        self._latest = (self._flight.state(), self._flight.phase, self._flight.timeouts)
        for name, fn in (("vehicle-rx", self._rx_loop), ("vehicle-step", self._step_loop)):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        """Stop both threads and close the socket. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        with self._tx_lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None
        self._flight.close()

    @property
    def port(self) -> int:
        """The bound UDP port (the one asked for, or the free one picked); 0 before start()."""
        return self._port

    # ------------------------------------------------------------------ observation
    def truth_sample(self):
        """(position (3,) m, velocity (3,) m/s world ENU, yaw rad, wall time s): the plant
        at the step thread's newest step (only that thread steps it)."""
        vs = self._latest[0]
        return vs.position_m, vs.velocity_m_s, vs.yaw_rad, vs.stamp_s

    def snapshot(self) -> dict:
        vs = self._flight.state()
        with self._lock:
            return {"position_enu_m": [float(c) for c in vs.position_m], "velocity_enu_m_s": [float(c) for c in vs.velocity_m_s],
                    "yaw_enu_rad": float(vs.yaw_rad), "phase": self._flight.phase, "failsafes": self._flight.timeouts,
                    "max_setpoint_gap_s": self._max_gap_s, "counters": dict(self._counters), "bad": dict(self._bad),
                    "driver": None if self._dest is None else f"{self._dest[0]}:{self._dest[1]}"}

    # ------------------------------------------------------------------ receiving
    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            sock = self._sock
            if sock is None:
                return
            try:
                data, addr = sock.recvfrom(4096)
            except socket.timeout:
                continue
            except OSError:  # closed under us, or an ICMP error of a datagram we sent: nothing to apply
                if self._stop.is_set():
                    return
                continue
            try:
                self._on_datagram(data, addr)
            except Exception:  # noqa: BLE001 - a bug in one datagram's handling must not ground the vehicle
                log.exception("plant vehicle: applying a datagram failed")
                with self._lock:
                    self._counters["apply_errors"] += 1

    def _on_datagram(self, data: bytes, addr) -> None:
        now = time.monotonic()
        with self._lock:
            self._counters["datagrams"] += 1
        try:
            c = proto.decode_command(data)
        except proto.LinkError as e:
            with self._lock:
                self._bad[e.reason] = self._bad.get(e.reason, 0) + 1
            return
        hello = False
        with self._lock:
            if c.sid != self._sid:
                if self._sid is not None:
                    self._counters["driver_changes"] += 1
                    log.warning("a new driver session from %s:%s takes the vehicle over", *addr[:2])
                self._sid, self._last_seq = c.sid, -1
            elif c.seq <= self._last_seq:
                self._counters["old_seq"] += 1
                return
            self._last_seq = c.seq
            self._dest = addr
            if c.kind == "hello":
                self._counters["hellos"] += 1
                hello = True
            elif c.kind == "ping":
                self._counters["pings"] += 1
            else:
                self._ack = c.seq
                if c.kind == "vel":
                    self._counters["setpoints"] += 1
                    if self._flying_command_s is not None:
                        self._max_gap_s = max(self._max_gap_s, now - self._flying_command_s)
                    self._flying_command_s = now if np.any(c.velocity_world_m_s) else None
                else:
                    self._counters["holds" if c.kind == "hold" else "lands"] += 1
                    self._flying_command_s = None
        if c.kind == "vel":
            self._flight.send_velocity(c.velocity_world_m_s, c.yaw_rate_rad_s)
        elif c.kind == "hold":
            self._flight.hold()
        elif c.kind == "land":
            self._flight.land()
        if hello:
            log.info("driver session from %s:%s", *addr[:2])
            self._send_state()

    # ------------------------------------------------------------------ stepping
    def _step_loop(self) -> None:
        s = self.settings
        period = 1.0 / max(STEP_RATE_HZ, s.state_rate_hz)
        state_period = 1.0 / s.state_rate_hz
        next_t = state_due = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            now = time.monotonic()
            vs = self._flight.state()  # the plant advanced to now
            self._latest = (vs, self._flight.phase, self._flight.timeouts)
            if now >= state_due:
                self._send_state()
                state_due = max(state_due + state_period, now - state_period)
            next_t += period
            if next_t < now - 0.1:  # fell far behind (a stalled machine): do not race to catch up
                next_t = now

    def _send_state(self) -> None:
        """The step thread's newest state to the driver (also the answer to a hello)."""
        vs, phase, timeouts = self._latest
        with self._lock:
            dest = self._dest
            if dest is None:
                return
            self._tx_seq += 1
            data = proto.encode_state(self._tx_seq, vs.stamp_s, vs.position_m, vs.velocity_m_s, vs.yaw_rad,
                                      landed=phase == "landed", landing=phase == "landing", ack=self._ack, vid=self._vid,
                                      plant=self.settings.plant, command_timeout_s=self.settings.command_timeout_s,
                                      timeouts=timeouts)
        with self._tx_lock:
            sock = self._sock
            if sock is None:
                return
            try:
                sock.sendto(data, dest)
                ok = True
            except OSError:  # the driver's socket is gone (a dead daemon): keep flying, keep counting
                ok = False
        with self._lock:
            self._counters["states_sent" if ok else "send_errors"] += 1
