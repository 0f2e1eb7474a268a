"""The ``mavsdk`` driver: a PX4 vehicle in offboard velocity control, through MAVSDK.

MAVSDK 4 (the native binding: ctypes over the bundled libcmavsdk, no separate server) is
used through its synchronous API, every call of it on one thread of this driver:

- *driver thread* (``mavsdk-<url>``): creates the :class:`mavsdk.Mavsdk` instance and its
  connection, finds the vehicle, runs the start sequence (initial zero setpoint, arm,
  offboard, climb), then loops at ``setpoint_rate_hz`` (and at once when the daemon
  gives a new command) handing the latest command to ``Offboard.set_velocity_ned``; a
  command older than ``command_timeout_s`` is replaced by zero. It also sends the land
  command and watches the landing, and on exit destroys the MAVSDK instance.
- *MAVSDK's own threads* (io, receive, callbacks; created by the library): stream the
  last setpoint at 20 Hz by themselves and call this driver's telemetry callbacks, which
  only copy the values into a cache under a lock. ``Mavsdk.destroy()`` at the end of the
  driver thread joins them; :meth:`MavsdkDriver.close` waits for that (bounded).

The caller's methods never touch MAVSDK: :meth:`state` reads the cache,
:meth:`send_velocity`, :meth:`hold` and :meth:`land` store a request and wake the driver
thread. Only :meth:`start` blocks, for the take-off, bounded by the settings' timeouts.

Setpoint choice: ``VelocityNedYaw`` (velocity in the vehicle's local NED plus an absolute
yaw), not the body-frame yaw-rate variant, so that a world velocity needs no rotation by
a yaw estimate that may lag. The yaw setpoint starts at the vehicle's heading at
start-up (the heading is held) and integrates the commanded ``yaw_rate_rad_s`` (ENU,
counter-clockwise; NED yaw turns the other way).

Health (:attr:`VehicleState.healthy`): False, with the reason in ``detail``, when no
telemetry of any kind (LOCAL_POSITION_NED, ATTITUDE, EXTENDED_SYS_STATE, mode and arming
changes) arrived for ``heartbeat_timeout_s``, when MAVSDK declares the heartbeats lost, or
when the vehicle left OFFBOARD or disarmed while this driver flies it (offboard-loss
failsafe, a pilot); the vehicle's last STATUSTEXT is quoted. Landing is healthy.

MAVSDK quirks this driver works around:

- A synchronous command without an answer blocks about 2 s (measured), even once MAVSDK
  knows the vehicle is gone; hence every call stays on the driver thread.
- ``Offboard.set_velocity_ned`` starts MAVSDK's 20 Hz stream by itself (also before
  ``Offboard.start``), and MAVSDK stops the stream when the heartbeat leaves OFFBOARD, so
  this driver stops handing it setpoints once it lands.
- PX4 answers OFFBOARD with TEMPORARILY_REJECTED until the setpoint stream is
  established; MAVSDK reports that as COMMAND_DENIED, so the stream runs
  ``SETPOINT_WARMUP_S`` before ``Offboard.start``.
- Telemetry callbacks for the flight mode and arming fire on changes only (heartbeats
  do not refresh them), so freshness comes from the streamed messages.
- libmavsdk prints its log to stdout; it is routed to the ``agentd.driver.mavsdk.lib``
  logger instead (process-wide, installed once).
- The results carry no reason: the vehicle's STATUSTEXT around a refusal is added.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time

import numpy as np

from agentd.control.keys import Str, key, settings

from drivers.base import Driver, DriverError, StartCancelled, VehicleState, finite_velocity
from drivers.frames import ned_to_enu, vel_enu_to_ned, vel_ned_to_enu, wrap_pi, yaw_ned_to_enu
from drivers.px4 import PX4Settings

try:  # the registry reports a missing library as a DriverError naming it
    import mavsdk
    from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
    from mavsdk.plugins.action import Action, ActionError
    from mavsdk.plugins.offboard import Offboard, OffboardError, VelocityNedYaw
    from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry
except ImportError as e:  # pragma: no cover - depends on the installation
    raise ImportError(f"the mavsdk driver needs the 'mavsdk' package (>= 4): {e}") from e

__all__ = ["MavsdkDriver", "MavsdkDriverSettings"]


@settings("driver.mavsdk")
class MavsdkDriverSettings(PX4Settings):
    """Table ``[driver.mavsdk]``: PX4 through MAVSDK. ``url`` is a MAVSDK connection URL:
    ``udpin://0.0.0.0:14540``, ``udpout://HOST:PORT``, ``serial:///dev/ttyACM0:921600``."""

    url: Str = key("udpin://127.0.0.1:14540", min_length=1, doc="where the vehicle's offboard link is (a MAVSDK connection URL)")

