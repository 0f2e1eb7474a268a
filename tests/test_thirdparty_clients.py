"""Third-party clients against our emulators, over real sockets on loopback.

The Bebop emulator (:mod:`sim.emulators.bebop`) is flown by pyparrot 1.5.20 (``pyparrot.Bebop``,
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

The PX4 emulator (:mod:`sim.emulators.px4`), beyond MAVSDK and pymavlink (tests/test_px4_emulator.py),
is flown by dronekit2 3.0.0 (the maintained fork of DroneKit-Python; ``import dronekit``),
unmodified, in the PX4 section at the end: its parameter protocol is also checked with
pymavlink alone. What dronekit needs, read from its source:

- ``connect()`` returns only once a PARAM_VALUE has come (``Vehicle.initialize`` resends
  PARAM_REQUEST_LIST every 2 s until one does, with no bound), so the emulator serves
  parameters; ``wait_ready=True`` would also wait for GPS_RAW_INT, which the emulator has
  not: the test waits for parameters, armed, mode and attitude, and runs ``connect`` in a
  thread joined with a deadline.
- ``udpin:HOST:PORT`` is dronekit's own UDP socket, which answers every address it heard
  from: the emulator's. It sets ``target_system`` on what it sends, not
  ``target_component``, and sets parameters as MAV_PARAM_TYPE_REAL32 only (PX4 ignores
  that for an INT32 parameter); an INT32 reads as the float of its bytes (PX4's
  byte-wise encoding), which it does not decode.
- Its armed and mode attributes follow the vehicle's heartbeats (1 Hz here).
"""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import threading
import time

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: the PX4 emulator speaks MAVLink 2

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from fleetlib import wait_for  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from drivers import bebop_proto as bp  # noqa: E402
from sim.emulators.bebop import BebopEmulator, BebopEmulatorSettings, EmulatorError  # noqa: E402
from sim.emulators.px4 import EmulatorSettings, PX4Emulator  # noqa: E402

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


