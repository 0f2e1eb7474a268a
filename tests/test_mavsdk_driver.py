"""The ``mavsdk`` driver against the PX4 emulator (:mod:`sim.emulators.px4`) over real UDP sockets.

Each test powers on one emulated vehicle that sends to a free port of 127.0.0.1, where
the driver's MAVSDK listens (``udpin://127.0.0.1:PORT``). The emulator's local NED origin
is its power-on point ``start_enu_m``, so the driver's ``origin_enu_m`` is set to it.
Every emulator and driver is closed in ``finally``; every wait is bounded.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from agentd.config.machine_settings import MachineConfig
from drivers.mavsdk_driver import MavsdkDriverSettings
from agentd.config.mission import load_mission
from drivers.base import DriverError, driver_class
from drivers.mavsdk_driver import MavsdkDriver
from fleetlib import PX4_TEST_HEARTBEAT_HZ
from hoststall import StallMeter
from sim.emulators.px4 import MODE_OFFBOARD, EmulatorSettings, PX4Emulator
from agentd.tools.launch import free_udp_port

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav  # noqa: E402

pytestmark = pytest.mark.timeout(40)

MISSIONS = Path(__file__).resolve().parents[1] / "deploy" / "missions"
START_ENU_M = (2.0, 3.0, 0.0)  #: the vehicle's power-on point on the ground (world ENU)
ALTITUDE_M = 1.0  #: the mission altitude: the agent's start z
CLIMB_M_S = 1.0


def udp_port() -> int:
    """A UDP port on 127.0.0.1, free a moment ago, below the ephemeral range (the driver's own
    socket cannot take it first)."""
    return free_udp_port()


def wait_for(cond, timeout_s: float, period_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period_s)
    return bool(cond())


def native_threads() -> int:
    return len(os.listdir("/proc/self/task")) if os.path.isdir("/proc/self/task") else -1


@contextlib.contextmanager
def vehicle(fly: bool = True, emu: dict | None = None, **driver_kw):
    """(emulator, driver); the driver started (armed, offboard, at ALTITUDE_M) if ``fly``."""
    port = udp_port()
    e = PX4Emulator(EmulatorSettings(port=port, start_enu_m=START_ENU_M,
                                     **{"heartbeat_rate_hz": PX4_TEST_HEARTBEAT_HZ, **(emu or {})}))
    kw = dict(url=f"udpin://127.0.0.1:{port}", origin_enu_m=START_ENU_M, climb_speed_m_s=CLIMB_M_S,
              connect_timeout_s=5.0)
    kw.update(driver_kw)
    d = MavsdkDriver(MavsdkDriverSettings(**kw), (START_ENU_M[0], START_ENU_M[1], ALTITUDE_M))
    try:
        e.start()
        if fly:
            d.start()
        yield e, d
    finally:
        d.close()
        e.close()


def fly_for(d: MavsdkDriver, v_enu_m_s, duration_s: float, yaw_rate_rad_s: float = 0.0) -> None:
    """Send one command at 20 Hz for ``duration_s``, as the daemon's tick would."""
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        d.send_velocity(np.asarray(v_enu_m_s, float), yaw_rate_rad_s)
        time.sleep(0.05)


def settle(d: MavsdkDriver, duration_s: float = 0.6) -> None:
    fly_for(d, (0.0, 0.0, 0.0), duration_s)


def enu(snap) -> np.ndarray:
    return np.array(snap["position_enu_m"])


# --------------------------------------------------------------------------- start-up
def test_start_arms_offboard_climbs_and_state_matches():
    before = native_threads()
    t0 = time.monotonic()
    with vehicle(emu={"heartbeat_rate_hz": 1.0}) as (emu, d):  # PX4's own heartbeat rate
        took_s = time.monotonic() - t0
        snap = emu.snapshot()
        vs = d.state()
        assert snap["armed"] and (snap["main_mode"], snap["sub_mode"]) == MODE_OFFBOARD
        assert snap["in_air"] and snap["landed_state"] == mav.MAV_LANDED_STATE_IN_AIR
        assert abs(snap["position_enu_m"][2] - ALTITUDE_M) < 0.1
        np.testing.assert_allclose(snap["position_enu_m"][:2], START_ENU_M[:2], atol=0.01)  # straight up
        assert vs.healthy and vs.flying, vs.detail
        np.testing.assert_allclose(vs.position_m, enu(snap), atol=0.03)
        assert abs(time.time() - vs.stamp_s) < 0.2
        last = snap["last_setpoint"]
        assert last["frame"] == mav.MAV_FRAME_LOCAL_NED and last["type_mask"] == 2503  # velocity + yaw
        assert took_s < 8.0
        d.close()
        d.close()  # idempotent
    if before > 0:  # MAVSDK's io/receive/callback threads and ours are gone
        assert wait_for(lambda: native_threads() <= before, 2.0), (before, native_threads())


