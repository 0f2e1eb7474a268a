"""The driver side of a simulated vehicle that flies in a process of its own.

With ``vehicle_link = "udp/HOST:PORT"`` in ``[driver.kinematic]``, ``[driver.dynamic]`` or
``[driver.rotorpy]``, the plant does not fly inside the daemon: a vehicle process
(`agentd emulate plant`, :mod:`sim.emulators.plant_vehicle`) flies it, and this driver only speaks
to it over UDP (the protocol is :mod:`drivers.plant_link_proto`). A SIGKILLed daemon
then leaves its vehicle flying on its last command until the vehicle's own command
timeout brakes it, as a real vehicle's offboard-loss failsafe would. The driver keeps no
dynamics of its own.

- ``start()`` sends ``hello`` (again every 0.1 s) and waits for the first state up to
  ``connect_timeout_s``; else DriverError naming the endpoint.
- ``state()`` takes what has queued on the socket since it was last read (never
  blocking) and answers the newest valid state; unhealthy once no state has come for
  :data:`LINK_TIMEOUT_S`, judged by the kernel's arrival time of the datagram (Linux's
  ``SO_TIMESTAMPNS``; elsewhere the time it was read). The vehicle sends its state
  several times a tick and the daemon needs the newest once a tick: a thread woken by
  every datagram cost the daemon more than its ticks (docs/results/realtime.md).
- ``send_velocity`` / ``hold`` / ``land`` send one datagram each from the caller's thread
  (a non-blocking socket: a full buffer drops the datagram and counts it). The thread
  sends a ``ping`` every 0.1 s, so the vehicle keeps sending its state here while the
  daemon commands nothing, repeats ``land`` until the vehicle says it is landing, and
  reads the socket as ``state()`` does, so the counters and the health stay current while
  nobody asks.
"""

from __future__ import annotations

import logging
import math
import secrets
import socket
import struct
import sys
import threading
import time

import numpy as np

from drivers import plant_link_proto as proto
from drivers.base import Driver, DriverError, StartCancelled, VehicleState, finite_velocity

__all__ = ["KEEPALIVE_S", "LINK_TIMEOUT_S", "PlantLink", "parse_link"]

LINK_TIMEOUT_S = 0.5  #: no state for this long: unhealthy (s)
KEEPALIVE_S = 0.1  #: hello (before the first state) / ping period, and land repeat period (s)
_RX_BYTES = 2048
_DRAIN_MAX = 4096  #: datagrams taken by one read at most (a full default receive buffer holds a few hundred)
# Linux's SO_TIMESTAMPNS (asm-generic, which x86, ARM and RISC-V use; the socket module does
# not name it): every datagram comes with its arrival time, a struct timespec of CLOCK_REALTIME
_SO_TIMESTAMPNS = 35 if sys.platform == "linux" else None
_TIMESPEC = struct.Struct("@ll")


def parse_link(endpoint: str) -> tuple[str, int]:
    """``"udp/HOST:PORT"`` -> (HOST, PORT); ValueError otherwise."""
    proto_, sep, rest = endpoint.partition("/") if isinstance(endpoint, str) else ("", "", "")
    host, colon, port = rest.rpartition(":")
    if proto_ != "udp" or not sep or not colon or not host or not (port.isascii() and port.isdigit()) \
            or not 1 <= int(port) <= 65535 or any(c.isspace() for c in host):
        raise ValueError(f"expected a vehicle process's endpoint like \"udp/127.0.0.1:5555\"; got {endpoint!r}")
    return host.strip("[]"), int(port)


def _arrival_s(ancdata) -> float:
    """The monotonic time (s) a datagram arrived: the kernel's stamp among ``ancdata``
    (recvmsg's) when there is one, else now."""
    now = time.monotonic()
    for level, kind, raw in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(raw)
            return min(now, now - (time.time() - (sec + nsec * 1e-9)))
    return now


