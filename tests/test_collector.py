"""The cyclic garbage collector runs between a daemon's ticks, not inside them
(agentd.runtime.collector)."""

from __future__ import annotations

import gc
import threading

import pytest

from agentd.bus.fleet import FleetBus
from agentd.bus.transport import open_session
from agentd.config.machine_settings import DaemonSettings, MachineConfig, ZenohSettings
from agentd.config.mission import load_mission
from agentd.runtime.collector import OVERDUE_FACTOR, IdleCollector
from agentd.runtime.daemon import Daemon
from agentd.tools.launch import free_port
from drivers.kinematic import KinematicDriver, KinematicDriverSettings
from fleetlib import MISSIONS


@pytest.fixture
def collector_off():
    """Leave the process's collector as the test found it."""
    enabled, thresholds = gc.isenabled(), gc.get_threshold()
    yield
    gc.set_threshold(*thresholds)
    (gc.enable if enabled else gc.disable)()


def _cycles(n: int) -> list:
    """``n`` new tracked containers that only the cyclic collector can free."""
    out = []
    for _ in range(n):
        a: list = []
        a.append(a)
        out.append(a)
    return out


def test_it_collects_only_when_due_and_when_the_tick_has_room(collector_off):
    gc.set_threshold(100, 10, 10)
    c = IdleCollector(period_s=0.1)  # room: 25 ms
    c.start()
    assert not gc.isenabled()
    gc.collect()
    assert c.due() is None and c.collect(1.0) is None  # nothing new: nothing due
    _cycles(300)
    assert c.due() == 0
    assert c.collect(0.001) is None  # due, but 1 ms left before the next tick: later
    assert c.collect(0.05) == 0 and c.collections == [1, 0, 0] and c.overdue == 0
    assert c.due() is None
    ran = []
    for _ in range(30):
        _cycles(300)
        ran.append(c.collect(0.05))
    assert ran.count(1) >= 2 and ran.count(0) >= 18 and None not in ran  # the middle generation after ten young passes
    c.stop()
    assert gc.isenabled()


def test_an_overloaded_process_still_collects_once_overdue(collector_off):
    gc.set_threshold(50, 10, 10)
    c = IdleCollector(period_s=0.01)
    c.start()
    gc.collect()
    _cycles(OVERDUE_FACTOR * 50 // 2)
    assert c.collect(0.0) is None  # due, not overdue: waits for room
    _cycles(OVERDUE_FACTOR * 50)
    assert c.collect(0.0) is not None and c.overdue == 1  # no room ever: collected anyway
    c.stop()


def test_a_daemon_flies_with_the_automatic_collector_off_and_gives_it_back(collector_off):
    """A real daemon (kinematic driver, a Zenoh session on loopback) ticks with the
    automatic collector off, collects in its ticks' spare time, reports it in its summary,
    and turns the collector back on when it stops."""
    gc.enable()
    gc.set_threshold(10, 10, 10)  # a daemon's ticks leave few new containers: a low threshold, so that passes run in 40 ticks
    mission = load_mission(MISSIONS / "formation-4-post.toml", ["controller.T=0.05"])
    z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
    cfg = MachineConfig(agent_id="a1", mission=mission, zenoh=z, daemon=DaemonSettings(start="now"))
    driver = KinematicDriver(KinematicDriverSettings(), mission.agents[0].start_m)
    seen: list[bool] = []
    session = open_session(z)
    try:
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus:
            driver.start()
            daemon = Daemon(cfg, driver, bus)
            real_state = driver.state

            def state():  # the collector's state inside the loop's ticks
                seen.append(gc.isenabled())
                return real_state()

            driver.state = state
            daemon.run(threading.Event(), max_ticks=40)
            summary = daemon.summary()
            driver.close()
    finally:
        session.close()
    assert seen and not any(seen)  # off during every tick
    assert gc.isenabled()  # and back on after the run
    g = summary["gc"]
    assert sum(g["collections"]) >= 1 and g["overdue"] == 0, g  # 40 ticks of 50 ms: room every time
    assert g["max_ms"] > 0
