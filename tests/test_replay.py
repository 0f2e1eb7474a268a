"""`agentd replay`: the report (metrics JSON and plots) of a recording, and republishing
it on the bus.

The flights are synthesised: three agents of swap-square-3 tick idle for a few ticks,
are started, and converge on a formation (after a formation change, so their offsets
differ from the mission's) along straight lines, with known gaps in one agent's sequence
numbers and known missing ticks. The
expected figures are computed here from what was published, independently of the
report's code. One flight goes through real Zenoh and the `agentd record` process; the
others are written with McapRecorder directly.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from agentd.config.mission import load_mission, mission_to_dict
from agentd.runtime.recorder import McapRecorder, RecordingError
from agentd.tools.replay import load_recording, report
from agentd.bus.transport import open_session, tool_settings
from agentd.bus.wire import CmdMsg, ConfigMsg, StateMsg, StatusMsg, cmd_key, config_key, encode, state_key, status_key
from hoststall import StallMeter

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = ROOT / "deploy" / "missions"
SWAP3 = MISSIONS / "swap-square-3.toml"
POST4 = MISSIONS / "formation-4-post.toml"
PLOTS = ["paths.png", "distances.png", "inputs.png", "formation_error.png"]
PNG = b"\x89PNG\r\n\x1a\n"
pytestmark = pytest.mark.timeout(60)

K0 = 7_000  #: first global tick of the fake flights
STEPS = 100
IDLE = 6  #: ticks the agents tick idle, on the ground, before the start
REACH_STEPS = 60  #: the straight lines end here
A2_SEQ_GAPS = {10: 3, 40: 1}  #: before a2's state at these steps, this many seq numbers are skipped
A3_MISSING = range(80, 85)  #: steps at which a3 publishes no state
A2_FALLBACKS = {5, 6, 7}
LAST_MISSES = {"a1": 2, "a2": 0, "a3": 1}
START_ERR_M = {"a1": [-0.6, -0.6, 0.0], "a2": [0.6, -0.6, 0.0], "a3": [0.4, 0.8, 0.3]}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def agentd(*args, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agentd.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout_s)


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    return lines[0]


# --------------------------------------------------------------------------- the fake flight


def fake_flight(mission, t0_s: float = 1.7e9, with_config: bool = True) -> tuple[list[tuple[str, bytes]], dict]:
    """The bus traffic of a 3-agent flight, in publishing order, and what the report must find."""
    fleet, T = mission.fleet, mission.mpc.controller.T
    ids = [a.id for a in mission.agents]
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # a formation change: offsets turned 90 degrees
    offs = {a.id: rot @ np.array(a.offset_m) for a in mission.agents}
    center = np.array([1.0, 1.0, 1.0])
    out: list[tuple[str, bytes]] = []
    if with_config:
        for i in ids:
            out.append((config_key(fleet, i), encode(ConfigMsg(sender=i, seq=0, stamp_s=t0_s, driver="kinematic",
                                                               mission=mission_to_dict(mission)))))
    seqs = {i: [] for i in ids}
    nxt = {i: 1 for i in ids}
    truth = np.zeros((STEPS, len(ids), 3))
    start_s = (K0 + IDLE - 0.5) * T  # on the ticks' clock: between the last idle tick and the first flying one
    for k in range(STEPS):
        if k == IDLE:
            out.append((cmd_key(fleet, "start"), encode(CmdMsg(sender="op", seq=0, stamp_s=start_s, command="start"))))
        s = min(1.0, max(0, k - IDLE) / REACH_STEPS)
        vel = 0.0 if not IDLE <= k < IDLE + REACH_STEPS else 1.0 / (REACH_STEPS * T)
        mode = "idle" if k < IDLE else "flying"
        for n, i in enumerate(ids):
            e = np.array(START_ERR_M[i])
            x = center + offs[i] + (1 - s) * e
            truth[k, n] = x
            if i == "a2":
                nxt[i] += A2_SEQ_GAPS.get(k, 0)
            t_s = t0_s + k * T
            status = "fallback" if (i == "a2" and k in A2_FALLBACKS) else "solved"
            u = np.tile(-e * vel, (10, 1))
            if not (i == "a3" and k in A3_MISSING):
                seqs[i].append(nxt[i])
                out.append((state_key(fleet, i), encode(StateMsg(
                    sender=i, seq=nxt[i], tick=K0 + k, stamp_s=t_s, position_m=x, velocity_m_s=-e * vel, offset_m=offs[i],
                    mode=mode, controlled=True, plan_u_m_s=u, predicted_m=np.tile(x, (15, 1)), status=status,
                    solve_time_s=1e-4 * (1 + n), iterations=10 + n))))
                nxt[i] += 1
            if k == STEPS // 2:  # an early status: the report must use the last one
                out.append((status_key(fleet, i), _status(i, 0, t_s, misses=0, links={})))
    for i in ids:
        links = {j: (len(seqs[j]), seqs[j][0], seqs[j][-1]) for j in ids if j != i}
        out.append((status_key(fleet, i), _status(i, 1, t0_s + STEPS * T, misses=LAST_MISSES[i], links=links)))
    # what the report must find, from what was published
    z = truth - np.array([offs[i] for i in ids])[None]
    err = np.array([max(np.linalg.norm(z[k, a] - z[k, b]) for a in range(3) for b in range(3)) for k in range(STEPS)])
    step = IDLE + int(np.flatnonzero(err[IDLE:] <= mission.sim.formation_tolerance_m)[0])
    pair = {(ids[a], ids[b]): np.linalg.norm(truth[:, a, :2] - truth[:, b, :2], axis=1).min() for a in range(3) for b in range(a + 1, 3)}
    expect = {"ticks_to_formation": step - IDLE, "formation_tick": K0 + step, "start_tick": K0 + IDLE,
              "start_command_tick": K0 + IDLE, "time_to_formation_s": (step - IDLE) * T,
              "min_distance_m": min(pair.values()), "closest_pair": list(min(pair, key=pair.get)),
              "final_formation_error_m": err[-1], "a2_lost": sum(A2_SEQ_GAPS.values()), "a2_expected": seqs["a2"][-1] - seqs["a2"][0] + 1,
              "counts": {}}
    for key, _p in out:
        expect["counts"][key] = expect["counts"].get(key, 0) + 1
    return out, expect


def _status(i: str, seq: int, t_s: float, misses: int, links: dict) -> bytes:
    return encode(StatusMsg(sender=i, seq=seq, stamp_s=t_s, mode="flying", driver="kinematic", driver_healthy=True,
                            ticks=STEPS, deadline_misses=misses, fallbacks=len(A2_FALLBACKS) if i == "a2" else 0,
                            lag99_s=1e-4, age50_s=0.01, age99_s=0.02, links=links))


def write_recording(path: Path, messages: list[tuple[str, bytes]], spacing_ns: int = 1_000_000) -> None:
    with McapRecorder(str(path)) as rec:
        for k, (key, payload) in enumerate(messages):
            rec.add(key, payload, 1_700_000_000 * 10**9 + k * spacing_ns)


def check_report(doc: dict, expect: dict) -> None:
    fleet = doc["fleet"]
    assert fleet["formation_reached"] is True
    assert fleet["ticks_to_formation"] == expect["ticks_to_formation"]  # from the start, not from the first tick
    assert fleet["time_to_formation_s"] == pytest.approx(expect["time_to_formation_s"])
    assert not any(k.endswith("_tick") for k in fleet), "grid ticks belong in the grid section"
    grid = doc["grid"]
    assert grid["formation_tick"] == expect["formation_tick"] and grid["start_tick"] == expect["start_tick"]
    assert grid["start_command_tick"] == expect["start_command_tick"]
    assert fleet["min_distance_m"] == pytest.approx(expect["min_distance_m"], abs=1e-9)
    assert fleet["closest_pair"] == expect["closest_pair"]
    assert fleet["final_formation_error_m"] == pytest.approx(expect["final_formation_error_m"], abs=1e-9)
    assert fleet["fallbacks"] == len(A2_FALLBACKS) and fleet["deadline_misses"] == sum(LAST_MISSES.values())
    assert fleet["min_obstacle_clearance_m"] is None and any("no obstacle" in n for n in doc["notes"])
    assert fleet["steps_above_E"] is None  # connectivity off in swap-square-3
    link = doc["links"]["a2->a1"]
    assert link["lost"] == expect["a2_lost"] and link["expected"] == expect["a2_expected"]
    assert link["loss_ratio"] == pytest.approx(expect["a2_lost"] / expect["a2_expected"])
    assert doc["links"]["a3->a2"]["lost"] == 0
    agents = doc["agents"]
    assert list(agents) == ["a1", "a2", "a3"]
    assert agents["a3"]["ticks_without_state"] == len(A3_MISSING) and agents["a1"]["ticks_without_state"] == 0
    assert agents["a2"]["fallbacks"] == len(A2_FALLBACKS) and agents["a1"]["fallbacks"] == 0
    assert {i: a["deadline_misses"] for i, a in agents.items()} == LAST_MISSES
    assert all(a["driver"] == "kinematic" for a in agents.values())
    assert all(a["final_consensus_error_m"] < 1e-9 for a in agents.values())
    assert doc["grid"]["first_tick"] == K0 and doc["grid"]["ticks"] == STEPS
    assert doc["recording"]["decode_failures_total"] == 0
    assert [c["command"] for c in doc["recording"]["commands"]] == ["start"]


# --------------------------------------------------------------------------- report


def test_report_of_a_flight_recorded_over_zenoh(tmp_path):
    mission = load_mission(SWAP3)
    ep = f"tcp/127.0.0.1:{free_port()}"
    out, ready = tmp_path / "flight.mcap", tmp_path / "ready"
    session = open_session(tool_settings((), (ep,)), what="test")
    rec = subprocess.Popen([sys.executable, "-m", "agentd.cli", "record", "--fleet", mission.fleet, "--out", str(out),
                            "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", ep, "--ready-file", str(ready), "--quiet"],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: ready.exists() or rec.poll() is not None, 20.0, "the recorder")
        assert rec.poll() is None, rec.communicate()
        probe = session.declare_publisher(f"dmpc/{mission.fleet}/**")
        wait_for(lambda: probe.matching_status.matching, 10.0, "the recorder's subscription")
        probe.undeclare()
        messages, expect = fake_flight(mission, t0_s=time.time())
        pubs = {}
        for key, payload in messages:
            if key not in pubs:
                pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            pubs[key].put(payload)
        time.sleep(0.5)
        rec.send_signal(signal.SIGTERM)
        _o, err = rec.communicate(timeout=20)
        assert rec.returncode == 0, err
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.communicate(timeout=10)
        session.close()
    proc = agentd("replay", out, "--report", tmp_path / "report")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    check_report(doc, expect)
    assert doc["recording"]["message_counts"] == dict(sorted(expect["counts"].items()))
    assert doc["recording"]["mission_source"].startswith("config of a1") and doc["recording"]["warnings"] == []
    assert json.loads((tmp_path / "report" / "metrics.json").read_text()) == doc
    for name in PLOTS:
        assert (tmp_path / "report" / name).read_bytes()[:8] == PNG


def test_report_in_process_matches_and_counts_bad_messages(tmp_path):
    mission = load_mission(SWAP3)
    messages, expect = fake_flight(mission)
    other = mission_to_dict(load_mission(SWAP3, ["controller.beta=1.0"]))
    messages.append((config_key(mission.fleet, "a3"), encode(ConfigMsg(sender="a3", seq=9, stamp_s=1.0, driver="kinematic", mission=other))))
    messages.append((state_key(mission.fleet, "a1"), b"\xc1 not msgpack"))
    messages.append((state_key(mission.fleet, "a1"), encode(StateMsg(sender="a2", seq=1, tick=K0, stamp_s=1.0, position_m=[0, 0, 0],
                                                                     velocity_m_s=[0, 0, 0], offset_m=[0, 0, 0], mode="idle", controlled=True))))
    messages.append((f"dmpc/{mission.fleet}/agent/zz/state", msgpack.packb({"v": 1})))
    write_recording(tmp_path / "f.mcap", messages)
    rec = load_recording(str(tmp_path / "f.mcap"))
    assert rec.decode_failures[state_key(mission.fleet, "a1")] == {"not_msgpack": 1, "sender_mismatch": 1}
    assert rec.warnings == ["agent(s) a3 fly a different mission than the one used (config of a1)",
                            "agents heard that are not in the mission (left out of the figures): zz"]
    doc = report(rec, tmp_path / "out")
    check_report({**doc, "recording": {**doc["recording"], "decode_failures_total": 0}}, expect)
    assert doc["recording"]["decode_failures_total"] == 3
    assert sorted(doc["files"]) == sorted(["metrics.json"] + PLOTS)
    # the plots' "reached" label counts from the start too, as ticks_to_formation
    from agentd.tools.replay import build_trial

    result, _grid = build_trial(rec)
    assert result.start_step == IDLE and result.reached_step - result.start_step == doc["fleet"]["ticks_to_formation"]


def test_obstacle_clearance_and_missing_agents(tmp_path):
    mission = load_mission(POST4)  # a post at (0.5, 0.5), radius 0; 4 agents
    fleet = mission.fleet
    places = {"a1": [0.5, 1.5, 1.0], "a2": [-0.5, 0.5, 1.0], "a3": [0.5, -0.2, 1.0]}  # a4 never heard
    msgs = [(config_key(fleet, "a1"), encode(ConfigMsg(sender="a1", seq=0, stamp_s=1.0, driver="kinematic", mission=mission_to_dict(mission))))]
    for k in range(5):
        for i, p in places.items():
            msgs.append((state_key(fleet, i), encode(StateMsg(sender=i, seq=k, tick=10 + k, stamp_s=1.0 + k, position_m=p,
                                                             velocity_m_s=[0, 0, 0], offset_m=[0, 0, 0], mode="flying", controlled=True))))
    write_recording(tmp_path / "p.mcap", msgs)
    doc = report(load_recording(str(tmp_path / "p.mcap")), tmp_path / "out")
    fleet_m = doc["fleet"]
    assert fleet_m["min_obstacle_clearance_m"] == pytest.approx(0.7)  # a3, 0.7 m south of the post
    assert fleet_m["steps_below_D"] == 0
    assert fleet_m["agents_missing"] == ["a4"] and fleet_m["formation_reached"] is None and fleet_m["final_formation_error_m"] is None
    assert fleet_m["min_distance_m"] == pytest.approx(np.hypot(1.0, 0.7))
    assert fleet_m["deadline_misses"] is None and doc["agents"]["a1"]["deadline_misses"] is None
    assert any("a4" in n for n in doc["notes"])


def test_a_recording_without_config_needs_the_mission(tmp_path):
    mission = load_mission(SWAP3)
    messages, expect = fake_flight(mission, with_config=False)
    path = tmp_path / "nocfg.mcap"
    write_recording(path, messages)
    with pytest.raises(RecordingError, match="--mission"):
        load_recording(str(path))
    line = one_line_error(agentd("replay", path, "--report", tmp_path / "r"))
    assert "config" in line and "--mission" in line
    proc = agentd("replay", path, "--report", tmp_path / "r", "--mission", SWAP3)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    check_report(doc, expect)
    assert doc["recording"]["mission_source"] == f"file {SWAP3}"


def test_truncated_missing_and_non_mcap_recordings_are_one_line_errors(tmp_path):
    mission = load_mission(SWAP3)
    messages, _ = fake_flight(mission)
    good = tmp_path / "good.mcap"
    write_recording(good, messages)
    cut = tmp_path / "cut.mcap"
    data = good.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    line = one_line_error(agentd("replay", cut, "--report", tmp_path / "r"))
    assert f"agentd recover {cut}" in line
    with pytest.raises(RecordingError, match="agentd recover"):
        load_recording(str(cut))
    text = tmp_path / "notes.mcap"
    text.write_text("hello\n")
    assert "not an MCAP file" in one_line_error(agentd("replay", text, "--report", tmp_path / "r"))
    assert "no such file" in one_line_error(agentd("replay", tmp_path / "missing.mcap", "--report", tmp_path / "r"))
    one_line_error(agentd("replay", good, "--republish"))  # no endpoint
    one_line_error(agentd("replay", good, "--republish", "--speed", "0", "--connect", "tcp/127.0.0.1:1"))
    proc = agentd("recover", cut, "--out", tmp_path / "fixed.mcap")
    assert proc.returncode == 0 and json.loads(proc.stdout)["truncated"] is True
    assert load_recording(str(tmp_path / "fixed.mcap")).messages == json.loads(proc.stdout)["messages"] > 0


# --------------------------------------------------------------------------- republish


def test_republish_at_speed_10_keeps_order_and_scaled_spacing(tmp_path):
    fleet, n = "rep-test", 41
    spacing_ns = [100_000_000 if k % 2 else 60_000_000 for k in range(n)]  # recorded: 60 / 100 ms alternating
    log_ns = 1_700_000_000 * 10**9 + np.cumsum([0] + spacing_ns[:-1])
    path = tmp_path / "rep.mcap"
    payloads = [msgpack.packb({"type": "x", "v": 1, "seq": k, "t": 1.0 + k}) for k in range(n)]
    with McapRecorder(str(path)) as rec:
        for k in range(n):
            rec.add(f"dmpc/{fleet}/agent/a{k % 2}/state", payloads[k], int(log_ns[k]))
            if k % 10 == 0:
                rec.add(f"dmpc/{fleet}/agent/a1/alive", msgpack.packb({"type": "alive", "v": 1, "from": "a1", "alive": True, "t": 1.0}), int(log_ns[k]))
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(tool_settings((), (ep,)), what="test")
    got: list[tuple[float, str, bytes]] = []
    try:
        sub = session.declare_subscriber(f"dmpc/{fleet}/**", lambda s: got.append((time.perf_counter(), str(s.key_expr), s.payload.to_bytes())))
        with StallMeter() as host:  # while the messages are republished and received
            proc = agentd("replay", path, "--republish", "--speed", "10", "--connect", ep, "--quiet")
            wait_for(lambda: len(got) >= n, 5.0, "the republished messages")
        time.sleep(0.1)
        sub.undeclare()
    finally:
        session.close()
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["messages"] == n and summary["skipped_alive"] == 5 and "not replayed" in summary["liveliness"]
    assert "not replayed" in proc.stderr
    assert [p for _t, _k, p in got] == payloads  # every message, in order, none of the alive topic
    assert [k for _t, k, _p in got] == [f"dmpc/{fleet}/agent/a{k % 2}/state" for k in range(n)]
    arrival_s = np.array([t for t, _k, _p in got]) - got[0][0]
    expected_s = (log_ns - log_ns[0]) / 1e9 / 10
    # on the recording's scaled schedule, within a margin plus the host's longest stall (an
    # arrival is timed against the first one: each can be late by a stall)
    assert np.abs(arrival_s - expected_s).max() < 0.03 + 2 * host.max_s, (np.abs(arrival_s - expected_s).max(), host)
    assert summary["timing_error_p99_s"] < 0.02 + host.max_s, (summary["timing_error_p99_s"], host)
