"""The operator steers a formation in flight (issue 17): `agentd cmd goto` and `agentd cmd
path` against real daemons (a router, one `agentd run` per agent, the kinematic plant, Zenoh
on 127.0.0.1 with free ports; tests/fleetlib.py), the refusals of the tool and of the
daemons, and the fleet's hold when a post blocks its path."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np
import pytest

from agentd.bus import wire
from fleetlib import ROOT, LocalFleet, agentd_argv, wait_for

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]

# Three agents in a triangle at rest where they start (formed), on a 0.1 s clock, in front
# of a wall of posts across the whole room at x = 4 (radius 0.5 each, touching): nothing
# passes it. D = 0.5 m (the default).
MISSION = """
[mission]
name = "tri-wall"
description = "3 agents in a triangle in front of a wall of posts (tests/test_cmd_path.py)"

[controller]
T = 0.1
Hp = 15
Hu = 10
u_min = -1.0
u_max = 1.0

[workspace]
min = [-2.0, -2.5, 0.2]
max = [7.0, 2.5, 3.0]

[sim]
formation_tolerance_m = 0.08
{obstacles}
[[agents]]
id = "a1"
start = [0.0, 0.6, 1.0]
offset = [0.0, 0.6, 0.0]

[[agents]]
id = "a2"
start = [-0.52, -0.3, 1.0]
offset = [-0.52, -0.3, 0.0]

[[agents]]
id = "a3"
start = [0.52, -0.3, 1.0]
offset = [0.52, -0.3, 0.0]
"""
WALL = "".join(f"\n[[obstacles]]\ncenter = [4.0, {y:.1f}]\nradius = 0.5\n" for y in (-2.0, -1.0, 0.0, 1.0, 2.0))


def _run(argv, timeout_s=60):
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)


class CommandInbox:
    """Every fleet command put on the bus, as the test's watcher session hears it."""

    def __init__(self, session, fleet: str):
        self.got: list[wire.CmdMsg] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"dmpc/{fleet}/cmd/**", self._on)

    def _on(self, sample) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), "cmd")
        except wire.WireError:
            return
        with self._lock:
            self.got.append(msg)

    def commands(self) -> list[str]:
        with self._lock:
            return [m.command for m in self.got]

    def reasons(self) -> list[str]:
        with self._lock:
            return [m.reason for m in self.got]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """The wall mission's fleet, started and flying (every test of this module steers it, in order)."""
    tmp = tmp_path_factory.mktemp("steer")
    mission = tmp / "tri-wall.toml"
    mission.write_text(MISSION.replace("{obstacles}", WALL))
    f = LocalFleet(tmp, mission, record=False)
    try:
        f.start()
        f.inbox = CommandInbox(f.session, f.fleet)
        f.fly()
        wait_for(lambda: f.watch.modes and set(f.watch.modes.values()) == {"flying"} and len(f.watch.modes) == 3, 10,
                 "every daemon flying")
        yield f
    finally:
        f.close()


