"""Third-party clients against our emulators, over real sockets on loopback.

The Bebop emulator (:mod:`sim.bebop`) is flown by pyparrot 1.5.20 (``pyparrot.Bebop``,
unmodified): connect, the states it asks for, a setting, take-off, a PCMD, landing, and
the checks are on the emulator's side. What pyparrot needs, read from its source:

- With ``ip_address`` given it never starts mDNS (``zeroconf``), and the test makes sure
  of it (a Zeroconf that fails the test). It dials TCP port 44444 on that address (a
  literal in ``WifiConnection._handshake``), so the emulator binds 44444 on the first
  loopback address that has it free: 127.0.0.1, else 127.44.44.x (Linux routes all of
  127.0.0.0/8 to the loopback interface).
- Its UDP port for the drone's datagrams is the attribute ``udp_receive_port`` (43210 by
  default), set here to a free port. pyparrot binds it on 0.0.0.0; it sends only to the
  drone's address.
- It drops the last byte of the handshake reply before parsing it, as the firmware ends
  the reply with a NUL: the emulator does too (the first test checks the bytes).
- Its TCP connect and receive have no timeout, and its ``set_max_*`` wait for their
  event without a bound: the test sets a default socket timeout and runs every pyparrot
  call in a thread joined with a deadline.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import pytest

from drivers import bebop_proto as bp
from sim.bebop import BebopEmulator, BebopEmulatorSettings, EmulatorError

try:
    import pyparrot.networking.wifiConnection as pyparrot_wifi
    from pyparrot.Bebop import Bebop as PyparrotBebop
except ImportError as e:  # the dev extra installs it
    pyparrot_wifi = PyparrotBebop = None
    PYPARROT_MISSING = f"pyparrot is not installed ({e}): it is in the dev extra, pip install -e '.[dev]'"

pytestmark = pytest.mark.timeout(60)

PYPARROT_TCP_PORT = 44444  #: pyparrot 1.5.20 dials this whenever ip_address is given
LOOPBACK_HOSTS = ("127.0.0.1",) + tuple(f"127.44.44.{i}" for i in range(1, 9))
SOCKET_TIMEOUT_S = 5.0  #: bounds pyparrot's own blocking socket calls


def wait_for(cond, timeout_s: float, what: str, period_s: float = 0.02):
    """Poll ``cond`` until it returns something truthy; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(period_s)


def bounded(timeout_s: float, what: str, fn, *args):
    """``fn(*args)`` in a thread of its own; fail if it has not returned within ``timeout_s``."""
    box: dict = {}

    def run():
        try:
            box["value"] = fn(*args)
        except BaseException as e:  # noqa: BLE001 - handed to the test below
            box["error"] = e

    t = threading.Thread(target=run, name=f"pyparrot {what}", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise AssertionError(f"pyparrot's {what} did not return within {timeout_s} s")
    if "error" in box:
        raise box["error"]
    return box.get("value")


def read_reply(port: int, host: str = "127.0.0.1") -> bytes:
    """One handshake as a client would do it; every byte until the emulator closes."""
    with socket.create_connection((host, port), timeout=3.0) as c:
        c.sendall(bp.handshake_request(40000))
        data = b""
        while chunk := c.recv(4096):
            data += chunk
        return data


def test_the_emulators_handshake_reply_ends_with_one_nul_as_the_firmware():
    for status in (0, -3999):
        with BebopEmulator(BebopEmulatorSettings(discovery_port=0, handshake_status=status)) as emu:
            data = read_reply(emu.discovery_port)
        assert data.endswith(b"\x00") and data.count(b"\x00") == 1, data
        reply = json.loads(data[:-1].decode("utf-8"))  # what pyparrot parses: the reply less its last byte
        assert reply["status"] == status and isinstance(reply["c2d_port"], int)


def emulator_on_44444(**settings) -> BebopEmulator:
    """A started emulator on TCP 44444 of the first loopback address that has it free."""
    errors = []
    for host in LOOPBACK_HOSTS:
        emu = BebopEmulator(BebopEmulatorSettings(host=host, discovery_port=PYPARROT_TCP_PORT, **settings))
        try:
            emu.start()
            return emu
        except EmulatorError as e:
            emu.close()
            errors.append(str(e.__cause__ or e))
    pytest.skip(f"pyparrot 1.5.20 dials TCP port {PYPARROT_TCP_PORT} when given ip_address, and no loopback "
                f"address had it free (tried {', '.join(LOOPBACK_HOSTS)}: {'; '.join(sorted(set(errors)))}); "
                "free it on one of them to run this test")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))  # pyparrot binds its receive port on every interface
        return s.getsockname()[1]


@pytest.fixture
def pyparrot_bebop(monkeypatch):
    """pyparrot's ``Bebop`` class, with a Zeroconf and a ServiceBrowser that fail the test
    if pyparrot ever starts mDNS (multicast)."""
    if PyparrotBebop is None:
        pytest.fail(PYPARROT_MISSING)

    def refuse(*_a, **_k):
        raise AssertionError("pyparrot started mDNS (multicast) although ip_address was given")

    monkeypatch.setattr(pyparrot_wifi, "Zeroconf", refuse)
    monkeypatch.setattr(pyparrot_wifi, "ServiceBrowser", refuse)
    return PyparrotBebop


