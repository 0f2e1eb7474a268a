"""A PX4-like vehicle for an offboard companion: MAVLink 2 over UDP, real sockets.

It binds its own UDP socket on ``host`` (ephemeral port, :attr:`PX4Emulator.local_port`)
and SENDS to the companion's ``port``, as PX4 SITL's offboard link sends to 14540; a
companion on pymavlink ``udpin:HOST:PORT`` or MAVSDK ``udpin://HOST:PORT`` answers the
last sender, i.e. this socket. As PX4 does:

- Modes (``custom_mode = main << 16 | sub << 24``): powers on disarmed in Hold (4 AUTO /
  3 LOITER), as PX4 without RC; 6 OFFBOARD; 4/2 TAKEOFF; 4/6 LAND. Modes needing RC, a
  mission or a home: TEMPORARILY_REJECTED, "Switching to ... is currently not available".
- OFFBOARD is accepted only while setpoints have streamed at ``offboard_min_rate_hz`` or
  faster (no longer gap) for the last :data:`OFFBOARD_READY_WINDOW_S`, else
  TEMPORARILY_REJECTED. In OFFBOARD, no setpoint for ``offboard_loss_timeout_s``
  (COM_OF_LOSS_T) is the offboard-loss failsafe: Hold, still armed; it never goes back.
- Every refusal sends a STATUSTEXT with the reason, just before its COMMAND_ACK.
- On the ground it neither slides nor turns: only climbing moves it (in OFFBOARD or by
  NAV_TAKEOFF). A touchdown disarms it ``land_disarm_delay_s`` later (COM_DISARM_LAND).
- Hold brakes (a first-order plant stops at ``p + v tau``) and keeps that point.
- Parameters (:mod:`sim.emulators.px4_params`, a few real PX4 names whose values are true of it):
  PARAM_REQUEST_LIST is answered with one PARAM_VALUE each, PARAM_REQUEST_READ by name or
  index, PARAM_SET with the stored value (a flown one, e.g. COM_OF_LOSS_T, takes effect
  at once: :attr:`PX4Emulator.settings` is replaced). An unknown name, or a PARAM_SET of
  the wrong type, gets no answer; an unknown index gets the STATUSTEXT "[pm] unknown
  param ID: N", as in PX4 1.x releases (some log it only; PX4 main since late 2025
  answers both with PARAM_ERROR, in no release yet). Unlike PX4, a value the settings
  refuse (say COM_OF_LOSS_T <= 0) is not stored: the answer is the unchanged value.

Left out: RC, GPS, global position and home (NAV_TAKEOFF's param7 is metres above the
power-on ground: home AMSL is 0 here), missions, the rest of PX4's parameters and the
_HASH_CHECK pseudo-parameter of QGroundControl's cache, pre-flight auto-disarm
(COM_DISARM_PRFLT), link-loss failsafes, battery, position/attitude setpoints, signing.
The plant (:class:`Plant`, default :class:`sim.plants.kinematic.KinematicPlant`; with
``plant="dynamic"`` the 12-state quadrotor of :mod:`sim.plants.dynamic`, whose true roll and
pitch are then reported in ATTITUDE) lives in world ENU; NED (origin ``start_enu_m``, on the ground) exists only at the MAVLink edge.
"""

from __future__ import annotations

import collections
import logging
import math
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from pymavlink.dialects.v20 import common as mav

from drivers.frames import enu_to_ned, vel_enu_to_ned, vel_ned_to_enu, wrap_pi, yaw_enu_to_ned, yaw_ned_to_enu
from sim.plants.kinematic import KinematicPlant
from sim.plants import Plant  # (what the emulator flies; it writes position/velocity back to keep it above the ground)
from sim.emulators import px4_params  # (the parameters it serves)

__all__ = ["EmulatorError", "EmulatorSettings", "InvalidEmulatorSettings", "Plant", "PX4Emulator",
           "MODE_HOLD", "MODE_LAND", "MODE_OFFBOARD", "MODE_TAKEOFF", "VELOCITY_TYPE_MASKS"]

log = logging.getLogger("sim.px4")

#: PX4 (main, sub) custom modes
MODE_HOLD, MODE_OFFBOARD, MODE_TAKEOFF, MODE_LAND = (4, 3), (6, 0), (4, 2), (4, 6)
_MODE_NAMES = {(1, 0): "Manual", (2, 0): "Altitude", (3, 0): "Position", (4, 1): "Ready", (4, 2): "Takeoff",
               (4, 3): "Hold", (4, 4): "Mission", (4, 5): "Return", (4, 6): "Land", (5, 0): "Acro",
               (6, 0): "Offboard", (7, 0): "Stabilized"}