log = logging.getLogger("agentd.driver.mavsdk")
lib_log = logging.getLogger("agentd.driver.mavsdk.lib")

MAVSDK_CALL_S = 2.5  #: longest a synchronous MAVSDK command call blocks (2.0 s measured without an answer) plus margin (s)
TELEMETRY_WAIT_S = 3.0  #: after the vehicle appears, wait this long for its position and attitude (s)
SETPOINT_WARMUP_S = 1.2  #: setpoints stream at least this long before offboard is asked for (s): PX4
#: rejects OFFBOARD (TEMPORARILY_REJECTED, which MAVSDK reports as COMMAND_DENIED) until its stream is established
MODE_WAIT_S = 3.0  #: after offboard is accepted, wait this long for a heartbeat showing OFFBOARD (s)
STATUS_TEXT_GRACE_S = 0.3  #: after a refusal, wait this long for the vehicle's STATUSTEXT reason (s)
STATUS_TEXT_KEEP = 8  #: recent STATUSTEXT messages kept for error messages
CLIMB_GAIN_1_S = 1.5  #: proportional gain of the take-off climb: speed (m/s) per metre to go
CLIMB_TOLERANCE_M = 0.03  #: the climb is done within this distance of the target altitude (m)
CLIMB_SETTLE_M_S = 0.05  #: ... and with a vertical speed below this (m/s)
CLIMB_MARGIN_S = 10.0  #: climb timeout: twice the nominal climb time plus this (s)
LAND_RETRY_S = 1.0  #: a refused land command is sent again after this (s)
LAND_ATTEMPTS = 5  #: land commands tried before giving up (the detail says so)
DISARM_AFTER_S = 3.0  #: on the ground and still armed this long after landing: disarm (s)
MIN_PUSH_INTERVAL_S = 0.01  #: setpoints reach MAVSDK at most this often (s)
CLOSE_JOIN_S = 2.0 * MAVSDK_CALL_S + 1.0  #: close() waits this long for the driver thread (s)

_lib_log_installed = False
_lib_log_lock = threading.Lock()
_LIB_LEVELS = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}


def _route_mavsdk_log() -> None:
    """Send libmavsdk's log lines (printed to stdout by default) to Python logging.

    The subscription is process-wide in MAVSDK, so it is installed once and kept."""
    global _lib_log_installed
    with _lib_log_lock:
        if _lib_log_installed:
            return

        def on_line(level, message, file, line) -> bool:
            lib_log.log(_LIB_LEVELS.get(int(level), logging.INFO), "%s", message)
            return True  # suppress libmavsdk's own printing

        mavsdk.log_subscribe(on_line)
        _lib_log_installed = True


class _Telemetry:
    """What the MAVSDK callbacks last told us (guarded by the driver's lock)."""

    def __init__(self) -> None:
        self.position_ned_m: np.ndarray | None = None  #: (3,) local NED
        self.velocity_ned_m_s = np.zeros(3)  #: (3,) local NED
        self.position_stamp_s = 0.0  #: wall time the position arrived
        self.yaw_ned_rad: float | None = None  #: clockwise from north
        self.heard_mono_s: float | None = None  #: monotonic time of the newest telemetry of any kind
        self.flight_mode: FlightMode = FlightMode.UNKNOWN
        self.armed = False
        self.landed_state: LandedState = LandedState.UNKNOWN
        self.in_air = False
        self.connected = True  #: MAVSDK's own view (heartbeats within its 3 s timeout)
        self.status_texts: collections.deque = collections.deque(maxlen=STATUS_TEXT_KEEP)  #: (monotonic s, text)

    @property
    def on_ground(self) -> bool:
        if self.landed_state == LandedState.ON_GROUND:
            return True
        return self.landed_state == LandedState.UNKNOWN and not self.in_air

    @property
    def flying(self) -> bool:
        if self.landed_state in (LandedState.IN_AIR, LandedState.TAKING_OFF, LandedState.LANDING):
            return True
        if self.landed_state == LandedState.ON_GROUND:
            return False
        return bool(self.in_air)


