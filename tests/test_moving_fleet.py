"""Moving formations in the daemons (issue 17; the batch simulator's side is in test_moving.py,
the operator's goto and path with real daemon processes in test_cmd_path.py): two daemons in this process,
each on its own real Zenoh session (loopback, a free port) and its kinematic plant, started by
a start command. The mission's path is followed from the start command's tick (the daemon
steps its controller with the tick counted from the fleet's start), every state says which
path and where its reference is, the formation changes along the path come on their tick,
and an agent that does not share its plan, or an anchor, publishes the constant-velocity
plan of its recent states (as the batch simulator tells its neighbours)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from agentd.agent.build import formation_path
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
name = "path-2"
description = "a leader that does not share its plan flies a path past an anchor (tests/test_moving_fleet.py)"

[controller]
T = 0.1
Hp = 15
Hu = 10
u_min = -1.0
u_max = 1.0

[path]
waypoints = [[0.0, 0.0, 1.0], [3.0, 0.0, 1.0]]
speed = 0.5
agents = ["a1"]

[[path.formations]]
at_s = 1.0
offsets = [[0.0, 0.4, 0.0], [0.0, -5.0, 0.0]]

[[agents]]
id = "a1"
start = [0.0, 0.0, 1.0]
offset = [0.0, 0.0, 0.0]
shares_plan = false
listens_to = []

[[agents]]
id = "a2"
start = [1.5, -5.0, 1.0]
offset = [0.0, -5.0, 0.0]
controlled = false
"""


class Recorder:
    """What a FleetBus publishes, kept in order (the messages also go out on the bus)."""

    def __init__(self, bus: FleetBus):
        self.msgs: list = []
        self._publish, self._publish_fields = bus.publish, bus.publish_fields
        bus.publish, bus.publish_fields = self.publish, self.publish_fields

    def publish(self, msg) -> None:
        self.msgs.append(msg)
        self._publish(msg)

    def publish_fields(self, kind: str, **values) -> None:  # the state (with its plan) of every tick
        self.msgs.append(wire.decode(wire.encode_fields(kind, **values), kind))  # as it goes out
        self._publish_fields(kind, **values)

    def of(self, kind) -> list:
        """The messages of ``kind``; PlanMsg: the plans the states carried."""
        if kind is wire.PlanMsg:
            return [m.plan for m in list(self.msgs) if isinstance(m, wire.StateMsg)]
        return [m for m in list(self.msgs) if isinstance(m, kind)]


class _OneAgent:
    """One daemon of the mission's path alone (a1, no anchor) in a thread of this process, on
    its own Zenoh session and kinematic plant (``driver_cls``), its publications recorded,
    flying from a start command once entered. ``stop()`` ends the daemon's thread (the
    driver stays open, to read where it came to rest); leaving closes the driver, the bus
    and the session."""

    def __init__(self, tmp_path, driver_cls=KinematicDriver):
        f = tmp_path / "one.toml"
        f.write_text(MISSION.split("[[path.formations]]")[0].replace('agents = ["a1"]', "") + """
[[agents]]
id = "a1"
start = [0.0, 0.0, 1.0]
offset = [0.0, 0.0, 0.0]
""")
        self.mission = load_mission(f)
        self.T = self.mission.mpc.controller.T
        self._z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
        self._driver_cls = driver_cls
        self._stop = threading.Event()
        self._thread = self.bus = self.driver = None

    def __enter__(self) -> "_OneAgent":
        self._session = open_session(self._z)
        try:
            self.bus = FleetBus(self._session, self.mission.fleet, "a1", self.mission.ids).open()
            self.rec = Recorder(self.bus)
            self.driver = self._driver_cls(KinematicDriverSettings(), self.mission.agents[0].start_m)
            self.driver.start()
            cfg = MachineConfig(agent_id="a1", mission=self.mission, zenoh=self._z, daemon=DaemonSettings(start="command"))
            self.daemon = Daemon(cfg, self.driver, self.bus)
            self._thread = threading.Thread(target=self.daemon.run, args=(self._stop,), daemon=True)
            self._thread.start()
            time.sleep(0.3)
            self.command("start", 1)
            wait_for(lambda: self.daemon.mode == "flying", 5, "flying")
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def command(self, name: str, seq: int) -> wire.CmdMsg:
        """Publish the fleet command ``name`` as the operator; returns it (with its stamp)."""
        cmd = wire.CmdMsg(sender="op", seq=seq, stamp_s=time.time(), command=name)
        self.bus.publish_command(cmd)
        return cmd

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __exit__(self, *exc) -> None:
        self.stop()
        try:
            if self.driver is not None:
                self.driver.close()
            if self.bus is not None:
                self.bus.close()
        finally:
            self._session.close()


