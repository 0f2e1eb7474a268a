"""The daemon's parts in one process: the tick grid, the kinematic driver, the driver
registry, the pairing of neighbour messages, and the tick loop itself on a real Zenoh
session (loopback, a free port)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from agentd.bus import wire
from agentd.bus.fleet import FleetBus, Heard
from agentd.runtime.daemon import Daemon, grid_after
from agentd.tools.launch import free_port
from agentd.config.machine_settings import DaemonSettings, MachineConfig, ZenohSettings
from drivers.kinematic import KinematicDriverSettings
from agentd.config.mission import load_mission
from agentd.bus.transport import open_session
from drivers.base import DriverError, VehicleState, driver_class, known_drivers
from drivers.kinematic import LAND_SPEED_M_S, KinematicDriver
from fleetlib import MISSIONS, PX4_TEST_HEARTBEAT_HZ
from hoststall import StallMeter


class Clock:
    """A settable wall clock for the driver (the plant integrates real elapsed time)."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


# --------------------------------------------------------------------------- grid


@pytest.mark.parametrize("T", [0.01, 0.02, 0.1, 0.25])
@pytest.mark.parametrize("offset", [0.0, 0.003, 0.009])
def test_grid_after_is_the_next_grid_time(T, offset):
    rng = np.random.default_rng(1)
    for t in rng.uniform(1.7e9, 1.8e9, 200):
        g = grid_after(t, T, offset)
        assert g > t and g - t <= T + 1e-6
        n = (g - offset) / T
        assert abs(n - round(n)) < 1e-4  # on the grid (float rounding at 1.7e9 s)


# --------------------------------------------------------------------------- kinematic driver


def test_kinematic_driver_follows_commands_and_brakes_without_them():
    clk = Clock()
    d = KinematicDriver(KinematicDriverSettings(command_timeout_s=0.5), (1.0, 2.0, 1.0), clock=clk)
    d.start()
    d.send_velocity(np.array([1.0, -0.5, 0.0]))
    clk.t += 0.2
    s = d.state()
    assert np.allclose(s.position_m, [1.2, 1.9, 1.0]) and s.healthy and s.flying
    clk.t += 1.0  # the command expires 0.5 s after it was given: 0.3 s more of it, then zero
    s = d.state()
    assert np.allclose(s.position_m, [1.5, 1.75, 1.0])
    assert np.allclose(s.velocity_m_s, 0.0) and d.timeouts == 1
    clk.t += 1.0
    assert np.allclose(d.state().position_m, [1.5, 1.75, 1.0])
    d.close()


def test_kinematic_driver_lands_and_stays_landed():
    clk = Clock()
    d = KinematicDriver(KinematicDriverSettings(), (0.0, 0.0, 1.0), clock=clk)
    d.start()
    d.land()
    clk.t += 1.0
    assert d.state().position_m[2] == pytest.approx(1.0 - LAND_SPEED_M_S)
    clk.t += 5.0
    s = d.state()
    assert s.position_m[2] == 0.0 and not s.flying
    d.send_velocity(np.array([1.0, 0.0, 0.0]))  # ignored once landed
    clk.t += 1.0
    assert np.allclose(d.state().position_m, [0.0, 0.0, 0.0])


def test_kinematic_driver_resumes_from_its_state_file(tmp_path):
    path = tmp_path / "plant.json"
    clk = Clock()
    d = KinematicDriver(KinematicDriverSettings(state_file=str(path), command_timeout_s=0.0), (0.0, 0.0, 1.0), clock=clk)
    d.start()
    d.send_velocity(np.array([0.0, 1.0, 0.0]))
    clk.t += 2.0
    d.state()
    d.close()  # saves
    assert json.loads(path.read_text())["position_m"] == pytest.approx([0.0, 2.0, 1.0])
    again = KinematicDriver(KinematicDriverSettings(state_file=str(path)), (0.0, 0.0, 1.0), clock=clk)
    again.start()
    assert np.allclose(again.state().position_m, [0.0, 2.0, 1.0])
    again.close()
    path.write_text("{not json")
    third = KinematicDriver(KinematicDriverSettings(state_file=str(path)), (5.0, 5.0, 1.0), clock=clk)
    third.start()  # an unreadable file: a warning, and the start position
    assert np.allclose(third.state().position_m, [5.0, 5.0, 1.0])
    third.close()