def _cmd_start(f, *args) -> subprocess.Popen:
    return subprocess.Popen(agentd_argv("cmd", "--fleet", f.fleet, "--connect", f.endpoint, *args), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _cmd(f, *args, timeout_s=60):
    return _run(agentd_argv("cmd", "--fleet", f.fleet, "--connect", f.endpoint, *args), timeout_s)


def _states(f) -> dict[str, wire.StateMsg]:
    with f.watch._lock:
        return dict(f.watch._last)


def test_a_goto_or_path_the_mission_cannot_fly_is_refused_by_the_tool_and_by_the_daemons(fleet, tmp_path):
    """With --mission the tool refuses, naming the waypoint, what the formation cannot fly,
    and sends nothing; a bad path sent without --mission is refused by every daemon, in one
    log line naming the waypoint, and the fleet keeps its path (none: it stays formed)."""
    f = fleet
    mission = f.mission_file
    cases = [
        (["goto", "6.8,0,1"], "goal", "leaves the workspace"),  # a3's slot at x = 7.32
        (["goto", "4,0.1,1"], "goal", "inside the post grown by D"),
        (["--speed", "3", "goto", "2,0,1"], "goal", "above the input bound 1 m/s"),
        (["goto", "2.9,-0.5,1"], "goal", "does not fit at [2.9, -0.5, 1]: a3's slot [3.42, -0.8, 1]"),  # near a post
    ]
    bad = tmp_path / "bad.toml"
    bad.write_text("[path]\nwaypoints = [[1.0, 0.0, 1.0], [4.0, 0.6, 1.0]]\nspeed = 0.5\n")
    nonsense = tmp_path / "nonsense.toml"
    nonsense.write_text("[path]\nwaypoints = [[1.0, 0.0, 1.0]]\ntimes = [0.0]\n")
    cases += [(["path", str(bad)], f"{bad}: path.waypoints[1]", "post grown by D")]
    runs = [_cmd_start(f, "--mission", mission, *args) for args, _w, _y in cases]  # at once: each is a process
    runs.append(_cmd_start(f, "path", str(nonsense)))
    done = [(p, *p.communicate(timeout=60)) for p in runs]
    for (args, where, why), (p, _out, err) in zip(cases, done):
        assert p.returncode == 2 and "Traceback" not in err, (args, err)
        line = err.strip()
        assert line.count("\n") == 0 and f"error: {where}: " in line and why in line and "not sent" in line, (args, line)
    p, _out, err = done[-1]
    assert p.returncode == 2 and f"{nonsense}: path.times: " in err and "Traceback" not in err, err
    time.sleep(0.3)
    assert f.inbox.commands() == ["start"], "the tool sent a command it refused"

    # without --mission the tool sends it; every daemon refuses it and says why
    r = _cmd(f, "--confirm", "1.5", "path", str(bad))
    assert r.returncode == 1 and "refused" in r.stderr, r.stderr
    out = json.loads(r.stdout)
    assert out["agents_not_confirmed"] == ["a1", "a2", "a3"] and out["path_seq"] > 0

    def refused():
        return all(any("path from operator refused: waypoints[1]: [4, 0.6, 1]" in ln and "post grown by D" in ln
                       and "the fleet keeps its path (none)" in ln for ln in p.text().splitlines())
                   for p in f.daemons.values())

    wait_for(refused, 5.0, "every daemon's refusal")
    st = _states(f)
    assert all(m.path_seq == -1 and m.mode == "flying" for m in st.values()), st
    for a, m in st.items():  # the formation stays where it formed
        start = np.asarray(f.mission.agents[f.mission.index(a)].start_m)
        assert np.linalg.norm(m.position_m - start) < 0.05, (a, m.position_m)
        assert np.allclose(m.reference_m, m.position_m)  # no path: the reference is where it is
    f.assert_running()


def test_goto_moves_the_formation_to_the_goal_and_a_formation_change_on_the_way_keeps_it_going(fleet, tmp_path):
    """`agentd cmd --mission M --confirm S goto X,Y,Z`: checked, sent, confirmed by every
    agent (its state shows the new path), and the formation flies there at the speed asked.
    A formation change sent on the way changes the offsets and the path goes on: every agent
    ends near its new slot around the goal, and no tick has a pair closer than D."""
    f = fleet
    goal = np.array([2.0, 0.0, 1.0])
    t0 = time.time()
    r = _cmd(f, "--mission", f.mission_file, "--confirm", "5", "goto", "2,0,1", "--speed", "0.6")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["agents_confirmed"] == ["a1", "a2", "a3"] and out["agents_not_confirmed"] == []
    seq = out["path_seq"]
    assert out["points_m"] == [[2.0, 0.0, 1.0]] and out["speed_m_s"] == 0.6
    wait_for(lambda: all(m.path_seq == seq for m in _states(f).values()), 2.0, "the watcher to see the new path")
    st = _states(f)
    refs = np.array([m.reference_m for m in st.values()])
    assert np.ptp(refs, axis=0).max() < 0.07, refs  # the same reference on every daemon (a tick apart at most)

    line = {"a1": [0.0, 0.8, 0.0], "a2": [0.0, 0.0, 0.0], "a3": [0.0, -0.8, 0.0]}
    offs = tmp_path / "line.toml"
    offs.write_text("[offsets]\n" + "".join(f"{k} = {v}\n" for k, v in line.items()))
    r = _cmd(f, "--mission", f.mission_file, "--confirm", "5", "formation", str(offs))
    assert r.returncode == 0, r.stderr
    st = _states(f)
    assert all(0.2 < m.reference_m[0] < 1.9 for m in st.values()), "the formation change came after the goto's end"
    offsets = {a: np.asarray(v) for a, v in line.items()}

    def arrived():
        f.assert_running()
        s = _states(f)
        return (all(np.allclose(s[a].reference_m, goal, atol=1e-9) for a in f.ids)  # the path has ended at the goal
                and all(np.linalg.norm(s[a].position_m - (goal + offsets[a])) < 0.05 for a in f.ids))

    wait_for(arrived, 15.0, "the formation at the goal")
    took = time.time() - t0
    assert took > 2.0 / 0.6 - 0.5, f"the formation flew 2 m in {took:.1f} s: faster than the 0.6 m/s asked"
    assert all(m.mode == "flying" for m in _states(f).values())
    snap = f.watch.snapshot()
    assert snap["violation_ticks"] == 0 and snap["min_distance_m"] >= 0.5, snap
    for p in f.daemons.values():
        text = p.text()
        assert f"goto from operator: path {seq} from tick" in text
        assert "(the formation's path goes on)" in text


def test_a_path_blocked_by_posts_holds_the_fleet_and_says_why(fleet):
    """A goto through the wall: the waypoints are clear of the posts, so it is accepted, but
    the formation cannot pass. A path-tracking agent that falls farther than 2 D behind the
    moving reference, making no progress (agentd.agent.moving.BlockedWatch, as in the batch
    simulator), holds the fleet: every daemon holds and logs the reason it was told."""
    f = fleet
    r = _cmd(f, "--mission", f.mission_file, "--confirm", "5", "goto", "6,0,1", "--speed", "0.6")
    assert r.returncode == 0, r.stderr
    wait_for(lambda: set(_states(f)[a].mode for a in f.ids) == {"hold"}, 20.0, "the fleet to hold")
    reasons = [x for x in f.inbox.reasons() if x]
    assert len(reasons) >= 1 and all("blocked, the fleet holds" in x and "(limit 1.00 m" in x for x in reasons), reasons
    by = {x.split(":")[0]: x for x in reasons}
    assert set(by) <= set(f.ids)
    for a, p in f.daemons.items():  # each says why it holds: its own finding (the same for all in a
        text = p.text()  # fleet whose agents all see one another) or the one it was told
        own = a in by and f"holding the fleet: {by[a]}" in text
        told = any(f"holding: {x} (hold from {b})" in text for b, x in by.items() if b != a)
        assert own or told, text[-2000:]
    st = _states(f)
    assert all(m.position_m[0] < 4.0 - 0.5 - 0.5 + 0.05 for m in st.values())  # nobody within D of the wall
    snap = f.watch.snapshot()
    assert snap["violation_ticks"] == 0, snap
    f.assert_running()
