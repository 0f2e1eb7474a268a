"""The ``bebop`` driver: a Parrot Bebop 2 over its ARSDK3 Wi-Fi protocol, positioned by motion capture.

Every byte goes through :mod:`drivers.bebop_proto`, which documents the ARSDK3 framing
it speaks (Parrot's ARSDK3 protocol over Wi-Fi).

Start-up (:meth:`BebopDriver.start`, blocking, bounded by timeouts): bind the UDP socket
the drone will send to (``d2c_port``, 0 = any free port; the real port goes into the
handshake), the TCP JSON handshake to ``host:discovery_port`` (a refusal raises
:class:`~drivers.base.DriverError` naming the status: busy, not ready, ...; a reply that
is not JSON too), then UDP to the ``c2d_port`` of the reply. MaxTilt, MaxVerticalSpeed
and MaxRotationSpeed are set (buffer 11, DATA_WITH_ACK, stop-and-wait: resent after
150 ms, 5 retries), FlatTrim and AllStates are sent, TakeOff once the drone reports
"landed", the driver waits for "hovering" and then climbs or descends with its own
velocity loop to the take-off altitude (the mission start z when
``takeoff_altitude_m`` is 0), bounded in time.

Threads (daemon threads, stopped by :meth:`BebopDriver.close`):

- *rx*: every datagram from the drone is split into frames; DATA_WITH_ACK frames are
  acked every time (repeats too) and applied once (:class:`~drivers.bebop_proto.Dedup`);
  pings (buffer 0) are answered by pongs (buffer 1, payload echoed); ACKs release the
  buffer-11 sender; commands update the cached telemetry (flying state, SpeedChanged,
  AttitudeChanged, AltitudeChanged, battery). Garbage, truncated frames, impossible
  sizes and unknown commands are counted in :attr:`BebopDriver.counters` and ignored.
- *pcmd*: every ``1 / pcmd_rate_hz`` (25 ms) one PCMD on buffer 10 (type DATA), on an
  absolute schedule. It runs the velocity loop each period, on the time since its last run; a daemon
  command older than ``command_timeout_s`` (the Bebop has no watchdog of its own), a
  landing, or no velocity measurement give zeros. :meth:`BebopDriver.hold` does not time
  out: the loop brakes at its acceleration bound and flies zero velocity until the next command.

The velocity loop (conventions of protocols.md, "PCMD semantics"):

- measured world-ENU position and velocity: a least-squares fit of a constant
  acceleration to the motion-capture positions of the last :data:`VEL_WINDOW_S`,
  extrapolated from the newest pose to the moment they are read (at most
  :data:`MAX_EXTRAPOLATION_S`): mocap comes at its own rate, not on the daemon's tick
  (mocap is world-framed, fast and precise; SpeedChanged comes at navdata rate, and its
  axes are flagged uncertain in the reference: NED per the XML, bebop_autonomy negates y
  and z). SpeedChanged, read as world NED, is only the fallback while the mocap pose is stale.
- horizontally, a reference ``v_ref`` follows the command to first order with
  ``response_tau_s`` (its acceleration bounded by :data:`REF_ACCEL_FRACTION` of the
  tilt's); the desired world acceleration is ``a = v_ref' + drag v_ref + velocity_gain
  (v_seen - v) + integral``, ``v_seen`` being ``v_ref`` delayed by the attitude's response
  (:data:`RESPONSE_DELAY_S`, first order), the integral that of ``v_seen - v``
  (:data:`INTEGRAL_GAIN_1_S2`, bounded), and ``drag`` (1/s, from :data:`DRAG_FF_1_S`)
  learned in steady flight from the same error. The error is the reference's, not the
  command's: a step does not wind the integral up, and the drone's velocity follows the
  command as two lags in cascade (about 0.1 s and ``response_tau_s``) with unity gain,
  which the controller's lag model (agentd/control/lag.py) can fit. The loop it replaced
  (``a = 1.5 (v_cmd - v) + 0.3 v_cmd`` plus a slow integral of the command's error) gave
  90 % of the command at first and then, as the integral caught up, overshot by 5 % and
  crept back over seconds.
- heading ``psi`` (ENU, counter-clockwise from east) from the mocap yaw, else the drone's
  AttitudeChanged yaw (NED, clockwise from north) converted; body axes forward =
  ``(cos psi, sin psi)``, right = ``(sin psi, -cos psi)``.
- tilt = ``atan(a_body / g)``: pitch from the forward part (+ = nose down = forward),
  roll from the right part (+ = right); percent = tilt / max_tilt * 100, clamped.
- gaz percent = ``v_cmd_z / max_vertical_speed * 100`` (+ = up);
  yaw percent = ``-yaw_rate / max_rotation_speed * 100`` (ENU yaw rate + = counter-clockwise,
  Bebop yaw + = clockwise).

:meth:`state` is unhealthy when the mocap pose is older than ``mocap_timeout_s`` (or
none came yet), nothing came from the drone for ``link_timeout_s``, or the drone reports
emergency, or landed while it should fly.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import socket
import threading
import time

import numpy as np

from agentd.control.keys import Float, Int, Str, key, settings

from drivers import bebop_proto as bp
from drivers.base import Driver, DriverError, VehicleState, finite_velocity
from drivers.frames import vel_ned_to_enu, wrap_pi, yaw_ned_to_enu

__all__ = ["BebopDriver", "BebopDriverSettings", "DRAG_FF_1_S", "INTEGRAL_GAIN_1_S2", "RESPONSE_DELAY_S", "VEL_WINDOW_S",
           "velocity_to_pcmd"]


@settings("driver.bebop")
class BebopDriverSettings:
    """Table ``[driver.bebop]``: a Parrot Bebop 2 over its ARSDK3 Wi-Fi protocol, with its
    position from a motion-capture pose on ``dmpc/<fleet>/mocap/<id>``."""

    host: Str = key("192.168.42.1", min_length=1, doc="the drone's address (its own Wi-Fi); the emulator: 127.0.0.1")
    discovery_port: Int = key(44444, ge=1, le=65535, doc="TCP port of the JSON handshake")
    d2c_port: Int = key(43210, ge=0, le=65535, doc="UDP port this driver listens on for the drone (0 = any free port)")
    pcmd_rate_hz: Float = key(40.0, gt=0, unit="Hz", doc="rate of the PCMD stream")
    command_timeout_s: Float = key(0.2, gt=0, unit="s", doc="a velocity older than this is sent as zeros")
    max_tilt_deg: Float = key(10.0, gt=0, unit="deg", doc="MaxTilt set at start")
    max_vertical_speed_m_s: Float = key(0.7, gt=0, unit="m/s", doc="MaxVerticalSpeed set at start")
    max_rotation_speed_deg_s: Float = key(60.0, gt=0, unit="deg/s", doc="MaxRotationSpeed set at start")
    velocity_gain: Float = key(2.0, gt=0, unit="1/s", doc="velocity loop: commanded acceleration per m/s of the drone's velocity error from the loop's reference")
    response_tau_s: Float = key(0.5, gt=0, unit="s", doc="velocity loop: the first-order lag (unity gain) with which the drone's velocity is made to follow the command")
    mocap_timeout_s: Float = key(0.3, gt=0, unit="s", doc="no motion-capture pose for this long: unhealthy")
    link_timeout_s: Float = key(1.0, gt=0, unit="s", doc="nothing from the drone for this long: unhealthy")
    takeoff_altitude_m: Float = key(0.0, ge=0, unit="m", doc="hover at this world z after take-off; 0 = the mission start z")
    connect_timeout_s: Float = key(10.0, gt=0, unit="s", doc="handshake and first telemetry within this")

log = logging.getLogger("agentd.driver.bebop")

G_M_S2 = 9.81
ACK_TIMEOUT_S = 0.150  #: buffer 11: resend after this without an ACK
ACK_RETRIES = 5  #: ... this many times
VEL_WINDOW_S = 0.16  #: mocap position and velocity: a least-squares fit over the poses of this window
MAX_EXTRAPOLATION_S = 0.1  #: the mocap fit is extrapolated from the newest pose to the read time, at most this far
POSE_HISTORY_S = 0.5
DRAG_FF_1_S = 0.3  #: the drag feed-forward's start (1/s): acceleration per m/s of the reference velocity, a guess the loop learns from
INTEGRAL_GAIN_1_S2 = 3.0  #: integral of the reference's velocity error (1/s^2); bounded by INTEGRAL_LIMIT_M_S2
INTEGRAL_LIMIT_M_S2 = 1.0
RESPONSE_DELAY_S = 0.1  #: the drone's velocity trails the reference's by about this first-order lag (its attitude's response)
DRAG_LEARN_GAIN = 60.0  #: the drag feed-forward's learning rate (1/s per (m/s)^2 of err . v_ref, per s)
DRAG_MAX_1_S = 2.0  #: the learned drag stays within [0, this]
DRAG_LEARN_MAX_ACCEL_M_S2 = 0.1  #: the drag is learned while the reference accelerates less than this
REF_ACCEL_FRACTION = 0.6  #: the reference's acceleration is bounded by this fraction of the tilt's, g tan(max_tilt)
CLIMB_TOLERANCE_M = 0.05
RX_BUFSIZE = 65535

FS_LANDED, FS_TAKINGOFF, FS_HOVERING, FS_FLYING, FS_LANDING, FS_EMERGENCY = 0, 1, 2, 3, 4, 5
FS_USERTAKEOFF, FS_MOTOR_RAMPING, FS_EMERGENCY_LANDING = 6, 7, 8
_AIRBORNE = {FS_TAKINGOFF, FS_HOVERING, FS_FLYING, FS_LANDING, FS_USERTAKEOFF}
_EMERGENCY = {FS_EMERGENCY, FS_EMERGENCY_LANDING}


def _state_name(fs: int | None) -> str:
    if fs is None:
        return "unknown"
    return bp.FLYING_STATES[fs] if 0 <= fs < len(bp.FLYING_STATES) else f"state {fs}"


def velocity_to_pcmd(accel_world_xy, v_cmd_z: float, yaw_rate: float, yaw_enu: float,
                     s: BebopDriverSettings) -> tuple[float, float, float, float]:
    """(roll %, pitch %, yaw %, gaz %) of a desired horizontal world-ENU acceleration, a
    vertical speed and an ENU yaw rate, with the heading ``yaw_enu`` (pure; see the module doc)."""
    ae, an = float(accel_world_xy[0]), float(accel_world_xy[1])
    c, sn = math.cos(yaw_enu), math.sin(yaw_enu)
    a_fwd = ae * c + an * sn
    a_right = ae * sn - an * c
    max_tilt = math.radians(s.max_tilt_deg)
    pitch = math.atan(a_fwd / G_M_S2) / max_tilt * 100.0
    roll = math.atan(a_right / G_M_S2) / max_tilt * 100.0
    gaz = v_cmd_z / s.max_vertical_speed_m_s * 100.0
    yaw = -math.degrees(yaw_rate) / s.max_rotation_speed_deg_s * 100.0

    def clamp(x: float) -> float:
        return max(-100.0, min(100.0, x))

    return clamp(roll), clamp(pitch), clamp(yaw), clamp(gaz)


class BebopDriver(Driver):
    name = "bebop"
    settings_class = BebopDriverSettings

    def __init__(self, settings: BebopDriverSettings, start_m, *, clock=time.time):
        self.s = settings
        self._clock = clock
        start = np.asarray(start_m, float)
        self.target_z_m = settings.takeoff_altitude_m if settings.takeoff_altitude_m > 0 else float(start[2])
        self._lock = threading.Lock()  # telemetry, pose, command
        self._send_lock = threading.Lock()  # one writer on the socket, and the seq counters
        self._ack_cv = threading.Condition(threading.Lock())
        self._ack11_lock = threading.Lock()  # stop-and-wait: one outstanding frame on buffer 11
        self._emergency_lock = threading.Lock()
        self._acked: dict[int, int] = {}  # buffer -> last seq acked by the drone
        self._ack_gen = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sock: socket.socket | None = None
        self._drone_addr: tuple[str, int] | None = None
        self._drone_ip: str | None = None
        self._seqs = bp.SeqCounters()
        self._dedup = bp.Dedup()
        self.d2c_port: int | None = None
        self.handshake: dict | None = None
        # telemetry from the drone
        self._rx_t: float | None = None
        self._flying_state: int | None = None
        self._speed_ned: np.ndarray | None = None
        self._attitude: tuple[float, float, float] | None = None
        self._altitude_m: float | None = None
        self._battery: int | None = None
        self._max_tilt_reported: float | None = None
        # the motion-capture pose
        self._poses: collections.deque = collections.deque()  # (stamp, position)
        self._pose_yaw = 0.0
        self._pose_t: float | None = None
        self._mocap_sub = None
        self._mocap_key = ""
        # the command
        self._cmd = np.zeros(3)
        self._cmd_yaw_rate = 0.0
        self._cmd_t: float | None = None
        self._integral = np.zeros(2)
        self._v_ref: np.ndarray | None = None  # the velocity loop's reference (2,), world ENU; None: not running
        self._v_seen = np.zeros(2)  # the reference as the drone's measured velocity can follow it (2,)
        self.drag_1_s = DRAG_FF_1_S  #: the velocity loop's drag feed-forward (1/s), learned in flight
        self._landing = False
        self._holding = False  # hold(): zero velocity until the next command, no timeout
        self._expect_flying = False
        self._closed = False
        self.last_pcmd: tuple[int, int, int, int] = (0, 0, 0, 0)
        self.counters = collections.Counter(
            {k: 0 for k in ("rx_datagrams", "rx_frames", "garbage", "bad_commands", "unknown_commands",
                            "foreign", "duplicates", "acks_sent", "acks_received", "pongs", "pcmd",
                            "retries", "mocap", "bad_mocap", "send_errors", "loop_errors")})
        self.last_garbage = ""

    # ----------------------------------------------------------------- the pose
    def attach(self, session, fleet: str, agent_id: str) -> None:
        from agentd.bus import wire  # the bus layer, only needed with a session

        key = wire.mocap_key(fleet, agent_id)
        self._mocap_key = key

        def on_sample(sample) -> None:
            try:
                msg = wire.decode(sample.payload.to_bytes(), "mocap", agent_id)
            except Exception:  # WireError, or a sample without a payload
                self.counters["bad_mocap"] += 1
                return
            self.set_pose(msg.position_m, msg.yaw_rad, msg.stamp_s)

        self._mocap_sub = session.declare_subscriber(key, on_sample)

    def set_pose(self, position_enu_m, yaw_enu_rad: float, stamp_s: float) -> None:
        """A world-ENU pose of the drone measured at ``stamp_s`` (wall clock); tiny, any thread.
        Non-finite values and stamps that do not advance are counted and dropped."""
        try:
            p = np.asarray(position_enu_m, float).reshape(3)
            yaw, t = float(yaw_enu_rad), float(stamp_s)
        except (TypeError, ValueError):
            self.counters["bad_mocap"] += 1
            return
        if not (np.all(np.isfinite(p)) and math.isfinite(yaw) and math.isfinite(t)):
            self.counters["bad_mocap"] += 1
            return
        with self._lock:
            if self._pose_t is not None and t <= self._pose_t:
                self.counters["bad_mocap"] += 1
                return
            self._poses.append((t, p))
            while self._poses and t - self._poses[0][0] > POSE_HISTORY_S:
                self._poses.popleft()
            self._pose_yaw = yaw
            self._pose_t = t
        self.counters["mocap"] += 1

    def _mocap_now(self, now: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(position, velocity) (3,) each, world ENU, at the wall time ``now``, from the
        motion-capture poses of the last :data:`VEL_WINDOW_S` (at least two): a least-squares
        fit of a constant acceleration (a constant velocity with two poses) extrapolated from
        the newest pose to ``now``, at most :data:`MAX_EXTRAPOLATION_S`. Mocap comes at its
        own rate (the emulator's at 20 Hz), not on the daemon's tick: the newest pose is
        0 to one mocap period old when a tick reads it, and at 0.5 m/s a 50 ms old pose is
        25 mm behind; extrapolated, the position and velocity of every tick are the vehicle's
        at that tick."""
        with self._lock:
            if not self._poses:
                return None
            t_last = self._poses[-1][0]
            pts = [(t, p) for t, p in self._poses if t_last - t <= VEL_WINDOW_S + 1e-9]
            if len(pts) < 2 and len(self._poses) >= 2:
                pts = list(self._poses)[-2:]
        if len(pts) < 2:
            return None
        ts = np.array([t for t, _ in pts]) - t_last
        ps = np.array([p for _, p in pts])
        h = min(max(now - t_last, 0.0), MAX_EXTRAPOLATION_S)
        if len(pts) >= 3 and ts[0] < -1e-6:
            X = np.stack([np.ones_like(ts), ts, 0.5 * ts * ts], axis=1)  # p = p0 + v t + a t^2 / 2
            coef, *_ = np.linalg.lstsq(X, ps, rcond=None)
            if np.all(np.isfinite(coef)):
                p0, v0, a0 = coef
                return p0 + v0 * h + 0.5 * a0 * h * h, v0 + a0 * h
        tc = ts - ts.mean()
        den = float(tc @ tc)
        if den <= 0:
            return None
        v = (tc @ (ps - ps.mean(axis=0))) / den
        return ps.mean(axis=0) + v * (h - ts.mean()), v

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        s = self.s
        if self._closed:
            raise DriverError("bebop: the driver is closed")
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("", s.d2c_port))
            sock.settimeout(0.1)
        except OSError as e:
            raise DriverError(f"bebop: cannot listen on UDP port {s.d2c_port}: {e}") from None
        self._sock = sock
        self.d2c_port = sock.getsockname()[1]
        reply = self._handshake()
        self.handshake = reply
        try:
            self._drone_ip = socket.gethostbyname(s.host)
        except OSError as e:
            raise DriverError(f"bebop: cannot resolve {s.host}: {e}") from None
        self._drone_addr = (self._drone_ip, int(reply["c2d_port"]))
        self._seqs.reset()
        self._dedup.reset()
        self._spawn(self._rx_loop, "bebop-rx")
        self._spawn(self._pcmd_loop, "bebop-pcmd")
        for name, value in (("PilotingSettings.MaxTilt", s.max_tilt_deg),
                            ("SpeedSettings.MaxVerticalSpeed", s.max_vertical_speed_m_s),
                            ("SpeedSettings.MaxRotationSpeed", s.max_rotation_speed_deg_s)):
            self._command(name, float(value))
        self._command("Piloting.FlatTrim")
        self._command("Common.AllStates")
        self._wait(lambda: self._flying_state is not None, s.connect_timeout_s,
                   f"no flying state from the drone within {s.connect_timeout_s:g} s after AllStates")
        self._wait(lambda: self._pose_t is not None, s.connect_timeout_s,
                   f"no motion-capture pose{' on ' + self._mocap_key if self._mocap_key else ''} within {s.connect_timeout_s:g} s")
        fs = self._flying_state
        if fs in _EMERGENCY:
            raise DriverError(f"bebop: the drone is in {_state_name(fs)}; it will not take off")
        if fs not in (FS_HOVERING, FS_FLYING):
            if fs == FS_LANDED:
                self._command("Piloting.TakeOff")
            self._wait(lambda: self._flying_state in (FS_HOVERING, FS_FLYING), s.connect_timeout_s,
                       f"the drone is not hovering within {s.connect_timeout_s:g} s of TakeOff "
                       f"(flying state {_state_name(self._flying_state)})")
        self._expect_flying = True
        self._climb()
        log.info("hovering at z = %.2f m", self.state().position_m[2])

    def _handshake(self) -> dict:
        s = self.s
        where = f"{s.host}:{s.discovery_port}"
        try:
            conn = socket.create_connection((s.host, s.discovery_port), timeout=s.connect_timeout_s)
        except OSError as e:
            raise DriverError(f"bebop: no handshake with {where}: {e}") from None
        data = b""
        try:
            conn.sendall(bp.handshake_request(self.d2c_port, controller_name="agentd", controller_type="agentd"))
            deadline = time.monotonic() + s.connect_timeout_s
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                conn.settimeout(min(left, 0.5) if data else left)  # once bytes came, a pause ends the reply
                try:
                    chunk = conn.recv(4096)
                except socket.timeout:
                    break
                if not chunk:
                    break
                data += chunk
                if len(data) > 65536:
                    break
                try:
                    json.loads(data.rstrip(b"\0 \t\r\n").decode("utf-8"))
                    break  # a complete JSON document
                except (ValueError, UnicodeDecodeError, RecursionError):  # not yet complete, or hostile nesting
                    continue
        except OSError as e:
            raise DriverError(f"bebop: handshake with {where} failed: {e}") from None
        finally:
            conn.close()
        if not data:
            raise DriverError(f"bebop: no handshake reply from {where} within {s.connect_timeout_s:g} s")
        try:
            return bp.parse_handshake_reply(data)
        except bp.ProtoError as e:
            raise DriverError(f"bebop: {where}: {e.reason} (reply {data[:80]!r})") from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._lock:
            self._cmd = np.zeros(3)
            self._cmd_t = None
        if self._sock is not None and self._drone_addr is not None:
            for _ in range(2):  # zeros, whatever the pcmd thread was doing
                self._send_pcmd(0, 0, 0, 0)
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        if self._mocap_sub is not None:
            try:
                self._mocap_sub.undeclare()
            except Exception as e:  # the session may already be closed: nothing left to undeclare
                log.debug("mocap subscriber not undeclared on close: %s", e)
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass

    # ----------------------------------------------------------------- the daemon's calls
    def state(self) -> VehicleState:
        now = self._clock()
        est = self._mocap_now(now)
        v = None if est is None else est[1]
        with self._lock:
            pose_t = self._pose_t
            p = self._poses[-1][1].copy() if self._poses else np.array([0.0, 0.0, 0.0])
            yaw = self._pose_yaw
            rx_t, fs = self._rx_t, self._flying_state
            speed_ned, att = self._speed_ned, self._attitude
        if est is not None:
            p = est[0]  # the fit, at now
        s = self.s
        healthy, detail = True, _state_name(fs)
        if v is None:
            v = vel_ned_to_enu(speed_ned) if speed_ned is not None else np.zeros(3)
        if pose_t is None:
            healthy, detail = False, "no motion-capture pose yet"
            if att is not None:
                yaw = yaw_ned_to_enu(att[2])
        elif now - pose_t > s.mocap_timeout_s:
            healthy, detail = False, f"motion-capture pose is {now - pose_t:.2f} s old (limit {s.mocap_timeout_s:g} s)"
        if rx_t is None:
            healthy, detail = False, "nothing from the drone yet"
        elif now - rx_t > s.link_timeout_s:
            healthy, detail = False, f"nothing from the drone for {now - rx_t:.1f} s (limit {s.link_timeout_s:g} s)"
        elif fs in _EMERGENCY:
            healthy, detail = False, f"the drone reports {_state_name(fs)}"
        elif self._expect_flying and not self._landing and fs == FS_LANDED:
            healthy, detail = False, "the drone landed on its own"
        flying = fs in _AIRBORNE
        return VehicleState(p, np.asarray(v, float), float(yaw), pose_t or now, healthy, flying, detail)

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s: float = 0.0) -> None:
        u, r = finite_velocity("bebop", velocity_world_m_s, yaw_rate_rad_s)
        with self._lock:
            self._cmd, self._cmd_yaw_rate, self._cmd_t = u, r, self._clock()
            self._holding = False

    def hold(self) -> None:
        """Brake to zero velocity and hover where the drone stops, until the next command:
        the loop's reference brakes at its acceleration bound (REF_ACCEL_FRACTION of the
        tilt's) and the loop keeps flying zero velocity (no command timeout), not the
        drone's own hover alone, whose drift on optical flow the mocap loop does not have."""
        with self._lock:
            self._cmd, self._cmd_yaw_rate, self._cmd_t = np.zeros(3), 0.0, self._clock()
            self._holding = True

    def land(self) -> None:
        """Landing on buffer 11 (acked on a thread); the PCMD stream sends zeros from now on."""
        self._stop_and_send("Piloting.Landing")

    @property
    def flying_state(self) -> str:
        return _state_name(self._flying_state)

    @property
    def telemetry(self) -> dict:
        """The latest values the drone reported (for status and tests)."""
        with self._lock:
            return {"flying_state": _state_name(self._flying_state), "speed_ned_m_s": self._speed_ned,
                    "attitude_rad": self._attitude, "altitude_m": self._altitude_m, "battery_pct": self._battery,
                    "max_tilt_deg": self._max_tilt_reported}

    # ----------------------------------------------------------------- start-up helpers
    def _spawn(self, fn, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _wait(self, cond, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if self._stop.is_set():
                raise DriverError(f"bebop: closed while waiting: {what}")
            if time.monotonic() > deadline:
                raise DriverError(f"bebop: {what}")
            time.sleep(0.01)

    def _command(self, name: str, *args, buffer: int = bp.BUF_C2D_ACK, retries: int = ACK_RETRIES) -> None:
        """One command on an acked buffer (DATA_WITH_ACK), resent every 150 ms up to
        ``retries`` times until acked."""
        payload = bp.encode_command(name, *args)
        with self._ack11_lock if buffer == bp.BUF_C2D_ACK else self._emergency_lock:
            with self._send_lock:
                seq = self._seqs.next(buffer)
            frame = bp.pack_frame(bp.Frame(bp.DATA_WITH_ACK, buffer, seq, payload))
            for attempt in range(1 + retries):
                if self._stop.is_set():
                    raise DriverError(f"bebop: closed while sending {name}")
                if attempt:
                    self.counters["retries"] += 1
                self._sendto(frame)
                with self._ack_cv:
                    if self._ack_cv.wait_for(lambda: self._acked.get(buffer) == seq, ACK_TIMEOUT_S):
                        return
        raise DriverError(f"bebop: no ACK for {name} from {self.s.host} after {1 + retries} tries")

    def emergency(self) -> None:
        """Cut the motors now (Emergency on buffer 12, resent until acked: about 30 s at
        most). The drone falls: only for a drone that is about to hurt someone."""
        self._stop_and_send("Piloting.Emergency", buffer=bp.BUF_C2D_EMERGENCY, retries=200)

    def _stop_and_send(self, name: str, **kw) -> None:
        """Zero the command for good (the PCMD stream sends zeros), then send ``name`` on an
        acked buffer from a thread: the caller (the control tick) never waits for the ack."""
        with self._lock:
            self._landing = True
            self._holding = False
            self._cmd, self._cmd_yaw_rate, self._cmd_t = np.zeros(3), 0.0, None
        if self._sock is None or self._closed:
            return

        def ask() -> None:
            try:
                self._command(name, **kw)
                log.info("%s acknowledged", name)
            except DriverError as e:
                log.error("%s", e)

        self._spawn(ask, f"bebop-{name.rsplit('.', 1)[-1].lower()}")

    def _climb(self) -> None:
        """Climb or descend with the velocity loop to target_z_m; bounded in time."""
        s = self.s
        z0 = self.state().position_m[2]
        speed = 0.8 * s.max_vertical_speed_m_s
        budget = abs(self.target_z_m - z0) / speed + 5.0
        deadline = time.monotonic() + budget
        while True:
            z = self.state().position_m[2]
            err = self.target_z_m - z
            if abs(err) <= CLIMB_TOLERANCE_M:
                break
            if time.monotonic() > deadline:
                self.hold()
                raise DriverError(f"bebop: the climb to z = {self.target_z_m:g} m is not done within {budget:.0f} s (z = {z:.2f} m)")
            if self._stop.is_set():
                raise DriverError("bebop: closed during the climb")
            vz = math.copysign(min(speed, max(0.1, 1.5 * abs(err))), err)
            self.send_velocity(np.array([0.0, 0.0, vz]))
            time.sleep(0.02)
        self.hold()

    # ----------------------------------------------------------------- the socket
    def _sendto(self, data: bytes) -> bool:
        try:
            self._sock.sendto(data, self._drone_addr)
            return True
        except (OSError, AttributeError, TypeError):
            self.counters["send_errors"] += 1
            return False

    def _send_frame(self, ftype: int, buffer: int, payload: bytes) -> bool:
        with self._send_lock:
            seq = self._seqs.next(buffer)
        return self._sendto(bp.pack_frame(bp.Frame(ftype, buffer, seq, payload)))

    def _send_pcmd(self, roll: float, pitch: float, yaw: float, gaz: float) -> None:
        with self._send_lock:
            seq = self._seqs.next(bp.BUF_C2D_NONACK)
        payload = bp.pcmd(roll, pitch, yaw, gaz, seq)
        if self._sendto(bp.pack_frame(bp.Frame(bp.DATA, bp.BUF_C2D_NONACK, seq, payload))):
            self.counters["pcmd"] += 1

    # ----------------------------------------------------------------- threads
    def _rx_loop(self) -> None:
        sock = self._sock
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(RX_BUFSIZE)
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                time.sleep(0.01)  # e.g. an ICMP port unreachable on some systems
                continue
            try:
                self._on_datagram(data, addr)
            except Exception:  # never let one datagram end the thread
                self.counters["garbage"] += 1
                log.debug("bad datagram from %s", addr, exc_info=True)

    def _on_datagram(self, data: bytes, addr) -> None:
        if addr[0] != self._drone_ip:
            self.counters["foreign"] += 1
            return
        self.counters["rx_datagrams"] += 1
        frames, errors = bp.unpack_datagram(data)
        if errors:
            self.counters["garbage"] += len(errors)
            self.last_garbage = errors[0]
        if frames:
            with self._lock:
                self._rx_t = self._clock()
        for f in frames:
            self.counters["rx_frames"] += 1
            if f.type == bp.ACK:
                if f.buffer >= 128 and len(f.payload) == 1:
                    with self._ack_cv:
                        self._acked[f.buffer - 128] = f.payload[0]
                        self._ack_cv.notify_all()
                    self.counters["acks_received"] += 1
                else:
                    self.counters["garbage"] += 1
                continue
            if f.buffer >= 128:
                self.counters["garbage"] += 1  # data on an ack buffer: nothing to ack or apply
                continue
            if f.type == bp.DATA_WITH_ACK:
                with self._send_lock:
                    ack = bp.ack_for(f, self._seqs)
                self._sendto(bp.pack_frame(ack))
                self.counters["acks_sent"] += 1
                if not self._dedup.is_new(f.buffer, f.seq):
                    self.counters["duplicates"] += 1
                    continue
            if f.buffer == bp.BUF_PING:
                self._send_frame(bp.DATA, bp.BUF_PONG, f.payload)
                self.counters["pongs"] += 1
                continue
            self._apply(f.payload)

    def _apply(self, payload: bytes) -> None:
        try:
            name, args = bp.decode_command(payload)
        except bp.ProtoError as e:
            key = "unknown_commands" if e.reason.startswith("unknown command") else "bad_commands"
            self.counters[key] += 1
            return
        with self._lock:
            if name == "PilotingState.FlyingStateChanged":
                self._flying_state = int(args["state"])
            elif name == "PilotingState.SpeedChanged":
                v = np.array([args["speedX"], args["speedY"], args["speedZ"]], float)
                if np.all(np.isfinite(v)):
                    self._speed_ned = v
            elif name == "PilotingState.AttitudeChanged":
                a = (float(args["roll"]), float(args["pitch"]), float(args["yaw"]))
                if all(math.isfinite(x) for x in a):
                    self._attitude = a
            elif name == "PilotingState.AltitudeChanged":
                if math.isfinite(args["altitude"]):
                    self._altitude_m = float(args["altitude"])
            elif name == "CommonState.BatteryStateChanged":
                self._battery = int(args["percent"])
            elif name == "PilotingSettingsState.MaxTiltChanged":
                self._max_tilt_reported = float(args["current"])

    def _pcmd_loop(self) -> None:
        period = 1.0 / self.s.pcmd_rate_hz
        next_t = last_t = time.monotonic()
        while not self._stop.is_set():
            t = time.monotonic()
            dt, last_t = min(max(t - last_t, 0.2 * period), 4.0 * period), t  # the loop's own period, as flown
            try:
                roll, pitch, yaw, gaz = self._loop_step(dt)
                if not all(math.isfinite(x) for x in (roll, pitch, yaw, gaz)):
                    raise ValueError(f"non-finite PCMD {(roll, pitch, yaw, gaz)}")
            except Exception:  # a bug in the loop must not stop the stream: send zeros
                self.counters["loop_errors"] += 1
                log.debug("velocity loop failed", exc_info=True)
                roll = pitch = yaw = gaz = 0.0
                self._integral[:] = 0.0
                self._v_ref = None
            try:
                self._send_pcmd(roll, pitch, yaw, gaz)
                self.last_pcmd = tuple(int(round(x)) for x in (roll, pitch, yaw, gaz))
            except Exception:
                self.counters["loop_errors"] += 1
                log.debug("PCMD not sent", exc_info=True)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # fell far behind (a stall): restart the schedule
                next_t = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)

    def _loop_step(self, dt: float) -> tuple[float, float, float, float]:
        """One period of the velocity loop: (roll %, pitch %, yaw %, gaz %)."""
        now = self._clock()
        s = self.s
        with self._lock:
            cmd, yaw_rate, cmd_t, landing = self._cmd.copy(), self._cmd_yaw_rate, self._cmd_t, self._landing
            if self._holding and cmd_t is not None:
                cmd_t = now  # a hold does not time out
            pose_t, yaw = self._pose_t, self._pose_yaw
            speed_ned, att = self._speed_ned, self._attitude
        if landing or cmd_t is None or now - cmd_t > s.command_timeout_s:
            self._integral[:] = 0.0
            self._v_ref = None
            return 0.0, 0.0, 0.0, 0.0
        mocap_ok = pose_t is not None and now - pose_t <= s.mocap_timeout_s
        est = self._mocap_now(now) if mocap_ok else None
        v = None if est is None else est[1]
        if v is None and speed_ned is not None:
            v = vel_ned_to_enu(speed_ned)  # the drone's own estimate, world NED per the XML
        if not mocap_ok and att is not None:
            yaw = yaw_ned_to_enu(att[2])
        if v is None or (not mocap_ok and att is None):
            self._integral[:] = 0.0
            self._v_ref = None
            return 0.0, 0.0, 0.0, 0.0  # no measurement to close the loop on: hover
        a = self._reference_loop(cmd[:2], v[:2], dt)
        return velocity_to_pcmd(a, float(cmd[2]), yaw_rate, wrap_pi(yaw), s)

    def _reference_loop(self, cmd_xy: np.ndarray, v_xy: np.ndarray, dt: float) -> np.ndarray:
        """The horizontal velocity loop, one period: the desired world acceleration (2,).

        The reference ``v_ref`` follows the command to first order with ``response_tau_s``,
        its acceleration bounded by REF_ACCEL_FRACTION of the tilt's (``max_tilt_deg``);
        the drone is flown onto it: ``a = v_ref' + DRAG_FF_1_S v_ref + velocity_gain (v_ref -
        v) + integral``, the integral of ``v_ref - v`` (INTEGRAL_GAIN_1_S2) taking up the drag
        and trim the feed-forward does not know. The error is that of the reference, not of
        the command: a step does not wind the integral up, so the drone's velocity follows
        the command as the first-order lag ``response_tau_s`` with unity gain, whatever its drag."""
        s = self.s
        if self._v_ref is None:
            self._v_ref = v_xy.astype(float).copy()  # the loop starts from where the drone is
            self._v_seen = self._v_ref.copy()
        a_tilt = G_M_S2 * math.tan(math.radians(s.max_tilt_deg))
        # a hold stops as short as the bound lets it (the daemon's plan at rest is where the
        # vehicle was): the reference brakes at its acceleration bound, not with the lag
        tau = dt if self._holding else s.response_tau_s
        a_ref = (cmd_xy - self._v_ref) / tau
        n = float(np.linalg.norm(a_ref))
        a_lim = REF_ACCEL_FRACTION * a_tilt
        if n > a_lim:
            a_ref = a_ref * (a_lim / n)
        self._v_ref = self._v_ref + a_ref * dt
        # the drone's velocity trails the reference by its attitude's response and the
        # measurement's delay: the error is taken against the reference so delayed
        k = 1.0 - math.exp(-dt / RESPONSE_DELAY_S)
        self._v_seen = self._v_seen + (self._v_ref - self._v_seen) * k
        err = self._v_seen - v_xy
        a = a_ref + self.drag_1_s * self._v_ref + s.velocity_gain * err + self._integral
        if float(np.linalg.norm(a)) < a_tilt:  # no integration nor learning while the tilt saturates (anti-windup)
            self._integral = np.clip(self._integral + INTEGRAL_GAIN_1_S2 * err * dt,
                                     -INTEGRAL_LIMIT_M_S2, INTEGRAL_LIMIT_M_S2)
            # the drag, learned in steady flight (the reference's acceleration small: in a
            # manoeuvre the error is the attitude's, not the drag's): a drone slower than
            # the reference has more drag than the feed-forward knows (a gradient step on err . v_ref)
            if float(np.linalg.norm(a_ref)) < DRAG_LEARN_MAX_ACCEL_M_S2:
                self.drag_1_s = min(DRAG_MAX_1_S, max(0.0, self.drag_1_s + DRAG_LEARN_GAIN * float(err @ self._v_seen) * dt))
        return a