def test_a_restarted_plant_resumes_after_its_blind_flight(tmp_path):
    """While no daemon ran, the vehicle flew on its last command until its watchdog braked it."""
    path = tmp_path / "plant.json"
    clk = Clock()
    d = KinematicDriver(KinematicDriverSettings(state_file=str(path), command_timeout_s=0.5), (0.0, 0.0, 1.0), clock=clk)
    d.start()
    d.send_velocity(np.array([1.0, -2.0, 0.0]))
    clk.t += 0.1
    d.state()
    d.close()  # the daemon dies 0.1 s after its last command: 0.4 s of blind flight remain
    assert json.loads(path.read_text())["position_m"] == pytest.approx([0.1, -0.2, 1.0])
    clk.t += 3.0  # down for 3 s
    again = KinematicDriver(KinematicDriverSettings(state_file=str(path), command_timeout_s=0.5), (0.0, 0.0, 1.0), clock=clk)
    again.start()
    assert np.allclose(again.state().position_m, [0.5, -1.0, 1.0])  # 0.5 s on the command in all
    assert np.allclose(again.state().velocity_m_s, 0.0)  # and braked
    again.close()
    clk.t += 0.2  # a quick restart after the hold it was left in: no blind flight
    third = KinematicDriver(KinematicDriverSettings(state_file=str(path), command_timeout_s=0.5), (0.0, 0.0, 1.0), clock=clk)
    third.start()
    assert np.allclose(third.state().position_m, [0.5, -1.0, 1.0])
    third.close()


def test_kinematic_driver_refuses_bad_commands_and_use_before_start():
    d = KinematicDriver(KinematicDriverSettings(), (0.0, 0.0, 1.0))
    with pytest.raises(DriverError, match="start"):
        d.state()
    d.start()
    for bad in ([np.nan, 0, 0], [1.0, 2.0], "fast"):
        with pytest.raises(DriverError):
            d.send_velocity(bad)
    d.close()
    d.close()  # idempotent


def test_driver_registry():
    assert "kinematic" in known_drivers()
    assert driver_class("kinematic") is KinematicDriver
    with pytest.raises(DriverError, match="known drivers: " + ", ".join(known_drivers())):
        driver_class("crazyflie")


# --------------------------------------------------------------------------- pairing


def _state(tick: int, seq: int) -> wire.StateMsg:
    return wire.StateMsg(sender="a2", seq=seq, tick=tick, stamp_s=float(tick), position_m=np.full(3, float(tick)),
                         velocity_m_s=np.zeros(3), offset_m=np.zeros(3), mode="flying", controlled=True)


def _plan(tick: int, seq: int) -> wire.PlanMsg:
    return wire.PlanMsg(sender="a2", seq=seq, tick=tick, stamp_s=float(tick), plan_u_m_s=np.zeros((2, 3)),
                        predicted_m=np.zeros((3, 3)), status="solved", solve_time_s=0.0, iterations=1)


def test_a_state_is_paired_with_the_plan_of_its_own_tick():
    h = Heard(states=[_state(8, 0), _state(9, 1), _state(10, 2)], plans=[_plan(8, 0), _plan(9, 1)])
    st, pl = h.pair()
    assert st.tick == 10 and pl is None  # the tick-10 plan has not arrived
    st, pl = h.pair(before_tick=10)
    assert st.tick == 9 and pl.tick == 9
    st, pl = h.pair(before_tick=9)
    assert st.tick == 8 and pl.tick == 8
    assert h.pair(before_tick=8) == (None, None)