FORCE_DISARM_MAGIC = 21196  #: param2 of MAV_CMD_COMPONENT_ARM_DISARM that disarms in the air
#: type masks of SET_POSITION_TARGET_LOCAL_NED flown as velocity control: velocity + yaw,
#: velocity + yaw rate, velocity only (position, acceleration, force ignored)
VELOCITY_TYPE_MASKS = frozenset({2503, 1479, 3527})
_IGNORE_YAW, _IGNORE_YAW_RATE = 1024, 2048
OFFBOARD_READY_WINDOW_S = 1.0  #: setpoints must have streamed this long before OFFBOARD is accepted
STEP_RATE_HZ = 200.0  #: plant steps per second
RX_TIMEOUT_S = 0.1  #: the receive thread's blocking wait
GRAVITY_M_S2 = 9.81
MAX_TILT_RAD = math.radians(35.0)
AIRBORNE_HEIGHT_M = 0.05  #: above the ground by this much = in the air
HOLD_GAIN_1_S = 1.5  #: position loop of Hold / Takeoff / Land (1/s)
YAW_GAIN_1_S = 4.0  #: yaw setpoint tracking (1/s)
SETPOINT_LOG_MAXLEN = 100_000
COUNTERS = ("datagrams", "setpoints", "setpoints_ignored", "commands", "denied", "unsupported",
            "unknown_messages", "wrong_target", "bad_frames", "send_errors", "param_requests", "param_refused")
_STREAMS = (mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)


class EmulatorError(Exception):
    """The emulator cannot do what was asked (bad settings, started twice)."""


class InvalidEmulatorSettings(EmulatorError, ValueError):
    """A field of :class:`EmulatorSettings` is out of range."""



