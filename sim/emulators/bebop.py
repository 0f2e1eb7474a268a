"""A Parrot Bebop 2 for a driver to fly: ARSDK3 over real sockets (loopback), every byte
through :mod:`drivers.bebop_proto`.

Link, as the drone does it:

- *Handshake*: a TCP server on ``discovery_port`` (0 = any free port,
  :attr:`BebopEmulator.discovery_port`) reads one JSON object (a trailing NUL or none)
  naming ``d2c_port`` and replies ``handshake_reply(c2d_port, status)`` with the UDP port
  it bound (ephemeral, :attr:`BebopEmulator.c2d_port`): JSON and one NUL byte in one
  send, as the firmware ends it (pyparrot drops the last byte before parsing), then
  closes the connection. From then on it sends UDP to the TCP peer's address at
  ``d2c_port``. ``handshake_status`` non-zero replies that status and opens nothing;
  ``handshake_garbage`` replies bytes that are not JSON (both for a driver's error tests).
  A later good handshake replaces the controller and resets every sequence counter,
  duplicate filter and pending event.
- *UDP in*: every datagram through ``unpack_datagram`` (bad bytes are counted in
  ``bad_datagrams``, never raised). Every DATA_WITH_ACK frame is acked, repeats too, and
  applied once (:class:`~drivers.bebop_proto.Dedup` per buffer). Pongs (buffer 1) are
  accepted; ACKs on 126+128 release the pending event. Unknown commands are counted.
- *UDP out*: pings on buffer 0 (DATA, payload ``u32 seconds | u32 nanoseconds`` LE of
  the wall clock) every ``ping_period_s``; navdata on buffer 127 (DATA, never acked; one
  datagram of four frames: SpeedChanged, AttitudeChanged, AltitudeChanged, PositionChanged
  with 500 = unavailable, as indoors) at ``navdata_rate_hz``; events on buffer 126
  (DATA_WITH_ACK), stop-and-wait as libARNetwork: one outstanding, resent after
  :data:`EVENT_ACK_TIMEOUT_S` without its ack, at most :data:`EVENT_MAX_RETRIES` times,
  then dropped (counted ``events_dropped``) and the next one goes.

Conventions (the driver must match them):

- *SpeedChanged* is **NED in the world frame** (speedX north, speedY east, speedZ down,
  m/s), as arsdk-xml documents it. bebop_autonomy negates y and z, i.e. it reads the same
  NED numbers into a north-west-up frame; nothing here is body-frame.
- *AttitudeChanged* roll and pitch in rad (roll + = right side down, pitch + = nose up as
  the XML's aeronautical convention: a forward PCMD (pitch + = nose down) reports a
  *negative* pitch), yaw in rad **NED-style: clockwise from north**, in [-pi, pi)
  (``yaw_ned = pi/2 - yaw_enu``). :meth:`BebopEmulator.snapshot` reports the same
  ``roll_rad`` / ``pitch_rad`` (aeronautical) and ``yaw_enu_rad``.
- *AltitudeChanged* is the height above the take-off point (``start_enu_m`` z is ground).

Flight, tilt-commanded as a real Bebop (not a velocity loop):

- FlatTrim: acked, nothing else. TakeOff (landed only): takingoff, climbing to
  ``takeoff_altitude_m`` in :data:`TAKEOFF_DURATION_S`, then hovering (PCMDs are ignored
  while taking off). Landing (in the air): landing at :data:`LANDING_SPEED_M_S`, then
  landed. Emergency (any buffer, normally 12): motors off, on the ground at once, state
  emergency, then landed :data:`EMERGENCY_TO_LANDED_S` later.
- Hovering / flying: PCMD flag 1 sets roll / pitch targets ``pct/100 * max_tilt``
  followed to first order with ``tilt_tau_s``; body acceleration
  ``g tan(tilt)`` (pitch + = nose down = forward along the heading, roll + = right),
  rotated into world ENU by the heading, minus ``drag_1_s * v``; yaw rate
  ``yaw pct/100 * max rotation speed`` (+ = clockwise, so ENU yaw decreases); vertical
  speed follows ``gaz pct/100 * max vertical speed`` to first order with
  :data:`VERTICAL_TAU_S`. The floor stops a descent (it does not land by itself).
  With ``plant="dynamic"`` the same targets (tilt, yaw rate, vertical speed) go to the
  12-state quadrotor of :mod:`sim.plants.dynamic` (bebop2 parameters, ``drag_1_s`` as its linear
  drag) under a PD attitude loop, as the Bebop's own autopilot would fly them.
  PCMD flag 0 (roll and pitch not to be used, as after zeros) is the drone's own hover,
  as a real Bebop holds its place with its downward camera (bebop_autonomy: a zero
  command hovers): the tilt targets brake the horizontal velocity to zero, a desired
  acceleration of :data:`HOVER_BRAKE_1_S` times the velocity against it, within the max
  tilt. Without it a drone sent zeros glided on its drag (0.5 m/s: 1 m).
  'flying' while a command is non-zero or it moves faster than
  :data:`MOVING_SPEED_M_S`, else 'hovering'.
- **No watchdog**: without PCMDs it keeps flying the last one, as the Bebop does; the
  driver must send zeros itself. Only a link loss (nothing at all received for
  ``link_timeout_s`` while in the air) makes it hover (zero command), standing in for the
  real drone's safe hover / return-home on Wi-Fi loss (counted ``link_losses``).
- MaxTilt / MaxVerticalSpeed / MaxRotationSpeed: clamped to the drone's ranges
  (:data:`LIMITS`) and stored; each replies its ``*Changed`` (current, min, max) event.
  AllStates: every state event, then ``AllStatesChanged``.

Left out: video / stream ports, GPS (PositionChanged is always 500), return-home,
geofence, the battery draining, the emergency buffer's retry-forever on our side
(the drone only acks), ack timeouts of frames the controller sends (its business),
ARSDK3 commands outside :data:`drivers.bebop_proto.COMMANDS` (counted unknown, still acked).

Two threads besides the handshake server: *rx* (blocking UDP receive) and *step*
(:data:`STEP_RATE_HZ`: dynamics, navdata, pings, event resends, link check). All stop
within a second of :meth:`BebopEmulator.close`. Shared state is locked.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from drivers import bebop_proto as bp
from drivers.frames import wrap_pi, yaw_enu_to_ned

__all__ = ["BebopEmulator", "BebopEmulatorSettings", "EmulatorError", "InvalidEmulatorSettings", "ZenohMocap",
           "COUNTERS", "LIMITS"]

log = logging.getLogger("sim.bebop")

GRAVITY_M_S2 = 9.81
STEP_RATE_HZ = 200.0  #: dynamics steps per second
RX_TIMEOUT_S = 0.1  #: blocking waits of the rx and handshake threads
HANDSHAKE_READ_TIMEOUT_S = 2.0  #: a controller must send its JSON within this
TAKEOFF_DURATION_S = 2.0  #: take-off climbs to takeoff_altitude_m in this time
LANDING_SPEED_M_S = 0.7  #: descent speed of Landing
EMERGENCY_TO_LANDED_S = 1.0  #: emergency state this long, then landed
VERTICAL_TAU_S = 0.2  #: first-order response of the vertical speed to gaz
HOVER_BRAKE_1_S = 2.0  #: PCMD flag 0: the drone's own hover brakes its horizontal velocity at this rate (1/s)
MOVING_SPEED_M_S = 0.05  #: faster than this (or a non-zero PCMD): 'flying', else 'hovering'
EVENT_ACK_TIMEOUT_S = 0.150  #: an event without ack is resent after this
EVENT_MAX_RETRIES = 5  #: resends of one event before it is dropped
EVENT_QUEUE_MAX = 256  #: pending events beyond this are dropped (oldest first)
PCMD_LOG_MAXLEN = 100_000
UNAVAILABLE = 500.0  #: PositionChanged value for "no GPS fix"
#: setting -> (min, max) the drone accepts (values outside are clamped)
LIMITS = {"max_tilt_deg": (5.0, 35.0), "max_vertical_speed_m_s": (0.5, 2.5), "max_rotation_speed_deg_s": (10.0, 200.0)}
_DEFAULTS = {"max_tilt_deg": 15.0, "max_vertical_speed_m_s": 1.0, "max_rotation_speed_deg_s": 100.0}
COUNTERS = ("datagrams", "frames", "acks_sent", "acks_received", "duplicates", "bad_datagrams", "bad_commands",
            "unknown_commands", "commands", "pcmd", "pongs", "pings_sent", "navdata_sent", "events_sent",
            "event_resends", "events_dropped", "handshakes", "handshakes_refused", "send_errors", "callback_errors",
            "link_losses")
_STATE = {name: i for i, name in enumerate(bp.FLYING_STATES)}
_AIRBORNE = ("takingoff", "hovering", "flying", "landing")
_PING = struct.Struct("<II")


class EmulatorError(Exception):
    """The emulator cannot do what was asked (bad settings, a port in use, started twice)."""


class InvalidEmulatorSettings(EmulatorError, ValueError):
    """A field of :class:`BebopEmulatorSettings` is out of range."""


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class BebopEmulatorSettings:
    """One emulated Bebop 2. Validated when built (:class:`InvalidEmulatorSettings`)."""

    host: str = "127.0.0.1"  #: address of the handshake server and the UDP socket
    discovery_port: int = 44444  #: TCP port of the JSON handshake (0 = any free port)
    start_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: power-on position, world ENU, on the ground (m)
    start_yaw_enu_rad: float = 0.0  #: power-on heading, ENU (rad; 0 = facing east)
    navdata_rate_hz: float = 20.0  #: Speed/Attitude/Altitude/PositionChanged and pose_callback (Hz)
    battery_percent: int = 87  #: BatteryStateChanged (constant)
    drag_1_s: float = 0.5  #: linear horizontal drag (1/s)
    tilt_tau_s: float = 0.1  #: first-order response of roll/pitch to the PCMD (s)
    takeoff_altitude_m: float = 1.0  #: hover height after TakeOff (m above the ground)
    handshake_status: int = 0  #: status of the handshake reply (non-zero: refuse, open nothing)
    handshake_garbage: bool = False  #: reply bytes that are not JSON
    ping_period_s: float = 0.5  #: pings on buffer 0 this often (s)
    link_timeout_s: float = 5.0  #: nothing received this long in the air: hover (s)
    plant: str = "tilt"  #: "tilt" (first-order tilt, g tan(tilt), drag) or "dynamic" (the 12-state bebop2 of sim.plants.dynamic with its own attitude loop)

    def __post_init__(self) -> None:
        def bad(name: str, what: str) -> InvalidEmulatorSettings:
            return InvalidEmulatorSettings(f"{name}: must be {what}; got {getattr(self, name)!r}")

        if self.plant not in ("tilt", "dynamic"):
            raise bad("plant", '"tilt" or "dynamic"')

        if not isinstance(self.host, str) or not self.host:
            raise bad("host", "a host name or address")
        v = self.discovery_port
        if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= 65535:
            raise bad("discovery_port", "a port 0-65535")
        p = self.start_enu_m
        if isinstance(p, (str, bytes)) or not hasattr(p, "__len__") or len(p) != 3 or not all(_finite(c) for c in p):
            raise bad("start_enu_m", "3 finite numbers")
        object.__setattr__(self, "start_enu_m", tuple(float(c) for c in p))
        if not _finite(self.start_yaw_enu_rad):
            raise bad("start_yaw_enu_rad", "a finite number")
        for name in ("navdata_rate_hz", "takeoff_altitude_m", "ping_period_s", "link_timeout_s"):
            if not _finite(getattr(self, name)) or getattr(self, name) <= 0:
                raise bad(name, "a finite number > 0")
        for name in ("drag_1_s", "tilt_tau_s"):
            if not _finite(getattr(self, name)) or getattr(self, name) < 0:
                raise bad(name, "a finite number >= 0")
        b = self.battery_percent
        if not isinstance(b, int) or isinstance(b, bool) or not 0 <= b <= 100:
            raise bad("battery_percent", "an integer 0-100")
        h = self.handshake_status
        if not isinstance(h, int) or isinstance(h, bool):
            raise bad("handshake_status", "an integer")
        if not isinstance(self.handshake_garbage, bool):
            raise bad("handshake_garbage", "true or false")


class ZenohMocap:
    """A ``pose_callback`` publishing the true pose as :class:`agentd.bus.wire.MocapMsg` on
    ``dmpc/<fleet>/mocap/<agent_id>`` through an open Zenoh ``session`` (as the mocap room
    would). Safe to call from the emulator's step thread."""

    def __init__(self, session, fleet: str, agent_id: str):
        from agentd.bus.wire import mocap_key

        self.key = mocap_key(fleet, agent_id)  # ValueError for a bad fleet or id
        self.agent_id = agent_id
        self._pub = session.declare_publisher(self.key)
        self._seq = 0
        self._lock = threading.Lock()

    def __call__(self, position_enu_m, yaw_enu_rad: float, stamp_s: float) -> None:
        from agentd.bus.wire import MocapMsg, encode

        with self._lock:
            self._seq += 1
            msg = MocapMsg(sender=self.agent_id, seq=self._seq, stamp_s=float(stamp_s),
                           position_m=np.asarray(position_enu_m, float), yaw_rad=float(yaw_enu_rad))
            self._pub.put(encode(msg))

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # noqa: BLE001 - the session may be closed already
            pass