class PlantLink(Driver):
    """A simulated plant flown by a vehicle process at ``endpoint`` ("udp/HOST:PORT");
    ``name`` is the driver it stands for (kinematic, dynamic, rotorpy)."""

    def __init__(self, name: str, endpoint: str, *, connect_timeout_s: float = 5.0,
                 link_timeout_s: float = LINK_TIMEOUT_S):
        self.name = name
        self.endpoint = endpoint
        try:
            self._addr = parse_link(endpoint)
        except ValueError as e:
            raise DriverError(f"{name}: vehicle_link: {e}") from None
        self.connect_timeout_s = connect_timeout_s
        self.link_timeout_s = link_timeout_s
        self._log = logging.getLogger(f"agentd.driver.{name}")
        self._sid = secrets.randbits(62)
        self._seq = 0
        self._lock = threading.Lock()
        self._rx_lock = threading.Lock()  # one reader of the socket at a time (state() and the thread)
        self._anc_bytes = 0  # room for the kernel's arrival stamp per datagram (0: not stamped)
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cancel = threading.Event()
        self._first = threading.Event()
        self._last: proto.LinkState | None = None
        self._last_rx_s: float | None = None  # monotonic time of the newest state
        self._land_wanted = False
        self._closed = False
        self.counters = {"states": 0, "sent": 0, "send_errors": 0, "refused": 0, "vehicle_restarts": 0}
        self.drops: dict[str, int] = {}  #: bad datagrams from the vehicle, by reason

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        if self._sock is not None or self._closed:
            raise DriverError(f"{self.name}: start() called twice")
        sock = socket.socket(socket.AF_INET6 if ":" in self._addr[0] else socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.connect(self._addr)  # only the vehicle's datagrams are received; the kernel picks our address
        except OSError as e:
            sock.close()
            raise DriverError(f"{self.name}: cannot reach the vehicle process at {self.endpoint}: {e.strerror or e}") from None
        sock.setblocking(False)
        if _SO_TIMESTAMPNS is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._anc_bytes = socket.CMSG_SPACE(_TIMESPEC.size)
            except OSError:  # another kernel: the time of reading stands for the arrival
                pass
        self._sock = sock
        self._thread = threading.Thread(target=self._loop, name=f"{self.name}-link", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.connect_timeout_s
        while not self._first.wait(0.02):
            self._drain()
            if self._cancel.is_set():
                self.close()
                raise StartCancelled(f"{self.name}: start cancelled while waiting for the vehicle process at {self.endpoint}")
            if time.monotonic() > deadline:
                self.close()
                raise DriverError(f"{self.name}: no vehicle process answers at {self.endpoint} within "
                                  f"{self.connect_timeout_s:g} s")
        s = self._last
        self._log.info("vehicle process at %s: %s plant at %s, command timeout %g s%s", self.endpoint, s.plant,
                       np.round(s.position_m, 3).tolist(), s.command_timeout_s, ", LANDED (it stays landed)" if s.landed else "")
        if s.plant != self.name:
            self._log.warning("the vehicle process at %s flies a %s plant, not %s", self.endpoint, s.plant, self.name)

    def cancel_start(self) -> None:
        self._cancel.set()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()

    # ----------------------------------------------------------------- commands
    def state(self) -> VehicleState:
        self._drain()
        with self._lock:
            s, rx = self._last, self._last_rx_s
        if s is None:
            nan = np.full(3, np.nan)
            return VehicleState(nan, nan.copy(), math.nan, 0.0, False, False, f"no state yet from {self.endpoint}")
        age = time.monotonic() - rx
        healthy = age <= self.link_timeout_s
        if not healthy:
            detail = f"no state from the vehicle process at {self.endpoint} for {age:.2f} s"
        else:
            detail = "landed" if s.landed else "landing" if s.landing else ""
        return VehicleState(s.position_m.copy(), s.velocity_m_s.copy(), s.yaw_rad, s.t_s, healthy, not s.landed, detail)

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s: float = 0.0) -> None:
        u, r = finite_velocity(self.name, velocity_world_m_s, yaw_rate_rad_s)
        if np.any(np.abs(u) > proto.MAX_SPEED_M_S) or abs(r) > proto.MAX_YAW_RATE_RAD_S:
            raise DriverError(f"{self.name}: command {u.tolist()} m/s, {r} rad/s beyond the link's limits "
                              f"({proto.MAX_SPEED_M_S:g} m/s, {proto.MAX_YAW_RATE_RAD_S:g} rad/s)")
        self._send("vel", u, r)

    def hold(self) -> None:
        self._send("hold")

    def land(self) -> None:
        self._land_wanted = True
        self._send("land")

    # ----------------------------------------------------------------- internals
    def _send(self, kind: str, u=None, r: float = 0.0) -> None:
        with self._lock:
            sock = self._sock
            if sock is None or self._closed:
                return
            self._seq += 1
            data = proto.encode_command(kind, self._seq, self._sid, time.time(), u, r)
            try:
                sock.send(data)
                self.counters["sent"] += 1
            except ConnectionRefusedError:  # an ICMP "port unreachable" of an earlier datagram: nobody there now
                self.counters["refused"] += 1
            except OSError:  # a full buffer (non-blocking), a closed socket: dropped
                self.counters["send_errors"] += 1

    def _loop(self) -> None:
        """Every :data:`KEEPALIVE_S`: hello or ping (and land, while wanted), and a read."""
        while True:
            self._send("ping" if self._first.is_set() else "hello")
            last = self._last
            if self._land_wanted and (last is None or not (last.landing or last.landed)):
                self._send("land")
            self._drain()
            if self._stop.wait(KEEPALIVE_S):
                return

    def _drain(self) -> None:
        """Take every datagram queued on the socket, without blocking; the newest valid
        state is kept with its arrival time (monotonic)."""
        with self._rx_lock:
            sock = self._sock
            if sock is None or self._closed:
                return
            anc = self._anc_bytes
            for _ in range(_DRAIN_MAX):
                try:
                    if anc:
                        data, ancdata, _, _ = sock.recvmsg(_RX_BYTES, anc)
                    else:  # no stamps (and no recvmsg on some systems)
                        data, ancdata = sock.recv(_RX_BYTES), ()
                except BlockingIOError:
                    return
                except ConnectionRefusedError:
                    with self._lock:
                        self.counters["refused"] += 1
                    return
                except OSError:  # closed under us
                    return
                self._on_datagram(data, _arrival_s(ancdata))

    def _on_datagram(self, data: bytes, rx_s: float) -> None:
        try:
            s = proto.decode_state(data)
        except proto.LinkError as e:
            with self._lock:
                self.drops[e.reason] = self.drops.get(e.reason, 0) + 1
            return
        with self._lock:
            last = self._last
            if last is not None and s.vid != last.vid:
                self.counters["vehicle_restarts"] += 1
                self._log.warning("the vehicle process at %s restarted (a new boot id)", self.endpoint)
            elif last is not None and s.seq <= last.seq:
                self.drops["old_seq"] = self.drops.get("old_seq", 0) + 1
                return
            self._last, self._last_rx_s = s, rx_s
            self.counters["states"] += 1
        self._first.set()