def test_the_missions_path_and_its_formation_changes_are_flown_and_told(tmp_path):
    path_file = tmp_path / "path-2.toml"
    path_file.write_text(MISSION)
    mission = load_mission(path_file)
    T = mission.mpc.controller.T
    ep = f"tcp/127.0.0.1:{free_port()}"
    zs = {"a1": ZenohSettings(listen=(ep,)), "a2": ZenohSettings(connect=(ep,))}
    sessions, buses, daemons, recs, threads = {}, {}, {}, {}, []
    stop = threading.Event()
    try:
        for a in ("a1", "a2"):
            sessions[a] = open_session(zs[a])
            buses[a] = FleetBus(sessions[a], mission.fleet, a, mission.ids).open()
            recs[a] = Recorder(buses[a])
            driver = KinematicDriver(KinematicDriverSettings(), mission.agents[mission.index(a)].start_m)
            driver.start()
            cfg = MachineConfig(agent_id=a, mission=mission, zenoh=zs[a], daemon=DaemonSettings(start="command"))
            daemons[a] = Daemon(cfg, driver, buses[a])
            threads.append(threading.Thread(target=daemons[a].run, args=(stop,), daemon=True))
        for th in threads:
            th.start()
        wait_for(lambda: all(recs[a].of(wire.StateMsg) for a in recs), 10, "both daemons ticking")
        time.sleep(0.3)
        start = wire.CmdMsg(sender="op", seq=1, stamp_s=time.time(), command="start")
        buses["a1"].publish_command(start)  # the bus hears its own session's commands too
        wait_for(lambda: all(d.mode == "flying" for d in daemons.values()), 5, "both flying")
        time.sleep(2.5)
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=10)
        for b in buses.values():
            b.close()
        for s in sessions.values():
            s.close()
    k0 = int(np.ceil((start.stamp_s - daemons["a1"].offset_s) / T - 1e-9))
    assert daemons["a1"].start_tick == daemons["a2"].start_tick == k0  # the start command's tick, on both
    path = formation_path(mission)

    flying = [m for m in recs["a1"].of(wire.StateMsg) if m.mode == "flying"]
    assert len(flying) >= 20
    for m in recs["a1"].of(wire.StateMsg) + recs["a2"].of(wire.StateMsg):
        assert m.path_seq == 0  # the mission's path, from before the start on
        p, th = path.frame(max(m.tick - k0, 0), 1)
        np.testing.assert_allclose(m.reference_m, p[0], atol=1e-12)
        assert m.heading_rad == th[0] == 0.0
        # the formation change at 1.0 s comes on its tick (the state of tick k carries the offset its plan flew)
        new = (m.tick - k0) * T >= 1.0 - 1e-9
        want = mission.path.formations[0].offsets_m[mission.index(m.sender)] if new else \
            mission.agents[mission.index(m.sender)].offset_m
        np.testing.assert_array_equal(m.offset_m, want, err_msg=f"{m.sender} tick {m.tick - k0}")
    # the leader tracks the moving slot: within a few cm of it at the end, having moved
    last = flying[-1]
    slot = last.reference_m + np.array([0.0, 0.4, 0.0])
    assert last.reference_m[0] > 0.9 and np.linalg.norm(last.position_m - slot) < 0.12, (last.position_m, slot)

    # a1 does not share its plan: it publishes the constant velocity of its recent states
    states = {m.tick: m for m in recs["a1"].of(wire.StateMsg)}
    plans = [p for p in recs["a1"].of(wire.PlanMsg) if p.tick in states and states[p.tick].mode == "flying"]
    for p in plans[-5:]:
        u = p.plan_u_m_s
        assert np.all(u == u[0]), "a constant-velocity plan has one input"
        ticks = sorted(t for t in states if p.tick - 3 <= t <= p.tick)
        v = (states[ticks[-1]].position_m - states[ticks[0]].position_m) / ((ticks[-1] - ticks[0]) * T)
        assert np.linalg.norm(u[0] - v) < 0.1, (u[0], v)
        assert u[0][0] > 0.3 and p.status != "uncontrolled"  # it moves along the path; the status is its solver's
        np.testing.assert_allclose(p.predicted_m, states[p.tick].position_m + T * np.arange(1, len(p.predicted_m) + 1)[:, None] * u[0])
    # an anchor at rest publishes zeros
    anchor = recs["a2"].of(wire.PlanMsg)
    assert anchor and all(not p.plan_u_m_s.any() for p in anchor)