def test_a_neighbour_whose_clock_runs_ahead_is_still_avoided():
    """All the states held of a neighbour are of this tick or later (its clock is ahead by
    more than the history): it must stay in the problem, at its newest position, without
    its plan (found in a deployment review: it used to vanish from consensus and avoidance)."""
    mission = load_mission(MISSIONS / "formation-4-post.toml")
    z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
    cfg = MachineConfig(agent_id="a1", mission=mission, zenoh=z, daemon=DaemonSettings(start="now"))
    driver = KinematicDriver(KinematicDriverSettings(), mission.agents[0].start_m)
    session = open_session(z)
    try:
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus:
            driver.start()
            daemon = Daemon(cfg, driver, bus)
            ahead = Heard(states=[_state(t, t - 20) for t in (20, 21, 22, 23)], plans=[_plan(t, t - 20) for t in (20, 21, 22, 23)], alive=True)
            fresh = Heard(states=[_state(9, 0)], plans=[_plan(9, 0)], alive=True)
            snap = {"a2": ahead, "a3": fresh, "a4": Heard()}
            nbrs = daemon._neighbors(10, time.time(), snap, [])
            driver.close()
    finally:
        session.close()
    by = {n.id: n for n in nbrs}
    assert set(by) == {"a2", "a3"}  # a4 was never heard
    assert by["a2"].plan_u_m_s is None and by["a2"].age_ticks == 0
    assert np.array_equal(by["a2"].position_m, ahead.state.position_m)
    assert by["a3"].plan_u_m_s is not None and by["a3"].age_ticks == 1
    assert daemon.stats.ahead_uses == 1


# --------------------------------------------------------------------------- the loop


class SlowDriver(KinematicDriver):
    """The kinematic plant, with a state() that takes ``stall_s`` on the given ticks: a
    vehicle link that hangs. (A real driver never blocks; this one shows what the clock
    does when something in a tick does.)"""

    name = "slow"

    def __init__(self, *a, stall_s: float, every: int, **kw):
        super().__init__(*a, **kw)
        self.stall_s, self.every, self.calls = stall_s, every, 0

    def state(self) -> VehicleState:
        self.calls += 1
        if self.calls % self.every == 0:
            time.sleep(self.stall_s)
        return super().state()


def test_the_tick_loop_counts_deadline_misses_and_stays_on_the_grid():
    mission = load_mission(MISSIONS / "formation-4-post.toml", ["controller.T=0.05"])
    T = mission.mpc.controller.T
    z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
    cfg = MachineConfig(agent_id="a1", mission=mission, zenoh=z, daemon=DaemonSettings(start="now"))
    driver = SlowDriver(KinematicDriverSettings(), mission.agents[0].start_m, stall_s=1.5 * T, every=4)
    session = open_session(z)
    try:
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus, StallMeter() as host:
            driver.start()
            daemon = Daemon(cfg, driver, bus)
            t0 = time.time()
            stats = daemon.run(threading.Event(), max_ticks=20)
            elapsed = time.time() - t0
    finally:
        session.close()
    assert stats.ticks == 20 and driver.calls == 20  # one state() per tick
    # Judged on each tick's own timing, not with a spare miss for a loaded host: tick i
    # ended `late` after its grid time, a miss when that is past the next one.
    lag, work = np.array(stats.lag_s), np.array(stats.work_s)
    assert lag.size == work.size == 20
    late = lag + work
    stalled = np.arange(20) % driver.every == driver.every - 1  # ticks 4, 8, 12, 16, 20 stall in state()
    assert (work[stalled] >= driver.stall_s).all(), work
    assert (late[stalled] > T).all()  # ... and each of them overran
    eps = 1e-6  # the daemon compares its own clock readings; allow their rounding
    assert (late > T + eps).sum() <= stats.deadline_misses <= (late > T - eps).sum(), (stats.deadline_misses, late / T)
    assert stats.deadline_misses >= stalled.sum()  # more only where the host made a tick late (its timing above says so)
    # after a miss the loop skips the grid times it overran, each counted
    lo = sum(int(np.floor((x - eps) / T)) for x in late if x > T + eps)
    hi = sum(int(np.floor((x + eps) / T)) for x in late if x > T - eps)
    assert lo <= stats.skipped_ticks <= hi, (stats.skipped_ticks, late / T)
    # the ticks start on their grid times, late by no more than the host's own stalls
    assert (lag > -eps).all() and float(np.median(lag)) < 0.1 * T + host.max_s, (lag, host)
    # 20 ticks and the skipped grid times: no faster than the grid, no slower than it plus
    # the start (up to one T), the shutdown and the host's stalls around them
    assert (19 + stats.skipped_ticks) * T <= elapsed <= (22 + stats.skipped_ticks) * T + 2 * host.max_s, (elapsed, host)
    # a late tick (its answer after its grid time) is neither flown nor published
    assert stats.late_results >= stalled.sum()
    # ... and a grid time with no plan of its own publishes the plan in force, kept
    assert stats.kept_published > 0
    assert bus.published["state"] == 20 - stats.late_results + stats.kept_published  # each carries its plan
    assert "plan" not in bus.published
    assert bus.published["config"] == 1


