"""The PX4-like emulator (:mod:`sim.emulators.px4`) over real UDP sockets on 127.0.0.1.

Companions: a raw pymavlink one (``udpin``, system 191), MAVSDK's own client (the
third-party proof that the emulator looks like PX4), and the `agentd emulate px4`
command as a subprocess. Every wait polls against a deadline; every emulator,
connection and process is closed in a finally block.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from sim.emulators.px4 import EmulatorSettings, InvalidEmulatorSettings, PX4Emulator  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COMPANION_SYSID = 191
MASK_VEL_YAW_RATE, MASK_VEL_YAW, MASK_POSITION_ONLY = 1479, 2503, 3576

pytestmark = pytest.mark.timeout(60)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


class Companion:
    """A raw pymavlink offboard companion: ``udpin`` on ``port``; a receive thread keeps
    the newest message of each type, every COMMAND_ACK and STATUSTEXT; an optional
    setpoint stream at 20 Hz."""

    def __init__(self, port: int, vehicle_sysid: int = 1):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=COMPANION_SYSID)
        self.sysid = vehicle_sysid
        self.lock = threading.Lock()
        self.latest: dict[str, tuple[float, object]] = {}
        self.acks: list = []
        self.texts: list[str] = []
        self.heartbeats = 0
        self.stop = threading.Event()
        self._stream: tuple | None = None
        self._threads = [threading.Thread(target=self._rx, daemon=True), threading.Thread(target=self._tx, daemon=True)]
        for t in self._threads:
            t.start()

    def _rx(self) -> None:
        while not self.stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_srcSystem() != self.sysid:
                continue
            with self.lock:
                t = m.get_type()
                self.latest[t] = (time.monotonic(), m)
                if t == "COMMAND_ACK":
                    self.acks.append(m)
                elif t == "STATUSTEXT":
                    self.texts.append(m.text)
                elif t == "HEARTBEAT":
                    self.heartbeats += 1

    def _tx(self) -> None:
        while not self.stop.wait(0.05):
            with self.lock:
                stream = self._stream
            if stream is not None:
                self.setpoint(*stream)

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self.conn.close()

    def get(self, msg_type: str):
        with self.lock:
            got = self.latest.get(msg_type)
        return got[1] if got else None

    def mode(self) -> tuple[int, int] | None:
        hb = self.get("HEARTBEAT")
        return None if hb is None else ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF)

    def armed(self) -> bool | None:
        hb = self.get("HEARTBEAT")
        return None if hb is None else bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    def command(self, command: int, *params: float, target: int | None = None, timeout_s: float = 2.0):
        """COMMAND_LONG; returns its COMMAND_ACK, or None after ``timeout_s``."""
        with self.lock:
            n = len(self.acks)
        p = list(params) + [math.nan] * (7 - len(params))
        with self.lock:
            self.conn.mav.command_long_send(self.sysid if target is None else target, 1, command, 0, *p)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                new = [a for a in self.acks[n:] if a.command == command]
            if new:
                return new[0]
            time.sleep(0.01)
        return None

    def setpoint(self, vx: float, vy: float, vz: float, mask: int = MASK_VEL_YAW_RATE, frame: int = 1,
                 target: int | None = None, yaw: float = 0.0) -> None:
        with self.lock:
            self.conn.mav.set_position_target_local_ned_send(0, self.sysid if target is None else target, 1, frame, mask,
                                                             0, 0, 0, vx, vy, vz, 0, 0, 0, yaw, 0.0)

    def stream(self, velocity_ned_m_s: tuple[float, float, float] | None, frame: int = 1) -> None:
        """Stream this velocity at 20 Hz (None: stop streaming)."""
        with self.lock:
            self._stream = None if velocity_ned_m_s is None else (*velocity_ned_m_s, MASK_VEL_YAW_RATE, frame)


def set_offboard(c: Companion):
    return c.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)


def test_settings_are_validated():
    with pytest.raises(InvalidEmulatorSettings, match="sysid"):
        EmulatorSettings(sysid=0)
    with pytest.raises(InvalidEmulatorSettings, match="start_enu_m"):
        EmulatorSettings(start_enu_m=(1.0, 2.0))
    with pytest.raises(InvalidEmulatorSettings, match="position_rate_hz"):
        EmulatorSettings(position_rate_hz=0.0)


def test_raw_companion_arms_flies_offboard_loses_the_stream_and_lands():
    port = free_udp_port()
    c = Companion(port)
    emu = PX4Emulator(EmulatorSettings(port=port, start_enu_m=(10.0, -5.0, 0.0), land_disarm_delay_s=0.3))
    try:
        emu.start()
        t0 = time.monotonic()
        hb = wait_for(lambda: c.get("HEARTBEAT"), 2.0, "the first heartbeat")
        assert time.monotonic() - t0 < 2.0
        assert (hb.autopilot, hb.type, hb.get_srcSystem(), hb.get_srcComponent()) == (12, 2, 1, 1)
        assert c.mode() == (4, 3) and hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not c.armed()

        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        ack = set_offboard(c)  # no setpoints yet: PX4 says not available
        assert ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        wait_for(lambda: any("Offboard" in t for t in c.texts), 1.0, "the STATUSTEXT with the reason")

        c.stream((0.0, 0.0, 0.0))
        time.sleep(1.2)
        assert set_offboard(c).result == mav.MAV_RESULT_ACCEPTED
        wait_for(lambda: c.mode() == (6, 0) and c.armed(), 2.0, "a heartbeat showing OFFBOARD, armed")
        assert emu.snapshot()["landed_state"] == mav.MAV_LANDED_STATE_ON_GROUND

        c.stream((0.0, 0.0, -1.0))  # offboard take-off: climb at 1 m/s
        wait_for(lambda: (p := c.get("LOCAL_POSITION_NED")) and p.z < -1.0, 3.0, "the climb to 1 m")
        c.stream((0.0, 0.0, 0.0))
        wait_for(lambda: (e := c.get("EXTENDED_SYS_STATE")) and e.landed_state == mav.MAV_LANDED_STATE_IN_AIR,
                 1.0, "landed_state IN_AIR")

        c.stream((1.0, 0.0, 0.0))  # north 1 m/s
        time.sleep(0.6)  # past the first-order lag (tau 0.15 s)
        a, ta = c.get("LOCAL_POSITION_NED"), time.monotonic()
        time.sleep(1.5)
        b, tb = c.get("LOCAL_POSITION_NED"), time.monotonic()
        rate = (b.x - a.x) / (tb - ta)
        assert 0.85 < rate < 1.15, rate
        assert abs(b.vx - 1.0) < 0.05 and abs(b.y) < 0.02 and abs(b.vy) < 0.02
        snap = emu.snapshot()
        assert abs(snap["position_enu_m"][1] - (-5.0 + b.x)) < 0.1  # ENU north = origin + NED x
        assert abs(snap["yaw_enu_rad"]) < 1e-6  # powered on facing east

        # body frame: forward = the heading, east here; ENU east grows, NED y with it
        y0_ned, x0_enu = c.get("LOCAL_POSITION_NED").y, emu.snapshot()["position_enu_m"][0]
        c.stream((1.0, 0.0, 0.0), frame=mav.MAV_FRAME_BODY_NED)
        time.sleep(1.2)
        p, snap = c.get("LOCAL_POSITION_NED"), emu.snapshot()
        assert 0.7 < snap["position_enu_m"][0] - x0_enu < 1.3 and abs(p.y - y0_ned - (snap["position_enu_m"][0] - x0_enu)) < 0.1
        assert abs(snap["position_enu_m"][0] - (10.0 + p.y)) < 0.1  # ENU east = origin + NED y
        assert snap["last_setpoint"]["frame"] == mav.MAV_FRAME_BODY_NED
        assert np.allclose(snap["last_setpoint"]["velocity_ned_m_s"], [0.0, 1.0, 0.0], atol=1e-6)

        c.stream(None)  # stop streaming: the offboard-loss failsafe after COM_OF_LOSS_T
        t_stop = time.monotonic()
        wait_for(lambda: c.mode() == (4, 3), 3.0, "the heartbeat to show Hold after the offboard loss")
        assert 0.9 < time.monotonic() - t_stop < 2.6
        snap = emu.snapshot()
        assert snap["failsafes"] == 1 and snap["armed"] and snap["in_air"] and snap["max_setpoint_gap_s"] >= 1.0
        assert any("offboard" in t.lower() for t in c.texts)
        time.sleep(0.6)
        p1 = np.array(emu.snapshot()["position_enu_m"])
        time.sleep(0.3)
        p2, v2 = np.array(emu.snapshot()["position_enu_m"]), np.array(emu.snapshot()["velocity_enu_m_s"])
        assert np.linalg.norm(p2 - p1) < 0.03 and np.linalg.norm(v2) < 0.05, (p1, p2, v2)
        assert c.mode() == (4, 3)  # it does not go back to OFFBOARD by itself

        log = emu.setpoint_log
        assert len(log) == snap["counters"]["setpoints"] > 60
        assert all(len(e) == 5 for e in log) and np.allclose(log[-1][1:4], (0.0, 1.0, 0.0))

        assert c.command(mav.MAV_CMD_NAV_LAND).result == mav.MAV_RESULT_ACCEPTED
        wait_for(lambda: c.get("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_LANDING, 1.0, "LANDING")
        wait_for(lambda: c.get("EXTENDED_SYS_STATE").landed_state == mav.MAV_LANDED_STATE_ON_GROUND, 4.0, "ON_GROUND")
        wait_for(lambda: c.armed() is False, 3.0, "the disarm after the landing")
        snap = emu.snapshot()
        assert not snap["armed"] and not snap["in_air"] and snap["position_enu_m"][2] == 0.0
        assert abs(c.get("LOCAL_POSITION_NED").z) < 1e-6
    finally:
        emu.close()
        c.close()


def test_takeoff_command_holds_at_altitude_and_disarm_needs_the_ground_or_force():
    port = free_udp_port()
    c = Companion(port)
    emu = PX4Emulator(EmulatorSettings(port=port, start_enu_m=(0.0, 0.0, 3.0)))  # ground at world z = 3 m
    try:
        emu.start()
        wait_for(lambda: c.get("HEARTBEAT"), 2.0, "the first heartbeat")
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, 1.2).result == mav.MAV_RESULT_ACCEPTED
        wait_for(lambda: (e := c.get("EXTENDED_SYS_STATE")) and e.landed_state == mav.MAV_LANDED_STATE_TAKEOFF,
                 1.0, "landed_state TAKEOFF")
        wait_for(lambda: emu.snapshot()["mode"] == "Hold", 3.0, "Hold once at the take-off altitude")
        time.sleep(0.5)
        p = c.get("LOCAL_POSITION_NED")
        assert abs(p.z + 1.2) < 0.1 and abs(emu.snapshot()["position_enu_m"][2] - 4.2) < 0.1
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mav.MAV_RESULT_DENIED
        wait_for(lambda: any("not landed" in t for t in c.texts), 1.0, "the reason of the refused disarm")
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == mav.MAV_RESULT_ACCEPTED  # forced
        snap = emu.snapshot()
        assert not snap["armed"] and not snap["in_air"] and snap["position_enu_m"][2] == 3.0  # dropped
    finally:
        emu.close()
        c.close()


def garbage(rng: np.random.Generator, n: int) -> list[bytes]:
    """Random datagrams: noise, noise behind a MAVLink magic byte, valid frames with a
    flipped byte or cut short, and frames of a message id no dialect has."""
    enc = mav.MAVLink(None, COMPANION_SYSID, 1)
    valid = bytes(enc.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc))
    out = []
    for k in range(n):
        kind = k % 5
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(1, 300))))
        elif kind == 1:
            out.append(bytes([0xFD if k % 2 else 0xFE]) + rng.bytes(int(rng.integers(0, 280))))
        elif kind == 2:
            b = bytearray(valid)
            i = int(rng.integers(10, len(b)))
            b[i] ^= 1 + int(rng.integers(0, 255))
            out.append(bytes(b))
        elif kind == 3:
            out.append(valid[: int(rng.integers(1, len(valid) - 1))])
        else:  # MAVLink 2 header with an unknown message id 0xABCDE, a payload and any checksum
            payload = rng.bytes(8)
            out.append(bytes([0xFD, len(payload), 0, 0, k % 256, 42, 1, 0xDE, 0xBC, 0x0A]) + payload + b"\x00\x00")
    return out


def test_refusals_foreign_targets_bad_setpoints_and_a_garbage_flood():
    port = free_udp_port()
    c = Companion(port)
    emu = PX4Emulator(EmulatorSettings(port=port, deny_arm=True, deny_offboard=True))
    try:
        emu.start()
        wait_for(lambda: c.get("HEARTBEAT"), 2.0, "the first heartbeat")
        ack = c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == mav.MAV_RESULT_DENIED and ack.target_system == COMPANION_SYSID
        wait_for(lambda: any("Arming denied" in t for t in c.texts), 1.0, "the STATUSTEXT of the refusal")
        assert set_offboard(c).result == mav.MAV_RESULT_DENIED
        assert c.command(mav.MAV_CMD_NAV_TAKEOFF).result == mav.MAV_RESULT_DENIED  # disarmed
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, 3, 0).result == mav.MAV_RESULT_TEMPORARILY_REJECTED  # POSCTL
        assert c.command(mav.MAV_CMD_DO_SET_SERVO, 1, 1500).result == mav.MAV_RESULT_UNSUPPORTED  # not emulated
        snap = emu.snapshot()
        assert not snap["armed"] and snap["counters"]["denied"] == 4 and snap["counters"]["unsupported"] == 1

        c.setpoint(1.0, 0.0, 0.0, mask=MASK_POSITION_ONLY)  # a position setpoint: not velocity control
        c.setpoint(1.0, 0.0, 0.0, frame=mav.MAV_FRAME_GLOBAL)  # a frame PX4 does not take here
        c.setpoint(1.0, 0.0, 0.0, mask=MASK_VEL_YAW)  # fine
        c.setpoint(1.0, 0.0, 0.0, target=2)  # another vehicle's
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=2, timeout_s=0.5) is None  # not ours: no ack
        wait_for(lambda: emu.snapshot()["counters"]["wrong_target"] == 2, 1.0, "two messages counted as wrong target")
        counters = emu.snapshot()["counters"]
        assert (counters["setpoints"], counters["setpoints_ignored"]) == (1, 2)
        assert emu.snapshot()["last_setpoint"]["type_mask"] == MASK_VEL_YAW

        commands, datagrams = counters["commands"], counters["datagrams"]
        rng = np.random.default_rng(20240611)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for k, d in enumerate(garbage(rng, 5000)):
                s.sendto(d, ("127.0.0.1", emu.local_port))
                if k % 200 == 199:
                    time.sleep(0.002)  # a flood, but one the kernel queues rather than drops
        hb_before = c.heartbeats
        wait_for(lambda: c.heartbeats > hb_before, 2.5, "a heartbeat after the flood")
        assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=1.0).result == mav.MAV_RESULT_DENIED
        counters = emu.snapshot()["counters"]
        received = counters["datagrams"] - datagrams - 1
        assert received > 2500, counters  # most of the flood reached it and was looked at
        assert counters["commands"] == commands + 1  # nothing in the flood was taken for a command
        assert counters["bad_frames"] > 0.6 * received and counters["unknown_messages"] > 0.1 * received, counters
        assert not emu.snapshot()["armed"]
    finally:
        emu.close()
        c.close()
    assert not any(t.is_alive() for t in emu._threads)  # close() stopped both threads


def test_mavsdk_client_flies_the_emulator():
    try:
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
        from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry
    except ImportError as e:  # a project dependency: say why, never skip silently
        pytest.skip(f"mavsdk (a dependency in pyproject.toml) cannot be imported here: {e}")
    port = free_udp_port()
    emu = PX4Emulator(EmulatorSettings(port=port, land_disarm_delay_s=0.3))
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        emu.start()
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(5.0)
        assert system is not None, "MAVSDK did not take the emulator for an autopilot within 5 s"
        action, offboard, telemetry = Action(system), Offboard(system), Telemetry(system)
        action.arm()
        wait_for(lambda: telemetry.armed(), 2.0, "MAVSDK to see the vehicle armed")
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 90.0))  # MAVSDK streams it at 20 Hz from now
        time.sleep(1.2)
        offboard.start()
        wait_for(lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 2.0, "MAVSDK to see OFFBOARD")
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 90.0))  # climb
        wait_for(lambda: emu.snapshot()["position_enu_m"][2] > 1.0, 3.0, "the climb")
        x0 = emu.snapshot()["position_enu_m"][0]
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 90.0))  # east 1 m/s, facing east
        time.sleep(2.0)
        snap = emu.snapshot()
        assert 1.5 < snap["position_enu_m"][0] - x0 < 2.2, snap["position_enu_m"]
        assert abs(snap["position_enu_m"][1]) < 0.05 and snap["main_mode"] == 6
        sp = snap["last_setpoint"]
        assert sp["source_system"] == 245 and sp["type_mask"] == MASK_VEL_YAW
        assert np.allclose(sp["velocity_ned_m_s"], [0.0, 1.0, 0.0]) and abs(sp["yaw_ned_rad"] - math.pi / 2) < 1e-6
        assert snap["max_setpoint_gap_s"] < 0.5, "MAVSDK's 20 Hz stream had a hole"
        pv = telemetry.position_velocity_ned()
        assert abs(pv.position.east_m - snap["position_enu_m"][0]) < 0.2 and abs(pv.velocity.east_m_s - 1.0) < 0.1
        offboard.stop()  # MAVSDK asks for Hold
        wait_for(lambda: emu.snapshot()["mode"] == "Hold", 1.0, "Hold after offboard.stop()")
        action.land()
        wait_for(lambda: telemetry.landed_state() == LandedState.LANDING, 2.0, "MAVSDK to see LANDING")
        wait_for(lambda: telemetry.landed_state() == LandedState.ON_GROUND and not telemetry.armed(), 6.0,
                 "MAVSDK to see the vehicle landed and disarmed")
        assert emu.snapshot()["failsafes"] == 0
    finally:
        sdk.destroy()
        emu.close()


def test_cli_runs_an_emulator_until_sigterm_and_rejects_bad_flags(tmp_path):
    port = free_udp_port()
    ready = tmp_path / "px4.ready"
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=COMPANION_SYSID)
    cmd = [sys.executable, "-m", "agentd.cli", "emulate", "px4", "--sysid", "7", "--port", str(port),
           "--start", "1,2,0", "--ready-file", str(ready), "--duration", "30", "--rates", "20,20,5,2"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: ready.exists() or proc.poll() is not None, 20.0, "the ready file")
        assert proc.poll() is None, proc.communicate()
        info = json.loads(ready.read_text())
        assert info["pid"] == proc.pid and info["sysid"] == 7 and info["local_port"] > 0
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=3.0)
        assert hb is not None and hb.get_srcSystem() == 7 and hb.autopilot == 12
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=5.0)
        assert proc.returncode == 0, err
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["sysid"] == 7 and summary["counters"]["bad_frames"] == 0 and summary["duration_s"] < 30
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        conn.close()

    done = subprocess.run(cmd[:-6] + ["--duration", "0.5"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert done.returncode == 0 and json.loads(done.stdout)["counters"]["commands"] == 0, done.stderr
    bad = subprocess.run(cmd[:10] + ["1,2"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--start" in bad.stderr, bad.stderr
    assert bad.stdout == ""