def test_a_hold_for_a_lost_or_stale_neighbour_or_from_a_blocked_one_says_why_in_the_log(caplog):
    """lost_policy / stale_policy = hold: the daemon holds, and its log says which neighbour,
    what happened to it and which policy holds it (once, and once more when it ends). A hold
    command with a reason (a daemon whose agent is blocked on the path) is logged with it."""
    from agentd.bus.fleet import Heard
    from fleetlib import MISSIONS

    mission = load_mission(MISSIONS / "formation-4-post.toml")
    z = ZenohSettings(listen=(f"tcp/127.0.0.1:{free_port()}",))
    cfg = MachineConfig(agent_id="a1", mission=mission, zenoh=z,
                        daemon=DaemonSettings(start="now", lost_policy="hold", stale_policy="hold"))
    driver = KinematicDriver(KinematicDriverSettings(), mission.agents[0].start_m)
    session = open_session(z)

    def state(a: str, tick: int) -> wire.StateMsg:
        return wire.StateMsg(sender=a, seq=tick, tick=tick, stamp_s=time.time(), position_m=[5.0, 5.0, 1.0],
                             velocity_m_s=np.zeros(3), offset_m=np.zeros(3), mode="flying", controlled=True)

    try:
        with FleetBus(session, mission.fleet, "a1", mission.ids) as bus, caplog.at_level("INFO", logger="agentd.daemon"):
            driver.start()
            daemon = Daemon(cfg, driver, bus)
            # silent past their vehicles' blind flight (blind_flight_s 0.5 s = 51 ticks at T = 0.01 s):
            # until then a hold policy keeps clear of them instead (tests/test_faults.py)
            snap = {"a2": Heard(states=[state("a2", 40)], alive=False, lost_at_s=time.time()),
                    "a3": Heard(states=[state("a3", 40)], alive=True), "a4": Heard(states=[state("a4", 99)], alive=True)}
            for _ in range(3):  # the same reasons tick after tick: logged once
                holding: list[str] = []
                daemon._neighbors(100, time.time(), snap, holding)
                daemon._note_reasons(holding)
            daemon._note_reasons([])
            # a hold from another daemon (its agent blocked on the path): the reason is logged
            why = "a3: 1.05 m from the formation centre it sees on the moving reference: blocked, the fleet holds"
            daemon._command(wire.CmdMsg(sender="a3", seq=7, stamp_s=time.time(), command="hold", reason=why), 100)
            assert daemon.mode == "hold"
            driver.close()
    finally:
        session.close()
    lines = [r.getMessage() for r in caplog.records]
    lost = [ln for ln in lines if ln.startswith("holding: neighbour a2 lost")]
    stale = [ln for ln in lines if ln.startswith("holding: neighbour a3 stale")]
    assert lost == ["holding: neighbour a2 lost: its daemon is gone (its liveliness token vanished), lost_policy = hold"]
    assert len(stale) == 1 and f"more than stale_limit_ticks = {cfg.daemon.stale_limit_ticks} ticks old" in stale[0]
    assert "stale_policy = hold" in stale[0]
    assert sum(ln.startswith("no longer holding for neighbour a") for ln in lines) == 2
    assert f"holding: {why} (hold from a3)" in lines
    assert any(ln.startswith("mode flying -> hold (hold from a3: a3: 1.05 m") for ln in lines)