@dataclass(frozen=True)
class EmulatorSettings:
    """One emulated PX4 vehicle. Validated when built (:class:`InvalidEmulatorSettings`)."""

    sysid: int = 1  #: the vehicle's MAVLink system id
    compid: int = 1  #: the autopilot's component id
    port: int = 14540  #: the companion's UDP port on ``host`` the emulator sends to
    host: str = "127.0.0.1"  #: the companion's address (the emulator binds an ephemeral port here)
    start_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: power-on position in world ENU = local NED origin, on the ground (m)
    offboard_loss_timeout_s: float = 1.0  #: COM_OF_LOSS_T: no setpoint this long in OFFBOARD -> Hold (s)
    offboard_min_rate_hz: float = 2.0  #: setpoint rate needed before OFFBOARD is accepted (Hz)
    position_rate_hz: float = 50.0  #: LOCAL_POSITION_NED (Hz)
    attitude_rate_hz: float = 50.0  #: ATTITUDE (Hz)
    ext_state_rate_hz: float = 5.0  #: EXTENDED_SYS_STATE (Hz)
    heartbeat_rate_hz: float = 1.0  #: HEARTBEAT (Hz)
    velocity_tau_s: float = 0.15  #: first-order velocity response of the default plant (s)
    max_speed_m_s: float = 5.0  #: horizontal speed limit of any command (MPC_XY_VEL_MAX, m/s)
    max_climb_speed_m_s: float = 5.0  #: climb speed limit of any command (MPC_Z_VEL_MAX_UP, m/s)
    max_descent_speed_m_s: float = 5.0  #: descent speed limit of any command (MPC_Z_VEL_MAX_DN, m/s)
    takeoff_altitude_m: float = 2.5  #: MIS_TAKEOFF_ALT: MAV_CMD_NAV_TAKEOFF with param7 NaN climbs this high above the ground (m)
    land_speed_m_s: float = 0.7  #: descent speed of LAND (MPC_LAND_SPEED, m/s)
    deny_arm: bool = False  #: refuse arming (COMMAND_ACK DENIED), for tests of refused commands
    deny_offboard: bool = False  #: refuse OFFBOARD (COMMAND_ACK DENIED)
    start_yaw_enu_rad: float = 0.0  #: power-on heading, ENU (rad; 0 = facing east)
    takeoff_speed_m_s: float = 1.5  #: climb speed of TAKEOFF (MPC_TKO_SPEED, m/s)
    land_disarm_delay_s: float = 2.0  #: COM_DISARM_LAND: disarm this long after a touchdown (s)
    max_yaw_rate_rad_s: float = math.radians(200.0)  #: yaw rate limit (MC_YAWRATE_MAX, rad/s)
    plant: str = "kinematic"  #: "kinematic" (first-order, velocity_tau_s) or "dynamic" (12-state quadrotor, sim.plants.dynamic)
    vehicle: str = "generic_1kg"  #: parameter set of the dynamic plant (sim.plants.quadrotor.VEHICLES)

    def __post_init__(self) -> None:
        def bad(name: str, what: str) -> InvalidEmulatorSettings:
            return InvalidEmulatorSettings(f"{name}: must be {what}; got {getattr(self, name)!r}")

        if self.plant not in ("kinematic", "dynamic"):
            raise bad("plant", '"kinematic" or "dynamic"')
        from sim.plants.quadrotor import VEHICLES

        if self.vehicle not in VEHICLES:
            raise bad("vehicle", "one of " + ", ".join(sorted(VEHICLES)))

        for name, hi in (("sysid", 255), ("compid", 255), ("port", 65535)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= hi:
                raise bad(name, f"an integer 1-{hi}")
        if not isinstance(self.host, str) or not self.host:
            raise bad("host", "a host name or address")
        p = self.start_enu_m
        if isinstance(p, (str, bytes)) or not hasattr(p, "__len__") or len(p) != 3 or not all(_finite(c) for c in p):
            raise bad("start_enu_m", "3 finite numbers")
        object.__setattr__(self, "start_enu_m", tuple(float(c) for c in p))  # a list from a file is fine too
        positive = ("offboard_loss_timeout_s", "offboard_min_rate_hz", "position_rate_hz", "attitude_rate_hz",
                    "ext_state_rate_hz", "heartbeat_rate_hz", "max_speed_m_s", "max_climb_speed_m_s",
                    "max_descent_speed_m_s", "takeoff_altitude_m",
                    "land_speed_m_s", "takeoff_speed_m_s", "max_yaw_rate_rad_s")
        nonnegative = ("velocity_tau_s", "land_disarm_delay_s")
        for name in positive + nonnegative + ("start_yaw_enu_rad",):
            v = getattr(self, name)
            if not _finite(v) or (name in positive and v <= 0) or (name in nonnegative and v < 0):
                raise bad(name, "a finite number" + (" > 0" if name in positive else " >= 0" if name in nonnegative else ""))
        for name in ("deny_arm", "deny_offboard"):
            if not isinstance(getattr(self, name), bool):
                raise bad(name, "true or false")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _as_int(x: float, default: int = -1) -> int:
    """A float command parameter as an integer (NaN and infinities: ``default``)."""
    return int(x) if math.isfinite(x) else default


def _clamp(x: float, lim: float) -> float:
    return max(-lim, min(lim, x))


class _Sender:
    """The file object of the transmitting pymavlink MAVLink: one datagram per message."""

    def __init__(self, emu: PX4Emulator):
        self._emu = emu

    def write(self, buf: bytes) -> None:  # called with the tx lock held, the socket open
        try:
            self._emu._sock.sendto(buf, self._emu._dest)
        except OSError:  # nobody listening, interface gone: PX4 keeps sending regardless
            self._emu._bump("send_errors")  # (the state lock is never held around the tx lock)


class PX4Emulator:
    """One PX4-like vehicle; a context manager (``with PX4Emulator(s) as emu:``).

    Two threads: *rx* (blocking receive with :data:`RX_TIMEOUT_S`, decodes and executes)
    and *step* (plant at :data:`STEP_RATE_HZ`, failsafes, telemetry at the configured
    rates). Both stop within one second of :meth:`close`. Shared state is locked.

    :attr:`settings` is what it flies by now: the given settings, replaced by a copy with
    one field changed when a PARAM_SET changes a parameter that is flown (validated as
    when built).
    """

    def __init__(self, settings: EmulatorSettings, *, plant: Plant | None = None):
        self.settings = s = settings
        if plant is None and s.plant == "dynamic":
            from sim.plants.dynamic import DynamicPlant

            plant = DynamicPlant.at(s.start_enu_m, s.vehicle, yaw_rad=s.start_yaw_enu_rad, ground_z_m=s.start_enu_m[2])
        self._plant: Plant = plant if plant is not None else KinematicPlant.at(s.start_enu_m, tau_s=s.velocity_tau_s)
        self._origin_enu_m = np.asarray(s.start_enu_m, float)
        self._ground_z_m = float(s.start_enu_m[2])
        self._dest = (s.host, s.port)
        self._lock, self._tx_lock, self._stop = threading.RLock(), threading.Lock(), threading.Event()
        self._threads: list[threading.Thread] = []
        self._sock: socket.socket | None = None
        self._started = self._closed = False
        self._tx = mav.MAVLink(_Sender(self), s.sysid, s.compid)
        self._t0 = time.monotonic()
        self._stepped_wall_s = time.time()  # wall time of the newest plant step
        self._log: collections.deque = collections.deque(maxlen=SETPOINT_LOG_MAXLEN)
        self._counters = dict.fromkeys(COUNTERS, 0)
        self._params = px4_params.initial_values(s)  # name -> value (REAL32 as float32, INT32 as int)
        self._texts: list[tuple[int, str]] = []  # STATUSTEXTs to send once the lock is released
        # vehicle
        self._armed, self._mode, self._in_air = False, MODE_HOLD, False
        self._landed_since: float | None = None
        self._target_enu_m = np.asarray(self._plant.position_m, float).copy()  # Hold/Takeoff/Land target
        self._yaw_ned_rad = yaw_enu_to_ned(s.start_yaw_enu_rad)
        self._yaw_rate_rad_s = 0.0
        self._roll_pitch_rad, self._roll_pitch_rate_rad_s = (0.0, 0.0), (0.0, 0.0)
        # offboard stream
        self._sp_vel_ned_m_s = np.zeros(3)
        self._sp_yaw_ned_rad: float | None = None
        self._sp_yaw_rate_rad_s: float | None = None
        self._last_setpoint: dict | None = None
        self._last_sp_s: float | None = None
        self._stream_start_s: float | None = None
        self._offboard_since_s, self._max_gap_s, self._failsafes = 0.0, 0.0, 0
        # telemetry streams: message id -> interval (s) or None (off), and next due time
        rates = (s.heartbeat_rate_hz, s.attitude_rate_hz, s.position_rate_hz, s.ext_state_rate_hz)
        self._interval_s = {i: 1.0 / r for i, r in zip(_STREAMS, rates)}
        self._default_interval_s = dict(self._interval_s)
        self._due_s = dict.fromkeys(self._interval_s, 0.0)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> PX4Emulator:
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        """Bind the socket and start both threads; the first heartbeat goes out at once."""
        if self._started or self._closed:
            raise EmulatorError("PX4Emulator.start: already started (an emulator runs once)")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.settings.host, 0))
            sock.settimeout(RX_TIMEOUT_S)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)  # bursts queue, not drop
        except OSError as e:
            sock.close()
            raise EmulatorError(f"PX4Emulator: cannot bind a UDP socket on {self.settings.host}: {e}") from e
        self._sock, self._started, self._t0 = sock, True, time.monotonic()
        self._due_s = dict.fromkeys(self._interval_s, self._t0)
        for name, fn in (("px4-rx", self._rx_loop), ("px4-step", self._step_loop)):
            t = threading.Thread(target=fn, name=f"{name}-{self.settings.sysid}", daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        """Stop both threads (within 1 s) and close the socket. Idempotent."""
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

    @property
    def local_port(self) -> int:
        """The emulator's own UDP port (where the companion's answers arrive); 0 before start()."""
        sock = self._sock
        return sock.getsockname()[1] if sock is not None else 0

    # ------------------------------------------------------------------ observation
    @property
    def setpoint_log(self) -> list[tuple[float, float, float, float, float]]:
        """A copy of the accepted velocity setpoints: (arrival time.time() s, vx, vy, vz NED m/s
        after any body-frame rotation, yaw rate rad/s or NaN when not used); the newest
        :data:`SETPOINT_LOG_MAXLEN`."""
        with self._lock:
            return list(self._log)

    def truth_sample(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The true pose for the referee (:mod:`sim.emulators.truth`): position (3,) m and velocity (3,)
        m/s world ENU, yaw (ENU rad), and the wall time of the plant step they are from."""
        with self._lock:
            return (np.array(self._plant.position_m, float), np.array(self._plant.velocity_m_s, float),
                    yaw_ned_to_enu(self._yaw_ned_rad), self._stepped_wall_s)

    def snapshot(self) -> dict:
        """A thread-safe copy of the vehicle's state and counters."""
        with self._lock:
            p, v = self._plant.position_m, self._plant.velocity_m_s
            return {
                "time_boot_s": time.monotonic() - self._t0, "position_enu_m": [float(c) for c in p],
                "velocity_enu_m_s": [float(c) for c in v], "yaw_enu_rad": yaw_ned_to_enu(self._yaw_ned_rad),
                "armed": self._armed, "main_mode": self._mode[0], "sub_mode": self._mode[1],
                "mode": _MODE_NAMES.get(self._mode, str(self._mode)), "landed_state": self._landed_state(),
                "in_air": self._in_air, "last_setpoint": dict(self._last_setpoint) if self._last_setpoint else None,
                "counters": dict(self._counters), "max_setpoint_gap_s": self._max_gap_s, "failsafes": self._failsafes,
                "parameters": dict(self._params),
            }

    def _bump(self, counter: str) -> None:
        with self._lock:
            self._counters[counter] += 1

    # ------------------------------------------------------------------ sending
    def _send(self, msg) -> None:
        with self._tx_lock:
            if self._sock is not None:
                self._tx.send(msg)

    def _say(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (sent by :meth:`_flush_texts` outside the state lock)."""
        self._texts.append((severity, text))

    def _flush_texts(self) -> None:
        with self._lock:
            texts, self._texts = self._texts, []
        for severity, text in texts:
            self._send(self._tx.statustext_encode(severity, text.encode("utf-8")[:50]))

    def _time_boot_ms(self, now: float) -> int:
        return int((now - self._t0) * 1000.0) & 0xFFFFFFFF

    def _telemetry(self, msg_id: int, now: float):
        """One telemetry message (call with the lock held)."""
        if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self._armed else 0)
            status = mav.MAV_STATE_ACTIVE if self._armed else mav.MAV_STATE_STANDBY
            custom = (self._mode[0] << 16) | (self._mode[1] << 24)
            return self._tx.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, custom, status)
        if msg_id == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p = enu_to_ned(self._plant.position_m, self._origin_enu_m)
            v = vel_enu_to_ned(self._plant.velocity_m_s)
            return self._tx.local_position_ned_encode(self._time_boot_ms(now), *map(float, p), *map(float, v))
        if msg_id == mav.MAVLINK_MSG_ID_ATTITUDE:
            (roll, pitch), (droll, dpitch) = self._roll_pitch_rad, self._roll_pitch_rate_rad_s
            return self._tx.attitude_encode(self._time_boot_ms(now), roll, pitch, self._yaw_ned_rad, droll, dpitch,
                                            self._yaw_rate_rad_s)
        if msg_id == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return self._tx.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, self._landed_state())
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
            version = (1 << 24) | (15 << 16) | (0 << 8) | mav.FIRMWARE_VERSION_TYPE_OFFICIAL  # reported as PX4 1.15.0
            return self._tx.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                     self.settings.sysid)
        return None

    # ------------------------------------------------------------------ receiving
    def _rx_loop(self) -> None:
        sock = self._sock
        while not self._stop.is_set():
            try:
                data, _addr = sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:  # transient, or the socket closing: do not spin
                self._stop.wait(0.01)
                continue
            try:
                self._on_datagram(data, time.monotonic())
            except Exception:  # a bug of ours must not kill the link: log it, count it, go on
                log.exception("px4 emulator: failed to handle a datagram")
                self._bump("bad_frames")
            self._flush_texts()

    def _on_datagram(self, data: bytes, now: float) -> None:
        """Decode one datagram (a fresh parser each: a bad one cannot spoil the next)."""
        self._bump("datagrams")
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed input even when robust
            msgs = [None]
        if parser.buf_len() > 0:  # a truncated message at the end
            msgs.append(None)
        for m in msgs:
            if m is None or m.get_type() == "BAD_DATA":
                self._bump("bad_frames")
            elif m.get_type().startswith("UNKNOWN_"):
                self._bump("unknown_messages")
            else:
                self._on_message(m, now)

    def _on_message(self, m, now: float) -> None:
        s, t = self.settings, m.get_type()
        if t == "HEARTBEAT":
            return  # the companion's keep-alive: PX4's link-loss checks are not emulated
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            if m.target_system not in (0, s.sysid) or m.target_component not in (0, s.compid):
                return self._bump("wrong_target")
            p = [m.param1, m.param2, m.param3, m.param4]
            p += [m.param5, m.param6, m.param7] if t == "COMMAND_LONG" else [float(m.x), float(m.y), m.z]
            self._on_command(m, int(m.command), p, now)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if m.target_system != s.sysid or m.target_component not in (0, s.compid):
                return self._bump("wrong_target")
            self._on_setpoint(m, now)
        elif t in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if m.target_system != s.sysid or m.target_component not in (0, s.compid):
                return self._bump("wrong_target")
            self._on_param(m)
        else:
            self._bump("unknown_messages")

    def _on_param(self, m) -> None:
        """The parameter protocol, as PX4's ``mavlink_parameters.cpp`` (see the module docstring)."""
        t, table = m.get_type(), px4_params.PARAMS
        with self._lock:
            self._counters["param_requests"] += 1
            if t == "PARAM_REQUEST_LIST":
                out = list(range(len(table)))
            elif t == "PARAM_REQUEST_READ" and m.param_index >= 0:
                out = [m.param_index] if m.param_index < len(table) else []
                if not out:
                    self._say(mav.MAV_SEVERITY_INFO, f"[pm] unknown param ID: {m.param_index}")
            else:
                i = px4_params.INDEX.get(m.param_id)
                out = [] if i is None else [i]
                if i is not None and t == "PARAM_SET":
                    p = table[i]
                    if m.param_type != p.param_type:
                        out = []
                    else:
                        value = px4_params.from_wire(p, m.param_value)
                        try:
                            self.settings = px4_params.accept(p, value, self.settings)
                            self._params[p.name] = value
                        except ValueError as e:  # not stored: the answer is the unchanged value
                            log.info("px4 emulator: PARAM_SET refused: %s", e)
                            self._counters["param_refused"] += 1
            if not out:
                self._counters["param_refused"] += 1
            replies = [self._param_value(i) for i in out]
        self._flush_texts()
        for r in replies:
            self._send(r)

    def _param_value(self, i: int):
        """PARAM_VALUE of the parameter at index ``i`` (lock held)."""
        p, table = px4_params.PARAMS[i], px4_params.PARAMS
        return self._tx.param_value_encode(p.name.encode("ascii"), px4_params.to_wire(p, self._params[p.name]),
                                           p.param_type, len(table), i)

    def _on_command(self, m, command: int, p: list[float], now: float) -> None:
        extra: list[int] = []
        with self._lock:
            self._counters["commands"] += 1
            result = self._execute(command, p, now, extra)
            if result == mav.MAV_RESULT_UNSUPPORTED:
                self._counters["unsupported"] += 1
            elif result != mav.MAV_RESULT_ACCEPTED:
                self._counters["denied"] += 1
            replies = [self._telemetry(i, now) for i in extra]
        self._flush_texts()  # the reason first, so a companion has it when the ack arrives
        self._send(self._tx.command_ack_encode(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
        for r in replies:
            self._send(r)

    def _on_setpoint(self, m, now: float) -> None:
        mask, frame = m.type_mask & 0xFFF, m.coordinate_frame
        vel = (m.vx, m.vy, m.vz)
        use_yaw, use_rate = not mask & _IGNORE_YAW, not mask & _IGNORE_YAW_RATE
        ok = (frame in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_NED) and mask in VELOCITY_TYPE_MASKS
              and all(math.isfinite(c) for c in vel) and (not use_yaw or math.isfinite(m.yaw))
              and (not use_rate or math.isfinite(m.yaw_rate)))
        with self._lock:
            if not ok:
                return self._bump("setpoints_ignored")
            v = np.array(vel, float)
            if frame == mav.MAV_FRAME_BODY_NED:  # forward-right-down, rotated by the heading only
                c, sn = math.cos(self._yaw_ned_rad), math.sin(self._yaw_ned_rad)
                v = np.array([c * v[0] - sn * v[1], sn * v[0] + c * v[1], v[2]])
            self._sp_vel_ned_m_s = v
            self._sp_yaw_ned_rad = wrap_pi(float(m.yaw)) if use_yaw else None
            self._sp_yaw_rate_rad_s = float(m.yaw_rate) if use_rate else None
            if self._last_sp_s is not None and self._mode == MODE_OFFBOARD:
                self._max_gap_s = max(self._max_gap_s, now - self._last_sp_s)
            if self._last_sp_s is None or now - self._last_sp_s > 1.0 / self.settings.offboard_min_rate_hz:
                self._stream_start_s = now  # a new stream begins
            self._last_sp_s = now
            self._counters["setpoints"] += 1
            wall = time.time()
            self._log.append((wall, float(v[0]), float(v[1]), float(v[2]),
                              self._sp_yaw_rate_rad_s if use_rate else math.nan))
            self._last_setpoint = {"time_s": wall, "source_system": m.get_srcSystem(), "frame": frame,
                                   "type_mask": m.type_mask, "velocity_ned_m_s": [float(c) for c in v],
                                   "yaw_ned_rad": self._sp_yaw_ned_rad, "yaw_rate_rad_s": self._sp_yaw_rate_rad_s}

    # ------------------------------------------------------------------ commands
    def _refuse(self, result: int, text: str) -> int:
        self._say(mav.MAV_SEVERITY_CRITICAL, text)
        return result

    def _offboard_ready(self, now: float) -> bool:
        if self._last_sp_s is None or self._stream_start_s is None:
            return False
        fresh = now - self._last_sp_s <= 1.0 / self.settings.offboard_min_rate_hz
        return fresh and now - self._stream_start_s >= OFFBOARD_READY_WINDOW_S

    def _execute(self, command: int, p: list[float], now: float, extra: list[int]) -> int:
        """Carry out one command (lock held); returns the MAV_RESULT."""
        s = self.settings
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                if s.deny_arm:
                    return self._refuse(mav.MAV_RESULT_DENIED, "Arming denied: refused by this vehicle (deny_arm)")
                if not self._armed:
                    self._armed, self._landed_since = True, None
                    self._target_enu_m = np.asarray(self._plant.position_m, float).copy()
                return mav.MAV_RESULT_ACCEPTED
            if self._armed and self._in_air and p[1] != FORCE_DISARM_MAGIC:
                return self._refuse(mav.MAV_RESULT_DENIED, "Disarming denied: not landed")
            self._disarm()
            return mav.MAV_RESULT_ACCEPTED
        if command == mav.MAV_CMD_DO_SET_MODE:
            if not _as_int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return self._refuse(mav.MAV_RESULT_DENIED, "Mode change denied: only PX4 custom modes")
            main, sub = _as_int(p[1]), _as_int(p[2], 0)
            if main == MODE_OFFBOARD[0]:
                if s.deny_offboard:
                    return self._refuse(mav.MAV_RESULT_DENIED, "Offboard denied: refused by this vehicle")
                if not self._offboard_ready(now):
                    return self._refuse(mav.MAV_RESULT_TEMPORARILY_REJECTED,
                                        "Switching to Offboard is currently not available")
                if self._mode != MODE_OFFBOARD:
                    self._mode, self._offboard_since_s = MODE_OFFBOARD, now
                return mav.MAV_RESULT_ACCEPTED
            if (main, sub) == MODE_HOLD:
                if self._mode != MODE_HOLD:
                    self._enter_hold()
                return mav.MAV_RESULT_ACCEPTED
            if (main, sub) == MODE_TAKEOFF:
                return self._execute(mav.MAV_CMD_NAV_TAKEOFF, [math.nan] * 7, now, extra)
            if (main, sub) == MODE_LAND:
                return self._execute(mav.MAV_CMD_NAV_LAND, [math.nan] * 7, now, extra)
            name = _MODE_NAMES.get((main, sub), f"mode {main}/{sub}")
            return self._refuse(mav.MAV_RESULT_TEMPORARILY_REJECTED, f"Switching to {name} is currently not available")
        if command == mav.MAV_CMD_NAV_TAKEOFF:
            if not self._armed:
                return self._refuse(mav.MAV_RESULT_DENIED, "Takeoff denied: vehicle not armed")
            alt_m = p[6] if math.isfinite(p[6]) else s.takeoff_altitude_m
            if alt_m <= AIRBORNE_HEIGHT_M:
                return self._refuse(mav.MAV_RESULT_DENIED, f"Takeoff denied: altitude {alt_m:g} m too low")
            pos = np.asarray(self._plant.position_m, float)
            self._target_enu_m = np.array([pos[0], pos[1], self._ground_z_m + alt_m])
            self._mode = MODE_TAKEOFF
            return mav.MAV_RESULT_ACCEPTED
        if command == mav.MAV_CMD_NAV_LAND:
            pos = np.asarray(self._plant.position_m, float)
            self._target_enu_m = np.array([pos[0], pos[1], self._ground_z_m])
            self._mode = MODE_LAND
            return mav.MAV_RESULT_ACCEPTED
        if command in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION if command != mav.MAV_CMD_REQUEST_MESSAGE else _as_int(p[0])
            if msg_id not in _STREAMS and msg_id != mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                return mav.MAV_RESULT_UNSUPPORTED
            extra.append(msg_id)
            return mav.MAV_RESULT_ACCEPTED
        if command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = _as_int(p[0]), p[1]
            if msg_id not in self._interval_s or not math.isfinite(interval_us):
                return mav.MAV_RESULT_UNSUPPORTED
            # -1 = off, 0 = default, else microseconds (at most one per plant step)
            interval_s = max(interval_us * 1e-6, 1.0 / STEP_RATE_HZ) if interval_us > 0 else self._default_interval_s[msg_id]
            self._interval_s[msg_id], self._due_s[msg_id] = (None if interval_us < 0 else interval_s), now
            return mav.MAV_RESULT_ACCEPTED
        return mav.MAV_RESULT_UNSUPPORTED

    def _enter_hold(self) -> None:
        """Hold: brake and keep the point where a first-order plant stops (lock held)."""
        pos = np.asarray(self._plant.position_m, float)
        vel = np.asarray(self._plant.velocity_m_s, float)
        target = pos + vel * self.settings.velocity_tau_s
        target[2] = max(target[2], self._ground_z_m)
        self._target_enu_m, self._mode = target, MODE_HOLD

    def _disarm(self) -> None:
        """Motors off; in the air (forced) it drops to the ground below (lock held)."""
        self._armed, self._landed_since, self._in_air = False, None, False
        pos = np.asarray(self._plant.position_m, float).copy()
        pos[2] = self._ground_z_m
        self._plant.position_m, self._plant.velocity_m_s, self._target_enu_m = pos, np.zeros(3), pos.copy()

    # ------------------------------------------------------------------ plant and telemetry
    def _landed_state(self) -> int:
        if self._armed and self._mode == MODE_TAKEOFF:
            return mav.MAV_LANDED_STATE_TAKEOFF
        if not self._in_air:
            return mav.MAV_LANDED_STATE_ON_GROUND
        return mav.MAV_LANDED_STATE_LANDING if self._mode == MODE_LAND else mav.MAV_LANDED_STATE_IN_AIR

    def _step_loop(self) -> None:
        period = 1.0 / STEP_RATE_HZ
        last = next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            now = time.monotonic()
            dt, last = min(now - last, 0.1), now
            with self._lock:
                self._step(now, dt)
                self._stepped_wall_s = time.time()
                out = []
                for msg_id, interval in self._interval_s.items():
                    if interval is not None and now >= self._due_s[msg_id]:
                        out.append(self._telemetry(msg_id, now))
                        self._due_s[msg_id] = max(self._due_s[msg_id] + interval, now - interval)
            self._flush_texts()
            for m in out:
                self._send(m)
            next_t += period
            if next_t < now - 0.1:  # fell far behind (a stalled machine): do not race to catch up
                next_t = now

    def _command_enu(self) -> tuple[np.ndarray, float]:
        """The velocity command (world ENU, m/s) and yaw rate (NED, rad/s) of the mode."""
        s = self.settings
        pos = np.asarray(self._plant.position_m, float)
        if self._mode == MODE_OFFBOARD:
            cmd = vel_ned_to_enu(self._sp_vel_ned_m_s)
            if self._sp_yaw_ned_rad is not None:
                rate = YAW_GAIN_1_S * wrap_pi(self._sp_yaw_ned_rad - self._yaw_ned_rad)
            else:
                rate = self._sp_yaw_rate_rad_s or 0.0
        else:
            cmd, rate = HOLD_GAIN_1_S * (self._target_enu_m - pos), 0.0
            if self._mode == MODE_TAKEOFF:
                cmd[2] = min(cmd[2], s.takeoff_speed_m_s)
            elif self._mode == MODE_LAND:
                cmd[2] = -s.land_speed_m_s
        horizontal = math.hypot(cmd[0], cmd[1])
        if horizontal > s.max_speed_m_s:
            cmd[:2] *= s.max_speed_m_s / horizontal
        cmd[2] = max(-s.max_descent_speed_m_s, min(s.max_climb_speed_m_s, cmd[2]))
        return cmd, _clamp(rate, s.max_yaw_rate_rad_s)

    def _step(self, now: float, dt: float) -> None:
        """Failsafes, one plant step, landing detection, attitude (lock held)."""
        s = self.settings
        if self._mode == MODE_OFFBOARD:
            gap = now - (self._last_sp_s if self._last_sp_s is not None else self._offboard_since_s)
            self._max_gap_s = max(self._max_gap_s, gap)
            if gap > s.offboard_loss_timeout_s:
                if self._armed:
                    self._failsafes += 1
                self._enter_hold()
                self._say(mav.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, switching to Hold")
        if dt <= 0:
            return
        v_before = np.asarray(self._plant.velocity_m_s, float).copy()
        if not self._armed:
            self._plant.velocity_m_s = np.zeros(3)
            rate = 0.0
        else:
            cmd, rate = self._command_enu()
            grounded = not self._in_air
            if grounded:  # no sliding or turning on the ground: only climbing moves it
                cmd[:2], rate = 0.0, 0.0
            xy = np.asarray(self._plant.position_m, float)[:2].copy()
            self._plant.step(cmd, dt, -rate)  # the plant's yaw rate is ENU (counter-clockwise)
            pos = np.asarray(self._plant.position_m, float).copy()
            vel = np.asarray(self._plant.velocity_m_s, float).copy()
            if grounded:
                pos[:2], vel[:2] = xy, 0.0
            if pos[2] <= self._ground_z_m:
                pos[2], vel[2] = self._ground_z_m, max(vel[2], 0.0)
            self._plant.position_m, self._plant.velocity_m_s = pos, vel
            height = pos[2] - self._ground_z_m
            if not self._in_air and height > AIRBORNE_HEIGHT_M:
                self._in_air, self._landed_since = True, None
            elif self._in_air and height <= 0.0:
                self._in_air, self._landed_since = False, now
                self._say(mav.MAV_SEVERITY_INFO, "Landing detected")
            if self._mode == MODE_TAKEOFF and abs(self._target_enu_m[2] - pos[2]) < 0.1:
                self._mode = MODE_HOLD  # the take-off target stays the hold point
            if self._mode == MODE_LAND and not self._in_air and self._landed_since is None:
                self._landed_since = now  # LAND on the ground: landed at once
            if self._landed_since is not None and now - self._landed_since >= s.land_disarm_delay_s:
                self._disarm()
                self._say(mav.MAV_SEVERITY_INFO, "Disarmed by landing")
        self._yaw_ned_rad = wrap_pi(self._yaw_ned_rad + rate * dt)
        self._yaw_rate_rad_s = rate
        # a quadrotor tilts into its acceleration: small-angle a/g in the heading frame
        a_ned = vel_enu_to_ned((np.asarray(self._plant.velocity_m_s, float) - v_before) / dt)
        c, sn = math.cos(self._yaw_ned_rad), math.sin(self._yaw_ned_rad)
        fwd, right = c * a_ned[0] + sn * a_ned[1], -sn * a_ned[0] + c * a_ned[1]
        roll = _clamp(math.atan2(right, GRAVITY_M_S2), MAX_TILT_RAD)
        pitch = _clamp(-math.atan2(fwd, GRAVITY_M_S2), MAX_TILT_RAD)
        attitude = getattr(self._plant, "attitude_rad", None)
        if attitude is not None:  # a plant with attitude (FLU roll, pitch + = nose down): report it, in FRD
            roll, pitch = float(attitude[0]), -float(attitude[1])
        r0, p0 = self._roll_pitch_rad
        self._roll_pitch_rad, self._roll_pitch_rate_rad_s = (roll, pitch), ((roll - r0) / dt, (pitch - p0) / dt)