def test_from_config_uses_the_settings_and_the_mission_start():
    mission = load_mission(MISSIONS / "formation-4-post.toml")
    spec = mission.agents[1]
    s = MavsdkDriverSettings(url="udpin://127.0.0.1:14601", takeoff_altitude_m=2.5)
    d = driver_class("mavsdk").from_config(MachineConfig(agent_id=spec.id, mission=mission, driver="mavsdk",
                                                         driver_settings={"mavsdk": s}))
    assert isinstance(d, MavsdkDriver) and d.settings is s and d.takeoff_z_m == 2.5
    d = MavsdkDriver.from_config(MachineConfig(agent_id=spec.id, mission=mission, driver="mavsdk"))
    assert d.settings == MavsdkDriverSettings() and d.takeoff_z_m == spec.start_m[2]
    vs = d.state()  # not started: the mission start, unhealthy, and no socket
    assert not vs.healthy and "not started" in vs.detail
    np.testing.assert_allclose(vs.position_m, spec.start_m)
    d.close()


# --------------------------------------------------------------------------- velocity
def test_world_enu_commands_move_the_vehicle_along_the_right_axes():
    with vehicle() as (emu, d):
        for v_enu, axis, speed in (((1.0, 0.0, 0.0), 0, 1.0), ((0.0, 1.0, 0.0), 1, 1.0), ((0.0, 0.0, 0.5), 2, 0.5)):
            p0 = enu(emu.snapshot())
            fly_for(d, v_enu, 2.0)
            ned = emu.snapshot()["last_setpoint"]["velocity_ned_m_s"]
            settle(d)
            dp = enu(emu.snapshot()) - p0
            expected = np.zeros(3)
            expected[axis] = 2.0 * speed
            np.testing.assert_allclose(dp, expected, atol=0.2)
            others = [i for i in range(3) if i != axis]
            assert np.all(np.abs(dp[others]) < 0.03), dp
            np.testing.assert_allclose(ned, [v_enu[1], v_enu[0], -v_enu[2]], atol=1e-6)  # NED on the wire
            vs = d.state()
            assert vs.healthy, vs.detail
            np.testing.assert_allclose(vs.position_m, enu(emu.snapshot()), atol=0.05)


def test_a_stale_command_is_replaced_by_zero():
    with vehicle(command_timeout_s=0.3) as (emu, d):
        p0 = enu(emu.snapshot())
        d.send_velocity(np.array([1.0, 0.0, 0.0]))  # once, then silence
        assert wait_for(lambda: emu.snapshot()["last_setpoint"]["velocity_ned_m_s"][1] > 0.9, 0.5)
        assert wait_for(lambda: emu.snapshot()["last_setpoint"]["velocity_ned_m_s"] == [0.0, 0.0, -0.0]
                        or emu.snapshot()["last_setpoint"]["velocity_ned_m_s"] == [0.0, 0.0, 0.0], 1.0)
        time.sleep(1.0)
        snap = emu.snapshot()
        dx = snap["position_enu_m"][0] - p0[0]
        assert 0.15 < dx < 0.6, dx  # about 0.3 s at 1 m/s, then it stopped
        assert abs(snap["velocity_enu_m_s"][0]) < 0.02
        assert (snap["main_mode"], snap["sub_mode"]) == MODE_OFFBOARD and snap["failsafes"] == 0  # MAVSDK streams
        assert d.command_timeouts == 1 and d.state().healthy


def test_bad_commands_raise():
    d = MavsdkDriver(MavsdkDriverSettings(), (0.0, 0.0, 1.0))
    for bad in ((1.0, 2.0), (0.0, math.nan, 0.0), "abc", None):
        with pytest.raises(DriverError):
            d.send_velocity(bad)
    with pytest.raises(DriverError):
        d.send_velocity(np.zeros(3), math.inf)
    d.close()


# --------------------------------------------------------------------------- yaw
def test_yaw_is_reported_in_enu_and_the_heading_is_held_or_turned():
    yaw0_enu = 0.7  # the emulator reports NED yaw pi/2 - 0.7 = 0.87 rad in ATTITUDE
    with vehicle(emu={"start_yaw_enu_rad": yaw0_enu}) as (emu, d):
        snap = emu.snapshot()
        assert abs(snap["last_setpoint"]["yaw_ned_rad"] - (math.pi / 2 - yaw0_enu)) < 1e-3  # held heading
        assert abs(d.state().yaw_rad - yaw0_enu) < 0.01
        fly_for(d, (0.0, 0.0, 0.0), 2.0, yaw_rate_rad_s=0.5)  # counter-clockwise seen from above
        settle(d, 0.8)
        snap = emu.snapshot()
        turned = snap["yaw_enu_rad"] - yaw0_enu
        assert 0.85 < turned < 1.1, turned
        assert abs(d.state().yaw_rad - snap["yaw_enu_rad"]) < 0.02
        np.testing.assert_allclose(enu(snap), (START_ENU_M[0], START_ENU_M[1], ALTITUDE_M), atol=0.1)


