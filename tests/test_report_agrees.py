"""`agentd launch` and the replay report of its recording agree on the same flight: the
ticks to the formation (both counted from the flight's tick 0, the first tick of a state
in a flight mode), the closest pair on the ticks and on the vehicles' true motion, and the
deadline misses (issue 15).

One real launch of `make demo`'s mission and settings (formation-4-post at T = 0.01 s: 4
daemons, a router, a recorder and the vehicle process, all on 127.0.0.1 with free ports),
with `--record` and `--report` as `make demo` runs it, stopped once formed (about 10 s on
2 cores). The launcher gets SIGINT if it overruns its bound, and every process of the
launch is killed by pid in the end (each has the test's own work directory in its argv).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from fleetlib import MISSIONS, ROOT, agentd_argv

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]

POST = MISSIONS / "formation-4-post.toml"
LAUNCH_BOUND_S = 120.0  #: the launcher's own --timeout is 40 s; start-up, stop and the report come on top
#: the launch rounds its distances to 4 decimals; the report gives them unrounded
ROUNDED_M = 0.5e-4


def _processes_with(text: str) -> list[int]:
    """Pids of this user's processes whose command line holds ``text`` (the test's own
    work directory: only the processes of this test's launch)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if any(text.encode() in a for a in argv):
            pids.append(int(d.name))
    return pids


def _launch(work: Path, *args: str) -> tuple[int, dict, str]:
    """Run `agentd launch` to the end; (exit status, JSON summary, stderr)."""
    out, err = work.parent / "launch.out", work.parent / "launch.err"
    with open(out, "wb") as fo, open(err, "wb") as fe:
        p = subprocess.Popen(agentd_argv("launch", *args, "--workdir", str(work)), cwd=ROOT, stdout=fo, stderr=fe,
                             stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            p.wait(timeout=LAUNCH_BOUND_S)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGINT)  # the launcher stops its fleet on the way out
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
            pytest.fail(f"agentd launch did not end within {LAUNCH_BOUND_S:.0f} s:\n{err.read_text()[-3000:]}")
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
            for pid in _processes_with(str(work)):  # nothing of the launch outlives the test
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
    text = err.read_text()
    try:
        summary = json.loads(out.read_text())
    except ValueError:
        pytest.fail(f"agentd launch printed no summary (exit {p.returncode}):\n{text[-3000:]}")
    return p.returncode, summary, text


def test_launch_summary_and_replay_report_agree(tmp_path):
    rec, report_dir, work = tmp_path / "fleet.mcap", tmp_path / "report", tmp_path / "work"
    status, live, err = _launch(work, str(POST), "--until-formation", "--timeout", "40", "--record", str(rec),
                                "--report", str(report_dir), "--quiet")
    # a pair below D (a daemon-timing finding on a loaded host: tests/test_overload.py) fails
    # the launch but not this test: both sides must still report the same flight
    other = [p for p in live["problems"] if "closer than D" not in p]
    assert status in (0, 1) and not other, (status, live["problems"], err[-3000:])
    assert live["formation_reached"], live
    doc = json.loads((report_dir / "metrics.json").read_text())
    fleet, grid = doc["fleet"], doc["grid"]
    assert live["report"]["metrics"] == fleet  # what the launch printed is the report's headline

    # tick 0 and the counts from it
    assert grid["start_tick"] == live["start_grid_tick"]
    assert grid["start_command_tick"] is not None and grid["start_command_tick"] <= grid["start_tick"]
    assert fleet["formation_reached"] is True
    assert not any(k.endswith("_tick") for k in fleet), "grid ticks belong in the grid section"

    # deadline misses: each daemon's own counter, from its stats file (launch) and its final
    # status message (report)
    assert fleet["deadline_misses"] == live["deadline_misses"]
    assert {a: s["deadline_misses"] for a, s in doc["agents"].items()} == \
           {a: s["deadline_misses"] for a, s in live["per_agent"].items()}

    # the tick figures: the same state messages give the same positions, so the same
    # figures (the launch rounds to 4 decimals) -- as long as the launch's watcher had every
    # state in time (it closes a tick a few ticks behind the newest state; a later state is
    # in the recording but not in its figures) and placed no agent at a motion-capture or
    # true pose (the report places a silent agent on its plan)
    if live["late_states"] == 0 and live["pose_ticks"] == 0 and live["truth_ticks"] == 0:
        assert fleet["ticks_to_formation"] == live["ticks_to_formation"]
        assert grid["formation_tick"] == live["formation_grid_tick"]
        assert fleet["time_to_formation_s"] == pytest.approx(live["time_to_formation_s"], abs=1e-9)
        assert abs(fleet["min_distance_m"] - live["min_distance_m"]) <= ROUNDED_M + 1e-12
        assert fleet["closest_pair"] == live["closest_pair"]
        assert abs(fleet["min_obstacle_clearance_m"] - live["min_obstacle_clearance_m"]) <= ROUNDED_M + 1e-12
        assert fleet["steps_below_D"] == live["violation_ticks"]
    else:
        # a late state: the launch placed that agent at its older state, at most
        # max_stale_ticks old, over which it moved at most |u|max T per tick and axis
        from agentd.config.mission import load_mission
        from agentd.tools.replay import build_trial, load_recording

        result, g = build_trial(load_recording(str(rec)))
        flown = load_mission(POST).mpc.controller
        move_m = float(np.max(np.abs(flown.u_max))) * flown.T * max(1, live["max_stale_ticks"]) * math.sqrt(3)
        k = live["formation_grid_tick"] - g.first_tick
        assert result.formation_error_m[k] <= result.tolerance_m + 2 * move_m, (live["late_states"], k)
        assert abs(fleet["min_distance_m"] - live["min_distance_m"]) <= ROUNDED_M + 2 * move_m

    # the true motion: both judge the truth streams from the start command's stamp to the
    # last state in a flight mode, with the same referee. The launch judges the streams in
    # pieces as they come, the report in one: the judged instants (start + k * 5 ms at
    # wall-clock magnitudes, where a float's step is 2.4e-7 s) differ by float rounding,
    # well below 1e-5 m at these speeds, so the two 4-decimal figures are equal or 1e-4 apart
    assert not live["truth_silent"] and fleet["min_distance_continuous_m"] is not None
    if not live["truth_gap_steps"]:  # the launch's view of every stream had no hole
        assert abs(fleet["min_distance_continuous_m"] - live["min_distance_continuous_m"]) <= 1e-4 + 1e-12
        assert fleet["closest_pair_continuous"] == live["closest_pair_continuous"]
        assert abs(fleet["truth_judged_s"] - live["truth_judged_s"]) <= 0.005 + 1e-9  # one referee step