def bounded(timeout_s: float, what: str, fn, *args, client: str = "pyparrot"):
    """``fn(*args)`` in a thread of its own; fail if it has not returned within ``timeout_s``."""
    box: dict = {}

    def run():
        try:
            box["value"] = fn(*args)
        except BaseException as e:  # noqa: BLE001 - handed to the test below
            box["error"] = e

    t = threading.Thread(target=run, name=f"{client} {what}", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise AssertionError(f"{client}'s {what} did not return within {timeout_s} s")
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


# =========================================================================== PX4: dronekit2, pymavlink
# The PX4 emulator in this process on 127.0.0.1; the client binds a free UDP port there
# and the emulator sends to it, as PX4 SITL sends to 14540.


try:
    import dronekit
except ImportError as e:  # the dev extra installs it (dronekit2)
    dronekit = None
    DRONEKIT_MISSING = f"dronekit2 is not installed ({e}): it is in the dev extra, pip install -e '.[dev]'"

COMPANION_SYSID = 191
MASK_VEL_YAW_RATE = 1479  #: SET_POSITION_TARGET_LOCAL_NED: velocity and yaw rate, the rest ignored
SETPOINT_PERIOD_S = 0.05  #: 20 Hz, as MAVSDK streams offboard setpoints
#: what a PARAM_REQUEST_LIST must bring for PX4_PARAM_SETTINGS, by param_index:
#: (name, MAV_PARAM_TYPE, value); the INT32 ones decoded from their bytes
PX4_PARAM_SETTINGS = dict(sysid=7, offboard_loss_timeout_s=0.8, max_speed_m_s=3.0, takeoff_altitude_m=1.5,
                          max_yaw_rate_rad_s=math.radians(90.0))
EXPECTED_PARAMS = [("COM_OF_LOSS_T", 9, 0.8), ("MAV_SYS_ID", 6, 7), ("MC_YAWRATE_MAX", 9, 90.0),
                   ("MIS_TAKEOFF_ALT", 9, 1.5), ("MPC_LAND_SPEED", 9, 0.7), ("MPC_TKO_SPEED", 9, 1.5),
                   ("MPC_XY_VEL_MAX", 9, 3.0), ("MPC_Z_VEL_MAX_DN", 9, 5.0), ("MPC_Z_VEL_MAX_UP", 9, 5.0),
                   ("SYS_AUTOSTART", 6, 4001)]


def free_loopback_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def int32_of(param_value: float) -> int:
    """An INT32 parameter's value from PARAM_VALUE's float (PX4's byte-wise encoding)."""
    return struct.unpack("<i", struct.pack("<f", param_value))[0]


def float_of(value: int) -> float:
    """The float whose bytes are this INT32 (how a PARAM_SET carries it to PX4)."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


class ParamClient:
    """pymavlink on ``udpin:127.0.0.1:port``; collects PARAM_VALUE, STATUSTEXT and
    HEARTBEAT from the vehicle on the caller's thread (every wait bounded)."""

    def __init__(self, port: int, vehicle_sysid: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=COMPANION_SYSID)
        self.sysid = vehicle_sysid
        self.got: list = []

    def pump(self, until, timeout_s: float, what: str):
        """Receive until ``until(self.got)`` is truthy; fail after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not (done := until(self.got)):
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; got {self.got[-5:]}")
            m = self.conn.recv_match(type=["PARAM_VALUE", "STATUSTEXT", "HEARTBEAT"], blocking=True, timeout=0.05)
            if m is not None:
                self.got.append(m)
        return done

    def values(self) -> list:
        return [m for m in self.got if m.get_type() == "PARAM_VALUE"]

    def read(self, name: str = "", index: int = -1) -> None:
        self.conn.mav.param_request_read_send(self.sysid, 1, name.encode(), index)

    def set(self, name: str, value: float, param_type: int, target: int | None = None) -> None:
        self.conn.mav.param_set_send(self.sysid if target is None else target, 1, name.encode(), value, param_type)

    def answer_to(self, name: str, timeout_s: float = 2.0):
        """Read ``name`` and return the PARAM_VALUE of that read, and what came before it:
        the emulator handles one link in order, so whatever it answered to earlier
        requests has arrived by then (no sleeping to prove a silence)."""
        n = len(self.got)
        self.read(name)
        self.pump(lambda got: any(m.get_type() == "PARAM_VALUE" and m.param_id == name for m in got[n:]), timeout_s,
                  f"the PARAM_VALUE of {name}")
        return [m for m in self.got[n:] if m.get_type() != "HEARTBEAT"]

    def close(self) -> None:
        self.conn.close()


def test_the_px4_emulators_parameter_protocol_with_pymavlink():
    port = free_loopback_udp_port()
    c = ParamClient(port, vehicle_sysid=7)
    emu = PX4Emulator(EmulatorSettings(port=port, **PX4_PARAM_SETTINGS))
    try:
        emu.start()
        c.pump(lambda got: any(m.get_type() == "HEARTBEAT" for m in got), 3.0, "the first heartbeat")

        # the list: every parameter once, in index order, with the count, PX4's types and
        # values true of these settings
        c.conn.mav.param_request_list_send(7, 0)
        c.pump(lambda got: len({m.param_index for m in got if m.get_type() == "PARAM_VALUE"}) >= 10, 3.0,
               "10 PARAM_VALUEs")
        listed = sorted(c.values(), key=lambda m: m.param_index)
        assert [m.param_index for m in listed] == list(range(10)) and {m.param_count for m in listed} == {10}
        assert [(m.param_id, m.param_type) for m in listed] == [(n, t) for n, t, _ in EXPECTED_PARAMS]
        assert [m.param_id for m in listed] == sorted(m.param_id for m in listed)  # PX4's order
        for m, (name, kind, value) in zip(listed, EXPECTED_PARAMS):
            got = int32_of(m.param_value) if kind == mav.MAV_PARAM_TYPE_INT32 else m.param_value
            assert got == pytest.approx(value, rel=1e-6), (name, got, value)
        assert all(m.get_srcSystem() == 7 and m.get_srcComponent() == 1 for m in listed)

        # read by name and by index
        c.got.clear()
        (m,) = c.answer_to("MPC_XY_VEL_MAX")
        assert (m.param_index, m.param_count, m.param_value) == (6, 10, 3.0)
        c.read(index=1)
        c.pump(lambda got: any(m.get_type() == "PARAM_VALUE" and m.param_index == 1 for m in got), 2.0, "index 1")
        assert [(m.param_id, int32_of(m.param_value)) for m in c.values()[-1:]] == [("MAV_SYS_ID", 7)]

        # a set: stored, answered with the new value, and flown by at once
        c.got.clear()
        c.set("COM_OF_LOSS_T", 2.0, mav.MAV_PARAM_TYPE_REAL32)
        c.pump(lambda got: any(m.get_type() == "PARAM_VALUE" for m in got), 2.0, "the answer to PARAM_SET")
        assert [(m.param_id, m.param_index, m.param_value) for m in c.values()] == [("COM_OF_LOSS_T", 0, 2.0)]
        assert emu.settings.offboard_loss_timeout_s == 2.0 and emu.snapshot()["parameters"]["COM_OF_LOSS_T"] == 2.0

        # an INT32 set byte-wise: stored and reported; MAV_SYS_ID waits for a reboot in PX4, so
        # the vehicle keeps its system id
        c.got.clear()
        c.set("MAV_SYS_ID", float_of(9), mav.MAV_PARAM_TYPE_INT32)
        c.pump(lambda got: any(m.get_type() == "PARAM_VALUE" for m in got), 2.0, "the answer to PARAM_SET")
        assert [(m.param_id, int32_of(m.param_value)) for m in c.values()] == [("MAV_SYS_ID", 9)]
        assert emu.settings.sysid == 7
        c.got.clear()
        c.pump(lambda got: any(m.get_type() == "HEARTBEAT" for m in got), 3.0, "a heartbeat")
        assert c.got[-1].get_srcSystem() == 7

        # no answer, as PX4: an unknown name (set or read), a set of the wrong type, another
        # vehicle's request; an unknown index gets PX4's STATUSTEXT
        refused0 = emu.snapshot()["counters"]["param_refused"]
        c.got.clear()
        c.set("NOT_A_PARAM", 1.0, mav.MAV_PARAM_TYPE_REAL32)
        c.read("NOT_A_PARAM")
        c.set("COM_OF_LOSS_T", float_of(3), mav.MAV_PARAM_TYPE_INT32)  # PX4: "param types mismatch"
        c.set("COM_OF_LOSS_T", 4.0, mav.MAV_PARAM_TYPE_REAL32, target=8)
        c.read(index=99)
        before = c.answer_to("COM_OF_LOSS_T")
        assert [m.get_type() for m in before] == ["STATUSTEXT", "PARAM_VALUE"], before
        assert before[0].text == "[pm] unknown param ID: 99"
        assert before[1].param_value == 2.0 and emu.settings.offboard_loss_timeout_s == 2.0
        counters = emu.snapshot()["counters"]
        assert counters["param_refused"] - refused0 == 4 and counters["wrong_target"] == 1

        # a value the emulator cannot fly by is not stored (PX4 would store it): the answer
        # is the unchanged value
        c.got.clear()
        c.set("COM_OF_LOSS_T", -1.0, mav.MAV_PARAM_TYPE_REAL32)
        c.set("MPC_XY_VEL_MAX", math.nan, mav.MAV_PARAM_TYPE_REAL32)
        c.pump(lambda got: len([m for m in got if m.get_type() == "PARAM_VALUE"]) >= 2, 2.0, "two answers")
        assert [(m.param_id, m.param_value) for m in c.values()] == [("COM_OF_LOSS_T", 2.0), ("MPC_XY_VEL_MAX", 3.0)]
        assert emu.settings.offboard_loss_timeout_s == 2.0 and emu.settings.max_speed_m_s == 3.0
    finally:
        emu.close()
        c.close()


def test_the_px4_emulator_flies_by_speed_limits_set_as_parameters():
    """MPC_XY_VEL_MAX and MPC_Z_VEL_MAX_UP set over pymavlink cap an offboard velocity."""
    port = free_loopback_udp_port()
    c = ParamClient(port, vehicle_sysid=1)
    emu = PX4Emulator(EmulatorSettings(port=port))
    stop = threading.Event()

    def stream():  # 3 m/s north, 3 m/s up (NED z -3)
        while not stop.wait(SETPOINT_PERIOD_S):
            c.conn.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, MASK_VEL_YAW_RATE,
                                                          0, 0, 0, 3.0, 0.0, -3.0, 0, 0, 0, 0, 0)

    streamer = threading.Thread(target=stream, name="pymavlink setpoints", daemon=True)
    try:
        emu.start()
        c.pump(lambda got: any(m.get_type() == "HEARTBEAT" for m in got), 3.0, "the first heartbeat")
        c.set("MPC_XY_VEL_MAX", 1.0, mav.MAV_PARAM_TYPE_REAL32)
        c.set("MPC_Z_VEL_MAX_UP", 0.5, mav.MAV_PARAM_TYPE_REAL32)
        c.pump(lambda got: {m.param_id for m in got if m.get_type() == "PARAM_VALUE"} >= {"MPC_XY_VEL_MAX",
                                                                                      "MPC_Z_VEL_MAX_UP"},
               2.0, "both answers")
        streamer.start()
        wait_for(lambda: len(emu.setpoint_log) > 1 and emu.setpoint_log[-1][0] - emu.setpoint_log[0][0] > 1.2, 5.0,
                 "1.2 s of setpoints")
        c.conn.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        c.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0,
                                     0, 0, 0, 0)
        wait_for(lambda: emu.snapshot()["mode"] == "Offboard" and emu.snapshot()["armed"], 2.0, "armed in Offboard")
        wait_for(lambda: emu.snapshot()["position_enu_m"][2] > 0.3, 3.0, "the climb")
        time.sleep(0.6)  # past the first-order lag (tau 0.15 s)
        snap = emu.snapshot()
        v = np.array(snap["velocity_enu_m_s"])
        assert v[2] == pytest.approx(0.5, abs=0.03) and v[1] == pytest.approx(1.0, abs=0.03), v  # not 3 and 3
        assert abs(v[0]) < 0.01 and snap["last_setpoint"]["velocity_ned_m_s"] == [3.0, 0.0, -3.0]
    finally:
        stop.set()
        if streamer.is_alive():
            streamer.join(1.0)
        emu.close()
        c.close()


@pytest.fixture
def dronekit_vehicle_class():
    """dronekit's ``Vehicle``, recording each one made, so that a test that fails inside
    ``connect()`` can still close its link (its sockets and threads; a ``connect`` stuck
    waiting for parameters keeps its own daemon thread until the interpreter exits)."""
    if dronekit is None:
        pytest.fail(DRONEKIT_MISSING)
    made: list = []

    class RecordedVehicle(dronekit.Vehicle):
        def __init__(self, handler):
            super().__init__(handler)
            made.append(self)

    yield RecordedVehicle
    for v in made:  # closes each link once (a second close only waits for nothing)
        if v._handler._alive:
            bounded(5.0, "close", v.close, client="dronekit")


def test_dronekit_reads_and_sets_a_parameter_arms_and_flies_the_px4_emulator_offboard(dronekit_vehicle_class):
    port = free_loopback_udp_port()
    emu = PX4Emulator(EmulatorSettings(port=port, start_enu_m=(10.0, -5.0, 0.0), land_disarm_delay_s=0.3))
    stop = threading.Event()
    velocity_ned_m_s = [0.0, 0.0, 0.0]  # what the companion thread streams
    streamer = None
    try:
        emu.start()
        vehicle = bounded(15.0, "connect", lambda: dronekit.connect(
            f"udpin:127.0.0.1:{port}", wait_ready=["parameters", "armed", "mode", "attitude"],
            heartbeat_timeout=5, vehicle_class=dronekit_vehicle_class), client="dronekit")
        assert vehicle.mode.name == "LOITER" and vehicle.armed is False  # PX4 powers on in Hold
        assert emu.snapshot()["counters"]["param_requests"] >= 1

        # parameters, as dronekit has them from our PARAM_VALUEs
        params = vehicle.parameters
        assert len(params) == 10 and params["COM_OF_LOSS_T"] == 1.0 and params["MPC_XY_VEL_MAX"] == 5.0
        assert int32_of(params["SYS_AUTOSTART"]) == 4001  # PX4's byte-wise INT32, as dronekit gets it

        # set COM_OF_LOSS_T: dronekit waits for the new value to come back
        params["COM_OF_LOSS_T"] = 0.5
        assert params["COM_OF_LOSS_T"] == 0.5
        assert emu.settings.offboard_loss_timeout_s == 0.5 and emu.snapshot()["parameters"]["COM_OF_LOSS_T"] == 0.5

        # a companion streams velocity setpoints before OFFBOARD, as PX4 needs
        def stream():
            while not stop.wait(SETPOINT_PERIOD_S):
                msg = vehicle.message_factory.set_position_target_local_ned_encode(
                    0, 0, 0, mav.MAV_FRAME_LOCAL_NED, MASK_VEL_YAW_RATE, 0, 0, 0, *velocity_ned_m_s, 0, 0, 0, 0, 0)
                vehicle.send_mavlink(msg)

        streamer = threading.Thread(target=stream, name="dronekit setpoints", daemon=True)
        streamer.start()
        wait_for(lambda: len(emu.setpoint_log) > 1 and emu.setpoint_log[-1][0] - emu.setpoint_log[0][0] > 1.2, 5.0,
                 "1.2 s of dronekit's setpoints in the emulator")

        vehicle.armed = True
        wait_for(lambda: emu.snapshot()["armed"], 3.0, "the emulator armed")
        vehicle.mode = dronekit.VehicleMode("OFFBOARD")
        wait_for(lambda: emu.snapshot()["mode"] == "Offboard", 3.0, "the emulator in Offboard")
        wait_for(lambda: vehicle.armed and vehicle.mode.name == "OFFBOARD", 3.0, "dronekit's view: armed, OFFBOARD")
        assert emu.snapshot()["last_setpoint"]["source_system"] == 255  # dronekit's system id

        velocity_ned_m_s[:] = [0.0, 0.0, -1.0]  # climb 1 m/s (NED down is negative)
        wait_for(lambda: emu.snapshot()["position_enu_m"][2] > 1.0, 4.0, "the climb to 1 m")
        velocity_ned_m_s[:] = [1.0, -0.5, 0.0]  # north 1 m/s, west 0.5 m/s
        time.sleep(0.6)  # past the first-order lag (tau 0.15 s)
        p0, t0 = np.array(emu.snapshot()["position_enu_m"]), time.monotonic()
        time.sleep(1.0)
        snap, t1 = emu.snapshot(), time.monotonic()
        # the emulator's world is ENU: (east, north, up) = (NED y, NED x, -NED z)
        assert np.allclose(snap["velocity_enu_m_s"], [-0.5, 1.0, 0.0], atol=0.03), snap["velocity_enu_m_s"]
        rate = (np.array(snap["position_enu_m"]) - p0) / (t1 - t0)
        assert np.allclose(rate, [-0.5, 1.0, 0.0], atol=0.15), rate
        assert snap["last_setpoint"]["velocity_ned_m_s"] == [1.0, -0.5, 0.0] and snap["armed"] and snap["in_air"]
        local = vehicle.location.local_frame  # dronekit's LOCAL_POSITION_NED: from the power-on point
        wait_for(lambda: abs(vehicle.location.local_frame.north - (emu.snapshot()["position_enu_m"][1] + 5.0)) < 0.2,
                 1.0, "dronekit's north to follow the emulator's")
        assert local.down < -1.0

        # stop streaming: the offboard loss after the COM_OF_LOSS_T just set (0.5 s, not 1 s)
        stop.set()
        streamer.join(1.0)
        assert not streamer.is_alive()
        last_wall_s = emu.setpoint_log[-1][0]
        wait_for(lambda: emu.snapshot()["mode"] == "Hold", 2.0, "Hold after the offboard loss", poll_s=0.005)
        lag_s = time.time() - last_wall_s
        assert 0.45 < lag_s < 0.9, lag_s
        snap = emu.snapshot()
        assert snap["failsafes"] == 1 and snap["armed"] and snap["in_air"]
        wait_for(lambda: vehicle.mode.name == "LOITER", 3.0, "dronekit's view: LOITER (Hold)")

        # land: down, disarmed by the landing, and dronekit sees it
        vehicle.mode = dronekit.VehicleMode("LAND")
        wait_for(lambda: emu.snapshot()["mode"] == "Land", 3.0, "the emulator in Land")
        wait_for(lambda: not emu.snapshot()["armed"], 8.0, "the emulator landed and disarmed")
        assert emu.snapshot()["position_enu_m"][2] == 0.0
        wait_for(lambda: vehicle.armed is False, 3.0, "dronekit's view: disarmed")
        c = emu.snapshot()["counters"]
        assert c["bad_frames"] == c["wrong_target"] == c["setpoints_ignored"] == c["denied"] == 0, c

        bounded(5.0, "close", vehicle.close, client="dronekit")
        assert not vehicle._handler._alive and vehicle._handler.mavlink_thread_in is None  # its threads joined
    finally:
        stop.set()
        if streamer is not None and streamer.is_alive():
            streamer.join(1.0)
        emu.close()
