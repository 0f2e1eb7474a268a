"""The ``mavlink`` driver: a PX4 vehicle in offboard velocity control, through pymavlink.

Threads (both daemon threads, both stopped by :meth:`MavlinkDriver.close`):

- *rx*: receives every MAVLink message, keeps the latest telemetry of the target vehicle
  (HEARTBEAT, LOCAL_POSITION_NED, ATTITUDE, EXTENDED_SYS_STATE), the COMMAND_ACKs the
  start-up waits for and the last STATUSTEXT (the vehicle's reasons). Anything from
  another system, anything it cannot parse, is counted and ignored.
- *tx*: streams SET_POSITION_TARGET_LOCAL_NED (velocity + yaw rate, type mask 1479, frame
  LOCAL_NED) at ``setpoint_rate_hz``, and at once when the daemon gives a new command, so
  a command reaches the vehicle without waiting for the next period; a command older
  than ``command_timeout_s`` is streamed as zero. It also sends the companion's 1 Hz
  heartbeat.

The link counts as alive while any message of the autopilot arrives (PX4 sends its
heartbeat at 1 Hz, its telemetry much faster), so ``heartbeat_timeout_s`` = 1 s is not
tripped by one late heartbeat.

``start()`` blocks (bounded by timeouts) for the heartbeat, arming, the switch to
OFFBOARD and the climb to the mission altitude; every refusal raises
:class:`~drivers.base.DriverError` with the vehicle's result and its last STATUSTEXT.
After that nothing blocks: ``state()`` returns the cached telemetry, converted to world
ENU with the vehicle's origin, and is unhealthy when heartbeats stop for more than
``heartbeat_timeout_s`` or the vehicle left OFFBOARD (its offboard-loss failsafe, a pilot).
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav  # MAVLink 2's common messages: what PX4 speaks

from agentd.control.keys import Int, key, settings
from drivers.base import Driver, DriverError, StartCancelled, VehicleState, finite_velocity
from drivers.frames import ned_to_enu, vel_enu_to_ned, vel_ned_to_enu, yaw_ned_to_enu
from drivers.px4 import PX4Settings

__all__ = ["PX4_MAIN_OFFBOARD", "MavlinkDriver", "MavlinkDriverSettings", "TYPE_MASK_VELOCITY_YAW_RATE"]


@settings("driver.mavlink")
class MavlinkDriverSettings(PX4Settings):
    """Table ``[driver.mavlink]``: PX4 through pymavlink. ``url`` is a pymavlink connection
    string: ``udpin:HOST:PORT`` (listen; PX4 SITL's offboard link arrives on 14540),
    ``udpout:HOST:PORT``, or a serial device ``/dev/ttyACM0`` with ``baud``."""

    baud: Int = key(921600, ge=1, doc="serial links only")
    own_sysid: Int = key(191, ge=1, le=255, doc="this companion's MAVLink system id")

log = logging.getLogger("agentd.driver.mavlink")

TYPE_MASK_VELOCITY_YAW_RATE = 1479  #: ignore position, acceleration, force, yaw: fly velocity and yaw rate
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO, PX4_SUB_LOITER, PX4_SUB_LAND = 4, 3, 6
ACK_TIMEOUT_S = 1.0
ACK_RETRIES = 3
_RESULTS = {int(k): v.name for k, v in mav.enums["MAV_RESULT"].items()}


class _PinnedUdp:
    """Sends through a listening pymavlink UDP link to one fixed address: the vehicle's.

    pymavlink's ``udpin`` sends every message to every address it has ever heard from,
    so anybody who sends one datagram to our port would get the setpoint stream; the
    driver pins it to the address the target vehicle's heartbeats come from."""

    def __init__(self, conn, addr):
        self.conn, self.addr = conn, addr

    def write(self, buf) -> None:
        try:
            self.conn.port.sendto(buf, self.addr)
        except OSError:
            pass


def _result_name(code: int) -> str:
    name = _RESULTS.get(code, str(code))
    return name.replace("MAV_RESULT_", "")


def _speak_mavlink2(conn) -> None:
    """Give a pymavlink connection MAVLink 2's common dialect. pymavlink picks its wire
    protocol from the MAVLINK20 environment variable when it is imported; rather than set
    that for the whole process as a side effect of importing this driver, the connection is
    handed the MAVLink 2 parser and packer itself."""
    conn.mav = mav.MAVLink(conn, srcSystem=conn.source_system, srcComponent=conn.source_component)
    conn.mav.robust_parsing = conn.robust_parsing
    conn.WIRE_PROTOCOL_VERSION = mav.WIRE_PROTOCOL_VERSION


class MavlinkDriver(Driver):
    name = "mavlink"
    settings_class = MavlinkDriverSettings

    def __init__(self, settings: MavlinkDriverSettings, start_m, *, clock=time.time):
        self.s = settings
        self._clock = clock
        start = np.asarray(start_m, float)
        self.target_z_m = settings.takeoff_altitude_m if settings.takeoff_altitude_m > 0 else float(start[2])
        self.origin = np.asarray(settings.origin_enu_m, float)
        self._conn = None
        self._lock = threading.Lock()  # guards the cached telemetry and the command
        self._send_lock = threading.Lock()  # one writer on the link at a time
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._cancel = threading.Event()  # cancel_start(): SIGTERM during the take-off
        self._threads: list[threading.Thread] = []
        self._acks: dict[int, tuple[int, float]] = {}  # command -> (result, time)
        self._land_thread: threading.Thread | None = None
        self.landing_accepted = False  #: the vehicle acknowledged the last land()
        self._ack_cv = threading.Condition(self._lock)
        self._hb_t: float | None = None  # the last heartbeat of the autopilot
        self._seen_t: float | None = None  # the last message of any kind from it (after a heartbeat)
        self._main_mode = self._sub_mode = 0
        self._armed = False
        self._landed_state = 0
        self._pos_ned = None
        self._vel_ned = np.zeros(3)
        self._pos_t = 0.0
        self._yaw_ned = 0.0
        self._status_text = ""
        self._cmd_enu = np.zeros(3)
        self._cmd_yaw_rate = 0.0
        self._cmd_t: float | None = None
        self._streaming = False
        self._offboard_expected = False
        self._closed = False
        self.counters = {"rx": 0, "foreign": 0, "bad": 0, "setpoints": 0}

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        s = self.s
        try:
            kw = {"source_system": s.own_sysid, "source_component": mav.MAV_COMP_ID_ONBOARD_COMPUTER}
            if not s.url.startswith(("udp", "tcp")):
                kw["baud"] = s.baud
            self._conn = mavutil.mavlink_connection(s.url, **kw)
            _speak_mavlink2(self._conn)
        except Exception as e:  # a bad URL, a port in use, a missing serial device
            raise DriverError(f"mavlink: cannot open {s.url}: {e}") from None
        self._spawn(self._rx_loop, "mavlink-rx")
        self._wait(lambda: self._hb_t is not None, s.connect_timeout_s,
                   f"no heartbeat from system {s.sysid} on {s.url} within {s.connect_timeout_s:g} s")
        self._spawn(self._tx_loop, "mavlink-tx")
        self._streaming = True
        try:
            self._check_cancel("before arming")
            self._cancel.wait(1.0)  # PX4 takes OFFBOARD only after setpoints have streamed for a while
            self._check_cancel("before arming")
            self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming")
            self._wait(lambda: self._armed, 3.0, "the vehicle acknowledged arming but does not report armed")
            self._check_cancel("after arming")
            self._command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_OFFBOARD, 0,
                          what="the switch to OFFBOARD", retry_temporary=True)
            self._wait(lambda: self._main_mode == PX4_MAIN_OFFBOARD, 3.0, "the vehicle does not report OFFBOARD")
            self._offboard_expected = True
            self._climb()
        except StartCancelled:
            if self._armed:  # it may be in the air: land it (close() waits for the acknowledgement)
                log.warning("start cancelled with the vehicle armed: landing")
                self.land()
            raise
        log.info("armed, offboard, at z = %.2f m", self.state().position_m[2])

    def cancel_start(self) -> None:
        self._cancel.set()

    def _check_cancel(self, when: str) -> None:
        if self._cancel.is_set():
            raise StartCancelled(f"mavlink: start cancelled (SIGTERM or SIGINT) {when}; the vehicle "
                                 f"{'is told to land' if self._armed else 'stays on the ground, disarmed'}")

    def close(self) -> None:
        if self._closed:
            return
        land = self._land_thread
        if land is not None and land.is_alive():
            # a landing asked for just before (SIGTERM lands, then closes): let its command
            # be acknowledged before the link goes, within its own retry budget
            land.join(timeout=ACK_RETRIES * ACK_TIMEOUT_S + 0.5)
            if land.is_alive():
                log.error("closing before the vehicle acknowledged the landing: PX4's offboard-loss failsafe takes over")
        self._closed = True
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception as e:  # a link already gone: nothing left to close
                log.debug("mavlink connection not closed cleanly: %s", e)

    # ----------------------------------------------------------------- the daemon's calls
    def state(self) -> VehicleState:
        now = self._clock()
        with self._lock:
            pos_ned = self._pos_ned
            vel_ned = self._vel_ned.copy()
            yaw_ned = self._yaw_ned
            hb_t = self._seen_t
            main, landed, armed = self._main_mode, self._landed_state, self._armed
            stamp = self._pos_t
        detail = ""
        healthy = True
        if hb_t is None or now - hb_t > self.s.heartbeat_timeout_s:
            healthy, detail = (False, f"no heartbeat or telemetry from the vehicle for {now - hb_t:.1f} s") if hb_t else (False, "no heartbeat yet")
        elif self._offboard_expected and main != PX4_MAIN_OFFBOARD:
            healthy, detail = False, f"the vehicle left OFFBOARD (main mode {main}); its last words: {self._status_text!r}"
        elif pos_ned is None:
            healthy, detail = False, "no LOCAL_POSITION_NED yet"
        p = ned_to_enu(pos_ned, self.origin) if pos_ned is not None else self.origin.copy()
        flying = armed and landed != mav.MAV_LANDED_STATE_ON_GROUND
        return VehicleState(p, vel_ned_to_enu(vel_ned), yaw_ned_to_enu(yaw_ned), stamp or now, healthy, flying, detail)

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s: float = 0.0) -> None:
        u, yaw_rate = finite_velocity("mavlink", velocity_world_m_s, yaw_rate_rad_s)
        with self._lock:
            self._cmd_enu = u
            self._cmd_yaw_rate = yaw_rate
            self._cmd_t = self._clock()
        self._wake.set()  # on the link now, not at the next period

    def hold(self) -> None:
        self.send_velocity(np.zeros(3))

    def land(self) -> None:
        """Ask for AUTO LAND and stop the setpoint stream; the ack is awaited on a thread."""
        self._offboard_expected = False
        self._streaming = False
        if self._conn is None or self._closed:
            return

        def ask() -> None:
            try:
                self._command(mav.MAV_CMD_NAV_LAND, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"), what="landing")
                self.landing_accepted = True
                log.info("the vehicle accepted the landing")
            except DriverError as e:
                log.error("%s", e)

        self._spawn(ask, "mavlink-land")
        self._land_thread = self._threads[-1]

    # ----------------------------------------------------------------- start-up helpers
    def _spawn(self, fn, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _wait(self, cond, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            self._check_cancel(f"while waiting: {what}")
            if self._stop.is_set() or time.monotonic() > deadline:
                raise DriverError(f"mavlink: {what}")
            time.sleep(0.02)

    def _command(self, command: int, *params: float, what: str, retry_temporary: bool = False) -> None:
        """COMMAND_LONG with retries until its COMMAND_ACK; DriverError with the vehicle's
        result and last STATUSTEXT unless ACCEPTED."""
        p = list(params) + [0.0] * (7 - len(params))
        attempts = ACK_RETRIES * (3 if retry_temporary else 1)
        result = None
        for attempt in range(attempts):
            sent = self._clock()
            with self._send_lock:
                self._conn.mav.command_long_send(self.s.sysid, self.s.compid, command, attempt, *p)
            with self._ack_cv:
                self._ack_cv.wait_for(lambda: self._acks.get(command, (0, 0.0))[1] >= sent, ACK_TIMEOUT_S)
                got = self._acks.get(command)
            if got is None or got[1] < sent:
                continue  # no ack: send again
            result = got[0]
            if result == mav.MAV_RESULT_ACCEPTED:
                return
            if result == mav.MAV_RESULT_TEMPORARILY_REJECTED and retry_temporary:
                time.sleep(0.5)
                continue
            break
        if result is None:
            raise DriverError(f"mavlink: {what}: no COMMAND_ACK from system {self.s.sysid} after {attempts} tries")
        time.sleep(0.1)  # the STATUSTEXT with the reason usually follows the ack
        why = f"; the vehicle says: {self._status_text!r}" if self._status_text else ""
        raise DriverError(f"mavlink: {what} refused: {_result_name(result)}{why}")

    def _climb(self) -> None:
        z0 = self.state().position_m[2]
        if self.target_z_m <= z0 + 0.02:
            self.hold()
            return
        budget = (self.target_z_m - z0) / self.s.climb_speed_m_s + 10.0
        deadline = time.monotonic() + budget
        while True:
            self._check_cancel("during the climb")
            z = self.state().position_m[2]
            err = self.target_z_m - z
            if err <= 0.02:
                break
            if time.monotonic() > deadline:
                self.hold()
                raise DriverError(f"mavlink: take-off to z = {self.target_z_m:g} m not done within {budget:.0f} s (z = {z:.2f} m)")
            self.send_velocity(np.array([0.0, 0.0, min(self.s.climb_speed_m_s, max(0.1, 2.0 * err))]))
            time.sleep(0.05)
        self.hold()

    # ----------------------------------------------------------------- threads
    def _rx_loop(self) -> None:
        conn = self._conn
        while not self._stop.is_set():
            try:
                msg = conn.recv_match(blocking=True, timeout=0.1)
            except Exception:  # pymavlink raises on some malformed input: count it and go on
                self.counters["bad"] += 1
                continue
            if msg is None:
                continue
            try:
                self._handle(msg)
            except Exception:
                self.counters["bad"] += 1
                log.debug("bad message %r", msg, exc_info=True)

    def _handle(self, msg) -> None:
        t = msg.get_type()
        if t == "BAD_DATA":
            self.counters["bad"] += 1
            return
        if msg.get_srcSystem() != self.s.sysid:
            self.counters["foreign"] += 1
            return
        self.counters["rx"] += 1
        now = self._clock()
        if self._hb_t is not None and msg.get_srcComponent() == self.s.compid:
            with self._lock:
                self._seen_t = now  # any message of the autopilot shows the link alive
        if t == "HEARTBEAT":
            if msg.get_srcComponent() != self.s.compid or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
                return
            self._pin(self._conn)
            with self._lock:
                self._hb_t = self._seen_t = now
                self._armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self._main_mode = (msg.custom_mode >> 16) & 0xFF
                self._sub_mode = (msg.custom_mode >> 24) & 0xFF
        elif t == "LOCAL_POSITION_NED":
            vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if all(math.isfinite(v) for v in vals):
                with self._lock:
                    self._pos_ned = np.array(vals[:3])
                    self._vel_ned = np.array(vals[3:])
                    self._pos_t = now
        elif t == "ATTITUDE":
            if math.isfinite(msg.yaw):
                with self._lock:
                    self._yaw_ned = float(msg.yaw)
        elif t == "EXTENDED_SYS_STATE":
            with self._lock:
                self._landed_state = int(msg.landed_state)
        elif t == "COMMAND_ACK":
            with self._ack_cv:
                self._acks[int(msg.command)] = (int(msg.result), now)
                self._ack_cv.notify_all()
        elif t == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            self._status_text = text.rstrip("\x00")
            log.info("vehicle: %s", self._status_text)

    def _pin(self, conn) -> None:
        """Send only to where the vehicle's heartbeat just came from (UDP listen links)."""
        if not getattr(conn, "udp_server", False):
            return
        seen = getattr(conn, "clients_last_alive", None) or {}
        addr = max(seen, key=seen.get) if seen else getattr(conn, "last_address", None)  # who sent last
        if addr is None:
            return
        pinned = conn.mav.file
        if isinstance(pinned, _PinnedUdp):
            pinned.addr = addr
        else:
            conn.mav.file = _PinnedUdp(conn, addr)

    def _tx_loop(self) -> None:
        period = 1.0 / self.s.setpoint_rate_hz
        next_hb = 0.0
        boot = time.monotonic()
        while not self._stop.is_set():
            self._wake.wait(period)
            self._wake.clear()
            if self._stop.is_set():
                break
            now = self._clock()
            try:
                if now >= next_hb:
                    next_hb = now + 1.0
                    with self._send_lock:
                        self._conn.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
                if not self._streaming:
                    continue
                with self._lock:
                    cmd, yaw_rate, cmd_t = self._cmd_enu, self._cmd_yaw_rate, self._cmd_t
                timeout = self.s.command_timeout_s
                if cmd_t is None or (timeout > 0 and now - cmd_t > timeout):
                    cmd, yaw_rate = np.zeros(3), 0.0
                v = vel_enu_to_ned(cmd)
                with self._send_lock:
                    self._conn.mav.set_position_target_local_ned_send(
                        int((time.monotonic() - boot) * 1000) & 0xFFFFFFFF, self.s.sysid, self.s.compid,
                        mav.MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY_YAW_RATE,
                        0.0, 0.0, 0.0, float(v[0]), float(v[1]), float(v[2]), 0.0, 0.0, 0.0, 0.0, -float(yaw_rate),
                    )
                self.counters["setpoints"] += 1
            except OSError as e:  # the link is gone; state() reports it through the heartbeat age
                log.debug("send failed: %s", e)
                time.sleep(period)