# --------------------------------------------------------------------------- a silent agent


def _silent_agent_flight(mission, t0_s: float):
    """States of swap-square-3's agents: a2 at the origin publishes ticks 0..9 with a plan
    that takes it 0.2 m north a step, then is silent; a1 flies east along y = 0 through the
    origin (at tick 15); a3 stays far away. Returns the messages (config first) and the
    closest a1-a2 distance with a2 where its plan puts it (held at the plan's end)."""
    from agentd.bus.wire import ConfigMsg, StateMsg, config_key, encode, state_key
    from agentd.config.mission import mission_to_dict

    fleet, T, Hp, K0 = mission.fleet, mission.mpc.controller.T, 15, 5_000
    plan_a2 = np.array([[0.0, 0.2 * s, 1.0] for s in range(1, Hp + 1)])  # steps 1..Hp after tick 9
    msgs = [(config_key(fleet, "a1"), encode(ConfigMsg(sender="a1", seq=0, stamp_s=t0_s, driver="kinematic",
                                                      mission=mission_to_dict(mission))))]
    closest = math.inf
    for k in range(40):
        a1 = np.array([-1.5 + 0.1 * k, 0.0, 1.0])
        at = {"a1": a1, "a3": np.array([5.0, 5.0, 1.0])}
        if k <= 9:
            at["a2"] = np.array([0.0, 0.0, 1.0])
        for i, p in at.items():
            pred = plan_a2 if i == "a2" else np.tile(p, (Hp, 1))
            msgs.append((state_key(fleet, i), encode(StateMsg(
                sender=i, seq=k + 1, tick=K0 + k, stamp_s=t0_s + k * T, position_m=p, velocity_m_s=[0, 0, 0],
                offset_m=[0, 0, 0], mode="flying", controlled=True, plan_u_m_s=np.zeros((10, 3)), predicted_m=pred,
                status="solved"))))
        a2 = np.zeros(3) if k <= 9 else plan_a2[min(k - 9, Hp) - 1]
        closest = min(closest, float(np.hypot(*(a1[:2] - a2[:2]))))
    return msgs, closest