class CountingDriver(KinematicDriver):
    """The kinematic plant, counting what the daemon asks of it."""

    name = "counting"

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.holds = self.lands = 0

    def hold(self) -> None:
        self.holds += 1
        super().hold()

    def land(self) -> None:
        self.lands += 1
        super().land()


def test_failing_ticks_are_counted_held_logged_sparingly_and_land_the_vehicle(caplog):
    """A bug in the controller (here its step raises on every tick: nothing else is replaced)
    must not take the daemon down: every tick is counted as failed and held, the failure
    is logged once with its traceback and then at most every 5 s, and a second of failures
    in a row lands the vehicle. The daemon keeps running to its last tick."""
    from agentd.runtime.daemon import FAILED_TICKS_LAND_S

    mission = load_mission(MISSIONS / "formation-4-post.toml", ["controller.T=0.05"])
    T = mission.mpc.controller.T
    z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
    cfg = MachineConfig(agent_id="a1", mission=mission, zenoh=z, daemon=DaemonSettings(start="now"))
    driver = CountingDriver(KinematicDriverSettings(), mission.agents[0].start_m)
    session = open_session(z)
    calls = []

    def broken_step(*args, **kw):
        calls.append(args[0])
        raise ZeroDivisionError("a bug in the controller")

    try:
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus, caplog.at_level("INFO", logger="agentd.daemon"):
            driver.start()
            daemon = Daemon(cfg, driver, bus)
            daemon.controller.step = broken_step
            stats = daemon.run(threading.Event(), max_ticks=30)
    finally:
        session.close()
    limit = max(3, int(np.ceil(FAILED_TICKS_LAND_S / T - 1e-9)))
    assert limit < 30
    assert len(calls) == limit, "the controller is asked until the daemon lands, then no more"
    assert stats.ticks == 30 and stats.failed_ticks == limit
    assert stats.summary()["failed_ticks"] == limit
    assert daemon.mode == "land" and driver.lands >= 1
    assert driver.holds >= limit - 1  # each failed tick before the last held the vehicle
    failures = [r for r in caplog.records if "failed" in r.getMessage() and r.levelname == "ERROR"]
    assert failures and failures[0].exc_info is not None, "the first failure is logged with its traceback"
    assert len(failures) <= 1 + int(limit * T / 5.0) + 1, [r.getMessage() for r in failures]
    assert any("ticks in a row failed" in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------- bad input at the command line


def _agentd(*args, timeout_s=60):
    import subprocess

    from fleetlib import ROOT, agentd_argv

    return subprocess.run(agentd_argv(*args), cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)


def test_run_with_an_unreachable_endpoint_says_so_in_one_line(tmp_path):
    from agentd.config.machine import write_machine_file

    cfg = tmp_path / "a1.toml"
    write_machine_file(cfg, mission_path=MISSIONS / "formation-4-post.toml", agent_id="a1",
                       connect=(f"tcp/127.0.0.1:{free_port()}",), mode="client", zenoh={"connect_timeout_s": 1.0})
    r = _agentd("run", "--config", str(cfg))
    assert r.returncode == 4  # the bus, not the vehicle: safe to retry
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot open the Zenoh session" in lines[0] and "Traceback" not in r.stderr


def test_run_with_a_bad_machine_file_names_the_file_and_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(f'mission = "{MISSIONS / "formation-4-post.toml"}"\n[agent]\nid = "a9"\n')
    r = _agentd("run", "--config", str(bad))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert str(bad) in r.stderr and "agent.id" in r.stderr
    r = _agentd("run", "--config", str(bad), "--id", "a1", "--driver", "warp")
    assert r.returncode == 2 and "driver.name" in r.stderr and "kinematic" in r.stderr


def test_launch_rejects_an_unknown_driver_and_cmd_without_offsets():
    r = _agentd("launch", str(MISSIONS / "formation-4-post.toml"), "--driver", "warp")
    assert r.returncode == 2 and "known drivers: bebop, dynamic, kinematic, mavlink, mavsdk, rotorpy" in r.stderr and "Traceback" not in r.stderr
    r = _agentd("cmd", "--fleet", "f", "formation")
    assert r.returncode == 2 and "offsets file" in r.stderr


def test_an_offsets_file_is_checked(tmp_path):
    from agentd.tools.cmd import OffsetsError, load_offsets

    good = tmp_path / "ok.toml"
    good.write_text("[offsets]\na1 = [0, 0, 0]\na2 = [1.5, 0, 0]\n")
    assert load_offsets(str(good)) == {"a1": (0.0, 0.0, 0.0), "a2": (1.5, 0.0, 0.0)}
    for text, needle in [
        ("[offsets]\na1 = [0, 0]\n", "offsets.a1"),
        ("[offsets]\na1 = [0, 0, nan]\n", "offsets.a1"),
        ("[offsets]\na1 = [0, true, 0]\n", "offsets.a1"),
        ("[offset]\na1 = [0, 0, 0]\n", "offset"),
        ("[offsets]\n", "offsets"),
        ("[offsets\n", "TOML"),
    ]:
        p = tmp_path / "bad.toml"
        p.write_text(text)
        with pytest.raises(OffsetsError, match=needle):
            load_offsets(str(p))
    with pytest.raises(OffsetsError, match="not an agent of the mission"):
        load_offsets(str(good), known_ids=("a1",))
    with pytest.raises(OffsetsError, match="no such"):
        load_offsets(str(tmp_path / "missing.toml"))


# --------------------------------------------------------------------------- PX4 vehicles


def test_a_daemon_lands_when_its_px4_vehicle_goes_away_and_keeps_running():
    """The daemon with the real MAVLink driver and an emulated PX4: kill the vehicle, the
    driver turns unhealthy within 1.5 s and the daemon applies unhealthy_policy = land,
    still ticking and publishing."""
    import socket as _socket

    from drivers.mavlink import MavlinkDriverSettings
    from drivers.mavlink import MavlinkDriver
    from sim.emulators.px4 import EmulatorSettings, PX4Emulator

    with _socket.socket(_socket.AF_INET, _socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mission = load_mission(MISSIONS / "formation-4-post.toml", ["controller.T=0.05", "controller.gamma=75"])
    start = mission.agents[0].start_m
    emu = PX4Emulator(EmulatorSettings(port=port, start_enu_m=(start[0], start[1], 0.0), heartbeat_rate_hz=PX4_TEST_HEARTBEAT_HZ))
    emu.start()
    drv = MavlinkDriver(MavlinkDriverSettings(url=f"udpin:127.0.0.1:{port}", origin_enu_m=(start[0], start[1], 0.0)), start)
    z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
    cfg = MachineConfig(agent_id="a1", mission=mission, zenoh=z, daemon=DaemonSettings(start="now", unhealthy_policy="land"),
                        driver="mavlink")
    session = open_session(z)
    stop = threading.Event()
    try:
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus:
            drv.start()
            daemon = Daemon(cfg, drv, bus)
            runner = threading.Thread(target=daemon.run, args=(stop,), kwargs={"max_ticks": 200})
            runner.start()
            time.sleep(1.0)
            assert daemon.mode == "flying" and daemon._driver_ok
            ticks_before = daemon.stats.ticks
            with StallMeter() as host:
                emu.close()
                t0 = time.monotonic()
                while daemon.mode != "land" and time.monotonic() - t0 < 5.0:
                    time.sleep(0.02)
                took_s = time.monotonic() - t0
            # the heartbeat timeout (1 s) and two ticks, plus whatever the host stalled meanwhile
            assert daemon.mode == "land" and took_s <= 1.5 + 2 * mission.mpc.controller.T + host.max_s, (took_s, host)
            time.sleep(0.5)
            assert daemon.stats.ticks > ticks_before + 15  # it keeps ticking and publishing
            assert not daemon._driver_ok
            stop.set()
            runner.join(timeout=5)
            assert not runner.is_alive()
    finally:
        stop.set()
        drv.close()
        emu.close()
        session.close()


def _px4_machine_file(tmp_path, **mavlink) -> tuple:
    """(machine file of a1 flying formation-4-post with the mavlink driver, the UDP port
    its vehicle must send to); ``mavlink``: more keys of its [driver.mavlink] table."""
    import socket as _socket

    from agentd.config.machine import write_machine_file

    with _socket.socket(_socket.AF_INET, _socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = tmp_path / "a1.toml"
    write_machine_file(cfg, mission_path=MISSIONS / "formation-4-post.toml", agent_id="a1", driver="mavlink",
                       listen=(f"tcp/127.0.0.1:{free_port()}",), daemon={"start": "now"},
                       driver_tables={"mavlink": {"url": f"udpin:127.0.0.1:{port}", **mavlink}})
    return cfg, port


def test_run_refuses_to_fly_when_the_vehicle_denies_arming(tmp_path):
    """`agentd run` against an emulator that denies arming: exit 1, one line with the
    vehicle's reason, and the vehicle never armed."""
    from sim.emulators.px4 import EmulatorSettings, PX4Emulator

    cfg, port = _px4_machine_file(tmp_path)
    with PX4Emulator(EmulatorSettings(port=port, deny_arm=True, heartbeat_rate_hz=PX4_TEST_HEARTBEAT_HZ)) as emu:
        r = _agentd("run", "--config", str(cfg))
        assert r.returncode == 1, r.stderr
        err = [ln for ln in r.stderr.strip().splitlines() if "error" in ln]
        assert len(err) == 1 and "arming refused" in err[0] and "the vehicle says" in err[0], r.stderr
        assert "Traceback" not in r.stderr
        assert not emu.snapshot()["armed"] and emu.snapshot()["counters"]["denied"] >= 1


def test_sigterm_during_the_px4_take_off_cancels_it_and_lands(tmp_path):
    """SIGTERM while the driver arms and climbs: the climb stops, the vehicle is told to
    land (AUTO.LAND), `agentd run` exits 1 within seconds saying the start was cancelled."""
    import os
    import signal
    import subprocess

    from fleetlib import ROOT, agentd_argv
    from sim.emulators.px4 import EmulatorSettings, PX4Emulator

    cfg, port = _px4_machine_file(tmp_path, takeoff_altitude_m=3.0, climb_speed_m_s=0.3)
    with PX4Emulator(EmulatorSettings(port=port, heartbeat_rate_hz=PX4_TEST_HEARTBEAT_HZ)) as emu:
        proc = subprocess.Popen(agentd_argv("run", "--config", str(cfg)), cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, start_new_session=True)
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 20 and not (emu.snapshot()["position_enu_m"][2] > 0.3):
                assert proc.poll() is None, proc.communicate()
                time.sleep(0.05)
            z_then = emu.snapshot()["position_enu_m"][2]
            assert 0.3 < z_then < 2.0, z_then  # climbing, 10 s from its 3 m
            t_sig = time.monotonic()
            os.killpg(proc.pid, signal.SIGTERM)
            _out, err = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        assert time.monotonic() - t_sig < 5.0
        assert proc.returncode == 1 and "start cancelled" in err and "Traceback" not in err, err
        snap = emu.snapshot()
        assert snap["mode"].upper().endswith("LAND") or not snap["armed"], snap["mode"]
        assert snap["position_enu_m"][2] < z_then + 0.2  # it did not climb on


def test_a_hung_shutdown_ends_the_process_after_its_limit():
    """Closing the bus or the session hung once after a daemon had landed: the watchdog ends
    the process (exit 0, it says where it was stuck); a shutdown that finishes is left alone."""
    import subprocess
    import sys

    from fleetlib import ROOT

    code = ("import logging, time; logging.basicConfig(); from agentd.runtime.daemon import _ShutdownWatchdog; "
            "w = _ShutdownWatchdog({limit}); w.stage('closing the Zenoh session'); time.sleep({hang}); w.done(); "
            "time.sleep(0.5); print('finished')")
    t0 = time.monotonic()
    hung = subprocess.run([sys.executable, "-c", code.format(limit=0.3, hang=20)], cwd=ROOT, capture_output=True,
                          text=True, timeout=15)
    assert time.monotonic() - t0 < 10 and hung.returncode == 0, hung.stderr
    assert "shutdown stuck for 0.3 s while closing the Zenoh session" in hung.stderr and "finished" not in hung.stdout
    fine = subprocess.run([sys.executable, "-c", code.format(limit=2.0, hang=0.1)], cwd=ROOT, capture_output=True,
                          text=True, timeout=15)
    assert fine.returncode == 0 and "finished" in fine.stdout and "stuck" not in fine.stderr, fine.stderr


def test_a_daemon_loads_the_lag_models_exponential_before_it_flies():
    """The first model with a command lag needs scipy.linalg (about 0.24 s to import): left
    to its first use, that import lands in the tick that learns the lag, measured at
    0.19-0.57 s in flight (a Bebop's daemon flew 5 grid times on its published plan). A
    daemon whose controller can learn one loads it as it is built, before its first tick; in
    a fresh interpreter, so that nothing imported it before."""
    import subprocess
    import sys

    code = f"""
import sys
from agentd.bus.fleet import FleetBus
from agentd.bus.transport import open_session
from agentd.config.machine_settings import DaemonSettings, MachineConfig, ZenohSettings
from agentd.config.mission import load_mission
from agentd.runtime.daemon import Daemon
from drivers.kinematic import KinematicDriver, KinematicDriverSettings
m = load_mission({str(MISSIONS / "hexagon-6-path.toml")!r})
z = ZenohSettings(listen=("tcp/127.0.0.1:{free_port()}",))
s = open_session(z)
with FleetBus(s, m.fleet, m.ids[0], m.ids) as bus:
    before = "scipy.linalg" in sys.modules
    d = Daemon(MachineConfig(agent_id=m.ids[0], mission=m, zenoh=z, daemon=DaemonSettings(start="command")),
               KinematicDriver(KinematicDriverSettings(), m.agents[0].start_m), bus)
    print(before, d.controller.may_take_a_command_lag, "scipy.linalg" in sys.modules)
s.close()
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["False", "True", "True"], r.stdout


def test_a_daemon_says_at_start_when_its_avoidance_carries_no_guarantee(caplog):
    """The thesis's rows (swap-square-2 as shipped) and the soft field alone keep no proven
    distance (docs/safety.md): the daemon says so once at start, naming the key; the
    default planes say nothing. avoidance_caveat is what it logs."""
    import logging

    from agentd.bus.transport import open_session
    from agentd.config.machine_settings import DaemonSettings, MachineConfig, ZenohSettings
    from agentd.config.mission import load_mission
    from agentd.runtime.daemon import avoidance_caveat
    from drivers.kinematic import KinematicDriver, KinematicDriverSettings

    thesis = load_mission(MISSIONS / "swap-square-2.toml")
    planes = load_mission(MISSIONS / "swap-square-2.toml", ["avoidance.hard_form=planes", "avoidance.mode=hard"])
    soft = load_mission(MISSIONS / "swap-square-2.toml", ["avoidance.mode=soft"])
    assert avoidance_caveat(planes) is None
    assert "avoidance.hard_form = per_step" in avoidance_caveat(thesis)
    assert "avoidance.mode = soft" in avoidance_caveat(soft) and "no guarantee" in avoidance_caveat(soft)
    for m, says in ((thesis, True), (planes, False)):
        z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
        s = open_session(z)
        caplog.clear()
        try:
            with caplog.at_level(logging.WARNING, logger="agentd.daemon"), FleetBus(s, m.fleet, m.ids[0], m.ids) as bus:
                Daemon(MachineConfig(agent_id=m.ids[0], mission=m, zenoh=z, daemon=DaemonSettings(start="command")),
                       KinematicDriver(KinematicDriverSettings(), m.agents[0].start_m), bus)
        finally:
            s.close()
        said = [r.getMessage() for r in caplog.records if "no guarantee" in r.getMessage()]
        assert len(said) == (1 if says else 0), said