def test_pyparrot_connects_takes_off_flies_a_pcmd_and_lands(pyparrot_bebop):
    emu = emulator_on_44444(takeoff_altitude_m=0.5, battery_percent=64)
    old_timeout = socket.getdefaulttimeout()
    socket.setdefaulttimeout(SOCKET_TIMEOUT_S)  # pyparrot's sockets are made after this
    drone = conn = None
    try:
        host = emu.settings.host
        drone = pyparrot_bebop(drone_type="Bebop2", ip_address=host)
        conn = drone.drone_connection
        conn.udp_receive_port = d2c_port = free_udp_port()
        sensors = drone.sensors

        # connect: pyparrot parsed our reply (less its NUL) and sends to our UDP port
        assert bounded(10.0, "connect", drone.connect, 2) is True
        assert conn.udp_data["c2d_port"] == emu.c2d_port and conn.udp_send_port == emu.c2d_port
        snap = emu.snapshot()
        assert snap["connected"] and snap["d2c"][1] == d2c_port and snap["counters"]["handshakes"] == 1

        # the states it asks for, decoded by pyparrot from our events
        assert bounded(5.0, "ask_for_state_update", drone.ask_for_state_update) is True  # acked
        wait_for(lambda: sensors.sensors_dict.get("AllStatesChanged"), 3.0, "AllStatesChanged in pyparrot")
        assert sensors.battery == 64 and sensors.flying_state == "landed"
        assert sensors.sensors_dict["MaxTiltChanged_current"] == pytest.approx(15.0)

        # a setting: stored by the drone, its event back in pyparrot
        bounded(5.0, "set_max_tilt", drone.set_max_tilt, 20)
        wait_for(lambda: emu.snapshot()["max_tilt_deg"] == 20.0, 2.0, "MaxTilt 20 in the emulator")
        wait_for(lambda: sensors.sensors_dict.get("MaxTiltChanged_current") == 20.0, 2.0, "MaxTiltChanged 20")

        # take-off: the emulator climbs to its take-off height and hovers; pyparrot sees it
        bounded(5.0, "takeoff", drone.takeoff)
        wait_for(lambda: emu.snapshot()["flying_state"] == "hovering", 5.0, "the emulator hovering")
        assert emu.snapshot()["position_enu_m"][2] == pytest.approx(0.5, abs=0.02)
        wait_for(lambda: sensors.flying_state == "hovering", 2.0, "pyparrot's flying state hovering")
        wait_for(lambda: abs(sensors.sensors_dict.get("AltitudeChanged_altitude", 0.0) - 0.5) < 0.02, 2.0,
                 "pyparrot's altitude 0.5 m")

        # a PCMD for 0.5 s (10 a second): roll 10 %, pitch 20 %, yaw -30 %, gaz 10 %
        n0 = emu.snapshot()["counters"]["pcmd"]
        bounded(5.0, "fly_direct", drone.fly_direct, 10, 20, -30, 10, 0.5)
        snap = emu.snapshot()
        assert snap["counters"]["pcmd"] - n0 >= 3
        last = snap["last_pcmd"]
        assert (last["flag"], last["roll"], last["pitch"], last["yaw"], last["gaz"]) == (1, 10, 20, -30, 10)
        assert snap["flying_state"] == "flying"
        # tilt targets 10 % and 20 % of MaxTilt 20 deg (tau 0.1 s, followed for 0.5 s); pitch is
        # aeronautical (nose down negative), roll right down positive
        assert snap["pitch_rad"] == pytest.approx(-math.radians(4.0), abs=math.radians(0.5))
        assert snap["roll_rad"] == pytest.approx(math.radians(2.0), abs=math.radians(0.5))
        vx, vy, vz = snap["velocity_enu_m_s"]
        assert vx > 0.05 and vy < -0.02 and vz > 0.03  # facing east: forward east, right south, up
        assert snap["yaw_enu_rad"] > 0.05  # yaw - = counter-clockwise: the ENU heading grows
        wait_for(lambda: sensors.sensors_dict.get("AttitudeChanged_pitch", 0.0) < -0.05, 2.0, "pyparrot's pitch")

        # zeros (the drone has no watchdog: the client must stop it), then land
        bounded(5.0, "fly_direct (zeros)", drone.fly_direct, 0, 0, 0, 0, 0.2)
        last = emu.snapshot()["last_pcmd"]
        assert (last["roll"], last["pitch"], last["yaw"], last["gaz"]) == (0, 0, 0, 0)
        assert bounded(5.0, "land", drone.land) is True  # acked
        wait_for(lambda: emu.snapshot()["flying_state"] == "landed", 5.0, "the emulator landed")
        assert emu.snapshot()["position_enu_m"][2] == pytest.approx(0.0)
        wait_for(lambda: sensors.flying_state == "landed", 2.0, "pyparrot's flying state landed")

        c = emu.snapshot()["counters"]
        assert c["bad_datagrams"] == c["bad_commands"] == c["unknown_commands"] == 0, c
        assert c["pongs"] >= 1 and c["events_dropped"] == 0 and c["acks_received"] >= c["events_sent"], c

        bounded(5.0, "disconnect", drone.disconnect)
        conn.listener_thread.join(SOCKET_TIMEOUT_S + 1.0)
        assert not conn.listener_thread.is_alive()
        assert conn.udp_receive_sock.fileno() == -1 and conn.udp_send_sock.fileno() == -1
    finally:
        if conn is not None and getattr(conn, "listener_thread", None) is not None and conn.listener_thread.is_alive():
            conn.is_listening = False  # a failed test: stop pyparrot's listener (it ends on its next receive)
            for name in ("udp_receive_sock", "udp_send_sock"):
                sock = getattr(conn, name, None)
                if sock is not None:
                    sock.close()
        emu.close()
        socket.setdefaulttimeout(old_timeout)