class MavsdkDriver(Driver):
    """One PX4 vehicle through MAVSDK; see the module docstring for the threads."""

    name = "mavsdk"
    settings_class = MavsdkDriverSettings

    def __init__(self, settings: MavsdkDriverSettings, start_m, *, clock=time.time):
        """``start_m``: the agent's world-ENU start (m); its z is the take-off altitude when
        ``settings.takeoff_altitude_m`` is 0. ``clock``: wall time for the stamps."""
        self.settings = settings
        self._clock = clock
        self._start_enu_m = np.asarray(start_m, float).copy()
        self._origin_enu_m = np.asarray(settings.origin_enu_m, float)
        alt = settings.takeoff_altitude_m
        self.takeoff_z_m = float(alt if alt > 0 else self._start_enu_m[2])  #: world-ENU z of the take-off climb
        self._lock = threading.Lock()
        self._wake = threading.Event()  # a new command or request for the driver thread
        self._stop = threading.Event()
        self._cancel = threading.Event()  # cancel_start(): SIGTERM during the take-off
        self._started = threading.Event()  # the start sequence finished (well or not)
        self._tel = _Telemetry()
        self._phase = "idle"
        self._detail = ""
        self._start_error: DriverError | None = None
        self._start_deadline_mono: float | None = None  # start() gives up after this
        self._command_enu_m_s = np.zeros(3)
        self._command_yaw_rate_rad_s = 0.0
        self._command_mono_s: float | None = None
        self._land_pending = False
        self._thread: threading.Thread | None = None
        self._closed = False
        self.command_timeouts = 0  #: commands that expired and were replaced by zero
        # owned by the driver thread only
        self._mavsdk: Mavsdk | None = None
        self._system = None
        self._action: Action | None = None
        self._offboard: Offboard | None = None
        self._telemetry: Telemetry | None = None
        self._yaw_sp_ned_rad = 0.0
        self._first_push_mono = 0.0
        self._land_failed = False
        self._arm_sent = False  # arming was accepted: a failed start disarms whatever telemetry says yet
        self._expired = False  # the current command has expired (counted once)
        self._land_attempts = 0
        self._next_land_mono = 0.0
        self._on_ground_mono: float | None = None  # since when the landing vehicle is on the ground
        self._disarm_sent = False

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Connect, arm, switch to offboard and climb to ``takeoff_z_m``; return hovering.

        Blocks for at most about connect_timeout_s + 3 commands + the climb. Raises
        :class:`DriverError` with MAVSDK's result and the vehicle's STATUSTEXT on any
        refusal or timeout, after disarming (on the ground) or landing (in the air)."""
        if self._closed:
            raise DriverError("mavsdk: start() after close()")
        if self._thread is not None:
            raise DriverError("mavsdk: start() was already called")
        _route_mavsdk_log()
        s = self.settings
        with self._lock:
            self._phase = "starting"
            self._start_deadline_mono = time.monotonic() + s.connect_timeout_s + TELEMETRY_WAIT_S + 4 * MAVSDK_CALL_S
        self._thread = threading.Thread(target=self._run, name=f"mavsdk-{s.url}", daemon=True)
        self._thread.start()
        while not self._started.wait(0.05):
            with self._lock:
                deadline = self._start_deadline_mono
            if deadline is not None and time.monotonic() > deadline + 2 * MAVSDK_CALL_S:
                self._stop.set()
                self._wake.set()
                self._thread.join(CLOSE_JOIN_S)
                self._closed = True
                raise DriverError(f"mavsdk: start-up on {s.url} did not finish in time (stuck in {self._detail or 'start-up'})")
        if self._start_error is not None:
            self._thread.join(CLOSE_JOIN_S)
            self._closed = True
            raise self._start_error
        log.info("vehicle %d on %s: airborne at z = %.2f m, offboard", s.sysid, s.url, self.takeoff_z_m)

    def close(self) -> None:
        """Stop the driver thread and destroy MAVSDK (its threads end with it); idempotent.

        Still flying in offboard (land() was not called): the land command is sent once
        (bounded) so the vehicle does not hover on in its offboard-loss failsafe. Never
        waits for the touchdown, nor more than ``CLOSE_JOIN_S`` for the thread."""
        if self._closed and (self._thread is None or not self._thread.is_alive()):
            return
        self._closed = True
        self._stop.set()
        self._wake.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(CLOSE_JOIN_S)
            if t.is_alive():
                log.error("the MAVSDK driver thread did not stop within %.1f s; its MAVSDK instance is left "
                          "to the exit handler", CLOSE_JOIN_S)
        with self._lock:
            self._phase = "closed"

    # ----------------------------------------------------------------- the caller's side
    def state(self) -> VehicleState:
        now = self._clock()
        mono = time.monotonic()
        with self._lock:
            tel = self._tel
            phase = self._phase
            p_ned = tel.position_ned_m
            if p_ned is None:
                p = self._start_enu_m.copy()
                v = np.zeros(3)
                stamp = now
            else:
                p = ned_to_enu(p_ned, self._origin_enu_m)
                v = vel_ned_to_enu(tel.velocity_ned_m_s)
                stamp = tel.position_stamp_s
            yaw = yaw_ned_to_enu(tel.yaw_ned_rad) if tel.yaw_ned_rad is not None else 0.0
            flying = tel.flying
            healthy, detail = self._health(mono)
        return VehicleState(p, v, yaw, stamp, healthy, flying, detail if detail else phase if phase != "flying" else "")

    def _health(self, mono: float) -> tuple[bool, str]:
        """(healthy, why not) from the cache; the caller holds the lock."""
        tel, phase, s = self._tel, self._phase, self.settings
        if phase in ("idle", "closed", "failed"):
            return False, self._detail or {"idle": "not started", "closed": "closed", "failed": "failed"}[phase]
        if tel.heard_mono_s is None:
            return False, "no telemetry from the vehicle yet"
        age = mono - tel.heard_mono_s
        if age > s.heartbeat_timeout_s:
            return False, f"no telemetry from the vehicle for {age:.1f} s (link lost?)"
        if not tel.connected:
            return False, "MAVSDK reports the vehicle disconnected (no heartbeat for 3 s)"
        if tel.position_ned_m is None:
            return False, "no local position from the vehicle yet"
        if phase == "flying":
            if tel.flight_mode != FlightMode.OFFBOARD:
                return False, f"the vehicle left offboard (flight mode {tel.flight_mode.name}){self._last_words()}"
            if not tel.armed:
                return False, f"the vehicle disarmed in flight{self._last_words()}"
        if self._detail:
            return not self._land_failed, self._detail
        return True, ""

    def _last_words(self) -> str:
        texts = self._tel.status_texts
        return f"; its last message: {texts[-1][1]!r}" if texts else ""

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s: float = 0.0) -> None:
        """Store a world-ENU velocity (m/s) and ENU yaw rate (rad/s) for the driver thread."""
        u, r = finite_velocity("mavsdk", velocity_world_m_s, yaw_rate_rad_s)
        with self._lock:
            if self._phase not in ("starting", "flying"):
                return  # landing or landed stays so; start() again (a new driver) to fly
            self._command_enu_m_s = u.copy()
            self._command_yaw_rate_rad_s = r
            self._command_mono_s = time.monotonic()
        self._wake.set()

    def hold(self) -> None:
        """Zero velocity, staying in offboard (the vehicle keeps its heading)."""
        with self._lock:
            if self._phase not in ("starting", "flying"):
                return
            self._command_enu_m_s = np.zeros(3)
            self._command_yaw_rate_rad_s = 0.0
            self._command_mono_s = time.monotonic()
        self._wake.set()

    def land(self) -> None:
        """Ask the driver thread to send Action.land and to watch the landing; returns at once."""
        with self._lock:
            if self._phase not in ("starting", "flying"):
                return
            self._phase = "landing"
            self._land_pending = True
            self._command_enu_m_s = np.zeros(3)
            self._command_yaw_rate_rad_s = 0.0
        self._wake.set()

    # ----------------------------------------------------------------- the driver thread
    def _run(self) -> None:
        try:
            try:
                self._open()
                self._takeoff()
            except DriverError as e:
                self._fail_start(e)
                return
            except Exception as e:  # a MAVSDK call failing in an unforeseen way
                log.exception("start-up failed")
                self._fail_start(DriverError(f"mavsdk: start-up failed: {type(e).__name__}: {e}"))
                return
            with self._lock:
                if self._phase == "starting":
                    self._phase = "flying"
            self._started.set()
            self._fly()
            self._land_on_close()
        finally:
            self._started.set()
            self._teardown()

    def _fail_start(self, err: DriverError) -> None:
        log.error("%s", err)
        try:
            self._abort_flight()
        except Exception:
            log.exception("could not make the vehicle safe after the failed start")
        with self._lock:
            self._phase = "failed"
            self._detail = str(err)
        self._start_error = err

    def _open(self) -> None:
        """Create MAVSDK, its connection, find the vehicle (sysid) and subscribe to telemetry."""
        s = self.settings
        self._set_detail(f"connecting to {s.url}")
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        result = self._mavsdk.add_any_connection(s.url)
        if result != ConnectionResult.SUCCESS:
            raise DriverError(f"mavsdk: cannot open {s.url!r}: {ConnectionResult(result).name} "
                              "(forms: udpin://0.0.0.0:14540, udpout://HOST:PORT, serial:///dev/ttyACM0:921600)")
        deadline = time.monotonic() + s.connect_timeout_s
        self._set_detail(f"waiting for vehicle {s.sysid} on {s.url}")
        while self._system is None:
            for sys_ in self._mavsdk.get_systems():
                if self._system is None and sys_.get_system_id() == s.sysid and sys_.has_autopilot():
                    self._system = sys_
                else:
                    sys_.destroy()
            if self._system is not None:
                break
            if time.monotonic() > deadline:
                raise DriverError(f"mavsdk: no autopilot with system id {s.sysid} on {s.url} within "
                                  f"{s.connect_timeout_s:g} s (connect_timeout_s)")
            self._check_stop()
            time.sleep(0.05)
        if s.compid not in self._system.component_ids():
            log.warning("vehicle %d: component %d not seen (components %s); MAVSDK addresses its autopilot component",
                        s.sysid, s.compid, self._system.component_ids())
        self._telemetry = Telemetry(self._system)
        self._action = Action(self._system)
        self._offboard = Offboard(self._system)
        t = self._telemetry
        t.subscribe_position_velocity_ned(self._on_position_velocity)
        t.subscribe_attitude_euler(self._on_attitude)
        t.subscribe_flight_mode(self._on_flight_mode)
        t.subscribe_armed(self._on_armed)
        t.subscribe_landed_state(self._on_landed_state)
        t.subscribe_in_air(self._on_in_air)
        t.subscribe_status_text(self._on_status_text)
        self._system.subscribe_is_connected(self._on_connected)
        # the callbacks fire on changes only: start from MAVSDK's cached values (non-blocking getters)
        mode, armed, landed, in_air = t.flight_mode(), t.armed(), t.landed_state(), t.in_air()
        with self._lock:
            self._tel.flight_mode, self._tel.armed = mode, bool(armed)
            self._tel.landed_state, self._tel.in_air = landed, bool(in_air)
        self._set_detail("waiting for the vehicle's position and attitude")
        deadline = time.monotonic() + TELEMETRY_WAIT_S
        while True:
            with self._lock:
                have = self._tel.position_ned_m is not None and self._tel.yaw_ned_rad is not None
            if have:
                break
            if time.monotonic() > deadline:
                raise DriverError(f"mavsdk: vehicle {s.sysid} sends no LOCAL_POSITION_NED and ATTITUDE "
                                  f"(nothing within {TELEMETRY_WAIT_S:g} s)")
            self._check_stop()
            time.sleep(0.02)

    def _takeoff(self) -> None:
        s = self.settings
        with self._lock:
            z0 = float(ned_to_enu(self._tel.position_ned_m, self._origin_enu_m)[2])
            self._yaw_sp_ned_rad = float(self._tel.yaw_ned_rad)
            climb_s = 2.0 * abs(self.takeoff_z_m - z0) / s.climb_speed_m_s + CLIMB_MARGIN_S
            self._start_deadline_mono = time.monotonic() + 3 * MAVSDK_CALL_S + MODE_WAIT_S + climb_s
        self._set_detail("arming")
        self._push(np.zeros(3))
        self._first_push_mono = time.monotonic()
        self._call("arming", self._action.arm)
        self._arm_sent = True
        self._check_stop()
        self._set_detail("starting offboard")
        self._push(np.zeros(3))
        warm = self._first_push_mono + SETPOINT_WARMUP_S - time.monotonic()
        if warm > 0:  # PX4 takes offboard only once the setpoint stream is there
            time.sleep(warm)
        self._call("offboard start", self._offboard.start)
        offboard_mono = time.monotonic()
        self._set_detail(f"climbing to z = {self.takeoff_z_m:.2f} m")
        deadline = time.monotonic() + climb_s
        period = 1.0 / s.setpoint_rate_hz
        while True:
            self._check_stop()
            with self._lock:
                z = float(ned_to_enu(self._tel.position_ned_m, self._origin_enu_m)[2])
                vz = -float(self._tel.velocity_ned_m_s[2])
                mode = self._tel.flight_mode
            err = self.takeoff_z_m - z
            if abs(err) < CLIMB_TOLERANCE_M and abs(vz) < CLIMB_SETTLE_M_S:
                break
            if time.monotonic() > deadline:
                raise DriverError(f"mavsdk: the climb to z = {self.takeoff_z_m:.2f} m timed out after {climb_s:.1f} s "
                                  f"at z = {z:.2f} m (flight mode {mode.name}){self._last_words_locked()}")
            up = float(np.clip(CLIMB_GAIN_1_S * err, -s.climb_speed_m_s, s.climb_speed_m_s))
            self._push(np.array([0.0, 0.0, up]))
            time.sleep(period)
        self._push(np.zeros(3))
        while True:  # MAVSDK stops streaming if the heartbeat never shows OFFBOARD
            with self._lock:
                mode = self._tel.flight_mode
            if mode == FlightMode.OFFBOARD:
                break
            if time.monotonic() > offboard_mono + MODE_WAIT_S:
                raise DriverError(f"mavsdk: the vehicle accepted offboard but its heartbeat shows flight mode "
                                  f"{mode.name} {MODE_WAIT_S:g} s later{self._last_words_locked()}")
            self._check_stop()
            time.sleep(0.02)
        with self._lock:  # no command yet: hold (zero) until the daemon gives one
            self._command_enu_m_s = np.zeros(3)
            self._command_yaw_rate_rad_s = 0.0
            self._command_mono_s = None
        self._set_detail("")

    def _fly(self) -> None:
        """The steady loop: forward the newest command (zero when stale), run the landing."""
        period = 1.0 / self.settings.setpoint_rate_hz
        last_mono = time.monotonic()
        errors = 0
        while not self._stop.is_set():
            self._wake.wait(period)
            self._wake.clear()
            gap = MIN_PUSH_INTERVAL_S - (time.monotonic() - last_mono)
            if gap > 0 and self._stop.wait(gap):  # a caller sending faster than this is thinned
                break
            now = time.monotonic()
            dt, last_mono = now - last_mono, now
            try:
                with self._lock:
                    phase = self._phase
                if phase == "flying":
                    self._forward_command(now, dt)
                elif phase == "landing":
                    self._watch_landing(now)
                errors = 0
            except Exception:  # keep the loop (and so the landing) alive; log the first few
                errors += 1
                if errors <= 3:
                    log.exception("driver loop error")

    def _forward_command(self, now: float, dt: float) -> None:
        """Hand the daemon's newest command to MAVSDK, zero once older than command_timeout_s."""
        timeout = self.settings.command_timeout_s
        with self._lock:
            u = self._command_enu_m_s.copy()
            r = self._command_yaw_rate_rad_s
            t_cmd = self._command_mono_s
        if timeout > 0 and t_cmd is not None and now - t_cmd > timeout:
            if not self._expired and (np.any(u) or r):
                self.command_timeouts += 1
                log.warning("no velocity command for %.2f s: zero velocity", timeout)
            self._expired = True
            u, r = np.zeros(3), 0.0
        else:
            self._expired = False
        self._yaw_sp_ned_rad = wrap_pi(self._yaw_sp_ned_rad - r * dt)  # an ENU (counter-clockwise) rate turns NED yaw down
        self._push(u)

    def _watch_landing(self, now: float) -> None:
        """Send the land command (retried if refused), then wait for touchdown and disarm."""
        with self._lock:
            pending = self._land_pending
            on_ground, armed = self._tel.on_ground, self._tel.armed
        if pending:
            if now < self._next_land_mono:
                return
            self._land_attempts += 1
            self._push(np.zeros(3))  # MAVSDK streams the last setpoint until the mode changes
            try:
                self._call("land", self._action.land)
            except DriverError as e:
                self._next_land_mono = now + LAND_RETRY_S
                log.error("%s (attempt %d of %d)", e, self._land_attempts, LAND_ATTEMPTS)
                if self._land_attempts >= LAND_ATTEMPTS:
                    with self._lock:
                        self._land_pending, self._land_failed = False, True
                        self._detail = f"landing refused {self._land_attempts} times: {e}"
                return
            with self._lock:
                self._land_pending, self._detail = False, "landing"
            log.info("landing")
            return
        if not on_ground:
            self._on_ground_mono = None
            return
        if self._on_ground_mono is None:
            self._on_ground_mono = now
        if not armed:
            with self._lock:
                self._phase, self._detail = "landed", ""
            log.info("landed and disarmed")
        elif now - self._on_ground_mono > DISARM_AFTER_S and not self._disarm_sent:
            self._disarm_sent = True  # PX4 disarms by itself after COM_DISARM_LAND; this is the backstop
            try:
                self._call("disarm after landing", self._action.disarm)
            except DriverError as e:
                log.error("%s", e)

    def _land_on_close(self) -> None:
        with self._lock:
            phase, pending = self._phase, self._land_pending
            heard = self._tel.heard_mono_s
        if heard is None or time.monotonic() - heard > self.settings.heartbeat_timeout_s:
            if phase in ("flying", "landing"):
                log.warning("closed while flying with the link lost: no land command (the vehicle's failsafe acts)")
            return
        if phase == "flying" or (phase == "landing" and pending):
            log.warning("closed while flying: sending the land command")
            try:
                self._push(np.zeros(3))
                self._call("land on close", self._action.land)
            except Exception as e:
                log.error("%s", e)

    def _abort_flight(self) -> None:
        """After a failed start: land if airborne, disarm if armed on the ground."""
        if self._action is None:
            return
        with self._lock:
            armed, flying = self._tel.armed or self._arm_sent, self._tel.flying
        try:
            if armed and not flying:
                try:
                    self._call("disarm after the failed start", self._action.disarm)
                    return
                except DriverError as e:
                    # the landed state lags the vehicle by up to a telemetry period: a start
                    # cancelled just after lift-off reads "on the ground" and PX4 refuses to
                    # disarm in the air; leaving it there would leave it hovering in Hold
                    log.warning("%s: landing instead", e)
                    flying = True
            if flying:
                self._push(np.zeros(3))
                self._call("land after the failed start", self._action.land)
        except DriverError as e:
            log.error("%s", e)

    def _teardown(self) -> None:
        m, self._mavsdk = self._mavsdk, None
        self._system = self._action = self._offboard = self._telemetry = None
        if m is not None:
            m.destroy()  # unsubscribes, removes the connection, joins MAVSDK's threads

    # ----------------------------------------------------------------- helpers (driver thread)
    def _push(self, v_enu_m_s: np.ndarray) -> None:
        """Hand a world-ENU velocity and the held yaw to MAVSDK's setpoint stream."""
        n, e, d = vel_enu_to_ned(v_enu_m_s)
        self._offboard.set_velocity_ned(VelocityNedYaw(float(n), float(e), float(d), math.degrees(self._yaw_sp_ned_rad)))

    def _call(self, what: str, fn) -> None:
        """One blocking MAVSDK command; DriverError with its result and the vehicle's reason."""
        t0 = time.monotonic()
        try:
            fn()
        except (ActionError, OffboardError) as e:
            time.sleep(STATUS_TEXT_GRACE_S)  # PX4 explains a refusal in a STATUSTEXT
            with self._lock:
                texts = [t for (m, t) in self._tel.status_texts if m >= t0 - 1.0]
            why = f"; the vehicle says: {' | '.join(texts)}" if texts else ""
            raise DriverError(f"mavsdk: {what} refused by vehicle {self.settings.sysid}: {e.result.name}{why}") from None

    def cancel_start(self) -> None:
        self._cancel.set()

    def _check_stop(self) -> None:
        if self._cancel.is_set():  # the failed start then lands or disarms the vehicle
            raise StartCancelled("mavsdk: start cancelled (SIGTERM or SIGINT); the vehicle was made safe "
                                 "(landed if airborne, disarmed on the ground)")
        if self._stop.is_set():
            raise DriverError("mavsdk: closed during start-up")
        with self._lock:
            if self._land_pending and self._phase == "landing":
                raise DriverError("mavsdk: land() was called during start-up")

    def _set_detail(self, text: str) -> None:
        with self._lock:
            self._detail = text

    def _last_words_locked(self) -> str:
        with self._lock:
            return self._last_words()

    # ----------------------------------------------------------------- MAVSDK callbacks (its thread)
    def _on_position_velocity(self, pv, _ud) -> None:
        p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m], float)
        v = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s], float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return
        stamp = self._clock()
        with self._lock:
            self._tel.position_ned_m, self._tel.velocity_ned_m_s = p, v
            self._tel.position_stamp_s = stamp
            self._tel.heard_mono_s = time.monotonic()

    def _on_attitude(self, euler, _ud) -> None:
        if not math.isfinite(euler.yaw_deg):
            return
        with self._lock:
            self._tel.yaw_ned_rad = wrap_pi(math.radians(euler.yaw_deg))
            self._tel.heard_mono_s = time.monotonic()

    def _on_flight_mode(self, mode, _ud) -> None:
        with self._lock:
            old, self._tel.flight_mode = self._tel.flight_mode, mode
            self._tel.heard_mono_s = time.monotonic()
        if old != mode:
            log.info("flight mode %s -> %s", old.name, mode.name)

    def _on_armed(self, armed, _ud) -> None:
        with self._lock:
            self._tel.armed = bool(armed)
            self._tel.heard_mono_s = time.monotonic()

    def _on_landed_state(self, state, _ud) -> None:
        with self._lock:
            self._tel.landed_state = state
            self._tel.heard_mono_s = time.monotonic()

    def _on_in_air(self, in_air, _ud) -> None:
        with self._lock:
            self._tel.in_air = bool(in_air)
            self._tel.heard_mono_s = time.monotonic()

    def _on_status_text(self, st, _ud) -> None:
        with self._lock:
            self._tel.status_texts.append((time.monotonic(), st.text))
        log.info("vehicle says (%s): %s", st.type.name, st.text)

    def _on_connected(self, connected, _ud) -> None:
        with self._lock:
            self._tel.connected = bool(connected)
        if not connected:
            log.warning("MAVSDK: heartbeats from vehicle %d timed out", self.settings.sysid)