class BebopEmulator:
    """One Bebop 2; a context manager (``with BebopEmulator(s) as emu:``)."""

    def __init__(self, settings: BebopEmulatorSettings, *, pose_callback=None):
        self.settings = s = settings
        self._pose_callback = pose_callback
        self._lock, self._tx_lock, self._stop = threading.RLock(), threading.Lock(), threading.Event()
        self._threads: list[threading.Thread] = []
        self._tcp: socket.socket | None = None
        self._udp: socket.socket | None = None
        self._started = self._closed = False
        self._counters = dict.fromkeys(COUNTERS, 0)
        self._pcmd_log: collections.deque = collections.deque(maxlen=PCMD_LOG_MAXLEN)
        # link
        self._dest: tuple[str, int] | None = None
        self._tx_seq, self._dedup = bp.SeqCounters(), bp.Dedup()
        self._events: collections.deque[bytes] = collections.deque()
        self._pending: tuple[int, bytes, float, int] | None = None  # (seq, datagram, sent at, resends)
        self._last_rx_s: float | None = None
        self._link_lost = False
        # vehicle
        self._ground_z_m = s.start_enu_m[2]
        self._pos = np.asarray(s.start_enu_m, float).copy()
        self._vel = np.zeros(3)
        self._yaw_enu = wrap_pi(s.start_yaw_enu_rad)
        self._stepped_wall_s = time.time()  # wall time of the newest step
        self._roll = self._pitch_fwd = 0.0  # roll + right down; pitch_fwd + = nose down (forward)
        self._state = "landed"
        self._state_since = 0.0
        self._settings = dict(_DEFAULTS)
        self._cmd = (0, 0, 0, 0, 0)  # flag, roll, pitch, yaw, gaz of the last PCMD (kept: no watchdog)
        self._last_pcmd: dict | None = None
        self._dyn = None
        if s.plant == "dynamic":
            from sim.plants.dynamic import DynamicPlant, vehicle_params

            self._dyn = DynamicPlant.at(self._pos, vehicle_params("bebop2", linear_drag_1_s=s.drag_1_s),
                                        yaw_rad=self._yaw_enu, ground_z_m=self._ground_z_m)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> BebopEmulator:
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        """Bind the handshake server and the UDP socket, start the threads."""
        if self._started or self._closed:
            raise EmulatorError("BebopEmulator.start: already started (an emulator runs once)")
        s = self.settings
        tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            tcp.bind((s.host, s.discovery_port))
            tcp.listen(4)
            tcp.settimeout(RX_TIMEOUT_S)
            udp.bind((s.host, 0))
            udp.settimeout(RX_TIMEOUT_S)
            udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        except OSError as e:
            tcp.close()
            udp.close()
            raise EmulatorError(f"BebopEmulator: cannot bind {s.host}:{s.discovery_port} (TCP) and a UDP port: {e}") from e
        self._tcp, self._udp, self._started = tcp, udp, True
        self._state_since = time.monotonic()
        for name, fn in (("bebop-handshake", self._tcp_loop), ("bebop-rx", self._rx_loop), ("bebop-step", self._step_loop)):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        """Stop the threads (within 1 s) and close the sockets. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        with self._tx_lock:
            for sock in (self._tcp, self._udp):
                if sock is not None:
                    sock.close()
            self._tcp = self._udp = None

    @property
    def discovery_port(self) -> int:
        """The TCP handshake port actually bound (0 before start())."""
        sock = self._tcp
        return sock.getsockname()[1] if sock is not None else 0

    @property
    def c2d_port(self) -> int:
        """The UDP port the controller sends to (the handshake's ``c2d_port``); 0 before start()."""
        sock = self._udp
        return sock.getsockname()[1] if sock is not None else 0

    # ------------------------------------------------------------------ observation
    def truth_sample(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """The true pose for the referee (:mod:`sim.emulators.truth`): position (3,) m and velocity (3,)
        m/s world ENU, yaw (ENU rad), and the wall time of the step they are from."""
        with self._lock:
            return np.array(self._pos, float), np.array(self._vel, float), float(self._yaw_enu), self._stepped_wall_s

    def snapshot(self) -> dict:
        """A thread-safe copy of the drone's state and counters."""
        with self._lock:
            return {
                "position_enu_m": [float(c) for c in self._pos], "velocity_enu_m_s": [float(c) for c in self._vel],
                "yaw_enu_rad": float(self._yaw_enu), "roll_rad": float(self._roll), "pitch_rad": float(-self._pitch_fwd),
                "flying_state": self._state, "max_tilt_deg": self._settings["max_tilt_deg"],
                "max_vertical_speed_m_s": self._settings["max_vertical_speed_m_s"],
                "max_rotation_speed_deg_s": self._settings["max_rotation_speed_deg_s"],
                "battery_percent": self.settings.battery_percent, "connected": self._dest is not None,
                "d2c": list(self._dest) if self._dest else None, "link_lost": self._link_lost,
                "counters": dict(self._counters), "last_pcmd": dict(self._last_pcmd) if self._last_pcmd else None,
                "pcmd_log": list(self._pcmd_log), "pending_events": len(self._events) + (self._pending is not None),
            }

    def _bump(self, counter: str, n: int = 1) -> None:
        with self._lock:
            self._counters[counter] += n

    # ------------------------------------------------------------------ sending
    def _sendto(self, data: bytes, dest: tuple[str, int] | None) -> None:
        if dest is None:
            return
        with self._tx_lock:
            sock = self._udp
            if sock is None:
                return
            try:
                sock.sendto(data, dest)
            except OSError:  # nobody listening yet: the drone keeps sending regardless
                self._bump("send_errors")

    def _frame(self, ftype: int, buffer: int, payload: bytes) -> bytes:
        """One packed frame with the next seq of ``buffer`` (lock held)."""
        return bp.pack_frame(bp.Frame(ftype, buffer, self._tx_seq.next(buffer), payload))

    def _queue_event(self, name: str, *args) -> None:
        """Queue one event for buffer 126 (lock held)."""
        if len(self._events) >= EVENT_QUEUE_MAX:
            self._events.popleft()
            self._counters["events_dropped"] += 1
        self._events.append(bp.encode_command(name, *args))

    def _service_events(self, now: float) -> list[bytes]:
        """Stop-and-wait on buffer 126: resend or drop the pending event, send the next (lock held)."""
        out = []
        if self._dest is None:
            return out
        if self._pending is not None:
            seq, data, sent_s, resends = self._pending
            if now - sent_s < EVENT_ACK_TIMEOUT_S:
                return out
            if resends < EVENT_MAX_RETRIES:
                self._pending = (seq, data, now, resends + 1)
                self._counters["event_resends"] += 1
                return [data]
            self._pending = None
            self._counters["events_dropped"] += 1
        if self._events:
            seq = self._tx_seq.next(bp.BUF_D2C_EVENT)
            data = bp.pack_frame(bp.Frame(bp.DATA_WITH_ACK, bp.BUF_D2C_EVENT, seq, self._events.popleft()))
            self._pending = (seq, data, now, 0)
            self._counters["events_sent"] += 1
            out.append(data)
        return out

    def _set_state(self, name: str, now: float) -> None:
        """Change the flying state and queue its event (lock held)."""
        if name != self._state:
            self._state, self._state_since = name, now
            self._queue_event("PilotingState.FlyingStateChanged", _STATE[name])

    # ------------------------------------------------------------------ handshake
    def _tcp_loop(self) -> None:
        srv = self._tcp
        while not self._stop.is_set():
            try:
                conn, addr = srv.accept()
            except socket.timeout:
                continue
            except OSError:
                self._stop.wait(0.01)
                continue
            try:
                with conn:
                    self._handshake(conn, addr)
            except Exception:  # noqa: BLE001 - a bad controller must not kill the server
                log.exception("bebop emulator: handshake failed")
                self._bump("handshakes_refused")

    def _handshake(self, conn: socket.socket, addr) -> None:
        s = self.settings
        conn.settimeout(HANDSHAKE_READ_TIMEOUT_S)
        data, request = b"", None
        deadline = time.monotonic() + HANDSHAKE_READ_TIMEOUT_S
        while request is None and time.monotonic() < deadline and len(data) < 65536:
            try:
                chunk = conn.recv(4096)
            except (socket.timeout, OSError):
                break
            if not chunk:
                break
            data += chunk
            try:
                request = json.loads(data.split(b"\0", 1)[0].decode("utf-8"))
            except (UnicodeDecodeError, ValueError, RecursionError):
                if b"\0" in data:
                    break
        port = request.get("d2c_port") if isinstance(request, dict) else None
        ok = isinstance(port, int) and not isinstance(port, bool) and 1 <= port <= 65535
        c2d = self.c2d_port
        if s.handshake_garbage:
            reply, ok = b"\x00<html>not json\xff", False
        elif not ok:
            reply = bp.handshake_reply(c2d, -4000)  # "error": a request without a usable d2c_port
        else:
            reply = bp.handshake_reply(c2d, s.handshake_status, arstream_fragment_size=65000,
                                       arstream_fragment_maximum_number=4, c2d_update_port=51, c2d_user_port=21)
            ok = s.handshake_status == 0
        conn.sendall(reply)
        with self._lock:
            if not ok:
                self._counters["handshakes_refused"] += 1
                return
            self._counters["handshakes"] += 1
            self._dest = (addr[0], port)
            self._tx_seq.reset()
            self._dedup.reset()
            self._events.clear()
            self._pending = None
            self._last_rx_s = time.monotonic()
            self._link_lost = False

    # ------------------------------------------------------------------ receiving
    def _rx_loop(self) -> None:
        sock = self._udp
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:
                self._stop.wait(0.01)
                continue
            try:
                out = self._on_datagram(data, time.monotonic())
            except Exception:  # noqa: BLE001 - a bug of ours must not kill the link
                log.exception("bebop emulator: failed to handle a datagram")
                self._bump("bad_datagrams")
                continue
            with self._lock:
                dest = self._dest
            for d in out:
                self._sendto(d, dest)

    def _on_datagram(self, data: bytes, now: float) -> list[bytes]:
        frames, errors = bp.unpack_datagram(data)
        out: list[bytes] = []
        with self._lock:
            self._counters["datagrams"] += 1
            if errors:
                self._counters["bad_datagrams"] += 1
            self._counters["frames"] += len(frames)
            if frames:
                self._last_rx_s = now
                self._link_lost = False
            for f in frames:
                if f.type == bp.ACK:
                    self._on_ack(f)
                    continue
                if f.buffer == bp.BUF_PONG:
                    self._counters["pongs"] += 1
                    continue
                if f.type == bp.DATA_WITH_ACK:
                    if f.buffer >= 128:
                        self._counters["bad_datagrams"] += 1  # data on an ack buffer: nothing to answer
                        continue
                    out.append(bp.pack_frame(bp.ack_for(f, self._tx_seq)))
                    self._counters["acks_sent"] += 1
                    if not self._dedup.is_new(f.buffer, f.seq):
                        self._counters["duplicates"] += 1
                        continue
                out.extend(self._on_command(f.payload, now))
            if self._dest is not None:
                out.extend(self._service_events(now))  # a fresh event (a *Changed reply) goes at once
        return out

    def _on_ack(self, f: bp.Frame) -> None:
        """An ACK from the controller: release the pending event it names (lock held)."""
        self._counters["acks_received"] += 1
        if f.buffer == bp.ack_buffer(bp.BUF_D2C_EVENT) and len(f.payload) == 1 and self._pending is not None:
            if f.payload[0] == self._pending[0]:
                self._pending = None

    def _on_command(self, payload: bytes, now: float) -> list[bytes]:
        """Decode and carry out one command (lock held)."""
        try:
            name, args = bp.decode_command(payload)
        except bp.ProtoError as e:
            self._counters["unknown_commands" if e.reason.startswith("unknown command") else "bad_commands"] += 1
            return []
        st = self._state
        if name == "Piloting.PCMD":
            self._counters["pcmd"] += 1
            cmd = (args["flag"], args["roll"], args["pitch"], args["yaw"], args["gaz"])
            wall = time.time()
            self._pcmd_log.append((wall, *cmd))
            self._last_pcmd = {"time_s": wall, "flag": cmd[0], "roll": cmd[1], "pitch": cmd[2], "yaw": cmd[3],
                               "gaz": cmd[4], "seq": args["timestampAndSeqNum"] >> 24,
                               "timestamp_ms": args["timestampAndSeqNum"] & 0xFFFFFF}
            self._cmd = cmd
            return []
        self._counters["commands"] += 1
        if name == "Piloting.FlatTrim":
            pass
        elif name == "Piloting.TakeOff":
            if st == "landed":
                self._set_state("takingoff", now)
        elif name == "Piloting.Landing":
            if st in ("takingoff", "hovering", "flying"):
                self._set_state("landing", now)
        elif name == "Piloting.Emergency":
            self._pos[2] = self._ground_z_m
            self._vel[:] = 0.0
            self._roll = self._pitch_fwd = 0.0
            self._cmd = (0, 0, 0, 0, 0)
            self._set_state("emergency", now)
        elif name in ("PilotingSettings.MaxTilt", "SpeedSettings.MaxVerticalSpeed", "SpeedSettings.MaxRotationSpeed"):
            key, event = {"PilotingSettings.MaxTilt": ("max_tilt_deg", "PilotingSettingsState.MaxTiltChanged"),
                          "SpeedSettings.MaxVerticalSpeed": ("max_vertical_speed_m_s", "SpeedSettingsState.MaxVerticalSpeedChanged"),
                          "SpeedSettings.MaxRotationSpeed": ("max_rotation_speed_deg_s", "SpeedSettingsState.MaxRotationSpeedChanged"),
                          }[name]
            lo, hi = LIMITS[key]
            v = float(args["current"])
            if math.isfinite(v):
                self._settings[key] = min(hi, max(lo, v))
            self._queue_event(event, self._settings[key], lo, hi)
        elif name == "Common.AllStates":
            self._queue_all_states()
        else:  # a known id the drone does not take from a controller (a state message)
            self._counters["unknown_commands"] += 1
        return []

    def _queue_all_states(self) -> None:
        for key, event in (("max_tilt_deg", "PilotingSettingsState.MaxTiltChanged"),
                           ("max_vertical_speed_m_s", "SpeedSettingsState.MaxVerticalSpeedChanged"),
                           ("max_rotation_speed_deg_s", "SpeedSettingsState.MaxRotationSpeedChanged")):
            self._queue_event(event, self._settings[key], *LIMITS[key])
        self._queue_event("CommonState.BatteryStateChanged", self.settings.battery_percent)
        self._queue_event("PilotingState.FlyingStateChanged", _STATE[self._state])
        self._queue_event("CommonState.AllStatesChanged")

    # ------------------------------------------------------------------ dynamics and telemetry
    def _step_loop(self) -> None:
        s = self.settings
        period = 1.0 / STEP_RATE_HZ
        last = next_t = time.monotonic()
        nav_due = ping_due = last
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            now = time.monotonic()
            dt, last = min(now - last, 0.1), now
            out: list[bytes] = []
            pose = None
            with self._lock:
                self._step(now, dt)
                self._stepped_wall_s = time.time()
                dest = self._dest
                if dest is not None:
                    if now >= ping_due:
                        t = time.time()
                        sec = int(t)
                        out.append(self._frame(bp.DATA, bp.BUF_PING,
                                               _PING.pack(sec & 0xFFFFFFFF, int((t - sec) * 1e9) & 0xFFFFFFFF)))
                        self._counters["pings_sent"] += 1
                        ping_due = max(ping_due + s.ping_period_s, now - s.ping_period_s)
                    out.extend(self._service_events(now))
                if now >= nav_due:
                    if dest is not None:
                        out.append(self._navdata())
                        self._counters["navdata_sent"] += 1
                    pose = (self._pos.copy(), float(self._yaw_enu), time.time())
                    nav_due = max(nav_due + 1.0 / s.navdata_rate_hz, now - 1.0 / s.navdata_rate_hz)
            for d in out:
                self._sendto(d, dest)
            if pose is not None and self._pose_callback is not None:
                try:
                    self._pose_callback(*pose)
                except Exception:  # noqa: BLE001 - a subscriber's bug must not stop the drone
                    log.exception("bebop emulator: pose_callback failed")
                    self._bump("callback_errors")
            next_t += period
            if next_t < now - 0.1:
                next_t = now

    def _navdata(self) -> bytes:
        """One datagram of the four navdata frames on buffer 127 (lock held)."""
        v = self._vel
        yaw_ned = yaw_enu_to_ned(self._yaw_enu)
        parts = [
            ("PilotingState.SpeedChanged", (float(v[1]), float(v[0]), float(-v[2]))),  # NED
            ("PilotingState.AttitudeChanged", (float(self._roll), float(-self._pitch_fwd), float(yaw_ned))),
            ("PilotingState.AltitudeChanged", (float(self._pos[2] - self._ground_z_m),)),
            ("PilotingState.PositionChanged", (UNAVAILABLE, UNAVAILABLE, UNAVAILABLE)),
        ]
        return b"".join(self._frame(bp.DATA, bp.BUF_D2C_NAV, bp.encode_command(n, *a)) for n, a in parts)

    def _step_dynamic(self, roll_t: float, pitch_t: float, yaw_rate_cw: float, vz_t: float, dt: float) -> None:
        """One step of the 12-state plant under its attitude loop (lock held)."""
        d = self._dyn
        d.step_attitude(roll_t, pitch_t, -yaw_rate_cw, vz_t, dt)  # + yaw = clockwise on the wire
        self._pos, self._vel = d.position_m, d.velocity_m_s
        self._roll, self._pitch_fwd, yaw = d.attitude_rad
        self._yaw_enu = wrap_pi(yaw)

    def _hover_tilt(self, max_tilt_rad: float) -> tuple[float, float]:
        """(roll, pitch forward) targets of the drone's own hover (PCMD flag 0): a desired
        world acceleration of -HOVER_BRAKE_1_S v, in the body frame, as tilt, within the
        max tilt (lock held)."""
        ax, ay = -HOVER_BRAKE_1_S * self._vel[0], -HOVER_BRAKE_1_S * self._vel[1]
        c, sn = math.cos(self._yaw_enu), math.sin(self._yaw_enu)
        fwd, right = ax * c + ay * sn, ax * sn - ay * c

        def tilt(a: float) -> float:
            return max(-max_tilt_rad, min(max_tilt_rad, math.atan(a / GRAVITY_M_S2)))

        return tilt(right), tilt(fwd)

    def _step(self, now: float, dt: float) -> None:
        """Link check, flight-state machine, one integration step (lock held)."""
        s = self.settings
        st = self._state
        if (st in _AIRBORNE and not self._link_lost and self._last_rx_s is not None
                and now - self._last_rx_s > s.link_timeout_s):
            self._link_lost = True
            self._cmd = (0, 0, 0, 0, 0)  # safe hover
            self._counters["link_losses"] += 1
        if dt <= 0:
            return
        ground = self._ground_z_m
        if st == "emergency":
            if now - self._state_since >= EMERGENCY_TO_LANDED_S:
                self._set_state("landed", now)
            return
        if st == "landed":
            self._vel[:] = 0.0
            self._roll = self._pitch_fwd = 0.0
            return
        mt = math.radians(self._settings["max_tilt_deg"])
        flag, roll_pct, pitch_pct, yaw_pct, gaz_pct = self._cmd
        if st in ("hovering", "flying"):
            if flag:
                roll_t, pitch_t = roll_pct / 100.0 * mt, pitch_pct / 100.0 * mt
            else:  # the drone's own hover: it brakes its horizontal velocity to zero and holds
                roll_t, pitch_t = self._hover_tilt(mt)
            yaw_rate = math.radians(yaw_pct / 100.0 * self._settings["max_rotation_speed_deg_s"])
            vz_t = gaz_pct / 100.0 * self._settings["max_vertical_speed_m_s"]
        else:  # taking off / landing: level, no yaw, the climb or descent of the manoeuvre
            roll_t = pitch_t = yaw_rate = 0.0
            vz_t = s.takeoff_altitude_m / TAKEOFF_DURATION_S if st == "takingoff" else -LANDING_SPEED_M_S
        if self._dyn is not None:
            self._step_dynamic(roll_t, pitch_t, yaw_rate, vz_t, dt)
        else:
            k = 1.0 - math.exp(-dt / s.tilt_tau_s) if s.tilt_tau_s > 0 else 1.0
            self._roll += (roll_t - self._roll) * k
            self._pitch_fwd += (pitch_t - self._pitch_fwd) * k
            # body accelerations (forward, right) -> world ENU by the heading
            fwd, right = GRAVITY_M_S2 * math.tan(self._pitch_fwd), GRAVITY_M_S2 * math.tan(self._roll)
            c, sn = math.cos(self._yaw_enu), math.sin(self._yaw_enu)
            ax = fwd * c + right * sn - s.drag_1_s * self._vel[0]
            ay = fwd * sn - right * c - s.drag_1_s * self._vel[1]
            self._vel[0] += ax * dt
            self._vel[1] += ay * dt
            kz = 1.0 - math.exp(-dt / VERTICAL_TAU_S)
            self._vel[2] += (vz_t - self._vel[2]) * kz
            self._pos += self._vel * dt
            self._yaw_enu = wrap_pi(self._yaw_enu - yaw_rate * dt)  # + yaw = clockwise
        if st == "takingoff" and self._pos[2] >= ground + s.takeoff_altitude_m:
            self._pos[2], self._vel[2] = ground + s.takeoff_altitude_m, 0.0
            self._set_state("hovering", now)
        elif st == "landing" and self._pos[2] <= ground:
            self._pos[2] = ground
            self._vel[:] = 0.0
            self._roll = self._pitch_fwd = 0.0
            self._cmd = (0, 0, 0, 0, 0)
            self._set_state("landed", now)
        elif self._pos[2] < ground:  # the floor: a descent stops there, it does not land
            self._pos[2], self._vel[2] = ground, max(0.0, self._vel[2])
        if self._dyn is not None:  # the floor and the take-off height above are the emulator's
            self._dyn.position_m, self._dyn.velocity_m_s = self._pos, self._vel
        if st in ("hovering", "flying"):
            commanding = bool(flag and (roll_pct or pitch_pct)) or bool(yaw_pct or gaz_pct)
            moving = commanding or float(np.linalg.norm(self._vel)) > MOVING_SPEED_M_S
            self._set_state("flying" if moving else "hovering", now)
