"""A daemon flying a vehicle whose velocity lags the command, with a prediction model that
lags too: the vehicle must be sent the plan's commands, while the neighbours are told the
predicted path's velocities (ControlResult.commands_m_s and plan_u_m_s). Until this was
mended the daemons sent the velocities told, which lag the commands: with a 0.5 s lag that
drove the fleet of bebop-3-leader out of its room and into its neighbours (RMS 1.57 m from
the slots, `agentd launch deploy/missions/bebop-3-leader.toml --machine-set
driver.kinematic.tau_s=0.5`), where the batch simulator, which flies the commands, kept
them on their slots; after it, 0.058 m (docs/results/moving.md).

One daemon in this process on a real Zenoh session (loopback, a free port) and the
simulated kinematic plant with a 0.5 s velocity lag, flying a path from a start command."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from agentd.bus import wire
from agentd.bus.fleet import FleetBus
from agentd.bus.transport import open_session
from agentd.config.machine_settings import DaemonSettings, MachineConfig, ZenohSettings
from agentd.config.mission import load_mission
from agentd.runtime.daemon import Daemon
from agentd.tools.launch import free_port
from drivers.kinematic import KinematicDriver, KinematicDriverSettings
from fleetlib import wait_for

pytestmark = pytest.mark.timeout(60)

MISSION = """
[mission]
name = "lag-1"
description = "one agent on a path, its vehicle lagging its commands by 0.5 s (tests/test_lagging_daemons.py)"

[controller]
T = 0.1
Hp = 25
Hu = 20
u_min = -0.6
u_max = 0.6

[path]
waypoints = [[0.0, 0.0, 1.0], [3.0, 0.0, 1.0]]
speed = 0.3
hold_s = 0.5

[[agents]]
id = "a1"
start = [0.0, 0.0, 1.0]
offset = [0.0, 0.0, 0.0]
"""


def test_a_daemon_sends_the_commands_of_a_lagging_model_and_tells_its_velocities(tmp_path):
    f = tmp_path / "lag-1.toml"
    f.write_text(MISSION)
    mission = load_mission(f)
    z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
    driver = KinematicDriver(KinematicDriverSettings(tau_s=0.5), mission.agents[0].start_m)
    sent: list[np.ndarray] = []
    send = driver.send_velocity

    def spy(u, *a, **kw):
        sent.append(np.array(u, float))
        return send(u, *a, **kw)

    driver.send_velocity = spy
    session = open_session(z)
    stop = threading.Event()
    results = []
    try:
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus:
            driver.start()
            daemon = Daemon(MachineConfig(agent_id="a1", mission=mission, zenoh=z, daemon=DaemonSettings(start="command")),
                            driver, bus)
            step = daemon.controller.step

            def record(*a, **kw):
                r = step(*a, **kw)
                results.append(r)
                return r

            daemon.controller.step = record
            th = threading.Thread(target=daemon.run, args=(stop,), daemon=True)
            th.start()
            time.sleep(0.5)
            bus.publish_command(wire.CmdMsg(sender="op", seq=1, stamp_s=time.time(), command="start"))
            wait_for(lambda: daemon.mode == "flying", 5, "flying")
            wait_for(lambda: sum(r.commands_m_s is not None for r in results) >= 25, 20, "ticks with a lagging model")
            stop.set()
            th.join(timeout=10)
            driver.close()
    finally:
        session.close()
    lagging = [r for r in results if r.commands_m_s is not None]
    # the model learned the lag: its plans told are velocities, which lag the commands
    assert any(np.abs(r.commands_m_s[0] - r.plan_u_m_s[0]).max() > 0.01 for r in lagging)
    # and what the vehicle was sent are the commands: the ticks' first commands were sent (all
    # but a late one, which is neither flown nor published, and the last, cut by the stop),
    # the velocities told, where they differ, never
    def was_sent(u) -> bool:
        return min(np.abs(s - u).max() for s in sent) < 1e-9

    done = lagging[:-2]
    flown = [r for r in done if was_sent(r.commands_m_s[0])]
    assert len(flown) >= 0.8 * len(done), (len(flown), len(done))
    told = [r for r in flown if np.abs(r.commands_m_s[0] - r.plan_u_m_s[0]).max() > 0.01]
    assert told and not any(was_sent(r.plan_u_m_s[0]) for r in told)
