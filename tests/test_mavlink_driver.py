"""The pymavlink driver against the PX4-like emulator (sim/emulators/px4.py), over real UDP sockets
on 127.0.0.1: start-up (heartbeat, arm, offboard, climb), world ENU in and out, yaw,
landing, health when the vehicle goes away, refusals with the vehicle's reason, the
latency of a command, and malformed traffic."""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from drivers.mavlink import MavlinkDriverSettings  # noqa: E402
from drivers.base import DriverError  # noqa: E402
from drivers.mavlink import MavlinkDriver  # noqa: E402
from fleetlib import PX4_TEST_HEARTBEAT_HZ, wait_for  # noqa: E402
from hoststall import StallMeter  # noqa: E402
from sim.emulators.px4 import EmulatorSettings, PX4Emulator, mav  # noqa: E402
from agentd.tools.launch import free_udp_port  # noqa: E402

pytestmark = pytest.mark.timeout(120)


def udp_port() -> int:
    """A UDP port on 127.0.0.1, free a moment ago, below the ephemeral range (the driver's own
    socket cannot take it first)."""
    return free_udp_port()


ORIGIN = (2.0, -1.0, 0.0)  # the vehicle powers on here (world ENU)


class Rig:
    def __init__(self, *, start_z=0.5, origin=ORIGIN, **emu):
        emu.setdefault("heartbeat_rate_hz", PX4_TEST_HEARTBEAT_HZ)
        port = udp_port()
        self.emu = PX4Emulator(EmulatorSettings(sysid=3, port=port, start_enu_m=origin, **emu))
        self.drv = MavlinkDriver(
            MavlinkDriverSettings(url=f"udpin:127.0.0.1:{port}", sysid=3, origin_enu_m=origin, connect_timeout_s=5.0),
            (origin[0], origin[1], start_z),
        )

    def __enter__(self):
        self.emu.start()
        return self

    def __exit__(self, *exc):
        self.drv.close()
        self.emu.close()


def test_start_arms_switches_to_offboard_and_climbs_to_the_mission_altitude():
    with Rig(start_z=1.0, heartbeat_rate_hz=1.0) as r:  # PX4's own heartbeat rate
        r.drv.start()
        snap = r.emu.snapshot()
        assert snap["armed"] and snap["main_mode"] == 6
        assert snap["position_enu_m"][2] == pytest.approx(1.0, abs=0.1)
        st = r.drv.state()
        assert st.healthy and st.flying, st.detail
        assert np.allclose(st.position_m, snap["position_enu_m"], atol=0.05)
        assert np.allclose(st.position_m[:2], ORIGIN[:2], atol=0.05)


def test_world_enu_commands_move_the_vehicle_along_the_right_ned_axes():
    with Rig() as r:
        r.drv.start()
        p0 = np.array(r.emu.snapshot()["position_enu_m"])
        for v, axis in (([1.0, 0.0, 0.0], 0), ([0.0, 1.0, 0.0], 1), ([0.0, 0.0, 0.5], 2)):
            p0 = np.array(r.emu.snapshot()["position_enu_m"])
            t_end = time.monotonic() + 1.5
            while time.monotonic() < t_end:  # the daemon would call this every tick
                r.drv.send_velocity(np.array(v))
                time.sleep(0.05)
            r.drv.hold()
            time.sleep(0.5)
            d = np.array(r.emu.snapshot()["position_enu_m"]) - p0
            expected = 1.5 * max(v)
            assert d[axis] == pytest.approx(expected, rel=0.25), (v, d)
            others = [i for i in range(3) if i != axis]
            assert np.all(np.abs(d[others]) < 0.1), (v, d)
        # the driver's own view agrees with the emulator's, in world ENU
        assert np.allclose(r.drv.state().position_m, r.emu.snapshot()["position_enu_m"], atol=0.05)


def test_yaw_is_reported_counter_clockwise_from_east():
    with Rig() as r:
        r.drv.start()
        yaw0 = r.drv.state().yaw_rad
        assert yaw0 == pytest.approx(r.emu.snapshot()["yaw_enu_rad"], abs=0.02)
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            r.drv.send_velocity(np.zeros(3), yaw_rate_rad_s=0.5)  # ENU: counter-clockwise
            time.sleep(0.05)
        r.drv.hold()
        time.sleep(0.3)
        dyaw = math.remainder(r.drv.state().yaw_rad - yaw0, 2 * math.pi)
        assert dyaw == pytest.approx(0.5, abs=0.15)
        assert r.drv.state().yaw_rad == pytest.approx(r.emu.snapshot()["yaw_enu_rad"], abs=0.02)


def test_land_ends_landed_and_disarmed():
    with Rig(land_disarm_delay_s=0.5) as r:  # PX4 disarms 2 s after touchdown: the same logic, sooner
        r.drv.start()
        r.drv.land()
        wait_for(lambda: r.emu.snapshot()["landed_state"] == 1 and not r.emu.snapshot()["armed"], 15.0, "landed and disarmed")
        wait_for(lambda: not r.drv.state().flying, 3.0, "the driver to see it landed")
        assert r.emu.snapshot()["position_enu_m"][2] == pytest.approx(0.0, abs=0.02)


def test_a_vehicle_that_goes_away_makes_the_driver_unhealthy_within_1_5_s():
    with Rig() as r:
        r.drv.start()
        assert r.drv.state().healthy
        with StallMeter() as host:
            r.emu.close()
            t0 = time.monotonic()
            wait_for(lambda: not r.drv.state().healthy, 3.0, "unhealthy")
            took_s = time.monotonic() - t0
        # the heartbeat timeout (1 s) after the last heartbeat, plus whatever the host stalled
        assert took_s <= 1.5 + host.max_s, (took_s, host)
        assert "heartbeat" in r.drv.state().detail