# --------------------------------------------------------------------------- landing
def test_land_lands_and_disarms_without_blocking():
    with vehicle() as (emu, d):
        with StallMeter() as host:
            t0 = time.monotonic()
            d.land()
            took_s = time.monotonic() - t0
        assert took_s < 0.1 + host.max_s, (took_s, host)  # it returns at once (plus what the host stalled)
        assert wait_for(lambda: not emu.snapshot()["armed"] and not d.state().flying, 10.0), emu.snapshot()
        snap = emu.snapshot()
        assert snap["landed_state"] == mav.MAV_LANDED_STATE_ON_GROUND and abs(snap["position_enu_m"][2]) < 0.01
        assert wait_for(lambda: d.state().detail == "landed", 2.0), d.state()
        vs = d.state()
        assert vs.healthy and not vs.flying
        d.send_velocity(np.array([0.0, 0.0, 1.0]))  # landed stays landed
        time.sleep(0.3)
        assert not emu.snapshot()["armed"] and emu.snapshot()["position_enu_m"][2] == 0.0


# --------------------------------------------------------------------------- health
def test_losing_the_vehicle_makes_state_unhealthy_quickly():
    with vehicle() as (emu, d):
        assert d.state().healthy
        with StallMeter() as host:
            emu.close()
            t0 = time.monotonic()
            assert wait_for(lambda: not d.state().healthy, 3.0)
            took_s = time.monotonic() - t0
        assert "no telemetry" in d.state().detail, d.state().detail
        assert took_s < 1.5 + host.max_s, (took_s, host)  # the telemetry timeout, plus what the host stalled
        t0 = time.monotonic()
        d.close()  # the vehicle is gone: close must not wait for it
        assert time.monotonic() - t0 < 1.0


def test_leaving_offboard_makes_state_unhealthy():
    """Another MAVLink client (a pilot's GCS) switches the vehicle to Hold."""
    with vehicle() as (emu, d):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
            link = mav.MAVLink(None, 255, 190)
            msg = link.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
            gcs.sendto(msg.pack(link), ("127.0.0.1", emu.local_port))
        assert wait_for(lambda: emu.snapshot()["mode"] == "Hold", 1.0)
        assert wait_for(lambda: not d.state().healthy, 2.0)
        vs = d.state()
        assert "left offboard" in vs.detail and "HOLD" in vs.detail, vs.detail
        assert vs.flying


# --------------------------------------------------------------------------- refusals
def test_refused_arming_raises_with_the_reason_and_nothing_flies():
    with vehicle(fly=False, emu={"deny_arm": True}) as (emu, d):
        t0 = time.monotonic()
        with pytest.raises(DriverError) as err:
            d.start()
        text = str(err.value)
        assert "arming refused" in text and "COMMAND_DENIED" in text and "Arming denied" in text, text
        assert time.monotonic() - t0 < 3.0
        snap = emu.snapshot()
        assert not snap["armed"] and snap["mode"] == "Hold" and snap["position_enu_m"][2] == 0.0
        assert not d.state().healthy and "arming refused" in d.state().detail
        with pytest.raises(DriverError):
            d.start()  # a failed driver does not start again


def test_refused_offboard_raises_and_disarms():
    with vehicle(fly=False, emu={"deny_offboard": True}) as (emu, d):
        with pytest.raises(DriverError) as err:
            d.start()
        text = str(err.value)
        assert "offboard start refused" in text and "Offboard denied" in text, text
        assert wait_for(lambda: not emu.snapshot()["armed"], 1.0)  # disarmed before start() returned
        snap = emu.snapshot()
        assert snap["mode"] == "Hold" and snap["position_enu_m"][2] == 0.0


def test_cancel_start_during_the_climb_lands_and_raises():
    """What the daemon does on SIGTERM during the take-off: the climb stops, the vehicle lands."""
    import threading

    from drivers.base import StartCancelled

    with vehicle(fly=False, climb_speed_m_s=0.3) as (emu, d):
        errors = []

        def run():
            try:
                d.start()
            except DriverError as e:
                errors.append(e)

        t = threading.Thread(target=run)
        t.start()
        assert wait_for(lambda: emu.snapshot()["position_enu_m"][2] > 0.2, 15.0)
        z_then = emu.snapshot()["position_enu_m"][2]
        d.cancel_start()
        t.join(10.0)
        assert not t.is_alive() and len(errors) == 1 and isinstance(errors[0], StartCancelled), errors
        assert wait_for(lambda: emu.snapshot()["mode"].upper().endswith("LAND"), 2.0), emu.snapshot()["mode"]
        assert emu.snapshot()["position_enu_m"][2] < z_then + 0.2


def test_no_vehicle_times_out():
    d = MavsdkDriver(MavsdkDriverSettings(url=f"udpin://127.0.0.1:{udp_port()}", connect_timeout_s=0.5), (0.0, 0.0, 1.0))
    t0 = time.monotonic()
    try:
        with pytest.raises(DriverError, match="no autopilot with system id 1"):
            d.start()
        assert time.monotonic() - t0 < 2.0
    finally:
        d.close()


def test_a_bad_url_is_refused():
    d = MavsdkDriver(MavsdkDriverSettings(url="udpin://:14540"), (0.0, 0.0, 1.0))
    try:
        with pytest.raises(DriverError, match="cannot open"):
            d.start()
    finally:
        d.close()