def _watched(mission, msgs, pace_s: float = 0.0) -> dict:
    """Publish the state (and truth) messages of ``msgs`` in order over real Zenoh on
    127.0.0.1 to a launch's FleetWatch, ``pace_s`` apart; its snapshot once every tick
    closed (40 ticks, the last 3 closed by the flush)."""
    import time

    import zenoh

    from agentd.bus.transport import open_session, tool_settings
    from agentd.tools.launch import FleetWatch, free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    watcher_s = open_session(tool_settings((), (ep,)), what="test watcher")
    pub_s = open_session(tool_settings((ep,)), what="test publisher")
    try:
        watch = FleetWatch(watcher_s, mission)
        probe = pub_s.declare_publisher(f"dmpc/{mission.fleet}/agent/a1/state")
        deadline = time.monotonic() + 10
        while not probe.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        probe.undeclare()
        pubs = {}
        for key, payload in msgs:
            if "/state" in key or "/truth/" in key:
                pubs.setdefault(key, pub_s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)).put(payload)
                if pace_s:
                    time.sleep(pace_s)
        deadline = time.monotonic() + 10
        while watch.snapshot()["ticks_watched"] < 37 and time.monotonic() < deadline:
            time.sleep(0.02)
        watch.flush()
        live = watch.snapshot()
        watch.close()
    finally:
        pub_s.close()
        watcher_s.close()
    return live


def test_a_silent_agent_is_placed_on_its_plan_by_the_watcher_and_the_report_alike(tmp_path):
    """A silent agent is where its last plan puts it (what its daemon flies without a new
    plan), not where it last was: a1 flies through the spot a2 left, and neither the
    launch's watcher (over real Zenoh) nor the replay report counts a tick below D. Held
    in place, a2 would be 0 m from a1 at tick 15."""
    import time

    from agentd.config.mission import load_mission
    from agentd.tools.replay import load_recording, report
    from agentd.runtime.recorder import McapRecorder

    mission = load_mission(MISSIONS / "swap-square-3.toml")
    msgs, closest = _silent_agent_flight(mission, time.time())
    assert 0.5 < closest < 0.75  # D = 0.5 m kept only with a2 on its plan
    live = _watched(mission, msgs)
    assert live["ticks_watched"] == 40 and live["stale_agent_ticks"] == 30, live
    assert live["min_distance_m"] == pytest.approx(closest, abs=ROUNDED_M) and live["violation_ticks"] == 0, live
    with McapRecorder(str(tmp_path / "silent.mcap")) as rec:
        for n, (key, payload) in enumerate(msgs):
            rec.add(key, payload, 1_700_000_000 * 10**9 + n * 1_000_000)
    fleet = report(load_recording(str(tmp_path / "silent.mcap")), tmp_path / "report")["fleet"]
    assert fleet["min_distance_m"] == pytest.approx(closest, abs=1e-9) and fleet["steps_below_D"] == 0, fleet


def test_a_silent_agent_whose_vehicle_streams_its_truth_is_placed_at_its_true_pose(tmp_path):
    """The same silent a2, whose vehicle process streams its true pose: the watcher places
    it there (the plan is only the guess for a vehicle nobody sees), as it would a
    motion-capture pose. Here the vehicle flew north faster than its plan: the closest pair
    is the true one, and every silent tick is counted in truth_ticks."""
    import time

    from agentd.bus.wire import TruthMsg, encode, truth_key
    from agentd.config.mission import load_mission

    mission = load_mission(MISSIONS / "swap-square-3.toml")
    T, K0 = mission.mpc.controller.T, 5_000
    msgs, plan_closest = _silent_agent_flight(mission, time.time())
    true_closest, with_truth, n = math.inf, [], 0
    for key, payload in msgs:
        if key.endswith("/a1/state") and key != msgs[0][0]:
            k = n
            n += 1
            if k > 9:  # a2's vehicle, twice within the tick's period, flying north 0.5 m a tick (its plan: 0.2)
                for frac in (0.2, 0.7):
                    p = np.array([0.0, 0.5 * (k - 9 - 1 + frac), 1.0])
                    with_truth.append((truth_key(mission.fleet, "a2"), encode(TruthMsg(
                        sender="a2", seq=2 * k + int(frac > 0.5), stamp_s=(K0 + k + frac) * T, position_m=p,
                        velocity_m_s=np.zeros(3), yaw_rad=0.0))))
            else:
                p = np.zeros(3)  # its own states: at the origin
            a1 = np.array([-1.5 + 0.1 * k, 0.0, 1.0])
            true_closest = min(true_closest, float(np.hypot(*(a1[:2] - p[:2]))))
        with_truth.append((key, payload))
    assert abs(true_closest - plan_closest) > 0.05
    live = _watched(mission, with_truth, pace_s=0.003)  # paced: the truth and the states come to two callbacks
    assert live["ticks_watched"] == 40 and live["stale_agent_ticks"] == 30 and live["truth_ticks"] == 30, live
    # a1's closest to a2's newest true pose of each tick (frac 0.7), not to its plan
    assert live["min_distance_m"] == pytest.approx(true_closest, abs=ROUNDED_M), (live["min_distance_m"], plan_closest)