def test_a_start_after_a_fleet_hold_resumes_the_path_where_its_reference_stopped(tmp_path):
    """hold, then start: the path goes on from where its reference was at the hold's tick
    (later by the time the fleet held), not from where it flew on to meanwhile; its new
    number is the start command's (wire.path_seq_of), the same on every daemon."""
    with _OneAgent(tmp_path) as one:
        mission, T, daemon, rec = one.mission, one.T, one.daemon, one.rec
        time.sleep(1.0)
        hold = one.command("hold", 2)
        wait_for(lambda: daemon.mode == "hold", 5, "holding")
        time.sleep(1.0)
        resume = one.command("start", 3)
        wait_for(lambda: daemon.path_seq == wire.path_seq_of(resume), 5, "the path resumed")
        time.sleep(0.5)
    k0 = daemon.start_tick
    k_hold = int(np.ceil((hold.stamp_s - daemon.offset_s) / T - 1e-9))
    k_resume = int(np.ceil((resume.stamp_s - daemon.offset_s) / T - 1e-9))
    states = {m.tick: m for m in rec.of(wire.StateMsg)}
    at_hold = formation_path(mission).frame(k_hold - k0, 1)[0][0]
    after = [m for t, m in sorted(states.items()) if t >= k_resume and m.path_seq == wire.path_seq_of(resume)]
    assert after, sorted(states)[-5:]
    first = after[0]
    # the reference goes on from where it stopped: at most the ticks between the resume and that state away
    assert np.linalg.norm(first.reference_m - at_hold) <= 0.5 * T * (first.tick - k_resume + 1) + 1e-9, (first.reference_m, at_hold)
    assert at_hold[0] > 0.2 and first.reference_m[0] < formation_path(mission).frame(first.tick - k0, 1)[0][0][0] - 0.3


class _LoggingDriver(KinematicDriver):
    """The kinematic plant, logging the commands and holds the daemon sends it."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.sent: list[tuple[float, np.ndarray]] = []
        self.held_at: list[float] = []

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s: float = 0.0) -> None:
        self.sent.append((time.time(), np.array(velocity_world_m_s, float)))
        super().send_velocity(velocity_world_m_s, yaw_rate_rad_s)

    def hold(self) -> None:
        self.held_at.append(time.time())
        super().hold()


def test_a_fleet_hold_flies_the_plan_in_force_on_to_its_rest_and_tells_it(tmp_path):
    """A hold while the path is flown at 0.5 m/s: the vehicle is not braked where it is. The
    plan in force, which the neighbours know and which ends at rest inside every plane and
    wall, flies on (its commands, one per grid time), is published tick by tick as kept
    under mode "hold", and only once it is at rest does the driver hold. Before, the driver
    held at once, off the plan the neighbours had been told (docs/safety.md)."""
    with _OneAgent(tmp_path, _LoggingDriver) as one:
        T, driver, rec = one.T, one.driver, one.rec
        time.sleep(1.5)
        one.command("hold", 2)
        wait_for(lambda: one.daemon.mode == "hold", 5, "holding")
        t_hold = time.time()
        at_hold = driver.state().position_m.copy()
        wait_for(lambda: driver.held_at, 5, "the driver's hold")
        time.sleep(0.3)
        one.stop()
        rest = driver.state().position_m.copy()
    after = [u for t, u in driver.sent if t >= t_hold]
    moving = [u for u in after if np.abs(u).max() > 1e-3]
    assert len(moving) >= 2, [np.round(u, 3).tolist() for u in after]  # the plan flew on ...
    assert driver.held_at[0] > t_hold + T  # ... and the driver held once it was at rest
    assert rest[0] > at_hold[0] + 0.02, (at_hold, rest)  # where the plan took it, not where the hold found it
    kept = [m for m in rec.of(wire.PlanMsg) if m.status == "kept"]
    held = {m.tick: m for m in rec.of(wire.StateMsg) if m.mode == "hold"}
    assert kept and all(m.tick in held for m in kept), (sorted(m.tick for m in kept), sorted(held))
    last = max(kept, key=lambda m: m.tick)
    assert np.linalg.norm(last.predicted_m[-1][:2] - rest[:2]) < 0.03, (last.predicted_m[-1], rest)