def test_the_offboard_loss_failsafe_is_reported():
    with Rig(offboard_loss_timeout_s=0.5) as r:
        r.drv.start()
        r.drv._streaming = False  # the stream stops (a hung companion): PX4 falls back to hold
        wait_for(lambda: r.emu.snapshot()["failsafes"] == 1, 3.0, "the failsafe")
        wait_for(lambda: not r.drv.state().healthy, 2.0, "unhealthy")
        assert "OFFBOARD" in r.drv.state().detail


@pytest.mark.parametrize("what, emu, needle", [
    ("arming", {"deny_arm": True}, "arming refused: DENIED"),
    ("offboard", {"deny_offboard": True}, "OFFBOARD refused"),
])
def test_a_refusal_is_reported_with_the_vehicles_reason_and_nothing_flies(what, emu, needle):
    with Rig(**emu) as r:
        with pytest.raises(DriverError, match=needle) as e:
            r.drv.start()
        assert "the vehicle says" in str(e.value)
        snap = r.emu.snapshot()
        assert snap["position_enu_m"][2] == pytest.approx(0.0, abs=0.01)


def test_no_vehicle_is_a_clear_error():
    port = udp_port()
    d = MavlinkDriver(MavlinkDriverSettings(url=f"udpin:127.0.0.1:{port}", connect_timeout_s=0.5), (0, 0, 1))
    try:
        with pytest.raises(DriverError, match="no heartbeat from system 1"):
            d.start()
    finally:
        d.close()


def test_a_command_reaches_the_vehicle_within_one_setpoint_period():
    """Latency from send_velocity() to the emulator's receipt of a setpoint carrying it."""
    with Rig() as r:
        r.drv.start()
        lat = []
        with StallMeter() as host:  # while the commands are sent
            for k in range(40):
                v = 0.2 if k % 2 == 0 else -0.2
                t0 = time.time()
                r.drv.send_velocity(np.array([v, 0.0, 0.0]))  # east: NED y
                deadline = time.monotonic() + 0.5
                got = None
                while got is None and time.monotonic() < deadline:
                    for t_arr, vx, vy, vz, _ in reversed(list(r.emu.setpoint_log)):
                        if t_arr < t0:
                            break
                        if abs(vy - v) < 1e-6:
                            got = t_arr
                    time.sleep(0.001)
                assert got is not None
                lat.append(got - t0)
                time.sleep(0.03)
        r.drv.hold()
        period = 1.0 / r.drv.s.setpoint_rate_hz
        # the next setpoint carries it: within one period, plus the host's longest stall
        assert np.percentile(lat, 99) < period + host.max_s, (np.percentile(lat, 99), host)
        assert r.emu.snapshot()["max_setpoint_gap_s"] < 0.1 + host.max_s, host


def test_foreign_and_malformed_traffic_changes_nothing():
    from pymavlink import mavutil

    with Rig() as r:
        r.drv.start()
        port = int(r.drv.s.url.rsplit(":", 1)[1])
        spoof = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=9, source_component=1)
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            rng = np.random.default_rng(3)
            with StallMeter() as host:
                t_end = time.monotonic() + 1.5  # longer than the vehicle's offboard-loss timeout
                while time.monotonic() < t_end:  # a steady stream from another "vehicle", and noise
                    spoof.mav.heartbeat_send(2, 12, 0, 0, 4)  # disarmed, mode 0
                    spoof.mav.local_position_ned_send(0, 50.0, 50.0, -10.0, 0, 0, 0)
                    raw.sendto(rng.bytes(int(rng.integers(1, 300))), ("127.0.0.1", port))
                    time.sleep(0.002)
                time.sleep(0.2)
            st = r.drv.state()
            assert st.healthy, st.detail
            snap = r.emu.snapshot()
            assert np.allclose(st.position_m, snap["position_enu_m"], atol=0.05)
            assert snap["failsafes"] == 0 and snap["main_mode"] == 6  # the setpoints still reach the vehicle
            assert snap["max_setpoint_gap_s"] < 0.1 + host.max_s, host  # plus the host's longest stall
            assert r.drv.counters["foreign"] > 0
            leaked = []
            while (m := spoof.recv_match(blocking=False)) is not None:
                leaked.append(m.get_type())
            assert leaked == [], f"the driver sent {len(leaked)} messages to a stranger: {sorted(set(leaked))}"
        finally:
            spoof.close()
            raw.close()


def test_land_then_close_at_once_still_lands():
    """SIGTERM lands and closes the driver right after. When the first NAV_LAND is lost on
    the link, its retry must still go out and be acknowledged before the link closes
    (found in a deployment review: the close used to cut the retries short)."""
    with Rig() as r:
        r.drv.start()
        real = r.emu._on_command
        lost = []

        def lossy(m, command, p, now):  # the radio loses the first two NAV_LANDs
            if command == mav.MAV_CMD_NAV_LAND and len(lost) < 2:
                lost.append(now)
                return
            real(m, command, p, now)

        r.emu._on_command = lossy
        r.drv.land()
        r.drv.close()  # no wait in between
        assert len(lost) == 2, "the first NAV_LANDs did not arrive at all"
        assert r.drv.landing_accepted  # the third try was acknowledged before the link closed
        snap = r.emu.snapshot()
        assert snap["mode"] == "Land" or snap["landed_state"] == 1, snap["mode"]
        wait_for(lambda: r.emu.snapshot()["landed_state"] == 1, 15.0, "landed")
